"""lasercal intrinsics and stereo on real images nobody here made, against references computed elsewhere.

Real data is read in place from ../shared/realdata (or the folder $LASERCAL_REALDATA names) through the
``realdata`` fixture of tests/conftest.py, never copied into the repository; a test whose folder is absent is
skipped, naming it. OpenCV's own sample views come from Debian's
opencv-doc package, fetched at run time by tools/opencv_samples.py (skipped with the reason when that fails).

- thermal_board_czha626: 47 real 8-bit LWIR views (6x5 inner corners, 0.1 m): all 47 used, and fx fy cx cy within
  2 of our reported sigmas of an independent OpenCV run made in the test (findChessboardCornersSB +
  calibrateCameraExtended, as the folder's README describes).
- visible_mono_boofcv / visible_stereo_boofcv: BoofCV's reference calibrations (2 radial terms, no tangential: the
  same model here with --zero-tangent --fix-k3): focal lengths within 0.5 %, principal points within 2 px, the stereo
  baseline within 0.5 mm.
- OpenCV's 13 sample views: all 13 used. The tutorial's published values (fx 535.9, cx 342.3, cy 235.6) come from
  cornerSubPix with an 11 px half-window, which on these views reaches neighbouring corners (two views at 1.2 and
  0.46 px RMS); the test reproduces them with that procedure, and compares lasercal with the same OpenCV pipeline
  using a half-window that fits the squares (5 px), within 1 px.
- A sub-board spec on a real set is exit 2 with the reason.
"""

from __future__ import annotations

import contextlib
import io
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from lasercal.cli import main

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
import opencv_samples  # noqa: E402  (tools/opencv_samples.py)

pytestmark = pytest.mark.slow


def _cli_json(argv) -> tuple[int, dict | None, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    text = out.getvalue().strip()
    return rc, (json.loads(text) if text.startswith("{") else None), err.getvalue()


def _opencv_calibration(corners, pattern, square_m, size, flags=0):
    obj = np.zeros((pattern[0] * pattern[1], 3), np.float32)
    obj[:, :2] = np.mgrid[0:pattern[0], 0:pattern[1]].T.reshape(-1, 2) * square_m
    rms, K, D, _, _, std, _, per_view = cv2.calibrateCameraExtended(
        [obj] * len(corners), [c.astype(np.float32).reshape(-1, 1, 2) for c in corners], size, None, None,
        flags=flags)
    return rms, K, std.ravel(), per_view.ravel()


def _camera_values(info: dict) -> dict:
    K = np.array(info["camera_matrix"]["data"]).reshape(3, 3)
    return {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}


# --- real LWIR board ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def thermal_json(tmp_path_factory, realdata):
    images = realdata("thermal_board_czha626") / "images"
    out = tmp_path_factory.mktemp("thermal") / "thermal.yaml"
    rc, res, err = _cli_json(["intrinsics", str(images), "--board", "chessboard:6x5:0.1", "--out", str(out),
                              "--thermal", "--json", "--quiet"])
    assert rc == 0, err
    return res, images


def test_thermal_all_views_within_two_sigma_of_opencv(thermal_json):
    res, images = thermal_json
    files = sorted(images.glob("*.jpg"))
    assert len(files) == 47
    corners = []
    for f in files:
        ok, c = cv2.findChessboardCornersSB(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), (6, 5))
        assert ok, f
        corners.append(c.reshape(-1, 2))
    rms, K, std, _ = _opencv_calibration(corners, (6, 5), 0.1, (640, 480))
    ours = _camera_values(res["camera_info"])
    ref = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
    print(f"thermal: {res['n_views']} views, RMS {res['rms_px']:.3f} px (OpenCV {rms:.3f}); "
          + ", ".join(f"{k} {ours[k]:.2f} ± {res['std'][k]:.2f} (OpenCV {ref[k]:.2f} ± {s:.2f})"
                      for k, s in zip(ref, std[:4])) + f"; {res['sigma_note']}")
    assert res["n_views"] == 47 and not res["rejected"]
    assert res["plausible"]
    for k in ref:
        assert abs(ours[k] - ref[k]) <= 2 * res["std"][k], k
    assert res["rms_px"] < 1.2 * rms


