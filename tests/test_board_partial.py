"""Partial chessboards rendered with their true corners (lasercal/sim/boards.py): a fiducial marker over the centre,
the board cut by the image border, inclined 70 deg, an occluder in front, and low-contrast 8-bit AGC thermal frames.

Each view must give the corners it has -- at least 80 % of the visible ones, none misplaced -- labelled
consistently within the view (an integer grid map to the board exists), and with the board's centre marker labelled
on the board itself. Corner accuracy: the rendered noise (2 grey levels visible, 60 mK on a 1.5-2 K board in 8-bit
AGC thermal) puts the corners at a few hundredths of a pixel; 0.15 px RMS and 0.5 px at worst allow the blur and
the steep views. A calibration from hard views only recovers the intrinsics within 3.5 reported sigmas and loses
no view.
"""

from __future__ import annotations

import numpy as np
import pytest

from lasercal.cli import main
from lasercal.geometry.camera import CameraModel
from lasercal.image.boards import parse_board, search_board
from lasercal.image.intrinsics import BoardView, IntrinsicsOptions, calibrate
from lasercal.sim.boards import (BoardImaging, MarkerSpec, Occluder, random_board_pose, render_board,
                                 thermal_imaging)

cv2 = pytest.importorskip("cv2")

CAMERA = CameraModel(320, 240, [[300.0, 0, 161.2], [0, 301.0, 119.4], [0, 0, 1]], [-0.3, 0.12, 0.001, -0.0005, 0])
# steep views at VGA: at 70 deg a square's short side is a third of its long one, and the X-junctions need ~8 px
VGA = CameraModel(640, 480, [[600.0, 0, 322.4], [0, 602.0, 238.8], [0, 0, 1]], [-0.3, 0.12, 0.001, -0.0005, 0])
BOARD = parse_board("chessboard:9x6:0.05")
MARKED = parse_board("chessboard:9x6:0.05:DICT_4X4_50")
CORNER_RMS_PX, CORNER_MAX_PX = 0.15, 0.5


def _view(kind: str, rng, camera=None):
    """(render, board spec) of one hard case (tilt70 at VGA by default, the others at 320 x 240)."""
    camera = camera or (VGA if kind == "tilt70" else CAMERA)
    board = MARKED if kind == "marker" else BOARD
    marker = MarkerSpec() if kind == "marker" else None
    imaging = BoardImaging()
    if kind == "cut":
        T = random_board_pose(camera, BOARD, rng, cut=True)
    elif kind == "tilt70":
        T = random_board_pose(camera, BOARD, rng, tilt_deg=72, min_tilt_deg=68, fill=(0.55, 0.8))
    else:
        T = random_board_pose(camera, BOARD, rng)
    if kind == "occluder":
        c = camera.project((BOARD.object_points()[[22]] @ T[:3, :3].T) + T[:3, 3])[0]
        scale = camera.width / 320
        imaging = BoardImaging(occluders=(Occluder(tuple(c), (28.0 * scale, 16.0 * scale), 30.0, 90.0),))
    if kind == "agc8":
        imaging = thermal_imaging(1.5, netd_k=0.06, blur_sigma_px=1.0)
    return render_board(camera, T, BOARD, imaging, rng, marker=marker), board


