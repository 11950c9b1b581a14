"""The report's figures, as PNG bytes: matplotlib (Agg, no pyplot state) for plots, OpenCV for annotated images.

Every ``*_png`` function takes plain numbers (numpy arrays, lists, dicts of floats) and returns the bytes of one PNG;
the ``draw_*`` functions draw the same content on a given matplotlib ``Axes`` so that the one-page summary
(:func:`summary_png`) reuses them. Frames and units: points in the robot's body frame (REP 103, metres), poses
``T_body_cam`` (4, 4) mapping optical-frame points into the body frame, pixels as OpenCV (top-left pixel centre is
(0, 0)), residuals ``detected - reprojected`` in pixels.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

# One colour per camera, and the marker colours of the annotated images (kept in step with the HTML legend).
CAMERA_COLOURS = ("#d1495b", "#00798c", "#edae49", "#66a182", "#2e4057", "#8d96a3")
KIND_MARKERS = {"sphere": "o", "checkerboard": "s", "circle": "D", "picked": "^"}
DETECTION_BGR = (60, 200, 60)        # matched detection: green circle
REPROJECTED_BGR = (255, 60, 255)     # reprojected scan target: magenta cross
RESIDUAL_BGR = (0, 230, 255)         # residual vector, magnified: yellow line
OUTLIER_BGR = (40, 40, 255)          # outlier detection: red circle
UNMATCHED_BGR = (0, 150, 255)        # detection matched to no target: orange circle
RESIDUAL_GAIN = 20.0                 # residual vectors are drawn this many times their length


def png_bytes(fig: Figure, dpi: float = 100) -> bytes:
    """Render a matplotlib Figure (Agg) to PNG bytes."""
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, facecolor="white")
    return buf.getvalue()


def png_size(data: bytes) -> tuple[int, int]:
    """(width, height) in pixels from a PNG's IHDR chunk; ValueError if ``data`` is not a PNG."""
    if len(data) < 24 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        raise ValueError("not a PNG (no signature / IHDR chunk)")
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def camera_colour(index: int) -> str:
    return CAMERA_COLOURS[index % len(CAMERA_COLOURS)]


def _no_data(ax, text: str = "not available") -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="#777777", fontsize=12)
    ax.set_xticks([])
    ax.set_yticks([])


# --- residuals ---------------------------------------------------------------------------------------------------

def draw_rms_per_capture(ax, captures: Sequence[str], rms_px: Mapping[str, Sequence[float | None]],
                         joint_rms_px: Mapping[str, float | None] | None = None) -> None:
    """Grouped bars of the RMS reprojection error (px) of each capture, one bar per camera.

    rms_px : {camera: [rms or None per capture, in the order of ``captures``]}; None (no image, skipped) leaves a
    gap marked with a small grey 'x'. joint_rms_px : {camera: RMS over all captures}, drawn as dashed lines.
    """
    cams = list(rms_px)
    if not captures or not cams:
        _no_data(ax)
        return
    x = np.arange(len(captures))
    width = 0.8 / len(cams)
    for i, cam in enumerate(cams):
        vals = np.array([np.nan if v is None else float(v) for v in rms_px[cam]])
        xs = x - 0.4 + width * (i + 0.5)
        ax.bar(xs, np.nan_to_num(vals), width * 0.92, color=camera_colour(i), label=cam)
        missing = ~np.isfinite(vals)
        if missing.any():
            ax.plot(xs[missing], np.zeros(missing.sum()), "x", color="#999999", ms=5)
        joint = (joint_rms_px or {}).get(cam)
        if joint is not None:
            ax.axhline(joint, color=camera_colour(i), ls="--", lw=1, alpha=0.8)
    ax.set_xticks(x)
    ax.set_xticklabels(captures, rotation=45 if len(captures) > 12 else 0, fontsize=8)
    ax.set_ylabel("RMS reprojection error (px)")
    ax.set_xlabel("capture")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="upper right", title="dashed: all captures", title_fontsize=7)
    ax.set_ylim(bottom=0)


