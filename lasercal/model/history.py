"""The output folder's history: every calibration and check kept as a version, nothing ever overwritten.

Layout of an output folder ``OUT``::

    OUT/history/0001-calibrate/     one folder per version, never modified once it exists:
        version.yaml                time, kind, command, lasercal version, input hashes, summary
        calibration.yaml, ...       the files of that version (calibration, details, log, report, check result)
    OUT/current -> history/0003-calibrate          the published version (a relative symbolic link)
    OUT/calibration.yaml -> current/calibration.yaml   each published file, a link through ``current``
    OUT/calibration_details.json -> current/calibration_details.json
    OUT/.lock                       taken (flock) while a version is being added

A version is assembled in ``OUT/history/.tmp-*`` and renamed into place in one step, then published by replacing
the ``current`` link in one ``rename``: every published file switches at once, so a reader never sees the
calibration of one run beside the details of another, and a writer killed at any moment leaves the previous
publication (or the new one) whole. A reader that must see one consistent pair opens the files of
:func:`published_folder` (the folder ``current`` names; ``check`` and ``report`` do). Temporary files and folders
of killed runs are removed by the next run (:func:`clean_stale`).

A result lasercal did not write (a ``calibration.yaml`` in a folder without ``history/``, or one edited by hand) is
never overwritten: it is copied into the history first, as an ``adopted`` version (number 0 when there was no
history), and kept there.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import errno
import fcntl
import hashlib
import os
import re
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Mapping

from ..errors import InputError, LasercalError, OutputError
from .yamlio import read_yaml, write_yaml_atomic

HISTORY = "history"
VERSION_FILE = "version.yaml"
CURRENT = "current"
"""The link in OUT that names the published version."""
RESULT_NAMES = ("calibration.yaml", "calibration_details.json")
"""Published files that are results: one found in OUT that no version holds was not written by lasercal's history
and is adopted into it before anything replaces it. (Derived files, the log and the report, are adopted only from
a folder that has no history yet.)"""
ADOPTED = "adopted"
STALE_UNKNOWN_S = 3600.0
"""A temporary file without the writer's process id (an older lasercal's) is removed once this old (s)."""
OUT_MIN_FREE_BYTES = 16 << 20
"""Free space an output folder needs before a run starts: a calibration, its details and log are below 5 MB, the
report adds its images (checked separately by the caller through ``need_bytes``)."""
_TMP_FILE = re.compile(r"^\..+\.p(\d+)\.[^.]+\.tmp$")


@dataclass(frozen=True)
class Version:
    """One kept version: ``number`` (1, 2, ...), ``kind`` ("calibrate", "check", ...), its folder and metadata."""

    number: int
    kind: str
    path: Path
    meta: dict

    def file(self, name: str) -> Path:
        return self.path / name


def sha256_file(path, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's content."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def input_hashes(paths: Mapping[str, Path]) -> dict[str, str]:
    """{label: "sha256:<hex>"} of the files that went into a result (missing files are marked so)."""
    out = {}
    for label, p in paths.items():
        p = Path(p)
        out[label] = f"sha256:{sha256_file(p)}" if p.is_file() else "missing"
    return out


@contextlib.contextmanager
def locked(out_dir: Path, timeout_s: float = 600.0) -> Iterator[None]:
    """Hold ``OUT/.lock`` (an exclusive flock) for the duration; waits for another run to finish first."""
    import time

    out_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(out_dir / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        start = time.monotonic()
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() - start > timeout_s:
                    raise InputError("another lasercal run holds the lock", path=str(out_dir / ".lock"),
                                     fix="wait for it to finish (or remove the lock file if no run is active)"
                                     ) from None
                time.sleep(0.05)
        yield
    finally:
        try:
            fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)


def versions(out_dir) -> list[Version]:
    """The kept versions of ``out_dir``, oldest first (unfinished temporary folders are ignored; a version whose
    version.yaml cannot be read is listed with ``meta == {"unreadable": why}``)."""
    root = Path(out_dir) / HISTORY
    if not root.is_dir():
        return []
    out = []
    for d in root.iterdir():
        if d.name.startswith(".") or not d.is_dir():
            continue
        number, _, kind = d.name.partition("-")
        if not number.isdigit() or not (d / VERSION_FILE).exists():
            continue
        try:
            meta = read_yaml(d / VERSION_FILE)
        except LasercalError as exc:
            meta = {"unreadable": str(exc)}
        out.append(Version(int(number), kind, d, meta))
    return sorted(out, key=lambda v: v.number)


def latest(out_dir, kind: str | None = None) -> Version | None:
    """The newest version (of ``kind`` when given), or None."""
    vs = [v for v in versions(out_dir) if kind is None or v.kind == kind]
    return vs[-1] if vs else None


def output_folder(calibration_path) -> Path | None:
    """The output folder (with a history) that a calibration file belongs to, or None: ``OUT`` for
    ``OUT/calibration.yaml`` (a link into ``OUT/current``: not followed, the folder is the link's own),
    ``OUT/current/calibration.yaml`` and ``OUT/history/NNNN-kind/calibration.yaml``."""
    given = Path(os.path.abspath(calibration_path)).parent
    if (given / HISTORY).is_dir():
        return given
    version = Path(os.path.realpath(calibration_path)).parent
    if version.parent.name == HISTORY and (version / VERSION_FILE).is_file():
        return version.parent.parent
    return None


def published_folder(out_dir) -> Path | None:
    """The folder of the published version (what ``OUT/current`` names), or None when nothing is published
    through ``current`` (an empty folder, or one laid out by an older lasercal: its files are at the top)."""
    link = Path(out_dir) / CURRENT
    if not link.is_symlink():
        return None
    target = Path(os.path.realpath(link))
    return target if target.is_dir() else None


def published_file(path) -> Path:
    """``path`` with symbolic links resolved: ``OUT/calibration.yaml`` -> the version folder's own file, so that a
    reader opening files beside it (the details) reads one version, whatever is published meanwhile."""
    return Path(os.path.realpath(path))


def check_out_dir(out_dir, need_bytes: int = 0, option: str = "--out") -> Path:
    """Check, before any work starts, that ``out_dir`` can take a new version; raise OutputError otherwise.

    Refused: a path that is a file (or whose ``history`` or ``current`` is not what lasercal makes), a folder (or,
    when it does not exist yet, its nearest existing parent) where a file cannot be created (read-only, no
    permission: tried, so it also holds for root and read-only mounts), and less free space than
    :data:`OUT_MIN_FREE_BYTES` + ``need_bytes``. Creates nothing.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputError("is a file, not a folder", path=str(out_dir), key=option,
                          fix="give a folder for the results (it is created if needed), or move the file away")
    for name, ok in ((HISTORY, lambda p: p.is_dir() and not p.is_symlink()), (CURRENT, lambda p: p.is_symlink())):
        p = out_dir / name
        if (p.exists() or p.is_symlink()) and not ok(p):
            raise OutputError(f"'{name}' in it is not lasercal's", path=str(p), key=option,
                              fix="give another folder, or move that entry away")
    probe_dir = out_dir
    while not probe_dir.exists():
        if probe_dir.parent == probe_dir:
            break
        probe_dir = probe_dir.parent
    if not probe_dir.is_dir():
        raise OutputError(f"{probe_dir} is a file, so the folder cannot be created", path=str(out_dir), key=option,
                          fix="give a folder path whose parents are folders")
    try:
        fd, probe = tempfile.mkstemp(dir=probe_dir, prefix=f".lasercal-probe.p{os.getpid()}.", suffix=".tmp")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise OutputError(f"cannot write in {probe_dir}: {e.strerror}", path=str(out_dir), key=option,
                          fix="give a folder you can write (check permissions, a read-only mount)") from None
    try:
        st = os.statvfs(probe_dir)
        free = st.f_bavail * st.f_frsize
    except OSError:
        free = None
    need = OUT_MIN_FREE_BYTES + int(need_bytes)
    if free is not None and free < need:
        raise OutputError(f"only {free / 1e6:.1f} MB free in {probe_dir}, a run needs about {need / 1e6:.0f} MB",
                          path=str(out_dir), key=option, fix="free some space or give a folder on another disk")
    return out_dir


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale(out_dir) -> list[str]:
    """Remove what killed runs left in ``out_dir``: unfinished version folders (``history/.tmp-*``, only ever
    present while the lock is held, so call this holding it) and temporary files whose writer is gone. Returns
    the names removed."""
    out_dir = Path(out_dir)
    removed = []
    root = out_dir / HISTORY
    if root.is_dir():
        for d in root.iterdir():
            if d.name.startswith(".tmp-") and d.is_dir() and not d.is_symlink():
                shutil.rmtree(d, ignore_errors=True)
                removed.append(f"{HISTORY}/{d.name}")
    now = time.time()
    for folder in (out_dir, root):
        if not folder.is_dir():
            continue
        for p in folder.iterdir():
            if not (p.name.startswith(".") and p.name.endswith(".tmp")) or (p.is_dir() and not p.is_symlink()):
                continue
            m = _TMP_FILE.match(p.name)
            try:
                stale = (not _pid_alive(int(m.group(1)))) if m else (now - p.lstat().st_mtime > STALE_UNKNOWN_S)
                if stale:
                    p.unlink()
                    removed.append(str(p.relative_to(out_dir)))
            except OSError:
                continue
    return removed


def _is_link_into_current(top: Path, name: str) -> bool:
    return top.is_symlink() and os.readlink(top) == f"{CURRENT}/{name}"


def _held_by_a_version(top: Path, name: str, have: list[Version]) -> bool:
    """Whether the regular file ``top`` is a copy of some version's ``name`` (an older lasercal published copies)."""
    try:
        digest = sha256_file(top)
    except OSError:
        return False
    return any((v.path / name).is_file() and sha256_file(v.path / name) == digest for v in reversed(have))


def _foreign(out_dir: Path, names: list[str], have: list[Version]) -> list[str]:
    """Published names in OUT that hold something no version holds (to be adopted before they are replaced)."""
    out = []
    for name in names:
        top = out_dir / name
        if not (top.exists() or top.is_symlink()) or _is_link_into_current(top, name):
            continue
        if top.is_dir() and not top.is_symlink():
            raise OutputError(f"'{name}' in it is a folder", path=str(top),
                              fix="move it away: lasercal publishes a file of that name there")
        if not top.is_file():
            continue  # a dangling link of someone else's: replacing it loses nothing
        if have and (name not in RESULT_NAMES or _held_by_a_version(top, name, have)):
            continue
        out.append(name)
    return out


def _write_version(root: Path, number: int, kind: str, files: Mapping[str, bytes | Path], record: dict,
                   make: Callable[[Path], None] | None = None) -> tuple[Path, list[str]]:
    """Assemble a version in ``root/.tmp-*`` (``make(folder)`` may add files), fsync it and rename it into place."""
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=root))
    try:
        for name, content in files.items():
            target = tmp / name
            target.parent.mkdir(parents=True, exist_ok=True)
            if isinstance(content, (bytes, bytearray)):
                target.write_bytes(content)
            else:
                shutil.copyfile(content, target)
        if make is not None:
            make(tmp)
        names = sorted(str(p.relative_to(tmp)) for p in tmp.rglob("*") if p.is_file())
        write_yaml_atomic(tmp / VERSION_FILE, {**record, "files": names})
        _fsync_tree(tmp)
        final = root / f"{number:04d}-{kind}"
        os.rename(tmp, final)  # atomic: the version appears complete or not at all
        _fsync_dir(root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(final, 0o777 & ~umask)
    return final, names


def _symlink_atomic(target: str, link: Path) -> None:
    """Make ``link`` a symbolic link to ``target``, replacing whatever is there in one rename."""
    tmp = link.parent / f".{link.name}.p{os.getpid()}.{os.urandom(4).hex()}.tmp"
    os.symlink(target, tmp)
    try:
        os.replace(tmp, link)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _publish(out_dir: Path, final: Path, names: list[str]) -> None:
    """Link every published name through ``current`` (first: each still shows the old version), then switch
    ``current`` to the new version in one rename: all names change at once."""
    for name in names:
        top = out_dir / name
        if not _is_link_into_current(top, name):
            _symlink_atomic(f"{CURRENT}/{name}", top)
    _symlink_atomic(f"{HISTORY}/{final.name}", out_dir / CURRENT)
    _fsync_dir(out_dir)


def _record(number: int, kind: str, meta: Mapping) -> dict:
    return {"schema_version": 1, "version": number, "kind": kind,
            "time": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds").replace("+00:00", "Z"),
            **dict(meta)}


def _output_error(out_dir: Path, e: OSError) -> OutputError:
    full = e.errno in (errno.ENOSPC, errno.EDQUOT)
    return OutputError(f"cannot write a new version: {e.strerror}", path=str(out_dir),
                       fix=("free some space and run again" if full else "check the folder's permissions")
                       + "; nothing was published (the previous results are intact)")


def add_version(out_dir, kind: str, files: Mapping[str, bytes | Path], meta: Mapping,
                current: Mapping[str, str] | None = None, publish: tuple[str, ...] | list[str] | None = None,
                make: Callable[[Path], None] | None = None) -> Version:
    """Keep a new version of ``kind`` in ``out_dir`` and return it; optionally publish it.

    files : {file name: bytes, or a path whose content is copied} — the version's content
    meta : recorded in version.yaml with the time, kind and number (e.g. command, input hashes, summary)
    publish : names of the version's files to publish at the top of OUT (links through ``OUT/current``, switched
        together); ``current`` ({version name: top name}, the names equal) is the older spelling of the same
    make : ``make(folder)`` adds files to the version while it is assembled (e.g. the report drawn from the
        calibration in ``folder``); an exception in it drops the version

    A file at a published name that no version holds (a result lasercal did not write) is first kept as an
    ``adopted`` version. Raises OutputError (nothing published, the previous results intact) when the folder
    cannot be written or the disk is full.
    """
    out_dir = Path(out_dir)
    names = list(publish or [])
    for name, top in (current or {}).items():
        if name != top:
            raise ValueError(f"current={{{name!r}: {top!r}}}: a published file keeps its version's name")
        names.append(name)
    root = out_dir / HISTORY
    check_out_dir(out_dir)
    try:
        with locked(out_dir):
            clean_stale(out_dir)
            root.mkdir(parents=True, exist_ok=True)
            have = versions(out_dir)
            foreign = _foreign(out_dir, names, have) if names else []
            if foreign:
                number = (have[-1].number + 1) if have else 0
                adopted = {n: out_dir / n for n in foreign}
                _write_version(root, number, ADOPTED, adopted, _record(number, ADOPTED, {
                    "note": "found in the output folder, not written by lasercal's history; kept here before a "
                            "new version was published over it"}))
                have = versions(out_dir)
            number = (have[-1].number + 1) if have else 1
            record = _record(number, kind, meta)
            final, written = _write_version(root, number, kind, files, record, make)
            if names:
                _publish(out_dir, final, names)
            return Version(number, kind, final, {**record, "files": written})
    except OSError as e:
        raise _output_error(out_dir, e) from None


def _fsync_tree(root: Path) -> None:
    for dirpath, _, names in os.walk(root):
        for n in names:
            fd = os.open(os.path.join(dirpath, n), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        _fsync_dir(Path(dirpath))


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
