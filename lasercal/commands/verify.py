"""lasercal verify: check a calibration without targets, each image against the scan's own edges.

The scan's depth discontinuities and intensity edges are projected into every image of the session through the
calibration (fixed cameras at their pose, pan-tilt cameras through the chain at the capture's reported angles),
hidden ones removed, and laid onto the image's own edges (thermal images as raw counts); per image the alignment
error (edge_rms_px, at the calibration) and the small rotation that best aligns them (correction, about the body
axes, with its sigma). Per camera the captures are combined; a camera is misaligned when its correction, a rotation
judged as a whole whatever its axis, is significant (beyond 3 sigma) and its angle may reach the tolerance
(angle + 2 sigma >= tolerance, default 1 mrad).

Exit 0: every camera within tolerance; 1: a camera is misaligned; 2: could not verify (too few edges, or edges
that cannot resolve the tolerance), with the reason. With --refine the thermal camera's rotation (every camera's
with --refine-all) is re-estimated from all its captures and written as a new calibration version beside the
calibration (OUT/history, OUT/calibration.yaml); the old version stays in the history.
"""

from __future__ import annotations

import argparse
import sys
import time


def register(sub) -> None:
    p = sub.add_parser("verify", help="check a calibration against the scan's edges, without targets (exit 1 if off)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session", help="session folder or its session.yaml (scan and images; no targets needed)")
    p.add_argument("--calibration", required=True, help="OUT_DIR/calibration.yaml to verify")
    p.add_argument("--json", action="store_true", help="print the result as JSON (FORMATS.md)")
    p.add_argument("--tolerance-rad", type=float, default=0.001,
                   help="tolerance on the rotation's angle, whatever its axis, rad (default 0.001)")
    p.add_argument("--camera", action="append", default=[], metavar="NAME",
                   help="verify only this camera (repeat for several; default: every camera)")
    p.add_argument("--registration", choices=["auto", "calibration", "fiducials"], default="auto",
                   help="scan to body: the calibration's (same scan), the hull fiducials (another scan), or auto")
    p.add_argument("--capture-poses", action="store_true",
                   help="verify the calibration's own per-capture estimates where it has them (its own session)")
    p.add_argument("--refine", action="store_true",
                   help="re-estimate the thermal camera's rotation and keep it as a new calibration version")
    p.add_argument("--refine-all", action="store_true", help="with --refine: every camera, not only thermal ones")
    p.add_argument("--no-history", action="store_true",
                   help="do not keep the result in the calibration folder's history (OUT/history)")
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.set_defaults(func=run)


def summary_lines(result) -> list[str]:

    tol = result.tolerance_rad
    lines = [f"verify: {result.status.upper()}  (tolerance {tol * 1e3:g} mrad on the rotation angle; scan edges: "
             f"{result.n_scan_edges[0]:,} depth, {result.n_scan_edges[1]:,} intensity; scan to body: "
             f"{result.registration})"]
    for name, cc in result.cameras.items():
        if cc.n_images:
            lines.append(f"  {name}: {cc.status}; correction roll {cc.correction[0] * 1e3:+.3f} pitch "
                         f"{cc.correction[1] * 1e3:+.3f} yaw {cc.correction[2] * 1e3:+.3f} mrad "
                         f"(± {cc.sigma[0] * 1e3:.3f} {cc.sigma[1] * 1e3:.3f} {cc.sigma[2] * 1e3:.3f}), "
                         f"{cc.n_images} images" + (f": {cc.reason}" if cc.reason else ""))
        else:
            lines.append(f"  {name}: {cc.status}: {cc.reason}")
        for im in result.images:
            if im.camera != name:
                continue
            al = im.alignment
            if al.ok:
                lines.append(f"    {im.capture}: edge RMS {al.edge_rms_px:.2f} px -> {al.edge_rms_corrected_px:.2f} px "
                             f"({al.n_inliers} of {al.n_points} edge points), correction "
                             + " ".join(f"{v * 1e3:+.2f}" for v in im.correction) + " ± "
                             + " ".join(f"{v * 1e3:.2f}" for v in im.sigma) + f" mrad: {im.status}")
            else:
                lines.append(f"    {im.capture}: {im.reason}")
    if result.reason:
        lines.append(f"  could not verify: {result.reason}")
    lines.append(f"  {result.time_s.get('total', 0):.1f} s")
    for w in result.warnings:
        lines.append(f"  warning: {w}")
    return lines


