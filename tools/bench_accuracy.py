"""Accuracy benchmark: the ROAZ II geometry of the seed (320x240 thermal on a pan-tilt without pose return, a fixed
1278x958 visible camera, targets 5-10 m away, 2 mm scan range noise), errors against the simulator's truth, the
reported sigmas and the Cramer-Rao bound, beside the seed's Tables I and II.

Two tiers:

1. END-TO-END (``--seeds``, default 5): each seed renders a session with lasercal.sim (FARO-like 0.036 deg scan,
   auto window, 12 captures; cached under out/bench/accuracy/ and reused) and runs the real
   lasercal.pipeline.calibrate. Per axis (x y z roll pitch yaw, body axes, FORMATS.md deviation) it compares with
   the truth: T_body_scan at the site (the true targets mapped with the estimate and with the truth; rotation
   error), the visible camera, each thermal capture's own estimate, and the pan-tilt chain at angles that were
   never captured. Acceptance (issue): T_body_scan within 2 mm / 0.3 mrad; visible 3 mm / 0.5 mrad; each thermal
   capture 5 mm / 1 mrad; chain at unseen angles 5 mm / 1 mrad, per axis.
2. STATISTICAL (``--stat-seeds``, default 200): the geometry of the first end-to-end session (its JointProblem:
   cameras, targets, captures, angles, which targets each capture sees) with fresh synthetic inputs per seed:
   detections = projection of the TRUE targets with the TRUE poses + Gaussian noise of each detection's
   covariance; target priors = truth + noise of ``targets_cov``; angles = truth + the angle prior's noise. Solved
   with lasercal.solve.joint.solve_joint. Three variants: "clean"; "outliers" (30% of the detections replaced by
   random pixels or by the image of another target); "registration" (the target priors also moved by one common
   rigid registration error drawn from the session's ``registration.cov_at_fiducials``; the fixed camera's and the
   chain's pose and sigma are read back from calibration.yaml as ``lasercal calibrate`` writes it and
   ``lasercal pose`` computes them, :func:`stored_calibration`).

Definitions (per axis, pooled over the poses of a kind and the seeds): RMS error; mean reported sigma; CRB sigma
(``crb(problem, true_state)``, the same Jacobian at the true parameters; for "outliers" at the surviving good
detections); ``err/CRB`` = RMS(e / sigma_CRB); ``sigma/emp`` = 1 / RMS(e / sigma_reported) (1: the reported sigma
is the empirical spread). A capture the solve flags and leaves out (``JointResult.flags``: ambiguous, no detection
supports it, or it fails its leave-one-capture-out test) is not a measurement: its pose is counted, not scored. A
seed is "broken and unflagged" when a pose that is not flagged is off by more than 5 bound sigmas on an axis (the
bound: the CRB, at the surviving good detections for "outliers", with the registration term for "registration").
Goals: err/CRB <= 1.1 (clean) and <= 1.2 (outliers); |sigma/emp - 1| <= 0.2; no seed broken and unflagged. The RMS of
N samples is known to a relative 1/sqrt(2N) (1 sigma): the tables state the slack 2.5/sqrt(2N) (N seeds; poses of
one seed are correlated, so N, not N x poses) and a ratio passes within goal + slack.

Seed tables: Table I (fixed camera position, 20 images) is compared with the thermal captures' own estimates,
Table II (pan and tilt changed) with the chain at unseen angles; ratio = seed / ours (goal >= 10 on every axis).

Prints markdown tables and writes JSON (out/bench/bench_accuracy.json, atomically).

  .venv/bin/python tools/bench_accuracy.py            # 5 end-to-end seeds (renders ~1 min each once), 200 stat.
  .venv/bin/python tools/bench_accuracy.py --quick    # ~2 min: 2 seeds at a 0.1 deg scan, 50 statistical seeds
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shlex
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's lasercal, not the one the venv's editable install points at
SCHEMA_VERSION = 1
AXES = ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad")
AXIS_LABELS = ("x", "y", "z", "roll", "pitch", "yaw")

SEED_TABLE_I = (0.00366, 0.04077, 0.02456, 0.00003, 0.00580, 0.00967)
"""ROAZ II paper (seed 003), Table I: standard deviation with the camera at a fixed position (20 images);
x y z in m, roll pitch yaw in rad (the paper lists roll pitch yaw first)."""
SEED_TABLE_II = (0.00756, 0.02131, 0.01119, 0.00220, 0.01045, 0.00547)
"""Table II: standard deviation with pan and tilt changed and the camera placed at the same known position."""

ACCEPTANCE = {"T_body_scan": (0.002, 0.0003), "visible": (0.003, 0.0005), "thermal_capture": (0.005, 0.001),
              "chain_unseen": (0.005, 0.001)}
"""(translation m, rotation rad) per axis, from the issue."""

GOAL_ERR_CRB = {"clean": 1.1, "outliers": 1.2, "registration": 1.1}
GOAL_SIGMA_EMP = 0.2
SLACK_Z = 2.5
OUTLIER_FRACTION = 0.3
BROKEN_SIGMA = 5.0
"""A seed is "broken" when a pose that the solve did not flag is off by more than this many bound sigmas on an axis
(issue 18's acceptance: none over 200 seeds with 30 % outliers)."""
BROKEN_SIGMA_OLD = 10.0
"""The looser count of the earlier reports (any pose, flagged or not, off by more than this), kept to compare."""
START_RAD_M = (0.0087, 0.02)
"""Default start of the statistical solves: the truth moved by 0.5 deg and 2 cm (see :func:`perturbed_start`). The
pipeline's own start (``--start pipeline``) is the PnP-derived chain with the nominal inner factors, up to 20 mrad
off at some angles: the robust stage can then settle with whole captures rejected, which is a convergence question,
not the estimator's statistics (the end-to-end tier shows it when it happens).
"""
MATCH_M = 0.05
"""A scan target is the true target within this distance (body frame)."""


def slack(n: int, z: float = SLACK_Z) -> float:
    """Relative sampling half-width of an RMS over ``n`` independent Gaussian samples (z standard errors)."""
    return z / (2.0 * max(n, 1)) ** 0.5


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true",
                   help="2 end-to-end seeds at a 0.1 deg scan and 50 statistical seeds (about 2 minutes)")
    p.add_argument("--seeds", type=int, default=None, help="end-to-end seeds (default 5, --quick 2)")
    p.add_argument("--first-seed", type=int, default=1, help="first end-to-end seed (default 1)")
    p.add_argument("--stat-seeds", type=int, default=None, help="statistical seeds (default 200, --quick 50)")
    p.add_argument("--step-deg", type=float, default=None,
                   help="scan step, degrees (default 0.036 = FARO 1/5 resolution; --quick 0.1)")
    p.add_argument("--captures", type=int, default=12, help="captures per session (default 12)")
    p.add_argument("--cache", default=str(ROOT / "out" / "bench" / "accuracy"),
                   help="folder of the rendered sessions (default out/bench/accuracy)")
    p.add_argument("--no-end-to-end", action="store_true", help="skip tier 1 (the statistical tier still needs "
                                                                "the first seed's session)")
    p.add_argument("--stat-first-seed", type=int, default=10_000,
                   help="first seed of the statistical tier's random inputs (default 10000; another value draws an "
                        "independent sample)")
    p.add_argument("--variants", default=",".join(VARIANTS),
                   help=f"comma-separated variants of the statistical tier (default {','.join(VARIANTS)})")
    p.add_argument("--jobs", type=int, default=2, help="worker processes of the statistical tier (default 2)")
    p.add_argument("--start", choices=("truth", "pipeline"), default="truth",
                   help="start of the statistical solves: the truth moved by 0.5 deg / 2 cm (default), or the "
                        "pipeline's own initial values on the real session")
    p.add_argument("--out", default=str(ROOT / "out" / "bench" / "bench_accuracy.json"), help="result JSON")
    a = p.parse_args(argv)
    a.seeds = a.seeds if a.seeds is not None else (2 if a.quick else 5)
    a.stat_seeds = a.stat_seeds if a.stat_seeds is not None else (50 if a.quick else 200)
    a.step_deg = a.step_deg if a.step_deg is not None else (0.1 if a.quick else 0.036)
    a.variants = tuple(v.strip() for v in a.variants.split(",") if v.strip())
    unknown = sorted(set(a.variants) - set(VARIANTS))
    if unknown or not a.variants:
        p.error(f"--variants: {', '.join(unknown) or 'none given'}; expected some of {', '.join(VARIANTS)}")
    return a


