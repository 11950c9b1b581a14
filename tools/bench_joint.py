"""Joint solver speed and equality against another version of lasercal, in one process.

Loads a second copy of lasercal from ``--baseline DIR`` (a checkout or worktree; its ``lasercal/`` package is copied
to a temporary directory under the name ``lasercal_baseline``: the solve and geometry layers import relatively), then
solves the same problems with both, alternating, ``--repeat`` times each:

- ``clean``: tests/test_joint.py's ``make_problem(1)`` (the ``solved`` fixture: 10 captures of a thermal camera on
  a pan-tilt, a fixed visible camera, 40 targets, a start 3 deg / 0.1 m off), Huber loss;
- ``outliers``: ``make_problem(11, outlier_fraction=0.3)``;
- ``encoders``: ``make_problem(5, encoders=True)``;
- ``epipolar``: ``make_problem(2, epipolar=True)`` with ``epipolar_weight=1`` (the epipolar rows and their
  finite-difference Jacobian), from 0.5 deg / 2 cm.

Prints per problem the median CPU time (process time: the solve runs on one BLAS thread, so on a shared machine this
is what it costs, where the wall time is mostly waiting) and the median wall time of each version, the ratio of the
CPU times (this tree / baseline; below 1 is faster) and whether the two results are identical: every number of the
state, the covariance, the residuals, the inlier set, the own estimates and the Cramer-Rao bound at the truth,
compared bit for bit (the largest difference otherwise). Read the ratios, not the seconds; the two versions run
interleaved so that load affects both alike.

    .venv/bin/python tools/bench_joint.py --baseline ../main            # a worktree against main
    .venv/bin/python tools/bench_joint.py --baseline /work/base --repeat 5

A baseline from before JointOptions (the robust loss on JointProblem, the tuning as solve_joint keywords) is
handled: the problem is rebuilt in the baseline's own types either way.
"""

from __future__ import annotations

import argparse
import importlib
import shutil
import statistics
import sys
import tempfile
import time
from dataclasses import fields
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's lasercal, not the one the venv's editable install points at


def load_baseline(tree: Path, into: Path):
    """Import ``tree/lasercal`` as the package ``lasercal_baseline`` (copied into ``into``)."""
    src = tree / "lasercal"
    if not (src / "solve" / "joint.py").is_file():
        sys.exit(f"error: {src}/solve/joint.py not found: give --baseline the root of a lasercal checkout")
    shutil.copytree(src, into / "lasercal_baseline", ignore=shutil.ignore_patterns("__pycache__"))
    sys.path.insert(0, str(into))
    return (importlib.import_module("lasercal_baseline.solve.joint"),
            importlib.import_module("lasercal_baseline.geometry.camera"),
            importlib.import_module("lasercal_baseline.geometry.pantilt"))


def problems():
    """name -> (JointProblem, truth JointState, JointOptions of this tree)."""
    sys.path.insert(0, str(ROOT / "tests"))
    import test_joint as tj

    from lasercal.solve.joint import JointOptions, JointProblem

    huber = JointOptions(loss="huber")
    scene = tj.Scene()
    out = {}
    for name, seed, kw in (("clean", 1, {}), ("outliers", 11, dict(outlier_fraction=0.3)),
                           ("encoders", 5, dict(encoders=True)),
                           ("epipolar", 2, dict(epipolar=True, init_angle_rad=0.5 * 3.141592653589793 / 180,
                                                init_dist_m=0.02))):
        problem, truth, _ = tj.make_problem(seed, scene=scene, **kw)
        if name == "epipolar":
            problem = JointProblem(**{**problem.__dict__, "epipolar_weight": 1.0})
        out[name] = (problem, truth, huber)
    return out


