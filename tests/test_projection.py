"""The vectorised projection against OpenCV for every lens model, and the view cone that bounds it."""

from __future__ import annotations

import numpy as np
import pytest

from lasercal.geometry.camera import CameraModel
from lasercal.geometry.projection import project_many, projection_jacobian_rotation, view_cone

CAMERAS = [
    CameraModel(320, 240, [[752.7, 0, 161.4], [0, 757.1, 118.6], [0, 0, 1]], [-0.182, 0.094, 0.00051, -0.00034, 0]),
    CameraModel(1278, 958, [[1201.3, 0, 641.2], [0, 1200.6, 476.9], [0, 0, 1]],
                [-0.231, 0.071, 0.00042, 0.00027, -0.0083]),
    CameraModel(640, 480, [[500, 0, 320], [0, 510, 240], [0, 0, 1]],
                [0.1, -0.05, 0.001, 0.002, 0.01, 0.02, -0.01, 0.005], "rational_polynomial"),
    CameraModel(640, 480, [[500, 0, 320], [0, 510, 240], [0, 0, 1]],
                [0.1, -0.05, 0.001, 0.002, 0.01, 0.02, -0.01, 0.005, 0.001, -0.002, 0.003, 0.0005],
                "rational_polynomial"),
    CameraModel(640, 480, [[300, 0, 320], [0, 300, 240], [0, 0, 1]], [0.05, -0.01, 0.003, -0.001], "equidistant"),
]


@pytest.mark.parametrize("camera", CAMERAS, ids=lambda c: f"{c.distortion_model}{c.dist.size}")
def test_project_many_matches_opencv(camera):
    rng = np.random.default_rng(3)
    p = rng.normal(size=(20000, 3))
    p[:, 2] = np.abs(p[:, 2]) * 3 + 0.2
    uv64, ok = project_many(camera, p, np.float64)
    uv32, ok32 = project_many(camera, p)
    assert ok.any() and np.array_equal(ok, ok32)
    ref = camera.project(p[ok])
    assert np.abs(uv64[ok] - ref).max() < 1e-9
    assert np.abs(uv32[ok] - ref).max() < 2e-3          # float32: well under a thousandth of a pixel per px
    # every pixel of the image is inside the accepted field; points behind the camera are not accepted
    corners = camera.unproject([[0, 0], [camera.width - 1, camera.height - 1], [0, camera.height - 1]])
    assert project_many(camera, corners * 5.0)[1].all()
    assert not project_many(camera, -corners)[1].any()


def test_folded_points_are_rejected():
    """A strong barrel model folds back beyond its field: such points must not land in the image."""
    cam = CameraModel(320, 240, [[300, 0, 160], [0, 300, 120], [0, 0, 1]], [-0.6, 0.2, 0, 0, 0])
    far_off_axis = np.array([[3.0, 0.0, 1.0], [0.0, 3.0, 1.0]])
    _, ok = project_many(cam, far_off_axis)
    assert not ok.any()
    assert np.degrees(view_cone(cam).half_angle_rad) < 60


def test_rotation_jacobian_is_the_derivative():
    from scipy.spatial.transform import Rotation

    from lasercal.geometry.pose import look_at

    cam = CAMERAS[0]
    T = look_at([0.3, -0.2, 1.5], [8.0, 1.0, 1.0])
    rng = np.random.default_rng(1)
    pts = np.array([8.0, 1.0, 1.0]) + rng.normal(scale=0.5, size=(50, 3))
    uv, J = projection_jacobian_rotation(cam, T, pts)
    w = np.array([0.4e-3, -0.7e-3, 0.5e-3])
    T2 = T.copy()
    T2[:3, :3] = Rotation.from_rotvec(w).as_matrix() @ T[:3, :3]
    uv2, _ = projection_jacobian_rotation(cam, T2, pts)
    assert np.abs(uv + J @ w - uv2).max() < 2e-3    # linear to second order in a mrad-sized rotation