def run(args) -> int:
    import json

    from ..errors import DegenerateError, InputError
    from ..model import load_calibration, load_session
    from ..pipeline.verify import VerifyOptions, verify, verify_dict

    if not args.tolerance_rad > 0:
        raise InputError(f"--tolerance-rad {args.tolerance_rad}", fix="give a positive angle in radians")
    t0 = time.perf_counter()

    def progress(msg):
        if not args.quiet and not args.json:
            print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    session = load_session(args.session)
    cal = load_calibration(args.calibration)
    options = VerifyOptions(tolerance_rad=args.tolerance_rad, cameras=tuple(args.camera),
                            registration=args.registration, capture_poses=args.capture_poses)
    result = verify(session, cal, args.calibration, options, progress)
    data = verify_dict(result)
    lines = summary_lines(result)
    refined = None
    if args.refine:
        refined = refine_and_keep(args, session, cal, result, lines, progress)
        if refined is not None:
            data["refine"] = refined
    if not args.no_history:
        kept = keep_history(args, session, result, data, lines)
        if kept is not None:
            data["history_version"] = kept
    if result.status == "unverified":
        for line in lines:
            print(line, file=sys.stderr)
        raise DegenerateError(f"could not verify: {result.reason}", path=str(session.path),
                              fix="take the captures where the scene has depth and temperature edges (walls with "
                                  "features, boxes, posts), or check that the scan covers what the cameras see")
    if args.json:
        print(json.dumps(data, indent=1))
    else:
        print("\n".join(lines))
    return 1 if result.status == "misaligned" else 0


def _out_dir(calibration_path):
    """The calibration's output folder when it keeps a history (written by lasercal calibrate), else None."""
    from ..model.history import output_folder

    return output_folder(calibration_path)


def keep_history(args, session, result, data, lines):
    """Keep the verify result (verify.json, verify.txt, the overlays) as a 'verify' version of the calibration's
    folder, for the report; None when the calibration has no history folder."""
    import json

    from ..model.history import add_version, input_hashes

    out = _out_dir(args.calibration)
    if out is None:
        return None
    files = {"verify.json": json.dumps(data, indent=1).encode(), "verify.txt": ("\n".join(lines) + "\n").encode()}
    from ..report.verify_fig import overlay_pngs

    files.update(overlay_pngs(result))
    inputs = {"session.yaml": session.path, "calibration": args.calibration, "scan": session.scan_file}
    v = add_version(out, "verify", files, {"command": args.command_line, "inputs": input_hashes(inputs),
                                           "summary": {"status": data["status"]}})
    return v.number


def refine_and_keep(args, session, cal, result, lines, progress):
    """Refine the rotations (lasercal.pipeline.refine) and keep the refined calibration as a new version."""
    from pathlib import Path

    from ..errors import InputError
    from ..model.calibration import calibration_yaml_bytes, write_calibration
    from ..model.history import add_version, input_hashes
    from ..pipeline.refine import refine_rotations

    ref = refine_rotations(session, cal, result, thermal_only=not args.refine_all)
    lines += ref.lines()
    if not ref.changed:
        return {"changed": False, "reason": ref.reason}
    out = _out_dir(args.calibration)
    command = args.command_line
    cal_bytes, _ = calibration_yaml_bytes(ref.calibration, command)
    info = {"changed": True, "cameras": ref.summary()}
    if out is not None:
        inputs = input_hashes({"session.yaml": session.path, "calibration": Path(args.calibration)})
        v = add_version(out, "calibrate", {"calibration.yaml": cal_bytes},
                        {"command": command, "inputs": inputs, "refined_by_verify": ref.summary()},
                        current={"calibration.yaml": "calibration.yaml"})
        info["calibration_version"] = v.number
        lines.append(f"  refined calibration kept as version {v.number} in {out}/history; "
                     f"{out}/calibration.yaml is now the refined one")
    else:
        path = Path(args.calibration).with_name(Path(args.calibration).stem + ".refined.yaml")
        if path.exists():
            raise InputError("exists", path=str(path), fix="move it away (results are never overwritten)")
        write_calibration(path, ref.calibration, command)
        info["path"] = str(path)
        lines.append(f"  refined calibration written to {path} (the calibration has no history folder)")
    return info