def test_sub_board_spec_on_real_thermal_is_exit_2(tmp_path, realdata):
    images = sorted((realdata("thermal_board_czha626") / "images").glob("*.jpg"))[:6]
    out = tmp_path / "c.yaml"
    rc, _, err = _cli_json(["intrinsics", *map(str, images), "--board", "chessboard:5x4:0.1", "--out", str(out),
                            "--thermal", "--quiet"])
    print(err)
    assert rc == 2 and err.startswith("error: ") and len(err.strip().splitlines()) == 1
    assert "fewer inner corners than the board has" in err
    assert not out.exists()


# --- BoofCV reference calibrations ---------------------------------------------------------------------------------

def _boofcv_pinhole(doc) -> dict:
    p = doc["pinhole"]
    return {"fx": p["fx"], "fy": p["fy"], "cx": p["cx"], "cy": p["cy"]}


def _within_reference(ours: dict, ref: dict, label: str):
    for k in ("fx", "fy"):
        rel = ours[k] / ref[k] - 1
        print(f"{label} {k}: {ours[k]:.2f} vs BoofCV {ref[k]:.2f} ({100 * rel:+.2f} %)")
        assert abs(rel) <= 0.005, (label, k)
    for k in ("cx", "cy"):
        print(f"{label} {k}: {ours[k]:.2f} vs BoofCV {ref[k]:.2f} ({ours[k] - ref[k]:+.2f} px)")
        assert abs(ours[k] - ref[k]) <= 2.0, (label, k)


def test_boofcv_mono_against_reference(tmp_path, realdata):
    folder = realdata("visible_mono_boofcv") / "chess"
    ref = _boofcv_pinhole(yaml.safe_load((folder / "intrinsic.yaml").read_text()))
    rc, res, err = _cli_json(["intrinsics", str(folder), "--board", "chessboard:4x6:0.03", "--out",
                              str(tmp_path / "mono.yaml"), "--zero-tangent", "--fix-k3", "--json", "--quiet"])
    assert rc == 0, err
    assert res["n_views"] == 13
    _within_reference(_camera_values(res["camera_info"]), ref, "mono")


def test_boofcv_stereo_against_reference(tmp_path, realdata):
    folder = realdata("visible_stereo_boofcv")
    doc = yaml.safe_load((folder / "stereo.yaml").read_text())
    t = doc["rightToLeft"]
    baseline_ref_m = float(np.linalg.norm([t["x"], t["y"], t["z"]])) / 1000.0
    images = folder / "images"
    rc, res, err = _cli_json(["stereo", "--left", *map(str, sorted(images.glob("left*.jpg"))),
                              "--right", *map(str, sorted(images.glob("right*.jpg"))), "--board",
                              "chessboard:4x6:0.03", "--out", str(tmp_path / "st"), "--zero-tangent", "--fix-k3",
                              "--json", "--quiet"])
    assert rc == 0, err
    print(f"stereo: baseline {1000 * res['baseline_m']:.2f} ± {1000 * res['sigma']['baseline_m']:.2f} mm, "
          f"BoofCV {1000 * baseline_ref_m:.2f} mm; {len(res['pairs'])} pairs, relabelled {res['relabelled']}")
    assert len(res["pairs"]) == 11 and res["plausible"]
    assert abs(res["baseline_m"] - baseline_ref_m) <= 0.0005
    _within_reference(_camera_values(res["left"]["camera_info"]), _boofcv_pinhole(doc["left"]), "left")
    _within_reference(_camera_values(res["right"]["camera_info"]), _boofcv_pinhole(doc["right"]), "right")
    # the outputs: ROS stereo camera_info with the rectification, OpenCV's stereo FileStorage
    left = yaml.safe_load((tmp_path / "st" / "left.yaml").read_text())
    assert left["projection_matrix"]["data"][0] > 0 and len(left["rectification_matrix"]["data"]) == 9
    fs = cv2.FileStorage(str(tmp_path / "st" / "stereo.yaml"), cv2.FILE_STORAGE_READ)
    assert abs(np.linalg.norm(fs.getNode("T").mat()) - res["baseline_m"]) < 1e-9
    assert fs.getNode("Q").mat().shape == (4, 4)
    fs.release()


