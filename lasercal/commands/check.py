"""lasercal check: the power-up check of the pan-tilt zero offsets and the cameras against a calibration.

From 1-3 captures taken after power-up (a session folder: session.yaml with the captures and their reported
angles), finds the targets near where CALIBRATION predicts them and estimates, with the calibrated chain held
fixed, each pan-tilt unit's zero offsets (true = reported + offset) and each camera's deviation from the
calibration (x, y, z in m along and roll, pitch, yaw in rad about the body axes). Targets come from
calibration_details.json beside the calibration (the robot stands where it was calibrated; a missing or
unreadable details file is an error); --use-session-scan reads and registers the session's own scan instead
(seconds slower).

Exit 0: within tolerance (default 1 mrad and 2 mm per axis); 1: drifted beyond tolerance; 2: could not check.
With --update OUT_DIR the check is kept as a history version of OUT_DIR and the corrected calibration (offsets
folded into the chain: T_body_pan @ Rz(pan_offset), T_pan_tilt @ Ry(tilt_offset), exact) becomes a new
calibrate version published at OUT_DIR/calibration.yaml.
"""

from __future__ import annotations

import argparse
import sys
import time


def register(sub) -> None:
    p = sub.add_parser("check", help="power-up check: pan-tilt zero offsets and camera drift (exit 1 on drift)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session", help="session folder (or session.yaml) of the power-up captures")
    p.add_argument("--calibration", required=True, help="OUT_DIR/calibration.yaml to check against")
    p.add_argument("--json", action="store_true", help="print the result as JSON (FORMATS.md)")
    p.add_argument("--robot", metavar="R.yaml", help="robot description to use instead of the one session.yaml names")
    p.add_argument("--tolerance-rad", type=float, default=0.001, help="per-axis angle tolerance (default 0.001)")
    p.add_argument("--tolerance-m", type=float, default=0.002, help="per-axis translation tolerance (default 0.002)")
    p.add_argument("--update", default=None, metavar="OUT_DIR",
                   help="keep the check and the corrected calibration as history versions of OUT_DIR")
    p.add_argument("--fold-cameras", action="store_true",
                   help="with --update, also move fixed cameras whose deviation is beyond tolerance")
    p.add_argument("--use-session-scan", action="store_true",
                   help="find the targets in the session's scan instead of the calibration's record (slower)")
    p.add_argument("--no-fixed", action="store_true", help="do not estimate the fixed cameras' deviations")
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.set_defaults(func=run)


def summary_lines(check) -> list[str]:
    """One screen for a person at the robot."""
    res = check.result
    lines = [f"power-up check: {check.status.upper()}  (tolerance {check.tolerance_rad * 1e3:g} mrad, "
             f"{check.tolerance_m * 1e3:g} mm per axis)"]
    for p, off in res.offsets.items():
        import numpy as np

        s = np.sqrt(np.diag(res.offsets_cov[p]))
        lines.append(f"  pan-tilt {p}: pan offset {off[0] * 1e3:+.3f} ± {s[0] * 1e3:.3f} mrad, "
                     f"tilt offset {off[1] * 1e3:+.3f} ± {s[1] * 1e3:.3f} mrad  (true = reported + offset)")
    for c, dev in res.deviations.items():
        import numpy as np

        s = np.sqrt(np.diag(res.deviations_cov[c]))
        what = "fixed" if check.problem.mounts[c] == "body" else "after the offsets"
        lines.append(f"  camera {c} ({what}): x {dev[0] * 1e3:+.2f} y {dev[1] * 1e3:+.2f} z {dev[2] * 1e3:+.2f} mm "
                     f"(± {s[0] * 1e3:.2f} {s[1] * 1e3:.2f} {s[2] * 1e3:.2f}), roll {dev[3] * 1e3:+.3f} pitch "
                     f"{dev[4] * 1e3:+.3f} yaw {dev[5] * 1e3:+.3f} mrad (± {s[3] * 1e3:.3f} {s[4] * 1e3:.3f} "
                     f"{s[5] * 1e3:.3f}); RMS {res.rms_px.get(c, float('nan')):.2f} px, "
                     f"{res.n_points.get(c, 0)} points")
    if check.beyond:
        lines.append("  beyond tolerance: " + ", ".join(check.beyond))
    for cap, cams in check.captures.items():
        lines.append(f"  {cap}: " + "; ".join(f"{c} {t}" for c, t in cams.items()))
    lines.append(f"  targets from the {check.targets.source}; {check.time_s.get('total', 0):.2f} s")
    for w in check.warnings:
        lines.append(f"  warning: {w}")
    return lines


