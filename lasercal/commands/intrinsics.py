"""Calibrate a camera's intrinsics from images of a planar board (Zhang's method through OpenCV).

  lasercal intrinsics IMAGES... --board chessboard:9x6:0.05 --out cam.yaml
      [--opencv cam_cv.yaml] [--coverage coverage.png] [--thermal] [--invert] [--clahe]
      [--model plumb_bob|rational|fisheye] [--fix-k3] [--zero-tangent] [--fix-aspect] [--fix-principal-point]
      [--robot ROBOT.yaml --camera NAME | --nominal-fov-deg DEG] [--force] [--bootstrap N] [--json]

IMAGES are image files or folders of them (8- or 16-bit PNG/TIFF/JPEG...), all of one camera and one size.

Boards (sizes in metres):
  chessboard:COLSxROWS:SQUARE_M[:DICT]       COLSxROWS = inner corners (10 x 7 squares -> 9x6); DICT: the ArUco
                                             dictionary of a marker printed over the board's centre, if it has one
  circles:COLSxROWS:SPACING_M[:DIAMETER_M]   symmetric circle grid
  acircles:COLSxROWS:SPACING_M[:DIAMETER_M]  OpenCV asymmetric circle grid (e.g. 4x11)
  charuco:COLSxROWS:SQUARE_M:MARKER_M[:DICT] COLSxROWS = squares; DICT e.g. DICT_5X5_100
Giving the circle diameter lets lasercal remove the perspective bias of blob centres.

Chessboards are found whole by OpenCV's finders, and partly -- cut by the image border, under a fiducial marker, a
hand or a reflection, steeply inclined -- from their X-junctions: each view gives the corners it has. Corners are
refined several ways and the refinement the board's smooth image fits best is kept; grids that cannot be a board's
image (cells out of order, rows skipped, a board with more corners than the spec) are rejected and say why.

Thermal images (--thermal): 8-bit AGC video frames or 16-bit raw counts, either; --thermal selects detection aids,
not a bit depth: every frame is stretched (1..99 percentiles, --percentiles), and OpenCV's finders are retried on
the inverted and the CLAHE-equalised frame. --invert and --clahe force those (boards whose squares are hot on a cold
border). The raw images are never altered; corners are refined on the plain stretch.

Distortion: --model plumb_bob (k1 k2 p1 p2 k3, default), rational (k1..k6), fisheye (equidistant k1..k4). Hold
terms the data cannot determine: --fix-k3 (Kalibr's radtan has no k3), --fix-k1 .. --fix-k6, --zero-tangent
(p1 = p2 = 0), --fix-aspect (fx = fy), --fix-principal-point (at the image centre).

Views: images where the board is not found are reported and skipped; a view whose reprojection error is far above
both the others' median and an absolute floor from the corner noise is an outlier, dropped, and the calibration
repeated (a clean set loses no view). With --max-views N, the N views that best constrain the intrinsics are kept
(D-optimal design). A per-view table shows every image: points, detector, RMS, and why it was left out.

Uncertainty: the standard deviations are OpenCV's analytic ones beside a bootstrap over the views (--bootstrap N
resamples, default 100; 0 disables) and a split-half check; where the bootstrap shows the analytic ones optimistic,
the bootstrap is reported and the output says so.

Plausibility: fx/fy near 1, the principal point in the central part of the image, the field of view near the
robot file's camera (--robot, --camera) or a given --nominal-fov-deg, the RMS below a limit per modality,
meaningful sigmas, and stability (resamples of the views do not move the result far: it does not rest on one or two
views; checked when the bootstrap runs, 20 resamples or more). A calibration that fails is exit status 2 with the
numbers and the likely cause, and nothing is written, unless --force; the verdict is always printed and written in
the output's header.

Writes OUT as ROS camera_info YAML (atomically) and, with --opencv, an OpenCV FileStorage YAML as OpenCV's
calibration sample writes it. Prints the RMS reprojection error, the intrinsics with their standard deviations, the
plausibility checks and the per-view table (--json: one JSON object instead). Detection runs on every core
(--jobs), with a progress bar on a terminal (--quiet: none). Bad input (unreadable file, images of different sizes,
board never found) is one 'error:' line and exit status 2.
"""

from __future__ import annotations

