"""Capture-plan benchmark: does `lasercal plan` predict the sigma `calibrate` reports, and do planned captures beat
random ones and the demo's sweep?

Per seed (the ROAZ II robot, robots/roaz2.yaml; the simulator draws the site, the true mounting and the scan from
the seed, so every session of one seed shares them):

1. ``demo``: a session of today's demo plan (lasercal.sim "calibration" sweep, ``--captures`` captures, fixed camera
   every ``--fixed-every``-th);
2. ``plan``: `plan` on that session's scan chooses ``--captures`` positions (A-optimal, candidates on the demo
   sweep's own range: pan -0.45..0.45, tilt -0.2..0.1 rad, 0.05 rad grid); ``random``: as many distinct positions
   drawn uniformly from the same candidates (those that see 5 or more targets); ``fewer``: the fewest planned
   captures whose predicted sigma (with the registration) reaches the demo plan's on the pan-tilt camera's x, y, z
   and roll (its pitch and yaw at pan = tilt = 0 rest on the captures' angle priors without pose return, 2 mrad /
   sqrt(N), which fewer captures cannot beat; the fixed camera's follows the number of its own images);
3. each is rendered (``--positions``) and calibrated with the real ``calibrate``; its sigma is predicted by
   ``plan --evaluate`` on the session itself (the nominal poses, as before a field day) and, as a second figure,
   from the session's own calibration (``--calibration``: the poses known, as when re-planning).

Compared per axis (x y z roll pitch yaw; the visible camera and the thermal camera on its chain at pan = tilt = 0):
predicted / reported sigma (goal within 20 %), and RMS over the sessions of error / predicted sigma (goal 1 within
25 %; the RMS of N samples is known to 1/sqrt(2N)). Planned against random and demo: the predicted and the
reported sigma, and the RMS error, with and without the registration's share.

``--jitter-rad`` (default 0.002) is the unit's per-move repeatability in the simulator: calibrate's angle prior for
a unit without pose return is 2 mrad (``pipeline.calibrate.ANGLE_SIGMA_RAD``), so the sessions follow the model
both calibrate and plan assume; with the simulator's own 0.3 mrad the prior-dominated axes are over-predicted by
both alike.

``--fit-noise SEEDS``: refit the detection noise model (``solve.visibility.DETECTION_SIGMA``) on separate seeds: each
image's targets are detected at the truth's predictions and the detections compared with the true projections;
prints the coefficients and the claimed-against-actual ratios.

The simulator draws the fiducials' survey error (the robot file's coordinates against the hull's, N(0, sigma_m^2)
per axis, ``fiducials.sigma_m``, default 1 mm), which the registration's covariance and the prediction count. Sessions
rendered before it (their truth.yaml has no ``fiducial_survey``) are used through ``--source-cache DIR``: a session
missing from ``--cache`` is taken from DIR (only read) and re-surveyed, without rendering (:func:`resurvey`: the
stated coordinates moved by the error the simulator draws now for that seed, so the registration sees the same
stated-minus-true error; valid because that error is independent of every other draw of the session).

``--thermal-only``: the per-seed tier on the robot without its fixed visible camera (the planned positions are the
pan-tilt camera's; renders of seconds, not minutes), sharing the spread tier's demo sessions.

Prints markdown tables; writes out/bench/bench_plan.json atomically.

  .venv/bin/python tools/bench_plan.py                   # 4 seeds, 8 captures, 0.05 deg scan (renders ~5 min/session)
  .venv/bin/python tools/bench_plan.py --fit-noise 101 102
  .venv/bin/python tools/bench_plan.py --seeds 0 --spread-seeds 35 --source-cache OLD/out/bench/plan
  .venv/bin/python tools/bench_plan.py --thermal-only --first-seed 201 --seeds 10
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
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))
AXES = ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad")
LABELS = ("x", "y", "z", "roll", "pitch", "yaw")
PAN_RANGE = (-0.45, 0.45)
TILT_RANGE = (-0.20, 0.10)
"""The demo sweep's grid (lasercal.sim.plans.candidate_angles): the planner gets the same working range."""
FEWER_AXES = [0, 1, 2, 3]
"""x, y, z, roll: the pan-tilt camera's axes that a choice of positions decides (see one_seed)."""
B_RANGE = (0.5, 2.0)
"""Bounds of the fitted size exponent (an edge fit's sigma falls as r^-0.5, an area fit's as r^-1; lit visible
spheres fall faster, their contrast falls with the distance too)."""
GOAL_REPORTED = 0.20
GOAL_SPREAD = 0.25


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=4, help="seeds (default 4)")
    p.add_argument("--first-seed", type=int, default=1)
    p.add_argument("--captures", type=int, default=8, help="captures of the demo plan and of the plan (default 8)")
    p.add_argument("--fixed-every", type=int, default=3, help="fixed camera imaged every N-th capture (default 3)")
    p.add_argument("--step-deg", type=float, default=0.05, help="scan step (default 0.05 deg)")
    p.add_argument("--jitter-rad", type=float, default=0.002, help="pan-tilt per-move repeatability (default 2 mrad)")
    p.add_argument("--cache", default=str(ROOT / "out" / "bench" / "plan"))
    p.add_argument("--out", default=str(ROOT / "out" / "bench" / "bench_plan.json"))
    p.add_argument("--fit-noise", type=int, nargs="*", default=None, metavar="SEED",
                   help="refit the detection noise model on these seeds' demo sessions instead")
    p.add_argument("--no-fewer", action="store_true", help="skip the 'fewer captures' session")
    p.add_argument("--spread-seeds", type=int, default=0, metavar="N",
                   help="also the spread tier: N more seeds (from --spread-first) of the demo sweep with the thermal "
                        "camera alone (fast renders), error against truth over predicted sigma")
    p.add_argument("--spread-first", type=int, default=201)
    p.add_argument("--check-resurvey", type=int, nargs="*", default=None, metavar="SEED",
                   help="check the re-survey against the simulator on these spread-tier seeds (paired renders)")
    p.add_argument("--thermal-only", action="store_true",
                   help="the per-seed tier (demo, plan, random, fewer) on the robot without its fixed visible camera "
                        "(renders of seconds instead of minutes; its demo sessions are the spread tier's)"),
    p.add_argument("--source-cache", default=None, metavar="DIR",
                   help="sessions missing from --cache are taken from DIR (read only) and re-surveyed when they were "
                        "rendered without the fiducials' survey error (see resurvey)")
    return p.parse_args(argv)