# --- truth ----------------------------------------------------------------------------------------------------------

def true_chain_reported_scale(truth: dict, ptu: str = "ptu"):
    """The true chain in the scale of the reported angles: ``true = reported + offset`` folded into the factors."""
    from lasercal.geometry.pantilt import PanTiltChain
    from lasercal.geometry.pose import T_from_pose_dict, rot_y, rot_z

    c = truth["pan_tilts"][ptu]
    off_pan, off_tilt = c.get("zero_offset_rad", (0.0, 0.0))
    return PanTiltChain(T_from_pose_dict(c["T_body_pan"]) @ rot_z(off_pan),
                        T_from_pose_dict(c["T_pan_tilt"]) @ rot_y(off_tilt), T_from_pose_dict(c["T_tilt_cam"]))


def match_targets(targets_body, truth: dict) -> list:
    """Index of the true scene target (into ``truth['targets']``) of each scan target, None when none is within
    MATCH_M."""
    import numpy as np

    scene = [(i, np.asarray(t["center_body"], float)) for i, t in enumerate(truth["targets"]) if not t["fiducial"]]
    out = []
    for p in np.asarray(targets_body, float):
        d = [float(np.linalg.norm(p - c)) for _, c in scene]
        k = int(np.argmin(d))
        out.append(scene[k][0] if d[k] < MATCH_M else None)
    return out


def true_state(problem, truth: dict):
    """The JointState of the truth for ``problem`` (a JointProblem built by calibrate from a simulated session)."""
    import numpy as np

    from lasercal.geometry.pose import T_from_pose_dict
    from lasercal.solve.joint import JointState

    poses = {c: T_from_pose_dict(truth["cameras"][c]["T_body_cam"]) for c, m in problem.mounts.items()
             if m == "body"}
    chains = {p: true_chain_reported_scale(truth, p) for p in problem.pan_tilts}
    angles = {}
    for k in problem.captures:
        angles[k] = {}
        for p in problem.angles.get(k, {}):
            if p not in chains:
                continue
            off = np.asarray(truth["pan_tilts"][p].get("zero_offset_rad", (0.0, 0.0)), float)
            true_rad = np.asarray(truth["captures"][k]["pan_tilt"][p]["true_rad"], float)
            angles[k][p] = tuple(float(v) for v in true_rad - off)
    idx = match_targets(problem.targets_body, truth)
    targets = np.array([truth["targets"][i]["center_body"] if i is not None else problem.targets_body[j]
                        for j, i in enumerate(idx)], float)
    return JointState(poses, chains, angles, targets), sum(i is None for i in idx)


def unseen_angles(captured, n: int = 6, min_sep_rad: float = 0.03) -> list:
    """Up to ``n`` (pan, tilt) inside the captured range, each at least ``min_sep_rad`` from every captured one."""
    import numpy as np

    a = np.asarray(captured, float).reshape(-1, 2)
    lo, hi = a.min(axis=0), a.max(axis=0)
    cands = [(p, t) for t in np.linspace(lo[1], hi[1], 5)[1:-1] for p in np.linspace(lo[0], hi[0], 7)[1:-1]]
    cands = [c for c in cands if np.min(np.linalg.norm(a - np.array(c), axis=1)) >= min_sep_rad]
    if len(cands) > n:
        cands = [cands[i] for i in np.linspace(0, len(cands) - 1, n).round().astype(int)]
    return [(float(p), float(t)) for p, t in cands]


def registration_jacobian(T_body_cam, centroid_body):
    from lasercal.geometry.lie import pivot_motion_jacobian

    return pivot_motion_jacobian(T_body_cam[:3, 3], centroid_body)


def with_registration(T_body_cam, cov6, reg_cov, centroid_body):
    A = registration_jacobian(T_body_cam, centroid_body)
    return cov6 + A @ reg_cov @ A.T


# --- tier 1: end to end ---------------------------------------------------------------------------------------------

def session_dir(cache: Path, seed: int, step_deg: float, n_captures: int) -> Path:
    return Path(cache) / f"seed{seed:03d}_step{step_deg:g}_cap{n_captures}"


