"""Calibrate a camera's intrinsics from images of a planar board (Zhang's method through OpenCV).

  lasercal intrinsics IMAGES... --board chessboard:9x6:0.05 --out cam.yaml
      [--opencv cam_cv.yaml] [--coverage coverage.png] [--thermal] [--invert] [--clahe]
      [--max-views 40] [--model plumb_bob|rational_polynomial|equidistant] [--json]

IMAGES are image files or folders of them (8- or 16-bit PNG/TIFF/...), all of one camera and one size.

Boards (sizes in metres):
  chessboard:COLSxROWS:SQUARE_M              COLSxROWS = inner corners (10 x 7 squares -> 9x6)
  circles:COLSxROWS:SPACING_M[:DIAMETER_M]   symmetric circle grid
  acircles:COLSxROWS:SPACING_M[:DIAMETER_M]  OpenCV asymmetric circle grid (e.g. 4x11)
  charuco:COLSxROWS:SQUARE_M:MARKER_M[:DICT] COLSxROWS = squares; DICT e.g. DICT_5X5_100
Giving the circle diameter lets lasercal remove the perspective bias of blob centres.

Thermal images (--thermal): every image must be 16-bit (raw counts or centikelvin); an 8-bit image is an error
(it is usually an AGC or palette export mixed into the set; drop --thermal to calibrate 8-bit exports on purpose).
Detection runs on an 8-bit copy: a 1..99 percentile stretch (--percentiles), optional CLAHE (--clahe) and inversion
(--invert, for boards whose squares or circles are hot on a cold border). The raw images are never altered.

Images where the board is not found, or with too few points, are reported and skipped; views whose reprojection
error is far above the others' are rejected as outliers and the calibration repeated. With --max-views N and more
views than N, the N views that best constrain the intrinsics are chosen (greedy D-optimal design on the Fisher
information of each view).

Writes OUT as ROS camera_info YAML (atomically) and, with --opencv, an OpenCV FileStorage YAML as OpenCV's
calibration sample writes it. Prints the RMS reprojection error, the worst view, the views used and rejected, and
the intrinsics with their standard deviations; --json prints one JSON object instead.
Bad input (unreadable file, images of different sizes, board never found) is one 'error:' line and exit status 2.
"""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    parser = subparsers.add_parser("intrinsics", help="calibrate camera intrinsics from board images",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("images", nargs="+", metavar="IMAGES", help="board images (files or folders)")
    parser.add_argument("--board", required=True, help="board spec, e.g. chessboard:9x6:0.05 (see above)")
    parser.add_argument("--out", required=True, help="output ROS camera_info YAML")
    parser.add_argument("--opencv", metavar="FILE", help="also write an OpenCV FileStorage YAML")
    parser.add_argument("--coverage", metavar="PNG", help="write a coverage plot (board points, per-view errors)")
    parser.add_argument("--thermal", action="store_true", help="16-bit thermal images (radiometric counts)")
    parser.add_argument("--invert", action="store_true", help="invert the detection image (hot features -> dark)")
    parser.add_argument("--clahe", action="store_true", help="local contrast equalisation before detection")
    parser.add_argument("--percentiles", type=float, nargs=2, default=(1.0, 99.0), metavar=("LOW", "HIGH"),
                        help="detection stretch: these percentiles map to black and white (default 1 99)")
    parser.add_argument("--max-views", type=int, metavar="N",
                        help="use at most N views, chosen to best constrain the intrinsics")
    parser.add_argument("--selection", choices=["greedy", "convex"], default="greedy",
                        help="frame selection method (default greedy D-optimal; convex: cvxpy relaxation)")
    parser.add_argument("--model", choices=["plumb_bob", "rational_polynomial", "equidistant"], default="plumb_bob",
                        help="distortion model (default plumb_bob: k1 k2 p1 p2 k3)")
    parser.add_argument("--blobs", choices=["auto", "dark", "light"], default="auto",
                        help="circle grids: dark or light (hot) circles (default: try both)")
    parser.add_argument("--outlier-factor", type=float, default=3.0,
                        help="reject a view whose RMS error exceeds this multiple of the median (default 3)")
    parser.add_argument("--name", help="camera_name in the output (default: the output file's stem)")
    parser.add_argument("--jobs", type=int, default=0, help="detection threads (default: one per CPU)")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")
    parser.set_defaults(func=run)


def run(args) -> int:
    import datetime as dt
    import json
    import sys
    import time
    from pathlib import Path

    from .. import __version__
    from ..errors import InputError
    from ..image.boards import DetectOptions, parse_board
    from ..image.intrinsics import calibrate
    from ..model.intrinsics import write_camera_info

    board = parse_board(args.board)
    if args.max_views is not None and args.max_views < 4:
        raise InputError(f"--max-views {args.max_views} is too small", key="--max-views", fix="give at least 4")
    lo, hi = args.percentiles
    if not 0 <= lo < hi <= 100:
        raise InputError(f"--percentiles {lo:g} {hi:g} must satisfy 0 <= LOW < HIGH <= 100", key="--percentiles",
                         fix="e.g. --percentiles 1 99")
    if not args.outlier_factor > 1.0:
        raise InputError(f"--outlier-factor {args.outlier_factor:g} must be above 1 (a multiple of the median view "
                         f"error)", key="--outlier-factor", fix="e.g. --outlier-factor 3 (the default)")
    paths = _expand(args.images)
    options = DetectOptions(blob_color={"auto": None, "dark": 0, "light": 255}[args.blobs])
    t0 = time.perf_counter()
    found = _detect_all(paths, board, options, args)
    t_detect = time.perf_counter() - t0
    size = _common_size(found)
    views = [f["view"] for f in found]
    n_found = sum(v.image_points is not None for v in views)
    if n_found == 0:
        raise InputError(f"board {board} not found in any of the {len(paths)} images ({_names(paths)})",
                         fix=_not_found_fix(board, args))
    name = args.name or Path(args.out).stem
    result = calibrate(views, board, size, model=args.model, max_views=args.max_views, selection=args.selection,
                       outlier_factor=args.outlier_factor, name=name)

    refuse_implausible(result)
    command = args.command_line
    now = dt.datetime.now(dt.timezone.utc).replace(tzinfo=None).isoformat(timespec="seconds") + "Z"
    header = [f"lasercal intrinsics of camera '{name}' ({args.model}) from {len(paths)} images of {board}",
              f"RMS reprojection error {result.rms_px:.4f} px over {len(result.used)} views",
              f"generated {now} by lasercal {__version__}", f"command: {command}"]
    write_camera_info(args.out, result.camera, header_lines=header)
    if args.opencv:
        write_opencv_yaml(args.opencv, result, board, now)
    if args.coverage:
        from ..image.coverage import coverage_png

        coverage_png(result, args.coverage, title=f"{name}: RMS {result.rms_px:.3f} px, {len(result.used)} views")
    if args.json:
        print(json.dumps(result_json(result, board, t_detect)))
    else:
        for line in summary_lines(result, t_detect):
            print(line)
        written = [args.out] + [p for p in (args.opencv, args.coverage) if p]
        print("wrote " + ", ".join(written))
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    return 0


# --- helpers -------------------------------------------------------------------------------------------------------


def refuse_implausible(result) -> None:
    """Raise DegenerateError (exit 2, nothing written) for intrinsics no real camera has: a principal point outside
    the image or a focal length that is not positive. Weak views (few, or all facing the camera) give such results
    with a small formal RMS; a warning would let them through into a robot's configuration. (The finer plausibility
    tests live in :mod:`lasercal.image.intrinsics`.)"""
    from ..errors import DegenerateError

    c = result.camera
    problems = []
    if not (0.0 <= c.cx <= c.width and 0.0 <= c.cy <= c.height):
        problems.append(f"principal point ({c.cx:.1f}, {c.cy:.1f}) px lies outside the {c.width}x{c.height} image")
    if not (c.fx > 0 and c.fy > 0):
        problems.append(f"focal length fx {c.fx:.1f}, fy {c.fy:.1f} px is not positive")
    if problems:
        raise DegenerateError("implausible intrinsics from " f"{len(result.used)} views: " + "; ".join(problems),
                              fix="add views with the board tilted 20-45 deg and near the image corners (the views "
                                  "given do not constrain the principal point); nothing was written")



def _expand(items) -> list:
    """Files as given; folders -> their image files, sorted. Missing paths are errors naming them."""
    from pathlib import Path

    from ..errors import InputError
    from ..image.load import IMAGE_SUFFIXES

    out = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise InputError("folder holds no images", path=str(p),
                                 fix=f"give image files ({', '.join(IMAGE_SUFFIXES)})")
            out.extend(files)
        elif not p.exists():
            raise InputError("image file not found", path=str(p), fix="check the path and the shell glob")
        else:
            out.append(p)
    seen = set()
    unique = []
    for p in out:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(p)
    return unique


def _detect_all(paths, board, options, args) -> list[dict]:
    """Read, preprocess and detect every image (threads: OpenCV releases the GIL). Raises the first read error."""
    import os
    from concurrent.futures import ThreadPoolExecutor

    import cv2

    from ..image.boards import find_board
    from ..image.intrinsics import BoardView
    from ..image.load import read_image

    def one(path):
        img = read_image(path, expect="u16" if args.thermal else None)
        stretch = tuple(args.percentiles) if (img.dtype != "uint8" or args.thermal) else None
        det = find_board(img, board, percentiles=stretch, invert=args.invert, clahe=args.clahe, options=options)
        label = str(path)
        if det is None:
            view = BoardView(label)
        else:
            view = BoardView(label, det.image_points, det.object_points)
        return {"path": path, "size": (img.shape[1], img.shape[0]), "view": view,
                "method": det.method if det else None}

    jobs = args.jobs or min(8, os.cpu_count() or 1)
    cv2.setNumThreads(1 if jobs > 1 else -1)
    if jobs <= 1 or len(paths) < 3:
        return [one(p) for p in paths]
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(one, p) for p in paths]
        return [f.result() for f in futures]     # in input order: the first failing file is the one reported


