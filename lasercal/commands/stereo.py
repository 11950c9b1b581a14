"""Calibrate a stereo pair from image pairs of a planar board: both cameras' intrinsics and their relative pose.

  lasercal stereo --left LEFT... --right RIGHT... --board chessboard:4x6:0.03 --out DIR
      [--model plumb_bob|rational] [--fix-k3] [--zero-tangent] ... [--baseline-m 0.12] [--joint] [--json]

LEFT and RIGHT are image files or folders, paired in order (sorted names: left01 with right01, ...): each pair taken
at the same time. Boards, detection and model options are those of 'lasercal intrinsics' (see its --help); --thermal
applies to both cameras, --left-thermal / --right-thermal to one (a thermal-visible rig).

Each camera is calibrated alone first (with the checks, outliers and sigmas of 'lasercal intrinsics'); then the pose
of the right camera relative to the left from the pairs where both views carry the board's own labels (whole boards,
or partial ones fixed by a centre marker), with the board's symmetries resolved (OpenCV may number a board from any
corner, and a board of odd x odd squares looks the same turned by 180 deg), the intrinsics held (as ROS's stereo
calibrator does); with --joint, intrinsics and pose are then refined together (on the BoofCV Bumblebee2 pairs this
moved the left cy by 2.5 px, 3 of its sigmas, away from BoofCV's reference, so it is not the default). The
baseline's standard deviation comes from a bootstrap over the pairs.

Writes DIR/left.yaml and DIR/right.yaml (ROS camera_info with the rectification and projection matrices of
cv2.stereoRectify, as ROS stereo drivers expect) and DIR/stereo.yaml (OpenCV FileStorage: M1 D1 M2 D2 R T E F R1 R2
P1 P2 Q as OpenCV's stereo_calib sample writes them, T in metres, plus T_right_left and baseline_m). T_right_left
maps points in the left camera's optical frame into the right camera's (p_right = R p_left + T).

Plausibility: each camera as in 'lasercal intrinsics', the stereo RMS, and with --baseline-m the baseline within
10 % of the nominal. A failure is exit status 2 with the numbers and nothing written, unless --force.
"""

from __future__ import annotations

import argparse

from .intrinsics import add_detection_arguments, add_model_arguments


