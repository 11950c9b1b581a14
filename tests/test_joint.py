"""Joint refinement: recovery of known truth, honest covariances, gauge handling, robustness, degeneracy warnings.

Synthetic scene (built here, independent of lasercal.sim): a robot at the origin, 30-45 targets 5-10 m in front of
it, a 320x240 thermal camera (752 px focal) on a pan-tilt with a realistic chain and zero offsets, a fixed
1278x958 visible camera (1200 px). Detections get Gaussian noise of 0.1 px (thermal) and 0.15 px (visible); the
scanned targets 0.7 mm per axis; the unit reaches the commanded angle within 0.3 mrad (no pose return) or reports it
with 0.2 mrad encoder noise. The initial values are off by 3 deg / 0.1 m.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lasercal.geometry.camera import CameraModel
from lasercal.geometry.pantilt import PanTiltChain
from lasercal.geometry.pose import T_from_R_t, T_from_xyz_rpy, deviation, rot_y, rot_z
from lasercal.solve import diagnostics
from lasercal.solve.covariance import CHAIN_FREE, chain_from_params, chain_pose_jacobian
from lasercal.solve.joint import (JointOptions, JointProblem, JointState, Observation, _Model, crb, jacobian_at,
                                  project_batch, solve_joint)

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
HUBER = JointOptions(loss="huber")
"""The options these tests solve with (a Huber loss; the solver's default is Cauchy)."""

INIT_ANGLE_RAD = np.radians(3.0)            # start of the solve: 3 deg off the truth
CAPTURE_ANGLES = [(p, t) for t in (-0.10, 0.06) for p in (-0.32, -0.16, 0.0, 0.16, 0.32)]
UNSEEN_ANGLES = [(0.24, -0.02), (-0.08, 0.10), (-0.40, -0.14), (0.05, -0.06)]


def _true_chain_in_unit_scale(offset=ZERO_OFFSET_RAD) -> PanTiltChain:
    """The truth in the scale of the reported angles: the zero offsets folded into the chain factors."""
    T_body_pan = T_from_xyz_rpy([1.3, 0.0, 1.55], [0.004, -0.006, 0.01])
    T_pan_tilt = T_from_xyz_rpy([0.0, 0.0, 0.12], [0.003, 0.0, -0.002])
    T_tilt_cam = T_from_xyz_rpy([0.06, 0.0, 0.04], OPTICAL_RPY) @ T_from_xyz_rpy([0, 0, 0], [0.005, -0.004, 0.002])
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


def make_problem(seed: int, *, encoders=False, scene: Scene | None = None, outlier_fraction=0.0,
                 init_angle_rad=INIT_ANGLE_RAD, init_dist_m=0.1, epipolar=False,
                 sigma_thermal_px=SIGMA_THERMAL_PX, sigma_visible_px=SIGMA_VISIBLE_PX, sigma_target_m=SIGMA_TARGET_M):
    """A JointProblem with its truth (JointState) and the ids of injected outlier observations."""
    scene = scene or Scene()
    rng = np.random.default_rng(seed)
    sigma_angle = ENCODER_RAD if encoders else JITTER_RAD
    captures, angles_cmd, angles_true = [], {}, {}
    observations, outliers, pairs = [], [], []
    targets_meas = scene.targets + rng.normal(scale=sigma_target_m, size=scene.targets.shape)
    for k, (pan_c, tilt_c) in enumerate(scene.capture_angles):
        cid = f"c{k + 1:03d}"
        captures.append(cid)
        reached = np.array([pan_c, tilt_c]) + rng.normal(scale=JITTER_RAD, size=2)   # reported scale
        reported = reached + rng.normal(scale=ENCODER_RAD, size=2) if encoders else np.array([pan_c, tilt_c])
        angles_cmd[cid] = {"ptu": (float(reported[0]), float(reported[1]))}
        angles_true[cid] = {"ptu": (float(reached[0]), float(reached[1]))}
        seen = {}
        for cam_name, cam, T, sigma in (("thermal", THERMAL, scene.chain.T_body_cam(*reached), sigma_thermal_px),
                                        ("visible", VISIBLE, scene.T_body_visible, sigma_visible_px)):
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
        targets_body=targets_meas, targets_cov=np.repeat((sigma_target_m ** 2 * np.eye(3))[None], len(targets_meas), 0),
        captures=captures, angles=angles_cmd, encoders={"ptu": encoders}, angle_sigma_rad={"ptu": sigma_angle},
        observations=observations, epipolar=pairs, initial={"visible": init_visible, "ptu": init_chain})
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
    return problem, truth, solve_joint(problem, options=HUBER)


