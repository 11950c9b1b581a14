"""The output folder's history: every calibration and check kept as a version, nothing ever overwritten.

Layout of an output folder ``OUT``::

    OUT/calibration.yaml            the newest calibration (a copy of its version's file, replaced atomically)
    OUT/history/0001-calibrate/     one folder per version, never modified once it exists:
        version.yaml                time, kind, command, lasercal version, input hashes, summary
        calibration.yaml, ...       the files of that version (calibration, check result, log, report)
    OUT/.lock                       taken (flock) while a version is being added

A version is assembled in ``OUT/history/.tmp-*`` and renamed into place in one step, so a writer killed at any moment
leaves either the complete new version or none (the previous ones are untouched); the lock makes two runs on the
same folder take turns instead of picking the same number.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import hashlib
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Mapping

from ..errors import InputError
from .yamlio import read_yaml, write_bytes_atomic, write_yaml_atomic

HISTORY = "history"
VERSION_FILE = "version.yaml"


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
    """The kept versions of ``out_dir``, oldest first (unfinished temporary folders are ignored)."""
    root = Path(out_dir) / HISTORY
    if not root.is_dir():
        return []
    out = []
    for d in root.iterdir():
        if d.name.startswith(".") or not d.is_dir():
            continue
        number, _, kind = d.name.partition("-")
        if not number.isdigit() or not (d / VERSION_FILE).is_file():
            continue
        out.append(Version(int(number), kind, d, read_yaml(d / VERSION_FILE)))
    return sorted(out, key=lambda v: v.number)


def latest(out_dir, kind: str | None = None) -> Version | None:
    """The newest version (of ``kind`` when given), or None."""
    vs = [v for v in versions(out_dir) if kind is None or v.kind == kind]
    return vs[-1] if vs else None


def add_version(out_dir, kind: str, files: Mapping[str, bytes | Path], meta: Mapping,
                current: Mapping[str, str] | None = None) -> Version:
    """Keep a new version of ``kind`` in ``out_dir`` and return it.

    files : {file name: bytes, or a path whose content is copied} — the version's content
    meta : recorded in version.yaml with the time, kind and number (e.g. command, input hashes, summary)
    current : {version file name: name in OUT} to also publish at the top of OUT (atomically replaced), e.g.
        {"calibration.yaml": "calibration.yaml"}
    """
    out_dir = Path(out_dir)
    root = out_dir / HISTORY
    with locked(out_dir):
        root.mkdir(parents=True, exist_ok=True)
        have = versions(out_dir)
        number = (have[-1].number + 1) if have else 1
        tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=root))
        try:
            for name, content in files.items():
                target = tmp / name
                target.parent.mkdir(parents=True, exist_ok=True)
                if isinstance(content, (bytes, bytearray)):
                    target.write_bytes(content)
                else:
                    shutil.copyfile(content, target)
            record = {"schema_version": 1, "version": number, "kind": kind,
                      "time": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds").replace("+00:00", "Z"),
                      **dict(meta), "files": sorted(files)}
            write_yaml_atomic(tmp / VERSION_FILE, record)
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
        for name, top in (current or {}).items():
            write_bytes_atomic(out_dir / top, (final / name).read_bytes())
        return Version(number, kind, final, record)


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
