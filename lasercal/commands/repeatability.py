"""lasercal repeatability: how well a camera returns to the same pose (ROAZ II Tests 1 and 2).

Calibrates the session's captures, takes each capture's own pose estimate of --camera, groups the captures by
commanded pan-tilt position (a fixed camera is one group) and reports per axis (x, y, z along and roll, pitch, yaw
about the body axes, FORMATS.md) the standard deviation about the group mean, the largest deviation, the mean
deviation from the calibration's pose at the same angles, how much of the spread the estimation noise alone
explains (from the covariance) and what is left for the mechanism. Pass / fail per axis against --tolerance-m /
--tolerance-rad, else the robot file's repeatability_tolerance.

Prints the table in the form of the ROAZ II paper's Tables I and II (roll, pitch, yaw in rad; P_x, P_y, P_z in m);
--json prints the JSON instead. With --out DIR writes DIR/repeatability_<camera>.json (read by lasercal report),
DIR/repeatability_<camera>.png (per-axis deviations over the captures) and DIR/repeatability_<camera>.txt.
Exit 0 when measured (pass or fail is in the output), 2 for bad input; with --strict 1 when an axis fails.
"""

from __future__ import annotations

import argparse

TABLE_ROWS = (("Roll", "roll_rad", "rad"), ("Pitch", "pitch_rad", "rad"), ("Yaw", "yaw_rad", "rad"),
              ("P_x", "x_m", "m"), ("P_y", "y_m", "m"), ("P_z", "z_m", "m"))
"""The rows of the ROAZ II paper's Tables I and II, in its order."""


def register(sub) -> None:
    p = sub.add_parser("repeatability", help="repeatability of a camera pose over repeated captures (Tests 1, 2)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session", help="session folder (or its session.yaml) of repeated captures")
    p.add_argument("--calibration", required=True, help="OUT_DIR/calibration.yaml to compare with")
    p.add_argument("--camera", required=True, help="camera name")
    p.add_argument("--robot", metavar="R.yaml", help="robot description to use instead of the one session.yaml names")
    p.add_argument("--json", action="store_true", help="print the result as JSON (FORMATS.md)")
    p.add_argument("--tolerance-m", type=float, default=None, help="allowed std of x, y, z (metres)")
    p.add_argument("--tolerance-rad", type=float, default=None, help="allowed std of roll, pitch, yaw (radians)")
    p.add_argument("--out", default=None, help="folder for repeatability_<camera>.json/.png/.txt "
                                               "(e.g. the calibration's OUT_DIR, where lasercal report finds it)")
    p.add_argument("--strict", action="store_true", help="exit 1 when an axis is beyond tolerance")
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.set_defaults(func=run)


def table_lines(result) -> list[str]:
    """The Table I/II form, one block per group: std, mechanism and estimation shares, max, bias, tolerance."""
    lines = []
    for k, g in enumerate(result.groups):
        where = "fixed camera" if g.pan_rad is None else f"pan {g.pan_rad:+.4f} rad, tilt {g.tilt_rad:+.4f} rad"
        lines.append(f"Group {k + 1}: {where}, {g.n} captures ({', '.join(g.capture_ids)})")
        lines.append(f"  {'':<6} {'std':>10} {'mechanism':>10} {'estim.':>10} {'max |dev|':>10} "
                     f"{'mean-cal':>10} {'tolerance':>10}  unit  pass")
        from ..geometry.pose import AXES

        for label, axis, unit in TABLE_ROWS:
            i = AXES.index(axis)
            bias = "" if g.mean_from_calibration is None else f"{g.mean_from_calibration[i]:+10.5f}"
            tol = "" if g.tolerance is None else f"{g.tolerance[i]:10.5f}"
            ok = "" if g.passed is None else ("yes" if g.passed[i] else "NO")
            lines.append(f"  {label:<6} {g.std[i]:10.5f} {g.mechanism_std[i]:10.5f} {g.estimation_std[i]:10.5f} "
                         f"{g.max_abs[i]:10.5f} {bias:>10} {tol:>10}  {unit:<4}  {ok}")
    lines.append("std: about the group mean; estim.: the spread the detection noise alone explains (covariance); "
                 "mechanism: sqrt(std^2 - estim.^2); mean-cal: mean deviation from the calibration at the same angles")
    if result.tolerance_source:
        lines.append(f"tolerance from the {result.tolerance_source}: "
                     + ("PASS" if result.passed else "FAIL"))
    else:
        lines.append("no tolerance (give --tolerance-m and --tolerance-rad, or repeatability_tolerance in the robot "
                     "file)")
    if result.skipped:
        lines.append(f"{len(result.skipped)} captures skipped: "
                     + "; ".join(f"{c}: {r}" for c, r in result.skipped))
    return lines