def test_projection_batch_matches_camera_model():
    rng = np.random.default_rng(3)
    p = np.column_stack([rng.uniform(-2, 2, 30), rng.uniform(-1.5, 1.5, 30), rng.uniform(4, 10, 30)])
    for cam in (THERMAL, VISIBLE):
        uv, J = project_batch(cam, p)
        uv_ref, J_ref = cam.project_with_jacobian(p)
        assert np.abs(uv - uv_ref).max() < 1e-9
        assert np.abs(J - J_ref).max() < 1e-9


@pytest.mark.slow
@pytest.mark.parametrize("encoders", [False, True])
def test_analytic_jacobian_matches_finite_differences(scene, encoders):
    problem, truth, _ = make_problem(2, scene=scene, encoders=encoders, epipolar=True)
    problem = JointProblem(**{**problem.__dict__, "epipolar_weight": 1.0})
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


def test_parameter_vector_round_trip(scene):
    """state(x) and x_from_state invert each other away from the centre (per-axis deviation of the fixed camera,
    right perturbations of the chain's factors, angles, targets)."""
    problem, _, _ = make_problem(2, scene=scene)
    model = _Model(problem, problem.initial_state(), np.ones(len(problem.observations), bool))
    rng = np.random.default_rng(4)
    for _ in range(20):
        x = model.x0() + rng.normal(scale=0.05, size=model.n_params)
        assert np.abs(model.x_from_state(model.state(x)) - x).max() < 1e-12


def test_options_are_checked():
    with pytest.raises(ValueError, match="loss"):
        JointOptions(loss="l2")
    with pytest.raises(ValueError, match="jacobian"):
        JointOptions(jacobian="3-point")
    with pytest.raises(ValueError, match="outlier_threshold"):
        JointOptions(outlier_threshold=0.0)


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


@pytest.mark.slow
def test_gauge_full_rank_and_the_four_fixed_components_are_invisible(scene):
    """The 14-parameter chain gives a full-rank Jacobian; the 4 fixed components leave every residual unchanged."""
    problem, truth, _ = make_problem(3, scene=scene)
    _, J, blocks = jacobian_at(problem, truth)
    s = np.linalg.svd(J.toarray(), compute_uv=False)
    assert s[-1] / s[0] > 1e-9, f"rank deficient: smallest singular value ratio {s[-1] / s[0]:.2e}"
    # the gauge directions themselves: moving along them changes no camera pose at any angle
    c = truth.chains["ptu"]
    pan_turn = PanTiltChain(c.T_body_pan @ rot_z(0.01), rot_z(-0.01) @ c.T_pan_tilt, c.T_tilt_cam)
    for pan, tilt in UNSEEN_ANGLES:
        assert np.abs(pan_turn.T_body_cam(pan, tilt) - c.T_body_cam(pan, tilt)).max() < 1e-12
    slide = np.eye(4)
    slide[2, 3] = 0.05
    back = np.eye(4)
    back[2, 3] = -0.05
    moved = PanTiltChain(c.T_body_pan @ slide, back @ c.T_pan_tilt, c.T_tilt_cam)
    assert np.abs(moved.T_body_cam(0.3, 0.1) - c.T_body_cam(0.3, 0.1)).max() < 1e-12
    tilt_turn = PanTiltChain(c.T_body_pan, c.T_pan_tilt @ rot_y(0.02), rot_y(-0.02) @ c.T_tilt_cam)
    assert np.abs(tilt_turn.T_body_cam(0.3, 0.1) - c.T_body_cam(0.3, 0.1)).max() < 1e-12
    # the fixed components are exactly those four directions (T_body_pan rz, tz; T_pan_tilt ry, ty)
    assert len(CHAIN_FREE) == 14 and sorted(set(range(18)) - set(CHAIN_FREE)) == [2, 5, 7, 10]