def to_baseline(problem, truth, options, joint, camera, pantilt):
    """The same problem and truth in the baseline's types, and a solve function with the same options."""
    def cam(c):
        return camera.CameraModel(c.width, c.height, c.K, c.dist, c.distortion_model, c.name)

    def chain(ch):
        return pantilt.PanTiltChain(ch.T_body_pan, ch.T_pan_tilt, ch.T_tilt_cam)

    def state(s):
        return joint.JointState({k: v for k, v in s.poses.items()}, {k: chain(v) for k, v in s.chains.items()},
                                {k: dict(v) for k, v in s.angles.items()}, s.targets_body.copy())

    obs = [joint.Observation(o.capture, o.camera, o.target, o.uv, o.cov) for o in problem.observations]
    initial = {k: chain(v) if hasattr(v, "T_body_pan") else v for k, v in problem.initial.items()}
    kw = dict(cameras={k: cam(v) for k, v in problem.cameras.items()}, mounts=dict(problem.mounts),
              targets_body=problem.targets_body, targets_cov=problem.targets_cov, captures=list(problem.captures),
              angles=problem.angles, encoders=dict(problem.encoders), angle_sigma_rad=dict(problem.angle_sigma_rad),
              observations=obs, epipolar=list(problem.epipolar), initial=initial,
              epipolar_weight=problem.epipolar_weight, epipolar_sigma_px=problem.epipolar_sigma_px)
    if hasattr(joint, "JointOptions"):
        names = {f.name for f in fields(joint.JointOptions)}
        opts = joint.JointOptions(**{f.name: getattr(options, f.name) for f in fields(options) if f.name in names})
        pb = joint.JointProblem(**kw)

        def solve():
            return joint.solve_joint(pb, options=opts)
    else:   # before JointOptions: the loss on the problem, the rest as keywords of solve_joint
        pb = joint.JointProblem(**kw, loss=options.loss, loss_scale_px=options.loss_scale_px,
                                outlier_threshold=options.outlier_threshold,
                                scale_covariance_by_chi2=options.scale_covariance_by_chi2)

        def solve():
            return joint.solve_joint(pb, reject_outliers=options.reject_outliers, own_estimates=options.own_estimates,
                                     max_outlier_rounds=options.max_outlier_rounds, jacobian=options.jacobian)
    return pb, state(truth), solve