def register(subparsers) -> None:
    parser = subparsers.add_parser("stereo", help="calibrate a stereo pair (intrinsics and relative pose)",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--left", nargs="+", required=True, metavar="LEFT", help="left camera images (or folders)")
    parser.add_argument("--right", nargs="+", required=True, metavar="RIGHT", help="right camera images (or folders)")
    parser.add_argument("--board", required=True, help="board spec, e.g. chessboard:9x6:0.05")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output folder (left.yaml, right.yaml, stereo.yaml)")
    parser.add_argument("--names", nargs=2, default=("left", "right"), metavar=("LEFT", "RIGHT"),
                        help="camera names in the outputs (default: left right)")
    parser.add_argument("--left-thermal", action="store_true", help="the left camera is thermal")
    parser.add_argument("--right-thermal", action="store_true", help="the right camera is thermal")
    parser.add_argument("--baseline-m", type=float, metavar="M", help="nominal baseline, metres (plausibility)")
    parser.add_argument("--joint", action="store_true",
                        help="refine both cameras' intrinsics with the pose (default: each camera's own intrinsics "
                             "are kept and only the relative pose is solved, as ROS's stereo calibrator does)")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")
    add_detection_arguments(parser)
    add_model_arguments(parser)
    parser.set_defaults(func=run)


def run(args) -> int:
    import json
    import sys
    from dataclasses import replace
    from pathlib import Path

    from ..errors import InputError
    from ..image.board_views import calibrate_stereo_images, expand_image_paths
    from ..image.boards import parse_board
    from .intrinsics import detection_aids, intrinsics_options, progress_bar

    board = parse_board(args.board)
    aids = detection_aids(args)
    aids = (replace(aids, thermal=aids.thermal or args.left_thermal),
            replace(aids, thermal=aids.thermal or args.right_thermal))
    modalities = tuple("thermal" if a.thermal else "visible" for a in aids)
    if args.baseline_m is not None and not args.baseline_m > 0:
        raise InputError(f"--baseline-m {args.baseline_m:g} must be positive", key="--baseline-m",
                         fix="give the rig's nominal baseline in metres, e.g. 0.12")
    left, right = expand_image_paths(args.left), expand_image_paths(args.right)
    run_ = calibrate_stereo_images(left, right, board, aids=aids, options=intrinsics_options(args),
                                   names=tuple(args.names), modalities=modalities, joint=args.joint,
                                   nominal_baseline_m=args.baseline_m, jobs=args.jobs,
                                   progress=None if args.quiet else progress_bar("detecting"))
    if args.json:
        print(json.dumps(result_json(run_)))
    else:
        for line in summary_lines(run_):
            print(line)
    if not run_.passed and not args.force:
        failed = [c.line() for p in (run_.plausibility_left, run_.plausibility_right, run_.plausibility_pair)
                  for c in p.failed]
        raise InputError("stereo calibration is implausible: " + "; ".join(failed), path=args.out,
                         fix="nothing was written; check the board spec, the pairing and the views, or pass --force")
    out = Path(args.out)
    write_outputs(out, run_, board, args.command_line)
    if not args.json:
        print(f"wrote {out / 'left.yaml'}, {out / 'right.yaml'}, {out / 'stereo.yaml'}")
    if not run_.passed:
        print("warning: written with --force although implausible", file=sys.stderr)
    return 0


def summary_lines(run_) -> list[str]:
    r = run_.result
    s = r.sigma
    lines = [f"stereo RMS reprojection error {r.rms_px:.3f} px over {len(r.pairs)} pairs, {len(r.rejected)} pairs "
             f"rejected; baseline {1000 * r.baseline_m:.2f}"
             + (f" ± {1000 * s['baseline_m']:.2f}" if "baseline_m" in s else "") + " mm"]
    t = r.T_right_left[:3, 3]
    lines.append(f"  T_right_left: t = [{1000 * t[0]:.2f}, {1000 * t[1]:.2f}, {1000 * t[2]:.2f}] mm"
                 + (f" (± {1000 * s['x_m']:.2f}, {1000 * s['y_m']:.2f}, {1000 * s['z_m']:.2f})" if s else "")
                 + f", rotation {_rotation_deg(r.T_right_left):.3f} deg"
                 + (f" (bootstrap over pairs, {r.n_bootstrap} resamples)" if s else ""))
    if r.relabelled:
        lines.append(f"  {len(r.relabelled)} right views relabelled to match the left (board symmetry)")
    for rej in r.rejected:
        lines.append(f"  pair {_stem(rej.name)} rejected: {rej.reason}" + (f" ({rej.detail})" if rej.detail else ""))
    for side, res, p in (("left", r.left, run_.plausibility_left), ("right", r.right, run_.plausibility_right)):
        c, sd = res.camera, res.std
        lines.append(f"{side} ({c.name}): fx {c.fx:.3f} ± {sd['fx']:.3f}  fy {c.fy:.3f} ± {sd['fy']:.3f}  "
                     f"cx {c.cx:.3f} ± {sd['cx']:.3f}  cy {c.cy:.3f} ± {sd['cy']:.3f} px; alone RMS "
                     f"{res.rms_px:.3f} px over {len(res.used)} views; plausibility "
                     + ("passed" if p.passed else "FAILED"))
        lines += [f"  {line}" for line in p.lines() if not line.endswith(" ok")]
    lines.append("pair plausibility: " + ("passed" if run_.plausibility_pair.passed else "FAILED"))
    lines += [f"  {line}" for line in run_.plausibility_pair.lines()]
    lines.append(f"  detection {run_.detect_seconds:.2f} s ({run_.jobs} thread{'s' if run_.jobs != 1 else ''})")
    return lines


def result_json(run_) -> dict:
    r = run_.result
    return {"baseline_m": r.baseline_m, "T_right_left": r.T_right_left.tolist(), "sigma": r.sigma,
            "rms_px": r.rms_px, "pairs": [list(p) for p in r.pairs],
            "rejected": [{"name": x.name, "reason": x.reason, "detail": x.detail} for x in r.rejected],
            "relabelled": list(r.relabelled),
            "left": {"camera_info": r.left.camera.to_camera_info(), "std": r.left.std, "rms_px": r.left.rms_px},
            "right": {"camera_info": r.right.camera.to_camera_info(), "std": r.right.std, "rms_px": r.right.rms_px},
            "plausible": run_.passed,
            "plausibility": [{"name": c.name, "measured": c.measured, "limit": c.limit, "passed": c.passed}
                             for p in (run_.plausibility_left, run_.plausibility_right, run_.plausibility_pair)
                             for c in p.checks]}


def write_outputs(out, run_, board, command: str) -> None:
    import numpy as np

    from .. import __version__
    from ..export.opencv import _matrix, _real, _string
    from ..model.yamlio import write_bytes_atomic, write_yaml_atomic
    from ..provenance import utc_timestamp

    r = run_.result
    now = utc_timestamp()
    header = [f"lasercal stereo calibration from {len(r.pairs)} pairs of {board}: baseline "
              f"{1000 * r.baseline_m:.3f} mm, stereo RMS {r.rms_px:.4f} px",
              "plausibility: " + ("passed" if run_.passed else "FAILED (written with --force)")]
    header += [f"  {line}" for p in (run_.plausibility_left, run_.plausibility_right, run_.plausibility_pair)
               for line in p.lines()]
    header += [f"generated {now} by lasercal {__version__}", f"command: {command}"]
    rect = r.rectification
    for side, res, Rr, P in (("left", r.left, rect["R1"], rect["P1"]), ("right", r.right, rect["R2"], rect["P2"])):
        info = res.camera.to_camera_info()
        info["rectification_matrix"]["data"] = [float(v) for v in np.asarray(Rr).ravel()]
        info["projection_matrix"]["data"] = [float(v) for v in np.asarray(P).ravel()]
        write_yaml_atomic(out / f"{side}.yaml", info, header_lines=header)
    lines = ["%YAML:1.0", "---"] + [f"# {h}" for h in header]
    lines += [f"calibration_time: {_string(now)}", f"image_width: {r.left.camera.width}",
              f"image_height: {r.left.camera.height}"]
    for name, M in (("M1", r.left.camera.K), ("D1", np.asarray(r.left.camera.dist).reshape(1, -1)),
                    ("M2", r.right.camera.K), ("D2", np.asarray(r.right.camera.dist).reshape(1, -1)),
                    ("R", r.T_right_left[:3, :3]), ("T", r.T_right_left[:3, 3].reshape(3, 1)), ("E", r.E),
                    ("F", r.F), ("R1", rect["R1"]), ("R2", rect["R2"]), ("P1", rect["P1"]), ("P2", rect["P2"]),
                    ("Q", rect["Q"]), ("T_right_left", r.T_right_left)):
        lines += _matrix(name, M)
    lines += [f"baseline_m: {_real(r.baseline_m)}", f"rms_px: {_real(r.rms_px)}"]
    for k, v in r.sigma.items():
        lines.append(f"sigma_{k}: {_real(v)}")
    write_bytes_atomic(out / "stereo.yaml", ("\n".join(lines) + "\n").encode())


def _rotation_deg(T) -> float:
    import numpy as np
    from scipy.spatial.transform import Rotation

    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(T[:3, :3]).as_rotvec())))


def _stem(name: str) -> str:
    from pathlib import Path

    return Path(name).stem