def _common_size(found) -> tuple[int, int]:
    """The size shared by all images; an error names the files whose size differs from the majority."""
    from collections import Counter

    from ..errors import InputError

    sizes = Counter(f["size"] for f in found)
    (w, h), n = sizes.most_common(1)[0]
    odd = [f for f in found if f["size"] != (w, h)]
    if odd:
        first = odd[0]
        others = f" and {len(odd) - 1} more" if len(odd) > 1 else ""
        raise InputError(f"image is {first['size'][0]}x{first['size'][1]} but {n} of the {len(found)} images are "
                         f"{w}x{h}{others}", path=str(first["path"]),
                         fix="calibrate one camera (one image size) per run; remove the odd file(s)")
    return (w, h)


def _names(paths, n: int = 4) -> str:
    shown = ", ".join(str(p) for p in paths[:n])
    return shown + (f", ... {len(paths) - n} more" if len(paths) > n else "")


def _not_found_fix(board, args) -> str:
    if board.kind == "chessboard":
        hint = (f"check COLSxROWS: chessboard counts inner corners ({board.cols}x{board.rows} means "
                f"{board.cols + 1}x{board.rows + 1} squares)")
    elif board.kind == "charuco":
        hint = "check COLSxROWS (squares), the marker size and the dictionary (:DICT_...)"
    else:
        hint = "check COLSxROWS (circles per row x rows) and circles vs acircles; try --blobs light or dark"
    if args.thermal or args.invert:
        hint += "; try " + " / ".join(x for x, on in (("--invert", not args.invert), ("--clahe", not args.clahe),
                                                       ("no --invert", args.invert)) if on)
    else:
        hint += "; for thermal images where the pattern is hot on a cold border try --invert, for low contrast --clahe"
    return hint


