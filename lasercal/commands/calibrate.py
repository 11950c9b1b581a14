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
    p.add_argument("--no-report", action="store_true", help="do not write report.html")
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.set_defaults(func=run)


def summary_lines(run) -> list[str]:
    """The table a person reads after a calibration."""
    from ..geometry.pose import xyz_rpy_from_T

    cal = run.calibration
    lines = [f"{'camera':<10} {'mount':<6} {'x m':>9} {'y m':>9} {'z m':>9} {'sx mm':>6} {'sy mm':>6} {'sz mm':>6} "
             f"{'sroll':>6} {'spitch':>6} {'syaw':>6} {'rms px':>7}", "-" * 100]
    for name, cam in cal.cameras.items():
        if cam.T_body_cam is not None:
            xyz, _ = xyz_rpy_from_T(cam.T_body_cam)
            s = cam.sigma
            lines.append(f"{name:<10} {cam.mount:<6} {xyz[0]:9.4f} {xyz[1]:9.4f} {xyz[2]:9.4f} "
                         f"{s['x_m'] * 1e3:6.2f} {s['y_m'] * 1e3:6.2f} {s['z_m'] * 1e3:6.2f} "
                         f"{s['roll_rad'] * 1e3:6.3f} {s['pitch_rad'] * 1e3:6.3f} {s['yaw_rad'] * 1e3:6.3f} "
                         f"{cam.rms_px:7.3f}")
        else:
            lines.append(f"{name:<10} {cam.mount:<6} {'(pan-tilt chain: see pan_tilts)':>38} {'':>41}"
                         f"{cam.rms_px:7.3f}")
    lines.append("sigmas: mm for x, y, z; mrad for roll, pitch, yaw")
    for cid, cams in cal.captures.items():
        for cam, c in cams.items():
            pass
    return lines


def run(args) -> int:
    import json
    from pathlib import Path

    from .. import __version__
    from ..model import load_session
    from ..model.history import add_version, input_hashes
    from ..model.calibration import calibration_yaml_bytes
    from ..pipeline.calibrate import calibrate

    t0 = time.perf_counter()

    def progress(msg):
        if not args.quiet:
            print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    session = load_session(args.session)
    result = calibrate(session, progress)
    command = " ".join(["lasercal", *sys.argv[1:]]) if sys.argv and "lasercal" in sys.argv[0] else \
        "lasercal calibrate " + " ".join([args.session, "--out", args.out])
    inputs = {"session.yaml": session.path, "robot": session.robot.path, "scan": session.scan_file}
    for name, cam in session.robot.cameras.items():
        inputs[f"intrinsics:{name}"] = cam.intrinsics_path
    for cap in session.captures:
        for cam, p in cap.images.items():
            inputs[f"image:{cap.id}/{cam}"] = p
    hashes = input_hashes(inputs)
    cal_bytes, generated = calibration_yaml_bytes(result.calibration, command)
    details = {**result.details, "command": command, "time": generated["time"], "lasercal_version": __version__,
               "inputs": hashes}
    files = {"calibration.yaml": cal_bytes,
             "calibration_details.json": json.dumps(details, indent=1).encode(),
             "calibration.log": ("\n".join(result.log + [f"warning: {w}" for w in result.warnings]) + "\n").encode()}
    out = Path(args.out)
    meta = {"command": command, "inputs": hashes,
            "summary": {c: {"rms_px": r.rms_px} for c, r in result.calibration.cameras.items()}}
    version = add_version(out, "calibrate", files, meta,
                          current={k: k for k in files})
    if not args.no_report:
        try:
            from ..report.html import write_report
        except ImportError:
            write_report = None
        if write_report is not None:
            write_report(out)
    print("\n".join(summary_lines(result)))
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    skipped = result.details["diagnostics"]["skipped"]
    print(f"wrote {out / 'calibration.yaml'} (version {version.number}); {len(skipped)} images skipped, "
          f"{len(result.details['diagnostics']['outliers'])} outliers, {len(result.warnings)} warnings, "
          f"{time.perf_counter() - t0:.1f} s")
    return 0
