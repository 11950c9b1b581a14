"""The conventions, proven with numbers over many random, non-identity, non-commuting poses."""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lasercal.geometry import lie as L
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


# --- lasercal.geometry.lie: exp/log, Jacobians, perturbations, whitening -----------------------------------------

def random_rotvecs(rng, n=N):
    """Rotation vectors with angles spread from 1e-9 rad (the Taylor branch) to 3 rad, on random axes."""
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return axes * 10 ** rng.uniform(-9, np.log10(3.0), n)[:, None]


def test_skew_is_the_cross_product(rng):
    a, b = rng.normal(size=(N, 3)), rng.normal(size=(N, 3))
    assert np.abs(np.einsum("nij,nj->ni", L.skew(a), b) - np.cross(a, b)).max() < 1e-14
    assert L.skew is P.skew   # one definition, importable from pose as before


def test_exp_log_round_trip(rng):
    for w in random_rotvecs(rng):
        R = L.exp_so3(w)
        assert np.abs(R - Rotation.from_rotvec(w).as_matrix()).max() < 1e-15
        assert np.abs(R @ R.T - np.eye(3)).max() < 1e-15 and np.linalg.det(R) > 0
        assert np.abs(L.log_so3(R) - w).max() < 1e-15 * max(1.0, np.linalg.norm(w) * 10)
    for _ in range(N):
        R = Rotation.random(random_state=rng).as_matrix()
        assert np.abs(L.exp_so3(L.log_so3(R)) - R).max() < 1e-14


def _num_jacobian(f, w, h=1e-6):
    """(3, 3) central differences of a (3,) -> (3,) function."""
    return np.column_stack([(f(w + h * e) - f(w - h * e)) / (2 * h) for e in np.eye(3)])


def test_so3_jacobians_against_finite_differences(rng):
    """exp(w + dw) = exp(J_l dw) exp(w) = exp(w) exp(J_r dw); J_l^-1 maps a left rotation back to dw."""
    worst = 0.0
    for w in random_rotvecs(rng, 60):
        R = L.exp_so3(w)
        J_l = _num_jacobian(lambda z: L.log_so3(L.exp_so3(z) @ R.T), w)
        J_r = _num_jacobian(lambda z: L.log_so3(R.T @ L.exp_so3(z)), w)
        J_l_inv = _num_jacobian(lambda e: L.log_so3(L.exp_so3(e) @ R), np.zeros(3))
        J_r_inv = _num_jacobian(lambda e: L.log_so3(R @ L.exp_so3(e)), np.zeros(3))
        worst = max(worst, np.abs(L.so3_left_jacobian(w) - J_l).max(), np.abs(L.so3_right_jacobian(w) - J_r).max(),
                    np.abs(L.so3_left_jacobian_inv(w) - J_l_inv).max(),
                    np.abs(L.so3_right_jacobian_inv(w) - J_r_inv).max())
        # 1e-8, not 1e-15: J_l's (1 - cos th) / th^2 loses digits between 1e-8 and 1e-4 rad (an absolute error up to
        # ~2e-9; kept bit for bit, the joint solve's digits depend on it; at the solution, where the covariance is
        # taken, th = 0 and the Taylor branch is exact)
        assert np.abs(L.so3_left_jacobian(w) @ L.so3_left_jacobian_inv(w) - np.eye(3)).max() < 1e-8
        assert np.abs(L.so3_right_jacobian(w) - L.so3_left_jacobian(-w)).max() < 1e-15
    assert worst < 1e-8      # central differences, h = 1e-6: truncation ~h^2, rounding ~1e-16 / h