def ensure_session(cache: Path, seed: int, step_deg: float, n_captures: int) -> Path:
    """The rendered session of a seed, rendered when not cached (simulate_session is atomic)."""
    from lasercal.model import load_robot
    from lasercal.sim.session import SimOptions, simulate_session

    out = session_dir(cache, seed, step_deg, n_captures)
    if (out / "truth.yaml").is_file() and (out / "session.yaml").is_file():
        return out
    say(f"rendering seed {seed}: {n_captures} captures, {step_deg} deg scan -> {out}")
    t0 = time.perf_counter()
    simulate_session(load_robot(ROOT / "robots" / "roaz2.yaml"), out,
                     SimOptions(seed=seed, n_captures=n_captures, scan_step_deg=step_deg, write_ply=False,
                                e57_spherical=False))
    say(f"  rendered in {time.perf_counter() - t0:.0f} s")
    return out


def _pose_row(err, sigma, crb_sigma=None) -> dict:
    import numpy as np

    row = {"error": [float(v) for v in err], "sigma": [float(v) for v in sigma]}
    if crb_sigma is not None:
        row["crb_sigma"] = [float(v) for v in crb_sigma]
    row["normalised"] = [float(v) for v in np.asarray(err) / np.asarray(sigma)]
    return row


def end_to_end(session_path: Path) -> dict:
    """Calibrate one simulated session and compare everything with its truth.

    Returns {"T_body_scan": [row], "visible": [row], "thermal_capture": [rows], "chain_unseen": [rows], "info"}
    with row = {"error": (6,), "sigma": (6,), "crb_sigma": (6,), "normalised": (6,)} (x y z m, roll pitch yaw rad).
    Also "run": the CalibrationRun and "truth" (not serialised).
    """
    import numpy as np
    import yaml
    from scipy.spatial.transform import Rotation

    from lasercal.geometry.pose import T_from_pose_dict, deviation, invert, transform_points
    from lasercal.model import load_session
    from lasercal.pipeline.calibrate import calibrate
    from lasercal.solve.covariance import sigma6
    from lasercal.solve.joint import crb

    truth = yaml.safe_load((session_path / "truth.yaml").read_text())
    t0 = time.perf_counter()
    run = calibrate(load_session(session_path))
    t_cal = time.perf_counter() - t0
    reg, res, problem, cal = run.side.registration, run.result, run.problem, run.calibration
    state, n_unmatched = true_state(problem, truth)
    bound = crb(problem, state, inliers=res.inliers)
    C_reg, c_reg = reg.cov_at_fiducials, reg.centroid_body
    out = {"T_body_scan": [], "visible": [], "thermal_capture": [], "chain_unseen": []}

    # T_body_scan at the site: the true targets (fiducials and scene) mapped with the estimate and the truth
    T_true = T_from_pose_dict(truth["T_body_scan"])
    centres = np.array([t["center_body"] for t in truth["targets"]], float)
    fid = np.array([t["center_body"] for t in truth["targets"] if t["fiducial"]], float)
    rot = Rotation.from_matrix(reg.T_body_scan[:3, :3] @ T_true[:3, :3].T).as_rotvec()
    at_centroid = transform_points(reg.T_body_scan, transform_points(invert(T_true), c_reg[None]))[0] - c_reg
    moved = transform_points(reg.T_body_scan, transform_points(invert(T_true), centres)) - centres
    out["T_body_scan"].append({**_pose_row(np.concatenate([at_centroid, rot]), reg.sigma_at_fiducials),
                               "worst_target_m": [float(v) for v in np.abs(moved).max(axis=0)],
                               "fiducial_centroid_m": [float(v) for v in fid.mean(axis=0)]})
    # visible (sigma with the registration, as in calibration.yaml)
    for name, cam in cal.cameras.items():
        if cam.mount != "body":
            continue
        T = cam.T_body_cam
        err = deviation(T, T_from_pose_dict(truth["cameras"][name]["T_body_cam"]))
        sig = np.array([cam.sigma[k] for k in AXES])
        _, Cb = bound.pose_cov(name)
        out["visible"].append({**_pose_row(err, sig, sigma6(with_registration(T, Cb, C_reg, c_reg))),
                               "camera": name})
    # thermal captures: each capture's own estimate
    cam_ptu = {c: m for c, m in problem.mounts.items() if m != "body"}
    for cid, cams in cal.captures.items():
        for name, cr in cams.items():
            if name not in cam_ptu:
                continue
            err = deviation(cr.T_body_cam, T_from_pose_dict(truth["captures"][cid]["cameras"][name]["T_body_cam"]))
            sig = np.array([cr.sigma[k] for k in AXES])
            _, Cb = bound.capture_pose_cov(name, cid)
            out["thermal_capture"].append({**_pose_row(err, sig, sigma6(with_registration(cr.T_body_cam, Cb, C_reg,
                                                                                         c_reg))),
                                           "capture": cid, "camera": name, "n_points": cr.n_points})
    # the chain at angles never captured
    for name, ptu in cam_ptu.items():
        chain_true = state.chains[ptu]
        captured = [a[ptu] for a in state.angles.values() if ptu in a]
        for pan, tilt in unseen_angles(captured):
            T, C = res.pose_cov(name, pan, tilt)
            _, Cb = bound.pose_cov(name, pan, tilt)
            err = deviation(T, chain_true.T_body_cam(pan, tilt))
            out["chain_unseen"].append({**_pose_row(err, sigma6(with_registration(T, C, C_reg, c_reg)),
                                                    sigma6(with_registration(T, Cb, C_reg, c_reg))),
                                        "pan_rad": pan, "tilt_rad": tilt, "camera": name})
    out["info"] = {"session": str(session_path), "seed": truth.get("seed"), "calibrate_s": round(t_cal, 2),
                   "n_observations": len(problem.observations), "n_outliers": len(res.outliers),
                   "n_targets": len(problem.targets_body), "n_captures": len(problem.captures),
                   "chi2_reduced": float(res.chi2_reduced), "unmatched_scan_targets": n_unmatched,
                   "registration_rms_m": float(reg.rms_m), "warnings": list(run.warnings)}
    out["run"], out["truth"], out["state"] = run, truth, state
    return out


