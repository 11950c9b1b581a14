"""Joint refinement: recovery of known truth, honest covariances, gauge handling, robustness, degeneracy warnings.

Synthetic scene (built here, independent of lasercal.sim): a robot at the origin, 30-45 targets 5-10 m in front of
it, a 320x240 thermal camera (752 px focal) on a pan-tilt with a realistic chain and zero offsets, a fixed
1278x958 visible camera (1200 px). Detections get Gaussian noise of 0.1 px (thermal) and 0.15 px (visible); the
scanned targets 0.7 mm per axis; the unit reaches the commanded angle within 0.3 mrad (no pose return) or reports it
with 0.2 mrad encoder noise. The initial values are off by 3 deg / 0.1 m.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lasercal.geometry.camera import CameraModel
from lasercal.geometry.pantilt import PanTiltChain
from lasercal.geometry.pose import T_from_R_t, T_from_xyz_rpy, deviation
from lasercal.solve import diagnostics
from lasercal.solve.covariance import CHAIN_FREE, chain_from_params, chain_pose_jacobian
from lasercal.solve.joint import (JointProblem, JointState, Observation, crb, jacobian_at, project_batch,
                                  solve_joint)

SIGMA_THERMAL_PX = 0.1
SIGMA_VISIBLE_PX = 0.15
SIGMA_TARGET_M = 0.0007
JITTER_RAD = 0.0003
ENCODER_RAD = 0.0002
ZERO_OFFSET_RAD = (0.004, -0.003)           # true = reported + offset

THERMAL = CameraModel(320, 240, [[752.0, 0, 159.5], [0, 752.0, 119.5], [0, 0, 1]],
                      [-0.12, 0.05, 0.0004, -0.0003, 0.0], name="thermal")
VISIBLE = CameraModel(1278, 958, [[1200.0, 0, 638.5], [0, 1201.0, 478.5], [0, 0, 1]],
                      [-0.21, 0.12, 0.0002, 0.0001, -0.02], name="visible")
OPTICAL_RPY = (-np.pi / 2, 0.0, -np.pi / 2)   # optical frame (z forward) -> body-like frame (x forward)

CAPTURE_ANGLES = [(p, t) for t in (-0.10, 0.06) for p in (-0.32, -0.16, 0.0, 0.16, 0.32)]
UNSEEN_ANGLES = [(0.24, -0.02), (-0.08, 0.10), (-0.40, -0.14), (0.05, -0.06)]


def _true_chain_in_unit_scale(offset=ZERO_OFFSET_RAD) -> PanTiltChain:
    """The truth in the scale of the reported angles: the zero offsets folded into the chain factors."""
    T_body_pan = T_from_xyz_rpy([1.3, 0.0, 1.55], [0.004, -0.006, 0.01])
    T_pan_tilt = T_from_xyz_rpy([0.0, 0.0, 0.12], [0.003, 0.0, -0.002])
    T_tilt_cam = T_from_xyz_rpy([0.06, 0.0, 0.04], OPTICAL_RPY) @ T_from_xyz_rpy([0, 0, 0], [0.005, -0.004, 0.002])
    from lasercal.geometry.pose import rot_y, rot_z
    return PanTiltChain(T_body_pan @ rot_z(offset[0]), T_pan_tilt @ rot_y(offset[1]), T_tilt_cam)


def _true_visible() -> np.ndarray:
    R = Rotation.from_euler("xyz", [0.01, 0.06, -0.03]).as_matrix() @ T_from_xyz_rpy([0, 0, 0], OPTICAL_RPY)[:3, :3]
    return T_from_R_t(R, [1.42, 0.26, 1.33])


def _targets(rng, n=40):
    az = rng.uniform(-0.55, 0.55, n)
    rng_m = rng.uniform(5.0, 10.0, n)
    el = rng.uniform(-0.24, 0.14, n)
    d = np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return np.array([1.3, 0.0, 1.65]) + rng_m[:, None] * d


def _perturbed(T, rng, angle_rad, dist_m):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    shift = rng.normal(size=3)
    shift *= dist_m / np.linalg.norm(shift)
    return T_from_R_t(Rotation.from_rotvec(angle_rad * axis).as_matrix() @ T[:3, :3], T[:3, 3] + shift)


class Scene:
    """Geometry that is fixed across trials: truth chain, visible pose, target positions, capture angles."""

    def __init__(self, layout_seed=7, n_targets=40, capture_angles=CAPTURE_ANGLES):
        rng = np.random.default_rng(layout_seed)
        self.chain = _true_chain_in_unit_scale()
        self.T_body_visible = _true_visible()
        self.targets = _targets(rng, n_targets)
        self.capture_angles = list(capture_angles)


def make_problem(seed: int, *, encoders=False, scene: Scene | None = None, outlier_fraction=0.0, loss="huber",
                 init_angle_rad=np.radians(3.0), init_dist_m=0.1, epipolar=False):
    """A JointProblem with its truth (JointState) and the ids of injected outlier observations."""
    scene = scene or Scene()
    rng = np.random.default_rng(seed)
    sigma_angle = ENCODER_RAD if encoders else JITTER_RAD
    captures, angles_cmd, angles_true = [], {}, {}
    observations, outliers, pairs = [], [], []
    targets_meas = scene.targets + rng.normal(scale=SIGMA_TARGET_M, size=scene.targets.shape)
    for k, (pan_c, tilt_c) in enumerate(scene.capture_angles):
        cid = f"c{k + 1:03d}"
        captures.append(cid)
        reached = np.array([pan_c, tilt_c]) + rng.normal(scale=JITTER_RAD, size=2)   # reported scale
        reported = reached + rng.normal(scale=ENCODER_RAD, size=2) if encoders else np.array([pan_c, tilt_c])
        angles_cmd[cid] = {"ptu": (float(reported[0]), float(reported[1]))}
        angles_true[cid] = {"ptu": (float(reached[0]), float(reached[1]))}
        seen = {}
        for cam_name, cam, T, sigma in (("thermal", THERMAL, scene.chain.T_body_cam(*reached), SIGMA_THERMAL_PX),
                                        ("visible", VISIBLE, scene.T_body_visible, SIGMA_VISIBLE_PX)):
            p_cam = (scene.targets - T[:3, 3]) @ T[:3, :3]
            uv = cam.project(p_cam)
            ok = cam.in_image(uv, margin_px=3) & (p_cam[:, 2] > 1)
            cov = sigma ** 2 * np.eye(2)
            for j in np.flatnonzero(ok):
                seen[(cam_name, j)] = len(observations)
                observations.append(Observation(cid, cam_name, int(j), uv[j] + rng.normal(scale=sigma, size=2), cov))
        if epipolar:
            for (cam_name, j), i in seen.items():
                if cam_name == "thermal" and ("visible", j) in seen:
                    pairs.append((i, seen[("visible", j)]))
    n_clean = len(observations)
    if outlier_fraction > 0:
        # wrong matches: extra detections assigned to a target they are not, 1-30 px from where it projects
        n_out = int(round(outlier_fraction * n_clean / (1 - outlier_fraction)))
        for _ in range(n_out):
            o = observations[int(rng.integers(n_clean))]
            cam = THERMAL if o.camera == "thermal" else VISIBLE
            shift = rng.uniform(1.0, 30.0) * np.array([np.cos(a := rng.uniform(0, 2 * np.pi)), np.sin(a)])
            uv = np.clip(o.uv + shift, 0, [cam.width - 1, cam.height - 1])
            outliers.append(len(observations))
            observations.append(Observation(o.capture, o.camera, o.target, uv, o.cov))
    c = scene.chain
    init_chain = PanTiltChain(_perturbed(c.T_body_pan, rng, init_angle_rad, init_dist_m),
                              _perturbed(c.T_pan_tilt, rng, init_angle_rad / 3, init_dist_m / 3),
                              _perturbed(c.T_tilt_cam, rng, init_angle_rad / 3, init_dist_m / 3))
    init_visible = _perturbed(scene.T_body_visible, rng, init_angle_rad, init_dist_m)
    problem = JointProblem(
        cameras={"thermal": THERMAL, "visible": VISIBLE}, mounts={"thermal": "ptu", "visible": "body"},
        targets_body=targets_meas, targets_cov=np.repeat((SIGMA_TARGET_M ** 2 * np.eye(3))[None], len(targets_meas), 0),
        captures=captures, angles=angles_cmd, encoders={"ptu": encoders}, angle_sigma_rad={"ptu": sigma_angle},
        observations=observations, epipolar=pairs, initial={"visible": init_visible, "ptu": init_chain}, loss=loss)
    truth = JointState({"visible": scene.T_body_visible}, {"ptu": scene.chain}, angles_true, scene.targets.copy())
    return problem, truth, np.array(outliers, int)


def pose_errors(result, truth: JointState, angles=UNSEEN_ANGLES):
    """Per-axis errors and reported sigmas: visible, thermal at each capture (joint and own), chain at unseen angles."""
    out = {"visible": [], "capture_joint": [], "capture_own": [], "unseen": []}
    e = deviation(result.poses["visible"].T_body_cam, truth.poses["visible"])
    out["visible"].append((e, result.poses["visible"].sigma))
    for k, cams in result.captures.items():
        cp = cams["thermal"]
        T_true = truth.T_body_cam("thermal", k, {"thermal": "ptu"})
        out["capture_joint"].append((deviation(cp.joint.T_body_cam, T_true), cp.joint.sigma))
        if cp.own is not None:
            out["capture_own"].append((deviation(cp.own.T_body_cam, T_true), cp.own.sigma))
    for pan, tilt in angles:
        T, C = result.pose_cov("thermal", pan, tilt)
        out["unseen"].append((deviation(T, truth.chains["ptu"].T_body_cam(pan, tilt)), np.sqrt(np.diag(C))))
    return {k: (np.array([a for a, _ in v]), np.array([b for _, b in v])) for k, v in out.items()}


# ------------------------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def scene():
    return Scene()


@pytest.fixture(scope="module")
def solved(scene):
    problem, truth, _ = make_problem(1, scene=scene)
    t0 = time.perf_counter()
    result = solve_joint(problem)
    return problem, truth, result, time.perf_counter() - t0


def test_projection_batch_matches_camera_model():
    rng = np.random.default_rng(3)
    p = np.column_stack([rng.uniform(-2, 2, 30), rng.uniform(-1.5, 1.5, 30), rng.uniform(4, 10, 30)])
    for cam in (THERMAL, VISIBLE):
        uv, J = project_batch(cam, p)
        uv_ref, J_ref = cam.project_with_jacobian(p)
        assert np.abs(uv - uv_ref).max() < 1e-9
        assert np.abs(J - J_ref).max() < 1e-9


@pytest.mark.parametrize("encoders", [False, True])
def test_analytic_jacobian_matches_finite_differences(scene, encoders):
    problem, truth, _ = make_problem(2, scene=scene, encoders=encoders, epipolar=True)
    problem = JointProblem(**{**problem.__dict__, "epipolar_weight": 1.0})
    from lasercal.solve.joint import _Model
    start = problem.initial_state()
    model = _Model(problem, start, np.ones(len(problem.observations), bool))
    x = model.x0() + np.random.default_rng(0).normal(scale=0.01, size=model.n_params)  # away from the centre
    J = model._evaluate(x)[1].toarray()
    f0 = model.fun(x)
    J_fd = np.zeros_like(J)
    for i in range(model.n_params):
        h = 1e-6
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        J_fd[:, i] = (model.fun(xp) - model.fun(xm)) / (2 * h)
    assert np.isfinite(f0).all()
    scale = np.abs(J_fd).max(axis=0) + 1e-9
    assert (np.abs(J - J_fd).max(axis=0) / scale).max() < 1e-5


def test_chain_pose_jacobian_matches_finite_differences(scene):
    chain = scene.chain
    T, G, G_angles = chain_pose_jacobian(chain, 0.2, -0.07)
    G_fd = np.zeros_like(G)
    for i in range(14):
        d = np.zeros(14)
        d[i] = 1e-7
        G_fd[:, i] = (deviation(chain_from_params(chain, d).T_body_cam(0.2, -0.07), T)
                      - deviation(chain_from_params(chain, -d).T_body_cam(0.2, -0.07), T)) / 2e-7
    assert np.abs(G - G_fd).max() < 1e-6
    Ga_fd = np.column_stack([(deviation(chain.T_body_cam(0.2 + 1e-7, -0.07), T)
                              - deviation(chain.T_body_cam(0.2 - 1e-7, -0.07), T)) / 2e-7,
                             (deviation(chain.T_body_cam(0.2, -0.07 + 1e-7), T)
                              - deviation(chain.T_body_cam(0.2, -0.07 - 1e-7), T)) / 2e-7])
    assert np.abs(G_angles - Ga_fd).max() < 1e-6


def test_gauge_full_rank_and_the_four_fixed_components_are_invisible(scene):
    """The 14-parameter chain gives a full-rank Jacobian; the 4 fixed components leave every residual unchanged."""
    problem, truth, _ = make_problem(3, scene=scene)
    _, J, blocks = jacobian_at(problem, truth)
    s = np.linalg.svd(J.toarray(), compute_uv=False)
    assert s[-1] / s[0] > 1e-9, f"rank deficient: smallest singular value ratio {s[-1] / s[0]:.2e}"
    # the gauge directions themselves: moving along them changes no camera pose at any angle
    from lasercal.geometry.pose import rot_y, rot_z
    c = truth.chains["ptu"]
    for a, b in ((rot_z(0.01) @ np.diag([1, 1, 1, 1.0]), rot_z(-0.01)), ):
        moved = PanTiltChain(c.T_body_pan @ a, b @ c.T_pan_tilt, c.T_tilt_cam)
        for pan, tilt in UNSEEN_ANGLES:
            assert np.abs(moved.T_body_cam(pan, tilt) - c.T_body_cam(pan, tilt)).max() < 1e-12
    slide = np.eye(4)
    slide[2, 3] = 0.05
    back = np.eye(4)
    back[2, 3] = -0.05
    moved = PanTiltChain(c.T_body_pan @ slide, back @ c.T_pan_tilt, c.T_tilt_cam)
    assert np.abs(moved.T_body_cam(0.3, 0.1) - c.T_body_cam(0.3, 0.1)).max() < 1e-12
    tilt_turn = PanTiltChain(c.T_body_pan, c.T_pan_tilt @ rot_y(0.02), rot_y(-0.02) @ c.T_tilt_cam)
    assert np.abs(tilt_turn.T_body_cam(0.3, 0.1) - c.T_body_cam(0.3, 0.1)).max() < 1e-12
    # with all 18 components the Jacobian would lose exactly 4 ranks: the fixed ones are exactly those
    assert len(CHAIN_FREE) == 14 and sorted(set(range(18)) - set(CHAIN_FREE)) == [2, 5, 7, 10]
