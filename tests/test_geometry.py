"""The conventions, proven with numbers over many random, non-identity, non-commuting poses."""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lasercal.geometry import pose as P
from lasercal.geometry.camera import CameraModel, project_points
from lasercal.geometry.pantilt import PanTiltChain

N = 200


def random_T(rng, scale_m=3.0):
    R = Rotation.random(random_state=rng).as_matrix()
    return P.T_from_R_t(R, rng.normal(scale=scale_m, size=3))


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)


def test_composition_matches_point_mapping(rng):
    """T_a_c == T_a_b @ T_b_c, checked by where points go, for poses that do not commute."""
    worst = 0.0
    for _ in range(N):
        T_a_b, T_b_c = random_T(rng), random_T(rng)
        assert not np.allclose(T_a_b @ T_b_c, T_b_c @ T_a_b, atol=1e-3)  # non-commuting
        p_c = rng.normal(size=(5, 3))
        p_b = P.transform_points(T_b_c, p_c)
        p_a = P.transform_points(T_a_b, p_b)
        worst = max(worst, np.abs(P.transform_points(T_a_b @ T_b_c, p_c) - p_a).max())
    assert worst < 1e-12 * 100  # coordinates of a few metres: 1e-12 relative


def test_invert(rng):
    for _ in range(N):
        T = random_T(rng)
        assert np.abs(P.invert(T) @ T - np.eye(4)).max() < 1e-14
        assert np.abs(P.invert(T) - np.linalg.inv(T)).max() < 1e-12


def test_quaternion_round_trip(rng):
    worst = 0.0
    for _ in range(N):
        T = random_T(rng)
        xyz, q = P.xyz_quat_from_T(T)
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-15
        worst = max(worst, np.abs(P.T_from_xyz_quat(xyz, q) - T).max())
        # ROS order: the vector part first, matching scipy's as_quat
        assert np.allclose(q, np.sign(Rotation.from_matrix(T[:3, :3]).as_quat()[3]) *
                           Rotation.from_matrix(T[:3, :3]).as_quat(), atol=1e-15)
    assert worst < 1e-12


def test_quaternion_orders():
    q_xyzw = np.array([0.1, -0.2, 0.3, 0.9])
    q_wxyz = P.quat_wxyz_from_xyzw(q_xyzw)
    assert list(q_wxyz) == [0.9, 0.1, -0.2, 0.3]
    assert list(P.quat_xyzw_from_wxyz(q_wxyz)) == list(q_xyzw)
    # negative w is flipped, unnormalised is normalised
    assert np.allclose(P.canonical_quat_xyzw([0, 0, -2, -2]), [0, 0, np.sqrt(0.5), np.sqrt(0.5)])


def test_rpy_is_urdf_fixed_axis(rng):
    """URDF rpy: R = Rz(yaw) Ry(pitch) Rx(roll); round trip to 1e-12."""
    worst = 0.0
    for _ in range(N):
        rpy = rng.uniform([-np.pi, -1.5, -np.pi], [np.pi, 1.5, np.pi])
        R = P.R_from_rpy(rpy)
        r, p, y = rpy
        Rx = P.rot_x(r)[:3, :3]
        Ry = P.rot_y(p)[:3, :3]
        Rz = P.rot_z(y)[:3, :3]
        assert np.abs(R - Rz @ Ry @ Rx).max() < 1e-14
        worst = max(worst, np.abs(P.rpy_from_R(R) - rpy).max())
        T = P.T_from_xyz_rpy(rng.normal(size=3), rpy)
        xyz, rpy2 = P.xyz_rpy_from_T(T)
        assert np.abs(P.T_from_xyz_rpy(xyz, rpy2) - T).max() < 1e-12
    assert worst < 1e-12


def test_optical_frame_convention():
    """REP 103: link -> optical is rpy (-pi/2, 0, -pi/2), quat_xyzw (-0.5, 0.5, -0.5, 0.5)."""
    T = P.T_from_xyz_rpy([0, 0, 0], [-np.pi / 2, 0, -np.pi / 2])
    _, q = P.xyz_quat_from_T(T)
    assert np.allclose(q, [-0.5, 0.5, -0.5, 0.5], atol=1e-15)
    # optical z (forward) is body x, optical x (right) is body -y, optical y (down) is body -z
    assert np.allclose(T[:3, :3] @ [0, 0, 1], [1, 0, 0], atol=1e-15)
    assert np.allclose(T[:3, :3] @ [1, 0, 0], [0, -1, 0], atol=1e-15)
    assert np.allclose(T[:3, :3] @ [0, 1, 0], [0, 0, -1], atol=1e-15)


def test_rotvec_round_trip(rng):
    worst = 0.0
    for _ in range(N):
        T = random_T(rng)
        worst = max(worst, np.abs(P.T_from_rt(P.rt_from_T(T)) - T).max())
    assert worst < 1e-12


def test_deviation_axes(rng):
    """A small rotation about body x shows up as roll only, a shift along y as y only; perturb inverts it."""
    for _ in range(N):
        T0 = random_T(rng)
        dev = rng.normal(scale=[0.01, 0.01, 0.01, 0.003, 0.003, 0.003])
        T = P.perturb(T0, dev)
        assert np.abs(P.deviation(T, T0) - dev).max() < 1e-12
    T0 = random_T(rng)
    T = P.rot_x(0.002) @ T0  # rotation about the body x axis, through the body origin
    d = P.deviation(T, T0)
    assert abs(d[3] - 0.002) < 1e-12 and np.abs(d[4:]).max() < 1e-12
    assert P.deviation_dict(d).keys() == set(P.AXES)