def _exit_2_or_right(rc, res, err, out, ref, label):
    """The acceptance rule for a wrong board spec: one ``error:`` line, exit 2 and nothing written, or a calibration
    that is right (within the reference's tolerances); never a traceback, never a wrong calibration with exit 0."""
    print(f"{label}: exit {rc}; {err.strip()[-300:]}")
    if rc == 0:
        _within_reference(_camera_values(res["camera_info"]), ref, label)
        return
    assert rc == 2 and err.startswith("error: ") and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_scrambled_sb_grid_of_a_smaller_spec_is_rejected_not_a_crash(tmp_path, realdata):
    # findChessboardCornersSB returns 3x6 "corners" on this 4x6 board with one at x = 964 px in a 640 px image;
    # its saddle-fit window (a quarter of the 585 px to its nearest neighbour) once crashed cv2.remap
    image = realdata("visible_mono_boofcv") / "chess" / "frame07.jpg"
    out = tmp_path / "x.yaml"
    rc, _, err = _cli_json(["intrinsics", str(image), "--board", "chessboard:3x6:0.03", "--out", str(out),
                            "--quiet"])
    print(err)
    assert rc == 2 and err.startswith("error: ") and len(err.strip().splitlines()) == 1
    assert "outside the 640x480 image" in err and "scrambled grid" in err
    assert not out.exists()


@pytest.mark.parametrize("spec, frames", [
    ("3x6", "all"),            # fewer corners than the board: every view rejected
    ("4x5", "all"),            # one row fewer: the board continues past the grid
    ("6x4", "all"),            # columns and rows swapped: the same board turned, the same intrinsics
    ("5x6", "frame0[1-7]"),    # a column more than the board has: partial grids, too few views to trust
])
def test_wrong_board_specs_on_real_views(tmp_path, realdata, spec, frames):
    folder = realdata("visible_mono_boofcv") / "chess"
    ref = _boofcv_pinhole(yaml.safe_load((folder / "intrinsic.yaml").read_text()))
    images = sorted(folder.glob("frame*.jpg" if frames == "all" else f"{frames}.jpg"))
    out = tmp_path / "c.yaml"
    rc, res, err = _cli_json(["intrinsics", *map(str, images), "--board", f"chessboard:{spec}:0.03", "--out",
                              str(out), "--zero-tangent", "--fix-k3", "--json", "--quiet"])
    _exit_2_or_right(rc, res, err, out, ref, f"{spec} on {len(images)} views")
    if spec == "6x4":
        assert rc == 0 and res["n_views"] == 13


# --- OpenCV's sample views -------------------------------------------------------------------------------------------

def _opencv_order(view, reference):
    """(54, 2) lasercal corners of one view in OpenCV's order (row-major over the 9x6 grid), of the board's two
    symmetric labellings the one nearer ``reference`` (54, 2)."""
    uv, ob = view.image_points.reshape(-1, 2), view.object_points.reshape(-1, 3)
    order = np.lexsort((np.round(ob[:, 0] / 0.025), np.round(ob[:, 1] / 0.025)))
    return min((uv[order], uv[order][::-1]), key=lambda a: np.abs(a - reference).mean())


