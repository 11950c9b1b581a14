"""lasercal colorize: the thermal 3D model, the session's scan with what the cameras saw at every point.

Every scan point, in the body frame, gets the temperature the thermal camera measured there (kelvin through the
robot file's radiometry: T = offset_k + kelvin_per_count * count; raw counts without it) and the visible colour,
from every capture that sees it: each camera at its own calibrated pose (pan-tilt captures at their solved
angles when the calibration has them), the lens model applied when sampling (bilinear), points hidden behind a
nearer surface of the scan given nothing by that image. The views are fused per point (weighted mean, nearer and
cleaner views weigh more, their spread kept; or --fusion best). Points no thermal image sees have NaN, points no
visible image sees colour 0.

Writes MODEL.ply (binary, atomically): x y z (double, body frame), temperature_k (float), red green blue (uchar),
n_views (uchar), temperature_std_k (float); open3d and CloudCompare read it. With --out MODEL.e57, the same fields
as E57: cartesianX/Y/Z, colorRed/Green/Blue (colorInvalidState where the colour is 0 0 0: unseen) and the
extension fields lasercal:temperature_k, lasercal:temperature_std_k, lasercal:n_views
(lasercal.model.thermal_model_e57).
"""

from __future__ import annotations

import argparse
import sys
import time


MODEL_SUFFIXES = (".ply", ".e57")


def register(sub) -> None:
    p = sub.add_parser("colorize", help="map temperatures and colours onto the scan (writes MODEL.ply)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session", help="session folder or its session.yaml (scan and images)")
    p.add_argument("--calibration", required=True, help="OUT_DIR/calibration.yaml")
    p.add_argument("--out", required=True, metavar="MODEL.ply",
                   help="the thermal model to write: binary PLY, or E57 when the name ends in .e57")
    p.add_argument("--camera", action="append", default=[], metavar="NAME",
                   help="use only this camera (repeat for several; default: every camera)")
    p.add_argument("--fusion", choices=["mean", "best"], default="mean",
                   help="mean: weighted mean of the views with their spread (default); best: the best view only")
    p.add_argument("--registration", choices=["auto", "calibration", "fiducials"], default="auto",
                   help="scan to body: the calibration's (same scan), the hull fiducials (another scan), or auto")
    p.add_argument("--preview", metavar="PNG", default=None, help="also write a rendered view of the model")
    p.add_argument("--no-history", action="store_true",
                   help="do not keep the view and summary in the calibration folder's history (OUT/history)")
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.set_defaults(func=run)


def summary_lines(result, path) -> list[str]:
    import numpy as np

    m = result.model
    seen_t = np.isfinite(m.temperature_k)
    seen_c = m.rgb.any(axis=1)
    unit = "K" if m.unit == "kelvin" else "counts"
    lines = [f"thermal model: {m.n_points:,} points, {int(seen_t.sum()):,} with a temperature "
             f"({100 * seen_t.mean():.1f} %), {int(seen_c.sum()):,} with a colour ({100 * seen_c.mean():.1f} %)"]
    if seen_t.any():
        t = m.temperature_k[seen_t]
        spread = m.temperature_std_k[seen_t & (m.n_views > 1)]
        lines.append(f"  temperature {np.percentile(t, 1):.2f} .. {np.percentile(t, 99):.2f} {unit} (1-99 %), "
                     f"median spread between views {np.median(spread) if spread.size else float('nan'):.3f} {unit}")
    by_cam = {}
    for v in result.views:
        by_cam.setdefault(v.camera, []).append(v)
    for cam, vs in by_cam.items():
        sources = sorted({v.pose_source for v in vs})
        lines.append(f"  {cam}: {len(vs)} images, {sum(v.visible for v in vs):,} samples of "
                     f"{sum(v.in_view for v in vs):,} points in view (poses: {', '.join(sources)})")
    lines.append(f"  scan to body: {result.registration}; {result.time_s.get('total', 0):.1f} s "
                 f"(scan {result.time_s.get('scan', 0):.1f} s, images {result.time_s.get('views', 0):.1f} s)")
    lines.append(f"wrote {path}")
    return lines


def run(args) -> int:
    from pathlib import Path

    from ..errors import InputError
    from ..model import load_calibration, load_session
    from ..model.thermal_model import write_thermal_model
    from ..pipeline.colorize import ColorizeOptions, colorize

    t0 = time.perf_counter()

    def progress(msg):
        if not args.quiet:
            print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    suffix = Path(args.out).suffix.lower()
    if suffix not in MODEL_SUFFIXES:
        raise InputError(f"--out {args.out}: unknown model format {suffix or '(no suffix)'!r}", key="--out",
                         fix="name the model MODEL.ply (binary PLY) or MODEL.e57 (E57)")
    session = load_session(args.session)
    cal = load_calibration(args.calibration)
    options = ColorizeOptions(cameras=tuple(args.camera), method=args.fusion, registration=args.registration)
    result = colorize(session, cal, args.calibration, options, progress)
    command = args.command_line
    from dataclasses import replace

    model = replace(result.model, comments=(f"robot {session.robot.name}, session {session.path}",
                                            f"calibration {Path(args.calibration).resolve()}",
                                            f"command: {command}"))
    progress(f"writing {args.out}")
    if suffix == ".e57":
        from ..model.thermal_model_e57 import write_thermal_model_e57

        write_thermal_model_e57(args.out, model)
    else:
        write_thermal_model(args.out, model)
    lines = summary_lines(result, args.out)
    out_dir = _history_dir(args.calibration) if not args.no_history else None
    png = None
    if args.preview or out_dir is not None:
        from ..report.thermal_model import thermal_model_png

        progress("rendering a view of the model")
        png = thermal_model_png(model, title=f"thermal model: {session.robot.name}")
    if args.preview:
        from ..model import write_bytes_atomic

        write_bytes_atomic(args.preview, png)
    if out_dir is not None:
        import json

        from ..model.history import add_version, input_hashes

        data = {"model": str(Path(args.out).resolve()), "points": int(model.n_points),
                "with_temperature": int(result.n_thermal), "unit": model.unit, "lines": lines,
                "views": [vars(v) for v in result.views], "registration": result.registration}
        inputs = input_hashes({"session.yaml": session.path, "calibration": Path(args.calibration)})
        v = add_version(out_dir, "colorize", {"thermal_model.png": png, "colorize.json":
                                              json.dumps(data, indent=1).encode()},
                        {"command": command, "inputs": inputs,
                         "summary": {"model": data["model"], "with_temperature": data["with_temperature"]}})
        lines.append(f"kept a view and the summary as version {v.number} in {out_dir}/history (for the report)")
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    print("\n".join(lines))
    return 0


def _history_dir(calibration_path):
    """The calibration's output folder when it keeps a history (written by lasercal calibrate), else None."""
    from ..model.history import output_folder

    return output_folder(calibration_path)