def rms_per_capture_png(captures, rms_px, joint_rms_px=None, size_in=(12.0, 3.6)) -> bytes:
    fig = Figure(figsize=size_in, layout="constrained")
    ax = fig.add_subplot()
    draw_rms_per_capture(ax, captures, rms_px, joint_rms_px)
    ax.set_title("RMS reprojection error per capture")
    return png_bytes(fig)


def residual_png(camera: str, width: int, height: int, uv_px, residual_px, outlier=None, sigma_px=None,
                 size_in=(12.0, 4.4)) -> bytes:
    """One camera's residuals: arrows over the image (left, magnified) and the du-dv scatter (right).

    uv_px : (N, 2) detected pixel positions; residual_px : (N, 2) detected - reprojected; outlier : (N,) bool;
    sigma_px : the detections' typical 1-sigma (px), drawn as a circle on the scatter.
    """
    uv = np.asarray(uv_px, dtype=float).reshape(-1, 2)
    res = np.asarray(residual_px, dtype=float).reshape(-1, 2)
    bad = np.zeros(len(uv), bool) if outlier is None else np.asarray(outlier, bool)
    fig = Figure(figsize=size_in, layout="constrained")
    ax_img, ax_sc = fig.subplots(1, 2, width_ratios=[1.55, 1])
    ax_img.set_xlim(-0.5, width - 0.5)
    ax_img.set_ylim(height - 0.5, -0.5)
    ax_img.set_aspect("equal")
    ax_img.add_patch(_rect(width, height))
    if len(uv):
        norm = np.linalg.norm(res, axis=1)
        gain = 0.06 * max(width, height) / max(float(np.percentile(norm, 90)), 1e-6)
        gain = float(_nice(gain))
        q = ax_img.quiver(uv[:, 0], uv[:, 1], res[:, 0] * gain, res[:, 1] * gain, norm, angles="xy",
                          scale_units="xy", scale=1, cmap="viridis", width=0.004)
        ax_img.scatter(uv[bad, 0], uv[bad, 1], s=90, facecolors="none", edgecolors="red", lw=1.5,
                       label="outlier")
        fig.colorbar(q, ax=ax_img, shrink=0.8, label="|residual| (px)")
        ax_img.set_title(f"{camera}: residuals over the image (arrows x{gain:g})", fontsize=10)
        if bad.any():
            ax_img.legend(fontsize=8, loc="lower right")
        good = ~bad
        ax_sc.scatter(res[good, 0], res[good, 1], s=14, color="#00798c", alpha=0.8, label="inlier")
        ax_sc.scatter(res[bad, 0], res[bad, 1], s=30, color="red", marker="x", label="outlier")
        lim = max(float(np.abs(res[good]).max()) if good.any() else 0.0, 3 * (sigma_px or 0), 0.1) * 1.25
        if sigma_px:
            ax_sc.add_patch(_circle(sigma_px, "1 sigma of detection"))
        ax_sc.set_xlim(-lim, lim)
        ax_sc.set_ylim(lim, -lim)
        ax_sc.legend(fontsize=8, loc="upper right")
    else:
        _no_data(ax_img, "no residuals")
        _no_data(ax_sc, "no residuals")
    ax_img.set_xlabel("u (px)")
    ax_img.set_ylabel("v (px)")
    ax_sc.set_aspect("equal")
    ax_sc.axhline(0, color="#999999", lw=0.6)
    ax_sc.axvline(0, color="#999999", lw=0.6)
    ax_sc.set_xlabel("du (px)")
    ax_sc.set_ylabel("dv (px)")
    ax_sc.set_title(f"{camera}: residual distribution (outliers may lie outside)", fontsize=10)
    ax_sc.grid(alpha=0.3)
    return png_bytes(fig)


def _rect(width, height):
    from matplotlib.patches import Rectangle

    return Rectangle((-0.5, -0.5), width, height, fill=False, ec="#444444", lw=1)


def _circle(r, label):
    from matplotlib.patches import Circle

    return Circle((0, 0), r, fill=False, ec="#d1495b", ls="--", lw=1, label=label)


def _nice(x: float) -> float:
    """A round number (1, 2, 5 x 10^k) near ``x``."""
    if x <= 0 or not np.isfinite(x):
        return 1.0
    k = np.floor(np.log10(x))
    m = x / 10 ** k
    return float((1 if m < 1.5 else 2 if m < 3.5 else 5 if m < 7.5 else 10) * 10 ** k)


