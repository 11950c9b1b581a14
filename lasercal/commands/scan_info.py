"""Summarise a laser scan file: valid points, scans, organised grids, point fields and scan poses.

With --json, print one JSON object:
{"points": N, "scans": [{"name": ..., "points": N, "grid": [rows, cols] or null, "fields": [...],
"T_file_scan": {"xyz_m": [...], "quat_xyzw": [...]}}]}
where points count valid points only and T_file_scan maps the scan's own frame into the file frame.
Reading a big file shows a progress bar on stderr (on a terminal, or every 10 s elsewhere); none with --json.
"""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    parser = subparsers.add_parser("scan-info", help="summarise a laser scan file (points, scans, grids, poses)",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scan", metavar="SCAN", help="scan file: .e57 .ply .pcd .las .laz .xyz .txt .csv")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    parser.add_argument("--units", choices=["auto", "m", "mm"], default="auto",
                        help="units of the file's coordinates (default auto: metres, refusing evident millimetres)")
    parser.set_defaults(func=run)


def scan_summary(scan) -> dict:
    """The ``scan-info --json`` object of a :class:`lasercal.scan.read.Scan`."""
    from ..geometry.pose import pose_dict

    return {
        "points": scan.n_points,
        "scans": [{
            "name": part.name,
            "points": part.n_points,
            "grid": [int(part.grid[0]), int(part.grid[1])] if part.grid is not None else None,
            "fields": list(part.fields),
            "T_file_scan": pose_dict(part.T_file_scan),
        } for part in scan.parts],
    }


def run(args) -> int:
    import json

    from ..scan.read import read_scan
    from .progress import Progress

    bar = Progress(f"reading {args.scan}", enabled=not args.json)
    scan = read_scan(args.scan, bar, units=args.units)
    bar.close()
    summary = scan_summary(scan)
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"{scan.path}: {summary['points']} valid points in {len(summary['scans'])} scan(s)")
    header = f"{'#':>3}  {'name':<24} {'points':>12}  {'grid':>13}  {'xyz_m':<36} quat_xyzw"
    print(header)
    for i, s in enumerate(summary["scans"]):
        grid = f"{s['grid'][0]} x {s['grid'][1]}" if s["grid"] else "-"
        xyz = "[" + ", ".join(f"{v:.4f}" for v in s["T_file_scan"]["xyz_m"]) + "]"
        quat = "[" + ", ".join(f"{v:.6f}" for v in s["T_file_scan"]["quat_xyzw"]) + "]"
        print(f"{i:>3}  {s['name'][:24]:<24} {s['points']:>12}  {grid:>13}  {xyz:<36} {quat}")
        print(f"     fields: {', '.join(s['fields'])}")
    return 0
