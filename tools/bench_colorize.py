"""Benchmark of `lasercal colorize` on a 40 M-point scan with 12 captures: time, memory and accuracy.

The scene is the natural ROAZ II hall (lasercal.sim.natural with ``enclosed``: walls all round and a roof, so the
full-dome scan returns almost every beam) seen by a simulated FARO Focus3D class scanner at 0.036 deg over the full
dome, 360 x (-60, 90) deg: a 4167 x 10000 grid, about 40 M valid points, georeferenced, written once as E57 with
0.1 mm scaled-integer coordinates (cartesian only) into the cache, with 12 captures (320 x 240 thermal on the
pan-tilt, 16-bit centikelvin; fixed 1278 x 958 visible) and the right calibration from the truth.

Generation (once, in a child process; later runs reuse it): the session and its captures are simulated as usual
(lasercal.sim.session, with a token 1 deg scan), then the dense scan is cast with lasercal.sim.scanner's scanner
model (range noise, intensity, dropouts) through a :class:`GuidedScene`: each beam is intersected only with the
primitives an exact 0.18 deg scan hit around it, instead of every primitive of its tile (the hall's full dome at
0.036 deg took the exact caster longer than an hour under load). The guide's misses are counted on 200 000 random
dense beams against the exact caster (guide_check.json, printed).

Measured in this process on the same file:

- baseline: ``read_scan`` of the E57 alone (what any tool must pay to touch the points);
- colorize: the pipeline (read, body frame, 24 images: visibility, sampling, fusion) and the PLY write, by stage;
- peak resident memory (Linux VmHWM, reset before the stage through /proc/self/clear_refs);
- accuracy on a random 200 000 of the points with a temperature: the truth is the apparent temperature of the
  surface the scanner's beam hit (the exact ray caster); "clean" points are 3 px or more from any edge of the true
  thermal image in every view that sees them (their pixel holds one surface).

Goal: colorize (read to written PLY) under 60 s here. Read the ratio colorize / read too: the machine may be shared;
on a shared machine the CPU seconds (all threads, printed beside the wall times) are the figure to compare.

Measured 2026-12-18 on a quiet machine (load 0.2; 41,663,065 points, 24 images): read to written PLY 25.8 s
(colorize 21.8 s: scan 14.2 s, images 5.0 s on two threads, fusion 2.6 s; PLY write 4.1 s), 29.4 s of CPU, 2.80 x
read_scan (9.2 s); peak 4.0 GB; goal met. Shared with other jobs (load 9.5) the same run took 328 s of wall time
for 30.0 s of CPU. The same colorize before the grid-tile culling blocks and the
(3, 3) x (3, N) transforms (main at 1cd2be9, same file, quiet machine) took 56.8 s of wall time and 71.1 s of CPU for
colorize alone (scan 22.5 s, images 32.3 s: a consecutive block of a full-dome scan spans whole columns, so every
image transformed all 41.7 M points), 106.5 s of CPU under load. Guide check: 11 of 200,000 dense beams differ from
the exact caster.

    .venv/bin/python tools/bench_colorize.py             # a table, and out/bench/bench_colorize.json
    .venv/bin/python tools/bench_colorize.py --small     # 0.1 deg instead (about 5.4 M points): a quick look
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SEED = 7


GUIDE_STEP_DEG = 0.18
"""Step of the exact coarse scan that guides the dense one (5 x the FARO 1/5 step): objects narrower than about
3 mrad of the scanner's view (3 cm at 10 m) could fall between its beams; :func:`guide_check` counts them."""
FULL_AZIMUTH_DEG, FULL_ELEVATION_DEG = (-180.0, 180.0), (-60.0, 90.0)


