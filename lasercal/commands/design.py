"""lasercal design: the calibration site for a robot, from its robot file alone, before going to the dock.

Per camera: the target size that keeps --min-px pixels across at the far distance (the pinhole rule
pixels = f size / distance) and, for a thermal camera, the heating contrast a target needs against its NETD
(detectable, and enough that the image locates it as well as the scan does). Then a suggested target layout in the
body frame (heated spheres filling every camera's view at the near and far distances, across the pan-tilt's
working range), checked with the planner: the A-optimal captures for it, the sigma they will give, and the solver's
degeneracy warnings turned into advice. Finally the fiducial layout against the registration's symmetric-layout
guard (whole, and with each fiducial hidden from the scanner), with the move that breaks a symmetry.

--json prints the whole design as one JSON object.
"""

from __future__ import annotations

import argparse
import sys
import time

from .plan import range_rad


def _range_m(text: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in text.split(".."))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a range NEAR..FAR in metres, e.g. 5..10") from None
    if not 0 < a < b:
        raise argparse.ArgumentTypeError(f"{text!r}: give 0 < NEAR < FAR")
    return a, b


def register(sub) -> None:
    p = sub.add_parser("design", help="target sizes, heating, layout and fiducial check for a robot",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robot", required=True, help="robot description YAML")
    p.add_argument("--distance", type=_range_m, default=(5.0, 10.0), metavar="NEAR..FAR",
                   help="distance of the targets from the cameras, metres (default 5..10)")
    p.add_argument("--min-px", type=float, default=None, help="pixels across at the far distance (default 10)")
    p.add_argument("--netd-k", type=float, default=None, help="thermal camera noise, kelvin (default 0.05)")
    p.add_argument("--captures", type=int, default=8, help="captures of the check plan (default 8)")
    p.add_argument("--pan-range", type=range_rad, default=None, metavar="A..B",
                   help="pan-tilt working range, radians (default -0.45..0.45; write --pan-range=-0.5..0.5)")
    p.add_argument("--tilt-range", type=range_rad, default=None, metavar="A..B",
                   help="tilt working range, radians (default -0.2..0.1)")
    p.add_argument("--no-check-plan", action="store_true", help="skip the planner on the suggested layout")
    p.add_argument("--json", action="store_true", help="print the design as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.set_defaults(func=run)


def run(args) -> int:
    import json

    from ..errors import InputError
    from ..model import load_robot
    from ..model.yamlio import to_plain
    from ..pipeline.design import DEFAULT_PAN_RANGE, DEFAULT_TILT_RANGE, DesignJob, design_document, design_site

    if args.min_px is not None and not args.min_px > 0:
        raise InputError(f"--min-px {args.min_px}", fix="give a positive number of pixels")
    if args.netd_k is not None and not args.netd_k > 0:
        raise InputError(f"--netd-k {args.netd_k}", fix="give the camera's NETD in kelvin, e.g. 0.05")
    if args.captures < 1:
        raise InputError(f"--captures {args.captures}", fix="give 1 or more")
    t0 = time.perf_counter()

    def progress(msg):
        if not args.quiet:
            print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    robot = load_robot(args.robot)
    job = DesignJob(distance_m=args.distance, min_px=args.min_px, netd_k=args.netd_k, n_captures=args.captures,
                    pan_range=args.pan_range or DEFAULT_PAN_RANGE, tilt_range=args.tilt_range or DEFAULT_TILT_RANGE,
                    predict=not args.no_check_plan)
    result = design_site(robot, job, progress)
    doc = design_document(result, args.command_line)
    if args.json:
        print(json.dumps(to_plain(doc), indent=2, allow_nan=False))
        return 0
    for line in summary_lines(doc):
        print(line)
    return 0


def summary_lines(doc: dict) -> list[str]:
    near, far = doc["distance_m"]
    lines = [f"targets at {near:g}..{far:g} m: " + ", ".join(f"{k} {v * 100:.1f} cm across"
                                                         for k, v in doc["target_size_m"].items())]
    for name, c in doc["cameras"].items():
        line = (f"  {name:<9} {c['resolution'][0]}x{c['resolution'][1]}, {c['fov_deg'][0]:.1f} x {c['fov_deg'][1]:.1f}"
                f" deg: needs {c['min_target_size_m'] * 100:.1f} cm; the chosen size is "
                f"{c['pixels_across']['near']:.0f}..{c['pixels_across']['far']:.0f} px across")
        if "heating" in c:
            h = c["heating"]
            line += (f"; heat {h['recommended_contrast_k']:.1f} K above the background (detectable from "
                     f"{h['detectable_contrast_k']:.1f} K at NETD {h['netd_k'] * 1e3:.0f} mK)")
        lines.append(line)
    lay = doc["layout"]
    lines.append(f"layout: {len(lay['targets'])} {lay['kind']}s (body frame, m):")
    for t in lay["targets"]:
        lines.append(f"  {t['id']}  " + " ".join(f"{v:7.2f}" for v in t["xyz_m"]))
    for a in lay["advice"]:
        lines.append(f"advice: {a}")
    if "check_plan" in doc:
        lines.append(f"check plan ({len(doc['check_plan']['captures'])} captures) predicted sigma, mm and mrad:")
        for cam, s in doc["check_plan"]["predicted_sigma"].items():
            lines.append(f"  {cam:<9} " + ("not determined by these captures" if s is None else
                                           " ".join(f"{v * 1e3:6.2f}" for v in s.values())))
    f = doc["fiducials"]
    lines.append(f"fiducials: {f['status']} ({f['layouts_checked']} layouts checked); registration sigma at the "
                 f"fiducials " + " ".join(f"{v * 1e3:.2f}" for v in f["registration_sigma_at_fiducials"].values()))
    for p in f["problems"]:
        lines.append(f"  {'all visible' if p['hidden'] is None else p['hidden'] + ' hidden'}: {p['message']}")
    return lines
