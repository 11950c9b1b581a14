"""The capture planner (lasercal.solve.plan, solve.visibility): visibility, the information of candidate positions
against the solver's own bound, the design against random plans, and the predicted sigma against the sigma the
joint solver reports and the spread of its errors on synthetic data of the planned geometry."""

import numpy as np
import pytest

from lasercal.geometry.pose import look_at, perturb
from lasercal.model import load_robot
from lasercal.solve.design import suggested_targets
from lasercal.solve.plan import (PlanCapture, PlanOptions, RegistrationPrior, candidate_grid, candidate_information,
                                 design, design_value, evaluation_angles, plan_captures, planned_problem, predict,
                                 with_registration)
from lasercal.solve.visibility import (DetectionNoise, Occluders, PlanTargets, VisibilityOptions, visibility)

from simhelpers import ROOT

OPTICAL_FROM_BODY = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


@pytest.fixture(scope="module")
def scene():
    """The ROAZ II robot at its nominal poses, the design's suggested sphere layout at 5-10 m, a registration prior."""
    from lasercal.pipeline.plan import plan_rig

    robot = load_robot(ROOT / "robots" / "roaz2.yaml")
    rig = plan_rig(robot)
    chain = robot.pan_tilts["ptu"].nominal
    poses = {"visible": [robot.cameras["visible"].nominal_T_body_cam],
             "thermal": [chain.T_body_cam(p, t) for p in (-0.3, 0.3) for t in (-0.15, 0.05)]}
    targets = suggested_targets({n: c.intrinsics for n, c in robot.cameras.items()}, poses, 5.0, 10.0,
                                {"visible": "sphere", "thermal": "sphere"}, {"sphere": 0.145})
    reg = RegistrationPrior(np.diag([4e-4, 4e-4, 4e-4, 5e-4, 2.5e-4, 2.5e-4]) ** 2, np.array([0.0, 0.6, 1.0]))
    rig = type(rig)(**{**rig.__dict__, "registration": reg})
    return robot, rig, targets


def _camera(robot):
    return robot.cameras["thermal"].intrinsics


def test_visibility_frustum_size_incidence_occlusion(scene):
    robot, _, _ = scene
    cam = _camera(robot)
    T = look_at([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])          # optical z along body x
    centres = np.array([[8.0, 0.0, 0.0],      # centre of the image
                        [8.0, 2.0, 0.0],      # outside the 24 deg field (14 deg off axis)
                        [8.0, 0.0, 0.9],      # inside, 26 px from the top border
                        [40.0, 0.0, 0.0],     # beyond the detectors' range and 3 px across
                        [6.0, 0.3, 0.0],      # a disk facing the camera
                        [6.0, -0.3, 0.0]])    # a disk seen edge on
    normals = np.array([[0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0]])
    t = PlanTargets(ids=list("abcdef"), kinds=["sphere"] * 4 + ["circle"] * 2, size_m=[0.145] * 4 + [0.1] * 2,
                    centres_body=centres, cov_body=np.tile(np.eye(3) * 1e-6, (6, 1, 1)), normals_body=normals)
    v = visibility(cam, T, t)
    assert v.seen.tolist() == [True, False, True, False, True, False]
    assert v.radius_px[0] == pytest.approx(0.5 * cam.fx * 0.145 / 8.0)
    # a wall of scan points between the camera and target a hides it, and only it
    wall = np.array([[4.0, y, z] for y in np.linspace(-0.1, 0.1, 11) for z in np.linspace(-0.1, 0.1, 11)])
    v2 = visibility(cam, T, t, occluders=Occluders(wall))
    assert v2.occluded.tolist() == [True, False, False, False, False, False]
    # with an uncertain pose a target near the border is less likely in view than one at the centre
    v3 = visibility(cam, T, t, VisibilityOptions(pose_sigma_rad=0.03))
    assert v3.p_in_view[0] > 0.9 > v3.p_in_view[2] > 0.1


def test_detection_noise_scales_with_size_and_contrast():
    n = DetectionNoise()
    s8, s16 = n.sigma_px("thermal", "thermal", ["sphere", "sphere"], [8.0, 16.0])
    assert s16 < s8
    assert DetectionNoise(netd_k=0.1).sigma_px("t", "thermal", ["sphere"], [8.0])[0] == pytest.approx(2 * s8)
    assert DetectionNoise(contrast_k=20.0).sigma_px("t", "thermal", ["sphere"], [8.0])[0] == pytest.approx(s8 / 2)
    assert DetectionNoise(override_px={"t": 0.3}).sigma_px("t", "thermal", ["sphere"], [8.0])[0] == 0.3