def numbers(result, bound):
    """Every number of a result (and of a Cramer-Rao bound), flattened, in a fixed order."""
    import numpy as np

    st = result.state
    parts = [st.targets_body, result.covariance.matrix, result.residuals_px, result.normalised,
             result.inliers.astype(float), result.targets_cov, result.epipolar_px,
             [result.cost, result.chi2_reduced, result.n_iterations, result.n_residuals], bound.matrix]
    parts += [st.poses[k] for k in sorted(st.poses)]
    parts += [getattr(st.chains[k], f) for k in sorted(st.chains) for f in ("T_body_pan", "T_pan_tilt", "T_tilt_cam")]
    parts += [st.angles[k][p] for k in sorted(st.angles) for p in sorted(st.angles[k])]
    for k in sorted(result.captures):
        for c in sorted(result.captures[k]):
            cp = result.captures[k][c]
            parts += [cp.joint.T_body_cam, cp.joint.cov, [cp.rms_px, cp.worst_px, cp.n_points, cp.n_outliers]]
            if cp.own is not None:
                parts += [cp.own.T_body_cam, cp.own.cov, cp.own_cov_pixels, [cp.own_rms_px]]
    return np.concatenate([np.asarray(p, dtype=np.float64).ravel() for p in parts])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline", type=Path, required=True, help="root of the lasercal checkout to compare with")
    p.add_argument("--repeat", type=int, default=3, help="solves per problem and version (default 3)")
    p.add_argument("--only", nargs="*", help="problem names (default all: clean outliers encoders epipolar)")
    args = p.parse_args(argv)

    import numpy as np

    from lasercal.solve.joint import _single_thread_blas, crb, solve_joint

    with tempfile.TemporaryDirectory(prefix="bench_joint_") as tmp:
        joint_b, camera_b, pantilt_b = load_baseline(args.baseline.resolve(), Path(tmp))
        print(f"this tree: {ROOT}\nbaseline:  {args.baseline.resolve()}\n")
        print("| problem | this tree CPU s | wall s | baseline CPU s | wall s | ratio (CPU) | identical |")
        print("|---|---|---|---|---|---|---|")
        all_same, ratios = True, []
        for name, (problem, truth, options) in problems().items():
            if args.only and name not in args.only:
                continue
            pb_b, truth_b, solve_b = to_baseline(problem, truth, options, joint_b, camera_b, pantilt_b)
            t_new, t_old, c_new, c_old = [], [], [], []
            for _ in range(args.repeat):
                t0, c0 = time.perf_counter(), time.process_time()
                r_new = solve_joint(problem, options=options)
                t_new.append(time.perf_counter() - t0)
                c_new.append(time.process_time() - c0)
                t0, c0 = time.perf_counter(), time.process_time()
                r_old = solve_b()
                t_old.append(time.perf_counter() - t0)
                c_old.append(time.process_time() - c0)
            with _single_thread_blas():
                a = numbers(r_new, crb(problem, truth, inliers=r_new.inliers))
                b = numbers(r_old, joint_b.crb(pb_b, truth_b, inliers=r_old.inliers))
            same = a.shape == b.shape and np.array_equal(a, b, equal_nan=True)
            if same:
                verdict = f"yes ({a.size} numbers)"
            elif a.shape == b.shape:
                verdict = f"NO: max |diff| {np.nanmax(np.abs(a - b)):.3g} over {a.size} numbers"
            else:
                verdict = f"NO: {a.size} numbers against {b.size}"
            all_same &= same
            m_new, m_old = statistics.median(c_new), statistics.median(c_old)
            ratios.append(m_new / m_old)
            print(f"| {name} | {m_new:.3f} | {statistics.median(t_new):.3f} | {m_old:.3f} | "
                  f"{statistics.median(t_old):.3f} | {m_new / m_old:.3f} | {verdict} |", flush=True)
        print(f"\ngeometric mean of the CPU-time ratios: {float(np.exp(np.mean(np.log(ratios)))):.3f} "
              f"({args.repeat} interleaved solves per problem and version, one process)")
        print("\nInner loop: one evaluation of the residuals and the Jacobian at the start (median CPU ms of "
              f"{EVALUATIONS} per round, {args.repeat * 3} interleaved rounds)\n")
        print("| problem | this tree ms | baseline ms | ratio |")
        print("|---|---|---|---|")
        for name, (problem, truth, options) in problems().items():
            if args.only and name not in args.only:
                continue
            pb_b, _, _ = to_baseline(problem, truth, options, joint_b, camera_b, pantilt_b)
            a, b = evaluation_ms(problem, pb_b, joint_b, args.repeat * 3)
            print(f"| {name} | {a:.2f} | {b:.2f} | {a / b:.3f} |", flush=True)
    return 0 if all_same else 1


EVALUATIONS = 20
"""Evaluations per timing round of the inner loop (a round also builds the model once, as each fit does)."""


def evaluation_ms(problem, problem_b, joint_b, rounds: int) -> tuple[float, float]:
    """Median CPU milliseconds of one residual + Jacobian evaluation (this tree, baseline), 1e-3 from the start."""
    import numpy as np

    from lasercal.solve import joint

    active = np.ones(len(problem.observations), bool)
    times: dict = {"new": [], "old": []}
    with joint._single_thread_blas():
        for _ in range(rounds):
            for key, mod, pb in (("new", joint, problem), ("old", joint_b, problem_b)):
                c0 = time.process_time()
                model = mod._Model(pb, pb.initial_state(), active)
                x = model.x0() + 1e-3
                for _ in range(EVALUATIONS):
                    model._cache_x = None
                    model._evaluate(x)
                times[key].append((time.process_time() - c0) / EVALUATIONS * 1e3)
    return statistics.median(times["new"]), statistics.median(times["old"])


if __name__ == "__main__":
    sys.exit(main())
