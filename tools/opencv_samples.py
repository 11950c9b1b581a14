"""OpenCV's own calibration sample images (left01..left14.jpg, a 9x6 chessboard): find them, or fetch them.

    .venv/bin/python tools/opencv_samples.py            # prints the folder holding left01.jpg .. left14.jpg

They are the images behind OpenCV's camera calibration tutorial, shipped by Debian's ``opencv-doc`` package under
``/usr/share/doc/opencv-doc/examples/data/``. :func:`ensure_opencv_samples` looks there (the package installed), then
in a cache folder, and otherwise runs ``apt-get download opencv-doc`` (no root needed, ~96 MB) into the cache and
unpacks only the sample images with ``dpkg-deb``; the images are never copied into this repository. When none of
that works, :class:`SamplesUnavailable` carries the reason (for ``pytest.skip``).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

INSTALLED = Path("/usr/share/doc/opencv-doc/examples/data")
NAMES = tuple(f"left{k:02d}.jpg" for k in (1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14))
"""The 13 views of the tutorial (there is no left10.jpg)."""

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's lasercal, not the one the venv's editable install points at

TUTORIAL_CAMERA = {"fx": 535.9, "cx": 342.3, "cy": 235.6}
"""The tutorial's published values (OpenCV's calibration tutorial on these 13 views)."""


class SamplesUnavailable(RuntimeError):
    """The sample images are not installed and could not be fetched; the message says why."""


def cache_dir() -> Path:
    """Where fetched samples are kept: $LASERCAL_CACHE or ~/.cache/lasercal, subfolder opencv-samples."""
    root = Path(os.environ.get("LASERCAL_CACHE") or Path.home() / ".cache" / "lasercal")
    return root / "opencv-samples"


def _complete(folder: Path) -> bool:
    return all((folder / n).is_file() for n in NAMES)


def ensure_opencv_samples(timeout_s: float = 600.0) -> Path:
    """The folder holding the 13 sample views (see the module docstring); raises :class:`SamplesUnavailable`."""
    if _complete(INSTALLED):
        return INSTALLED
    cache = cache_dir()
    if _complete(cache):
        return cache
    if shutil.which("apt-get") is None or shutil.which("dpkg-deb") is None:
        raise SamplesUnavailable("OpenCV's sample images are not installed (Debian package opencv-doc) and there is "
                                 "no apt-get / dpkg-deb to fetch them")
    cache.mkdir(parents=True, exist_ok=True)
    # Test workers (pytest -n 2) may ask at once: one fetches, the others wait and then find the files.
    from lasercal.errors import InputError
    from lasercal.model.history import locked

    try:
        return _fetch_locked(cache, timeout_s, locked)
    except InputError as e:
        raise SamplesUnavailable(f"another process has been fetching opencv-doc for too long ({e})") from None


def _fetch_locked(cache: Path, timeout_s: float, locked) -> Path:
    """Fetch the samples into ``cache`` holding its lock (another process may have fetched them meanwhile)."""
    with locked(cache, timeout_s=2 * timeout_s):
        if _complete(cache):
            return cache
        with tempfile.TemporaryDirectory(dir=cache) as tmp:
            try:
                r = subprocess.run(["apt-get", "download", "opencv-doc"], cwd=tmp, capture_output=True, text=True,
                                   timeout=timeout_s)
            except subprocess.TimeoutExpired:
                raise SamplesUnavailable(f"apt-get download opencv-doc took more than {timeout_s:.0f} s") from None
            debs = sorted(Path(tmp).glob("opencv-doc_*.deb"))
            if r.returncode != 0 or not debs:
                last = (r.stderr or r.stdout).strip().splitlines()
                raise SamplesUnavailable("apt-get download opencv-doc failed: " + (last[-1] if last else "no package")
                                         + " (run apt-get update, or install opencv-doc)")
            tar_path = Path(tmp) / "data.tar"
            with open(tar_path, "wb") as f:
                x = subprocess.run(["dpkg-deb", "--fsys-tarfile", str(debs[0])], stdout=f, timeout=timeout_s)
            if x.returncode != 0:
                raise SamplesUnavailable(f"dpkg-deb could not unpack {debs[0].name}")
            with tarfile.open(tar_path) as tar:
                for member in tar.getmembers():
                    name = Path(member.name).name
                    if name in NAMES and member.isfile() and "examples/data" in member.name:
                        data = tar.extractfile(member).read()
                        part = cache / (name + ".part")
                        part.write_bytes(data)
                        part.replace(cache / name)
    if not _complete(cache):
        raise SamplesUnavailable(f"opencv-doc did not hold all of {', '.join(NAMES)}")
    return cache


def main() -> int:
    try:
        print(ensure_opencv_samples())
    except SamplesUnavailable as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
