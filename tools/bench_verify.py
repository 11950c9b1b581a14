"""Detection and false-alarm rates of `lasercal verify` on simulated scenes without any target, over many seeds.

Each seed is a natural ROAZ II session (lasercal.sim.natural: a yard with a building wall, crates, posts, a warm
machine and people; 0.045 deg scan, 4 captures; a 320x240 thermal camera on a pan-tilt without pose return, 0.3 mrad
per-move
repeatability; a fixed 1278x958 visible camera), rendered once into the cache. On each, verify runs (same scan, the
calibration's own registration) with:

- the right calibration (the truth, zero offsets folded in; pan-tilt captures at their reported angles, so the
  unit's repeatability is in the check): must pass, exit 0 (a "misaligned" is a false alarm; an "unverified" is
  counted apart);
- the thermal camera off by 1.5 mrad (T_tilt_cam rotated about a random axis across its optical axis: about
  1.1 px of image shift): must be flagged, exit 1;
- the visible camera off by 1 mrad (about its centre, a random axis across its optical axis: 1.2 px): flagged;
- with --roll, for information, the thermal camera rolled 1.5 mrad about its optical axis (0.1 px at 100 px from
  the centre).

Also the reported sigma against the scatter of the right calibration's corrections (z = correction / sigma per
axis; the truth is zero) and the edge RMS. Results go to JSON as each seed finishes (a rerun skips done seeds).

    .venv/bin/python tools/bench_verify.py                # 50 seeds: a table, and out/bench/bench_verify.json
    .venv/bin/python tools/bench_verify.py --seeds 5      # a quick look

Options: --seeds, --first-seed, --captures, --step-deg, --roll, --cache DIR, --jobs (simulation workers), --out JSON.
Cost of a seed, measured on this 2-core machine when it was quiet (seed 1012, cProfile): 42 s to simulate (ray
casting is 27 s of it: the 111 x 37 deg, 0.045 deg scan 18 s, the fixed visible image 18 s with its shadow rays, the
four thermal images 3 s), 4.5 s to prepare the scan's edges and 7 s per case to verify; shared with 3 other
helpers' jobs (load 12-18) the same seed took 5-6 minutes of wall time. The simulation runs in a thread beside the
verification of the previous seed (--jobs). --fresh-from splits the tables into seeds seen and not seen when the
rule was chosen.

Measured 2026-12-17, seeds 1000-1049 (1000-1008 seen when the 0.15 px systematic term was chosen, 1009-1049 fresh):
right calibration 9/9 and 41/41 pass; thermal 1.5 mrad 9/9 and 41/41 misaligned; visible 1 mrad 9/9 and 41/41
misaligned; no camera unverified. Tightest margins over the 50: a detected thermal error's Mahalanobis norm squared
15.4 (threshold 14.16, seed of the old set; fresh minimum 18.6); a detected visible error's angle + 2 sigma 1.08 mrad
(threshold 1); the right calibration's largest norm squared 11.0 (visible) and 4.6 (thermal).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CASES = ("truth", "thermal_1.5mrad", "visible_1mrad")
FRESH_FROM = 1009
"""Seeds from here on were not seen when verify's rule and its systematic term were chosen (1000-1008 were)."""
ROLL_CASE = "thermal_roll_1.5mrad"


