"""lasercal history: the drift of each camera and pan-tilt offset across an output folder's versions.

Lists every version of OUT/history (calibrations and power-up checks) with, for a calibration, each camera's
deviation from the first calibration (fixed cameras: T_body_cam; pan-tilt cameras: the chain at pan = tilt = 0),
and for a check, its status, zero offsets and camera deviations. Writes the plot to OUT/history.png (--plot to
choose another file); --json prints the rows. A version whose files cannot be read is listed as DAMAGED (with why)
and the exit status is 3 (a partial result); the others are shown as usual.
"""

from __future__ import annotations

import argparse


def register(sub) -> None:
    p = sub.add_parser("history", help="drift of cameras and pan-tilt offsets across an output folder's versions",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", help="output folder with a history/ (from lasercal calibrate / check --update)")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.add_argument("--plot", default=None, help="PNG file (default OUT/history.png)")
    p.add_argument("--no-plot", action="store_true", help="do not write the plot")
    p.set_defaults(func=run)


def history_rows(out_dir) -> list[dict]:
    """One dict per version: version, kind, time, status, cameras {name: deviation dict}, offsets, note; a version
    whose files cannot be read has ``damaged`` (why) and is otherwise empty."""
    from ..errors import LasercalError
    from ..geometry.pose import deviation_dict, deviation
    from ..model import load_calibration
    from ..model.files import read_text
    from ..model.history import versions

    import json

    rows, ref = [], None
    for v in versions(out_dir):
        row = {"version": v.number, "kind": v.kind, "time": v.meta.get("time"), "status": None, "cameras": {},
               "offsets": {}, "note": ""}
        rows.append(row)
        try:
            if "unreadable" in v.meta:
                raise ValueError(v.meta["unreadable"])
            if v.kind == "calibrate" and v.file("calibration.yaml").is_file():
                cal = load_calibration(v.file("calibration.yaml"))
                poses = {c: cal.T_body_cam(c, 0.0, 0.0) for c in cal.cameras}
                ref = ref or poses
                row["cameras"] = {c: deviation_dict(deviation(T, ref[c])) for c, T in poses.items() if c in ref}
                if v.meta.get("corrected_by_check"):
                    row["note"] = f"corrected by check {v.meta['corrected_by_check']}"
            elif v.kind == "check" and v.file("check.json").exists():
                row.update(_check_row(json.loads(read_text(v.file("check.json"), "check result"))))
                row["note"] = "deviations from the calibration checked"
        except (LasercalError, ValueError, KeyError, TypeError, AttributeError) as exc:
            why = str(exc) if isinstance(exc, (LasercalError, ValueError)) else f"incomplete ({type(exc).__name__})"
            row.update(status=None, cameras={}, offsets={}, note=f"DAMAGED: {why[:200]}", damaged=why[:200])
    return rows


def _check_row(data) -> dict:
    """status, offsets and camera deviations of a check.json (KeyError / TypeError when it is incomplete)."""
    if not isinstance(data, dict):
        raise TypeError("check.json is not an object")
    offsets = {str(p): {k: float(o[k]) for k in ("pan_offset_rad", "tilt_offset_rad")}
               for p, o in (data.get("pan_tilts") or {}).items()}
    cameras = {str(c): {a: float(e["deviation"][a]) for a in AXES} for c, e in (data.get("cameras") or {}).items()
               if e.get("deviation")}
    status = data.get("status")
    if status not in ("pass", "drift"):
        raise ValueError(f"check.json status is {str(status)[:20]!r}, not pass or drift")
    return {"status": status, "offsets": offsets, "cameras": cameras}


AXES = ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad")


def table_lines(rows) -> list[str]:
    lines = [f"{'ver':>4} {'kind':<10} {'status':<6} {'what':<22} {'x mm':>7} {'y mm':>7} {'z mm':>7} "
             f"{'roll':>7} {'pitch':>7} {'yaw':>7}  (mrad)", "-" * 100]
    for r in rows:
        head = f"{r['version']:>4} {r['kind']:<10} {r['status'] or '':<6}"
        items = [(f"{c}", d) for c, d in r["cameras"].items()]
        if not items and not r["offsets"]:
            lines.append(head)
        for name, d in items:
            lines.append(f"{head} {name:<22} " + " ".join(
                f"{d[a] * 1e3:+7.2f}" if a.endswith("_m") else f"{d[a] * 1e3:+7.3f}"
                for a in ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad")))
            head = " " * len(head)
        for p, o in r["offsets"].items():
            lines.append(f"{head} {p + ' zero offsets':<22} pan {o['pan_offset_rad'] * 1e3:+.3f} mrad, "
                         f"tilt {o['tilt_offset_rad'] * 1e3:+.3f} mrad")
            head = " " * len(head)
        if r["note"]:
            lines.append(f"{head} ({r['note']})")
    lines.append("calibrations: deviation from the first calibration (pan-tilt cameras at pan = tilt = 0); "
                 "checks: deviation from the calibration they checked")
    return lines


def run(args) -> int:
    import json
    from pathlib import Path

    from ..errors import InputError
    from ..model.yamlio import write_bytes_atomic

    import sys

    from ..errors import EXIT_PARTIAL

    rows = history_rows(args.out)
    if not rows:
        raise InputError("has no history versions", path=str(Path(args.out) / "history"),
                         fix="give the --out folder of lasercal calibrate")
    damaged = [r for r in rows if r.get("damaged")]
    for r in damaged:
        print(f"warning: version {r['version']} ({r['kind']}) cannot be read: {r['damaged']}", file=sys.stderr)
    plot = None
    if not args.no_plot:
        from ..report.history_plot import history_png

        plot = Path(args.plot or Path(args.out) / "history.png")
        write_bytes_atomic(plot, history_png([r for r in rows if not r.get("damaged")]))
    if args.json:
        print(json.dumps({"versions": rows, "plot": str(plot) if plot else None}, indent=1))
    else:
        if damaged:
            print(f"PARTIAL: {len(damaged)} of {len(rows)} versions cannot be read (exit status {EXIT_PARTIAL}): "
                  + ", ".join(str(r["version"]) for r in damaged))
        print("\n".join(table_lines(rows)))
        if plot:
            print(f"plot: {plot}")
    return EXIT_PARTIAL if damaged else 0