def e2e_summary(runs: list) -> dict:
    """Per kind and axis over all seeds and poses: worst |error|, RMS error, RMS reported sigma, worst |e/sigma|,
    and the acceptance verdict."""
    import numpy as np

    out = {}
    for kind, (tol_m, tol_rad) in ACCEPTANCE.items():
        rows = [r for run in runs for r in run[kind]]
        if not rows:
            continue
        e = np.array([r["error"] for r in rows])
        s = np.array([r["sigma"] for r in rows])
        tol = np.array([tol_m] * 3 + [tol_rad] * 3)
        worst = np.abs(e).max(axis=0)
        if kind == "T_body_scan":  # the worst target at the site rather than the fiducials' centroid
            worst[:3] = np.max([r["worst_target_m"] for r in rows], axis=0)
        out[kind] = {"n": len(rows), "worst_abs": worst.tolist(), "rms": np.sqrt((e ** 2).mean(0)).tolist(),
                     "rms_sigma": np.sqrt((s ** 2).mean(0)).tolist(),
                     "worst_normalised": np.abs(e / s).max(axis=0).tolist(), "tolerance": tol.tolist(),
                     "pass": bool(np.all(worst <= tol))}
        if "crb_sigma" in rows[0]:
            c = np.array([r["crb_sigma"] for r in rows])
            out[kind]["rms_crb"] = np.sqrt((c ** 2).mean(0)).tolist()
    return out


# --- tier 2: statistical --------------------------------------------------------------------------------------------

def synthesise(problem, truth, rng, *, outlier_fraction: float = 0.0, registration=None,
               start_rad_m: tuple | None = START_RAD_M):
    """Fresh inputs on the geometry of ``problem`` at the true state ``truth`` (JointState).

    Detections: projection of the true target with the true pose + N(0, obs.cov); target priors: truth +
    N(0, targets_cov); angles: truth + N(0, angle_sigma_rad). ``outlier_fraction``: that share of the detections
    replaced (half by a uniformly random pixel, half by the image of another target in view, with the claimed
    target kept: a wrong match). ``registration``: (cov_at_fiducials (6, 6), centroid_body (3,)): the priors are
    moved by one rigid error (v, w) ~ N(0, cov) about the centroid, ``p -> c + exp(w) (p - c) + v``.

    Returns (JointProblem, good (n_obs,) bool: the detections that were not replaced, registration error (6,)).
    """
    import numpy as np

    from lasercal.geometry.lie import exp_so3
    from lasercal.solve.joint import Observation

    obs = problem.observations
    n = len(obs)
    uv = np.zeros((n, 2))
    for c, cam in problem.cameras.items():
        idx = np.array([i for i, o in enumerate(obs) if o.camera == c and o.target >= 0], int)
        for k in sorted({obs[i].capture for i in idx}):
            sel = idx[[obs[i].capture == k for i in idx]]
            T = truth.T_body_cam(c, k, problem.mounts)
            p_cam = (truth.targets_body[[obs[i].target for i in sel]] - T[:3, 3]) @ T[:3, :3]
            uv[sel] = cam.project(p_cam)
    good = np.array([o.target >= 0 for o in obs], bool)
    noisy = []
    for i, o in enumerate(obs):
        if o.target < 0:
            noisy.append(o)
            continue
        noisy.append(Observation(o.capture, o.camera, o.target,
                                 uv[i] + np.linalg.cholesky(o.cov) @ rng.standard_normal(2), o.cov))
    if outlier_fraction > 0:
        usable = np.flatnonzero(good)
        bad = rng.choice(usable, size=int(round(outlier_fraction * len(usable))), replace=False)
        for i in bad:
            o = obs[i]
            cam = problem.cameras[o.camera]
            fake = None
            if rng.random() < 0.5:  # the image of another target in view: a wrong match
                T = truth.T_body_cam(o.camera, o.capture, problem.mounts)
                others = [j for j in range(len(truth.targets_body)) if j != o.target]
                p_cam = (truth.targets_body[others] - T[:3, 3]) @ T[:3, :3]
                uvo = cam.project(p_cam)
                inside = np.flatnonzero(cam.in_image(uvo) & (p_cam[:, 2] > 0.5))
                if inside.size:
                    fake = uvo[rng.choice(inside)] + np.linalg.cholesky(o.cov) @ rng.standard_normal(2)
            if fake is None:
                fake = rng.uniform([0, 0], [cam.width - 1, cam.height - 1])
            noisy[i] = Observation(o.capture, o.camera, o.target, fake, o.cov)
            good[i] = False
    L = np.linalg.cholesky(problem.targets_cov)
    priors = truth.targets_body + np.einsum("nij,nj->ni", L, rng.standard_normal(truth.targets_body.shape))
    reg_err = np.zeros(6)
    if registration is not None:
        C, c = registration
        reg_err = np.linalg.cholesky(C + 1e-30 * np.eye(6)) @ rng.standard_normal(6)
        priors = c + (priors - c) @ exp_so3(reg_err[3:]).T + reg_err[:3]
    angles = {k: {p: tuple(float(v) for v in np.asarray(a) + rng.normal(scale=problem.angle_sigma_rad[p], size=2))
                  for p, a in truth.angles[k].items()} for k in problem.captures}
    initial = problem.initial if start_rad_m is None else perturbed_start(problem, truth, rng, *start_rad_m)
    return replace(problem, observations=noisy, targets_body=priors, angles=angles, initial=initial), good, reg_err


def perturbed_start(problem, truth, rng, angle_rad: float, dist_m: float) -> dict:
    """``initial`` of a JointProblem: the true fixed-camera poses and chain factors, each moved by a random rotation
    of ``angle_rad`` and a shift of ``dist_m`` (the chain's inner factors by a third of that)."""
    import numpy as np

    from lasercal.geometry.pantilt import PanTiltChain
    from lasercal.geometry.pose import perturb

    def move(T, a, d):
        u, v = rng.normal(size=3), rng.normal(size=3)
        return perturb(T, np.concatenate([d * v / np.linalg.norm(v), a * u / np.linalg.norm(u)]))

    out = {c: move(truth.poses[c], angle_rad, dist_m) for c, m in problem.mounts.items() if m == "body"}
    for p, ch in truth.chains.items():
        out[p] = PanTiltChain(move(ch.T_body_pan, angle_rad, dist_m), move(ch.T_pan_tilt, angle_rad / 3, dist_m / 3),
                              move(ch.T_tilt_cam, angle_rad / 3, dist_m / 3))
    return out


