"""Speed of the steps the tests once timed, each as a ratio against a baseline measured in the same process.

The test suite holds no wall-clock assertion (a loaded CI machine made them fail by chance); the speed goals live
here. Each case runs on the same synthetic input as its test and is timed against a baseline that does comparable
work on the same input, interleaved with it (best of ``--repeat`` blocks of each, a block at least 0.25 s of
calls), so that the load of a shared machine cancels in the ratio:

- joint: ``solve_joint`` on the 12-capture problem of tests/test_joint.py (robust start, outlier rounds, each
  capture's own estimate, covariances), against OpenCV's iterative ``solvePnP`` of every capture and camera of
  the same problem on its own (the estimate a joint solve improves on).
- render: a full 320x240 thermal render with its truth (warm ray cache; tests/test_sim_render.py), against
  OpenCV's ``undistortPoints`` of its 76 800 pixel centres (the rays the cache holds).
- fiducials: ``match_fiducials`` of 40 scan targets against 8 fiducials (tests/test_register.py), against an
  exhaustive search in numpy: every ordered triple of targets for the first three fiducials, one batched Kabsch
  fit each, the fiducials counted within tolerance.
- p3p: ``match_detections`` without a nominal pose (the P3P search, 8 scenes of tests/test_correspond.py), against
  the same matches with the true pose as the nominal.
- selection: D-optimal choice of 24 of 120 board views (tests/test_intrinsics.py), against Zhang's calibration of
  all 120.

A ratio is ``case / baseline`` (lower is better). The goals are regression guards: the ratios measured over five
runs on 2026-12-17 on the shared 2-core machine at load averages 8-15 (joint 235-1110: its baseline is a few ms,
so the load moves it most; render 28-36; fiducials 0.0036-0.0087; p3p 8.7-13; selection 0.19-0.32), with about a
factor 2 of room over the worst. A goal missed is exit status 1.

    .venv/bin/python tools/bench_speed.py [--repeat 3] [--only joint,render] [--json out/bench/bench_speed.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))     # the tests' own scene builders (their modules import each other)

GOALS = {  # case -> highest acceptable case / baseline ratio (see the module docstring)
    "joint": 2000.0,
    "render": 60.0,
    "fiducials": 0.02,   # the distance-pattern search: fifty times under the exhaustive one
    "p3p": 30.0,
    "selection": 0.6,    # choosing 24 views and calibrating with them: well under calibrating with all 120
}


MIN_BLOCK_S = 0.25
"""A timing covers at least 0.25 s (a short call is repeated in a block and its mean taken): a call of a few ms
timed alone measures the scheduler of a loaded machine more than the call."""


def calls_per_block(fn) -> int:
    """How many calls of ``fn`` make a block of at least :data:`MIN_BLOCK_S` (from one timed call)."""
    t = time.perf_counter()
    fn()
    return max(1, int(np.ceil(MIN_BLOCK_S / max(time.perf_counter() - t, 1e-6))))


def time_block(fn, n: int) -> float:
    """Mean seconds of one call of ``fn`` over a block of ``n`` calls."""
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n


def interleaved(case, baseline, repeat: int) -> tuple[float, float]:
    """Best times of ``case`` and ``baseline`` (per call), run alternately so that load changes hit both."""
    n_case, n_base = calls_per_block(case), calls_per_block(baseline)
    t_case, t_base = [], []
    for _ in range(repeat):
        t_case.append(time_block(case, n_case))
        t_base.append(time_block(baseline, n_base))
    return min(t_case), min(t_base)


# --- cases -----------------------------------------------------------------------------------------------------------

def case_joint():
    import cv2
    from test_joint import make_problem

    from lasercal.solve.joint import solve_joint

    problem, _, _ = make_problem(1)
    groups: dict[tuple[str, str], list] = {}
    for o in problem.observations:
        if o.target >= 0:
            groups.setdefault((o.capture, o.camera), []).append(o)
    views = []
    for (_, cam_name), obs in groups.items():
        if len(obs) >= 6:
            cam = problem.cameras[cam_name]
            views.append((problem.targets_body[[o.target for o in obs]], np.array([o.uv for o in obs]), cam.K,
                          cam.dist))

    def opencv_pnp():
        for p_body, uv, K, dist in views:
            ok, _, _ = cv2.solvePnP(p_body, uv, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
            assert ok

    return (lambda: solve_joint(problem)), opencv_pnp, "solve_joint, 12 captures", \
        f"cv2.solvePnP of its {len(views)} capture-camera views one by one"


def case_render():
    import cv2
    from test_sim_render import DISTORTED, SPHERE_RADIUS_M, T_BODY_CAM, _point_at_pixel, _scene

    from lasercal.sim.render import render_thermal_clean

    scene, _, hot = _scene()
    for i in range(6):
        scene.add_sphere(_point_at_pixel(DISTORTED, (40 + 45 * i, 60 + 20 * i), 5.0), SPHERE_RADIUS_M, hot)
    render_thermal_clean(scene, DISTORTED, T_BODY_CAM)               # warm the per-camera ray cache
    v, u = np.mgrid[0:DISTORTED.height, 0:DISTORTED.width]
    pts = np.column_stack([u.ravel(), v.ravel()]).reshape(-1, 1, 2).astype(np.float64)

    def undistort():
        cv2.undistortPoints(pts, DISTORTED.K, DISTORTED.dist)

    return (lambda: render_thermal_clean(scene, DISTORTED, T_BODY_CAM, return_truth=True)), undistort, \
        "thermal render 320x240 with truth", f"cv2.undistortPoints of its {len(pts)} pixel centres"


def case_fiducials():
    from test_register import ROAZ2, make_scan

    from lasercal.scan.register import DEFAULT_TOL_M, match_fiducials

    rng = np.random.default_rng(3)
    fiducials = np.vstack([ROAZ2, [[0.9, -0.95, 0.55], [-1.1, -1.02, 1.45]]])
    pts, _, _, truth = make_scan(rng, fiducials, np.arange(8), n_extra=32)

    def exhaustive():
        n = len(pts)
        i, j, k = np.meshgrid(np.arange(n), np.arange(n), np.arange(n), indexing="ij")
        ok = (i != j) & (j != k) & (i != k)
        tri = np.stack([i[ok], j[ok], k[ok]], axis=1)               # (n (n-1) (n-2), 3) ordered triples
        src = fiducials[:3] - fiducials[:3].mean(axis=0)
        dst = pts[tri]
        dst_c = dst - dst.mean(axis=1, keepdims=True)
        U, _, Vt = np.linalg.svd(np.einsum("ki,nkj->nij", src, dst_c))
        d = np.sign(np.linalg.det(U @ Vt))
        U[:, :, 2] *= d[:, None]
        R = np.transpose(U @ Vt, (0, 2, 1))                          # fiducial body -> scan
        t = dst.mean(axis=1) - np.einsum("nij,j->ni", R, fiducials[:3].mean(axis=0))
        pred = np.einsum("nij,mj->nmi", R, fiducials) + t[:, None]  # (n_tri, 8, 3)
        best = 0
        for chunk in np.array_split(np.arange(len(tri)), 16):
            dist = np.linalg.norm(pred[chunk][:, :, None] - pts[None, None], axis=-1).min(axis=2)
            best = max(best, int((dist < DEFAULT_TOL_M).sum(axis=1).max()))
        assert best == len(fiducials)

    def ours():
        assert match_fiducials(pts, fiducials).matches == truth

    return ours, exhaustive, "match_fiducials, 40 targets / 8 fiducials", "exhaustive triples + batched Kabsch"


def case_p3p():
    from test_correspond import NOISE_PX, ROBOTS, make_scene

    from lasercal.model import load_camera_info
    from lasercal.solve.correspond import match_detections

    cam = load_camera_info(ROBOTS / "roaz2_thermal.yaml")
    rng = np.random.default_rng(21)
    scenes = [make_scene(rng, cam, NOISE_PX["thermal"]) for _ in range(8)]

    def blind():
        for sc in scenes:
            match_detections(sc["uv"], sc["points_body"], cam, None, uv_cov=sc["uv_cov"])

    def guided():
        for sc in scenes:
            match_detections(sc["uv"], sc["points_body"], cam, sc["T_body_cam"], uv_cov=sc["uv_cov"])

    return blind, guided, "8 thermal matches without a nominal (P3P)", "the same with the true pose as nominal"


def case_selection():
    from test_intrinsics import BOARD, _synthetic_views

    from lasercal.image.intrinsics import calibrate

    views = _synthetic_views(120, np.random.default_rng(4))
    return (lambda: calibrate(views, BOARD, (320, 240), max_views=24)), \
        (lambda: calibrate(views, BOARD, (320, 240))), "calibrate with 24 of 120 views chosen", \
        "calibrate with all 120 views"


CASES = {"joint": case_joint, "render": case_render, "fiducials": case_fiducials, "p3p": case_p3p,
         "selection": case_selection}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3, help="runs of each case and baseline (best is kept)")
    ap.add_argument("--only", help="comma-separated cases (default all: " + ", ".join(CASES) + ")")
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args()
    names = args.only.split(",") if args.only else list(CASES)
    unknown = [n for n in names if n not in CASES]
    if unknown:
        ap.error(f"unknown case(s) {unknown}; use some of {list(CASES)}")
    rows, failed = [], []
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"load average at start {load:.2f}; best of {args.repeat}, case and baseline interleaved")
    print("| case | what | s | baseline | s | ratio | goal |\n|---|---|---|---|---|---|---|")
    for name in names:
        case, baseline, what, what_base = CASES[name]()
        t_case, t_base = interleaved(case, baseline, args.repeat)
        ratio = t_case / t_base
        ok = ratio <= GOALS[name]
        if not ok:
            failed.append(name)
        rows.append({"case": name, "what": what, "seconds": t_case, "baseline": what_base,
                     "baseline_seconds": t_base, "ratio": ratio, "goal_ratio": GOALS[name], "ok": ok})
        print(f"| {name} | {what} | {t_case:.3f} | {what_base} | {t_base:.3f} | {ratio:.3g} | "
              f"<= {GOALS[name]:g} {'ok' if ok else 'MISSED'} |", flush=True)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"load_average": load, "repeat": args.repeat, "cases": rows}, indent=1))
    if failed:
        print(f"goal missed: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
