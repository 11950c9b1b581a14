"""lasercal simulate: render a complete synthetic calibration session and its ground truth.

Writes OUT/session.yaml, OUT/scan.e57 (and scan.ply), OUT/images/<camera>/cNNN.png, OUT/streams/<camera>.csv and
OUT/truth.yaml. The session is a deterministic function of the robot file, the seed and the options.
"""

from __future__ import annotations

import argparse
import sys
import time


def register(sub) -> None:
    p = sub.add_parser("simulate", help="render a synthetic calibration session with ground truth",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robot", required=True, help="robot description YAML (e.g. robots/roaz2.yaml)")
    p.add_argument("--out", required=True, help="new session folder (must not exist or be empty)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--plan", default="calibration", choices=["calibration", "fixed", "excursion", "powerup"],
                   help="capture plan: calibration sweep, fixed position (Test 1), excursions (Test 2), power-up")
    p.add_argument("--captures", type=int, default=12, help="number of captures (default 12)")
    p.add_argument("--positions", metavar="FILE", default=None,
                   help="capture these pan-tilt positions, in order (a plan from 'lasercal plan SESSION --json "
                        "--out plan.json', or a CSV with header pan_rad,tilt_rad); overrides --plan and --captures")
    p.add_argument("--scan-step-deg", type=float, default=0.036,
                   help="scanner angular step in degrees (default 0.036, FARO 1/5 resolution)")
    p.add_argument("--scan-window", choices=["auto", "full"], default="auto",
                   help="auto: a sector around robot and targets; full: 360 x 150 deg (large)")
    p.add_argument("--scans", type=int, default=1, choices=[1, 2], help="scan stations in the E57 (default 1)")
    p.add_argument("--range-sigma-m", type=float, default=0.002, help="scanner range noise (default 0.002)")
    p.add_argument("--local-frame", action="store_true",
                   help="write the E57 in a local site frame instead of UTM-like georeferenced coordinates")
    p.add_argument("--targets", type=int, default=21, help="scene targets besides the fiducials (default 21)")
    p.add_argument("--mounting-error", nargs=2, type=float, metavar=("DEG", "M"), default=(2.0, 0.03),
                   help="std of the true mounting around the drawing nominals (default 2 deg, 0.03 m)")
    p.add_argument("--zero-offset-rad", nargs=2, type=float, metavar=("PAN", "TILT"), default=(0.0, 0.0),
                   help="pan-tilt zero offsets, true = reported + offset (a power-up shift)")
    p.add_argument("--jitter-rad", type=float, default=0.0003, help="pan-tilt per-move repeatability (std)")
    p.add_argument("--encoder-noise-rad", type=float, default=0.0002, help="encoder noise (units with encoders)")
    p.add_argument("--netd-k", type=float, default=0.05, help="thermal noise, kelvin (default 0.05)")
    p.add_argument("--fixed-every", type=int, default=1, metavar="N",
                   help="image body-mounted cameras in every N-th capture only (default 1: every capture)")
    p.add_argument("--cartesian-only", action="store_true",
                   help="E57 without the spherical fields (half the size)")
    p.add_argument("--e57-step-m", type=float, default=None, metavar="M",
                   help="store E57 coordinates as scaled integers of this step (e.g. 0.0001), as scanners do")
    p.add_argument("--no-ply", action="store_true", help="do not write scan.ply beside scan.e57")
    p.add_argument("--scene", choices=["calibration", "natural"], default="calibration",
                   help="calibration: targets (default); natural: no targets, a yard with walls, crates, posts, "
                        "a warm machine and people (for colorize and verify)")
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.set_defaults(func=run)


def _positions(path, robot) -> tuple:
    """(pan, tilt) per capture from a plan file; the simulator moves every pan-tilt to the same angles."""
    from ..errors import InputError
    from ..model.plan import read_plan_positions

    out = []
    for k, angles in enumerate(read_plan_positions(path)):
        unknown = [n for n in angles if n not in robot.pan_tilts]
        if unknown:
            raise InputError(f"capture {k + 1} names pan-tilt '{unknown[0]}', which robot '{robot.name}' does not "
                             f"have", path=str(path), fix=f"use one of: {', '.join(robot.pan_tilts) or 'none'}")
        out.append(next(iter(angles.values())))
    return tuple(out)


def run(args) -> int:
    from ..errors import InputError
    from ..model import load_robot
    from ..sim.pantilt import PanTiltOptions
    from ..sim.layout import SiteOptions
    from ..sim.session import SimOptions, simulate_session

    if args.captures < 1:
        raise InputError(f"--captures {args.captures}", fix="give at least 1 capture")
    if not 0.005 <= args.scan_step_deg <= 1.0:
        raise InputError(f"--scan-step-deg {args.scan_step_deg} is outside 0.005..1 deg",
                         fix="FARO resolutions are 0.009 (1/1) to 0.072 deg (1/8)")
    robot = load_robot(args.robot)
    positions = _positions(args.positions, robot) if args.positions else ()
    options = SimOptions(
        seed=args.seed, plan="positions" if positions else args.plan,
        n_captures=len(positions) or args.captures, positions=positions, scan_step_deg=args.scan_step_deg,
        scan_window=args.scan_window, range_sigma_m=args.range_sigma_m, n_scans=args.scans,
        georeferenced=not args.local_frame, mounting_error=tuple(args.mounting_error),
        pan_tilt=PanTiltOptions(jitter_rad=args.jitter_rad, encoder_noise_rad=args.encoder_noise_rad,
                                zero_offset_rad=tuple(args.zero_offset_rad)),
        site=SiteOptions(n_targets=args.targets), thermal_netd_k=args.netd_k, write_ply=not args.no_ply,
        fixed_camera_every=args.fixed_every, e57_spherical=not args.cartesian_only,
        e57_coordinate_step_m=args.e57_step_m, scene=args.scene)
    t0 = time.perf_counter()

    def progress(msg):
        if not args.quiet:
            print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    truth = simulate_session(robot, args.out, options, progress)
    n_pts = sum(s["valid_points"] for s in truth["scans"])
    print(f"wrote {args.out}: {len(truth['captures'])} captures, {n_pts:,} scan points, "
          f"{sum(1 for t in truth['targets'] if not t['fiducial'])} targets + "
          f"{sum(1 for t in truth['targets'] if t['fiducial'])} fiducials "
          f"in {time.perf_counter() - t0:.1f} s (ground truth: {args.out}/truth.yaml)")
    return 0
