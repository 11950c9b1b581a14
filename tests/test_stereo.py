"""Stereo calibration (lasercal/image/stereo.py) on exact projections of a board into a known rig, with pixel noise.

The 4x6 board (5x7 squares) looks the same turned by 180 deg, and OpenCV's finders may start a board at any
corner: a third of the pairs here have their right view labelled turned (180 deg) or flipped, as real detections
do; the pairing must find them and recover T_right_left within 4 of its bootstrap sigmas per axis (the bootstrap
recalibrates the intrinsics too: their errors dominate the rotation's), and the baseline within 0.3 mm (its sigma
is ~0.05 mm at 0.05 px corner noise over 14 pairs).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lasercal.errors import DegenerateError
from lasercal.geometry.camera import CameraModel
from lasercal.image.boards import parse_board
from lasercal.image.intrinsics import BoardView, IntrinsicsOptions
from lasercal.image.stereo import calibrate_stereo
from lasercal.sim.boards import random_board_pose

LEFT = CameraModel(640, 480, [[525.0, 0, 312.4], [0, 527.0, 247.4], [0, 0, 1]], [-0.36, 0.17, 0.0, 0.0, 0.0])
RIGHT = CameraModel(640, 480, [[526.4, 0, 318.4], [0, 528.6, 245.9], [0, 0, 1]], [-0.35, 0.16, 0.0, 0.0, 0.0])
BOARD = parse_board("chessboard:4x6:0.03")


def _rig():
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.003, -0.0075, 0.002]).as_matrix()
    T[:3, 3] = [-0.120, -0.0009, 0.0009]
    return T


def _pairs(n, rng, T_right_left, relabel_every=3, sigma_px=0.05):
    obj = BOARD.object_points()
    W, H = (BOARD.cols - 1) * BOARD.pitch_m, (BOARD.rows - 1) * BOARD.pitch_m
    left, right, relabelled = [], [], []
    k = 0
    while len(left) < n:
        T_l = random_board_pose(LEFT, BOARD, rng, tilt_deg=40, fill=(0.35, 0.6))
        T_r = T_right_left @ T_l
        uv_l = LEFT.project(obj @ T_l[:3, :3].T + T_l[:3, 3])
        uv_r = RIGHT.project(obj @ T_r[:3, :3].T + T_r[:3, 3])
        if not (LEFT.in_image(uv_l, 5).all() and RIGHT.in_image(uv_r, 5).all()):
            continue
        obj_r = obj
        if k % relabel_every == 1:            # the right finder started at the opposite corner
            obj_r = np.column_stack([W - obj[:, 0], H - obj[:, 1], obj[:, 2]])
            relabelled.append(f"l{k:02d}")
        elif k % relabel_every == 2 and k % 2 == 0:   # ... or ran the rows the other way
            obj_r = np.column_stack([W - obj[:, 0], obj[:, 1], obj[:, 2]])
            relabelled.append(f"l{k:02d}")
        left.append(BoardView(f"l{k:02d}", uv_l + rng.normal(0, sigma_px, uv_l.shape), obj))
        right.append(BoardView(f"r{k:02d}", uv_r + rng.normal(0, sigma_px, uv_r.shape), obj_r))
        k += 1
    return left, right, relabelled


@pytest.mark.slow
def test_stereo_recovers_the_rig_with_relabelled_views():
    rng = np.random.default_rng(3)
    T = _rig()
    left, right, relabelled = _pairs(14, rng, T)
    res = calibrate_stereo(left, right, BOARD, (640, 480), (640, 480), IntrinsicsOptions(fix=("tangent", "k3")),
                           bootstrap=30)
    dt = res.T_right_left[:3, 3] - T[:3, 3]
    drot = Rotation.from_matrix(res.T_right_left[:3, :3] @ T[:3, :3].T).as_rotvec()
    print(f"baseline {1000 * res.baseline_m:.3f} mm (truth {1000 * np.linalg.norm(T[:3, 3]):.3f}) ± "
          f"{1000 * res.sigma['baseline_m']:.3f}; t error {np.round(dt * 1000, 3)} mm, rotation error "
          f"{np.round(drot * 1000, 3)} mrad; relabelled {sorted(res.relabelled)}; RMS {res.rms_px:.3f} px")
    assert sorted(res.relabelled) == sorted(relabelled) and len(relabelled) >= 4
    assert len(res.pairs) == 14 and res.rms_px < 0.1
    sig = res.sigma
    z_t = dt / np.array([sig["x_m"], sig["y_m"], sig["z_m"]])
    z_r = drot / np.array([sig["roll_rad"], sig["pitch_rad"], sig["yaw_rad"]])
    print(f"normalised errors: t {np.round(z_t, 2)}, rotation {np.round(z_r, 2)}")
    assert abs(res.baseline_m - np.linalg.norm(T[:3, 3])) < 0.0003
    assert np.abs(z_t).max() < 4 and np.abs(z_r).max() < 4
    assert 0 < sig["baseline_m"] < 0.0003


def test_stereo_needs_pairs_with_board_labels():
    rng = np.random.default_rng(4)
    left, right, _ = _pairs(6, rng, _rig(), relabel_every=100)
    partial = [BoardView(v.name, v.image_points, v.object_points, board_labels=False) for v in right]
    with pytest.raises(DegenerateError) as exc:
        calibrate_stereo(left, partial, BOARD, (640, 480), (640, 480), IntrinsicsOptions(bootstrap=0))
    assert "cannot be matched" in str(exc.value)
