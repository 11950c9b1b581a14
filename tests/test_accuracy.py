"""Accuracy against truth and honesty of the reported sigmas, on the bundled demo session (tools/bench_accuracy.py).

- end to end: `calibrate` on scans/roaz2_demo (0.1 deg scan, 6 usable captures) against its truth.yaml; every pose
  error is within 4 of its reported sigma per axis (sigma with the registration term, as calibration.yaml has it).
  The absolute acceptance figures (2 mm / 0.3 mrad ...) belong to the benchmark at FARO resolution.
- statistical: the demo's JointProblem (cameras, targets, captures, which target each capture sees) with fresh
  Gaussian inputs per seed at the true state: the reported sigma agrees with the empirical spread, the error with
  the Cramer-Rao bound, with and without a common registration error. With N seeds the RMS of a per-axis error is
  known to a relative 1/sqrt(2N); the tolerances are 3 of those (N = 30: +-0.39), so these checks catch a sigma
  that is off by a factor ~1.5 or more, and the benchmark's 200 seeds resolve the 20% goal.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow   # end-to-end calibrations and statistical solves

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import bench_accuracy as bench  # noqa: E402  (tools/bench_accuracy.py)

DEMO = ROOT / "scans" / "roaz2_demo"
N_SEEDS = 30
Z = 3.0


@pytest.fixture(scope="module")
def demo():
    return bench.end_to_end(DEMO)


def test_demo_truth_is_matched(demo):
    info = demo["info"]
    assert info["unmatched_scan_targets"] == 0
    assert info["n_captures"] >= 5 and info["n_observations"] >= 40


@pytest.mark.parametrize("kind", ["T_body_scan", "visible", "thermal_capture", "chain_unseen"])
def test_end_to_end_errors_within_reported_sigma(demo, kind):
    rows = demo[kind]
    assert rows, f"no {kind} pose in the demo result"
    e = np.array([r["error"] for r in rows])
    z = np.abs(np.array([r["normalised"] for r in rows]))
    print(f"{kind}: worst error {np.round(np.abs(e).max(0)[:3] * 1e3, 3)} mm "
          f"{np.round(np.abs(e).max(0)[3:] * 1e3, 3)} mrad, worst |e/sigma| {np.round(z.max(0), 2)}")
    assert z.max() < 4
    # physical sanity on top of the normalised check: a sigma cannot hide a gross error
    assert np.abs(e[:, :3]).max() < 0.006 and np.abs(e[:, 3:]).max() < 0.002


def test_crb_and_reported_sigma_agree_at_the_solution(demo):
    """The reported covariance is (J^T J)^-1 at the estimate, the bound the same at the truth: a few % apart."""
    for kind in ("visible", "chain_unseen"):
        for r in demo[kind]:
            assert np.allclose(r["sigma"], r["crb_sigma"], rtol=0.1), (kind, r)


@pytest.fixture(scope="module")
def statistics(demo):
    reg = demo["run"].side.registration
    return bench.statistical(demo["run"].problem, demo["state"], N_SEEDS, variants=("clean", "registration"),
                             registration=(reg.cov_at_fiducials, reg.centroid_body), jobs=1)


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["clean", "registration"])
def test_sigma_matches_the_spread_and_error_the_bound(statistics, variant):
    stat = statistics[variant]
    assert not stat["failed"], f"solves failed for seeds {stat['failed']}"
    slack = bench.slack(N_SEEDS, Z)
    for kind in ("visible", "chain_unseen", "capture_joint"):
        s = stat[kind]
        sigma_emp, err_crb = np.array(s["sigma_emp"]), np.array(s["err_crb"])
        print(f"{variant} {kind}: sigma/emp {np.round(sigma_emp, 3)}, err/CRB {np.round(err_crb, 3)} "
              f"(slack {slack:.2f})")
        assert np.all(np.abs(sigma_emp - 1) <= slack), f"{variant} {kind}: sigma/empirical {sigma_emp}"
        assert np.all(err_crb <= 1.1 + slack), f"{variant} {kind}: error/CRB {err_crb}"
        assert not s["broken_unflagged"], (f"{variant} {kind}: seeds {s['broken_unflagged']} have a pose that "
                                           f"is not flagged off by > {bench.BROKEN_SIGMA} bound sigma")
        # the reported sigma is the bound (solution within noise of the truth): per axis within 10%
        assert np.allclose(s["mean_sigma"], s["crb_sigma"], rtol=0.1)
    # clean inputs: a flag is a false alarm of the integrity test (1e-4 per capture; ~500 tests here)
    assert len(stat["flags"]) <= 1, stat["flags"]


def test_synthesised_inputs_follow_their_covariances(demo):
    """The statistical tier's generator: at the truth, the whitened detection residuals are unit normal, the
    outlier variant replaces the stated share, and a registration error moves the priors rigidly."""
    from lasercal.solve.joint import _Model

    problem, truth = demo["run"].problem, demo["state"]
    rng = np.random.default_rng(5)
    z = []
    for _ in range(20):
        pb, good, _ = bench.synthesise(problem, truth, rng)
        assert good.all()
        _, norm = _Model(pb, truth, good).observation_residuals(truth)
        z.append(norm)
    z = np.concatenate(z)
    assert np.mean(z ** 2) == pytest.approx(2.0, rel=4 / np.sqrt(z.size))   # chi2 with 2 dof: mean 2, sd 2
    pb, good, _ = bench.synthesise(problem, truth, rng, outlier_fraction=0.3)
    assert (~good).sum() == round(0.3 * len(good))
    reg = demo["run"].side.registration
    c = reg.centroid_body
    pb, _, d = bench.synthesise(problem, truth, rng, registration=(reg.cov_at_fiducials * 100, c))
    rigid = d[:3] + np.cross(d[3:], truth.targets_body - c)      # v + w x (p - c), first order
    assert np.linalg.norm(d[:3]) > 1e-4
    # the rest is the prior noise: within 5 sigma of each target's prior (quadrant targets on a coarse scan have
    # sigmas of several mm)
    prior_sigma = np.sqrt(np.einsum("nii->ni", problem.targets_cov))
    assert np.all(np.abs(pb.targets_body - truth.targets_body - rigid) < 5 * prior_sigma + 1e-4)