def summary_lines(result, t_detect: float | None = None) -> list[str]:
    """mrcal-style summary of an :class:`IntrinsicsResult`."""
    worst, worst_px = result.worst_view
    counts = result.rejected_counts()
    rej = f"{len(result.rejected)} rejected" + (
        " (" + ", ".join(f"{k}: {n}" for k, n in counts.items()) + ")" if counts else "")
    s = result.std
    c = result.camera
    lines = [f"RMS reprojection error {result.rms_px:.3f} px, worst view {_stem(worst)} {worst_px:.3f} px, "
             f"{len(result.used)} views used, {rej}; fx {c.fx:.1f} ± {s['fx']:.1f} px, cx {c.cx:.1f} ± "
             f"{s['cx']:.1f} px"]
    lines.append(f"  fx {c.fx:.3f} ± {s['fx']:.3f}  fy {c.fy:.3f} ± {s['fy']:.3f}  cx {c.cx:.3f} ± {s['cx']:.3f}  "
                 f"cy {c.cy:.3f} ± {s['cy']:.3f} px ({result.n_points} points)")
    dist = "  ".join(f"{k} {v:.5g} ± {s[k]:.2g}" for k, v in zip(result.param_names[4:], c.dist))
    lines.append(f"  {c.distortion_model}: {dist}")
    for r in result.rejected:
        lines.append(f"  rejected {r.name}: {r.reason}" + (f" ({r.detail})" if r.detail else ""))
    if result.selection is not None:
        sel = result.selection
        lines.append(f"  frame selection ({sel.method} D-optimal): {sel.n_selected} of {sel.n_candidates} views in "
                     f"{sel.seconds:.2f} s, log det of the information {sel.logdet_ratio:+.2f} relative to all views")
    timing = f"  calibration {result.seconds:.2f} s"
    if t_detect is not None:
        timing = f"  detection {t_detect:.2f} s, calibration {result.seconds:.2f} s"
    lines.append(timing)
    return lines