# --- sessions -------------------------------------------------------------------------------------------------------

def session_path(args, seed: int, name: str) -> Path:
    return Path(args.cache) / (f"seed{seed:03d}_step{args.step_deg:g}_fix{args.fixed_every}_jit{args.jitter_rad:g}"
                               f"_{name}")


def ensure_session(args, seed: int, name: str, positions=None) -> Path:
    """Render a session (cached): the demo sweep, or the given (pan, tilt) positions (the folder name carries a
    hash of them, so a changed plan is rendered anew)."""
    import hashlib

    from lasercal.model import load_robot
    from lasercal.sim.pantilt import PanTiltOptions
    from lasercal.sim.session import SimOptions, simulate_session

    if positions is not None:
        text = ";".join(f"{a:.6f},{b:.6f}" for a, b in positions)
        name = f"{name}_{hashlib.sha1(text.encode()).hexdigest()[:8]}"
    robot_file = main_robot(args)
    name = ("thermal_" if args.thermal_only else "") + name
    out = session_path(args, seed, name)
    if cached_session(args, out, robot_file):
        return out
    opts = SimOptions(seed=seed, n_captures=args.captures, scan_step_deg=args.step_deg, write_ply=False,
                      e57_spherical=False, fixed_camera_every=args.fixed_every,
                      pan_tilt=PanTiltOptions(jitter_rad=args.jitter_rad))
    if positions is not None:
        opts = SimOptions(**{**opts.__dict__, "plan": "positions", "positions": tuple(map(tuple, positions))})
    say(f"  rendering {out.name}")
    t0 = time.perf_counter()
    simulate_session(load_robot(robot_file), out, opts)
    say(f"    {time.perf_counter() - t0:.0f} s")
    return out


def cached_session(args, out: Path, robot_file: Path) -> bool:
    """Whether the session ``out`` is there: rendered into the cache, or made now from the same-named session of
    ``--source-cache`` (:func:`resurvey`). A source session rendered with the survey error is linked as it is."""
    if (out / "truth.yaml").is_file():
        return True
    src = Path(args.source_cache) / out.name if args.source_cache else None
    if src is None or not (src / "truth.yaml").is_file():
        return False
    say(f"  re-surveying {src}")
    resurvey(src, out, robot_file)
    return True


def is_resurveyed(path: Path) -> bool:
    """Whether the session was made by :func:`resurvey` (its truth.yaml says where from)."""
    return "resurveyed_from:" in (path / "truth.yaml").read_text()