import argparse

MODEL_CHOICES = ["plumb_bob", "rational", "rational_polynomial", "fisheye", "equidistant"]


def register(subparsers) -> None:
    parser = subparsers.add_parser("intrinsics", help="calibrate camera intrinsics from board images",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("images", nargs="+", metavar="IMAGES", help="board images (files or folders)")
    parser.add_argument("--board", required=True, help="board spec, e.g. chessboard:9x6:0.05 (see above)")
    parser.add_argument("--out", required=True, help="output ROS camera_info YAML")
    parser.add_argument("--opencv", metavar="FILE", help="also write an OpenCV FileStorage YAML")
    parser.add_argument("--coverage", metavar="PNG", help="write a coverage plot (board points, per-view errors)")
    add_detection_arguments(parser)
    add_model_arguments(parser)
    parser.add_argument("--robot", metavar="ROBOT.yaml", help="robot file whose --camera is the nominal camera")
    parser.add_argument("--camera", metavar="NAME", help="the camera of --robot this calibrates")
    parser.add_argument("--nominal-fov-deg", type=float, metavar="DEG",
                        help="nominal horizontal field of view, degrees (plausibility check)")
    parser.add_argument("--max-views", type=int, metavar="N",
                        help="use at most N views, chosen to best constrain the intrinsics")
    parser.add_argument("--selection", choices=["greedy", "convex"], default="greedy",
                        help="frame selection method (default greedy D-optimal; convex: cvxpy relaxation)")
    parser.add_argument("--name", help="camera_name in the output (default: the output file's stem)")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")
    parser.set_defaults(func=run)


def add_detection_arguments(parser) -> None:
    """Detection options shared by ``intrinsics`` and ``stereo``."""
    parser.add_argument("--thermal", action="store_true",
                        help="thermal frames (8-bit AGC or 16-bit counts): stretch, retry inverted and with CLAHE")
    parser.add_argument("--invert", action="store_true", help="invert the detection image (hot features -> dark)")
    parser.add_argument("--clahe", action="store_true", help="local contrast equalisation before detection")
    parser.add_argument("--percentiles", type=float, nargs=2, default=(1.0, 99.0), metavar=("LOW", "HIGH"),
                        help="detection stretch: these percentiles map to black and white (default 1 99)")
    parser.add_argument("--whole-boards", action="store_true",
                        help="only whole chessboards (OpenCV's finders), no partial views from X-junctions")
    parser.add_argument("--blobs", choices=["auto", "dark", "light"], default="auto",
                        help="circle grids: dark or light (hot) circles (default: try both)")
    parser.add_argument("--jobs", type=int, default=0, help="detection threads (default: one per CPU)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def add_model_arguments(parser) -> None:
    """Camera-model and solver options shared by ``intrinsics`` and ``stereo``."""
    parser.add_argument("--model", choices=MODEL_CHOICES, default="plumb_bob",
                        help="distortion model (default plumb_bob: k1 k2 p1 p2 k3; rational: k1..k6; fisheye: "
                             "equidistant k1..k4)")
    for k in range(1, 7):
        parser.add_argument(f"--fix-k{k}", action="append_const", const=f"k{k}", dest="fix",
                            help=f"hold k{k} at 0" + (" (Kalibr radtan has no k3)" if k == 3 else ""))
    parser.add_argument("--zero-tangent", action="append_const", const="tangent", dest="fix",
                        help="hold p1 = p2 = 0")
    parser.add_argument("--fix-aspect", action="append_const", const="aspect", dest="fix", help="hold fx = fy")
    parser.add_argument("--fix-principal-point", action="append_const", const="principal_point", dest="fix",
                        help="hold cx, cy at the image centre")
    parser.add_argument("--outlier-factor", type=float, default=3.0,
                        help="a view is an outlier above this multiple of the median view error (and the noise "
                             "floor; default 3)")
    parser.add_argument("--bootstrap", type=int, default=100, metavar="N",
                        help="bootstrap resamples of the views for the sigmas (default 100; 0: analytic only)")
    parser.add_argument("--seed", type=int, default=0, help="random seed of the bootstrap (default 0)")
    parser.add_argument("--force", action="store_true",
                        help="write the calibration even when it fails the plausibility checks")


def run(args) -> int:
    import json
    import sys
    from pathlib import Path

    from ..errors import InputError
    from ..image.board_views import calibrate_images, expand_image_paths
    from ..image.boards import parse_board

    board = parse_board(args.board)
    if args.max_views is not None and args.max_views < 4:
        raise InputError(f"--max-views {args.max_views} is too small", key="--max-views", fix="give at least 4")
    aids = detection_aids(args)
    options = intrinsics_options(args)
    nominal, modality = nominal_camera(args)
    paths = expand_image_paths(args.images)
    name = args.name or Path(args.out).stem
    run_ = calibrate_images(paths, board, aids=aids, options=options, name=name, modality=modality, nominal=nominal,
                            nominal_hfov_deg=args.nominal_fov_deg, jobs=args.jobs,
                            progress=None if args.quiet else progress_bar("detecting"))
    result, plaus = run_.result, run_.plausibility
    if args.json:
        print(json.dumps(result_json(run_, board)))
    else:
        for line in summary_lines(run_):
            print(line)
    refuse_implausible(result)   # a principal point outside the image: never written, not even with --force
    if not plaus.passed and not args.force:
        raise InputError(f"calibration of {len(result.used)} views is implausible: {plaus.summary()}",
                         path=args.out, fix="nothing was written; check the board spec and the views (per-view "
                                            "table above), or pass --force to write it anyway")
    header = output_header(run_, board, "intrinsics", args.command_line)
    write_outputs(args, run_, board, header)
    if not args.json:
        written = [args.out] + [p for p in (args.opencv, args.coverage) if p]
        print("wrote " + ", ".join(written))
    if not plaus.passed:
        print(f"warning: written with --force although implausible: {plaus.summary()}", file=sys.stderr)
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    return 0


# --- shared with the stereo command ---------------------------------------------------------------------------------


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


def detection_aids(args):
    from ..errors import InputError
    from ..image.board_views import DetectionAids

    lo, hi = args.percentiles
    if not 0 <= lo < hi <= 100:
        raise InputError(f"--percentiles {lo:g} {hi:g} must satisfy 0 <= LOW < HIGH <= 100", key="--percentiles",
                         fix="e.g. --percentiles 1 99")
    return DetectionAids(thermal=args.thermal, invert=args.invert, clahe=args.clahe, percentiles=(lo, hi),
                         blob_color={"auto": None, "dark": 0, "light": 255}[args.blobs],
                         partial=not args.whole_boards)


def intrinsics_options(args):
    from ..errors import InputError
    from ..image.intrinsics import IntrinsicsOptions

    if args.bootstrap < 0:
        raise InputError(f"--bootstrap {args.bootstrap} is negative", key="--bootstrap", fix="give 0 or more")
    if not args.outlier_factor > 1.0:
        raise InputError(f"--outlier-factor {args.outlier_factor:g} must be above 1 (a multiple of the median view "
                         f"error)", key="--outlier-factor", fix="e.g. --outlier-factor 3 (the default)")
    return IntrinsicsOptions(model=args.model, fix=tuple(args.fix or ()), max_views=getattr(args, "max_views", None),
                             selection=getattr(args, "selection", "greedy"), outlier_factor=args.outlier_factor,
                             bootstrap=args.bootstrap, seed=args.seed, jobs=args.jobs).normalised()


def nominal_camera(args):
    """(nominal CameraModel or None, modality) from --robot/--camera and --thermal."""
    from ..errors import InputError

    modality = "thermal" if args.thermal else "visible"
    robot_path, camera = getattr(args, "robot", None), getattr(args, "camera", None)
    if bool(robot_path) != bool(camera):
        raise InputError("--robot and --camera go together", key="--robot" if camera else "--camera",
                         fix="give the robot file and the name of the camera this calibrates")
    if not robot_path:
        return None, modality
    from ..model.robot import load_robot

    robot = load_robot(robot_path)
    if camera not in robot.cameras:
        raise InputError(f"no camera {camera!r} in the robot file", path=robot_path, key="--camera",
                         fix=f"use one of {', '.join(robot.cameras)}")
    spec = robot.cameras[camera]
    if spec.modality == "thermal":
        modality = "thermal"
    return spec.intrinsics, modality


def progress_bar(label: str):
    """A progress callback drawing a bar on stderr when it is a terminal (a line every quarter otherwise)."""
    import sys

    tty = sys.stderr.isatty()
    state = {"last": -1}

    def progress(done: int, total: int, name: str) -> None:
        if tty:
            width = 30
            filled = int(round(width * done / max(total, 1)))
            sys.stderr.write(f"\r{label} [{'#' * filled}{'.' * (width - filled)}] {done}/{total} {name[:30]:<30}")
            if done == total:
                sys.stderr.write("\n")
            sys.stderr.flush()
        elif total >= 20:
            quarter = 4 * done // total
            if quarter != state["last"]:
                state["last"] = quarter
                print(f"{label}: {done}/{total} images", file=sys.stderr, flush=True)

    return progress


def output_header(run_, board, command_name: str, command: str) -> list[str]:
    """Header lines of the output files: what, RMS, views, sigma note, every plausibility check, provenance
    (``command``: the command line, ``args.command_line``)."""
    from .. import __version__
    from ..provenance import utc_timestamp

    result, plaus = run_.result, run_.plausibility
    now = utc_timestamp()
    lines = [f"lasercal {command_name} of camera '{result.camera.name}' ({result.camera.distortion_model}) from "
             f"{len(run_.finds)} images of {board}",
             f"RMS reprojection error {result.rms_px:.4f} px over {len(result.used)} views, "
             f"{len(result.rejected)} rejected",
             "plausibility: " + ("passed" if plaus.passed else "FAILED (written with --force)")]
    lines += [f"  {line}" for line in plaus.lines()]
    if result.sigma_check is not None and result.sigma_check.note:
        lines.append(f"sigmas: {result.sigma_check.note}")
    lines += [f"generated {now} by lasercal {__version__}", f"command: {command}"]
    return lines


def write_outputs(args, run_, board, header) -> None:
    from ..export.opencv import intrinsics_yaml
    from ..model.intrinsics import write_camera_info
    from ..model.yamlio import write_bytes_atomic

    result = run_.result
    write_camera_info(args.out, result.camera, header_lines=header)
    if args.opencv:
        fields = [("nr_of_frames", len(result.used)), ("board_width", board.cols), ("board_height", board.rows),
                  ("square_size", board.pitch_m), ("avg_reprojection_error", float(result.rms_px)),
                  ("per_view_reprojection_errors", list(result.per_view_rms_px.values())),
                  ("plausible", bool(run_.plausibility.passed))]
        write_bytes_atomic(args.opencv, intrinsics_yaml(result.camera, header_lines=header, fields=fields).encode())
    if args.coverage:
        from ..image.coverage import coverage_png

        coverage_png(result, args.coverage, title=f"{result.camera.name}: RMS {result.rms_px:.3f} px, "
                                                  f"{len(result.used)} views; "
                                                  + ("plausible" if run_.plausibility.passed else "IMPLAUSIBLE"))


def summary_lines(run_) -> list[str]:
    """mrcal-style summary: RMS, intrinsics with sigmas, distortion, sigma check, plausibility, per-view table."""
    result = run_.result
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
    fixed = set(result.options.fix)
    dist = "  ".join(f"{k} {v:.5g}" + (" (fixed)" if _is_fixed(k, fixed) else f" ± {s[k]:.2g}")
                     for k, v in zip(result.param_names[4:], c.dist))
    lines.append(f"  {c.distortion_model}: {dist}")
    sc = result.sigma_check
    if sc is not None:
        if sc.std_bootstrap:
            lines.append("  sigmas: analytic fx {:.3f} cx {:.3f}, bootstrap over views ({} resamples) fx {:.3f} "
                         "cx {:.3f}".format(sc.std_analytic["fx"], sc.std_analytic["cx"], sc.n_bootstrap,
                                            sc.std_bootstrap["fx"], sc.std_bootstrap["cx"])
                         + (f"; split halves differ by {max(sc.split_half_z.values()):.1f} sigma at most"
                            if sc.split_half_z else ""))
        if sc.note:
            lines.append(f"  note: {sc.note}")
    plaus = run_.plausibility
    lines.append("plausibility: " + ("passed" if plaus.passed else "FAILED"))
    lines += [f"  {line}" for line in plaus.lines()]
    lines.append("views:")
    lines += ["  " + row for row in view_table(run_)]
    if result.selection is not None:
        sel = result.selection
        lines.append(f"  frame selection ({sel.method} D-optimal): {sel.n_selected} of {sel.n_candidates} views in "
                     f"{sel.seconds:.2f} s, log det of the information {sel.logdet_ratio:+.2f} relative to all views")
    threads = f"{run_.jobs} thread{'s' if run_.jobs != 1 else ''}"
    lines.append(f"  detection {run_.detect_seconds:.2f} s ({threads}), calibration {result.seconds:.2f} s")
    return lines


def view_table(run_) -> list[str]:
    """One row per image: name, points, detector+refinement, RMS, status."""
    result = run_.result
    rejected = {r.name: r for r in result.rejected}
    names = [str(f.path) for f in run_.finds]
    width = max(12, min(28, max(len(_stem(n)) for n in names)))
    rows = [f"{'image':<{width}} {'points':>6}  {'RMS px':>7}  {'status':<10} method / reason"]
    for f in run_.finds:
        n = str(f.path)
        pts = 0 if f.detection is None else len(f.detection.image_points)
        if n in result.per_view_rms_px:
            rows.append(f"{_stem(n):<{width}} {pts:>6}  {result.per_view_rms_px[n]:>7.3f}  {'used':<10} "
                        f"{f.view.method}")
        elif n in rejected:
            r = rejected[n]
            status = "outlier" if r.reason == "outlier" else "rejected"
            detail = f"{r.reason}" + (f" ({r.detail})" if r.detail else "")
            rows.append(f"{_stem(n):<{width}} {pts:>6}  {'-':>7}  {status:<10} {detail}")
        else:
            rows.append(f"{_stem(n):<{width}} {pts:>6}  {'-':>7}  {'skipped':<10} {f.reason}")
    return rows


def result_json(run_, board) -> dict:
    result = run_.result
    c = result.camera
    sc = result.sigma_check
    rejected = {r.name: r for r in result.rejected}
    out = {
        "camera_info": c.to_camera_info(),
        "board": str(board),
        "rms_px": result.rms_px,
        "worst_view": {"name": result.worst_view[0], "rms_px": result.worst_view[1]},
        "n_views": len(result.used),
        "n_points": result.n_points,
        "std": result.std,
        "std_analytic": sc.std_analytic if sc else None,
        "std_bootstrap": sc.std_bootstrap if sc else None,
        "std_bootstrap_all": sc.std_bootstrap_all if sc else None,
        "sigma_reported_from": sc.reported_from if sc else None,
        "split_half_z": sc.split_half_z if sc else None,
        "sigma_note": sc.note if sc else "",
        "fixed": list(result.options.fix),
        "per_view_rms_px": result.per_view_rms_px,
        "views": [{"name": str(f.path), "points": 0 if f.detection is None else len(f.detection.image_points),
                   "method": f.view.method,
                   "status": "used" if str(f.path) in result.per_view_rms_px else
                   ("rejected" if str(f.path) in rejected else "not found"),
                   "reason": (rejected[str(f.path)].reason if str(f.path) in rejected else f.reason)}
                  for f in run_.finds],
        "rejected": [{"name": r.name, "reason": r.reason, "detail": r.detail} for r in result.rejected],
        "plausible": run_.plausibility.passed,
        "plausibility": [{"name": ch.name, "measured": ch.measured, "limit": ch.limit, "passed": ch.passed,
                          "cause": "" if ch.passed else ch.cause} for ch in run_.plausibility.checks],
        "outlier_floor_px": result.outlier_floor_px,
        "selection": None,
        "seconds": {"detection": run_.detect_seconds, "calibration": result.seconds},
        "warnings": list(result.warnings),
    }
    if result.selection is not None:
        s = result.selection
        out["selection"] = {"method": s.method, "n_candidates": s.n_candidates, "n_selected": s.n_selected,
                            "selected": list(s.selected), "seconds": s.seconds, "logdet_ratio": s.logdet_ratio}
    return out


def _is_fixed(name: str, fixed: set) -> bool:
    return name in fixed or (name in ("p1", "p2") and "tangent" in fixed)


def _stem(name: str) -> str:
    from pathlib import Path

    return Path(name).stem
