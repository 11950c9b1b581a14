"""lasercal doctor: what this installation has: Python, lasercal and its libraries' versions, and which optional
consumers of lasercal's files are present (the report's browser, the export checkers, ROS 2).

Optional consumers: chromium (report screenshots, tests), mrcal (Debian python3-mrcal, reads --format mrcal),
check_urdf (Debian liburdfdom-tools, checks --format urdf), xacro (expands --format xacro), ros2 (runs the
--format ros2 / tf2 launch files), camera_calibration_parsers (ROS's camera_info reader). Missing ones say how to
install them. With --json prints one object. Exit 0, or 1 when a required library is missing.
"""

from __future__ import annotations

import argparse

REQUIRED = ("numpy", "scipy", "opencv-python-headless", "open3d-cpu|open3d", "pycolmap", "cvxpy", "pyyaml", "pye57",
            "laspy", "matplotlib", "threadpoolctl", "starlette", "uvicorn", "shtab")
"""lasercal's dependencies (pyproject.toml), by distribution name; ``a|b``: either."""
OPTIONAL_PYTHON = ("yourdfpy", "xacro", "playwright", "pytest", "ruff")
"""Python packages of the test extra that also help a user (URDF and xacro readers)."""


def register(sub) -> None:
    p = sub.add_parser("doctor", help="installed versions and which optional consumers are present",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=run)


def _version(dist: str) -> str | None:
    from importlib import metadata

    for name in dist.split("|"):
        try:
            return f"{metadata.version(name)}" + (f" ({name})" if "|" in dist else "")
        except metadata.PackageNotFoundError:
            continue
    return None


def _system_python_has(module: str) -> str | None:
    """Version of ``module`` in the system Python /usr/bin/python3 (Debian's python3-* packages), or None."""
    import os
    import subprocess

    if not os.path.exists("/usr/bin/python3"):
        return None
    code = (f"import importlib, sys\nm = importlib.import_module({module!r})\n"
            f"print(getattr(m, '__version__', 'present'))")
    try:
        r = subprocess.run(["/usr/bin/python3", "-c", code], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return r.stdout.strip() or "present" if r.returncode == 0 else None


def _debian_version(package: str) -> str | None:
    import shutil
    import subprocess

    if shutil.which("dpkg-query") is None:
        return None
    r = subprocess.run(["dpkg-query", "-W", "-f=${Status} ${Version}", package], capture_output=True, text=True)
    parts = r.stdout.split()
    return parts[-1] if r.returncode == 0 and "installed" in parts else None


def consumers() -> dict:
    """``{name: {"present": bool, "where": str | None, "version": str | None, "install": str}}``."""
    import importlib.util
    import shutil

    out = {}

    def add(name, where, version, install):
        out[name] = {"present": where is not None, "where": where, "version": version, "install": install}

    chromium = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome")
                     if shutil.which(n)), None)
    add("chromium", chromium, _debian_version("chromium") if chromium else None, "apt-get install -y chromium")
    mrcal = _system_python_has("mrcal")
    add("mrcal", "/usr/bin/python3" if mrcal else None, _debian_version("python3-mrcal") or mrcal,
        "apt-get install -y python3-mrcal (for the system python3)")
    check = shutil.which("check_urdf")
    add("check_urdf", check, _debian_version("liburdfdom-tools") if check else None,
        "apt-get install -y liburdfdom-tools")
    xacro = shutil.which("xacro") or (importlib.util.find_spec("xacro") and "python module xacro")
    add("xacro", xacro or None, _version("xacro"), "pip install xacro")
    ros2 = shutil.which("ros2")
    add("ros2", ros2, None, "a ROS 2 distribution (docs.ros.org); source its setup script")
    ccp = _system_python_has("camera_calibration_parsers")
    add("camera_calibration_parsers", "/usr/bin/python3" if ccp else None,
        _debian_version("python3-camera-calibration-parsers"), "apt-get install -y python3-camera-calibration-parsers")
    return out


def report() -> dict:
    import platform
    import sys

    from .. import __version__

    return {"lasercal": __version__, "python": {"version": platform.python_version(), "executable": sys.executable},
            "platform": platform.platform(),
            "libraries": {d.split("|")[0]: _version(d) for d in REQUIRED},
            "optional_python": {d: _version(d) for d in OPTIONAL_PYTHON},
            "consumers": consumers()}


def run(args) -> int:
    import json

    r = report()
    missing = [k for k, v in r["libraries"].items() if v is None]
    if args.json:
        print(json.dumps(r, indent=1))
        return 1 if missing else 0
    print(f"lasercal {r['lasercal']} on Python {r['python']['version']} ({r['python']['executable']})")
    print(f"platform {r['platform']}")
    print("libraries:")
    for k, v in r["libraries"].items():
        print(f"  {k:<24} {v or 'MISSING (pip install -e . installs it)'}")
    for k, v in r["optional_python"].items():
        print(f"  {k:<24} {v or 'not installed (optional)'}")
    print("optional consumers of lasercal's files:")
    for k, c in r["consumers"].items():
        state = (f"present: {c['where']}" + (f" ({c['version']})" if c["version"] else "")) if c["present"] \
            else f"missing: {c['install']}"
        print(f"  {k:<27} {state}")
    return 1 if missing else 0
