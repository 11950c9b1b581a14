"""Register the scan to the robot's body frame through the fiducials on the hull.

TARGETS.csv is the target list written by 'lasercal scan-targets': a header line id,x,y,z,sx,sy,sz, then one
target a line (scan frame, metres; sx, sy, sz are standard deviations; coordinates may be UTM-scale). Which
targets are the robot's fiducials is found from their distance pattern, without an initial guess; a symmetric
fiducial layout is refused with the fiducial to move. The fit weights every target by its covariance and the
fiducials' body coordinates by --sigma-body-m.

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

REQUIRED_COLUMNS = ("id", "x", "y", "z", "sx", "sy", "sz")
_CSV_FIX = "write a header line id,x,y,z,sx,sy,sz and one target a line (metres), as 'lasercal scan-targets' does"


def register(subparsers) -> None:
    parser = subparsers.add_parser("register", help="register the scan to the body frame through the fiducials",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("targets", metavar="TARGETS.csv", help="scan targets: CSV id,x,y,z,sx,sy,sz (scan frame, m)")
    parser.add_argument("--robot", required=True, metavar="ROBOT.yaml", help="robot description with the fiducials")
    parser.add_argument("--out", metavar="FILE.yaml", help="write the registration here (atomically)")
    parser.add_argument("--json", action="store_true", help="print the registration as one JSON object")
    parser.add_argument("--tol-m", type=float, default=None,
                        help="matching tolerance on distances and positions, m (default 0.010, "
                             "lasercal.scan.register.DEFAULT_TOL_M: about 6 sigma of a distance for 0.7 mm sphere "
                             "centres and 1 mm CAD coordinates)")
    parser.add_argument("--sigma-body-m", type=float, default=0.001,
                        help="standard deviation of the fiducials' body coordinates, m (default 0.001)")
    parser.set_defaults(func=run)


def read_targets_csv(path):
    """Read a scan-targets CSV.

    Returns ``(ids, xyz_scan, sigma_scan)``: list of str, (N, 3) float64 metres, (N, 3) float64 standard deviations.
    Raises :class:`InputError` naming the file, the line and the fix for a missing column, a value that is not a
    positive / finite number, a duplicate id or fewer than 3 targets.
    """
    from pathlib import Path

    import numpy as np

    from ..errors import InputError

    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except FileNotFoundError:
        raise InputError("file not found", path=str(path),
                         fix="give the CSV written by 'lasercal scan-targets'") from None
    except IsADirectoryError:
        raise InputError("is a folder, expected a CSV file", path=str(path), fix="give the file inside it") from None
    except UnicodeDecodeError:
        raise InputError("not a UTF-8 text file", path=str(path), fix=_CSV_FIX) from None
    columns = None
    ids, xyz, sigma, line_of = [], [], [], {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        tokens = [t.strip().strip('"') for t in stripped.split(",")]
        if columns is None:
            names = [t.lower() for t in tokens]
            missing = [c for c in REQUIRED_COLUMNS if c not in names]
            if missing:
                raise InputError(f"line {lineno}: header {stripped[:80]!r} lacks column(s) {', '.join(missing)}",
                                 path=str(path), fix=_CSV_FIX)
            columns = {c: names.index(c) for c in REQUIRED_COLUMNS}
            width = len(names)
            continue
        if len(tokens) != width:
            raise InputError(f"line {lineno}: {len(tokens)} value(s) but the header has {width} columns",
                             path=str(path), fix=_CSV_FIX)
        values = {}
        for c in REQUIRED_COLUMNS[1:]:
            tok = tokens[columns[c]]
            try:
                v = float(tok)
            except ValueError:
                raise InputError(f"line {lineno}: column '{c}' is {tok!r}, not a number", path=str(path),
                                 fix=_CSV_FIX) from None
            if not np.isfinite(v):
                raise InputError(f"line {lineno}: column '{c}' is {tok!r}, not a finite number", path=str(path),
                                 fix=_CSV_FIX)
            if c.startswith("s") and v <= 0:
                raise InputError(f"line {lineno}: standard deviation '{c}' is {v}, must be positive", path=str(path),
                                 fix="give each target's standard deviations in metres (e.g. 0.0007)")
            values[c] = v
        tid = tokens[columns["id"]]
        if not tid:
            raise InputError(f"line {lineno}: empty id", path=str(path), fix="give every target an id")
        if tid in line_of:
            raise InputError(f"line {lineno}: id {tid!r} already used on line {line_of[tid]}", path=str(path),
                             fix="give every target its own id")
        line_of[tid] = lineno
        ids.append(tid)
        xyz.append([values["x"], values["y"], values["z"]])
        sigma.append([values["sx"], values["sy"], values["sz"]])
    if columns is None:
        raise InputError("no header line id,x,y,z,sx,sy,sz (the file is empty)", path=str(path), fix=_CSV_FIX)
    if len(ids) < 3:
        raise InputError(f"has {len(ids)} target(s); at least 3 (the fiducials) are needed", path=str(path),
                         fix="check that 'lasercal scan-targets' found the fiducial spheres (--kind, --diameter) "
                             "and that they are visible from the scanner")
    return ids, np.array(xyz, dtype=np.float64), np.array(sigma, dtype=np.float64)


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
    import datetime as dt
    import json
    import shlex
    import sys
    from pathlib import Path

    import numpy as np

    from ..errors import InputError
    from ..model import load_robot, write_yaml_atomic
    from ..scan.register import DEFAULT_TOL_M, register_scan

    if args.tol_m is None:
        args.tol_m = DEFAULT_TOL_M
    if not args.tol_m > 0:
        raise InputError(f"--tol-m {args.tol_m} must be positive", fix="give the tolerance in metres, e.g. 0.010")
    if not args.sigma_body_m > 0:
        raise InputError(f"--sigma-body-m {args.sigma_body_m} must be positive",
                         fix="give the standard deviation of the fiducials' CAD coordinates in metres, e.g. 0.001")
    robot = load_robot(args.robot)
    targets_path = Path(args.targets)
    target_ids, xyz_scan, sigma_scan = read_targets_csv(targets_path)
    cov_scan = np.zeros((len(xyz_scan), 3, 3))
    cov_scan[:, [0, 1, 2], [0, 1, 2]] = sigma_scan ** 2
    # register_scan fits about the targets' own mean, so UTM-scale float64 coordinates lose nothing.
    reg = register_scan(xyz_scan, cov_scan, robot.fiducials, tol_m=args.tol_m, sigma_body_m=args.sigma_body_m)

    command = shlex.join(["lasercal", *sys.argv[1:]]) if sys.argv[1:2] == ["register"] else \
        shlex.join(["lasercal", "register", str(args.targets), "--robot", str(args.robot)])
    now = dt.datetime.now(dt.timezone.utc).replace(tzinfo=None).isoformat(timespec="seconds") + "Z"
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
