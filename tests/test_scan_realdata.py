"""Real E57 files, read in place from ../shared/realdata (never copied into the repository): the fast reader keeps
their point counts, grids and values, and builds their grid images while reading.

The folder is found at ``$LASERCAL_REALDATA`` or ``../shared/realdata`` from the project root; each test skips,
naming the folder, when it is absent (a user's own clone).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from lasercal.scan.read import read_scan

ROOT = Path(__file__).resolve().parents[1]


def realdata(folder: str) -> Path:
    """The real-data folder ``folder``, or skip naming it (a small local helper; the suite's shared one may replace
    it)."""
    base = Path(os.environ.get("LASERCAL_REALDATA", ROOT.parent / "shared" / "realdata"))
    path = base / folder
    if not path.is_dir():
        pytest.skip(f"real data folder {path} is absent (set LASERCAL_REALDATA or add ../shared/realdata)")
    return path


def test_pump_scan_counts_grid_and_images():
    path = realdata("e57_pump") / "pumpAVisualReferenceImage.e57"
    scan = read_scan(path)
    assert scan.n_points == 155_201
    part = scan.parts[0]
    assert part.grid == (1074, 345)
    images = part.images
    assert images is not None and images.shape == (1074, 345)
    valid = images.index >= 0
    assert int(np.count_nonzero(valid)) == 155_201
    # the images hold exactly the points: index -> the point in its cell, range from the scanner, intensity
    k = images.index[valid]
    np.testing.assert_array_equal(np.sort(k), np.arange(155_201))
    rows, cols = np.nonzero(valid)
    np.testing.assert_array_equal(part.row[k], rows)
    np.testing.assert_array_equal(part.col[k], cols)
    np.testing.assert_allclose(images.range_m[valid], np.linalg.norm(scan.points[k], axis=1), rtol=1e-6)
    np.testing.assert_allclose(images.intensity[valid], scan.intensity[k], atol=1e-6)
    assert np.all(np.isnan(images.range_m[~valid]))


def test_pump_scan_equals_pye57s_own_reader():
    import pye57

    path = realdata("e57_pump") / "pumpAVisualReferenceImage.e57"
    ref = pye57.E57(str(path)).read_scan(0, intensity=True, colors=True, row_column=True)
    scan = read_scan(path)
    for k, axis in enumerate("XYZ"):
        np.testing.assert_array_equal(scan.points[:, k], ref[f"cartesian{axis}"])
    np.testing.assert_array_equal(scan.parts[0].row, ref["rowIndex"])
    np.testing.assert_array_equal(scan.parts[0].col, ref["columnIndex"])
    np.testing.assert_allclose(scan.intensity, ref["intensity"], atol=1e-6)


@pytest.mark.parametrize("relpath, n_points", [
    ("reference/bunnyDouble.e57", 30_571),
    ("reference/bunnyInt32.e57", 30_571),
    ("self/ColouredCubeFloat.e57", 7_680),
    ("3rdParty/las2e57/ColourRepresentation.e57", 153),
])
def test_libe57format_files_keep_their_counts(relpath, n_points):
    scan = read_scan(realdata("e57_libe57format_testdata") / relpath)
    assert scan.n_points == n_points
    assert scan.parts[0].grid is None and scan.parts[0].images is None


def test_scan_info_json_on_the_pump_scan(capsys):
    import json

    from lasercal.cli import main

    path = realdata("e57_pump") / "pumpAVisualReferenceImage.e57"
    assert main(["scan-info", str(path), "--json"]) == 0
    out = capsys.readouterr()
    doc = json.loads(out.out)
    assert doc["points"] == 155_201 and doc["scans"][0]["grid"] == [1074, 345]
    assert out.err == ""  # no progress bar with --json


def test_pump_scan_pipes_give_no_sphere():
    """The pump's pipes are not spheres: before the 3D isolation test ran on organised scans, three 145 mm spheres
    were found on them (rms 6-7 mm, two 13 cm apart on one vertical pipe, closer than a diameter). Every fit that
    passes the residual test is turned down as a surface that goes on past it."""
    from lasercal.scan.targets import DetectReport, detect_targets

    scan = read_scan(realdata("e57_pump") / "pumpAVisualReferenceImage.e57")
    report = DetectReport()
    found = detect_targets(scan, {"kind": "sphere", "diameter_m": 0.145}, report=report)
    assert found == [], [(f.center, f.n_points, f.rms_m) for f in found]
    isolated = [r for r in report.rejections if r.test == "isolation"]
    assert len(isolated) >= 3, [r.line() for r in report.rejections]