def stored_calibration(result, problem, registration):
    """The solution as ``lasercal calibrate`` stores it, read back: calibration.yaml's bytes (the pipeline's
    :func:`calibration_from_solution`, the registration's covariance ``(cov_at_fiducials, centroid_body)`` included)
    loaded with the strict reader. Its ``pose_cov`` is what ``lasercal pose --json`` prints."""
    from types import SimpleNamespace

    import numpy as np
    import yaml

    from lasercal.model.calibration import calibration_from_dict, calibration_yaml_bytes
    from lasercal.pipeline.calibrate import calibration_from_solution

    robot = SimpleNamespace(name="bench", body_frame="base_link", path="bench.yaml",
                            cameras={c: SimpleNamespace(frame=f"{c}_optical", mount=m)
                                     for c, m in problem.mounts.items()})
    reg = SimpleNamespace(T_body_scan=np.eye(4), rms_m=0.0, cov_at_fiducials=registration[0],
                          centroid_body=registration[1])
    content, _ = calibration_yaml_bytes(calibration_from_solution(robot, reg, problem, result), command="bench")
    return calibration_from_dict(yaml.safe_load(content), "bench calibration.yaml")


def _stat_poses(result, truth, problem, unseen, registration=None, undetermined=()):
    """{kind: [(error (6,), sigma (6,), key, flagged)]} for the fixed cameras, the chain at unseen angles and the
    per-capture joint poses of the pan-tilt camera. With ``registration`` the sigma includes the registration term,
    and the fixed cameras and the chain take pose and sigma from the calibration.yaml round trip
    (:func:`stored_calibration`): exactly what ``lasercal pose`` reports. ``flagged``: the solve left that capture
    out and said so (``JointResult.flags``), so its pose is not a measurement (always False for the fixed cameras);
    the chain's poses at unseen angles are flagged when its pan-tilt is in ``undetermined`` (calibrate's
    determination test, :func:`lasercal.solve.diagnostics.check_chains`, would refuse to publish it)."""

    from lasercal.geometry.pose import deviation
    from lasercal.solve.covariance import sigma6

    def sig(T, C):
        return sigma6(C if registration is None else with_registration(T, C, *registration))

    stored = stored_calibration(result, problem, registration) if registration is not None else None

    def pose(c, pan=None, tilt=None):
        if stored is None:
            T, C = result.pose_cov(c, pan, tilt)
            return T, sig(T, C)
        T, C = stored.pose_cov(c, pan or 0.0, tilt or 0.0)
        return T, sigma6(C)

    out = {"visible": [], "chain_unseen": [], "capture_joint": []}
    for c, m in problem.mounts.items():
        if m == "body":
            T, s = pose(c)
            out["visible"].append((deviation(T, truth.poses[c]), s, c, False))
        else:
            for pan, tilt in unseen:
                T, s = pose(c, pan, tilt)
                out["chain_unseen"].append((deviation(T, truth.chains[m].T_body_cam(pan, tilt)), s,
                                            f"{pan:.3f},{tilt:.3f}", m in undetermined))
            flagged = getattr(result, "flagged", set())
            for k, cams in result.captures.items():
                if c in cams:
                    cp = cams[c].joint
                    out["capture_joint"].append((deviation(cp.T_body_cam, truth.T_body_cam(c, k, problem.mounts)),
                                                 sig(cp.T_body_cam, cp.cov), k, (k, c) in flagged))
    return out


def _crb_poses(bound, truth, problem, unseen, registration=None):
    """{kind: {key: CRB sigma (6,)}} matching :func:`_stat_poses`."""
    from lasercal.solve.covariance import sigma6

    def sig(T, C):
        return sigma6(C if registration is None else with_registration(T, C, *registration))

    out = {"visible": {}, "chain_unseen": {}, "capture_joint": {}}
    for c, m in problem.mounts.items():
        if m == "body":
            out["visible"][c] = sig(*bound.pose_cov(c))
        else:
            for pan, tilt in unseen:
                out["chain_unseen"][f"{pan:.3f},{tilt:.3f}"] = sig(*bound.pose_cov(c, pan, tilt))
            for k in problem.captures:
                if any(o.capture == k and o.camera == c for o in problem.observations):
                    out["capture_joint"][k] = sig(*bound.capture_pose_cov(c, k))
    return out


VARIANTS = ("clean", "outliers", "registration")


def _stat_seed(task):
    """One statistical solve (a process-pool task): (variant, seed index, context) -> rows and detection counts."""
    import numpy as np

    from lasercal.errors import LasercalError
    from lasercal.solve.diagnostics import check_chains
    from lasercal.solve.joint import JointOptions, crb, solve_joint

    variant, s, ctx = task
    problem, truth, registration, unseen, first_seed, start = ctx
    rng = np.random.default_rng([first_seed, s, VARIANTS.index(variant)])
    reg_used = registration if variant == "registration" else None
    pb, good, reg_err = synthesise(problem, truth, rng,
                                   outlier_fraction=OUTLIER_FRACTION if variant == "outliers" else 0.0,
                                   registration=reg_used, start_rad_m=start)
    try:
        res = solve_joint(pb, options=JointOptions(own_estimates=False))
    except (LasercalError, np.linalg.LinAlgError) as exc:
        return variant, s, None, None, str(exc)
    bound = None
    if variant == "outliers":
        bound = _crb_poses(crb(problem, truth, inliers=good), truth, problem, unseen)
    rej = ~res.inliers
    usable = np.array([o.target >= 0 for o in pb.observations], bool)
    in_flagged = np.array([(o.capture, o.camera) in res.flagged for o in pb.observations], bool)
    found = {"injected": int((~good).sum()), "rejected_injected": int((rej & ~good).sum()),
             "rejected_good": int((rej & good & usable).sum()),
             "rejected_good_in_flagged": int((rej & good & usable & in_flagged).sum())}
    flags = []
    for f in res.flags:
        sel = np.array([o.capture == f.capture and o.camera == f.camera for o in pb.observations], bool)
        flags.append({"capture": f.capture, "camera": f.camera, "code": f.code, "n_good": int((sel & good).sum()),
                      "n_wrong": int((sel & ~good).sum())})
    # the injected draws that dominate some errors, normalised (RMS 1 over many seeds): the mean of the captures'
    # angle noise (the chain's pan/tilt zero at unseen angles) and the common registration error
    noise = np.array([np.subtract(pb.angles[k][p], truth.angles[k][p]) / problem.angle_sigma_rad[p]
                      for k in problem.captures for p in truth.angles.get(k, {})]).reshape(-1, 2)
    draws = {"mean_angle_noise": (noise.mean(0) * np.sqrt(len(noise))).tolist() if len(noise) else [0.0, 0.0]}
    if reg_used is not None:
        draws["registration"] = (reg_err / np.sqrt(np.diag(reg_used[0]))).tolist()
    # calibrate's determination test: a chain the solve's inliers leave undetermined is refused there, not published
    commanded = {p: [a[p] for a in truth.angles.values() if p in a] for p in problem.pan_tilts}
    undetermined = {c.pan_tilt for c in check_chains(pb, res, commanded) if not c.determined}
    found["undetermined_chains"] = len(undetermined)
    return (variant, s, _stat_poses(res, truth, problem, unseen, reg_used, undetermined),
            (bound, found, flags, draws), None)


