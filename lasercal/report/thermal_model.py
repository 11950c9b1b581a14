"""A rendered view of the thermal 3D model, and the report section that shows the newest one of an output folder.

``thermal_model_png(model)`` renders the model's points (lasercal.model.thermal_model.ThermalModel, body frame)
as seen from behind and above the robot looking at the scene the thermal camera saw: points with a temperature in
a perceptual colour map (inferno, 1-99 % of the temperatures), points without one in their visible colour dimmed
(grey where there is none), nearest point per pixel; a colour bar in kelvin (or counts). ``thermal_model_section``
is the report's HTML for the newest 'colorize' version kept in ``OUT/history``.
"""

from __future__ import annotations

import html
import json

import numpy as np

MAX_POINTS = 4_000_000
"""Points drawn at most (a random subset beyond): a view of about a megapixel needs no more."""
VIEW_SIZE_PX = (1200, 720)
VIEW_FOV_DEG = 70.0


def _view_pose(points_body: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """T_body_view of a virtual camera 4 m behind and 3 m above the body origin, looking at the median of the
    points the thermal camera saw (or of all points)."""
    from ..geometry.pose import look_at

    target = np.median(points_body[seen] if seen.any() else points_body, axis=0)
    eye = np.array([-4.0, 0.0, 3.0])
    if np.linalg.norm(target - eye) < 1.0:
        target = eye + np.array([5.0, 0.0, -1.0])
    return look_at(eye, target)


def render_points(points_body, rgb, T_body_view, size=VIEW_SIZE_PX, fov_deg=VIEW_FOV_DEG) -> np.ndarray:
    """(H, W, 3) uint8 image of coloured points from a pinhole view (nearest point per pixel, 2 x 2 splats)."""
    from ..geometry.projection import transform_to_camera

    W, H = size
    f = 0.5 * W / np.tan(np.radians(fov_deg) / 2)
    p = transform_to_camera(np.linalg.inv(T_body_view), points_body)
    front = p[:, 2] > 0.3
    p, rgb = p[front], rgb[front]
    u = (f * p[:, 0] / p[:, 2] + W / 2).astype(np.int64)
    v = (f * p[:, 1] / p[:, 2] + H / 2).astype(np.int64)
    img = np.full((H, W, 3), 250, np.uint8)
    depth = np.full(H * W, np.inf, np.float32)
    order = np.argsort(-p[:, 2])                      # far first: nearer points overwrite
    for du in (0, 1):
        for dv in (0, 1):
            uu, vv = u[order] + du, v[order] + dv
            ok = (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
            flat = vv[ok] * W + uu[ok]
            img.reshape(-1, 3)[flat] = rgb[order][ok]
            depth[flat] = p[order][ok, 2]
    return img


def thermal_model_png(model, title: str = "thermal model", seed: int = 0) -> bytes:
    """PNG bytes of the rendered model with a colour bar."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = model.n_points
    idx = np.arange(n) if n <= MAX_POINTS else np.sort(np.random.default_rng(seed).choice(n, MAX_POINTS, False))
    pts = model.points_body[idx]
    t = model.temperature_k[idx]
    seen = np.isfinite(t)
    rgb = (model.rgb[idx].astype(np.float32) * 0.45 + 110).astype(np.uint8)    # context: dimmed colour
    lo, hi = (np.percentile(t[seen], [1, 99]) if seen.any() else (0.0, 1.0))
    hi = max(hi, lo + 1e-3)
    cmap = plt.get_cmap("inferno")
    rgb[seen] = (np.asarray(cmap(np.clip((t[seen] - lo) / (hi - lo), 0, 1)))[:, :3] * 255).astype(np.uint8)
    img = render_points(pts, rgb, _view_pose(pts, seen))
    fig, ax = plt.subplots(figsize=(12, 7.6), dpi=100)
    ax.imshow(img)
    ax.set_axis_off()
    unit = "K" if model.unit == "kelvin" else "counts"
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(lo, hi))
    fig.colorbar(sm, ax=ax, fraction=0.03, pad=0.01, label=f"temperature ({unit})")
    ax.set_title(f"{title}: {int(seen.sum()):,} of {len(t):,} points with a temperature"
                 + (f" (a random {len(idx):,} of {n:,} drawn)" if n > MAX_POINTS else "")
                 + "; grey: seen by no thermal image", fontsize=10)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def thermal_model_section(out_dir) -> str:
    """HTML of the report's thermal-model section: the newest 'colorize' version of ``out_dir``."""
    import base64

    from ..model.history import latest

    v = latest(out_dir, "colorize")
    if v is None or not (v.path / "thermal_model.png").is_file():
        return ('<p class="na">not available: no thermal model kept for this calibration (run <code>lasercal '
                'colorize SESSION --calibration OUT/calibration.yaml --out MODEL.ply</code>)</p>')
    summary = {}
    if (v.path / "colorize.json").is_file():
        summary = json.loads((v.path / "colorize.json").read_text())
    b64 = base64.b64encode((v.path / "thermal_model.png").read_bytes()).decode()
    text = html.escape(" ".join(summary.get("lines", [])[:1]))
    model = html.escape(str(summary.get("model", "")))
    return (f"<p>Colorize version {v.number} ({html.escape(str(v.meta.get('time', '')))}): {text} "
            f"Model: <code>{model}</code>.</p><figure><img class=\"fig\" alt=\"thermal model\" "
            f"src=\"data:image/png;base64,{b64}\"></figure>")