def _consistent_labels(ij: np.ndarray, truth_index: np.ndarray) -> bool:
    """An integer map (rotation / flip by multiples of 90 deg and a shift) takes the view's labels onto the truth's
    (column, row) positions."""
    truth = np.column_stack([truth_index % BOARD.cols, truth_index // BOARD.cols]).astype(float)
    A = np.column_stack([ij, np.ones(len(ij))])
    M, *_ = np.linalg.lstsq(A, truth, rcond=None)
    return bool(np.abs(A @ M - truth).max() < 1e-6 and np.allclose(M, np.round(M)))


@pytest.mark.parametrize("kind", ["marker", "cut", "tilt70", "occluder", "agc8"])
def test_partial_views_give_the_corners_they_have(kind):
    rng = np.random.default_rng({"marker": 1, "cut": 2, "tilt70": 3, "occluder": 4, "agc8": 5}[kind])
    for rep in range(2):
        render, board = _view(kind, rng)
        found = search_board(render.image, board)
        det = found.detection
        assert det is not None, f"{kind} {rep}: {found.reason}"
        d = np.linalg.norm(det.image_points[:, None] - render.corners_uv[None], axis=2)
        nearest, err = d.argmin(axis=1), d.min(axis=1)
        rms = float(np.sqrt((err ** 2).mean()))
        print(f"{kind} {rep}: {det.method}, {len(err)} corners of {render.visible.sum()} visible, RMS {rms:.3f} px, "
              f"max {err.max():.3f} px")
        assert len(np.unique(nearest)) == len(nearest)
        assert len(err) >= 0.8 * render.visible.sum()
        assert rms < CORNER_RMS_PX and err.max() < CORNER_MAX_PX
        ij = np.round(det.object_points[:, :2] / board.pitch_m).astype(int)
        assert _consistent_labels(ij, nearest)
        if kind == "marker":      # the centre marker labels the corners on the board itself
            assert det.point_ids is not None and np.array_equal(det.point_ids, nearest)


@pytest.mark.slow
def test_calibration_from_hard_views_only():
    rng = np.random.default_rng(11)
    views = []
    for k in range(16):
        kind = ("marker", "cut", "tilt70", "occluder")[k % 4]
        render, board = _view(kind, rng, VGA)
        det = search_board(render.image, board).detection
        assert det is not None, kind
        views.append(BoardView(f"{kind}{k:02d}", det.image_points, det.object_points, det.method, det.fit_rms_px))
    result = calibrate(views, BOARD, (VGA.width, VGA.height), IntrinsicsOptions(bootstrap=0))
    print(f"hard views: RMS {result.rms_px:.3f} px over {len(result.used)} views, rejected "
          f"{[(r.name, r.reason) for r in result.rejected]}")
    assert len(result.used) == 16 and not result.rejected
    for key in ("fx", "fy", "cx", "cy"):
        err = getattr(result.camera, key) - getattr(VGA, key)
        print(f"  {key}: error {err:+.3f} px, sigma {result.std[key]:.3f} px")
        assert abs(err) <= 3.5 * result.std[key], key


def test_cli_on_8bit_agc_thermal_frames(tmp_path, capsys):
    """--thermal selects detection aids, not a bit depth: 8-bit AGC video frames calibrate."""
    rng = np.random.default_rng(12)
    paths = []
    for k in range(10):
        T = random_board_pose(CAMERA, BOARD, rng, tilt_deg=45)
        img = render_board(CAMERA, T, BOARD, thermal_imaging(2.0, netd_k=0.06, blur_sigma_px=1.0), rng).image
        assert img.dtype == np.uint8
        p = tmp_path / f"agc{k:02d}.png"
        cv2.imwrite(str(p), img)
        paths.append(str(p))
    out = tmp_path / "thermal.yaml"
    rc = main(["intrinsics", *paths, "--board", str(BOARD), "--out", str(out), "--thermal", "--bootstrap", "20",
               "--quiet"])
    text = capsys.readouterr().out
    print(text)
    assert rc == 0 and "plausibility: passed" in text and out.exists()
    assert "views used, 0 rejected" in text


def test_saddle_fit_with_windows_wider_than_remap_takes():
    # a corner far from every other one asks for a disc wider than cv2.remap's 32767-column maps: sampled in slices
    from lasercal.image.corner_refine import saddle_quadratic
    img = np.zeros((400, 400), np.float32)
    img[:200, :200] = img[200:, 200:] = 255.0
    uv = np.array([[200.3, 199.6]])
    near = saddle_quadratic(cv2.GaussianBlur(img, (0, 0), 1.0), uv, 20.0)
    wide = saddle_quadratic(cv2.GaussianBlur(img, (0, 0), 1.0), uv, 95.0)   # (2*95+1)^2 = 36481 samples
    assert np.all(np.isfinite(near)) and np.all(np.isfinite(wide))
    assert np.allclose(near, [[199.5, 199.5]], atol=0.05) and np.allclose(wide, near, atol=0.05)


@pytest.mark.parametrize("kind, sb_calls", [("marker", 0), ("cut", 0), ("occluder", 0)])
def test_sector_finder_skipped_where_the_grid_shows_the_board_is_not_all_in_view(kind, sb_calls, monkeypatch):
    """Speed (issue 11): on a visible frame the X-junction grid runs before findChessboardCornersSB, which is not tried
    when the grid shows rows or columns out of view or a 2 x 2 block of corners hidden (it cannot find such a
    board); the view gives the same corners."""
    calls = []
    real = cv2.findChessboardCornersSB
    monkeypatch.setattr(cv2, "findChessboardCornersSB", lambda *a, **k: calls.append(1) or real(*a, **k))
    rng = np.random.default_rng({"marker": 1, "cut": 2, "occluder": 4}[kind])
    render, board = _view(kind, rng)
    found = search_board(render.image, board)
    assert found.detection is not None and found.detection.method.startswith("x-junctions"), found.reason
    assert len(calls) == sb_calls


def test_hidden_block_and_span_of_a_grid():
    from lasercal.image.chessboard import _hidden_block, _spans_board

    full = np.array([(i, j) for i in range(9) for j in range(6)])
    assert _spans_board(full, BOARD) and _spans_board(full[:, ::-1], BOARD) and not _hidden_block(full)
    assert not _spans_board(full[full[:, 0] < 8], BOARD)                       # a column out of view
    holes = full[~((full[:, 0] == 4) & (full[:, 1] == 2))]                  # one corner missed: SB may see it
    assert not _hidden_block(holes)
    marker = full[~np.isin(full[:, 0], (3, 4)) | ~np.isin(full[:, 1], (2, 3))]   # a 2 x 2 block under a marker
    assert _hidden_block(marker) and _spans_board(marker, BOARD)
