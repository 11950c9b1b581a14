"""Captures with few detections among wrong ones (issue 18): the per-capture consensus keeps the good detections, a
capture two poses explain (or none) is flagged, never solved silently, and a capture whose data disagree with the
other captures fails its leave-one-capture-out test and is left out, with the reason.

The scene is tests/test_joint.py's robot with 18 targets, so the thermal camera sees 3-8 of them per capture (the
real ROAZ II session sees 5-7); inputs are drawn by tools/bench_accuracy.py's generator (the acceptance benchmark's):
each detection's Gaussian noise, 30 % of them replaced by a random pixel or by the image of another target with the
claimed target kept. A pose is "broken" when it is off by more than 5 Cramer-Rao sigmas (the bound at the good
detections) on an axis, as in the benchmark.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from lasercal.geometry.lie import whitener
from lasercal.geometry.pose import deviation, perturb
from lasercal.solve.consensus import capture_consensus, consensus_flag, outlier_cost
from lasercal.solve.integrity import deleted_residual_chi2
from lasercal.solve.joint import JointOptions, Observation, crb, solve_joint

from test_joint import THERMAL, UNSEEN_ANGLES, Scene, make_problem

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import bench_accuracy as bench  # noqa: E402  (tools/bench_accuracy.py: the benchmark's input generator)

BROKEN_SIGMA = bench.BROKEN_SIGMA
SIGMA_THERMAL_PX = 0.02        # the real thermal detections are 0.006-0.02 px; the prior (0.3 mrad) is 11 of them
SIGMA_VISIBLE_PX = 0.05
OPTIONS = JointOptions(own_estimates=False)
PRIOR_SIGMA_RAD = 0.002        # the consensus unit tests: ROAZ II without pose return


@pytest.fixture(scope="module")
def scene():
    return Scene(n_targets=18)


@pytest.fixture(scope="module")
def wide():
    """40 targets: a capture sees 9-10, enough to choose the good and wrong ones of the consensus cases from."""
    return Scene()


def _problem(scene, seed):
    return make_problem(seed, scene=scene, sigma_thermal_px=SIGMA_THERMAL_PX, sigma_visible_px=SIGMA_VISIBLE_PX)[:2]


# --- the consensus of one capture ------------------------------------------------------------------------------

def _capture(scene, rng, n_good, n_wrong, prior_offset_rad=(0.0, 0.0)):
    """One thermal capture at the truth chain: ``n_good`` detections of their targets and ``n_wrong`` wrong ones
    (another target's image, or a random pixel), with the reported angles off the reached ones by the prior's noise
    plus ``prior_offset_rad``. Returns the consensus arguments and the mask of the good detections."""
    chain = scene.chain
    reached = np.array([0.05, -0.02])
    T = chain.T_body_cam(*reached)
    p_cam = (scene.targets - T[:3, 3]) @ T[:3, :3]
    uv_all = THERMAL.project(p_cam)
    seen = np.flatnonzero(THERMAL.in_image(uv_all, margin_px=3) & (p_cam[:, 2] > 1))
    assert len(seen) >= n_good + n_wrong, "the capture sees too few targets for this case"
    claimed = rng.choice(seen, n_good + n_wrong, replace=False)
    uv = uv_all[claimed] + rng.normal(scale=SIGMA_THERMAL_PX, size=(len(claimed), 2))
    good = np.arange(len(claimed)) < n_good
    for j in np.flatnonzero(~good):
        if j % 2:
            uv[j] = rng.uniform([0, 0], [THERMAL.width - 1, THERMAL.height - 1])
        else:
            uv[j] = uv_all[rng.choice([t for t in seen if t != claimed[j]])]
    covs = np.repeat((SIGMA_THERMAL_PX ** 2 * np.eye(2))[None], len(claimed), axis=0)
    reported = reached + rng.normal(scale=PRIOR_SIGMA_RAD, size=2) + np.asarray(prior_offset_rad)
    args = (THERMAL, chain, scene.targets[claimed], uv, whitener(covs),
            outlier_cost(covs, THERMAL.width * THERMAL.height, 16.0), reported, PRIOR_SIGMA_RAD, reported)
    return args, good, reached


@pytest.mark.parametrize("n_good,n_wrong", [(1, 4), (2, 3), (3, 2), (3, 4), (4, 3)])
def test_consensus_keeps_the_good_detections_among_wrong_ones(wide, n_good, n_wrong):
    rng = np.random.default_rng([18, n_good, n_wrong])
    for trial in range(5):
        args, good, reached = _capture(wide, rng, n_good, n_wrong)
        res = capture_consensus(*args, gate=4.0, ambiguity_chi2=9.21)
        assert np.array_equal(res.best.inliers, good), (trial, res.best.inliers, good)
        assert not res.ambiguous and res.margin_chi2 > 9.21
        # the angles of the good detections: a thermal pixel is 1.3 mrad, the detections 0.02 px
        assert np.abs(res.best.angles_rad - reached).max() < 5 * np.sqrt(np.diag(res.best.cov_rad)).max() + 1e-6
        assert consensus_flag("c", "thermal", res, len(good), PRIOR_SIGMA_RAD, 9.21) is None


def test_consensus_flags_a_capture_two_poses_explain(wide):
    """Two detections at the reached angles and two consistent with angles 3 mrad away (a shifted layout), the
    reported angles half-way: both explanations fit equally well, so the capture is ambiguous, not solved."""
    rng = np.random.default_rng(4)
    args, good, reached = _capture(wide, rng, 4, 0)
    camera, chain, points, uv, W, costs = args[:6]
    other = reached + np.array([0.003, 0.0])
    T = chain.T_body_cam(*other)
    uv = uv.copy()
    uv[2:] = camera.project((points[2:] - T[:3, 3]) @ T[:3, :3])
    half = (reached + other) / 2
    res = capture_consensus(camera, chain, points, uv, W, costs, half, PRIOR_SIGMA_RAD, half, gate=4.0,
                            ambiguity_chi2=9.21)
    assert res.ambiguous and res.margin_chi2 < 9.21
    assert {tuple(np.flatnonzero(h.inliers)) for h in (res.best, res.alternative)} == {(0, 1), (2, 3)}
    flag = consensus_flag("c007", "thermal", res, 4, PRIOR_SIGMA_RAD, 9.21)
    assert flag.code == "ambiguous" and "two poses" in flag.message and "c007" in flag.message
    assert "[0, 1]" in flag.message and "[2, 3]" in flag.message


def test_consensus_without_a_supporting_detection_is_flagged(wide):
    rng = np.random.default_rng(5)
    args, good, _ = _capture(wide, rng, 0, 5)
    res = capture_consensus(*args, gate=4.0, ambiguity_chi2=9.21)
    assert not res.best.inliers.any()
    flag = consensus_flag("c003", "thermal", res, 5, PRIOR_SIGMA_RAD, 9.21)
    assert flag.code == "no_support" and "none of its 5 detections" in flag.message


# --- the integrity test ----------------------------------------------------------------------------------------

def test_leave_one_capture_out_statistic_equals_a_resolve_without_the_capture(scene):
    """The linearised statistic ``r^T (I - P)^+ r`` against the chi2 increase of the nonlinear re-solve without the
    capture's detections (its angle prior then fits exactly), for thermal and visible captures, one with a
    detection moved by 3 sigma."""
    problem, _ = _problem(scene, 3)
    obs = list(problem.observations)
    i = next(j for j, o in enumerate(obs) if o.capture == "c004" and o.camera == "thermal")
    obs[i] = Observation(obs[i].capture, obs[i].camera, obs[i].target, obs[i].uv + [3 * SIGMA_THERMAL_PX, 0.0],
                         obs[i].cov)
    problem = replace(problem, observations=obs)
    opt = replace(OPTIONS, reject_outliers=False, max_integrity_rounds=0)
    res = solve_joint(problem, options=opt)
    for k, cam in (("c002", "thermal"), ("c004", "thermal"), ("c004", "visible"), ("c007", "visible")):
        check = res.capture_checks[k][cam]
        sel = [j for j, o in enumerate(obs) if o.capture == k and o.camera == cam]
        without = solve_joint(problem, start=res.state, exclude=sel, options=replace(opt, integrity=False))
        assert check.chi2 == pytest.approx(2 * (res.cost - without.cost), rel=1e-3, abs=1e-3), (k, cam)
        n_rows = 2 * len(sel) + (2 if cam == "thermal" else 0)
        assert check.dof == n_rows - (2 if cam == "thermal" else 0)
        assert check.passed


def test_deleted_residual_chi2_of_a_linear_problem():
    """Exact for a linear least-squares problem: the chi2 increase when a group of rows joins the others' fit, with
    the group's own parameter (column 2, seen by it alone) dropping out of the degrees of freedom."""
    rng = np.random.default_rng(1)
    A = rng.normal(size=(30, 3))
    A[:25, 2] = 0.0                 # parameter 2 only in the last 5 rows (the capture's "angles")
    y = rng.normal(size=30)
    x = np.linalg.lstsq(A, y, rcond=None)[0]
    r = A @ x - y
    cov = np.linalg.inv(A.T @ A)
    stat, dof = deleted_residual_chi2(r[25:], A[25:], cov)
    x0 = np.linalg.lstsq(A[:25, :2], y[:25], rcond=None)[0]
    chi2_others = float(np.sum((A[:25, :2] @ x0 - y[:25]) ** 2))
    assert dof == 4
    assert stat == pytest.approx(float(r @ r) - chi2_others, rel=1e-10)


def test_captures_whose_data_disagree_are_flagged_and_left_out(scene):
    """A thermal capture taken 2 mrad (7 prior sigmas) from its reported angles and a visible capture with the
    camera knocked by 0.4 mrad: each fails its leave-one-capture-out test, is left out with the reason, and the
    calibration from the others stays within 4 sigma of the truth."""
    problem, truth = _problem(scene, 6)
    rng = np.random.default_rng(66)
    obs = list(problem.observations)
    T_moved = truth.chains["ptu"].T_body_cam(*(np.array(truth.angles["c003"]["ptu"]) + [0.0015, -0.0013]))
    T_knocked = perturb(truth.poses["visible"], [0, 0, 0, 0.0004, 0.0, -0.0002])
    for j, o in enumerate(obs):
        for k, cam, T, sigma, c in (("c003", "thermal", T_moved, SIGMA_THERMAL_PX, THERMAL),
                                    ("c005", "visible", T_knocked, SIGMA_VISIBLE_PX, problem.cameras["visible"])):
            if o.capture == k and o.camera == cam:
                uv = c.project(((truth.targets_body[o.target] - T[:3, 3]) @ T[:3, :3])[None])[0]
                obs[j] = Observation(k, cam, o.target, uv + rng.normal(scale=sigma, size=2), o.cov)
    res = solve_joint(replace(problem, observations=obs), options=OPTIONS)
    flags = {(f.capture, f.camera): f for f in res.flags}
    assert set(flags) == {("c003", "thermal"), ("c005", "visible")}, [f.message for f in res.flags]
    for f in flags.values():
        assert f.code == "integrity" and f.p_value < OPTIONS.integrity_false_alarm
        assert "leave-one-capture-out" in f.message and "left out of the chain" in f.message
        assert res.captures[f.capture][f.camera].flag is f
        assert not any(res.inliers[j] for j, o in enumerate(obs) if (o.capture, o.camera) == (f.capture, f.camera))
    assert "sigma" in flags[("c003", "thermal")].message       # how far its angles are from the reported ones
    assert all(ch.passed for cams in res.capture_checks.values() for ch in cams.values())
    e = deviation(res.poses["visible"].T_body_cam, truth.poses["visible"])
    assert np.all(np.abs(e / res.poses["visible"].sigma) < 4)
    for pan, tilt in UNSEEN_ANGLES:
        T, C = res.pose_cov("thermal", pan, tilt)
        e = deviation(T, truth.chains["ptu"].T_body_cam(pan, tilt))
        assert np.all(np.abs(e / np.sqrt(np.diag(C))) < 4)


# --- the joint solve with 30 % wrong detections ----------------------------------------------------------------

def test_outliers_in_captures_with_few_detections(scene):
    """Over seeded draws of the benchmark's generator, in the regime of the real unit (thermal detections of
    0.01 px, the angle prior 2 mrad = 1.5 px: only the image tells a capture's angles): the wrong detections are
    rejected, the good ones kept, and no pose that the solve did not flag is off by more than 5 bound sigmas. (Before
    the consensus, seed 0 had a capture 12.7 bound sigmas off: its good detections were rejected with the wrong
    ones.)"""
    problem, truth = make_problem(1, scene=scene, sigma_thermal_px=0.01, sigma_visible_px=SIGMA_VISIBLE_PX)[:2]
    problem = replace(problem, angle_sigma_rad={"ptu": PRIOR_SIGMA_RAD})   # ROAZ II: 0.01 px against 2 mrad
    unseen = UNSEEN_ANGLES
    n_injected = n_rejected = n_good = n_lost = 0
    for seed in range(5):
        rng = np.random.default_rng([18, seed])
        pb, good, _ = bench.synthesise(problem, truth, rng, outlier_fraction=0.3)
        res = solve_joint(pb, options=OPTIONS)
        bound = crb(pb, truth, inliers=good)
        n_injected += int((~good).sum())
        n_rejected += int((~good & ~res.inliers).sum())
        n_good += int(good.sum())
        n_lost += int((good & ~res.inliers & ~np.array([(o.capture, o.camera) in res.flagged
                                                         for o in pb.observations])).sum())
        worst = {}
        for k, cams in res.captures.items():
            cp = cams.get("thermal")
            if cp is None or cp.flag is not None:
                continue
            _, C = bound.capture_pose_cov("thermal", k)
            e = deviation(cp.joint.T_body_cam, truth.T_body_cam("thermal", k, pb.mounts))
            worst[k] = float(np.abs(e / np.sqrt(np.diag(C))).max())
        for pan, tilt in unseen:
            _, C = bound.pose_cov("thermal", pan, tilt)
            e = deviation(res.T_body_cam("thermal", pan, tilt), truth.chains["ptu"].T_body_cam(pan, tilt))
            worst[f"chain {pan:+.2f},{tilt:+.2f}"] = float(np.abs(e / np.sqrt(np.diag(C))).max())
        _, C = bound.pose_cov("visible")
        e = deviation(res.poses["visible"].T_body_cam, truth.poses["visible"])
        worst["visible"] = float(np.abs(e / np.sqrt(np.diag(C))).max())
        print(f"seed {seed}: worst {max(worst.values()):.1f} bound sigma, flags "
              f"{[(f.capture, f.camera, f.code) for f in res.flags]}")
        assert max(worst.values()) < BROKEN_SIGMA, (seed, {k: v for k, v in worst.items() if v >= BROKEN_SIGMA})
    assert n_rejected >= 0.99 * n_injected
    assert n_lost <= 0.01 * n_good


def test_options_of_the_consensus_and_the_integrity_test_are_checked():
    with pytest.raises(ValueError, match="integrity_false_alarm"):
        JointOptions(integrity_false_alarm=0.0)
    with pytest.raises(ValueError, match="ambiguity_chi2"):
        JointOptions(ambiguity_chi2=-1.0)
    with pytest.raises(ValueError, match="max_integrity_rounds"):
        JointOptions(max_integrity_rounds=-1)