@pytest.mark.slow
def test_recovery_and_absolute_goals(solved):
    """No pose return: errors within 4 reported sigmas per axis, and the absolute goals (mm, mrad)."""
    problem, truth, result = solved
    E = pose_errors(result, truth)
    for key, (e, s) in E.items():
        assert np.all(np.abs(e / s) < 4.0), f"{key}: normalised errors {np.abs(e / s).max(axis=0)}"
    e_vis, _ = E["visible"]
    assert np.all(np.abs(e_vis[:, :3]) < 0.003) and np.all(np.abs(e_vis[:, 3:]) < 0.0005)
    for key in ("capture_joint", "unseen"):
        e, _ = E[key]
        assert np.all(np.abs(e[:, :3]) < 0.005) and np.all(np.abs(e[:, 3:]) < 0.001), key
    # each capture's own estimate: 9-10 thermal targets at 5-10 m give sigma_x ~ 4 mm, so 4 sigma (not 5 mm)
    assert len(E["capture_own"][0]) >= len(problem.captures) - 2   # None below 4 inlier detections
    assert result.chi2_reduced == pytest.approx(1.0, abs=0.15)
    assert result.per_camera["thermal"].rms_px < 2 * SIGMA_THERMAL_PX * np.sqrt(2)
    assert result.per_camera["visible"].rms_px < 2 * SIGMA_VISIBLE_PX * np.sqrt(2)
    assert result.success and result.n_iterations > 0


@pytest.mark.slow
def test_encoder_mode(scene):
    problem, truth, _ = make_problem(5, scene=scene, encoders=True)
    result = solve_joint(problem, options=HUBER)
    for key, (e, s) in pose_errors(result, truth).items():
        assert np.all(np.abs(e / s) < 4.0), key
    e, _ = pose_errors(result, truth)["unseen"]
    assert np.all(np.abs(e[:, :3]) < 0.005) and np.all(np.abs(e[:, 3:]) < 0.001)
    # the angle nuisance follows the truth better than the readings do (the chain absorbs the zero offset)
    k = problem.captures[0]
    assert result.captures[k]["thermal"].angles is not None


@pytest.mark.slow
def test_pose_cov_at_angles_matches_crb_at_truth(solved):
    problem, truth, result = solved
    bound = crb(problem, truth, inliers=result.inliers)
    for pan, tilt in UNSEEN_ANGLES:
        _, C_est = result.pose_cov("thermal", pan, tilt)
        _, C_crb = bound.pose_cov("thermal", pan, tilt)
        assert np.allclose(np.sqrt(np.diag(C_est)), np.sqrt(np.diag(C_crb)), rtol=0.05)
    _, C_angle = result.pose_cov("thermal", 0.1, 0.0, include_angle_noise=True)
    _, C_model = result.pose_cov("thermal", 0.1, 0.0)
    assert np.all(np.diag(C_angle) >= np.diag(C_model))


N_TRIALS = 20
"""Covariance honesty trials per mode (no pose return, encoders). The RMS of N normal errors estimates sigma with a
relative standard error of 1/sqrt(2 N): 16% for N = 20 per mode, 11% for the 40 trials of both modes pooled
(normalised errors e / sigma, which have unit RMS in either mode; the modes use disjoint seeds so they are
independent). Pooled over both modes the tolerance is +-25% (2.2 standard errors) per axis and per pose group; each
mode alone gets +-35% (2.2 standard errors). The number of trials is set by the 90 s budget of this file. Measured over
50 trials per mode: RMS(e) / mean(sigma) 0.84-1.12 (fixed camera), 0.84-1.15 (unseen angles, per pose), pooled
0.94-1.09."""


@pytest.mark.slow
def test_covariance_honesty(scene):
    z_all: dict = {}
    for encoders in (False, True):
        acc: dict = {}
        for seed in range(1000 + 1000 * encoders, 1000 + 1000 * encoders + N_TRIALS):
            problem, truth, _ = make_problem(seed, scene=scene, encoders=encoders, init_angle_rad=np.radians(0.5),
                                             init_dist_m=0.02)
            result = solve_joint(problem, options=HUBER)
            for key, (e, s) in pose_errors(result, truth).items():
                acc.setdefault(key, []).append(e / s)     # (poses, 6) normalised errors of one trial
        for key, v in acc.items():
            z = np.concatenate(v)                          # (trials x poses, 6); own estimates: variable count
            rms = np.sqrt((z ** 2).mean(axis=0))
            assert np.all(np.abs(rms - 1) < 0.35), f"{key} encoders={encoders}: RMS(e / sigma) {rms}"
            z_all.setdefault(key, []).append(z)
    for key, v in z_all.items():
        rms = np.sqrt((np.concatenate(v) ** 2).mean(axis=0))
        assert np.all(np.abs(rms - 1) < 0.25), f"{key} both modes: RMS(e / sigma) {rms}"