def test_opencv_sample_views(tmp_path):
    """The tutorial's published values (fx 535.9, cx 342.3, cy 235.6) are reproduced by its own procedure
    (findChessboardCorners, cornerSubPix with an (11, 11) window, calibrateCamera with default flags). lasercal
    lands ~3 px lower in fx and ~1.3 px lower in cy because the tutorial's window moves 12 of its 702 corners by
    more than 1 px (up to 6.3 px in left02, 3.4 px in left13: the 23 px window reaches a neighbouring corner);
    with those corners replaced by lasercal's the tutorial's calibration lands within 1 px of lasercal's and its
    RMS halves. So the test checks that explanation, and lasercal against the same OpenCV pipeline at a window
    that stays inside the corner's four squares (5 px), rather than against the published numbers."""
    from lasercal.image.board_views import DetectionAids, find_views
    from lasercal.image.boards import parse_board

    try:
        folder = opencv_samples.ensure_opencv_samples()
    except opencv_samples.SamplesUnavailable as exc:
        pytest.skip(str(exc))
    files = [folder / n for n in opencv_samples.NAMES]
    rc, res, err = _cli_json(["intrinsics", *map(str, files), "--board", "chessboard:9x6:0.025", "--out",
                              str(tmp_path / "left.yaml"), "--json", "--quiet"])
    assert rc == 0, err
    assert res["n_views"] == 13 and not res["rejected"]
    ours = _camera_values(res["camera_info"])

    def values(K):
        return {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}

    def opencv_corners(half_window):
        corners = []
        for f in files:
            g = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            ok, c = cv2.findChessboardCorners(g, (9, 6))
            assert ok, f
            criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
            corners.append(cv2.cornerSubPix(g, c, (half_window, half_window), (-1, -1), criteria).reshape(-1, 2))
        return np.array(corners, np.float64)

    tut_corners = opencv_corners(11)
    rms_t, K_t, _, per_view_t = _opencv_calibration(tut_corners, (9, 6), 0.025, (640, 480))
    rms_5, K_5, _, _ = _opencv_calibration(opencv_corners(5), (9, 6), 0.025, (640, 480))
    tutorial, fitted = values(K_t), values(K_5)
    finds = find_views(files, parse_board("chessboard:9x6:0.025"), DetectionAids(), jobs=1)
    ours_corners = np.array([_opencv_order(fd.view, t) for fd, t in zip(finds, tut_corners)])
    offset = np.linalg.norm(tut_corners - ours_corners, axis=2)                     # (13, 54) px
    misplaced = offset > 1.0
    repaired = np.where(misplaced[..., None], ours_corners, tut_corners)
    rms_r, K_r, _, _ = _opencv_calibration(repaired, (9, 6), 0.025, (640, 480))
    rms_o, K_o, _, _ = _opencv_calibration(ours_corners, (9, 6), 0.025, (640, 480))
    print(f"lasercal: RMS {res['rms_px']:.3f} px, " + ", ".join(f"{k} {v:.2f}" for k, v in ours.items()))
    print(f"tutorial procedure (11 px window): RMS {rms_t:.3f} px, worst view {per_view_t.max():.2f} px, "
          + ", ".join(f"{k} {v:.2f}" for k, v in tutorial.items()))
    print("lasercal - published tutorial values: " + ", ".join(
        f"{k} {ours[k] - v:+.2f}" for k, v in opencv_samples.TUTORIAL_CAMERA.items()))
    print("per view |11 px window - lasercal| mean / max px: " + ", ".join(
        f"{n[:-4]} {o.mean():.2f}/{o.max():.2f}" for n, o in zip(opencv_samples.NAMES, offset)))
    print(f"tutorial with its {int(misplaced.sum())} corners > 1 px off replaced: RMS {rms_r:.3f} px, "
          + ", ".join(f"{k} {v:.2f}" for k, v in values(K_r).items()))
    print(f"same with a 5 px window: RMS {rms_5:.3f} px, " + ", ".join(f"{k} {v:.2f}" for k, v in fitted.items()))
    for k, v in opencv_samples.TUTORIAL_CAMERA.items():     # the published reference, reproduced
        assert abs(tutorial[k] - v) <= 0.5, k
    # the difference is a few misplaced tutorial corners: replacing them moves the tutorial's result onto ours
    assert 0 < misplaced.sum() <= 20 and np.median(offset) < 0.15
    assert rms_r < 0.5 * rms_t
    for k, v in values(K_r).items():
        assert abs(v - ours[k]) <= 1.0, k
    # lasercal's corners fit better with the same model and flags, and agree with a window inside the squares
    assert rms_o < 0.5 * rms_t and res["rms_px"] < 0.3
    for k in ours:
        assert abs(ours[k] - fitted[k]) <= 1.0, k