def resurvey(src: Path, out: Path, robot_file: Path) -> None:
    """A session of the simulator before the fiducials' survey error (its spheres stand exactly at the robot file's
    coordinates F) made into one with it, without rendering: the robot file of ``out`` states F - e, where
    e = survey_fiducials(robot, rng([seed, SURVEY_STREAM])) - F is the error the simulator draws now for that seed.

    Why this is the simulator's session in distribution: the simulator now puts the spheres at F + e and states F,
    so the registration sees stated - true = -e; here it sees (F - e) - F = -e, the same vector. The survey error
    is drawn from its own stream, independent of everything else (mounting, site, scan noise, images), so the
    images, the scan and every other draw of the cached session are a valid sample alongside it. What differs is
    the constellation itself, F against F + e (1 mm on metres of baseline): the registration's covariance and the
    planner's Jacobian change with it at second order only. truth.yaml keeps the true fiducials at F and gains the
    simulator's ``fiducial_survey`` record (and ``resurveyed_from``); scan, images and streams are symlinks to the
    source, which is only read."""
    import numpy as np
    import yaml

    from lasercal.model import load_robot
    from lasercal.model.yamlio import write_yaml_atomic
    from lasercal.sim.layout import survey_fiducials
    from lasercal.sim.session import SURVEY_STREAM

    truth = yaml.safe_load((src / "truth.yaml").read_text())
    session = yaml.safe_load((src / "session.yaml").read_text())
    robot = load_robot(robot_file)
    data = yaml.safe_load(Path(robot_file).read_text())
    true = {t["id"]: np.asarray(t["center_body"], float) for t in truth["targets"] if t["fiducial"]}
    survey = {}
    if "fiducial_survey" not in truth:
        drawn = survey_fiducials(robot, np.random.default_rng([int(truth["seed"]), SURVEY_STREAM]))
        for f, point in zip(robot.fiducials, data["fiducials"]["points"]):
            if np.abs(true[f.id] - np.asarray(f.xyz_m)).max() > 1e-9:
                raise ValueError(f"{src}: fiducial {f.id} is not at {robot_file}'s coordinates: not a session of "
                                 "the simulator without the survey error")
            e = drawn[f.id] - np.asarray(f.xyz_m, float)
            stated = true[f.id] - e
            point["xyz_m"] = [float(v) for v in stated]
            survey[f.id] = {"sigma_m": float(f.sigma_m), "file_xyz_m": point["xyz_m"],
                            "true_xyz_m": [float(v) for v in true[f.id]], "error_m": [float(v) for v in -e]}
        truth["fiducial_survey"] = survey
    for cam in data["cameras"].values():                       # the intrinsics stay where they are
        cam["intrinsics"] = str((Path(robot_file).parent / cam["intrinsics"]).resolve())
    tmp = out.with_name(f".{out.name}.tmp")
    if tmp.exists():
        import shutil

        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    for entry in src.iterdir():
        if entry.name not in ("session.yaml", "truth.yaml"):
            (tmp / entry.name).symlink_to(entry.resolve())
    write_yaml_atomic(tmp / "robot.yaml", data, header_lines=[f"{robot_file}, fiducials re-surveyed for {src.name}"])
    session["robot"] = "robot.yaml"
    write_yaml_atomic(tmp / "session.yaml", session, header_lines=[f"re-surveyed from {src}"])
    truth["resurveyed_from"] = str(src)
    write_yaml_atomic(tmp / "truth.yaml", truth, header_lines=["ground truth of a re-surveyed lasercal session"])
    os.replace(tmp, out)


# --- one session: calibrate, predict, compare ----------------------------------------------------------------------

def true_chain(truth: dict):
    from bench_accuracy import true_chain_reported_scale

    return true_chain_reported_scale(truth, "ptu")


def calibrated(path: Path) -> dict:
    """Calibrate the session with the real ``calibrate`` (cached beside it: NAME.calibration.yaml and
    NAME.calibrate.json): per camera the reported sigma (with and without the registration) and the error against
    the truth (thermal: the chain at pan = tilt = 0)."""
    import numpy as np
    import yaml

    from lasercal.geometry.pose import T_from_pose_dict, deviation
    from lasercal.model import load_session, write_calibration
    from lasercal.pipeline.calibrate import calibrate

    cache = path.with_name(path.name + ".calibrate.json")
    if cache.is_file():
        return json.loads(cache.read_text())
    truth = yaml.safe_load((path / "truth.yaml").read_text())
    session = load_session(path)
    t0 = time.perf_counter()
    run = calibrate(session)
    out = {"session": str(path), "calibrate_s": time.perf_counter() - t0, "cameras": {},
           "n_observations": len(run.problem.observations), "outliers": len(run.result.outliers),
           "chi2_reduced": float(run.result.chi2_reduced), "captures_used": len(run.calibration.captures),
           "variance_factors": dict(run.details.diagnostics.variance_factors),
           "calibration": str(path.with_name(path.name + ".calibration.yaml"))}
    write_calibration(out["calibration"], run.calibration, "tools/bench_plan.py")
    chain = true_chain(truth)
    for cam, spec in session.robot.cameras.items():
        if cam not in run.result.per_camera:
            continue
        T, reported = run.pose_sigma(cam, 0.0, 0.0)
        if spec.mount == "body":
            err = deviation(T, T_from_pose_dict(truth["cameras"][cam]["T_body_cam"]))
        else:
            err = deviation(T, chain.T_body_cam(0.0, 0.0))
        _, cov_px = run.result.pose_cov(cam, 0.0, 0.0)
        out["cameras"][cam] = {"reported": reported.tolist(), "reported_pixels": np.sqrt(np.diag(cov_px)).tolist(),
                               "error": err.tolist()}
    _write_json_atomic(cache, out)
    return out


def measure(path: Path, fixed_every: int) -> dict:
    """The calibration of the session (:func:`calibrated`) beside its predicted sigma: from the nominal poses, as
    before a field day, and from the session's own calibration (the poses known)."""
    from lasercal.model import load_calibration, load_session
    from lasercal.pipeline.plan import PlanJob, plan_session

    out = calibrated(path)
    out["resurveyed"] = is_resurveyed(path)
    session = load_session(path)
    t0 = time.perf_counter()
    nominal = plan_session(session, PlanJob(evaluate=True, fixed_every=fixed_every, curve=False))
    out["predict_s"] = time.perf_counter() - t0
    known = plan_session(session, PlanJob(evaluate=True, fixed_every=fixed_every, curve=False,
                                          calibration=load_calibration(out["calibration"])))
    for cam, r in out["cameras"].items():
        pn, pk = nominal.prediction.cameras.get(cam), known.prediction.cameras.get(cam)
        r["predicted"] = pn.sigma.tolist() if pn else None
        r["predicted_pixels"] = pn.sigma_pixels.tolist() if pn else None
        r["predicted_known_poses"] = pk.sigma.tolist() if pk else None
    return out


# --- per seed ---------------------------------------------------------------------------------------------------------