def simulate(seed: int, out: Path, captures: int, step_deg: float) -> None:
    """Render one natural session into ``out`` in a child process (the scan arrays are large)."""
    if (out / "session.yaml").is_file():
        return
    cmd = [sys.executable, "-m", "lasercal", "simulate", "--robot", str(ROOT / "robots" / "roaz2.yaml"), "--out",
           str(out), "--scene", "natural", "--seed", str(seed), "--captures", str(captures), "--scan-step-deg",
           str(step_deg), "--no-ply", "--quiet"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    subprocess.run(cmd, check=True, env=env)


def perturbed(cal, camera: str, rotvec_cam):
    """``cal`` with ``camera`` rotated by ``rotvec_cam`` (rad) in its own optical frame about its centre."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    from lasercal.geometry.pantilt import PanTiltChain

    R = Rotation.from_rotvec(rotvec_cam).as_matrix()
    c = cal.cameras[camera]
    if c.mount == "body":
        T = np.array(c.T_body_cam)
        T[:3, :3] = T[:3, :3] @ R
        return replace(cal, cameras={**cal.cameras, camera: replace(c, T_body_cam=T)})
    ch = cal.pan_tilts[c.mount]
    T = np.array(ch.T_tilt_cam)
    T[:3, :3] = T[:3, :3] @ R
    return replace(cal, pan_tilts={**cal.pan_tilts, c.mount: PanTiltChain(ch.T_body_pan, ch.T_pan_tilt, T)})


def run_seed(seed: int, session_dir: Path, roll: bool = False) -> dict:
    import numpy as np

    from lasercal.model import load_session
    from lasercal.pipeline.verify import VerifyOptions, prepare_scene, verify
    from lasercal.sim.truth import calibration_from_truth

    session = load_session(session_dir)
    truth = calibration_from_truth(session_dir, session.robot, with_captures=False)
    rng = np.random.default_rng(seed)

    def across(angle):
        phi = rng.uniform(0, 2 * np.pi)
        return angle * np.array([np.cos(phi), np.sin(phi), 0.0])

    cals = {"truth": truth, "thermal_1.5mrad": perturbed(truth, "thermal", across(0.0015)),
            "visible_1mrad": perturbed(truth, "visible", across(0.001))}
    if roll:
        cals[ROLL_CASE] = perturbed(truth, "thermal", np.array([0.0, 0.0, 0.0015 * rng.choice([-1, 1])]))
    options = VerifyOptions(registration="calibration")
    t = time.perf_counter()
    scene = prepare_scene(session, truth, None, "calibration")
    out = {"seed": seed, "scene_s": time.perf_counter() - t, "cases": {}, "systematic_in_cov": True}
    for name, cal in cals.items():
        t = time.perf_counter()
        r = verify(session, cal, None, options, scene=scene)
        out["cases"][name] = {
            "status": r.status, "reason": r.reason, "time_s": time.perf_counter() - t,
            "cameras": {c: {"status": cc.status, "correction_rad": cc.correction.tolist(),
                            "sigma_rad": cc.sigma.tolist(), "cov_rad2": cc.cov.tolist(),
                            "between_rad": cc.between_rad.tolist(),
                            "n_images": cc.n_images, "reason": cc.reason} for c, cc in r.cameras.items()},
            "images": [{"capture": im.capture, "camera": im.camera, "status": im.status,
                        "edge_rms_px": im.alignment.edge_rms_px, "n_inliers": im.alignment.n_inliers,
                        "correction_rad": im.correction.tolist(), "sigma_rad": im.sigma.tolist(),
                        "cov_rad2": im.cov.tolist()}
                       for im in r.images]}
    return out


def rescore(results: list[dict], cache_of) -> list[dict]:
    """Re-decide every stored case with the current rule (lasercal.pipeline.verify.decide), adding the systematic
    term to records made before it existed; returns the records with updated statuses."""
    import numpy as np

    from lasercal.model import load_session
    from lasercal.pipeline.verify import TOLERANCE_RAD, decide, systematic_cov
    from lasercal.sim.truth import calibration_from_truth

    for r in results:
        if r.get("systematic_in_cov"):
            continue
        session = load_session(cache_of(r["seed"]))
        truth = calibration_from_truth(cache_of(r["seed"]), session.robot, with_captures=False)
        for case in r["cases"].values():
            statuses = []
            for cam, cc in case["cameras"].items():
                if not cc["n_images"]:
                    statuses.append(cc["status"])
                    continue
                mount = truth.cameras[cam].mount
                T_ref = truth.T_body_cam(cam) if mount == "body" else truth.T_body_cam(cam, 0.0, 0.0)
                cov = np.array(cc["cov_rad2"]) + systematic_cov(session.robot.cameras[cam].intrinsics, T_ref[:3, :3])
                cc["status"], cc["reason"] = decide(np.array(cc["correction_rad"]), cov, TOLERANCE_RAD)
                cc["cov_rad2"], cc["sigma_rad"] = cov.tolist(), np.sqrt(np.diag(cov)).tolist()
                statuses.append(cc["status"])
            case["status"] = ("misaligned" if "misaligned" in statuses else
                              "unverified" if "unverified" in statuses else "pass")
        r["systematic_in_cov"] = True
        r["rescored"] = True
    return results


def summarise(results: list[dict]) -> dict:
    import numpy as np

    n = len(results)
    s = {"seeds": n}
    for case in CASES + (ROLL_CASE,):
        st = [r["cases"][case]["status"] for r in results if case in r["cases"]]
        s[case] = {k: st.count(k) for k in ("pass", "misaligned", "unverified")}
    # the right calibration: per-camera z-scores of the combined corrections, per-image ones
    for cam in ("thermal", "visible"):
        c = np.array([r["cases"]["truth"]["cameras"][cam]["correction_rad"] for r in results])
        sg = np.array([r["cases"]["truth"]["cameras"][cam]["sigma_rad"] for r in results])
        z = c / sg
        s[f"truth_{cam}"] = {"rms_correction_mrad": (np.sqrt(np.nanmean(c ** 2, axis=0)) * 1e3).tolist(),
                             "mean_sigma_mrad": (np.nanmean(sg, axis=0) * 1e3).tolist(),
                             "rms_z": np.sqrt(np.nanmean(z ** 2, axis=0)).tolist(),
                             "max_abs_mrad": (np.nanmax(np.abs(c), axis=0) * 1e3).tolist()}
        rms = [im["edge_rms_px"] for r in results for im in r["cases"]["truth"]["images"] if im["camera"] == cam]
        s[f"truth_{cam}"]["median_edge_rms_px"] = float(np.nanmedian(rms)) if rms else None
    return s


def print_table(s: dict, title: str = "") -> None:
    print(f"\nverify on {s['seeds']} natural scenes (no targets){title}; tolerance 1 mrad")
    print(f"{'case':<24} {'pass':>5} {'misaligned':>11} {'unverified':>11}")
    for case in CASES + (ROLL_CASE,):
        c = s[case]
        if not sum(c.values()):
            continue
        print(f"{case:<24} {c['pass']:>5} {c['misaligned']:>11} {c['unverified']:>11}")
    for cam in ("thermal", "visible"):
        t = s[f"truth_{cam}"]
        print(f"right calibration, {cam}: RMS correction (roll pitch yaw) "
              + " ".join(f"{v:.3f}" for v in t["rms_correction_mrad"]) + " mrad, mean sigma "
              + " ".join(f"{v:.3f}" for v in t["mean_sigma_mrad"]) + " mrad, RMS z "
              + " ".join(f"{v:.2f}" for v in t["rms_z"]) + f", median edge RMS {t['median_edge_rms_px']:.2f} px")


def print_tables(results: list[dict], fresh_from: int) -> None:
    """The table of all seeds, then those before ``fresh_from`` and from it on apart (when both exist)."""
    print_table(summarise(results))
    old = [r for r in results if r["seed"] < fresh_from]
    fresh = [r for r in results if r["seed"] >= fresh_from]
    if old and fresh:
        print_table(summarise(old), f", seeds before {fresh_from} (seen when the rule was chosen)")
        print_table(summarise(fresh), f", seeds {fresh_from} on (fresh)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--first-seed", type=int, default=1000)
    ap.add_argument("--captures", type=int, default=4)
    ap.add_argument("--step-deg", type=float, default=0.045)
    ap.add_argument("--roll", action="store_true", help="also the thermal camera rolled 1.5 mrad (information)")
    ap.add_argument("--cache", default=str(ROOT / "out" / "bench" / "verify"))
    ap.add_argument("--jobs", type=int, default=2, help="sessions rendered at once (child processes)")
    ap.add_argument("--out", default=str(ROOT / "out" / "bench" / "bench_verify.json"))
    ap.add_argument("--rescore", action="store_true",
                    help="only re-decide the stored results with the current rule and print the table")
    ap.add_argument("--fresh-from", type=int, default=FRESH_FROM, metavar="SEED",
                    help="also print the tables of the seeds before SEED and from SEED on apart (default "
                         f"{FRESH_FROM}: the 0.15 px systematic term was chosen after seeing seeds 1000-1008)")
    args = ap.parse_args(argv)
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    out_path = Path(args.out)
    done = {}
    if out_path.is_file():
        for r in json.loads(out_path.read_text()).get("results", []):
            done[r["seed"]] = r
    seeds = [args.first_seed + k for k in range(args.seeds)]
    from concurrent.futures import ThreadPoolExecutor

    def session_of(seed):
        return cache / f"natural_seed{seed}_step{args.step_deg}_cap{args.captures}"

    if args.rescore:
        res = rescore([done[s] for s in seeds if s in done], session_of)
        out_path.write_text(json.dumps({"settings": vars(args), "summary": summarise(res), "results": res}, indent=1))
        print_tables(res, args.fresh_from)
        return 0
    todo = [s for s in seeds if s not in done]
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futures = {s: pool.submit(simulate, s, session_of(s), args.captures, args.step_deg) for s in todo}
        for seed in todo:
            t = time.perf_counter()
            futures[seed].result()
            r = run_seed(seed, session_of(seed), args.roll)
            done[seed] = r
            res = [done[s] for s in seeds if s in done]
            out_path.parent.mkdir(parents=True, exist_ok=True)
            out_path.write_text(json.dumps({"settings": vars(args), "summary": summarise(res), "results": res},
                                           indent=1))
            print(f"seed {seed}: " + ", ".join(f"{k} {v['status']}" for k, v in r["cases"].items())
                  + f" ({time.perf_counter() - t:.0f} s)", flush=True)
    res = [done[s] for s in seeds if s in done]
    print_tables(res, args.fresh_from)
    return 0


if __name__ == "__main__":
    sys.exit(main())