# --- the scene ---------------------------------------------------------------------------------------------------

@dataclass
class CameraView:
    """A camera drawn in the scene: its pose, field of view and label. ``K`` (3, 3), ``size`` (width, height)."""

    name: str
    T_body_cam: np.ndarray
    K: np.ndarray | None = None
    size: tuple[int, int] | None = None
    colour: str = "#d1495b"
    label: str | None = None


@dataclass
class Scene:
    """What the top view shows, all in the body frame (metres).

    scanners : (S, 3) scanner origins; targets : {id: (xyz (3,), kind)}; fiducials : {id: xyz (3,)} matched in the
    scan; unmatched_fiducials : {id: xyz (3,)} (nominal positions, drawn hollow); cameras : CameraView list.
    """

    scanners: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    targets: dict = field(default_factory=dict)
    fiducials: dict = field(default_factory=dict)
    unmatched_fiducials: dict = field(default_factory=dict)
    cameras: list = field(default_factory=list)


def frustum_body(view: CameraView, depth_m: float) -> np.ndarray:
    """(5, 3) camera centre and the four image corners at ``depth_m`` along the optical axis, body frame.

    Without intrinsics a 50 x 40 deg pinhole is assumed. Distortion is ignored (a drawing, not a measurement).
    """
    if view.K is not None and view.size is not None:
        w, h = view.size
        Kinv = np.linalg.inv(np.asarray(view.K, dtype=float).reshape(3, 3))
        corners = np.array([[-0.5, -0.5, 1], [w - 0.5, -0.5, 1], [w - 0.5, h - 0.5, 1], [-0.5, h - 0.5, 1]])
        rays = corners @ Kinv.T
    else:
        tx, ty = np.tan(np.radians(25)), np.tan(np.radians(20))
        rays = np.array([[-tx, -ty, 1], [tx, -ty, 1], [tx, ty, 1], [-tx, ty, 1]])
    p_cam = np.vstack([np.zeros(3), rays * depth_m])
    T = np.asarray(view.T_body_cam, dtype=float)
    return p_cam @ T[:3, :3].T + T[:3, 3]