class GuidedScene:
    """A stand-in for :class:`lasercal.sim.scene.Scene` in :func:`lasercal.sim.scanner.simulate_scan` that casts
    each beam only against the primitives an exact coarse scan hit at the four grid corners around it (the full
    scene's ray caster tries every primitive near a tile of beams: 40 M beams in a hall take tens of minutes).

    The hits are the exact intersections with those primitives (same points, normals, materials); only a surface
    none of the four corners saw is missed (counted by :func:`guide_check`)."""

    def __init__(self, scene, T_body_scanner, step_deg: float = GUIDE_STEP_DEG):
        from lasercal.sim.scanner import ScannerOptions, grid_angles

        self.scene, self.materials = scene, scene.materials
        self.R_body_scanner = np.asarray(T_body_scanner, dtype=np.float64)[:3, :3]
        origin = np.asarray(T_body_scanner, dtype=np.float64)[:3, 3]
        az, el = grid_angles(ScannerOptions(step_deg=step_deg, azimuth_deg=FULL_AZIMUTH_DEG,
                                            elevation_deg=FULL_ELEVATION_DEG))
        self.az0, self.el0, self.step = az[0], el[0], np.deg2rad(step_deg)
        self.rows, self.cols = len(el), len(az)
        A, E = np.meshgrid(az, el)
        ce = np.cos(E)
        dirs = np.stack([ce * np.cos(A), ce * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3) @ self.R_body_scanner.T
        idx = np.arange(self.rows * self.cols)
        tiles = (idx // self.cols // 16) * (self.cols // 16 + 1) + (idx % self.cols) // 16
        self.guide = scene.raycast_from(origin, dirs, tiles).prim.reshape(self.rows, self.cols)

    def candidates(self, dirs_body: np.ndarray) -> np.ndarray:
        """(N, 4) primitive indices at the coarse grid corners around each beam (-1: none)."""
        local = dirs_body @ self.R_body_scanner
        az = np.arctan2(local[:, 1], local[:, 0])
        el = np.arcsin(np.clip(local[:, 2], -1.0, 1.0))
        fc = np.floor((az - self.az0) / self.step).astype(np.int64)
        fr = np.floor((self.el0 - el) / self.step).astype(np.int64)
        c0, c1 = fc % self.cols, (fc + 1) % self.cols           # a full turn wraps
        r0, r1 = np.clip(fr, 0, self.rows - 1), np.clip(fr + 1, 0, self.rows - 1)
        g = self.guide
        return np.stack([g[r0, c0], g[r0, c1], g[r1, c0], g[r1, c1]], axis=1)

    def raycast_from(self, origin, dirs, tiles):
        from lasercal.sim.scene import _intersect

        dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
        dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        origin = np.asarray(origin, dtype=np.float64).reshape(3)
        cand = self.candidates(dirs)
        t = np.full(len(dirs), np.inf)
        prim = np.full(len(dirs), -1, dtype=np.int32)
        o = np.broadcast_to(origin, dirs.shape)
        for k in np.unique(cand[cand >= 0]):
            rows = np.flatnonzero((cand == k).any(axis=1))
            tk = _intersect(self.scene.primitives[k], o[rows], dirs[rows])
            better = tk < t[rows]
            t[rows[better]] = tk[better]
            prim[rows[better]] = k
        return self.scene.hits_of(origin, dirs, t, prim)


def guide_check(guided: GuidedScene, T_body_scanner, step_deg: float, n_sample: int = 200_000, seed: int = 1
                ) -> dict:
    """Beams of the dense grid (a random ``n_sample``) cast exactly against the whole scene and through the guide:
    the fraction whose nearest primitive differs (what the guide missed)."""
    from lasercal.sim.scanner import ScannerOptions, grid_angles

    az, el = grid_angles(ScannerOptions(step_deg=step_deg, azimuth_deg=FULL_AZIMUTH_DEG,
                                        elevation_deg=FULL_ELEVATION_DEG))
    rng = np.random.default_rng(seed)
    a, e = az[rng.integers(0, len(az), n_sample)], el[rng.integers(0, len(el), n_sample)]
    ce = np.cos(e)
    dirs = np.stack([ce * np.cos(a), ce * np.sin(a), np.sin(e)], axis=-1) @ guided.R_body_scanner.T
    origin = np.asarray(T_body_scanner, dtype=np.float64)[:3, 3]
    exact = guided.scene.raycast(origin, dirs)
    fast = guided.raycast_from(origin, dirs, None)
    differ = exact.prim != fast.prim
    both = ~differ & (exact.prim >= 0)
    return {"sampled": int(n_sample), "differ": int(differ.sum()), "differ_fraction": float(differ.mean()),
            "max_range_diff_m": float(np.max(np.abs(exact.t[both] - fast.t[both]))) if both.any() else 0.0}


def generate(session_dir: Path, step_deg: float, captures: int, say=print) -> dict:
    """Render the benchmark session into ``session_dir``: a simulated session (scene, 12 captures, truth) with a
    token 1 deg scan, whose scan.e57 is then replaced by the dense one (``step_deg``, full dome) cast through a
    :class:`GuidedScene`, with the scanner model of lasercal.sim.scanner (noise, intensity, dropouts) unchanged;
    truth.yaml's scan entry is updated to match. Returns the guide check."""
    from lasercal.model import load_robot, load_session, write_calibration
    from lasercal.model.yamlio import read_yaml, write_yaml_atomic
    from lasercal.geometry.pose import T_from_pose_dict
    from lasercal.sim.natural import NaturalOptions
    from lasercal.sim.scanfiles import write_e57
    from lasercal.sim.scanner import ScannerOptions, simulate_scan
    from lasercal.sim.session import SimOptions, simulate_session
    from lasercal.sim.truth import calibration_from_truth, scene_from_truth

    robot = load_robot(ROOT / "robots" / "roaz2.yaml")
    opts = SimOptions(seed=SEED, n_captures=captures, scan_step_deg=1.0, scan_window="full", scene="natural",
                      natural=NaturalOptions(enclosed=True), write_ply=False, e57_spherical=False,
                      e57_coordinate_step_m=0.0001)
    t = time.perf_counter()
    simulate_session(robot, session_dir, opts, progress=lambda m: say(f"  {m}"))
    say(f"session and {captures} captures rendered in {time.perf_counter() - t:.0f} s")
    truth = read_yaml(session_dir / "truth.yaml")
    station = truth["scans"][0]
    T_body_scanner = T_from_pose_dict(station["T_body_scanner"])
    T_file_scanner = T_from_pose_dict(station["T_file_scan"])
    scene = scene_from_truth(session_dir)
    t = time.perf_counter()
    guided = GuidedScene(scene, T_body_scanner)
    say(f"guide: exact {GUIDE_STEP_DEG} deg scan ({guided.rows} x {guided.cols}) in {time.perf_counter() - t:.0f} s")
    check = guide_check(guided, T_body_scanner, step_deg)
    say(f"guide check: {check['differ']} of {check['sampled']} dense beams hit another primitive than the exact "
        f"ray caster's ({100 * check['differ_fraction']:.3f} %)")
    t = time.perf_counter()
    sopt = ScannerOptions(step_deg=step_deg, azimuth_deg=FULL_AZIMUTH_DEG, elevation_deg=FULL_ELEVATION_DEG,
                          range_sigma_m=opts.range_sigma_m)
    scan = simulate_scan(guided, T_body_scanner, sopt, np.random.default_rng([SEED, 57]))
    say(f"dense scan {scan.rows} x {scan.cols} ({scan.n_valid:,} valid) in {time.perf_counter() - t:.0f} s")
    t = time.perf_counter()
    write_e57(session_dir / "scan.e57", [(station["name"], scan, T_file_scanner)], spherical=False,
              coordinate_step_m=0.0001)
    say(f"scan.e57 written in {time.perf_counter() - t:.0f} s")
    owners = scene.owners(scan.prim[~scan.invalid])
    ids, counts = np.unique(owners.astype(str), return_counts=True)
    fiducials = {f.id for f in robot.fiducials}
    station.update(grid=[int(scan.rows), int(scan.cols)], valid_points=int(scan.n_valid),
                   points_on_target={str(i): int(c) for i, c in zip(ids, counts) if i in fiducials})
    write_yaml_atomic(session_dir / "truth.yaml", truth, header_lines=["ground truth of a simulated lasercal session "
                                                                      "(scan: tools/bench_colorize.py's dense one)"])
    s = load_session(session_dir)
    write_calibration(session_dir.parent / f"{session_dir.name}.calibration" / "calibration.yaml",
                      calibration_from_truth(session_dir, s.robot), command="simulated truth")
    (session_dir / "guide_check.json").write_text(json.dumps(check, indent=1))
    return check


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
    ap.add_argument("--profile", action="store_true",
                    help="cProfile colorize and the PLY write (one worker thread, so the profile sees every image)")
    ap.add_argument("--generate-only", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    step = 0.1 if args.small else 0.036
    session_dir = Path(args.cache) / f"colorize_hall_step{step}_cap{args.captures}"
    cal_path = session_dir.parent / f"{session_dir.name}.calibration" / "calibration.yaml"
    if args.generate_only:
        shutil.rmtree(session_dir, ignore_errors=True)          # a partial one from an interrupted run
        generate(session_dir, step, args.captures, say=lambda m: print(m, flush=True))
        return 0
    if not (session_dir / "guide_check.json").is_file():
        print(f"generating {session_dir} (once, in a child process: the dense scan's arrays are several GB)",
              flush=True)
        subprocess.run([sys.executable, __file__, "--generate-only", "--cache", args.cache, "--captures",
                        str(args.captures)] + (["--small"] if args.small else []), check=True)
    out_json = Path(args.out or Path(args.cache) / ("bench_colorize_small.json" if args.small
                                                     else "bench_colorize.json"))
    from lasercal.model import load_calibration, load_session
    from lasercal.model.thermal_model import write_thermal_model
    from lasercal.pipeline.colorize import ColorizeOptions, colorize
    from lasercal.scan.read import read_scan

    session = load_session(session_dir)
    cal = load_calibration(cal_path)
    load_before = os.getloadavg()
    with PeakMemory() as m_read:
        t, c = time.perf_counter(), time.process_time()
        scan = read_scan(session.scan_file)
        t_read, c_read = time.perf_counter() - t, time.process_time() - c
        n_points = scan.n_points
        del scan
    model_path = Path(args.cache) / "bench_colorize_model.ply"
    options = ColorizeOptions(registration="calibration", workers=1 if args.profile else 2)
    profiler = None
    if args.profile:
        import cProfile

        profiler = cProfile.Profile()
    with PeakMemory() as m_col:
        t0, c0 = time.perf_counter(), time.process_time()
        if profiler:
            profiler.enable()
        result = colorize(session, cal, cal_path, options)
        t1, c1 = time.perf_counter(), time.process_time()
        write_thermal_model(model_path, result.model)
        t2, c2 = time.perf_counter(), time.process_time()
        if profiler:
            profiler.disable()
    total, total_cpu = t2 - t0, c2 - c0
    raw_mb = n_points * (3 * 8 + 4) / 2 ** 20
    report = {"points": n_points, "images": len(result.views), "read_scan_s": t_read, "read_scan_cpu_s": c_read,
              "colorize_s": t1 - t0, "colorize_cpu_s": c1 - c0, "write_ply_s": t2 - t1, "write_ply_cpu_s": c2 - c1,
              "total_s": total, "total_cpu_s": total_cpu, "stages_s": result.time_s, "stages_cpu_s": result.cpu_s,
              "workers": options.workers, "load_average_before_after": [load_before[0], os.getloadavg()[0]],
              "ratio_total_over_read": total / t_read, "peak_mb_read": m_read.peak_mb,
              "peak_mb_colorize": m_col.peak_mb, "raw_arrays_mb": raw_mb, "peak_exact": m_col.exact,
              "with_temperature": result.n_thermal, "ply_mb": model_path.stat().st_size / 2 ** 20,
              "guide_check": json.loads((session_dir / "guide_check.json").read_text()),
              "goal_s": 60.0, "goal_met": total < 60.0}
    print(f"points {n_points:,}, {len(result.views)} images; read_scan {t_read:.1f} s, {c_read:.1f} s CPU "
          f"(peak {m_read.peak_mb:.0f} MB); load average {load_before[0]:.1f} on {os.cpu_count()} cores")
    print(f"colorize {t1 - t0:.1f} s, {c1 - c0:.1f} s CPU ("
          + ", ".join(f"{k} {v:.1f} s / {result.cpu_s.get(k, float('nan')):.1f} s CPU"
                      for k, v in result.time_s.items())
          + f"), PLY write {t2 - t1:.1f} s ({report['ply_mb']:.0f} MB): total {total:.1f} s, {total_cpu:.1f} s CPU = "
          f"{total / t_read:.2f} x read_scan; peak {m_col.peak_mb:.0f} MB ({m_col.peak_mb / raw_mb:.1f} x the raw "
          f"arrays); {result.n_thermal:,} points with a temperature; goal < 60 s: "
          f"{'met' if total < 60 else 'NOT met'}")
    if profiler:
        import io
        import pstats

        buf = io.StringIO()
        pstats.Stats(profiler, stream=buf).sort_stats("tottime").print_stats(25)
        report["profile_top"] = buf.getvalue()
        print(buf.getvalue())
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