def statistical(problem, truth, n_seeds: int, *, registration=None, variants=VARIANTS, first_seed: int = 10_000,
                start_rad_m=START_RAD_M, jobs: int = 1, progress=None) -> dict:
    """Tier 2 on the geometry of ``problem`` with the true state ``truth``; see the module docstring.

    ``registration``: (cov_at_fiducials, centroid_body) of the session (needed by the "registration" variant);
    ``jobs``: worker processes. Returns {variant: {kind: {"rms", "mean_sigma", "crb_sigma", "err_crb",
    "err_crb_clean", "sigma_emp", "n_seeds", "n_poses", "slack", "pass_err_crb", "pass_sigma_emp", "broken" (seeds
    with any pose > 10 bound sigma), "broken_unflagged" (seeds with an unflagged pose > BROKEN_SIGMA),
    "n_flagged_poses", "n_flagged_poses_off"}, "detections" (how many injected were rejected, good ones lost),
    "flags" (every flagged capture: seed, capture, camera, code, its good and wrong detections), "failed"},
    "time_s"}. The statistics of a kind are over its unflagged poses.
    """
    import numpy as np

    from lasercal.solve.joint import crb

    say_ = progress or (lambda msg: None)
    captured = [a[p] for k, a in truth.angles.items() for p in a]
    unseen = unseen_angles(captured) if captured else []
    bound0 = crb(problem, truth)
    clean_bound = _crb_poses(bound0, truth, problem, unseen)
    reg_bound = _crb_poses(bound0, truth, problem, unseen, registration) if registration else None
    variants = [v for v in variants if v != "registration" or registration is not None]
    ctx = (problem, truth, registration, unseen, first_seed, start_rad_m)
    tasks = [(v, s, ctx) for v in variants for s in range(n_seeds)]
    t0 = time.perf_counter()
    results = []
    if jobs > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(jobs) as pool:
            for i, r in enumerate(pool.map(_stat_seed, tasks, chunksize=4)):
                results.append(r)
                if (i + 1) % 50 == 0:
                    say_(f"  {i + 1}/{len(tasks)} solves, {(time.perf_counter() - t0) / (i + 1):.2f} s each")
    else:
        for i, t in enumerate(tasks):
            results.append(_stat_seed(t))
            if (i + 1) % 50 == 0:
                say_(f"  {i + 1}/{len(tasks)} solves, {(time.perf_counter() - t0) / (i + 1):.2f} s each")
    out = {}
    for variant in variants:
        acc = {}       # kind -> list of (e, sigma, crb, clean crb, seed, flagged)
        found = {"injected": 0, "rejected_injected": 0, "rejected_good": 0, "rejected_good_in_flagged": 0,
                 "undetermined_chains": 0}
        flags = []
        draws = {}     # name -> per seed normalised draw
        failed = []
        for v, s, rows, extra, err in results:
            if v != variant:
                continue
            if rows is None:
                failed.append(s)
                say_(f"  {variant} seed {s}: solve failed: {err}")
                continue
            bound = reg_bound if variant == "registration" else clean_bound
            if variant == "outliers":
                bound = extra[0]
            for k in found:
                found[k] += extra[1][k]
            flags += [{"seed": s, **f} for f in extra[2]]
            for k, v in extra[3].items():
                draws.setdefault(k, []).append(v)
            for kind, poses in rows.items():
                for e, sig, key, flagged in poses:
                    acc.setdefault(kind, []).append((e, sig, bound[kind][key], clean_bound[kind][key], s, flagged))
        n_ok = n_seeds - len(failed)
        sl = slack(n_ok)
        out[variant] = {}
        for kind, rows in acc.items():
            z_all = np.array([np.abs(np.asarray(r[0]) / np.asarray(r[2])).max() for r in rows])
            broken = sorted({r[4] for r, z in zip(rows, z_all) if z > BROKEN_SIGMA_OLD})
            broken_unflagged = sorted({r[4] for r, z in zip(rows, z_all) if z > BROKEN_SIGMA and not r[5]})
            flagged_off = sum(1 for r, z in zip(rows, z_all) if r[5] and z > BROKEN_SIGMA)
            n_flagged = sum(1 for r in rows if r[5])
            rows = [r for r in rows if not r[5]]   # a flagged pose is not a measurement: counted, not scored
            e = np.array([r[0] for r in rows])
            sig = np.array([r[1] for r in rows])
            cb = np.array([r[2] for r in rows])
            cb0 = np.array([r[3] for r in rows])
            err_crb = np.sqrt(((e / cb) ** 2).mean(0))
            sigma_emp = 1.0 / np.sqrt(((e / sig) ** 2).mean(0))
            goal = GOAL_ERR_CRB[variant]
            out[variant][kind] = {
                "n_seeds": n_ok, "n_poses": len(rows) // max(n_ok, 1), "slack": sl,
                "rms": np.sqrt((e ** 2).mean(0)).tolist(), "mean_sigma": sig.mean(0).tolist(),
                "crb_sigma": np.sqrt((cb ** 2).mean(0)).tolist(), "err_crb": err_crb.tolist(),
                "err_crb_clean": np.sqrt(((e / cb0) ** 2).mean(0)).tolist(), "sigma_emp": sigma_emp.tolist(),
                "goal_err_crb": goal, "pass_err_crb": bool(np.all(err_crb <= goal + sl)),
                "pass_sigma_emp": bool(np.all(np.abs(sigma_emp - 1) <= max(GOAL_SIGMA_EMP, sl))),
                "broken": broken, "broken_unflagged": broken_unflagged, "n_flagged_poses": n_flagged,
                "n_flagged_poses_off": flagged_off}
        out[variant]["detections"] = found
        out[variant]["flags"] = flags
        out[variant]["draws_rms"] = {k: np.sqrt((np.array(v) ** 2).mean(0)).tolist() for k, v in draws.items()}
        out[variant]["failed"] = failed
    out["time_s"] = time.perf_counter() - t0
    return out


