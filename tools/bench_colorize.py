"""Benchmark of `lasercal colorize` on a 40 M-point scan with 12 captures: time, memory and accuracy.

The scene is the natural ROAZ II hall (lasercal.sim.natural with ``enclosed``: walls all round and a roof, so the
full-dome scan returns almost every beam) seen by a simulated FARO Focus3D class scanner at 0.036 deg over the full
dome, 360 x (-60, 90) deg: a 4167 x 10000 grid, about 40 M valid points, georeferenced, written once as E57 with
0.1 mm scaled-integer coordinates (cartesian only) into the cache, with 12 captures (320 x 240 thermal on the
pan-tilt, 16-bit centikelvin; fixed 1278 x 958 visible) and the right calibration from the truth. Generation runs in
a child process and takes a long time on a loaded machine; later runs reuse it.

Measured in this process on the same file:

- baseline: ``read_scan`` of the E57 alone (what any tool must pay to touch the points);
- colorize: the pipeline (read, body frame, 24 images: visibility, sampling, fusion) and the PLY write, by stage;
- peak resident memory (Linux VmHWM, reset before the stage through /proc/self/clear_refs);
- accuracy on a random 200 000 of the points with a temperature: the truth is the apparent temperature of the
  surface the scanner's beam hit (the exact ray caster); "clean" points are 3 px or more from any edge of the true
  thermal image in every view that sees them (their pixel holds one surface).

Goal: colorize (read to written PLY) under 60 s here. Read the ratio colorize / read too: the machine may be shared.

    .venv/bin/python tools/bench_colorize.py             # a table, and out/bench/bench_colorize.json
    .venv/bin/python tools/bench_colorize.py --small     # 0.1 deg instead (about 5 M points): a quick look
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SEED = 7


def generate(session_dir: Path, step_deg: float, captures: int) -> None:
    """Render the benchmark session (child process: the organised scan alone is several GB)."""
    code = f"""
import sys
sys.path.insert(0, {str(ROOT)!r})
from lasercal.model import load_robot, load_session, write_calibration
from lasercal.sim.natural import NaturalOptions
from lasercal.sim.session import SimOptions, simulate_session
from lasercal.sim.truth import calibration_from_truth
robot = load_robot({str(ROOT / 'robots' / 'roaz2.yaml')!r})
out = {str(session_dir)!r}
simulate_session(robot, out, SimOptions(seed={SEED}, n_captures={captures}, scan_step_deg={step_deg},
                 scan_window="full", scene="natural", natural=NaturalOptions(enclosed=True), write_ply=False,
                 e57_spherical=False, e57_coordinate_step_m=0.0001), progress=lambda m: print(m, flush=True))
s = load_session(out)
write_calibration(out + "/../" + {session_dir.name!r} + ".calibration/calibration.yaml",
                  calibration_from_truth(out, s.robot), command="simulated truth")