def test_with_registration_is_calibrates():
    from lasercal.pipeline.calibrate import _with_registration

    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    C, cov = A @ A.T * 1e-7, np.diag(rng.uniform(1e-8, 1e-6, 6))
    T = perturb(np.eye(4), rng.normal(size=6))
    reg = RegistrationPrior(C, rng.normal(size=3))

    class Reg:
        cov_at_fiducials, centroid_body = C, reg.centroid_body

    assert np.allclose(with_registration(T, cov, reg), _with_registration(T, cov, Reg()), rtol=1e-12, atol=0)


def test_candidate_information_sums_to_the_solvers_bound(scene):
    """The per-capture information (angles marginalised, priors taken out) plus the base is exactly the Schur
    complement of the joint solver's J^T J on the whole plan: the design optimises what the solver will see."""
    from lasercal.solve.joint import crb

    robot, rig, targets = scene
    options = PlanOptions()
    cand = candidate_information(rig, targets, "ptu", candidate_grid((-0.45, 0.45), (-0.25, 0.15), 0.1), options,
                                 n_captures=4)
    P = cand.positions        # four positions at the corners of the range: pan and tilt both varied
    pick = sorted({int(np.argmin(np.hypot(P[:, 0] - a, P[:, 1] - b))) for a in (P[:, 0].min(), P[:, 0].max())
                   for b in (P[:, 1].min(), P[:, 1].max())})
    M = cand.base + cand.information[pick].sum(axis=0)
    caps = plan_captures([{"ptu": tuple(cand.positions[i])} for i in pick], rig, 1)
    problem, state, _ = planned_problem(rig, targets, caps, options)
    bound = crb(problem, state)
    assert bound.rank == bound.n_params
    idx = np.arange(bound.n_params)
    ang = np.concatenate([idx[s] for k, s in bound.blocks.items() if k.startswith("angles/")])
    keep = np.concatenate([idx[bound.blocks[k]] for k in ("camera/visible", "chain/ptu", "targets")])
    info = bound.information
    S = info[np.ix_(keep, keep)] - info[np.ix_(keep, ang)] @ np.linalg.solve(info[np.ix_(ang, ang)],
                                                                             info[np.ix_(ang, keep)])
    assert np.allclose(M, S, rtol=1e-7, atol=1e-7 * np.abs(S).max())
    # the A objective is the sum of the bound's squared sigmas (without the registration) in mm and mrad, over the
    # fixed camera and the pan-tilt camera at pan = tilt = 0 and the corners of the candidates' range
    total = float(np.sum(np.diag(bound.pose_cov("visible")[1]))) / 1e-6
    for pan, tilt in evaluation_angles(cand.positions):
        total += float(np.sum(np.diag(bound.pose_cov("thermal", pan, tilt)[1]))) / 1e-6
    assert design_value(cand, pick) == pytest.approx(total, rel=1e-6)


def test_design_beats_random_plans(scene):
    robot, rig, targets = scene
    cand = candidate_information(rig, targets, "ptu", candidate_grid((-0.45, 0.45), (-0.2, 0.1), 0.1), PlanOptions(),
                                 n_captures=6)
    d = design(cand, 6)
    assert d.bound <= d.objective * (1 + 1e-4)               # the relaxation bounds every 6-capture plan
    assert d.objective <= d.rounded * (1 + 1e-12)            # exchanges never make it worse
    rng = np.random.default_rng(0)
    random = [design_value(cand, rng.choice(len(cand.positions), 6, replace=False)) for _ in range(30)]
    assert d.objective < min(random)
    assert len(set(map(int, d.chosen))) == 6


@pytest.mark.slow
def test_d_optimal_design(scene):
    robot, rig, targets = scene
    keep = np.arange(0, len(targets), 2)                 # half the targets: a smaller cone, a faster solve
    small = PlanTargets([targets.ids[i] for i in keep], [targets.kinds[i] for i in keep], targets.size_m[keep],
                        targets.centres_body[keep], targets.cov_body[keep], targets.normals_body[keep])
    cand = candidate_information(rig, small, "ptu", candidate_grid((-0.45, 0.45), (-0.2, 0.1), 0.1),
                                 PlanOptions(min_targets=3), n_captures=5)
    d = design(cand, 5, "D")
    assert d.bound <= d.objective + 0.05                 # -log det: the relaxation bounds it (1e-3 tolerance)
    rng = np.random.default_rng(1)
    random = [design_value(cand, rng.choice(len(cand.positions), 5, replace=False), "D") for _ in range(30)]
    assert d.objective < min(random)