# --- tables ---------------------------------------------------------------------------------------------------------

def flag_summary(variant: str, v: dict, n_seeds: int) -> str:
    """One line per variant: detections rejected and lost, captures flagged (by code, with how many good detections
    they had), and the seeds with an unflagged pose off by more than BROKEN_SIGMA bound sigmas."""
    from collections import Counter

    kinds = [s for s in v.values() if isinstance(s, dict) and "broken" in s]
    unflagged = sorted({b for s in kinds for b in s["broken_unflagged"]})
    broken = sorted({b for s in kinds for b in s["broken"]})
    d, flags = v["detections"], v["flags"]
    codes = Counter(f["code"] for f in flags)
    good = Counter(f["n_good"] for f in flags)
    off = sum(s.get("n_flagged_poses_off", 0) for s in kinds)
    parts = [f"{variant}:"]
    if d["injected"]:
        parts.append(f"{d['rejected_injected']} of {d['injected']} injected rejected,")
    parts.append(f"{d['rejected_good']} good detections rejected ({d['rejected_good_in_flagged']} of them in flagged "
                 f"captures), {len(v['failed'])} solves failed;")
    if d.get("undetermined_chains"):
        parts.append(f"{d['undetermined_chains']} chains undetermined after the flags (calibrate would refuse them: "
                     f"their poses at unseen angles are counted as flagged);")
    parts.append(f"{len(flags)} captures flagged and left out"
                 + (f" ({', '.join(f'{n} {c}' for c, n in sorted(codes.items()))}; good detections they had: "
                    f"{', '.join(f'{n}x{g}' for g, n in sorted(good.items()))}; {off} of their poses > "
                    f"{BROKEN_SIGMA:g} bound sigma off)" if flags else "") + ";")
    parts.append(f"**{len(unflagged)}** of {n_seeds} seeds broken and unflagged (a pose not flagged off by > "
                 f"{BROKEN_SIGMA:g} bound sigma){': ' + str(unflagged) if unflagged else ''}; {len(broken)} with any "
                 f"pose > {BROKEN_SIGMA_OLD:g} sigma.")
    dr = v.get("draws_rms", {})
    if dr:
        names = {"mean_angle_noise": ("pan", "tilt"), "registration": AXIS_LABELS}
        parts.append("Injected draws, RMS / sigma over the seeds (1 expected; the chain's yaw and pitch at unseen "
                     "angles follow the first, every pose with the registration term the second): " + "; ".join(
                         f"{k.replace('_', ' ')} " + " ".join(f"{lab} {x:.3f}" for lab, x in zip(names[k], vals))
                         for k, vals in dr.items()))
    return " ".join(parts)


def _fmt(v, axis: int) -> str:
    return f"{v * 1e3:.3f}"  # mm or mrad


def e2e_table(summary: dict) -> str:
    lines = ["| pose | n | axis | worst \\|err\\| | RMS err | RMS sigma | RMS CRB | worst \\|e/sigma\\| | tolerance "
             "| pass |", "|---|---|---|---|---|---|---|---|---|---|"]
    for kind, s in summary.items():
        for a, lab in enumerate(AXIS_LABELS):
            unit = "mm" if a < 3 else "mrad"
            crb = _fmt(s["rms_crb"][a], a) if "rms_crb" in s else "-"
            ok = "yes" if s["worst_abs"][a] <= s["tolerance"][a] else "**NO**"
            lines.append(f"| {kind if a == 0 else ''} | {s['n'] if a == 0 else ''} | {lab} ({unit}) | "
                         f"{_fmt(s['worst_abs'][a], a)} | {_fmt(s['rms'][a], a)} | {_fmt(s['rms_sigma'][a], a)} | "
                         f"{crb} | {s['worst_normalised'][a]:.2f} | {_fmt(s['tolerance'][a], a)} | {ok} |")
    return "\n".join(lines)


def stat_table(stat: dict) -> str:
    lines = ["| variant | pose | axis | RMS err | mean sigma | CRB sigma | err/CRB | err/CRB(clean) | sigma/emp |",
             "|---|---|---|---|---|---|---|---|---|"]
    for variant, kinds in stat.items():
        if not isinstance(kinds, dict):
            continue
        for kind, s in kinds.items():
            if not isinstance(s, dict) or "rms" not in s:
                continue
            for a, lab in enumerate(AXIS_LABELS):
                unit = "mm" if a < 3 else "mrad"
                ec = s["err_crb"][a]
                se = s["sigma_emp"][a]
                ec_s = f"{ec:.3f}" if ec <= s["goal_err_crb"] + s["slack"] else f"**{ec:.3f}**"
                se_s = f"{se:.3f}" if abs(se - 1) <= max(GOAL_SIGMA_EMP, s["slack"]) else f"**{se:.3f}**"
                lines.append(f"| {variant if a == 0 and kind == next(iter(kinds)) else ''} | "
                             f"{kind if a == 0 else ''} | {lab} ({unit}) | {_fmt(s['rms'][a], a)} | "
                             f"{_fmt(s['mean_sigma'][a], a)} | {_fmt(s['crb_sigma'][a], a)} | {ec_s} | "
                             f"{s['err_crb_clean'][a]:.3f} | {se_s} |")
    return "\n".join(lines)