"""
    subprocess.run([sys.executable, "-c", code], check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})


class PeakMemory:
    """Peak resident memory of a stage (VmHWM after resetting it), MB."""

    def __enter__(self):
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            self.exact = True
        except OSError:
            self.exact = False
        return self

    def __exit__(self, *exc):
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    self.peak_mb = int(line.split()[1]) / 1024
        return False


def accuracy(session_dir: Path, model, n_sample: int = 200_000) -> dict:
    import cv2
    import numpy as np
    import yaml

    from lasercal.geometry.pose import T_from_pose_dict
    from lasercal.geometry.projection import project_many, transform_to_camera
    from lasercal.model import load_session
    from lasercal.sim.render import apparent_temperature_c, render_thermal_clean
    from lasercal.sim.truth import scene_from_truth

    scene = scene_from_truth(session_dir)
    truth = yaml.safe_load((session_dir / "truth.yaml").read_text())
    cam = load_session(session_dir).robot.cameras["thermal"].intrinsics
    seen = np.flatnonzero(np.isfinite(model.temperature_k))
    rng = np.random.default_rng(0)
    idx = np.sort(rng.choice(seen, min(n_sample, seen.size), replace=False))
    p = model.points_body[idx]
    origin = np.array(truth["scans"][0]["T_body_scanner"]["xyz_m"])
    hits = scene.raycast(origin, p - origin)
    err = model.temperature_k[idx] - (np.append(apparent_temperature_c(scene), np.nan) + 273.15)[hits.material]
    clean = np.ones(len(idx), bool)
    for c in truth["captures"].values():
        if "thermal" not in c["cameras"]:
            continue
        T = T_from_pose_dict(c["cameras"]["thermal"]["T_body_cam"])
        _, rt = render_thermal_clean(scene, cam, T, return_truth=True)
        key = ((rt.prim.astype(np.int64) + 1) * 1000 + rt.material).astype(np.float64)
        k7 = np.ones((7, 7), np.uint8)
        uniform = cv2.dilate(key, k7) == cv2.erode(key, k7)
        uv, ok = project_many(cam, transform_to_camera(np.linalg.inv(T), p, np.float64), np.float64)
        ok &= cam.in_image(uv)
        col = np.clip(np.rint(uv[ok, 0]), 0, cam.width - 1).astype(int)
        row = np.clip(np.rint(uv[ok, 1]), 0, cam.height - 1).astype(int)
        own = (hits.prim[ok].astype(np.int64) + 1) * 1000 + hits.material[ok]
        sub = clean[ok]
        sub &= uniform[row, col] & (key[row, col] == own)
        clean[ok] = sub
    a, c = np.abs(err), np.abs(err[clean])
    return {"sampled": int(len(idx)), "clean": int(clean.sum()),
            "clean_median_abs_k": float(np.median(c)), "clean_p99_abs_k": float(np.percentile(c, 99)),
            "clean_max_abs_k": float(c.max()), "all_median_abs_k": float(np.median(a)),
            "all_p99_abs_k": float(np.percentile(a, 99)), "all_over_half_k": float(np.mean(a > 0.5))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--small", action="store_true", help="0.1 deg scan (about 5 M points)")
    ap.add_argument("--captures", type=int, default=12)
    ap.add_argument("--cache", default=str(ROOT / "out" / "bench"))
    ap.add_argument("--out", default=None)
    ap.add_argument("--no-accuracy", action="store_true")
    args = ap.parse_args(argv)
    step = 0.1 if args.small else 0.036
    session_dir = Path(args.cache) / f"colorize_hall_step{step}_cap{args.captures}"
    cal_path = session_dir.parent / f"{session_dir.name}.calibration" / "calibration.yaml"
    if not (session_dir / "session.yaml").is_file():
        print(f"generating {session_dir} (once)", flush=True)
        generate(session_dir, step, args.captures)
    out_json = Path(args.out or Path(args.cache) / ("bench_colorize_small.json" if args.small
                                                     else "bench_colorize.json"))
    from lasercal.model import load_calibration, load_session
    from lasercal.model.thermal_model import write_thermal_model
    from lasercal.pipeline.colorize import ColorizeOptions, colorize
    from lasercal.scan.read import read_scan

    session = load_session(session_dir)
    cal = load_calibration(cal_path)
    with PeakMemory() as m_read:
        t = time.perf_counter()
        scan = read_scan(session.scan_file)
        t_read = time.perf_counter() - t
        n_points = scan.n_points
        del scan
    model_path = Path(args.cache) / "bench_colorize_model.ply"
    with PeakMemory() as m_col:
        t0 = time.perf_counter()
        result = colorize(session, cal, cal_path, ColorizeOptions(registration="calibration"))
        t1 = time.perf_counter()
        write_thermal_model(model_path, result.model)
        t2 = time.perf_counter()
    total = t2 - t0
    raw_mb = n_points * (3 * 8 + 4) / 2 ** 20
    report = {"points": n_points, "images": len(result.views), "read_scan_s": t_read,
              "colorize_s": t1 - t0, "write_ply_s": t2 - t1, "total_s": total, "stages_s": result.time_s,
              "ratio_total_over_read": total / t_read, "peak_mb_read": m_read.peak_mb,
              "peak_mb_colorize": m_col.peak_mb, "raw_arrays_mb": raw_mb, "peak_exact": m_col.exact,
              "with_temperature": result.n_thermal, "ply_mb": model_path.stat().st_size / 2 ** 20,
              "goal_s": 60.0, "goal_met": total < 60.0}
    print(f"points {n_points:,}, {len(result.views)} images; read_scan {t_read:.1f} s (peak {m_read.peak_mb:.0f} MB)")
    print(f"colorize {t1 - t0:.1f} s (" + ", ".join(f"{k} {v:.1f} s" for k, v in result.time_s.items())
          + f"), PLY write {t2 - t1:.1f} s ({report['ply_mb']:.0f} MB): total {total:.1f} s = "
          f"{total / t_read:.2f} x read_scan; peak {m_col.peak_mb:.0f} MB ({m_col.peak_mb / raw_mb:.1f} x the raw "
          f"arrays); {result.n_thermal:,} points with a temperature; goal < 60 s: "
          f"{'met' if total < 60 else 'NOT met'}")
    if not args.no_accuracy:
        acc = accuracy(session_dir, result.model)
        report["accuracy"] = acc
        print("accuracy (K): clean points median {clean_median_abs_k:.3f}, 99 % {clean_p99_abs_k:.3f}, max "
              "{clean_max_abs_k:.3f} ({clean} of {sampled}); all sampled: median {all_median_abs_k:.3f}, 99 % "
              "{all_p99_abs_k:.3f}, fraction over 0.5 K {all_over_half_k:.4f}".format(**acc))
    out_json.parent.mkdir(parents=True, exist_ok=True)
    out_json.write_text(json.dumps(report, indent=1))
    model_path.unlink(missing_ok=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
