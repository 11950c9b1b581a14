"""Benchmark of the scan side: load, target detection and registration of a ~40 M-point organised scan, against a
baseline built the common way with open3d, in one process.

The scan is the ROAZ II site (lasercal.sim.layout.build_site with robots/roaz2.yaml) seen by a simulated FARO
Focus3D class scanner at 0.036 deg (FARO 1/5 resolution) over a full dome, 360 x (-60, 90) deg: a grid of
10000 x 4168 = 41.7 M cells, georeferenced (UTM-like file frame), written once as E57 with coordinates stored as
scaled integers of 0.1 mm (no spherical fields) to the cache path, and reused while its truth file matches the
settings. Generation runs in a child process (the OrganisedScan alone is several GB) and takes a few minutes.

Measured in this process, one after the other on the same file:

- load: lasercal.scan.read_scan (E57 -> float64 points in the file frame, intensity, grid indices);
- detect: lasercal.scan.detect_targets with the session's kinds (spheres 0.145 m, checkerboards 0.2 m, disks 0.1 m),
  split into grid set-up and one time per kind (from its progress callback);
- register: lasercal.scan.register_scan of all detections against the robot's fiducials;
- baseline: the common open3d pipeline on the same points: voxel down-sampling of the whole cloud, largest planes
  removed with segment_plane, DBSCAN clusters, then an iterative RANSAC sphere fit per cluster written in numpy
  (open3d 0.20 has no sphere RANSAC: PointCloud offers segment_plane and cluster_dbscan only). Spheres only.

Peak memory is the process's peak resident set (Linux VmHWM) during each stage, reset before the stage by writing
5 to /proc/self/clear_refs (exact, no sampling; if that is refused a thread samples /proc/self/statm every 5 ms and
the report says so). It is reported above the resident set before loading (interpreter and libraries) and
compared with the raw point arrays, N x 3 float64 points + N float32 intensity. Accuracy: every detection is
matched to the nearest true target of its kind within 5 cm (median / max error in mm); detections matching none
are false positives; targets with at least 30 returns that were not found are misses.

Timings are wall-clock seconds on a shared machine: read the ratios (detect / load, baseline / detect), which come
from one process, rather than the absolute seconds.

Every timed stage runs ``--repeats`` times (3 with --small) and keeps its best run; every run's seconds go to the
JSON. ``--profile`` then runs detect as often again with CPU timers on its stages and prints where its time goes
(tools/README.md has the table and what it says).

Prints a table and writes JSON (default out/bench/bench_scan.json, or bench_scan_small.json with --small).

  .venv/bin/python tools/bench_scan.py            # ~40 M points (first run also generates the scan)
  .venv/bin/python tools/bench_scan.py --small    # ~2.6 M cells, the session's own scan window: about a minute
  .venv/bin/python tools/bench_scan.py --small --profile   # and detection's CPU by stage
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shlex
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's lasercal, not the one the venv's editable install points at
SCHEMA_VERSION = 1
TRUTH_SCHEMA_VERSION = 1
MATCH_M = 0.05
MIN_VISIBLE_POINTS = 30


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--small", action="store_true",
                   help="the session's scan window (about 100 x 34 deg, 2.6 M cells) instead of the full dome")
    p.add_argument("--scan", metavar="E57", default=None,
                   help="cache path of the scan (default out/bench/scan40m.e57, or scan2m.e57 with --small); a "
                        "truth file NAME.truth.json lies beside it")
    p.add_argument("--regenerate", action="store_true", help="simulate and write the scan even if it is cached")
    p.add_argument("--seed", type=int, default=1, help="random seed of the site and the scan (default 1)")
    p.add_argument("--step-deg", type=float, default=0.036,
                   help="angular step of the scanner, degrees (default 0.036, FARO 1/5 resolution)")
    p.add_argument("--voxel-m", type=float, default=0.02, help="baseline voxel size, metres (default 0.02)")
    p.add_argument("--no-baseline", action="store_true", help="skip the open3d baseline")
    p.add_argument("--repeats", type=int, default=None,
                   help="raw read, load, detect, voting path and baseline timed this many times each, the best "
                        "(least wall clock) kept; every run's seconds are recorded (default 3 with --small, else 1)")
    p.add_argument("--voting-points", type=int, default=334_000,
                   help="points of the unorganised, pose-less cloud timed on the voting path (default 334000)")
    p.add_argument("--out", metavar="JSON", default=None,
                   help="result file (default out/bench/bench_scan.json, bench_scan_small.json with --small)")
    p.add_argument("--profile", action="store_true",
                   help="after the timed runs, run detect --repeats more times with per-stage CPU timers (exclusive: "
                        "a stage's time leaves out the timed stages it calls) and print where its time goes")
    p.add_argument("--generate-only", action="store_true", help=argparse.SUPPRESS)  # the child process
    args = p.parse_args(argv)
    if args.repeats is None:
        args.repeats = 3 if args.small else 1
    return args


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --- the scan and its truth --------------------------------------------------------------------------------------

def scan_settings(args) -> dict:
    """What the cached scan depends on (compared with its truth file before it is reused)."""
    window = "session" if args.small else "full"
    return {"robot": "robots/roaz2.yaml", "seed": int(args.seed), "step_deg": float(args.step_deg),
            "window": window, "georeferenced": True, "coordinate_step_m": 1e-4, "spherical": False}


def truth_path(scan_path: Path) -> Path:
    return scan_path.with_name(scan_path.stem + ".truth.json")


def generate(scan_path: Path, settings: dict) -> None:
    """Simulate the ROAZ II site and scan, write the E57 and its truth file (atomically, the truth last)."""
    import numpy as np

    from lasercal.geometry.pose import pose_dict, transform_points
    from lasercal.model import load_robot
    from lasercal.model.yamlio import write_json_atomic
    from lasercal.sim.layout import SiteOptions, build_site, scanner_pose
    from lasercal.sim.scanfiles import write_e57
    from lasercal.sim.scanner import ScannerOptions, grid_shape, simulate_scan
    from lasercal.sim.session import T_file_body, _scan_window

    robot = load_robot(ROOT / settings["robot"])
    rng = np.random.default_rng(settings["seed"])
    T_body_scanner = scanner_pose(robot.name, rng)
    eye = np.mean([robot.nominal_T_body_cam(c)[:3, 3] for c in robot.cameras], axis=0)
    scene = build_site(robot, rng, SiteOptions(), T_body_scanner[:3, 3], eye)
    T_file_b = T_file_body(settings["georeferenced"], rng)
    if settings["window"] == "full":
        az, el = (-180.0, 180.0), (-60.0, 90.0)
    else:
        az, el = _scan_window(T_body_scanner, np.array([t.center_body for t in scene.targets]))
    opts = ScannerOptions(step_deg=settings["step_deg"], azimuth_deg=tuple(map(float, az)),
                          elevation_deg=tuple(map(float, el)))
    rows, cols = grid_shape(opts)
    say(f"generating {scan_path}: {az[1] - az[0]:.0f} x {el[1] - el[0]:.0f} deg at {opts.step_deg} deg, "
        f"{rows} x {cols} = {rows * cols / 1e6:.1f} M rays")
    t0 = time.perf_counter()
    last = [0.0]

    def progress(done, total):
        now = time.perf_counter()
        if now - last[0] > 10 or done == total:
            last[0] = now
            el_s = now - t0
            eta = el_s * (total - done) / max(done, 1)
            say(f"  ray casting {done / 1e6:6.1f} / {total / 1e6:.1f} M ({100 * done / total:3.0f}%), "
                f"{el_s:4.0f} s, about {eta:.0f} s to go")

    scan = simulate_scan(scene, T_body_scanner, opts, rng, progress=progress)
    T_file_scanner = T_file_b @ T_body_scanner
    per_prim = np.bincount(scan.prim[~scan.invalid], minlength=len(scene.primitives))
    on_target: dict[str, int] = {}
    for prim, count in zip(scene.primitives, per_prim):
        on_target[prim.owner] = on_target.get(prim.owner, 0) + int(count)
    n_valid = scan.n_valid
    scan.prim = None  # the writer does not need it: free it before the writer allocates its own
    say(f"  writing E57 ({n_valid:,} valid points of {rows * cols:,}) ...")
    t1 = time.perf_counter()
    scan_path.parent.mkdir(parents=True, exist_ok=True)
    write_e57(scan_path, [("station1", scan, T_file_scanner)], spherical=settings["spherical"],
              coordinate_step_m=settings["coordinate_step_m"])
    say(f"  written in {time.perf_counter() - t1:.0f} s: {scan_path.stat().st_size / 1e6:.0f} MB")
    del scan
    targets = [{"id": t.id, "kind": t.kind, "size_m": float(t.size_m), "fiducial": bool(t.fiducial),
                "center_file": [float(v) for v in transform_points(T_file_b, t.center_body[None])[0]],
                "points": on_target.get(t.id, 0)} for t in scene.targets]
    write_json_atomic(truth_path(scan_path), {
        "schema_version": TRUTH_SCHEMA_VERSION, "what": "ground truth of a lasercal bench scan (tools/bench_scan.py)",
        "created": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), "settings": settings,
        "grid": [rows, cols], "valid_points": int(n_valid),
        "azimuth_deg": [float(a) for a in az], "elevation_deg": [float(e) for e in el],
        "T_file_body": pose_dict(T_file_b), "T_file_scan": pose_dict(T_file_scanner), "targets": targets})


def ensure_scan(args, scan_path: Path) -> dict:
    """The truth of the cached scan, generating it (in a child process) when absent, stale or asked for."""
    settings = scan_settings(args)
    tp = truth_path(scan_path)
    if not args.regenerate and scan_path.exists() and tp.exists():
        truth = json.loads(tp.read_text())
        if truth.get("settings") == settings:
            return truth
        say(f"{tp}: made with other settings ({truth.get('settings')}); regenerating")
    cmd = [sys.executable, __file__, "--generate-only", "--scan", str(scan_path), "--seed", str(args.seed),
           "--step-deg", repr(args.step_deg)] + (["--small"] if args.small else [])
    rc = subprocess.call(cmd, cwd=ROOT)
    if rc:
        raise SystemExit(f"error: generating the scan failed (exit {rc}); run with --regenerate to retry")
    return json.loads(tp.read_text())


# --- memory ------------------------------------------------------------------------------------------------------

class PeakRSS:
    """Peak resident set size of this process over a stage, bytes.

    Exact where Linux lets a process reset its high-water mark (``5 > /proc/self/clear_refs``, then VmHWM);
    otherwise a thread samples /proc/self/statm every 5 ms (may miss short peaks).
    """

    def __init__(self):
        self.method = "VmHWM after clear_refs"
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
        except OSError:
            self.method = "statm sampled every 5 ms"
        self._page = os.sysconf("SC_PAGE_SIZE")

    def rss(self) -> int:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * self._page

    def __enter__(self):
        self.start = self.rss()
        self.peak = self.start
        if self.method.startswith("VmHWM"):
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
        else:
            self._stop = threading.Event()
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()
        self.t0 = time.perf_counter()
        self.c0 = time.process_time()
        return self

    def _sample(self):
        while not self._stop.wait(0.005):
            self.peak = max(self.peak, self.rss())

    def __exit__(self, *exc):
        self.seconds = time.perf_counter() - self.t0
        self.cpu_seconds = time.process_time() - self.c0
        if self.method.startswith("VmHWM"):
            with open("/proc/self/status") as f:
                hwm = next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmHWM:"))
            self.peak = max(hwm, self.start)
        else:
            self._stop.set()
            self._thread.join()
            self.peak = max(self.peak, self.rss())
        self.end = self.rss()
        return False


# --- accuracy ----------------------------------------------------------------------------------------------------

def accuracy(found_xyz, found_kind, truth_targets, kinds) -> dict:
    """Errors of detections against the truth, per kind: median / max mm, false positives, misses."""
    import numpy as np

    out = {}
    for kind in kinds:
        truth = [t for t in truth_targets if t["kind"] == kind]
        T = np.array([t["center_file"] for t in truth]).reshape(-1, 3)
        F = np.array([p for p, k in zip(found_xyz, found_kind) if k == kind]).reshape(-1, 3)
        errs, hit, false_pos = [], set(), 0
        for f in F:
            d = np.linalg.norm(T - f, axis=1) if len(T) else np.array([np.inf])
            k = int(np.argmin(d))
            if d[k] < MATCH_M:
                errs.append(d[k])
                hit.add(k)
            else:
                false_pos += 1
        visible = [i for i, t in enumerate(truth) if t["points"] >= MIN_VISIBLE_POINTS]
        errs_mm = np.array(errs) * 1e3
        out[kind] = {"true": len(truth), "visible": len(visible), "found": int(len(F)), "matched": len(errs),
                     "missed": len([i for i in visible if i not in hit]), "false_positives": false_pos,
                     "median_mm": float(np.median(errs_mm)) if len(errs_mm) else None,
                     "max_mm": float(np.max(errs_mm)) if len(errs_mm) else None}
    return out


# --- the baseline ------------------------------------------------------------------------------------------------

def baseline_spheres(points_file, radius: float, voxel_m: float, seed: int = 0) -> dict:
    """Spheres of ``radius`` in a cloud, found the common open3d way. Returns centres (file frame) and stage times.

    1. shift to a local origin (UTM squares lose precision) and voxel-down-sample the whole cloud;
    2. remove the largest planes (open3d segment_plane, up to 8, each of >= 2 % of the remaining points);
    3. DBSCAN clusters (open3d cluster_dbscan, eps 2.5 voxels, 10 points) of what is left;
    4. in every cluster of 20 to 100000 points, iterative RANSAC: 1000 four-point algebraic spheres, those of radius
       within 20 % of the known one scored by inliers within half a voxel; the best (>= 20 inliers) refined by
       algebraic least squares on its inliers, its inliers removed, and repeated (up to 3 spheres a cluster).
    """
    import numpy as np
    import open3d as o3d

    times = {}
    t = time.perf_counter()
    origin = np.round(points_file.mean(axis=0), 0)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_file - origin))
    down = pcd.voxel_down_sample(voxel_m)
    del pcd
    times["voxel_down_sample"] = time.perf_counter() - t
    n_down = len(down.points)

    t = time.perf_counter()
    n_planes = 0
    rest = down
    o3d.utility.random.seed(seed)
    for _ in range(8):
        if len(rest.points) < 1000:
            break
        _, inliers = rest.segment_plane(distance_threshold=voxel_m, ransac_n=3, num_iterations=1000)
        if len(inliers) < 0.02 * len(rest.points):
            break
        rest = rest.select_by_index(inliers, invert=True)
        n_planes += 1
    times["segment_plane"] = time.perf_counter() - t
    n_rest = len(rest.points)

    t = time.perf_counter()
    labels = np.asarray(rest.cluster_dbscan(eps=2.5 * voxel_m, min_points=10, print_progress=False))
    times["cluster_dbscan"] = time.perf_counter() - t

    t = time.perf_counter()
    pts = np.asarray(rest.points)
    rng = np.random.default_rng(seed)
    centres = []
    n_clusters = int(labels.max()) + 1 if len(labels) else 0
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(-1, n_clusters + 1))
    for c in range(n_clusters):
        idx = order[bounds[c + 1]:bounds[c + 2]]
        if not 20 <= len(idx) <= 100_000:
            continue
        cloud = pts[idx]
        for _ in range(3):
            best = _ransac_sphere(cloud, radius, 0.5 * voxel_m, rng)
            if best is None:
                break
            centre, inl = best
            centres.append(centre + origin)
            cloud = cloud[~inl]
            if len(cloud) < 20:
                break
    times["ransac_spheres"] = time.perf_counter() - t
    return {"centres": np.array(centres).reshape(-1, 3), "times": times, "n_down": n_down, "n_planes": n_planes,
            "n_after_planes": n_rest, "n_clusters": n_clusters}


def _ransac_sphere(cloud, radius, thresh, rng, iterations: int = 1000, min_inliers: int = 20):
    """Best sphere of about ``radius`` in ``cloud`` (N, 3): (centre, inlier mask) or None."""
    import numpy as np

    n = len(cloud)
    sample = rng.integers(0, n, size=(iterations, 4))
    P = cloud[sample]  # (I, 4, 3)
    A = np.concatenate([P, np.ones((iterations, 4, 1))], axis=2)
    b = -np.einsum("ijk,ijk->ij", P, P)
    ok = np.abs(np.linalg.det(A)) > 1e-12
    if not np.any(ok):
        return None
    sol = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
    c = -sol[:, :3] / 2
    r = np.sqrt(np.maximum(np.einsum("ij,ij->i", c, c) - sol[:, 3], 0.0))
    keep = np.abs(r - radius) < 0.2 * radius
    c, r = c[keep], r[keep]
    if len(c) == 0:
        return None
    best_count, best = 0, None
    for a in range(0, len(c), 64):  # score hypotheses in batches: (64, N) distances at a time
        d = np.abs(np.linalg.norm(cloud[None] - c[a:a + 64, None], axis=2) - r[a:a + 64, None])
        counts = np.count_nonzero(d < thresh, axis=1)
        k = int(np.argmax(counts))
        if counts[k] > best_count:
            best_count, best = int(counts[k]), a + k
    if best_count < min_inliers:
        return None
    inl = np.abs(np.linalg.norm(cloud - c[best], axis=1) - r[best]) < thresh
    Q = cloud[inl]
    A = np.column_stack([Q, np.ones(len(Q))])
    sol, *_ = np.linalg.lstsq(A, -np.einsum("ij,ij->i", Q, Q), rcond=None)
    centre = -sol[:3] / 2
    r_fit = np.sqrt(max(centre @ centre - sol[3], 0.0))
    if abs(r_fit - radius) > 0.2 * radius:
        return None
    return centre, inl


# --- the detection profile ---------------------------------------------------------------------------------------

PROFILE_STAGES = [
    # (kind, stage, module, function): every function is called through its module's attribute, so a wrapper set
    # there sees every call
    ("sphere", "seeds: range-image minima and rings (whole image)", "lasercal.scan.sphere", "sphere_seeds_grid"),
    ("sphere", "fits: quick 256-point, first, final (Gauss-Newton)", "lasercal.scan.sphere", "fit_sphere"),
    ("sphere", "floor / wall patch test (one SVD)", "lasercal.scan.find_spheres", "_planar_patch"),
    ("sphere", "tests: plane, edge, cap, isolation, free space, count", "lasercal.scan.find_spheres", "_failed_test"),
    ("flat", "regions: edge-free mask and labelling (whole image)", "lasercal.scan.context", "_grid_regions"),
    ("flat", "region points of the target's size", "lasercal.scan.find_flat", "_grid_region_points"),
    ("flat", "region moments", "lasercal.scan.find_flat", "_Regions"),
    ("flat", "neighbourhood gathers", "lasercal.scan.find_flat", "_gather"),
    ("flat", "cheap sector test (checkerboard)", "lasercal.scan.find_flat", "_sector_agreement"),
    ("flat", "saddle fits (checkerboard)", "lasercal.scan.planar", "fit_checkerboard"),
    ("flat", "disk fits, free radius then fixed (circle)", "lasercal.scan.planar", "fit_disk"),
]


def profile_detect(scan, specs, repeats: int) -> dict:
    """CPU seconds of detect_targets by kind and stage (PROFILE_STAGES, exclusive times; each kind's rest is what
    no timed stage took), best of ``repeats`` runs by total. The timers cost a few microseconds a call: the total
    runs a little above the untimed runs'."""
    import importlib

    from lasercal.scan.targets import detect_targets

    totals: dict[str, float] = {}
    calls: dict[str, int] = {}
    stack: list[float] = []

    def timed(key, fn):
        def wrapper(*a, **k):
            c0 = time.process_time()
            stack.append(0.0)
            try:
                return fn(*a, **k)
            finally:
                inner = stack.pop()
                dt = time.process_time() - c0
                totals[key] = totals.get(key, 0.0) + dt - inner
                calls[key] = calls.get(key, 0) + 1
                if stack:
                    stack[-1] += dt
        return wrapper

    saved = []
    for _, stage, mod_name, fn_name in PROFILE_STAGES:
        mod = importlib.import_module(mod_name)
        saved.append((mod, fn_name, getattr(mod, fn_name)))
        setattr(mod, fn_name, timed(stage, getattr(mod, fn_name)))
    names = ["grid"] + [s["kind"] for s in specs]
    best = None
    try:
        for _ in range(repeats):
            kinds: list[dict] = []

            def mark(done, total):  # a stage (grid set-up, then one kind) has finished: its share of the timers
                kinds.append({"name": names[len(kinds)] if len(kinds) < len(names) else f"stage {len(kinds)}",
                              "cpu_s": time.process_time() - last[0],
                              "stages": {k: (v, calls[k]) for k, v in totals.items()}})
                totals.clear()
                calls.clear()
                last[0] = time.process_time()

            totals.clear()
            calls.clear()
            c0 = time.process_time()
            last = [c0]
            detect_targets(scan, specs, progress=mark)
            run = {"total_cpu_s": time.process_time() - c0, "kinds": kinds}
            if best is None or run["total_cpu_s"] < best["total_cpu_s"]:
                best = run
    finally:
        for mod, fn_name, fn in saved:
            setattr(mod, fn_name, fn)
    best["repeats"] = repeats
    return best


