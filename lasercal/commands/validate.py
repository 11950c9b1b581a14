"""lasercal validate: check a calibration session (robot file, scan, images) without calibrating.

Exit 0 when every capture can be used, 1 when some images will be skipped, 2 on bad input. Picked image points
(a capture's ``picks:``) are checked too: an unknown id, a point outside the image, a duplicate id or fewer points
than a pose needs is one ``error:`` line each, naming the file and line, and exit 2.
"""

from __future__ import annotations

import argparse
import json


def register(sub) -> None:
    p = sub.add_parser("validate", help="check a session's files before calibrating", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session", help="session folder or its session.yaml")
    p.add_argument("--no-scan", action="store_true", help="do not read the scan file")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from dataclasses import asdict

    from ..model import load_session
    from ..pipeline.validate import validate_session

    report = validate_session(load_session(args.session), read_scan_points=not args.no_scan)
    if args.json:
        print(json.dumps(asdict(report), indent=2))
    else:
        print("\n".join(report.lines()))
    if report.pick_issues:
        import sys

        for issue in report.pick_issues:
            print(f"error: {issue}", file=sys.stderr)
        return 2
    return 1 if report.skipped else 0