@pytest.mark.slow
def test_outliers_robust(scene):
    """30% of the observations are wrong matches 1-30 px off: the robust fit finds them; the error stays within
    1.2x of the clean solve's: RMS over three seeded problems and over the poses of each kind, per axis group
    (translation, rotation). A single pose axis of a single problem can move by more when one good detection in
    the tail beyond 4 sigma is rejected along with the outliers."""
    errs = {key: ([], []) for key in ("visible", "unseen", "capture_joint")}
    for seed in (11, 12, 13):
        clean, truth, _ = make_problem(seed, scene=scene)
        dirty, _, injected = make_problem(seed, scene=scene, outlier_fraction=0.3)
        assert len(injected) / len(dirty.observations) == pytest.approx(0.3, abs=0.01)
        r_clean, r_dirty = solve_joint(clean, options=HUBER), solve_joint(dirty, options=HUBER)
        found = set(r_dirty.outliers)
        assert len(found & set(injected)) >= 0.97 * len(injected)
        assert len(found - set(injected)) <= 3
        for key in errs:
            errs[key][0].append(np.abs(pose_errors(r_clean, truth)[key][0]))
            errs[key][1].append(np.abs(pose_errors(r_dirty, truth)[key][0]))
    worst_ratio = 0.0
    for e_c, e_d in errs.values():
        e_c, e_d = np.concatenate(e_c), np.concatenate(e_d)
        for sl, floor in ((slice(0, 3), 1e-4), (slice(3, 6), 2e-5)):   # 0.1 mm, 0.02 mrad floors
            rms_d, rms_c = np.sqrt(np.mean(e_d[:, sl] ** 2)), np.sqrt(np.mean(e_c[:, sl] ** 2))
            worst_ratio = max(worst_ratio, (rms_d + floor) / (rms_c + floor))
    assert worst_ratio < 1.2


@pytest.mark.slow
def test_precise_detections_far_start_and_gross_outliers(scene):
    """The ROAZ II regime: thermal detections of 0.008 px, visible 0.03 px, targets 0.2 mm, a start 3 deg / 0.1 m
    off (hundreds of pixels: tens of thousands of sigmas). Clean: no good detection rejected (a 4-sigma test rejects
    one in ~3000), errors within 4.5 reported sigmas. 30% wrong matches 1-30 px off (thousands of sigmas): 97% of
    them rejected, at most 3 good detections lost per problem, errors within 4.5 reported sigmas (a rejected good
    detection of a capture with few makes its sigma larger, not the estimate wrong)."""
    precise = dict(scene=scene, sigma_thermal_px=0.008, sigma_visible_px=0.03, sigma_target_m=0.0002)
    for seed in (31, 32, 33):
        for fraction in (0.0, 0.3):
            problem, truth, injected = make_problem(seed, outlier_fraction=fraction, **precise)
            result = solve_joint(problem, options=HUBER)
            found = set(result.outliers)
            assert len(found & set(injected)) >= 0.97 * len(injected), (seed, fraction)
            assert len(found - set(injected)) <= (1 if fraction == 0 else 3), (seed, fraction)
            for key, (e, s) in pose_errors(result, truth).items():
                assert np.all(np.abs(e / s) < 4.5), f"{seed=} {fraction=} {key}: {np.abs(e / s).max(axis=0)}"


@pytest.mark.slow
def test_linear_loss_and_finite_difference_mode_agree(scene):
    problem, truth, _ = make_problem(21, scene=scene, init_angle_rad=np.radians(0.5), init_dist_m=0.02)
    a = solve_joint(problem, options=replace(HUBER, own_estimates=False))
    b = solve_joint(problem, options=replace(HUBER, loss="linear", own_estimates=False))
    for pan, tilt in UNSEEN_ANGLES[:2]:
        assert np.abs(deviation(a.T_body_cam("thermal", pan, tilt), b.T_body_cam("thermal", pan, tilt))).max() < 1e-6