def profile_table(prof: dict) -> str:
    """The profile as rows ``stage  CPU s  share  calls``, kind by kind."""
    total = prof["total_cpu_s"]
    lines = [f"{'detection profile, CPU (best of ' + str(prof['repeats']) + ' runs with stage timers)':<64}"
             f"{'CPU s':>7}{'share':>7}{'calls':>7}"]
    for kind in prof["kinds"]:
        name = "grid set-up (part context, angular steps)" if kind["name"] == "grid" else kind["name"]
        lines.append(f"{name:<64}{kind['cpu_s']:7.3f}{kind['cpu_s'] / total:7.0%}")
        shown = 0.0
        for stage, (v, n) in sorted(kind["stages"].items(), key=lambda kv: -kv[1][0]):
            shown += v
            lines.append(f"  {stage:<62}{v:7.3f}{v / total:7.0%}{n:7d}")
        if kind["stages"]:
            rest = kind["cpu_s"] - shown
            lines.append(f"  {'rest (windows, bias correction, candidates, dedupe)':<62}{rest:7.3f}{rest / total:7.0%}")
    lines.append(f"{'total':<64}{total:7.3f}{1:7.0%}")
    return "\n".join(lines)


# --- the bench ---------------------------------------------------------------------------------------------------

def raw_read(scan_path: Path, repeats: int = 1) -> dict:
    """pye57's own read of the file's raw buffers (``E57.read_scan_raw``: every field, no filtering, no pose), best
    of ``repeats``: the speed of the file, against which read_scan is measured."""
    import pye57

    runs = []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        e57 = pye57.E57(str(scan_path))
        data = [e57.read_scan_raw(i) for i in range(e57.scan_count)]
        e57.close()
        runs.append((time.perf_counter() - t, time.process_time() - c))
        del data
    best = min(runs)
    return {"seconds": best[0], "cpu_seconds": best[1], "repeats": repeats, "runs_s": [r[0] for r in runs],
            "runs_cpu_s": [r[1] for r in runs]}


