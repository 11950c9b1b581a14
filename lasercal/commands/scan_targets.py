"""Find targets in a laser scan and write their centres with standard deviations.

Writes a CSV with header id,x,y,z,sx,sy,sz: centres in the scan file's own frame (E57 poses applied, coordinates as
stored, float64: UTM coordinates keep their millimetres), metres; sx, sy, sz are standard deviations from each
target's fit. Spheres are fitted with the radius fixed at --diameter / 2; checkerboard (two-by-two quadrant)
targets and disks (--kind circle) from their intensity pattern on a fitted plane.

--kind may be given several times to find several kinds in one pass, e.g. fiducial spheres plus heated disks:
  lasercal scan-targets scan.e57 --kind sphere --kind circle --diameter 0.145 --disk-diameter 0.1 --out t.csv
Checkerboards whose side differs from --size by up to 1.6x are found too; their measured side is printed.
Sigmas follow the scanner's noise model (--range-sigma and the data-sheet defaults of a FARO Focus3D), scaled up by
each fit's residuals. On sparse or noisy clouds (multi-beam LiDAR) kinds the cloud cannot show are reported, with
the sampling or noise they would need; --explain lists every candidate that failed a test, and why.
--json prints one JSON object {"file", "targets": [{id, kind, xyz_m, sigma_m, n_points, rms_m, normal, part,
size_m, incidence_deg}], "notes": [...], "rejected": [{kind, part, xyz_m, test, detail}]}.
A progress bar goes to stderr on a terminal (or every 10 s on a long run elsewhere); none with --json.
"""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    parser = subparsers.add_parser("scan-targets", help="find sphere / checkerboard / disk targets in a laser scan",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scan", metavar="SCAN", help="scan file: .e57 .ply .pcd .las .laz .xyz .txt .csv")
    parser.add_argument("--kind", action="append", choices=["sphere", "checkerboard", "circle"],
                        help="target kind (repeat for several; default sphere)")
    parser.add_argument("--diameter", type=float, default=0.145, metavar="M",
                        help="sphere diameter in metres (default 0.145); also the disk diameter unless "
                             "--disk-diameter is given")
    parser.add_argument("--disk-diameter", type=float, default=None, metavar="M",
                        help="disk diameter in metres for --kind circle (default: --diameter)")
    parser.add_argument("--size", type=float, default=0.2, metavar="M",
                        help="checkerboard side in metres (whole two-by-two target, default 0.2)")
    parser.add_argument("--range-sigma", type=float, default=0.002, metavar="M",
                        help="scanner range noise at normal incidence, metres (default 0.002); the floor of sigmas")
    parser.add_argument("--out", required=True, metavar="CSV", help="output CSV (written atomically)")
    parser.add_argument("--json", action="store_true", help="print the targets as one JSON object")
    parser.add_argument("--explain", action="store_true",
                        help="list every candidate that failed a test, with the test and its numbers")
    parser.add_argument("--units", choices=["auto", "m", "mm"], default="auto",
                        help="units of the file's coordinates (default auto)")
    parser.set_defaults(func=run)


def targets_csv(targets) -> str:
    """CSV text ``id,x,y,z,sx,sy,sz`` ('%.6f' coordinates, '%.3e' sigmas)."""
    lines = ["id,x,y,z,sx,sy,sz"]
    for t in targets:
        x, y, z = t.center
        sx, sy, sz = t.sigma_m
        lines.append(f"{t.id},{x:.6f},{y:.6f},{z:.6f},{sx:.3e},{sy:.3e},{sz:.3e}")
    return "\n".join(lines) + "\n"


def _size_arg(value, option):
    from ..errors import InputError

    if not (value > 0 and 0.005 <= value <= 2.0):
        raise InputError(f"{option} {value} is not a target size in metres",
                         fix=f"give {option} in metres (145 mm is 0.145)")
    return value


def run(args) -> int:
    import json
    import sys

    import numpy as np

    from ..errors import InputError
    from ..model.yamlio import write_bytes_atomic
    from ..scan.read import read_scan
    from ..scan.targets import DetectOptions, DetectReport, angular_step_rad, detect_targets, expected_sphere_points

    kinds = list(dict.fromkeys(args.kind or ["sphere"]))
    diameter = _size_arg(args.diameter, "--diameter")
    disk = _size_arg(args.disk_diameter if args.disk_diameter is not None else args.diameter,
                     "--disk-diameter" if args.disk_diameter is not None else "--diameter")
    size = _size_arg(args.size, "--size")
    specs = []
    for kind in kinds:
        if kind == "sphere":
            specs.append({"kind": "sphere", "diameter_m": diameter})
        elif kind == "circle":
            specs.append({"kind": "circle", "diameter_m": disk})
        else:
            specs.append({"kind": "checkerboard", "size_m": size})

    from .progress import Progress

    bar = Progress(f"reading {args.scan}", enabled=not args.json)
    scan = read_scan(args.scan, bar, units=args.units)
    bar.close()
    bar = Progress("finding targets", enabled=not args.json)
    report = DetectReport()
    targets = detect_targets(scan, specs, progress=bar, options=DetectOptions(range_sigma_m=args.range_sigma),
                             report=report)
    bar.close()
    if not targets:
        hints = list(report.notes)
        if "sphere" in kinds:
            steps = [s for s in (angular_step_rad(p) for p in scan.parts) if s]
            if steps:
                n10 = expected_sphere_points(min(steps), diameter, 10.0)
                hints.append(f"a {diameter * 1000:.0f} mm sphere at 10 m gets about {n10:.0f} points at this "
                             f"scan's step of {np.degrees(min(steps)):.3f} deg (need >= 12; scan finer or closer)")
            hints.append(f"check --diameter {diameter} (metres)")
        if "checkerboard" in kinds:
            hints.append(f"check --size {size} (whole two-by-two target, metres) and that the scan has intensity")
        if "circle" in kinds:
            hints.append(f"check the disk diameter {disk} m and that the scan has intensity")
        tried = _rejection_summary(report.rejections)
        raise InputError(f"no {' / '.join(kinds)} target found in {scan.n_points} points{tried}", path=str(args.scan),
                         fix="; ".join(hints) or "check the target kind and size")
    write_bytes_atomic(args.out, targets_csv(targets).encode("utf-8"))
    if args.json:
        print(json.dumps({"file": str(args.scan), "targets": [{
            "id": t.id, "kind": t.kind, "xyz_m": [float(v) for v in t.center],
            "sigma_m": [float(v) for v in t.sigma_m], "n_points": t.n_points, "rms_m": t.rms_m,
            "normal": [float(v) for v in t.normal], "part": t.part,
            "size_m": _num(t.size_m), "incidence_deg": _num(t.incidence_deg)} for t in targets],
            "notes": report.notes,
            "rejected": [{"kind": r.kind, "part": r.part, "xyz_m": [float(v) for v in r.center], "test": r.test,
                          "detail": r.detail} for r in report.rejections] if args.explain else []}))
        return 0
    n_pts = np.array([t.n_points for t in targets])
    rms = np.array([t.rms_m for t in targets])
    counts = ", ".join(f"{sum(t.kind == k for t in targets)} {k}" for k in kinds)
    print(f"{args.scan}: {len(targets)} target(s) found ({counts}) in {scan.n_points} points -> {args.out}")
    print(f"points per target: median {np.median(n_pts):.0f}, min {n_pts.min()}; "
          f"RMS residual: median {np.median(rms) * 1000:.2f} mm, worst {rms.max() * 1000:.2f} mm")
    for t in targets:
        sx, sy, sz = t.sigma_m * 1000
        extra = ""
        if t.kind != "sphere":
            extra = (f"  size {t.size_m * 1000:.0f} mm" if np.isfinite(t.size_m) else "  size not seen")
            if np.isfinite(t.incidence_deg):
                extra += f"  incidence {t.incidence_deg:.0f} deg" + (" (> 45: measured, less precise)"
                                                                     if t.incidence_deg > 45 else "")
        print(f"  {t.id} {t.kind:<12} part {t.part}  {t.n_points:6d} pts  rms {t.rms_m * 1000:5.2f} mm  "
              f"sigma [{sx:.2f}, {sy:.2f}, {sz:.2f}] mm{extra}", file=sys.stdout)
    for note in report.notes:
        print(f"note: {note}")
    if args.explain:
        for r in report.rejections:
            print(f"rejected: {r.line()}")
    return 0


def _num(v):
    return float(v) if v == v else None  # NaN -> null


def _rejection_summary(rejections, most: int = 3) -> str:
    """`` (candidates rejected: N; by test: ...; e.g. ...)`` for the error line, or empty."""
    if not rejections:
        return ""
    by_test: dict[str, int] = {}
    for r in rejections:
        by_test[r.test] = by_test.get(r.test, 0) + 1
    order = sorted(by_test.items(), key=lambda kv: -kv[1])
    tests = ", ".join(f"{k} {v}" for k, v in order)
    examples = "; ".join(r.line() for r in rejections[:most])
    return f" ({len(rejections)} candidate(s) rejected, by test: {tests}; e.g. {examples}; --explain lists all)"