def one_seed(args, seed: int) -> dict:
    import numpy as np

    from lasercal.model import load_session
    from lasercal.pipeline.plan import PlanJob, plan_session
    from lasercal.solve.plan import design, plan_captures, predict

    say(f"seed {seed}")
    demo = ensure_session(args, seed, "demo")
    session = load_session(demo)
    t0 = time.perf_counter()
    job = PlanJob(n_captures=args.captures, pan_range=PAN_RANGE, tilt_range=TILT_RANGE, fixed_every=args.fixed_every,
                  curve=False)
    planned = plan_session(session, job)
    t_plan = time.perf_counter() - t0
    cand = planned.candidates["ptu"]
    demo_pred = plan_session(session, PlanJob(evaluate=True, fixed_every=args.fixed_every, curve=False)).prediction
    rng = np.random.default_rng(1000 + seed)
    rand_idx = rng.choice(len(cand.positions), size=args.captures, replace=False)
    positions = {"plan": [c.pan_tilt["ptu"] for c in planned.captures],
                 "random": [tuple(cand.positions[i]) for i in rand_idx]}
    # the fewest planned captures that reach the demo plan's predicted sigma on the pan-tilt camera's x, y, z and roll
    # (FEWER_AXES); its pitch and yaw at pan = tilt = 0 rest on the captures' angle priors when the unit has no pose
    # return (2 mrad / sqrt(N)), which no choice of fewer positions can beat; the fixed camera's sigma follows the
    # number of its own images, which the pan-tilt plan does not choose
    from lasercal.pipeline.plan import plan_options

    options = plan_options(job)
    fewer, by_n = None, {}
    ptu_cam = planned.rig.camera_on("ptu")
    for n in range(3, args.captures + 1):
        d = design(cand, n, options.criterion, options.solver)
        caps = plan_captures([{"ptu": tuple(cand.positions[i])} for i in d.chosen], planned.rig, args.fixed_every)
        pred = predict(planned.rig, planned.targets, caps, options, planned.occluders)
        if ptu_cam not in pred.cameras or not pred.cameras[ptu_cam].determined:
            continue
        by_n[n] = {"positions": [tuple(cand.positions[i]) for i in d.chosen],
                   "predicted": {c: p.sigma.tolist() for c, p in pred.cameras.items()},
                   "predicted_pixels": {c: p.sigma_pixels.tolist() for c, p in pred.cameras.items()}}
        ok = np.all(pred.cameras[ptu_cam].sigma[FEWER_AXES] <= demo_pred.cameras[ptu_cam].sigma[FEWER_AXES]
                    * (1 + 1e-9))
        if ok and fewer is None:
            fewer = {"n": n, **by_n[n]}
    sessions = {"demo": demo, "plan": ensure_session(args, seed, f"plan{args.captures}", positions["plan"]),
                "random": ensure_session(args, seed, f"random{args.captures}", positions["random"])}
    if fewer and fewer["n"] < args.captures and not args.no_fewer:
        sessions["fewer"] = ensure_session(args, seed, f"plan{fewer['n']}", fewer["positions"])
    results = {}
    for name, path in sessions.items():
        say(f"  calibrate {name}: {path.name}")
        try:
            results[name] = measure(path, args.fixed_every)
        except Exception as exc:  # a failed calibration is a finding: reported, the others go on
            import traceback

            results[name] = {"failed": f"{type(exc).__name__}: {exc}",
                             "where": traceback.format_exc().strip().splitlines()[-3:]}
            say(f"    FAILED: {exc}")
            continue
        r = results[name]
        say(f"    calibrate {r['calibrate_s']:.0f} s, predict {r['predict_s']:.1f} s, "
            f"{r['n_observations']} detections, chi2/dof {r['chi2_reduced']:.2f}")
    return {"seed": seed, "plan_s": t_plan, "positions": positions, "fewer": fewer, "planned_by_n": by_n,
            "demo_predicted": {c: p.sigma.tolist() for c, p in demo_pred.cameras.items()},
            "candidates": int(len(cand.positions)), "design": planned.designs["ptu"].__dict__ | {
                "chosen": planned.designs["ptu"].chosen.tolist(), "weights": planned.designs["ptu"].weights.tolist()},
            "sessions": results}


# --- the spread tier --------------------------------------------------------------------------------------------------

def main_robot(args) -> Path:
    """The robot file of the per-seed tier: robots/roaz2.yaml, or its thermal-only copy (``--thermal-only``)."""
    return thermal_robot(args.cache) if args.thermal_only else ROOT / "robots" / "roaz2.yaml"


