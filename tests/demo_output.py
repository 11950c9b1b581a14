"""The bundled demo session calibrated once per test session: a REAL ``lasercal calibrate`` output folder (report
included), shared by the tests that read one (test_calibrate, test_report, test_details, test_history_cli).

    from demo_output import calibrated_demo, copy_output
    out = calibrated_demo(tmp_path_factory)         # shared: never modify it
    mine = copy_output(out, tmp_path / "out")       # its files (no history), to change or to add versions to

Import it as ``demo_output`` (the tests folder is on sys.path), never as ``tests.demo_output``: one module, one
calibration per pytest process.
"""

from __future__ import annotations

import shutil
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "scans" / "roaz2_demo"
OUTPUT_FILES = ("calibration.yaml", "calibration_details.json", "calibration.log", "report.html", "report.png")

_CACHE: dict = {}


def calibrated_demo(tmp_path_factory) -> Path:
    """OUT of ``lasercal calibrate scans/roaz2_demo --out OUT --quiet`` (run on the first call of the session)."""
    if "out" not in _CACHE:
        from lasercal.cli import main

        out = tmp_path_factory.mktemp("demo_calibrated") / "out"
        assert main(["calibrate", str(DEMO), "--out", str(out), "--quiet"]) == 0
        _CACHE["out"] = out
    return _CACHE["out"]


def copy_output(src: Path, dst: Path, names=OUTPUT_FILES) -> Path:
    """Copy the named files of an output folder (those that exist) into ``dst`` (created); returns ``dst``."""
    dst = Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    for name in names:
        if (Path(src) / name).is_file():
            shutil.copy2(Path(src) / name, dst / name)
    return dst
