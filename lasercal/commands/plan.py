"""lasercal plan: the pan-tilt positions to capture and the accuracy they will give, before any image is taken.

From the robot file and the session's scan (or its picked targets; images are not needed, and captures may be
empty): which targets each camera sees at every candidate pan-tilt position (frustum, size, incidence, lines of
sight through the scan), then the A-optimal (or D-optimal) choice of N positions (a convex relaxation solved with
cvxpy, rounded and improved by exchanges, then checked) and the predicted sigma of every camera, from the joint
solver's own bound on the planned data with the detection noise the detectors report and the registration's
uncertainty, as calibrate reports it. Pan-tilt cameras at pan = tilt = 0.

--json prints {"captures": [{"pan_tilt": {PTU: {pan_rad, tilt_rad}}}], "predicted_sigma": {CAMERA: {x_m..yaw_rad}}}
(and the details); --out writes the same to a file, which `lasercal simulate --positions FILE` renders;
--figure draws the scene from above with the chosen positions' frustums and sigma against the number of captures.
--evaluate keeps the session's own captures and only predicts their sigma.
"""

from __future__ import annotations

import argparse
import sys
import time


def range_rad(text: str) -> tuple[float, float]:
    """'A..B' (radians) -> (A, B)."""
    try:
        a, b = (float(v) for v in text.split(".."))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a range A..B in radians, e.g. -0.5..0.5") from None
    if not a < b:
        raise argparse.ArgumentTypeError(f"{text!r}: the first value must be below the second")
    return a, b


def register(sub) -> None:
    p = sub.add_parser("plan", help="plan the pan-tilt positions to capture and predict the accuracy",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session", help="session folder or its session.yaml (captures may be empty)")
    p.add_argument("--json", action="store_true", help="print the plan as JSON")
    p.add_argument("--captures", type=int, default=None, metavar="N", help="positions to plan (default 8)")
    p.add_argument("--evaluate", action="store_true", help="predict the sigma of the session's own captures")
    p.add_argument("--criterion", choices=["A", "D"], default="A",
                   help="A: least sum of squared per-axis sigmas (default, seconds); D: largest determinant of the "
                        "cameras' information (minutes)")
    p.add_argument("--pan-range", type=range_rad, default=None, metavar="A..B",
                   help="candidate pan angles, radians as the unit reports them (default the whole circle); "
                        "write --pan-range=-0.6..0.6 (with =) when it starts below zero")
    p.add_argument("--tilt-range", type=range_rad, default=None, metavar="A..B",
                   help="candidate tilt angles, radians (default -0.5..0.5)")
    p.add_argument("--step-rad", type=float, default=0.05, help="candidate grid step, radians (default 0.05)")
    p.add_argument("--calibration", default=None, metavar="CAL",
                   help="plan from a previous calibration.yaml's poses instead of the drawings' nominal")
    p.add_argument("--pose-sigma-rad", type=float, default=None,
                   help="how well the poses are known (default 0.035 from the nominal, 0.002 from a calibration)")
    p.add_argument("--netd-k", type=float, default=None, help="thermal camera noise, kelvin (default 0.05)")
    p.add_argument("--contrast-k", type=float, default=None,
                   help="heating contrast of the targets against the background, kelvin (default 10)")
    p.add_argument("--visible-noise", type=float, default=None, help="visible pixel noise, grey levels (default 2)")
    p.add_argument("--fixed-every", type=int, default=1, metavar="N",
                   help="fixed cameras are imaged in every N-th capture (default 1: every capture)")
    p.add_argument("--no-occlusion", action="store_true", help="do not test lines of sight against the scan")
    p.add_argument("--out", default=None, metavar="FILE", help="also write the plan JSON to FILE (atomically)")
    p.add_argument("--figure", default=None, metavar="PNG",
                   help="draw the plan: the scene from above with the frustums, sigma against captures")
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from ..errors import InputError
    from ..model import load_calibration, load_session
    from ..model.plan import plan_json_bytes, write_plan
    from ..model.yamlio import write_bytes_atomic
    from ..pipeline.plan import PlanJob, plan_document, plan_session

    if args.captures is not None and args.captures < 1:
        raise InputError(f"--captures {args.captures}", fix="plan at least one capture")
    if not 0.005 <= args.step_rad <= 0.5:
        raise InputError(f"--step-rad {args.step_rad} is outside 0.005..0.5", fix="give a step in radians")
    if args.fixed_every < 1:
        raise InputError(f"--fixed-every {args.fixed_every}", fix="give 1 or more")
    for name in ("netd_k", "contrast_k", "visible_noise", "pose_sigma_rad"):
        v = getattr(args, name)
        if v is not None and not v > 0 and not (name == "pose_sigma_rad" and v == 0):
            raise InputError(f"--{name.replace('_', '-')} {v}", fix="give a positive value")
    for path in (args.out, args.figure):
        if path and Path(path).exists():
            raise InputError("exists", path=path, fix="choose a new file name (results are never overwritten)")
    t0 = time.perf_counter()

    def progress(msg):
        if not args.quiet:
            print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    session = load_session(args.session, require_captures=False)
    calibration = load_calibration(args.calibration) if args.calibration else None
    job = PlanJob(n_captures=args.captures, evaluate=args.evaluate, criterion=args.criterion,
                  pan_range=args.pan_range, tilt_range=args.tilt_range, step_rad=args.step_rad,
                  calibration=calibration, pose_sigma_rad=args.pose_sigma_rad, netd_k=args.netd_k,
                  contrast_k=args.contrast_k, noise_grey=args.visible_noise, fixed_every=args.fixed_every,
                  occlusion=not args.no_occlusion, curve=bool(args.figure))
    result = plan_session(session, job, progress)
    command = args.command_line
    doc = plan_document(result, command)
    if args.out:
        write_plan(args.out, doc)
    if args.figure:
        from ..report.plan_figure import plan_png

        write_bytes_atomic(args.figure, plan_png(result))
    if args.json:
        print(plan_json_bytes(doc).decode(), end="")
    else:
        for line in summary_lines(result):
            print(line)
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    return 0


def summary_lines(run) -> list[str]:
    """The captures and the predicted sigma table (mm and mrad)."""
    lines = [f"{'capture':<8} " + "  ".join(f"{p} pan/tilt rad" for p in run.rig.pan_tilts) + "   targets seen"]
    for c in run.captures:
        ang = "  ".join(f"{c.pan_tilt[p][0]:+.3f} {c.pan_tilt[p][1]:+.3f}" if p in c.pan_tilt else "   -      -"
                        for p in run.rig.pan_tilts)
        seen = ", ".join(f"{cam} {k}" for cam, k in run.prediction.n_seen.get(c.id, {}).items())
        lines.append(f"{c.id:<8} {ang:<16}   {seen}")
    head = f"{'camera':<9} {'sx':>6} {'sy':>6} {'sz':>6} {'sro':>6} {'spi':>6} {'sya':>6}   without registration"
    lines += ["", "predicted sigma" + (" (pan-tilt cameras at pan = tilt = 0)" if run.rig.pan_tilts else ""),
              head, "-" * len(head)]
    for cam, cp in run.prediction.cameras.items():
        if not cp.determined:
            lines.append(f"{cam:<9} not determined by these captures")
            continue
        lines.append(f"{cam:<9} " + " ".join(f"{v * 1e3:6.2f}" for v in cp.sigma) + "   "
                     + " ".join(f"{v * 1e3:.2f}" for v in cp.sigma_pixels))
    lines.append("x y z in mm, roll pitch yaw in mrad (one standard deviation, body axes)")
    return lines