def draw_scene(ax, scene: Scene, plane: str = "xy", frustum_m: float | None = None, labels: bool = True) -> None:
    """Draw the scene projected on the body plane ``"xy"`` (top view) or ``"xz"`` (side view)."""
    i, j = {"xy": (0, 1), "xz": (0, 2)}[plane]
    pts = [np.asarray(scene.scanners, float).reshape(-1, 3)]
    pts += [np.asarray(p, float).reshape(1, 3) for p, _ in scene.targets.values()]
    pts += [np.asarray(p, float).reshape(1, 3) for p in scene.fiducials.values()]
    pts += [np.asarray(p, float).reshape(1, 3) for p in scene.unmatched_fiducials.values()]
    allp = np.vstack(pts) if pts else np.zeros((0, 3))
    if frustum_m is None:
        far = [np.linalg.norm(np.asarray(p) - v.T_body_cam[:3, 3]) for p, _ in scene.targets.values()
               for v in scene.cameras[:1]]
        frustum_m = 0.9 * float(np.median(far)) if far else 3.0
    # the hull outline: convex hull of the fiducials (a reading aid, not a model of the robot)
    fid = np.array(list(scene.fiducials.values()) + list(scene.unmatched_fiducials.values()), float).reshape(-1, 3)
    if len(fid) >= 3 and plane == "xy":
        try:
            from scipy.spatial import ConvexHull

            hull = ConvexHull(fid[:, [i, j]])
            poly = fid[hull.vertices][:, [i, j]]
            ax.fill(poly[:, 0], poly[:, 1], color="#cccccc", alpha=0.35, lw=0, label="robot (fiducial hull)")
        except Exception:  # degenerate (collinear) fiducials: no outline
            pass
    seen = set()
    for view in scene.cameras:
        f = frustum_body(view, frustum_m)
        c = f[0]
        label = view.label if view.label and view.label not in seen else None
        seen.add(view.label)
        for k in range(1, 5):
            ax.plot([c[i], f[k, i]], [c[j], f[k, j]], color=view.colour, lw=0.8, alpha=0.55)
        ring = f[[1, 2, 3, 4, 1]]
        ax.plot(ring[:, i], ring[:, j], color=view.colour, lw=0.8, alpha=0.55)
        axis = np.asarray(view.T_body_cam, float)[:3, 2] * frustum_m
        ax.plot([c[i], c[i] + axis[i]], [c[j], c[j] + axis[j]], color=view.colour, lw=1.4, label=label)
        ax.plot(c[i], c[j], "o", color=view.colour, ms=4)
    sc = np.asarray(scene.scanners, float).reshape(-1, 3)
    if len(sc):
        ax.plot(sc[:, i], sc[:, j], "^", color="black", ms=11, label="laser scanner")
        for k, p in enumerate(sc):
            if labels and len(sc) > 1:
                ax.annotate(f"station {k + 1}", (p[i], p[j]), xytext=(6, -10), textcoords="offset points",
                            fontsize=7)
    kinds = {}
    for tid, (p, kind) in scene.targets.items():
        kinds.setdefault(kind, []).append((tid, np.asarray(p, float)))
    for kind, items in kinds.items():
        P = np.array([p for _, p in items])
        ax.scatter(P[:, i], P[:, j], marker=KIND_MARKERS.get(kind, "o"), s=34, color="#2e4057",
                   label=f"target: {kind}", zorder=3)
        if labels:
            for tid, p in items:
                ax.annotate(tid, (p[i], p[j]), xytext=(4, 3), textcoords="offset points", fontsize=6.5,
                            color="#2e4057")
    if scene.fiducials:
        F = np.array(list(scene.fiducials.values()), float)
        ax.scatter(F[:, i], F[:, j], marker="P", s=60, color="#edae49", edgecolors="black", lw=0.5,
                   label="fiducial (matched)", zorder=4)
        if labels:
            for fid_id, p in scene.fiducials.items():
                ax.annotate(fid_id, (p[i], p[j]), xytext=(4, -9), textcoords="offset points", fontsize=7)
    if scene.unmatched_fiducials:
        F = np.array(list(scene.unmatched_fiducials.values()), float)
        ax.scatter(F[:, i], F[:, j], marker="P", s=60, facecolors="none", edgecolors="red", lw=1,
                   label="fiducial (not found in scan)", zorder=4)
        if labels:
            for fid_id, p in scene.unmatched_fiducials.items():
                ax.annotate(fid_id, (p[i], p[j]), xytext=(4, -9), textcoords="offset points", fontsize=7,
                            color="red")
    if not len(allp) and not scene.cameras:
        _no_data(ax)
        return
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.set_xlabel("x forward (m)")
    ax.set_ylabel("y left (m)" if plane == "xy" else "z up (m)")


def scene_png(scene: Scene, body_frame: str = "base_link", size_in=(12.0, 9.0)) -> bytes:
    """Top view (body x-y, x forward to the right, y left up) above a side view (x-z) of the scene."""
    fig = Figure(figsize=size_in, layout="constrained")
    ax_top, ax_side = fig.subplots(2, 1, height_ratios=[2.3, 1])
    draw_scene(ax_top, scene, "xy")
    ax_top.set_title(f"Top view of the scene in the body frame '{body_frame}' (frustums: calibrated poses)",
                     fontsize=10)
    ax_top.legend(fontsize=9, loc="center left", bbox_to_anchor=(1.01, 0.5))
    draw_scene(ax_side, scene, "xz", labels=False)
    ax_side.set_title("Side view (x-z)", fontsize=10)
    return png_bytes(fig)


# --- repeatability --------------------------------------------------------------------------------------------------