def test_per_axis_deviation_round_trip_and_closed_form(rng):
    """perturb inverts deviation for deviations up to a radian and a metre, about the BODY axes; the closed-form
    variant agrees with scipy's to the last bits."""
    for _ in range(N):
        T0 = random_T(rng)
        dev = np.concatenate([rng.normal(scale=1.0, size=3), random_rotvecs(rng, 1)[0]])
        T = L.perturb(T0, dev)
        assert np.abs(L.deviation(T, T0) - dev).max() < 1e-13
        assert np.abs(L.perturb_rodrigues(T0, dev) - T).max() < 1e-14
        # the rotation is about the body axes and through the body origin's axes: R = exp(w) R0, t = t0 + dt
        assert np.abs(T[:3, :3] - Rotation.from_rotvec(dev[3:]).as_matrix() @ T0[:3, :3]).max() < 1e-15


def test_right_perturbation_is_in_the_child_frame(rng):
    """T0 @ [exp(w), v] is the left (body-axes) perturbation by (R0 v, R0 w): the child-frame vectors rotated into
    the parent; right_deviation inverts it."""
    for _ in range(N):
        T0 = random_T(rng)
        w, v = random_rotvecs(rng, 1)[0], rng.normal(scale=0.5, size=3)
        T = T0 @ L.T_from_right_perturbation(w, v)
        R0 = T0[:3, :3]
        assert np.abs(T - L.perturb(T0, np.concatenate([R0 @ v, R0 @ w]))).max() < 1e-13
        w2, v2 = L.right_deviation(T, T0)
        assert np.abs(w2 - w).max() < 1e-13 and np.abs(v2 - v).max() < 1e-13


def test_point_jacobian_of_the_per_axis_deviation(rng):
    """p_cam = R^T (p - t) at perturb(T0, dev): d/d dt = -R^T, d/d w = R^T [p - t]x J_l(w) (the reprojection
    residuals' chain rule), against finite differences away from dev = 0."""
    worst = 0.0
    for _ in range(60):
        T0, p = random_T(rng), rng.normal(scale=5.0, size=3)
        dev = np.concatenate([rng.normal(scale=0.1, size=3), random_rotvecs(rng, 1)[0]])
        T = L.perturb_rodrigues(T0, dev)
        R, q = T[:3, :3], p - T[:3, 3]
        analytic = np.hstack([-R.T, R.T @ L.skew(q) @ L.so3_left_jacobian(dev[3:])])
        numeric = np.column_stack([
            (P.inverse_transform_points(L.perturb_rodrigues(T0, dev + 1e-6 * e), p)
             - P.inverse_transform_points(L.perturb_rodrigues(T0, dev - 1e-6 * e), p)) / 2e-6 for e in np.eye(6)])
        worst = max(worst, np.abs(analytic - numeric).max())
    assert worst < 1e-7      # metres per metre or radian at points ~5 m away


def test_inverse_transform_points_and_axis_rotations(rng):
    for _ in range(N):
        T, p = random_T(rng), rng.normal(scale=3.0, size=(5, 3))
        assert np.abs(P.inverse_transform_points(T, p) - P.transform_points(P.invert(T), p)).max() < 1e-12
        a = rng.uniform(-np.pi, np.pi)
        for axis, rot in enumerate((P.rot_x, P.rot_y, P.rot_z)):
            assert np.abs(L.rotation_about_axis(axis, a) - rot(a)).max() < 1e-15


def test_whitener(rng):
    """W = L^-1: W C W^T = I and W^T W = C^-1 for random SPD covariances (2x2 pixels, 3x3 targets), batched."""
    for k in (2, 3):
        A = rng.normal(size=(N, k, k))
        C = A @ np.transpose(A, (0, 2, 1)) + 0.1 * np.eye(k)      # condition numbers up to ~1e3
        W = L.whitener(C)
        assert np.abs(W @ C @ np.transpose(W, (0, 2, 1)) - np.eye(k)).max() < 1e-12
        assert np.abs(np.transpose(W, (0, 2, 1)) @ W @ C - np.eye(k)).max() < 1e-12
        assert np.abs(np.triu(W, 1)).max() < 1e-14  # lower triangular (up to the rounding of a general inverse)
    with pytest.raises(np.linalg.LinAlgError):
        L.whitener(np.array([[1.0, 2.0], [2.0, 1.0]]))
