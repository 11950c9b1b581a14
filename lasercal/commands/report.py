"""lasercal report: write the calibration report of a `lasercal calibrate` output folder.

Reads OUT_DIR/calibration.yaml and, when present, OUT_DIR/calibration_details.json; writes OUT_DIR/report.html
(one self-contained file: images embedded, no external resources) and OUT_DIR/report.png (a one-page summary:
pose table, residuals per capture, top view of the scene). Without the details file its sections are shown as
"not available"; a details file that does not read (another schema_version, edited by hand) is an error naming the
key. `lasercal calibrate` writes the same report by default.
"""

from __future__ import annotations

import argparse


def register(sub) -> None:
    p = sub.add_parser("report", help="write OUT_DIR/report.html and report.png from a calibration",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out_dir", metavar="OUT_DIR", help="the --out folder of lasercal calibrate")
    p.add_argument("--open", action="store_true", help="open report.html in the default web browser")
    p.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from ..report import REPORT_PNG, write_report

    html_path = write_report(args.out_dir)
    print(f"report: {html_path}")
    print(f"summary: {Path(html_path).with_name(REPORT_PNG)}")
    if args.open:
        import webbrowser

        if not webbrowser.open(Path(html_path).resolve().as_uri()):
            print(f"could not start a web browser; open {html_path} yourself")
    return 0