def thermal_robot(cache: Path) -> Path:
    """robots/roaz2.yaml without the fixed visible camera (its renders are the slow part), in the cache folder."""
    import yaml

    folder = Path(cache) / "robot_thermal"
    if not (folder / "roaz2t.yaml").is_file():
        folder.mkdir(parents=True, exist_ok=True)
        data = yaml.safe_load((ROOT / "robots" / "roaz2.yaml").read_text())
        del data["cameras"]["visible"]
        (folder / "roaz2_thermal.yaml").write_text((ROOT / "robots" / "roaz2_thermal.yaml").read_text())
        (folder / "roaz2t.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    return folder / "roaz2t.yaml"


def spread_seed(args, seed: int) -> dict:
    """One session of the demo sweep with the thermal camera alone: calibrated, predicted, error against truth."""
    from lasercal.model import load_robot
    from lasercal.sim.pantilt import PanTiltOptions
    from lasercal.sim.session import SimOptions, simulate_session

    out = session_path(args, seed, "thermal_demo")
    if not cached_session(args, out, thermal_robot(args.cache)):
        say(f"  rendering {out.name}")
        t0 = time.perf_counter()
        simulate_session(load_robot(thermal_robot(args.cache)), out, SimOptions(
            seed=seed, n_captures=args.captures, scan_step_deg=args.step_deg, write_ply=False, e57_spherical=False,
            pan_tilt=PanTiltOptions(jitter_rad=args.jitter_rad)))
        say(f"    {time.perf_counter() - t0:.0f} s")
    try:
        return {"seed": seed, **measure(out, 1)}
    except Exception as exc:  # reported and counted
        return {"seed": seed, "failed": f"{type(exc).__name__}: {exc}"}


def resurvey_check(args, seed: int) -> dict:
    """The re-survey against the simulator, paired on one seed: the spread tier's session of the seed (rendered with
    the survey error) beside the same seed rendered without it (``fiducial_survey=False``) and re-surveyed
    (:func:`resurvey`). Both carry the same stated-minus-true fiducial error and the same images; their errors
    against the truth should agree to a small part of the predicted sigma."""
    import numpy as np

    from lasercal.model import load_robot
    from lasercal.sim.pantilt import PanTiltOptions
    from lasercal.sim.session import SimOptions, simulate_session

    robot = thermal_robot(args.cache)
    fresh = session_path(args, seed, "thermal_demo")
    if not cached_session(args, fresh, robot):
        spread_seed(args, seed)
    plain = session_path(args, seed, "thermal_demo_nosurvey")
    if not (plain / "truth.yaml").is_file():
        say(f"  rendering {plain.name}")
        simulate_session(load_robot(robot), plain, SimOptions(
            seed=seed, n_captures=args.captures, scan_step_deg=args.step_deg, write_ply=False, e57_spherical=False,
            pan_tilt=PanTiltOptions(jitter_rad=args.jitter_rad), fiducial_survey=False))
    again = session_path(args, seed, "thermal_demo_resurveyed")
    if not (again / "truth.yaml").is_file():
        import yaml

        truth = yaml.safe_load((plain / "truth.yaml").read_text())
        truth.pop("fiducial_survey", None)            # the simulator records the (zero) survey error: drawn anew
        from lasercal.model.yamlio import write_yaml_atomic

        staged = plain.with_name(plain.name + "_staged")
        if not staged.exists():
            staged.mkdir()
            for entry in plain.iterdir():
                if entry.name != "truth.yaml":
                    (staged / entry.name).symlink_to(entry.resolve())
            write_yaml_atomic(staged / "truth.yaml", truth)
        resurvey(staged, again, robot)
    try:
        a, b = measure(fresh, 1), measure(again, 1)
    except Exception as exc:  # reported and counted
        return {"seed": seed, "failed": f"{type(exc).__name__}: {exc}"}
    ca, cb = a["cameras"]["thermal"], b["cameras"]["thermal"]
    pred = np.asarray(ca["predicted"])
    return {"seed": seed, "error_rendered": ca["error"], "error_resurveyed": cb["error"], "predicted": ca["predicted"],
            "predicted_resurveyed": cb["predicted"],
            "difference_over_predicted": ((np.asarray(cb["error"]) - np.asarray(ca["error"])) / pred).tolist()}


def spread_summary(rows: list) -> dict:
    import numpy as np

    ok = [r for r in rows if "cameras" in r and "thermal" in r["cameras"]
          and r["cameras"]["thermal"]["predicted"] is not None]
    if not ok:
        return {"n": 0, "failed": len(rows)}
    err = np.array([r["cameras"]["thermal"]["error"] for r in ok])
    pred = np.array([r["cameras"]["thermal"]["predicted"] for r in ok])
    rep = np.array([r["cameras"]["thermal"]["reported"] for r in ok])
    resurveyed = np.array([bool(r.get("resurveyed")) for r in ok])
    n = len(ok)
    z = np.sqrt(((err / pred) ** 2).mean(0))
    return {"n": n, "failed": len(rows) - n, "rms_err_over_pred": z.tolist(),
            "rms_err_over_reported": np.sqrt(((err / rep) ** 2).mean(0)).tolist(),
            "pred_over_reported_mean": (pred / rep).mean(0).tolist(), "rms_err": np.sqrt((err ** 2).mean(0)).tolist(),
            "rms_pred": np.sqrt((pred ** 2).mean(0)).tolist(), "slack_1sigma": float(1 / np.sqrt(2 * n)),
            "within_goal": bool(np.all(np.abs(z - 1) <= GOAL_SPREAD)),
            "by_source": {name: {"n": int(m.sum()), "rms_err_over_pred": np.sqrt(((err[m] / pred[m]) ** 2).mean(0))
                                 .tolist()} for name, m in (("re-surveyed", resurveyed), ("rendered", ~resurveyed))
                          if m.any()}}


# --- summaries --------------------------------------------------------------------------------------------------------

def summarise(seeds: list) -> dict:
    import numpy as np

    out = {"reported": {}, "spread": {}, "versus": {}, "fewer": []}
    rows = [(s["seed"], kind, cam, r) for s in seeds for kind, res in s["sessions"].items() if "cameras" in res
            for cam, r in res["cameras"].items()]
    for cam in sorted({c for _, _, c, _ in rows}):
        mine = [r for _, _, c, r in rows if c == cam and r["predicted"] is not None]
        pred = np.array([r["predicted"] for r in mine])
        known = np.array([r["predicted_known_poses"] for r in mine])
        rep = np.array([r["reported"] for r in mine])
        err = np.array([r["error"] for r in mine])
        ratio, ratio_k = pred / rep, known / rep
        z = err / pred
        n = len(mine)
        out["reported"][cam] = {"n": n, "ratio_mean": ratio.mean(0).tolist(), "ratio_min": ratio.min(0).tolist(),
                                "ratio_max": ratio.max(0).tolist(),
                                "within_goal": float(np.mean(np.abs(ratio - 1) <= GOAL_REPORTED)),
                                "known_ratio_mean": ratio_k.mean(0).tolist(),
                                "known_ratio_min": ratio_k.min(0).tolist(),
                                "known_ratio_max": ratio_k.max(0).tolist()}
        rms_z = np.sqrt((z ** 2).mean(0))
        out["spread"][cam] = {"n": n, "rms_err_over_pred": rms_z.tolist(), "slack_1sigma": float(1 / np.sqrt(2 * n)),
                              "rms_err_over_reported": np.sqrt(((err / rep) ** 2).mean(0)).tolist(),
                              "within_goal": bool(np.all(np.abs(rms_z - 1) <= GOAL_SPREAD))}
    for cam in sorted({c for _, _, c, _ in rows}):
        per = {}
        for other in ("random", "demo"):
            pairs = [(s["sessions"]["plan"]["cameras"][cam], s["sessions"][other]["cameras"][cam]) for s in seeds
                     if "cameras" in s["sessions"].get("plan", {}) and "cameras" in s["sessions"].get(other, {})
                     and cam in s["sessions"]["plan"]["cameras"] and cam in s["sessions"][other]["cameras"]]
            if not pairs:
                continue

            def gm(key, pairs=pairs):
                return np.exp(np.mean([np.log(np.asarray(b[key]) / np.asarray(a[key])) for a, b in pairs], axis=0))

            e_p = np.sqrt(np.mean([np.square(a["error"]) for a, _ in pairs], axis=0))
            e_o = np.sqrt(np.mean([np.square(b["error"]) for _, b in pairs], axis=0))
            per[other] = {"n": len(pairs), "predicted_ratio": gm("predicted").tolist(),
                          "predicted_pixels_ratio": gm("predicted_pixels").tolist(),
                          "reported_ratio": gm("reported").tolist(),
                          "reported_pixels_ratio": gm("reported_pixels").tolist(),
                          "rms_error_ratio": (e_o / e_p).tolist()}
        out["versus"][cam] = per
    for s in seeds:
        f = s.get("fewer")
        if not f:
            continue
        row = {"seed": s["seed"], "n": f["n"]}
        if "fewer" in s["sessions"] and "cameras" in s["sessions"]["fewer"] and "cameras" in s["sessions"]["demo"]:
            row["reported_over_demo"] = {c: (np.asarray(s["sessions"]["fewer"]["cameras"][c]["reported"])
                                             / np.asarray(s["sessions"]["demo"]["cameras"][c]["reported"])).tolist()
                                         for c in s["sessions"]["fewer"]["cameras"]
                                         if c in s["sessions"]["demo"]["cameras"]}
        out["fewer"].append(row)
    return out


def spread_table(t: dict) -> str:
    if not t.get("n"):
        return f"spread tier: no session calibrated ({t.get('failed', 0)} failed)"
    lines = [f"## Spread tier: {t['n']} seeds of the demo sweep, thermal camera alone ({t['failed']} failed); chain at "
             "pan = tilt = 0", "", "| quantity | " + " | ".join(LABELS) + " |", "|---|" + "---|" * 6,
             f"| RMS error / predicted sigma (goal 1 +- 0.25; 1-sigma sampling {t['slack_1sigma']:.2f}) | "
             f"{_row(t['rms_err_over_pred'])} |",
             f"| RMS error / reported sigma | {_row(t['rms_err_over_reported'])} |",
             f"| mean predicted / reported | {_row(t['pred_over_reported_mean'])} |",
             f"| RMS error (mm, mrad) | {_row([v * 1e3 for v in t['rms_err']], '{:.3f}')} |",
             f"| RMS predicted sigma (mm, mrad) | {_row([v * 1e3 for v in t['rms_pred']], '{:.3f}')} |"]
    for name, b in t.get("by_source", {}).items():
        lines.append(f"| RMS error / predicted, {b['n']} {name} sessions | {_row(b['rms_err_over_pred'])} |")
    return "\n".join(lines)


def resurvey_table(rows: list) -> str:
    import numpy as np

    ok = [r for r in rows if "failed" not in r]
    lines = [f"## Re-survey check: {len(ok)} seeds rendered with the survey error and rendered without it then "
             f"re-surveyed ({len(rows) - len(ok)} failed); thermal chain at pan = tilt = 0", "",
             "| quantity | " + " | ".join(LABELS) + " |", "|---|" + "---|" * 6]
    if ok:
        d = np.array([r["difference_over_predicted"] for r in ok])
        ea = np.array([r["error_rendered"] for r in ok])
        pa = np.array([r["predicted"] for r in ok])
        pb = np.array([r["predicted_resurveyed"] for r in ok])
        lines += [f"| RMS (error re-surveyed - error rendered) / predicted | {_row(np.sqrt((d ** 2).mean(0)))} |",
                  f"| RMS error rendered / predicted | {_row(np.sqrt(((ea / pa) ** 2).mean(0)))} |",
                  f"| mean predicted re-surveyed / rendered | {_row((pb / pa).mean(0), '{:.3f}')} |"]
    return "\n".join(lines)


def _row(vals, fmt="{:.2f}") -> str:
    return " | ".join(fmt.format(v) for v in vals)


def tables(summary: dict, captures: int) -> str:
    lines = ["## Predicted against the sigma calibrate reports (predicted / reported per axis; goal 1 +- 0.20)", "",
             "| camera | n | poses | " + " | ".join(LABELS) + " | sessions within 20 % on every axis |",
             "|---|---|---|" + "---|" * 6 + "---|"]
    for cam, r in summary["reported"].items():
        lines.append(f"| {cam} | {r['n']} | nominal: mean | {_row(r['ratio_mean'])} | {100 * r['within_goal']:.0f} % "
                     f"of axes |")
        lines.append("| | | nominal: min..max | " + " | ".join(f"{a:.2f}..{b:.2f}" for a, b in
                                                               zip(r["ratio_min"], r["ratio_max"])) + " | |")
        lines.append("| | | calibrated: min..max | " + " | ".join(f"{a:.2f}..{b:.2f}" for a, b in
                                                                  zip(r["known_ratio_min"], r["known_ratio_max"]))
                     + " | |")
    lines += ["", "## Predicted sigma against the spread of the errors over sessions (RMS of error / predicted; goal "
                  "1 +- 0.25)", "",
              "| camera | n | " + " | ".join(LABELS) + " | 1-sigma sampling | error / reported (x..yaw) |",
              "|---|---|" + "---|" * 6 + "---|---|"]
    for cam, r in summary["spread"].items():
        lines.append(f"| {cam} | {r['n']} | {_row(r['rms_err_over_pred'])} | {r['slack_1sigma']:.2f} | "
                     + " ".join(f"{v:.2f}" for v in r["rms_err_over_reported"]) + " |")
    lines += ["", f"## {captures} planned captures against {captures} random ones and the demo sweep (geometric mean "
                  "over seeds of other / planned; > 1: the plan is better)", "",
              "| camera | against | n | quantity | " + " | ".join(LABELS) + " |", "|---|---|---|---|" + "---|" * 6]
    for cam, per in summary["versus"].items():
        for other, r in per.items():
            for key, label in (("predicted_ratio", "predicted sigma"), ("predicted_pixels_ratio",
                                                                       "predicted, without registration"),
                               ("reported_ratio", "reported sigma"), ("reported_pixels_ratio",
                                                                      "reported, without registration"),
                               ("rms_error_ratio", "RMS error")):
                lines.append(f"| {cam} | {other} | {r['n']} | {label} | {_row(r[key])} |")
    lines += ["", "## Fewer planned captures that reach the demo plan's predicted sigma", ""]
    for f in summary["fewer"]:
        extra = ""
        if "reported_over_demo" in f:
            extra = "; reported sigma / the demo's: " + "; ".join(
                f"{c} " + " ".join(f"{v:.2f}" for v in r) for c, r in f["reported_over_demo"].items())
        lines.append(f"- seed {f['seed']}: {f['n']} planned captures instead of {captures}{extra}")
    return "\n".join(lines)


# --- the detection noise model ----------------------------------------------------------------------------------------

def fit_noise(args, seeds) -> dict:
    """Detect every image's targets at the truth's predictions; per modality and kind fit sigma = a (r_ref / r)^b
    to the ACTUAL errors against the true projections (b from the claimed sigmas' log-log slope, a from the errors)."""
    import numpy as np
    import yaml

    from lasercal.geometry.pose import T_from_pose_dict, invert
    from lasercal.image.detect import ExpectedTarget, detect_targets
    from lasercal.image.load import read_image
    from lasercal.model import load_session
    from lasercal.solve.visibility import DETECTION_SIGMA, REFERENCE_RADIUS_PX

    rows = []
    for seed in seeds:
        path = ensure_session(args, seed, "demo")
        truth = yaml.safe_load((path / "truth.yaml").read_text())
        session = load_session(path)
        targets = {t["id"]: t for t in truth["targets"] if not t["fiducial"]}
        sizes = {t["kind"]: t["size_m"] for t in targets.values()}
        for cap in session.captures:
            for cam_name, img_path in cap.images.items():
                spec = session.robot.cameras[cam_name]
                cam = spec.intrinsics
                ct = truth["captures"][cap.id]["cameras"][cam_name]
                T = T_from_pose_dict(ct["T_body_cam"])
                Tc = invert(T)
                exp = []
                for tid, uv in ct["targets_px"].items():
                    t = targets[tid]
                    p = Tc[:3, :3] @ np.asarray(t["center_body"]) + Tc[:3, 3]
                    exp.append(ExpectedTarget(np.asarray(uv, float), float(cam.fx * t["size_m"] / 2 / p[2]),
                                              t["kind"], None, tid))
                img = read_image(img_path)
                dets = detect_targets(img, cam, spec.modality, list(sizes), sizes, expected=exp,
                                      search_radius_px=4.0)
                for d in dets:
                    tid = d.extra.get("target_id")
                    if not d.usable or tid not in ct["targets_px"]:
                        continue
                    e = np.asarray(d.uv) - np.asarray(ct["targets_px"][tid])
                    r = next(x.radius_px for x in exp if x.target_id == tid)
                    rows.append((spec.modality, targets[tid]["kind"], r, float(np.sqrt(np.trace(d.cov) / 2)),
                                 float(np.sqrt(np.mean(e ** 2)))))
    out = {}
    for key in sorted({(m, k) for m, k, *_ in rows}):
        g = np.array([r[2:] for r in rows if (r[0], r[1]) == key])
        # a detection more than 1 px off, or claiming more than 1 px, is a failed fit or a wrong association (the
        # solver's outlier test removes those), not the noise of a good one
        g = g[(g[:, 1] < 1.0) & (g[:, 2] < 1.0)]
        R, S, E = g[:, 0], g[:, 1], g[:, 2]
        b = DETECTION_SIGMA.get(key, (0, 1.0))[1]
        if len(g) >= 10 and np.ptp(np.log(R)) > 0.3:
            b = float(np.clip(-np.polyfit(np.log(R / REFERENCE_RADIUS_PX), np.log(S), 1)[0], B_RANGE[0], B_RANGE[1]))
        shape = (REFERENCE_RADIUS_PX / R) ** b
        z = E / shape
        keep = z <= 5 * np.median(z)                 # trimmed: a few biased fits do not set the noise of all
        a = float(np.sqrt(np.mean(z[keep] ** 2)))
        a_claimed = float(np.sqrt(np.mean((S / shape)[keep] ** 2)))
        out[f"{key[0]}/{key[1]}"] = {"n": int(len(g)), "n_trimmed": int((~keep).sum()),
                                     "radius_px": [float(R.min()), float(R.max())], "a_px": a, "b": b,
                                     "a_claimed_px": a_claimed, "actual_over_claimed": a / a_claimed,
                                     "model_now": list(DETECTION_SIGMA.get(key, (None, None)))}
    return out


# --- main -------------------------------------------------------------------------------------------------------------

def _write_json_atomic(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=1, default=float)
        f.write("\n")
    os.replace(tmp, path)


def main(argv=None) -> int:
    args = parse_args(argv)
    import lasercal

    t0 = time.perf_counter()
    generated = {"time": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
                 "lasercal_version": lasercal.__version__,
                 "command": " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv])}
    settings = {k: v for k, v in vars(args).items()}
    if args.fit_noise is not None:
        fit = fit_noise(args, args.fit_noise or [101, 102])
        print("| modality/kind | n (trimmed) | radius px | a px (actual) | b | a px (claimed) | actual / claimed | "
              "model now |")
        print("|---|---|---|---|---|---|---|---|")
        for k, r in fit.items():
            print(f"| {k} | {r['n']} ({r['n_trimmed']}) | {r['radius_px'][0]:.1f}..{r['radius_px'][1]:.1f} | "
                  f"{r['a_px']:.4f} | "
                  f"{r['b']:.2f} | {r['a_claimed_px']:.4f} | {r['actual_over_claimed']:.2f} | {r['model_now']} |")
        _write_json_atomic(Path(args.out).with_name("bench_plan_noise.json"),
                           {"schema_version": 1, "generated": generated, "settings": settings, "fit": fit})
        return 0
    if args.check_resurvey is not None:
        rows = []
        for seed in args.check_resurvey:
            say(f"re-survey check: seed {seed}")
            rows.append(resurvey_check(args, seed))
            _write_json_atomic(Path(args.out), {"schema_version": 1, "generated": generated, "settings": settings,
                                                "resurvey_check": rows, "partial": True})
        print(resurvey_table(rows))
        _write_json_atomic(Path(args.out), {"schema_version": 1, "generated": generated, "settings": settings,
                                            "resurvey_check": rows})
        return 0
    seeds = []
    for seed in range(args.first_seed, args.first_seed + args.seeds if args.seeds > 0 else args.first_seed):
        seeds.append(one_seed(args, seed))
        _write_json_atomic(Path(args.out), {"schema_version": 1, "generated": generated, "settings": settings,
                                            "seeds": seeds, "partial": True})
    summary = summarise(seeds) if seeds else {}
    spread = []
    for seed in range(args.spread_first, args.spread_first + args.spread_seeds):
        say(f"spread tier: seed {seed}")
        spread.append(spread_seed(args, seed))
        _write_json_atomic(Path(args.out), {"schema_version": 1, "generated": generated, "settings": settings,
                                            "seeds": seeds, "summary": summary, "spread": spread, "partial": True})
    if spread:
        summary["spread_tier"] = spread_summary(spread)
    if seeds:
        print(tables(summary, args.captures))
    if spread:
        print(spread_table(summary["spread_tier"]))
    _write_json_atomic(Path(args.out), {"schema_version": 1, "generated": generated, "settings": settings,
                                        "seeds": seeds, "summary": summary, "spread": spread,
                                        "time_s": round(time.perf_counter() - t0, 1)})
    say(f"wrote {args.out} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