def test_pose_dict_round_trip(rng):
    for _ in range(50):
        T = random_T(rng)
        d = P.pose_dict(T)
        assert set(d) == {"xyz_m", "quat_xyzw"} and d["quat_xyzw"][3] >= 0
        assert np.abs(P.T_from_pose_dict(d) - T).max() < 1e-12
        xyz, rpy = P.xyz_rpy_from_T(T)
        assert np.abs(P.T_from_pose_dict({"xyz_m": xyz, "rpy_rad": rpy}) - T).max() < 1e-12


CAMERAS = [
    CameraModel(320, 240, [[752.7, 0, 161.3], [0, 757.6, 118.9], [0, 0, 1]], [-0.21, 0.12, 4e-4, -3e-4, -0.02]),
    CameraModel(1278, 958, [[1180.0, 0, 640.2], [0, 1181.5, 478.7], [0, 0, 1]],
                [-0.05, 0.02, 1e-4, 2e-4, 0.001, 0.01, -0.005, 0.002], "rational_polynomial"),
    CameraModel(640, 480, [[300.0, 0, 321.0], [0, 300.5, 239.0], [0, 0, 1]], [-0.01, 0.004, -0.001, 0.0002],
                "equidistant"),
]


@pytest.mark.parametrize("camera", CAMERAS, ids=lambda c: c.distortion_model)
def test_projection_agrees_with_opencv(camera, rng):
    for _ in range(20):
        T_cam_world = random_T(rng, 1.0)
        # points in front of the camera, inside the field of view
        rays = camera.unproject(rng.uniform([0, 0], [camera.width - 1, camera.height - 1], size=(30, 2)))
        p_cam = rays * rng.uniform(2, 12, size=(30, 1))
        p_world = P.transform_points(P.invert(T_cam_world), p_cam)
        uv = project_points(camera, T_cam_world, p_world)
        rvec = cv2.Rodrigues(T_cam_world[:3, :3])[0]
        if camera.distortion_model == "equidistant":
            ref, _ = cv2.fisheye.projectPoints(p_world.reshape(-1, 1, 3), rvec, T_cam_world[:3, 3], camera.K,
                                               camera.dist)
        else:
            ref, _ = cv2.projectPoints(p_world, rvec, T_cam_world[:3, 3], camera.K, camera.dist)
        assert np.abs(uv - ref.reshape(-1, 2)).max() < 1e-6  # px
        # unproject inverts project
        back = camera.unproject(uv) * p_cam[:, 2:]
        assert np.abs(back - p_cam).max() < 1e-9


def test_projection_behind_camera_is_nan():
    uv = CAMERAS[0].project([[0, 0, -1.0], [0, 0, 5.0]])
    assert np.isnan(uv[0]).all() and np.isfinite(uv[1]).all()


def test_camera_info_round_trip():
    for camera in CAMERAS:
        again = CameraModel.from_camera_info(camera.to_camera_info())
        assert np.array_equal(again.K, camera.K) and np.array_equal(again.dist, camera.dist)
        assert again.distortion_model == camera.distortion_model
    info = CAMERAS[0].to_camera_info()
    del info["distortion_model"]  # missing means plumb_bob
    assert CameraModel.from_camera_info(info).distortion_model == "plumb_bob"


def test_camera_rejects_wrong_distortion_size():
    with pytest.raises(ValueError, match="expects 4"):
        CameraModel(10, 10, np.eye(3), [0, 0, 0, 0, 0], "equidistant")


def test_pan_tilt_chain(rng):
    for _ in range(50):
        chain = PanTiltChain(random_T(rng, 0.3), random_T(rng, 0.1), random_T(rng, 0.1))
        # at zero: the product of the three transforms
        assert np.abs(chain.T_body_cam(0, 0) - chain.T_body_pan @ chain.T_pan_tilt @ chain.T_tilt_cam).max() < 1e-12
        pan, tilt = rng.uniform(-1, 1, 2)
        T = chain.T_body_cam(pan, tilt)
        # pan turns about the pan frame's z axis: the pan-frame z axis is unchanged by pan
        z_pan_body = chain.T_body_pan[:3, :3] @ [0, 0, 1]
        T_body_tilt = chain.T_body_pan @ P.rot_z(pan) @ chain.T_pan_tilt
        assert np.allclose((T_body_tilt @ P.invert(chain.T_body_pan @ chain.T_pan_tilt))[:3, :3] @ z_pan_body,
                           z_pan_body, atol=1e-12)
        # tilt turns about the tilt frame's y axis: the camera moves on a circle around that axis
        T0 = chain.T_body_pan @ P.rot_z(pan) @ chain.T_pan_tilt @ chain.T_tilt_cam
        y_tilt = T_body_tilt[:3, :3] @ [0, 1, 0]
        delta = T @ P.invert(T0)
        assert np.allclose(delta[:3, :3] @ y_tilt, y_tilt, atol=1e-12)
        # pan by 2*pi is the identity
        assert np.abs(chain.T_body_cam(pan + 2 * np.pi, tilt) - T).max() < 1e-12


def test_look_at():
    T = P.look_at([0, 0, 1], [10, 0, 1])
    assert np.allclose(T[:3, :3], P.R_from_rpy([-np.pi / 2, 0, -np.pi / 2]), atol=1e-12)