@pytest.mark.slow
def test_predicted_sigma_against_solver_and_error_spread(scene):
    """On synthetic data of a planned geometry (detections = true projections + Gaussian noise of the planned
    covariances, target priors and angles drawn from their priors), the joint solver reports the predicted sigma
    (within 20 % per axis) and its errors over seeds spread as predicted (RMS of error / sigma within 25 %, plus the
    sampling slack 2.5 / sqrt(2 N))."""
    from dataclasses import replace

    from lasercal.geometry.pantilt import PanTiltChain
    from lasercal.geometry.pose import deviation
    from lasercal.geometry.lie import exp_so3
    from lasercal.solve.joint import JointOptions, Observation, solve_joint

    robot, rig, targets = scene
    options = PlanOptions()
    positions = [{"ptu": (p, t)} for p in (-0.4, -0.15, 0.15, 0.4) for t in (-0.15, 0.05)]
    caps = plan_captures(positions, rig, 4)
    pred = predict(rig, targets, caps, options)
    problem, state, _ = planned_problem(rig, targets, caps, options)
    rng = np.random.default_rng(17)
    n_seeds = 40
    errors = {c: [] for c in problem.mounts}
    reported = {c: [] for c in problem.mounts}
    for _ in range(n_seeds):
        true_poses = {c: perturb(T, np.r_[rng.normal(scale=0.002, size=3), rng.normal(scale=0.002, size=3)])
                      for c, T in state.poses.items()}
        ch = state.chains["ptu"]
        true_chain = PanTiltChain(perturb(ch.T_body_pan, rng.normal(scale=0.002, size=6)), ch.T_pan_tilt,
                                  perturb(ch.T_tilt_cam, rng.normal(scale=0.002, size=6)))
        true_angles = {k: {"ptu": tuple(np.asarray(a["ptu"]) + rng.normal(scale=problem.angle_sigma_rad["ptu"],
                                                                           size=2))} for k, a in state.angles.items()}
        truth = type(state)(true_poses, {"ptu": true_chain}, true_angles, state.targets_body)
        obs = []
        for o in problem.observations:
            T = truth.T_body_cam(o.camera, o.capture, problem.mounts)
            p = (truth.targets_body[o.target] - T[:3, 3]) @ T[:3, :3]
            uv = problem.cameras[o.camera].project(p[None])[0]
            obs.append(Observation(o.capture, o.camera, o.target, uv + np.linalg.cholesky(o.cov) @ rng.normal(size=2),
                                   o.cov))
        priors = truth.targets_body + np.einsum("nij,nj->ni", np.linalg.cholesky(problem.targets_cov),
                                                rng.normal(size=truth.targets_body.shape))
        reg_err = np.linalg.cholesky(rig.registration.cov_at_fiducials) @ rng.normal(size=6)
        c0 = rig.registration.centroid_body
        priors = c0 + (priors - c0) @ exp_so3(reg_err[3:]).T + reg_err[:3]
        pb = replace(problem, observations=obs, targets_body=priors,
                     angles={k: {"ptu": a["ptu"]} for k, a in state.angles.items()})
        res = solve_joint(pb, options=JointOptions(loss="linear", reject_outliers=False, own_estimates=False))
        for cam in problem.mounts:
            T, C = res.pose_cov(cam, 0.0, 0.0)
            T_true = truth.poses[cam] if problem.mounts[cam] == "body" else true_chain.T_body_cam(0.0, 0.0)
            errors[cam].append(deviation(T, T_true))
            reported[cam].append(np.sqrt(np.diag(with_registration(T, C, rig.registration))))
    slack = 2.5 / np.sqrt(2 * n_seeds)
    for cam in problem.mounts:
        ratio = np.mean(reported[cam], axis=0) / pred.cameras[cam].sigma
        z = np.sqrt(np.mean((np.array(errors[cam]) / pred.cameras[cam].sigma) ** 2, axis=0))
        print(f"{cam}: reported / predicted {np.round(ratio, 3)}, RMS error / predicted {np.round(z, 3)}")
        assert np.all(np.abs(ratio - 1) <= 0.20), (cam, ratio)
        assert np.all(np.abs(z - 1) <= 0.25 + slack), (cam, z)


def test_plan_captures_fixed_every(scene):
    _, rig, _ = scene
    caps = plan_captures([{"ptu": (0.0, 0.0)}] * 5, rig, 2)
    assert [("visible" in c.cameras) for c in caps] == [True, False, True, False, True]
    assert all("thermal" in c.cameras for c in caps)
    assert isinstance(caps[0], PlanCapture)