def run(args) -> int:
    import json

    from ..errors import InputError
    from ..model import load_calibration, load_session
    from ..model.details import details_path
    from ..pipeline.check import check_dict, load_check_details, power_up_check

    t0 = time.perf_counter()

    def progress(msg):
        if not args.quiet and not args.json:
            print(f"[{time.perf_counter() - t0:6.2f} s] {msg}", file=sys.stderr, flush=True)

    for name in ("tolerance_m", "tolerance_rad"):
        v = getattr(args, name)
        if not v > 0:
            raise InputError(f"--{name.replace('_', '-')} {v}", fix="give a positive tolerance (m or rad)")
    session = load_session(args.session, args.robot)
    cal = load_calibration(args.calibration)
    det_path = details_path(args.calibration)
    details = None if args.use_session_scan else load_check_details(args.calibration)
    check = power_up_check(session, cal, details, tolerance_m=args.tolerance_m, tolerance_rad=args.tolerance_rad,
                           use_session_scan=args.use_session_scan, estimate_fixed=not args.no_fixed,
                           details_path=det_path, progress=progress)
    data = check_dict(check)
    lines = summary_lines(check)
    if args.update:
        version = update_history(args, session, cal, check, data, lines)
        lines.append(f"  kept as version {version} in {args.update}/history; corrected calibration at "
                     f"{args.update}/calibration.yaml")
        data["update"] = {"out": args.update, "calibration_version": version}
    if args.json:
        print(json.dumps(data, indent=1))
    else:
        print("\n".join(lines))
    return 1 if check.status == "drift" else 0


def update_history(args, session, cal, check, data, lines) -> int:
    """Add the check and the corrected calibration as versions of ``args.update``; returns the calibration's
    version number."""
    import json
    from pathlib import Path

    from ..model.calibration import calibration_yaml_bytes
    from ..model.history import add_version, input_hashes
    from ..pipeline.check import corrected_calibration

    command = args.command_line
    inputs = {"session.yaml": session.path, "calibration": Path(args.calibration)}
    for cap in session.captures:
        for cam, p in cap.images.items():
            inputs[f"image:{cap.id}/{cam}"] = p
    hashes = input_hashes(inputs)
    summary = {"status": data["status"], "pan_tilts": {p: {k: v[k] for k in ("pan_offset_rad", "tilt_offset_rad")}
                                                       for p, v in data["pan_tilts"].items()},
               "cameras": {c: {"deviation": v["deviation"]} for c, v in data["cameras"].items()}}
    out = Path(args.update)
    check_v = add_version(out, "check", {"check.json": json.dumps(data, indent=1).encode(),
                                         "check.txt": ("\n".join(lines) + "\n").encode()},
                          {"command": command, "inputs": hashes, "summary": summary})
    corrected = corrected_calibration(cal, check, fold_cameras=args.fold_cameras)
    cal_bytes, _ = calibration_yaml_bytes(corrected, command)
    v = add_version(out, "calibrate", {"calibration.yaml": cal_bytes},
                    {"command": command, "inputs": hashes, "corrected_by_check": check_v.number,
                     "summary": summary}, current={"calibration.yaml": "calibration.yaml"})
    return v.number