def seed_table(summary: dict) -> tuple[str, dict]:
    """Ours (RMS error against truth) beside the seed's Tables I and II; ratio = seed / ours (goal >= 10)."""
    rows = [("Table I", SEED_TABLE_I, "thermal_capture", "each thermal capture's own estimate"),
            ("Table II", SEED_TABLE_II, "chain_unseen", "the chain at unseen pan-tilt angles")]
    lines = ["| seed table | ours | axis | seed | ours (RMS err) | ours (RMS sigma) | seed / ours | >= 10x |",
             "|---|---|---|---|---|---|---|---|"]
    verdict = {}
    for name, table, kind, what in rows:
        if kind not in summary:
            continue
        s = summary[kind]
        ratios = []
        for a, lab in enumerate(AXIS_LABELS):
            unit = "mm" if a < 3 else "mrad"
            ours = max(s["rms"][a], 1e-12)
            r = table[a] / ours
            ratios.append(r)
            lines.append(f"| {name if a == 0 else ''} | {what if a == 0 else ''} | {lab} ({unit}) | "
                         f"{_fmt(table[a], a)} | {_fmt(s['rms'][a], a)} | {_fmt(s['rms_sigma'][a], a)} | "
                         f"{r:.1f} | {'yes' if r >= 10 else '**NO**'} |")
        verdict[name] = {"ours": kind, "seed": list(table), "ratio": ratios, "pass": bool(min(ratios) >= 10)}
    return "\n".join(lines), verdict


# --- main -----------------------------------------------------------------------------------------------------------

def _write_json_atomic(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=1)
        f.write("\n")
    os.replace(tmp, path)


def main(argv=None) -> int:
    args = parse_args(argv)

    import lasercal

    t_start = time.perf_counter()
    say(f"lasercal {lasercal.__version__} from {Path(lasercal.__file__).parent}")
    cache = Path(args.cache)
    seeds = list(range(args.first_seed, args.first_seed + max(args.seeds, 1)))
    if args.no_end_to_end:
        seeds = seeds[:1]
    from lasercal.errors import UndeterminedError

    runs, failures, refused = [], [], []
    for seed in seeds:
        path = ensure_session(cache, seed, args.step_deg, args.captures)
        say(f"seed {seed}: calibrate {path}")
        try:
            r = end_to_end(path)
        except UndeterminedError as exc:  # calibrate refuses a chain the data do not determine: counted, not a crash
            refused.append({"seed": seed, "session": str(path), "error": str(exc), "subjects": list(exc.subjects)})
            say(f"  REFUSED: {exc}")
            continue
        except Exception as exc:  # a crash of calibrate is a finding: reported and counted, the others go on
            import traceback

            failures.append({"seed": seed, "session": str(path), "error": f"{type(exc).__name__}: {exc}",
                             "where": traceback.format_exc().strip().splitlines()[-3].strip()})
            say(f"  FAILED: {type(exc).__name__}: {exc}")
            continue
        i = r["info"]
        say(f"  {i['calibrate_s']:.0f} s, {i['n_observations']} detections, {i['n_outliers']} outliers, "
            f"chi2/dof {i['chi2_reduced']:.2f}")
        runs.append(r)
    if not runs:
        say(f"error: no seed calibrated: {len(refused)} refused (chain not determined), {len(failures)} failed: "
            f"{refused + failures}")
        return 1
    summary = e2e_summary(runs)
    first = runs[0]
    reg = first["run"].side.registration
    say(f"statistical tier: {args.stat_seeds} seeds on the geometry of seed {seeds[0]} "
        f"({len(first['run'].problem.observations)} detections)")
    stat = statistical(first["run"].problem, first["state"], args.stat_seeds,
                       registration=(reg.cov_at_fiducials, reg.centroid_body), jobs=args.jobs,
                       first_seed=args.stat_first_seed, variants=args.variants,
                       start_rad_m=None if args.start == "pipeline" else START_RAD_M, progress=say)
    seed_md, seed_verdict = seed_table(summary)
    e2e_md, stat_md = e2e_table(summary), stat_table(stat)
    n_stat = min((s["n_seeds"] for v in stat.values() if isinstance(v, dict) for s in v.values()
                  if isinstance(s, dict) and "n_seeds" in s), default=0)
    print(f"## End to end: {len(runs)} of {len(seeds)} seeds ({len(refused)} refused, {len(failures)} failed), "
          f"{args.step_deg} deg scan, {args.captures} captures "
          f"(errors against truth; mm and mrad)\n\n{e2e_md}\n")
    for f in failures:
        print(f"- seed {f['seed']}: calibrate FAILED: {f['error']} ({f['where']})")
    for f in refused:
        print(f"- seed {f['seed']}: calibrate REFUSED (not determined: {', '.join(f['subjects'])}): {f['error']}")
    for r in runs:
        i = r["info"]
        print(f"- seed {i['seed']}: {i['n_observations']} detections, {i['n_outliers']} rejected, chi2/dof "
              f"{i['chi2_reduced']:.2f}, calibrate {i['calibrate_s']:.0f} s")
    print()
    print(f"## Beside the seed (ROAZ II paper, Tables I and II)\n\n{seed_md}\n")
    print(f"## Statistical: {n_stat} seeds on the geometry of seed {seeds[0]} (slack {slack(n_stat):.3f} = "
          f"{SLACK_Z}/sqrt(2N); goals err/CRB <= 1.1 clean, 1.2 outliers; |sigma/emp - 1| <= 0.2)\n\n{stat_md}\n")
    for variant in VARIANTS:
        if variant in stat:
            print(f"- {flag_summary(variant, stat[variant], n_stat)}")
    print()
    result = {
        "schema_version": SCHEMA_VERSION,
        "generated": {"time": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
                      "lasercal_version": lasercal.__version__,
                      "lasercal_path": str(Path(lasercal.__file__).parent),
                      "command": " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv])},
        "settings": {"seeds": seeds, "step_deg": args.step_deg, "captures": args.captures,
                     "stat_seeds": args.stat_seeds, "stat_first_seed": args.stat_first_seed,
                     "outlier_fraction": OUTLIER_FRACTION, "slack_z": SLACK_Z, "broken_sigma": BROKEN_SIGMA,
                     "units": "m and rad; axes x y z roll pitch yaw (body, FORMATS.md deviation)"},
        "end_to_end": {"summary": summary, "failures": failures, "refused": refused,
                       "runs": [{k: v for k, v in r.items() if k not in ("run", "truth", "state")} for r in runs]},
        "seed_tables": seed_verdict,
        "statistical": stat,
        "time_s": round(time.perf_counter() - t_start, 1),
    }
    _write_json_atomic(Path(args.out), json.loads(json.dumps(result, default=float)))
    say(f"wrote {args.out} ({result['time_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
