"""lasercal calibrate: calibrate every camera of a session in the robot's body frame.

Reads SESSION/session.yaml (robot, scan, captures), finds the targets in the scan and registers it to the body frame
through the hull fiducials, detects and matches the targets in every image, and solves all cameras, the pan-tilt
chain and the per-capture poses jointly. Writes OUT/calibration.yaml (FORMATS.md), OUT/calibration_details.json,
OUT/calibration.log and OUT/report.html; every run is also kept as a version in OUT/history/ (nothing is ever
overwritten).
"""

from __future__ import annotations

import argparse
import sys
import time


def register(sub) -> None:
    p = sub.add_parser("calibrate", help="calibrate all cameras of a session (writes OUT/calibration.yaml)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session", help="session folder or its session.yaml")
    p.add_argument("--out", required=True, help="output folder (created; earlier results are kept in history/)")
    p.add_argument("--robot", metavar="R.yaml", help="robot description to use instead of the one session.yaml names "
                   "(a session copied away from its robot file)")
    p.add_argument("--no-report", action="store_true", help="do not write report.html")
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.set_defaults(func=run)


def summary_lines(run) -> list[str]:
    """The table a person reads after a calibration (a pan-tilt camera at pan = tilt = 0)."""
    import numpy as np

    from ..geometry.pose import xyz_rpy_from_T
    cal = run.calibration
    head = (f"{'camera':<9} {'mount':<5} {'x m':>8} {'y m':>8} {'z m':>8} {'roll°':>8} {'pitch°':>8} {'yaw°':>8} "
            f"{'sx':>5} {'sy':>5} {'sz':>5} {'sro':>5} {'spi':>5} {'sya':>5} {'rms px':>7} {'captures':>8}")
    lines = [head, "-" * len(head)]
    for name, cam in cal.cameras.items():
        if cam.T_body_cam is not None:
            T = cam.T_body_cam
            sig = np.array([cam.sigma[k] for k in ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad")])
        else:
            T, sig = run.pose_sigma(name, 0.0, 0.0)
        xyz, rpy = xyz_rpy_from_T(T)
        n = sum(1 for c in cal.captures.values() if name in c)
        lines.append(f"{name:<9} {cam.mount:<5} {xyz[0]:8.4f} {xyz[1]:8.4f} {xyz[2]:8.4f} "
                     + " ".join(f"{np.degrees(a):8.3f}" for a in rpy) + " "
                     + " ".join(f"{v * 1e3:5.2f}" for v in sig) + f" {cam.rms_px:7.3f} {n:8d}")
    lines.append("sigmas (one standard deviation, body axes): x y z in mm, roll pitch yaw in mrad; "
                 "pan-tilt cameras at pan = tilt = 0")
    return lines


def run(args) -> int:
    from dataclasses import replace
    from pathlib import Path

    from .. import __version__
    from ..model import load_session
    from ..model.calibration import calibration_yaml_bytes
    from ..model.details import DETAILS_NAME, Provenance, details_bytes
    from ..model.history import add_version, input_hashes
    from ..pipeline.calibrate import calibrate

    from ..progress import Reporter

    t0 = time.perf_counter()
    progress = Reporter(enabled=not args.quiet)   # timestamped messages, a bar per long step (stderr)
    session = load_session(args.session, args.robot)
    result = calibrate(session, progress)
    command = args.command_line
    inputs = {"session.yaml": session.path, "robot": session.robot.path, "scan": session.scan_file}
    for name, cam in session.robot.cameras.items():
        inputs[f"intrinsics:{name}"] = cam.intrinsics_path
    for cap in session.captures:
        for cam, p in cap.images.items():
            inputs[f"image:{cap.id}/{cam}"] = p
    hashes = input_hashes(inputs)
    cal_bytes, generated = calibration_yaml_bytes(result.calibration, command)
    details = replace(result.details, provenance=Provenance(command, generated["time"], __version__, hashes))
    files = {"calibration.yaml": cal_bytes,
             DETAILS_NAME: details_bytes(details),
             "calibration.log": ("\n".join(result.log + [f"warning: {w}" for w in result.warnings]) + "\n").encode()}
    out = Path(args.out)
    meta = {"command": command, "inputs": hashes,
            "summary": {c: {"rms_px": r.rms_px} for c, r in result.calibration.cameras.items()}}
    version = add_version(out, "calibrate", files, meta,
                          current={k: k for k in files})
    if not args.no_report:
        write_report_or_say_why(out)
    print("\n".join(summary_lines(result)))
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    diagnostics = result.details.diagnostics
    print(f"wrote {out / 'calibration.yaml'} (version {version.number}); {len(diagnostics.skipped)} images skipped, "
          f"{len(diagnostics.outliers)} outliers, {len(result.warnings)} warnings, "
          f"{time.perf_counter() - t0:.1f} s")
    return 0


def write_report_or_say_why(out) -> None:
    """Write OUT/report.html; when the report cannot be imported (matplotlib missing), say so on stderr with the
    fix instead of failing the calibration that is already written."""
    try:
        from ..report.html import write_report
    except ImportError as exc:
        print(f"warning: report.html not written: the report needs a module that is not installed ({exc}); "
              f"install lasercal's dependencies (pip install -e .), then run 'lasercal report {out}'",
              file=sys.stderr)
        return
    write_report(out)
