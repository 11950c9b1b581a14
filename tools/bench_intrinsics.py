"""Board detection speed of lasercal intrinsics against plain OpenCV, on the same images in the same process.

    .venv/bin/python tools/bench_intrinsics.py [--sets ocv,thermal,mono,left,right,rendered] [--repeat 1]

Baseline: the loop every OpenCV tutorial writes -- ``cv2.findChessboardCorners`` (default flags) and, where it
succeeds, ``cv2.cornerSubPix`` with the tutorial's (11, 11) window -- on one thread. lasercal: ``find_views`` (read,
OpenCV's finders, X-junctions for partial views, refinement choice, checks) on one worker and on one per CPU.
Both read the files themselves. Printed per set: seconds, views found by each (lasercal's extra views counted),
the ratio lasercal / baseline (goal: at most 2 with one worker over all sets), and the ratio of seconds per view
found (the extra views counted). Read the ratios, not the seconds: the machine may be shared; ``--repeat 3``
keeps each timing's fastest run.

Sets: OpenCV's 13 sample views (tools/opencv_samples.py), the real sets of ../shared/realdata (thermal_board_czha626,
visible_mono_boofcv, visible_stereo_boofcv left / right), and a rendered set of 12 partial views (marker, border,
70 deg, occluder; lasercal/sim/boards.py) written to a temporary folder.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

from lasercal.image.board_views import default_jobs, find_views  # noqa: E402
from lasercal.image.boards import parse_board  # noqa: E402


def _realdata() -> Path:
    env = os.environ.get("LASERCAL_REALDATA")
    return Path(env) if env else ROOT.parent / "shared" / "realdata"


def sets(tmp: Path, wanted: list[str]) -> dict:
    out = {}
    real = _realdata()
    if "ocv" in wanted:
        import opencv_samples

        try:
            folder = opencv_samples.ensure_opencv_samples()
            out["ocv"] = ([folder / n for n in opencv_samples.NAMES], "chessboard:9x6:0.025", False)
        except opencv_samples.SamplesUnavailable as exc:
            print(f"ocv: skipped ({exc})")
    for name, folder, pattern, spec, thermal in (
            ("thermal", "thermal_board_czha626/images", "*.jpg", "chessboard:6x5:0.1", True),
            ("mono", "visible_mono_boofcv/chess", "*.jpg", "chessboard:4x6:0.03", False),
            ("left", "visible_stereo_boofcv/images", "left*.jpg", "chessboard:4x6:0.03", False),
            ("right", "visible_stereo_boofcv/images", "right*.jpg", "chessboard:4x6:0.03", False)):
        if name in wanted:
            files = sorted((real / folder).glob(pattern))
            if files:
                out[name] = (files, spec, thermal)
            else:
                print(f"{name}: skipped ({real / folder} not found)")
    if "rendered" in wanted:
        out["rendered"] = (_rendered(tmp), "chessboard:9x6:0.05", False)
    return out


def _rendered(tmp: Path) -> list[Path]:
    from lasercal.geometry.camera import CameraModel
    from lasercal.sim.boards import BoardImaging, MarkerSpec, Occluder, random_board_pose, render_board

    cam = CameraModel(640, 480, [[600.0, 0, 322.4], [0, 602.0, 238.8], [0, 0, 1]], [-0.3, 0.12, 0.001, -0.0005, 0])
    board = parse_board("chessboard:9x6:0.05")
    rng = np.random.default_rng(0)
    paths = []
    for k in range(12):
        kind = ("marker", "cut", "tilt70", "occluder")[k % 4]
        if kind == "cut":
            T = random_board_pose(cam, board, rng, cut=True)
        elif kind == "tilt70":
            T = random_board_pose(cam, board, rng, tilt_deg=72, min_tilt_deg=68, fill=(0.55, 0.8))
        else:
            T = random_board_pose(cam, board, rng)
        imaging = BoardImaging()
        if kind == "occluder":
            c = cam.project(board.object_points()[[22]] @ T[:3, :3].T + T[:3, 3])[0]
            imaging = BoardImaging(occluders=(Occluder(tuple(c), (56.0, 32.0), 30.0, 90.0),))
        img = render_board(cam, T, board, imaging, rng, marker=MarkerSpec() if kind == "marker" else None).image
        p = tmp / f"{kind}{k:02d}.png"
        cv2.imwrite(str(p), img)
        paths.append(p)
    return paths


def baseline(files, board) -> tuple[float, int]:
    """Seconds and views found by findChessboardCorners + cornerSubPix((11, 11)), one thread."""
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
    t0 = time.perf_counter()
    found = 0
    for f in files:
        g = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        ok, c = cv2.findChessboardCorners(g, board.pattern_size)
        if ok:
            cv2.cornerSubPix(g, c, (11, 11), (-1, -1), criteria)
            found += 1
    return time.perf_counter() - t0, found


def ours(files, board, thermal: bool, jobs: int) -> tuple[float, int]:
    from lasercal.image.board_views import DetectionAids

    t0 = time.perf_counter()
    finds = find_views(files, board, DetectionAids(thermal=thermal), jobs=jobs)
    return time.perf_counter() - t0, sum(f.detection is not None for f in finds)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sets", default="ocv,thermal,mono,left,right,rendered")
    ap.add_argument("--repeat", type=int, default=1, help="repeat each timing and keep the fastest")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    jobs = default_jobs()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, (files, spec, thermal) in sets(Path(tmp), args.sets.split(",")).items():
            board = parse_board(spec)
            tb, nb = min(baseline(files, board) for _ in range(args.repeat))
            t1, n1 = min(ours(files, board, thermal, 1) for _ in range(args.repeat))
            tj, nj = min(ours(files, board, thermal, jobs) for _ in range(args.repeat))
            rows.append((name, len(files), tb, nb, t1, n1, tj, jobs))
            print(f"{name:9s} {len(files):3d} images: OpenCV {tb:6.2f} s ({nb} found); lasercal 1 worker {t1:6.2f} s "
                  f"({n1} found, {n1 - nb:+d}), ratio {t1 / tb:.2f}{_per_view(tb, nb, t1, n1)}; {jobs} "
                  f"worker{'s' if jobs != 1 else ''} {tj:6.2f} s, ratio {tj / tb:.2f}", flush=True)
    tot_b, views_b = sum(r[2] for r in rows), sum(r[3] for r in rows)
    tot_1, views_1 = sum(r[4] for r in rows), sum(r[5] for r in rows)
    tot_j = sum(r[6] for r in rows)
    print(f"all sets: OpenCV {tot_b:.2f} s ({views_b} views), lasercal 1 worker {tot_1:.2f} s ({views_1} views) "
          f"ratio {tot_1 / tot_b:.2f}{_per_view(tot_b, views_b, tot_1, views_1)}; {jobs} "
          f"worker{'s' if jobs != 1 else ''} ratio {tot_j / tot_b:.2f}")
    return 0


def _per_view(t_base: float, n_base: int, t_ours: float, n_ours: int) -> str:
    """The ratio of seconds per view found (the extra views counted), when both found some."""
    if n_base == 0 or n_ours == 0:
        return ""
    return f" (per view found {(t_ours / n_ours) / (t_base / n_base):.2f})"


if __name__ == "__main__":
    sys.exit(main())