def repeatability_png(groups: Sequence[Mapping], camera: str | None = None, size_in=(12.0, 4.2)) -> bytes:
    """Per-capture deviations from each group's mean, translation (mm) and rotation (mrad), one colour per group.

    groups : the ``groups`` of ``lasercal repeatability --json`` (pan_rad, tilt_rad, n, std, per_capture).
    """
    from ..geometry.pose import AXES

    fig = Figure(figsize=size_in, layout="constrained")
    ax_t, ax_r = fig.subplots(1, 2)
    for ax, axes, unit in ((ax_t, AXES[:3], "mm"), (ax_r, AXES[3:], "mrad")):
        for g_i, g in enumerate(groups):
            colour = camera_colour(g_i + 1)
            offs = (g_i - (len(groups) - 1) / 2) * 0.8 / max(len(groups), 1)
            per = g.get("per_capture") or []
            label = f"pan {_f(g.get('pan_rad'))}, tilt {_f(g.get('tilt_rad'))} rad (n={g.get('n', len(per))})"
            for a_i, axis in enumerate(axes):
                vals = [1e3 * float(p["deviation"][axis]) for p in per if axis in p.get("deviation", {})]
                if vals:
                    ax.scatter(np.full(len(vals), a_i + offs), vals, s=14, color=colour, alpha=0.8,
                               label=label if a_i == 0 else None)
                std = (g.get("std") or {}).get(axis)
                if std is not None:
                    s = 1e3 * float(std)
                    ax.errorbar(a_i + offs + 0.08, 0.0, yerr=s, color=colour, capsize=3, lw=1.2,
                                label=None if vals or a_i else label)
        ax.set_xticks(range(3))
        ax.set_xticklabels([a.split("_")[0] for a in axes])
        ax.axhline(0, color="#999999", lw=0.6)
        ax.set_ylabel(f"deviation ({unit})")
        ax.grid(axis="y", alpha=0.3)
    ax_t.set_title("translation (dots: captures, bars: +-1 std)", fontsize=10)
    ax_r.set_title("rotation about body x, y, z", fontsize=10)
    handles, labels = ax_t.get_legend_handles_labels()
    if handles:
        ax_r.legend(handles, labels, fontsize=7, loc="upper right")
    if camera:
        fig.suptitle(f"Repeatability of '{camera}'", fontsize=11)
    return png_bytes(fig)


def _f(v) -> str:
    return "?" if v is None else f"{float(v):.4f}"


# --- annotated images -------------------------------------------------------------------------------------------

@dataclass
class Marks:
    """What to draw on one image, in that image's pixels.

    detections : [(uv (2,), target id or None, is_outlier)]; reprojected : {target id: uv (2,)};
    residuals : {target id: (du, dv)} (drawn from the reprojection, magnified by RESIDUAL_GAIN).
    """

    detections: list = field(default_factory=list)
    reprojected: dict = field(default_factory=dict)
    residuals: dict = field(default_factory=dict)


def load_display_image(path) -> np.ndarray:
    """(H, W, 3) uint8 BGR for display: 16-bit thermal counts are stretched between the 1st and 99th percentile."""
    import cv2

    from ..errors import LasercalError
    from ..image.load import read_image

    try:
        img = read_image(path, gray=False)  # regular files only, pixel limits before decoding
    except LasercalError as exc:
        raise OSError(str(exc)) from None
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, :3]
    if img.dtype != np.uint8:
        gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        lo, hi = np.percentile(gray, [1, 99])
        img = np.clip((gray.astype(np.float64) - lo) * 255.0 / max(hi - lo, 1.0), 0, 255).astype(np.uint8)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    return img


