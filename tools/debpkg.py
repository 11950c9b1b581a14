"""Debian packages the export tests read back with: find the tool, or install its package with apt.

    .venv/bin/python tools/debpkg.py check_urdf mrcal camera_calibration_parsers   # find or install; times

The consumers of lasercal's exports that Debian packages (and PyPI does not, or not for the system's Python):

- ``check_urdf``: urdfdom's URDF checker (package ``liburdfdom-tools``);
- ``mrcal``: mrcal's Python module for the system Python ``/usr/bin/python3`` (``python3-mrcal``);
- ``camera_calibration_parsers``: ROS's camera_info reader for the system Python
  (``python3-camera-calibration-parsers``).

:func:`ensure` returns ``(what, install_seconds)`` (``what``: the tool's path, or the interpreter that imports the
module); when it is missing and cannot be installed (not root, no apt-get, apt failed, the package has no
candidate) it raises :class:`PackageUnavailable` with the reason, for ``pytest.skip``. Like tools/browser.py, it runs
``apt-get update`` only when the package is not found in the current lists.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass

SYSTEM_PYTHON = "/usr/bin/python3"


class PackageUnavailable(RuntimeError):
    """The tool is missing and its Debian package could not be installed; the message says why."""


@dataclass(frozen=True)
class Tool:
    package: str
    executable: str | None = None     # found on PATH
    module: str | None = None         # imported by the system Python


TOOLS = {"check_urdf": Tool("liburdfdom-tools", executable="check_urdf"),
         "mrcal": Tool("python3-mrcal", module="mrcal"),
         "camera_calibration_parsers": Tool("python3-camera-calibration-parsers",
                                            module="camera_calibration_parsers")}


def find(name: str) -> str | None:
    """The tool's path (or the system Python that imports the module), or None."""
    tool = TOOLS[name]
    if tool.executable:
        return shutil.which(tool.executable)
    if not os.path.exists(SYSTEM_PYTHON):
        return None
    r = subprocess.run([SYSTEM_PYTHON, "-c", f"import {tool.module}"], capture_output=True, text=True, timeout=120)
    return SYSTEM_PYTHON if r.returncode == 0 else None


def _apt(args: list[str], timeout_s: float) -> subprocess.CompletedProcess:
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    return subprocess.run(["apt-get", *args], capture_output=True, text=True, timeout=timeout_s, env=env)


def _last_line(text: str) -> str:
    lines = [line for line in (text or "").strip().splitlines() if line.strip()]
    return lines[-1] if lines else "(no output)"


def ensure(name: str, install: bool = True, timeout_s: float = 1800.0) -> tuple[str, float]:
    """``(path, install_seconds)`` of tool ``name`` (a key of :data:`TOOLS`); installs its package when missing."""
    found = find(name)
    if found:
        return found, 0.0
    package = TOOLS[name].package
    if not install:
        raise PackageUnavailable(f"{name} is not installed (install it with: apt-get install -y {package})")
    if shutil.which("apt-get") is None:
        raise PackageUnavailable(f"{name} is not installed and there is no apt-get to install {package} with")
    if os.geteuid() != 0:
        raise PackageUnavailable(f"{name} is not installed and installing it needs root "
                                 f"(run: sudo apt-get install -y {package})")
    t0 = time.monotonic()
    try:
        r = _apt(["install", "-y", "--no-install-recommends", package], timeout_s)
        if r.returncode != 0 and ("Unable to locate package" in r.stderr or "has no installation candidate"
                                  in r.stderr):
            u = _apt(["update"], timeout_s)
            if u.returncode != 0:
                raise PackageUnavailable(f"apt-get update failed: {_last_line(u.stderr)}")
            r = _apt(["install", "-y", "--no-install-recommends", package], timeout_s)
    except subprocess.TimeoutExpired:
        raise PackageUnavailable(f"apt-get install {package} took more than {timeout_s:.0f} s") from None
    if r.returncode != 0:
        raise PackageUnavailable(f"apt-get install -y {package} failed: {_last_line(r.stderr or r.stdout)}")
    found = find(name)
    if not found:
        raise PackageUnavailable(f"apt-get installed {package} but {name} is still not usable")
    return found, time.monotonic() - t0


def main(argv=None) -> int:
    names = list(sys.argv[1:] if argv is None else argv) or list(TOOLS)
    status = 0
    for name in names:
        try:
            path, seconds = ensure(name)
            print(f"{name}: {path} ({'installed in %.0f s' % seconds if seconds else 'already there'})")
        except PackageUnavailable as exc:
            print(f"{name}: unavailable: {exc}", file=sys.stderr)
            status = 1
    return status


if __name__ == "__main__":
    sys.exit(main())