def result_json(result, board, t_detect: float | None = None) -> dict:
    c = result.camera
    out = {
        "camera_info": c.to_camera_info(),
        "board": str(board),
        "rms_px": result.rms_px,
        "worst_view": {"name": result.worst_view[0], "rms_px": result.worst_view[1]},
        "n_views": len(result.used),
        "n_points": result.n_points,
        "std": result.std,
        "per_view_rms_px": result.per_view_rms_px,
        "rejected": [{"name": r.name, "reason": r.reason, "detail": r.detail} for r in result.rejected],
        "selection": None,
        "seconds": {"detection": t_detect, "calibration": result.seconds},
        "warnings": list(result.warnings),
    }
    if result.selection is not None:
        s = result.selection
        out["selection"] = {"method": s.method, "n_candidates": s.n_candidates, "n_selected": s.n_selected,
                            "selected": list(s.selected), "seconds": s.seconds, "logdet_ratio": s.logdet_ratio}
    return out


def _stem(name: str) -> str:
    from pathlib import Path

    return Path(name).stem


def write_opencv_yaml(path, result, board, time_text: str):
    """OpenCV FileStorage YAML with the keys of OpenCV's samples/cpp/calibration.cpp (``%YAML:1.0`` header)."""
    import cv2
    import numpy as np

    from ..model.yamlio import write_bytes_atomic

    c = result.camera
    fs = cv2.FileStorage("out.yaml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY | cv2.FILE_STORAGE_FORMAT_YAML)
    fs.write("calibration_time", time_text)
    fs.write("nr_of_frames", len(result.used))
    fs.write("image_width", c.width)
    fs.write("image_height", c.height)
    fs.write("board_width", board.cols)
    fs.write("board_height", board.rows)
    fs.write("square_size", board.pitch_m)
    fs.write("distortion_model", c.distortion_model)
    fs.write("camera_matrix", np.asarray(c.K, dtype=np.float64))
    fs.write("distortion_coefficients", np.asarray(c.dist, dtype=np.float64).reshape(-1, 1))
    fs.write("avg_reprojection_error", float(result.rms_px))
    fs.write("per_view_reprojection_errors",
             np.array(list(result.per_view_rms_px.values()), dtype=np.float64).reshape(-1, 1))
    text = fs.releaseAndGetString()
    lines = text.splitlines()
    if lines and lines[0].startswith("%YAML"):
        lines[0] = "%YAML:1.0"          # the header OpenCV 3/4 and calibration.cpp write; OpenCV 5 reads both
    data = "\n".join(lines) + "\n"
    check = cv2.FileStorage(data, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    K = check.getNode("camera_matrix").mat()
    check.release()
    if K is None or not np.allclose(K, c.K):
        raise RuntimeError("the OpenCV YAML does not read back")
    return write_bytes_atomic(path, data.encode("utf-8"))