def annotated_image_png(path, marks: Marks, display_width: int = 640) -> bytes:
    """The image at ``path`` scaled to ``display_width`` pixels, with detections and reprojected targets drawn.

    Green circle: detection matched to a target (id beside it); red circle: outlier; orange circle: detection
    matched to no target; magenta cross: a scan target reprojected with the calibration; yellow line: the residual
    from the reprojection to the detection, RESIDUAL_GAIN times its length.
    """
    import cv2

    img = load_display_image(path)
    h, w = img.shape[:2]
    s = display_width / w
    out = cv2.resize(img, (display_width, max(1, round(h * s))),
                     interpolation=cv2.INTER_LINEAR if s > 1 else cv2.INTER_AREA)
    shift = 4
    one = 1 << shift

    def pt(uv):
        return (int(round((uv[0] + 0.5) * s * one - 0.5 * one)), int(round((uv[1] + 0.5) * s * one - 0.5 * one)))

    r = max(6, int(round(0.012 * display_width)))
    for tid, uv in marks.reprojected.items():
        uv = np.asarray(uv, float)
        if not np.isfinite(uv).all():
            continue
        p = pt(uv)
        d = r * one
        cv2.line(out, (p[0] - d, p[1]), (p[0] + d, p[1]), REPROJECTED_BGR, 1, cv2.LINE_AA, shift)
        cv2.line(out, (p[0], p[1] - d), (p[0], p[1] + d), REPROJECTED_BGR, 1, cv2.LINE_AA, shift)
        res = marks.residuals.get(tid)
        if res is not None:
            q = pt(uv + RESIDUAL_GAIN * np.asarray(res, float))
            cv2.line(out, p, q, RESIDUAL_BGR, 2, cv2.LINE_AA, shift)
    for uv, tid, is_outlier in marks.detections:
        uv = np.asarray(uv, float)
        if not np.isfinite(uv).all():
            continue
        colour = OUTLIER_BGR if is_outlier else UNMATCHED_BGR if tid is None else DETECTION_BGR
        p = pt(uv)
        cv2.circle(out, p, r * one, colour, 2 if is_outlier or tid is None else 1, cv2.LINE_AA, shift)
        text = "?" if tid is None else str(tid)
        org = (p[0] // one + r + 2, p[1] // one - r)
        cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.42, colour, 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", out)
    if not ok:
        raise RuntimeError("OpenCV could not encode the annotated image as PNG")
    return buf.tobytes()


# --- one-page summary -------------------------------------------------------------------------------------------

def summary_png(title: str, verdict: str, pose_header: Sequence[str], pose_rows: Sequence[Sequence[str]],
                captures: Sequence[str], rms_px: Mapping, joint_rms_px: Mapping, scene: Scene,
                footer: str = "", notes: Sequence[str] = (), size_in=(16.5, 11.7), dpi: float = 110) -> bytes:
    """The one-page PNG summary (A4 landscape proportions): title and verdict, the pose / sigma table, the RMS per
    capture, and the top view. ``pose_rows`` are already formatted strings (units included)."""
    fig = Figure(figsize=size_in)
    fig.text(0.03, 0.965, title, fontsize=18, weight="bold", va="top")
    fig.text(0.03, 0.925, verdict, fontsize=13, va="top", color="#1f4e79")
    if footer:
        fig.text(0.03, 0.012, footer, fontsize=8, color="#555555", va="bottom")
    n_rows = max(len(pose_rows), 1) + 1
    tab_h = min(0.045 * n_rows, 0.3)
    ax_tab = fig.add_axes([0.03, 0.905 - tab_h, 0.94, tab_h])
    ax_tab.axis("off")
    if pose_rows:
        table = ax_tab.table(cellText=[list(r) for r in pose_rows], colLabels=list(pose_header), bbox=[0, 0, 1, 1],
                             cellLoc="center")
        table.auto_set_font_size(False)
        table.set_fontsize(9.5)
        for (row, _), cell in table.get_celld().items():
            cell.set_edgecolor("#bbbbbb")
            if row == 0:
                cell.set_facecolor("#e8eef5")
                cell.set_text_props(weight="bold")
    else:
        _no_data(ax_tab, "no camera poses")
    y = 0.88 - tab_h
    for line in notes:
        fig.text(0.03, y, line, fontsize=10, va="top", color="#444444")
        y -= 0.024
    top = min(y - 0.04, 0.86 - tab_h)
    ax_rms = fig.add_axes([0.05, 0.09, 0.36, top - 0.09])
    draw_rms_per_capture(ax_rms, captures, rms_px, joint_rms_px)
    ax_rms.set_title("RMS reprojection error per capture", fontsize=11)
    ax_top = fig.add_axes([0.47, 0.07, 0.36, top - 0.05])
    draw_scene(ax_top, scene, "xy")
    ax_top.set_title("Top view (body frame)", fontsize=11)
    handles, labels = ax_top.get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="center left", bbox_to_anchor=(0.845, 0.32), fontsize=8, frameon=False)
    return png_bytes(fig, dpi=dpi)