def deviations_png(result, size_in=(12.0, 7.0)) -> bytes:
    """Per-axis deviations over the captures: one panel per axis (mm, mrad), dots from the group mean, rings from
    the calibration, the +-1 std band of each group and the tolerance (dashed)."""
    import numpy as np
    from matplotlib.figure import Figure

    from ..report.figures import camera_colour, png_bytes

    fig = Figure(figsize=size_in, layout="constrained")
    axs = fig.subplots(2, 3, sharex=True)
    order = [AX for _, AX, _ in TABLE_ROWS]
    from ..geometry.pose import AXES

    x0 = 0
    for gi, g in enumerate(result.groups):
        x = np.arange(x0, x0 + g.n)
        colour = camera_colour(gi + 1)
        for pi, axis in enumerate(order):
            ax = axs.flat[pi]
            i = AXES.index(axis)
            scale = 1e3
            ax.plot(x, scale * g.dev_from_mean[:, i], "o-", color=colour, ms=4, lw=0.8,
                    label=("from group mean" if gi == 0 else None))
            if g.dev_from_calibration is not None:
                ax.plot(x, scale * g.dev_from_calibration[:, i], "o", mfc="none", color=colour, ms=6,
                        label=("from calibration" if gi == 0 else None))
            s = scale * g.std[i]
            ax.fill_between([x[0] - 0.4, x[-1] + 0.4], -s, s, color=colour, alpha=0.12, lw=0)
            if g.tolerance is not None:
                for sgn in (-1, 1):
                    ax.hlines(sgn * scale * g.tolerance[i], x[0] - 0.4, x[-1] + 0.4, colors="#cc3333",
                              linestyles="dashed", lw=0.8)
        x0 += g.n + 1
    for pi, (label, _axis, unit) in enumerate(TABLE_ROWS):
        ax = axs.flat[pi]
        ax.set_title(f"{label} ({'mrad' if unit == 'rad' else 'mm'})", fontsize=10)
        ax.axhline(0, color="#999999", lw=0.6)
        ax.grid(alpha=0.3)
    for ax in axs[1]:
        ax.set_xlabel("capture (groups in order)")
    axs.flat[0].legend(fontsize=7, loc="best")
    fig.suptitle(f"Repeatability of '{result.camera}': per-capture deviation (band: +-1 std, dashed: tolerance)",
                 fontsize=11)
    return png_bytes(fig)


def run(args) -> int:
    import json
    from pathlib import Path

    from ..model import load_calibration, load_session, write_json_atomic
    from ..model.yamlio import write_bytes_atomic
    from ..pipeline.repeatability import repeatability, resolve_tolerance, result_dict

    from ..progress import Reporter

    progress = Reporter(enabled=not args.quiet)   # timestamped messages, a bar per long step (stderr)

    from ..errors import InputError

    for name in ("tolerance_m", "tolerance_rad"):
        v = getattr(args, name)
        if v is not None and not v > 0:
            raise InputError(f"--{name.replace('_', '-')} {v}", fix="give a positive tolerance (m or rad)")
    session = load_session(args.session, args.robot)
    cal = load_calibration(args.calibration)
    tol, src = resolve_tolerance(session.robot, args.tolerance_m, args.tolerance_rad)
    result = repeatability(session, cal, args.camera, tol, src, progress)
    data = result_dict(result, str(session.path), str(Path(args.calibration)))
    lines = table_lines(result)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out / f"repeatability_{args.camera}.json", data)
        write_bytes_atomic(out / f"repeatability_{args.camera}.png", deviations_png(result))
        write_bytes_atomic(out / f"repeatability_{args.camera}.txt", ("\n".join(lines) + "\n").encode())
        progress(f"wrote {out}/repeatability_{args.camera}.json, .png, .txt")
    if args.json:
        print(json.dumps(data, indent=1))
    else:
        print("\n".join(lines))
    return 1 if args.strict and result.passed is False else 0
