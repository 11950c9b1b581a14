"""What every test module shares: the real-data folders and the test lanes.

Real data (public files from other projects: E57 scans, thermal and visible board images) is never copied into this
repository. It is read in place from ``../shared/realdata`` beside the project root (the layout of CI and of the
development worktrees), or from the folder the environment variable ``LASERCAL_REALDATA`` names. A test asks for a
folder through the ``realdata`` fixture::

    def test_pump(realdata):
        scan = read_scan(realdata("e57_pump") / "pumpAVisualReferenceImage.e57")

and is skipped, naming the folder and where it was looked for, when the folder is absent (a user's own clone).

Lanes: ``make test`` runs everything (what CI runs); ``make test-fast`` leaves out the tests marked
``@pytest.mark.slow`` (``pytest -m "not slow"``), for the edit-run loop. Both run on two workers (pytest-xdist,
``-n 2 --dist loadgroup``); each test module stays on one worker (its module-scoped fixtures are built once), and the
modules that read the calibrated demo (tests/demo_output.py) share one worker, so that it is calibrated once.
Mark a test slow when it takes more than a few seconds on a loaded 2-core machine (``pytest --durations=30`` lists
them); the fast lane stays under 2 minutes.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REALDATA_ENV = "LASERCAL_REALDATA"
"""Environment variable naming the real-data folder when it is not ``../shared/realdata`` from the project root."""

PROJECT_ROOT = Path(__file__).resolve().parents[1]


def realdata_root() -> Path:
    """The real-data folder: ``$LASERCAL_REALDATA`` if set, else ``<project root>/../shared/realdata``."""
    env = os.environ.get(REALDATA_ENV)
    if env:
        return Path(env).expanduser()
    return PROJECT_ROOT.parent / "shared" / "realdata"


def realdata_dir(name: str) -> Path:
    """``<real-data folder>/<name>``; skips the calling test, naming the folder, when it is not there."""
    path = realdata_root() / name
    if not path.is_dir():
        pytest.skip(f"real data folder '{name}' not found at {path} (set {REALDATA_ENV} to the folder that holds "
                    f"it, or check out ../shared beside the project)")
    return path


DEMO_GROUP = "demo_output"
"""The xdist group of the modules that call ``demo_output.calibrated_demo`` (one calibration per worker)."""


def pytest_collection_modifyitems(config, items):
    """Put each test in its module's xdist group (the calibrated-demo modules in one), for ``--dist loadgroup``."""
    uses_demo: dict[Path, bool] = {}
    for item in items:
        path = Path(str(item.fspath))
        if path not in uses_demo:
            uses_demo[path] = path.is_file() and "calibrated_demo" in path.read_text(encoding="utf-8")
        item.add_marker(pytest.mark.xdist_group(DEMO_GROUP if uses_demo[path] else path.stem))


@pytest.fixture(scope="session")
def realdata():
    """``realdata(name) -> Path`` of one real-data folder (see the module docstring); skips when it is absent."""
    return realdata_dir
