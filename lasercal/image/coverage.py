"""Coverage plot of an intrinsics calibration: where in the frame the board points fell, and the per-view errors.

A frame with little coverage near the edges and corners leaves the distortion there unconstrained; this is the
first thing to look at before trusting a calibration (mrcal makes the same point with its uncertainty maps).
Drawn with matplotlib's Agg backend (no display needed) and written atomically.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ..model.yamlio import write_bytes_atomic


def coverage_png(result, path, title: str = "") -> Path:
    """Write a PNG: left, every view's points in the image frame (one colour per view, rejected views' points not
    shown), right, the per-view RMS reprojection errors (the worst view in red).

    Parameters
    ----------
    result : :class:`lasercal.image.intrinsics.IntrinsicsResult`
    path : output .png
    title : figure title (e.g. the camera name and RMS)
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    width, height = result.camera.width, result.camera.height
    names = list(result.per_view_rms_px)
    errors = np.array([result.per_view_rms_px[n] for n in names])
    fig = Figure(figsize=(13, 5.2), dpi=100, layout="constrained")
    ax_img, ax_err = fig.subplots(1, 2, width_ratios=[1.35, 1])
    cmap = matplotlib.colormaps["turbo"]
    for k, n in enumerate(names):
        uv = result.image_points[n]
        colour = cmap(k / max(1, len(names) - 1))
        ax_img.plot(uv[:, 0], uv[:, 1], ".", ms=3, color=colour)
        hull = _outline(uv)
        ax_img.plot(hull[:, 0], hull[:, 1], "-", lw=0.6, color=colour, alpha=0.6)
    ax_img.set_xlim(-0.5, width - 0.5)
    ax_img.set_ylim(height - 0.5, -0.5)
    ax_img.set_aspect("equal")
    ax_img.set_xlabel("u (px)")
    ax_img.set_ylabel("v (px)")
    cov = _cell_coverage(result, (width, height))
    ax_img.set_title(f"board points of {len(names)} views ({result.n_points} points); "
                     f"{100 * cov:.0f}% of a 8x6 grid of cells covered", fontsize=9)
    colours = [cmap(k / max(1, len(names) - 1)) for k in range(len(names))]
    if len(errors):
        worst = int(np.argmax(errors))
        colours[worst] = "red"
    ax_err.bar(np.arange(len(names)), errors, color=colours)
    ax_err.axhline(result.rms_px, color="k", lw=0.8, ls="--", label=f"overall RMS {result.rms_px:.3f} px")
    ax_err.set_xticks(np.arange(len(names)))
    ax_err.set_xticklabels([_short(n) for n in names], rotation=90, fontsize=6 if len(names) > 30 else 8)
    ax_err.set_ylabel("view RMS reprojection error (px)")
    n_rej = len(result.rejected)
    ax_err.set_title(f"per-view error; {n_rej} view(s) rejected", fontsize=9)
    ax_err.legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return write_bytes_atomic(path, buf.getvalue())


def _outline(uv: np.ndarray) -> np.ndarray:
    """Closed convex hull of a view's points (for a chessboard: the board's outline)."""
    import cv2

    hull = cv2.convexHull(np.asarray(uv, dtype=np.float32).reshape(-1, 1, 2)).reshape(-1, 2)
    return np.vstack([hull, hull[:1]])


def _cell_coverage(result, size, cells=(8, 6)) -> float:
    """Fraction of a cells[0] x cells[1] grid over the image that holds at least one board point."""
    w, h = size
    hit = np.zeros(cells[::-1], dtype=bool)
    for uv in result.image_points.values():
        i = np.clip((uv[:, 0] + 0.5) / w * cells[0], 0, cells[0] - 1).astype(int)
        j = np.clip((uv[:, 1] + 0.5) / h * cells[1], 0, cells[1] - 1).astype(int)
        hit[j, i] = True
    return float(hit.mean())


def _short(name: str, n: int = 14) -> str:
    stem = Path(name).stem
    return stem if len(stem) <= n else "…" + stem[-(n - 1):]
