"""lasercal calibrate: calibrate every camera of a session in the robot's body frame.

Reads SESSION/session.yaml (robot, scan, captures), finds the targets in the scan and registers it to the body frame
through the hull fiducials, detects and matches the targets in every image, and solves all cameras, the pan-tilt
chain and the per-capture poses jointly. Writes OUT/calibration.yaml (FORMATS.md), OUT/calibration_details.json,
OUT/calibration.log and OUT/report.html; every run is kept as a version in OUT/history/ and published as one
(OUT/current names it; the files at the top of OUT are links through it, switched together). Nothing is ever
overwritten: a calibration.yaml found in OUT that lasercal did not write is kept in the history first.

The output folder is checked before the work starts (not a file, writable, space). Exit status: 0 every camera
calibrated; 3 a partial result, written and published but with a camera left out, or a pan-tilt chain the data
do not determine written because of --force (the first line says which and why); 2 bad input, an output folder that
cannot be written, or a pan-tilt chain the data do not determine (fewer than 3 positions, captures at one pan or
tilt only, a span too small, a direction of the chain the data leave free: the error line gives the positions, spans
and what to add; nothing published); 130 interrupted (nothing published). A determined chain whose sigma at the edges
of the commanded range is large is written, with a warning.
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
    p.add_argument("--force", action="store_true", help="write the result even when a pan-tilt chain is not "
                   "determined by the data (marked 'undetermined' in the details and warnings, exit status 3): the "
                   "fixed cameras are good, the chain's poses away from the captured angles are not")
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
    from ..errors import EXIT_PARTIAL
    from ..model import load_session
    from ..model.calibration import calibration_yaml_bytes
    from ..model.details import DETAILS_NAME, Provenance, details_bytes
    from ..model.history import add_version, check_out_dir, input_hashes
    from ..pipeline.calibrate import calibrate
    from ._common import left_out_cameras, warning_lines

    from ..progress import Reporter

    t0 = time.perf_counter()
    progress = Reporter(enabled=not args.quiet)   # timestamped messages, a bar per long step (stderr)
    out = Path(args.out)
    check_out_dir(out)
    session = load_session(args.session, args.robot)
    image_bytes = sum(p.stat().st_size for c in session.captures for p in c.images.values() if p.is_file())
    check_out_dir(out, need_bytes=0 if args.no_report else 2 * image_bytes)
    result = calibrate(session, progress, force=args.force)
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
    left_out = left_out_cameras(session.robot, result.calibration, result.details)
    undetermined = {c.camera: f"pan-tilt '{c.pan_tilt}' undetermined ({'; '.join(c.reasons)}), written because of "
                    f"--force" for c in result.chains if not c.determined}
    meta = {"command": command, "inputs": hashes,
            "summary": {c: {"rms_px": r.rms_px} for c, r in result.calibration.cameras.items()}}
    if left_out or undetermined:
        meta["partial"] = {**left_out, **undetermined}
    make, report_names = None, []
    if not args.no_report:
        make, report_names = report_maker(out)
    version = add_version(out, "calibrate", files, meta, publish=list(files) + report_names, make=make)
    lines = summary_lines(result)
    if left_out or undetermined:
        lines.insert(0, "PARTIAL RESULT: " + "; ".join([f"camera '{c}' left out ({why})" for c, why in left_out.items()]
                                                       + [f"camera '{c}' on {why}" for c, why in undetermined.items()])
                     + f" (exit status {EXIT_PARTIAL})")
    print("\n".join(lines))
    for line in warning_lines(result.warnings):
        print(line, file=sys.stderr)
    diagnostics = result.details.diagnostics
    print(f"wrote {out / 'calibration.yaml'} (version {version.number}); {len(diagnostics.skipped)} images skipped, "
          f"{len(diagnostics.outliers)} outliers, {len(result.warnings)} warnings, "
          f"{time.perf_counter() - t0:.1f} s")
    return EXIT_PARTIAL if left_out or undetermined else 0


def report_maker(out):
    """``(make, names)`` for :func:`lasercal.model.history.add_version`: the report drawn into the version being
    assembled (so it is published with its calibration), and the names it writes; ``(None, [])`` with a warning
    when the report cannot be imported (matplotlib missing)."""
    try:
        from ..report import REPORT_HTML, REPORT_PNG
        from ..report.html import write_report
    except ImportError as exc:
        print(f"warning: report.html not written: the report needs a module that is not installed ({exc}); "
              f"install lasercal's dependencies (pip install -e .), then run 'lasercal report {out}'",
              file=sys.stderr)
        return None, []
    return (lambda folder: write_report(folder, extra_dir=out)), [REPORT_HTML, REPORT_PNG]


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
