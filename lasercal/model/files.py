"""Opening the files a user names: regular files only, of a bounded size, with one error line for every failure.

A path in a session or on the command line can name anything: a named pipe (reading it blocks for ever), a device
(``/dev/zero`` never ends), a folder, a 10 GB file given by mistake. Every reader of user files goes through
:func:`check_regular` (for libraries that open the file by name) or :func:`read_bytes` / :func:`read_text`, which
open without blocking, check the open file is a regular one, and refuse more than ``max_bytes``.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from ..errors import InputError

TEXT_MAX_BYTES = 64 << 20
"""Largest text file (YAML, JSON, CSV) read whole: a session, robot or calibration file is kilobytes, a details
file of hundreds of captures a few megabytes; far beyond that the file is not the one meant."""

_KINDS = ((stat.S_ISFIFO, "a named pipe (FIFO)"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"), (stat.S_ISDIR, "a folder"))


def _kind(mode: int) -> str:
    for test, name in _KINDS:
        if test(mode):
            return name
    return "not a regular file"


def _not_regular(path, mode: int, what: str) -> InputError:
    return InputError(f"is {_kind(mode)}, not a regular {what} file", path=str(path),
                      fix=f"give the {what} file itself (lasercal reads only regular files)")


def _os_error(path, e: OSError, what: str) -> InputError:
    if isinstance(e, FileNotFoundError):
        return InputError(f"{what} file not found", path=str(path),
                          fix="check the path (paths in a file are relative to that file's folder)")
    if isinstance(e, IsADirectoryError):
        return InputError(f"is a folder, expected a {what} file", path=str(path), fix="give the file inside it")
    return InputError(f"cannot read the {what} file: {e.strerror or type(e).__name__}", path=str(path),
                      fix="check the path and its permissions")


def check_regular(path, what: str = "input", max_bytes: int | None = None) -> os.stat_result:
    """The ``stat`` of ``path`` when it is a regular file (symbolic links followed) of at most ``max_bytes``;
    otherwise InputError naming the file (missing, a folder, a FIFO or device, too large)."""
    try:
        st = os.stat(path)
    except OSError as e:
        raise _os_error(path, e, what) from None
    if not stat.S_ISREG(st.st_mode):
        if stat.S_ISDIR(st.st_mode):
            raise InputError(f"is a folder, expected a {what} file", path=str(path), fix="give the file inside it")
        raise _not_regular(path, st.st_mode, what)
    if max_bytes is not None and st.st_size > max_bytes:
        raise InputError(f"is {st.st_size / 1e6:.1f} MB, more than a {what} file can be "
                         f"({max_bytes / 1e6:.0f} MB)", path=str(path), fix="check that this is the file meant")
    return st


def read_bytes(path, what: str = "input", max_bytes: int = TEXT_MAX_BYTES) -> bytes:
    """The content of a regular file of at most ``max_bytes`` (opened without blocking: a FIFO is refused, not
    waited on)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as e:
        raise _os_error(path, e, what) from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise _not_regular(path, st.st_mode, what)
        if st.st_size > max_bytes:
            raise InputError(f"is {st.st_size / 1e6:.1f} MB, more than a {what} file can be "
                             f"({max_bytes / 1e6:.0f} MB)", path=str(path), fix="check that this is the file meant")
        chunks, total = [], 0
        while True:
            b = os.read(fd, min(1 << 20, max_bytes + 1 - total))
            if not b:
                break
            chunks.append(b)
            total += len(b)
            if total > max_bytes:  # grew while read
                raise InputError(f"is more than a {what} file can be ({max_bytes / 1e6:.0f} MB)", path=str(path),
                                 fix="check that this is the file meant")
        return b"".join(chunks)
    except OSError as e:
        raise _os_error(path, e, what) from None
    finally:
        os.close(fd)


def read_text(path, what: str = "input", max_bytes: int = TEXT_MAX_BYTES) -> str:
    """A regular UTF-8 text file (see :func:`read_bytes`); InputError for bytes that are not UTF-8 text."""
    data = read_bytes(path, what, max_bytes)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise InputError(f"not UTF-8 text ({e.reason} at byte {e.start})", path=str(Path(path)),
                         fix=f"give the {what} file as UTF-8 text") from None