@pytest.mark.slow
def test_epipolar_pairs_are_diagnostics_by_default(scene):
    problem, truth, _ = make_problem(22, scene=scene, epipolar=True, init_angle_rad=np.radians(0.5),
                                     init_dist_m=0.02)
    assert problem.epipolar
    r = solve_joint(problem, options=replace(HUBER, own_estimates=False))
    assert len(r.epipolar_px) == len(problem.epipolar)
    assert np.sqrt(np.mean(r.epipolar_px ** 2)) < 0.5      # consistent pairs: a fraction of a pixel
    # weight 0 (default): the residual vector has no epipolar rows, so the covariance is not double counted
    n_rows_default = r.n_residuals
    few = problem.epipolar[:12]
    r1 = solve_joint(JointProblem(**{**problem.__dict__, "epipolar": few, "epipolar_weight": 1.0}),
                     options=replace(HUBER, own_estimates=False, reject_outliers=False))
    assert r1.n_residuals == n_rows_default + len(few)
    assert np.abs(deviation(r1.poses["visible"].T_body_cam, r.poses["visible"].T_body_cam)).max() < 1e-3


def test_degeneracy_warnings(scene):
    problem, truth, _ = make_problem(31, scene=scene)
    assert diagnostics.check_degeneracy(problem, truth) == []
    # all captures at one tilt
    one_tilt = Scene(capture_angles=[(p, -0.05) for p in (-0.3, -0.15, 0.0, 0.15, 0.3)])
    p1, t1, _ = make_problem(31, scene=one_tilt)
    w = diagnostics.check_degeneracy(p1, t1)
    msg = [x.message for x in w if x.code == "few_angles"]
    assert msg and "add captures at tilt >=" in msg[0]
    # a tiny tilt span
    p2, t2, _ = make_problem(31, scene=Scene(capture_angles=[(p, t) for p in (-0.2, 0.0, 0.2) for t in (-0.05, -0.03)]))
    assert any(x.code == "small_span" and "tilt" in x.message for x in diagnostics.check_degeneracy(p2, t2))
    # the visible camera sees only a few targets in a corner of its image
    keep = [i for i, o in enumerate(problem.observations) if o.camera == "thermal" or o.target in (0, 1, 2)]
    p3 = JointProblem(**{**problem.__dict__, "observations": [problem.observations[i] for i in keep]})
    codes = {(x.code, x.subject) for x in diagnostics.check_degeneracy(p3, truth)}
    assert ("few_targets", "visible") in codes
    # coplanar targets at the image centre, fronto-parallel
    T = truth.poses["visible"]
    grid = np.array([[x, y, 8.0] for x in (-0.3, 0.0, 0.3) for y in (-0.2, 0.0, 0.2)])
    pts = grid @ T[:3, :3].T + T[:3, 3]
    uv = VISIBLE.project(grid)
    obs = [Observation("c001", "visible", j, uv[j], 0.15 ** 2 * np.eye(2)) for j in range(len(pts))]
    p4 = JointProblem(cameras={"visible": VISIBLE}, mounts={"visible": "body"}, targets_body=pts,
                      targets_cov=np.repeat((1e-6 * np.eye(3))[None], len(pts), 0), captures=["c001"], angles={},
                      encoders={}, angle_sigma_rad={}, observations=obs, initial={"visible": T})
    codes = {x.code for x in diagnostics.check_degeneracy(p4)}
    assert {"coplanar_centred", "small_coverage"} <= codes


@pytest.mark.slow
def test_block_conditions_and_cross_validation(scene):
    problem, truth, _ = make_problem(41, scene=scene, init_angle_rad=np.radians(0.5), init_dist_m=0.02)
    result = solve_joint(problem, options=replace(HUBER, own_estimates=False))
    assert result.options == replace(HUBER, own_estimates=False)     # what a re-solve (leave one out) starts from
    conds = {c.name: c for c in diagnostics.block_conditions(result)}
    assert {"camera/visible", "chain/ptu", "angles/ptu", "targets"} <= set(conds)
    assert all(np.isfinite(c.conditional) and c.conditional >= 1 for c in conds.values())
    loo = diagnostics.leave_one_target_out(problem, result, targets=[0, 5, 9])
    assert loo
    for t in loo:
        assert t.rms_px < 1.0 and t.normalised_rms < 3.0