def voting_path(scan, diameter_m: float, n_points: int, repeats: int = 1) -> dict:
    """Spheres of an unorganised cloud without a scanner pose (the general path: normal voting): ``n_points`` of
    the scan taken evenly, their pose and grid dropped (a PLY export of a registered cloud). Best of ``repeats``
    (a fresh Scan each time: nothing is cached between runs)."""
    import numpy as np

    from lasercal.scan.read import Scan, ScanPart
    from lasercal.scan.targets import detect_targets

    idx = np.arange(0, scan.n_points, max(1, scan.n_points // n_points))[:n_points]
    pts = np.ascontiguousarray(scan.points[idx])
    inten = scan.intensity[idx] if scan.intensity is not None else None
    runs = []
    for _ in range(repeats):
        part = ScanPart(name="unorganised", points=pts, intensity=inten, color=None, row=None, col=None, grid=None,
                        T_file_scan=np.eye(4))
        cloud = Scan(path="unorganised", points=pts, intensity=inten, color=None, parts=[part])
        t, c = time.perf_counter(), time.process_time()
        found = detect_targets(cloud, {"kind": "sphere", "diameter_m": diameter_m})
        runs.append((time.perf_counter() - t, time.process_time() - c))
    best = min(runs)
    return {"points": len(pts), "spheres": len(found), "seconds": best[0], "cpu_seconds": best[1],
            "repeats": repeats, "runs_s": [r[0] for r in runs], "runs_cpu_s": [r[1] for r in runs]}


def bench(args, scan_path: Path, truth: dict) -> dict:
    import numpy as np
    import open3d  # noqa: F401  (imported before the stages so that no stage pays for it)
    import pye57  # noqa: F401
    import scipy.ndimage  # noqa: F401
    import scipy.optimize  # noqa: F401

    from lasercal.geometry.pose import T_from_pose_dict, deviation, invert
    from lasercal.model import load_robot
    from lasercal.scan.read import read_scan
    from lasercal.scan.register import register_scan
    from lasercal.scan.targets import detect_targets
    from lasercal.sim.layout import SiteOptions

    site = SiteOptions()
    specs = [{"kind": "sphere", "diameter_m": site.sphere_diameter_m},
             {"kind": "checkerboard", "size_m": site.checkerboard_size_m},
             {"kind": "circle", "diameter_m": site.disk_diameter_m}]
    kinds = [s["kind"] for s in specs]
    robot = load_robot(ROOT / truth["settings"]["robot"])
    mem = PeakRSS()
    rss0 = mem.rss()

    say(f"raw read (pye57 read_scan_raw) {scan_path} ...")
    raw = raw_read(scan_path, repeats=args.repeats)
    say(f"  {raw['seconds']:.1f} s (cpu {raw['cpu_seconds']:.1f} s), best of {args.repeats}")
    say(f"load {scan_path} ...")
    load_times = []
    for k in range(args.repeats):
        scan = None
        with PeakRSS() as load:
            scan = read_scan(scan_path)
        load_times.append((load.seconds, load.cpu_seconds))
        if k + 1 < args.repeats:
            del scan
    load_best = min(load_times)
    n = scan.n_points
    raw_bytes = n * 3 * 8 + n * 4
    say(f"  {n:,} points in {load.seconds:.1f} s")

    say("detect ...")
    det_runs = []
    for _ in range(args.repeats):
        marks = []
        with PeakRSS() as run:
            targets = detect_targets(scan, specs, progress=lambda done, total: marks.append(
                (time.perf_counter(), time.process_time())))
        det_runs.append((run, marks))
    det, marks = min(det_runs, key=lambda rm: rm[0].seconds)
    stage_names = ["grid"] + kinds
    edges = [(det.t0, det.c0)] + marks
    detect_split = {name: edges[i + 1][0] - edges[i][0] for i, name in enumerate(stage_names) if i + 1 < len(edges)}
    detect_split_cpu = {name: edges[i + 1][1] - edges[i][1] for i, name in enumerate(stage_names)
                        if i + 1 < len(edges)}
    say(f"  {len(targets)} targets in {det.seconds:.1f} s ("
        + ", ".join(f"{k} {v:.1f} s" for k, v in detect_split.items()) + f"), best of {args.repeats}")

    say("register ...")
    reg_err = None
    with PeakRSS() as reg:
        try:
            registration = register_scan(np.array([t.center for t in targets]).reshape(-1, 3),
                                         np.array([t.cov for t in targets]).reshape(-1, 3, 3), robot.fiducials)
        except Exception as exc:  # the bench reports a failed registration instead of stopping
            registration, reg_err = None, f"{type(exc).__name__}: {exc}"
    registration_out = {"seconds": reg.seconds, "peak_rss_above_start_bytes": reg.peak - rss0, "error": reg_err}
    if registration is not None:
        T_body_file_true = invert(T_from_pose_dict(truth["T_file_body"]))
        # error at the fiducials' centroid (the scan origin is kilometres away in a georeferenced file)
        c_body = registration.centroid_body
        c_file = T_body_file_true[:3, :3].T @ (c_body - T_body_file_true[:3, 3])
        pos_err = registration.T_body_scan[:3, :3] @ c_file + registration.T_body_scan[:3, 3] - c_body
        rot_err = deviation(registration.T_body_scan, T_body_file_true)[3:]
        registration_out.update(
            matched=sorted(registration.matches), rms_mm=registration.rms_m * 1e3,
            position_error_at_fiducials_mm=float(np.linalg.norm(pos_err) * 1e3),
            rotation_error_mrad=float(np.linalg.norm(rot_err) * 1e3))

    found_acc = accuracy([t.center for t in targets], [t.kind for t in targets], truth["targets"], kinds)
    ours_peak = max(load.peak, det.peak, reg.peak) - rss0

    # after register: the voting path's cloud, tree and normals are another scenario, and what the allocator keeps
    # of them must not count in the peak of load, detect and register
    say("voting path (no scanner pose) ...")
    voting = voting_path(scan, site.sphere_diameter_m, args.voting_points, repeats=args.repeats)
    say(f"  {voting['points']:,} points: {voting['spheres']} spheres in {voting['seconds']:.2f} s "
        f"(cpu {voting['cpu_seconds']:.2f} s)")

    baseline = None
    if not args.no_baseline:
        points = scan.points
        del targets
        say(f"baseline (open3d, voxel {args.voxel_m} m) ...")
        base_runs = []
        for _ in range(args.repeats):
            with PeakRSS() as run:
                res = baseline_spheres(points, site.sphere_diameter_m / 2, args.voxel_m, seed=args.seed)
            base_runs.append((run, res))
        base, res = min(base_runs, key=lambda rr: rr[0].seconds)
        say(f"  {len(res['centres'])} spheres in {base.seconds:.1f} s ("
            + ", ".join(f"{k} {v:.1f} s" for k, v in res["times"].items()) + ")")
        baseline = {"seconds": base.seconds, "cpu_seconds": base.cpu_seconds, "stages_s": res["times"],
                    "repeats": args.repeats, "runs_s": [r.seconds for r, _ in base_runs],
                    "runs_cpu_s": [r.cpu_seconds for r, _ in base_runs],
                    "voxel_m": args.voxel_m,
                    "points_after_voxel": res["n_down"], "planes_removed": res["n_planes"],
                    "points_after_planes": res["n_after_planes"], "clusters": res["n_clusters"],
                    "peak_rss_above_scan_bytes": base.peak - base.start,
                    "accuracy": accuracy(list(res["centres"]), ["sphere"] * len(res["centres"]), truth["targets"],
                                         ["sphere"])}

    profile = None
    if args.profile:
        say(f"detect with stage timers (best of {args.repeats}) ...")
        profile = profile_detect(scan, specs, args.repeats)
    grid = scan.parts[0].grid
    return {
        "detect_profile": profile,
        "file": {"path": str(scan_path), "bytes": scan_path.stat().st_size, "grid": list(grid),
                 "grid_cells": int(grid[0] * grid[1]), "points": n, "settings": truth["settings"]},
        "memory_method": mem.method,
        "raw_arrays_bytes": raw_bytes,
        "rss_before_load_bytes": rss0,
        "raw_read": raw,
        "load": {"seconds": load_best[0], "cpu_seconds": load_best[1], "peak_rss_above_start_bytes": load.peak - rss0,
                 "runs_s": [t[0] for t in load_times], "runs_cpu_s": [t[1] for t in load_times],
                 "rss_after_bytes": load.end - rss0, "repeats": args.repeats},
        "detect": {"seconds": det.seconds, "cpu_seconds": det.cpu_seconds, "split_s": detect_split,
                   "repeats": args.repeats, "runs_s": [r.seconds for r, _ in det_runs],
                   "runs_cpu_s": [r.cpu_seconds for r, _ in det_runs],
                   "split_cpu_s": detect_split_cpu,
                   "peak_rss_above_start_bytes": det.peak - rss0, "accuracy": found_acc},
        "voting_path": voting,
        "register": registration_out,
        "baseline": baseline,
        "ratios": {"load_over_raw_read": load_best[0] / raw["seconds"],
                   "load_over_raw_read_cpu": load_best[1] / raw["cpu_seconds"],
                   "detect_over_load": det.seconds / load_best[0],
                   "baseline_over_detect": baseline["seconds"] / det.seconds if baseline else None,
                   "baseline_over_detect_cpu": baseline["cpu_seconds"] / det.cpu_seconds if baseline else None,
                   "peak_over_raw_arrays": ours_peak / raw_bytes},
        "goals": {"load_over_raw_read_max": 1.5, "detect_over_load_max": 1.0, "baseline_over_detect_min": 10.0,
                  "peak_over_raw_arrays_max": 3.0, "voting_path_seconds_max": 2.0},
    }


def table(r: dict) -> str:
    gb = 1e9
    raw = r["raw_arrays_bytes"]
    f = r["file"]
    lines = [f"scan: {f['path']}  grid {f['grid'][0]} x {f['grid'][1]} = {f['grid_cells'] / 1e6:.1f} M cells, "
             f"{f['points'] / 1e6:.2f} M valid points, file {f['bytes'] / 1e6:.0f} MB",
             f"raw point arrays (N x 3 float64 + N float32 intensity): {raw / gb:.2f} GB;  "
             f"memory: {r['memory_method']}",
             "",
             f"{'stage':<22}{'seconds':>9}{'peak RSS GB':>13}{'x raw':>7}  notes"]

    def row(name, sec, peak, note=""):
        lines.append(f"{name:<22}{sec:9.2f}{peak / gb:13.2f}{peak / raw:7.2f}  {note}")

    lines.append(f"{'raw read (pye57)':<22}{r['raw_read']['seconds']:9.2f}{'':>13}{'':>7}  cpu "
                 f"{r['raw_read']['cpu_seconds']:.2f} s, best of {r['raw_read']['repeats']}")
    row("load (read_scan)", r["load"]["seconds"], r["load"]["peak_rss_above_start_bytes"],
        f"cpu {r['load']['cpu_seconds']:.2f} s, best of {r['load']['repeats']}; grid images built while reading")
    split = ", ".join(f"{k} {v:.2f}" for k, v in r["detect"]["split_s"].items())
    split_cpu = ", ".join(f"{k} {v:.2f}" for k, v in r["detect"]["split_cpu_s"].items())
    row("detect (3 kinds)", r["detect"]["seconds"], r["detect"]["peak_rss_above_start_bytes"],
        f"{split}; cpu {r['detect']['cpu_seconds']:.2f} s: {split_cpu}; best of {r['detect']['repeats']}")
    v = r["voting_path"]
    lines.append(f"{'voting (no pose)':<22}{v['seconds']:9.2f}{'':>13}{'':>7}  cpu {v['cpu_seconds']:.2f} s, "
                 f"{v['points']:,} points, {v['spheres']} spheres, best of {v['repeats']}")
    g = r["register"]
    note = (f"rms {g['rms_mm']:.2f} mm, error at fiducials {g['position_error_at_fiducials_mm']:.2f} mm / "
            f"{g['rotation_error_mrad']:.3f} mrad, matched {','.join(g['matched'])}" if g.get("rms_mm") is not None
            else f"FAILED {g['error']}")
    row("register", g["seconds"], g["peak_rss_above_start_bytes"], note)
    b = r["baseline"]
    if b:
        split = ", ".join(f"{k} {v:.2f}" for k, v in b["stages_s"].items())
        lines.append(f"{'baseline (open3d)':<22}{b['seconds']:9.2f}{b['peak_rss_above_scan_bytes'] / gb:13.2f}"
                     f"{'':>7}  above the loaded scan; cpu {b['cpu_seconds']:.2f} s; {split}; best of {b['repeats']}")
    q = r["ratios"]
    lines += ["",
              f"load / raw read    {q['load_over_raw_read']:6.2f}   "
              f"(goal <= 1.5; cpu {q['load_over_raw_read_cpu']:.2f})",
              f"detect / load      {q['detect_over_load']:6.2f}   (goal <= 1)",
              f"baseline / detect  {q['baseline_over_detect']:6.1f}   (goal >= 10; cpu "
              f"{q['baseline_over_detect_cpu']:.1f})" if q["baseline_over_detect"]
              else "baseline / detect     -   (baseline skipped)",
              f"voting path        {r['voting_path']['seconds']:6.2f} s (goal < 2 s; cpu "
              f"{r['voting_path']['cpu_seconds']:.2f} s)",
              f"peak / raw arrays  {q['peak_over_raw_arrays']:6.2f}   (goal < 3; load, detect and register)",
              "",
              f"{'accuracy':<22}{'found':>6}{'match':>6}{'miss':>5}{'false':>6}{'median mm':>10}{'max mm':>8}"]

    def acc(name, a):
        med = f"{a['median_mm']:10.2f}" if a["median_mm"] is not None else f"{'-':>10}"
        mx = f"{a['max_mm']:8.2f}" if a["max_mm"] is not None else f"{'-':>8}"
        lines.append(f"{name:<22}{a['found']:6d}{a['matched']:6d}{a['missed']:5d}{a['false_positives']:6d}{med}{mx}"
                     f"   ({a['visible']} of {a['true']} with >= {MIN_VISIBLE_POINTS} returns)")

    for kind, a in r["detect"]["accuracy"].items():
        acc(f"lasercal {kind}", a)
    if b:
        acc("baseline sphere", b["accuracy"]["sphere"])
    return "\n".join(lines)


def _rounded(x):
    if isinstance(x, float):
        return float(f"{x:.10g}")
    if isinstance(x, dict):
        return {k: _rounded(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_rounded(v) for v in x]
    return x


def main(argv=None) -> int:
    args = parse_args(argv)
    default = "scan2m.e57" if args.small else "scan40m.e57"
    scan_path = Path(args.scan) if args.scan else ROOT / "out" / "bench" / default
    if args.generate_only:
        generate(scan_path, scan_settings(args))
        return 0
    sys.path.insert(0, str(ROOT))
    truth = ensure_scan(args, scan_path)
    result = bench(args, scan_path, truth)
    text = table(result)
    if result.get("detect_profile"):
        text += "\n\n" + profile_table(result["detect_profile"])
    print(text)
    import lasercal
    from lasercal.model.yamlio import write_json_atomic

    out = Path(args.out) if args.out else ROOT / "out" / "bench" / ("bench_scan_small.json" if args.small
                                                                    else "bench_scan.json")
    doc = {"schema_version": SCHEMA_VERSION, "what": "lasercal scan-side benchmark (tools/bench_scan.py)",
           "created": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
           "lasercal_version": lasercal.__version__,
           "command": " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]),
           "host": {"cpus": os.cpu_count(), "python": sys.version.split()[0]}}
    doc.update(_rounded(result))
    write_json_atomic(out, doc)
    print(f"\nwritten {out}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
