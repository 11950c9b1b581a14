"""Register the scan to the robot's body frame through the fiducials on the hull.

TARGETS is the target list written by 'lasercal scan-targets': a header line id,x,y,z,sx,sy,sz, then one target a
line (scan frame, metres; sx, sy, sz are standard deviations; coordinates may be UTM-scale). A CloudCompare
"point list picking" export (x,y,z / index,x,y,z / label,x,y,z) or a CSV id,x,y,z of picked points is read too,
every coordinate with the standard deviation --pick-sigma-m. Which targets are the robot's fiducials is found from
their distance pattern, without an initial guess; a symmetric fiducial layout is refused with the fiducial to move.
The fit weights every target by its covariance and the fiducials' body coordinates by --sigma-body-m.

Prints a summary ("matched 5 of 6 fiducials, RMS 0.8 mm, worst F3 1.4 mm") and, with --out, writes YAML:
schema_version, generated {time, lasercal_version, command}, robot, body_frame, targets, T_body_scan {xyz_m,
quat_xyzw} (maps scan points into the body frame), sigma {x_m, y_m, z_m, roll_rad, pitch_rad, yaw_rad}
(FORMATS.md deviation: its translation is where the scan origin lies, kilometres away for a georeferenced scan),
sigma_at_fiducials (the same with the translation at the fiducials' centroid), cov (6x6, same order as sigma),
centroid_body_m and cov_at_fiducials (6x6 at that centroid: use it to propagate at UTM scale), rms_m, worst,
residuals_m {fiducial: m}, matches {fiducial: target id}, unmatched_fiducials, warnings.
--json prints that document as one JSON object instead of the summary.
"""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    parser = subparsers.add_parser("register", help="register the scan to the body frame through the fiducials",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("targets", metavar="TARGETS", help="scan targets: CSV id,x,y,z,sx,sy,sz (scan frame, m), or "
                        "a CloudCompare point list / CSV id,x,y,z of picked points")
    parser.add_argument("--robot", required=True, metavar="ROBOT.yaml", help="robot description with the fiducials")
    parser.add_argument("--out", metavar="FILE.yaml", help="write the registration here (atomically)")
    parser.add_argument("--json", action="store_true", help="print the registration as one JSON object")
    parser.add_argument("--tol-m", type=float, default=None,
                        help="matching tolerance on distances and positions, m (default 0.010, "
                             "lasercal.scan.register.DEFAULT_TOL_M: about 6 sigma of a distance for 0.7 mm sphere "
                             "centres and 1 mm CAD coordinates)")
    parser.add_argument("--sigma-body-m", type=float, default=0.001,
                        help="standard deviation of the fiducials' body coordinates, m (default 0.001)")
    parser.add_argument("--pick-sigma-m", type=float, default=None,
                        help="picked points only: standard deviation of each coordinate, m (default 0.003, "
                             "lasercal.pipeline.scan_side.PICK_SIGMA_M, as for a session's picked targets)")
    parser.set_defaults(func=run)


def registration_document(reg, robot, targets_path, target_ids, command: str, time: str) -> dict:
    """The YAML / JSON document of a :class:`lasercal.scan.register.Registration` (fixed key order)."""
    from .. import __version__
    from ..geometry.pose import deviation_dict, pose_dict

    return {
        "schema_version": 1,
        "generated": {"time": time, "lasercal_version": __version__, "command": command},
        "robot": robot.name,
        "body_frame": robot.body_frame,
        "targets": str(targets_path),
        "T_body_scan": pose_dict(reg.T_body_scan),
        "sigma": deviation_dict(reg.sigma),
        "sigma_at_fiducials": deviation_dict(reg.sigma_at_fiducials),
        "cov": [[float(v) for v in row] for row in reg.cov],
        "centroid_body_m": [float(v) for v in reg.centroid_body],
        "cov_at_fiducials": [[float(v) for v in row] for row in reg.cov_at_fiducials],
        "rms_m": float(reg.rms_m),
        "worst": {"fiducial": reg.worst[0], "residual_m": float(reg.worst[1])},
        "chi2_per_dof": float(reg.chi2_per_dof),
        "tol_m": float(reg.tol_m),
        "residuals_m": {fid: float(r) for fid, r in reg.residuals_m.items()},
        "matches": {fid: target_ids[i] for fid, i in reg.matches.items()},
        "unmatched_fiducials": list(reg.unmatched_fiducials),
        "warnings": list(reg.warnings),
    }


def _summary(reg, robot, targets_path, target_ids) -> list[str]:
    n_fid = len(robot.fiducials)
    lines = [f"{targets_path}: matched {len(reg.matches)} of {n_fid} fiducials of '{robot.name}' among "
             f"{len(target_ids)} scan targets, RMS {reg.rms_m * 1e3:.1f} mm, worst {reg.worst[0]} "
             f"{reg.worst[1] * 1e3:.1f} mm",
             f"  {'fiducial':<10} {'target':<12} {'residual_mm':>11} {'sigmas':>7}"]
    for k, (fid, i) in enumerate(reg.matches.items()):
        lines.append(f"  {fid:<10} {target_ids[i]:<12} {reg.residuals_m[fid] * 1e3:>11.2f} "
                     f"{reg.fit.normalised_residuals[k]:>7.2f}")
    if reg.unmatched_fiducials:
        lines.append(f"  not found in the scan: {', '.join(reg.unmatched_fiducials)}")
    from ..geometry.pose import xyz_quat_from_T

    xyz, q = xyz_quat_from_T(reg.T_body_scan)
    lines.append("T_body_scan: xyz_m [" + ", ".join(f"{v:.4f}" for v in xyz) + "], quat_xyzw ["
                 + ", ".join(f"{v:.8f}" for v in q) + "]")
    s = reg.sigma_at_fiducials
    lines.append(f"sigma at the fiducials: x {s[0] * 1e3:.2f}, y {s[1] * 1e3:.2f}, z {s[2] * 1e3:.2f} mm; "
                 f"roll {s[3] * 1e3:.2f}, pitch {s[4] * 1e3:.2f}, yaw {s[5] * 1e3:.2f} mrad "
                 f"(chi2/dof {reg.chi2_per_dof:.2f})")
    return lines


def run(args) -> int:
    import json
    import sys
    from pathlib import Path

    from ..errors import InputError
    from ..model import load_robot, write_yaml_atomic
    from ..provenance import utc_timestamp
    from ..scan.register import DEFAULT_TOL_M, register_scan
    from ..scan.target_list import read_target_list

    if args.tol_m is None:
        args.tol_m = DEFAULT_TOL_M
    if not args.tol_m > 0:
        raise InputError(f"--tol-m {args.tol_m} must be positive", fix="give the tolerance in metres, e.g. 0.010")
    if not args.sigma_body_m > 0:
        raise InputError(f"--sigma-body-m {args.sigma_body_m} must be positive",
                         fix="give the standard deviation of the fiducials' CAD coordinates in metres, e.g. 0.001")
    if args.pick_sigma_m is None:
        from ..pipeline.scan_side import PICK_SIGMA_M

        args.pick_sigma_m = PICK_SIGMA_M
    if not args.pick_sigma_m > 0:
        raise InputError(f"--pick-sigma-m {args.pick_sigma_m} must be positive",
                         fix="give the standard deviation of a picked point in metres, e.g. 0.003")
    robot = load_robot(args.robot)
    targets_path = Path(args.targets)
    targets = read_target_list(targets_path, args.pick_sigma_m)
    target_ids = targets.ids
    # register_scan fits about the targets' own mean, so UTM-scale float64 coordinates lose nothing.
    reg = register_scan(targets.xyz_scan_m, targets.cov_scan, robot.fiducials, tol_m=args.tol_m,
                        sigma_body_m=args.sigma_body_m)

    command = args.command_line
    now = utc_timestamp()
    doc = registration_document(reg, robot, targets_path, target_ids, command, now)
    if args.out:
        from .. import __version__

        header = [f"lasercal registration of {targets_path} to robot '{robot.name}' ({robot.body_frame})",
                  f"generated {now} by lasercal {__version__}", f"command: {command}"]
        write_yaml_atomic(args.out, doc, header_lines=header)
    if args.json:
        print(json.dumps(doc))
    else:
        print("\n".join(_summary(reg, robot, targets_path, target_ids)))
        if args.out:
            print(f"wrote {args.out}")
    for w in reg.warnings:
        print(f"warning: {w}", file=sys.stderr)
    return 0
