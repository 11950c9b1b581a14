"""Are the reported intrinsics sigmas honest on rendered boards? The spread over many seeds against the reported.

    .venv/bin/python tools/bench_intrinsics_sigma.py [--seeds 100] [--views 12] [--bootstrap 50]
        [--modality thermal|visible] [--jobs 2]

Each seed renders a set of views of a 9x6 chessboard with lasercal/sim/boards.py (320 x 240, strong barrel
distortion; thermal: a 2 K heated board in 8-bit AGC video with 60 mK NETD and a 1 px PSF; visible: 2 grey levels
of noise, 0.7 px blur), from random poses tilted up to 45 deg, finds the corners as ``lasercal intrinsics`` does
(search_board), and calibrates (calibrate, with the bootstrap over the views). Over the seeds it compares the
standard deviation of each estimate (fx, fy, cx, cy) with the RMS of the reported sigma (issue 11: within 20 %),
and shows the analytic and the bootstrap sigmas apart, and how often the bootstrap was reported. Rendering and
detection take most of the time (about 5 s a seed on an idle core); seeds run in ``--jobs`` processes.
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

KEYS = ("fx", "fy", "cx", "cy")


def one_seed(args) -> dict | None:
    seed, n_views, bootstrap, modality = args
    import cv2

    from lasercal.geometry.camera import CameraModel
    from lasercal.image.boards import parse_board, search_board
    from lasercal.image.intrinsics import BoardView, IntrinsicsOptions, calibrate
    from lasercal.sim.boards import BoardImaging, random_board_pose, render_board, thermal_imaging

    cv2.setNumThreads(1)
    camera = CameraModel(320, 240, [[300.0, 0, 161.2], [0, 301.0, 119.4], [0, 0, 1]], [-0.3, 0.12, 0.001, -0.0005, 0])
    board = parse_board("chessboard:9x6:0.05")
    rng = np.random.default_rng(10_000 + seed)
    imaging = thermal_imaging(2.0, netd_k=0.06, blur_sigma_px=1.0) if modality == "thermal" else \
        BoardImaging(blur_sigma_px=0.7, noise=2.0)
    views = []
    for k in range(n_views):
        T = random_board_pose(camera, board, rng, tilt_deg=45)
        img = render_board(camera, T, board, imaging, rng).image
        det = search_board(img, board, try_variants=modality == "thermal").detection
        if det is not None:
            views.append(BoardView(f"v{k:02d}", det.image_points, det.object_points, det.method, det.fit_rms_px))
    try:
        r = calibrate(views, board, (camera.width, camera.height), IntrinsicsOptions(bootstrap=bootstrap, seed=seed))
    except Exception as exc:          # a seed that cannot calibrate is reported, not hidden
        return {"seed": seed, "error": str(exc)}
    sc = r.sigma_check
    return {"seed": seed, "n": len(r.used), "est": [getattr(r.camera, k) for k in KEYS],
            "reported": [r.std[k] for k in KEYS], "analytic": [sc.std_analytic[k] for k in KEYS],
            "bootstrap": [sc.std_bootstrap.get(k, np.nan) for k in KEYS],
            "boot_used": [sc.reported_from[k] == "bootstrap" for k in KEYS]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=100)
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--bootstrap", type=int, default=50)
    ap.add_argument("--modality", choices=["thermal", "visible"], default="thermal")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", metavar="FILE", help="also write the per-seed rows as JSON")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    tasks = [(s, args.views, args.bootstrap, args.modality) for s in range(args.seeds)]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(pool.map(one_seed, tasks))
    if args.json:
        import json

        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, default=float))
    bad = [r for r in rows if r is None or "error" in r]
    rows = [r for r in rows if r is not None and "error" not in r]
    est = np.array([r["est"] for r in rows])
    spread = est.std(axis=0, ddof=1)
    rms = {k: np.sqrt(np.nanmean(np.square([r[k] for r in rows]), axis=0)) for k in ("reported", "analytic",
                                                                                   "bootstrap")}
    used = np.mean([r["boot_used"] for r in rows], axis=0)
    print(f"{args.modality}, {len(rows)} seeds ({len(bad)} failed), {args.views} views each "
          f"(median {np.median([r['n'] for r in rows]):.0f} used), bootstrap {args.bootstrap}; "
          f"{time.perf_counter() - t0:.0f} s")
    print(f"{'':4s} {'spread':>8s} {'reported':>9s} {'ratio':>6s} {'analytic':>9s} {'bootstrap':>10s} "
          f"{'boot reported':>14s}")
    for i, k in enumerate(KEYS):
        print(f"{k:4s} {spread[i]:8.3f} {rms['reported'][i]:9.3f} {rms['reported'][i] / spread[i]:6.2f} "
              f"{rms['analytic'][i]:9.3f} {rms['bootstrap'][i]:10.3f} {100 * used[i]:13.0f}%")
    worst = float(np.max(np.abs(rms["reported"] / spread - 1)))
    print(f"worst |reported / spread - 1| = {worst:.2f} (goal <= 0.20)")
    for r in bad[:5]:
        print(f"seed {r['seed'] if r else '?'} failed: {r.get('error') if r else ''}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
