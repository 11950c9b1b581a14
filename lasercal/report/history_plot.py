"""The drift of an output folder's history as a figure: camera deviations and pan-tilt offsets per version.

Input is the table of :func:`lasercal.commands.history.history_rows` (plain dicts), so the plot needs no files.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np


def history_png(rows: Sequence[Mapping], size_in=(12.0, 6.5)) -> bytes:
    """Deviations from the first calibration (mm, mrad) of every camera, and the checks' zero offsets (mrad),
    against the version number. ``rows``: {"version", "kind", "cameras": {name: {axis: value}},
    "offsets": {ptu: {"pan_offset_rad", "tilt_offset_rad"}}}."""
    from matplotlib.figure import Figure

    from ..geometry.pose import AXES
    from .figures import camera_colour, png_bytes

    fig = Figure(figsize=size_in, layout="constrained")
    ax_t, ax_r, ax_o = fig.subplots(3, 1, sharex=True)
    cams = sorted({c for r in rows for c in (r.get("cameras") or {})})
    marks = {"x_m": "o", "y_m": "s", "z_m": "^", "roll_rad": "o", "pitch_rad": "s", "yaw_rad": "^"}
    for ci, cam in enumerate(cams):
        colour = camera_colour(ci)
        for axis in AXES:
            pts = [(r["version"], r["cameras"][cam][axis]) for r in rows
                   if cam in (r.get("cameras") or {}) and r["cameras"][cam].get(axis) is not None]
            if not pts:
                continue
            v, d = np.array(pts).T
            ax = ax_t if axis.endswith("_m") else ax_r
            ax.plot(v, 1e3 * d, marker=marks[axis], color=colour, lw=0.8, ms=5, label=f"{cam} {axis.split('_')[0]}")
    ptus = sorted({p for r in rows for p in (r.get("offsets") or {})})
    for pi, p in enumerate(ptus):
        for key, m in (("pan_offset_rad", "o"), ("tilt_offset_rad", "s")):
            pts = [(r["version"], r["offsets"][p][key]) for r in rows if p in (r.get("offsets") or {})]
            if pts:
                v, d = np.array(pts).T
                ax_o.plot(v, 1e3 * d, marker=m, color=camera_colour(pi + 3), lw=0.8, label=f"{p} {key[:-4]}")
    for ax, title in ((ax_t, "camera translation from the first calibration (mm)"),
                      (ax_r, "camera rotation from the first calibration (mrad, body axes)"),
                      (ax_o, "pan-tilt zero offsets found by checks (mrad)")):
        ax.set_title(title, fontsize=10)
        ax.axhline(0, color="#999999", lw=0.6)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, ncol=3, loc="best")
    ax_o.set_xlabel("history version")
    return png_bytes(fig)
