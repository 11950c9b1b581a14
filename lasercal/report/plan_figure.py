"""The picture of a capture plan (``lasercal plan --figure``): the scene from above with the targets and the chosen
positions' frustums, and the predicted sigma per axis against the number of captures, planned and random.

Reuses the report's top view (:func:`lasercal.report.figures.draw_scene`); body frame, metres; sigmas in mm and
mrad, the registration's uncertainty included (what calibrate will report).
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from .figures import CameraView, Scene, camera_colour, draw_scene, png_bytes

AXIS_LABELS = ("x", "y", "z", "roll", "pitch", "yaw")


def draw_sigma_curve(ax_t, ax_r, curve: dict, camera: str, n_plan: int | None, current=None) -> None:
    """Sigma of ``camera`` against the number of captures: translation axes on ``ax_t`` (mm), rotation on ``ax_r``
    (mrad); planned solid, random dashed; the planned count marked; ``current`` (6,) a horizontal reference."""
    colours = ("#d1495b", "#00798c", "#edae49")
    for kind, style in (("planned", "-o"), ("random", "--")):
        rows = curve.get(kind, {})
        ns = sorted(int(n) for n in rows if camera in rows[n])
        if not ns:
            continue
        S = np.array([rows[n][camera] for n in ns]) * 1e3
        for a in range(6):
            ax = ax_t if a < 3 else ax_r
            ax.plot(ns, S[:, a], style, color=colours[a % 3], ms=3.5, lw=1.3 if kind == "planned" else 1.0,
                    label=f"{AXIS_LABELS[a]} {kind}")
    floor = curve.get("registration", {}).get(camera)
    if floor is not None:
        for a in range(6):
            (ax_t if a < 3 else ax_r).axhline(floor[a] * 1e3, color=colours[a % 3], lw=0.8, ls=":",
                                              label=f"{AXIS_LABELS[a]} registration alone")
    from matplotlib.ticker import ScalarFormatter

    for ax, unit in ((ax_t, "mm"), (ax_r, "mrad")):
        if n_plan:
            ax.axvline(n_plan, color="#777777", lw=0.8, ls=":")
        ax.set_ylabel(f"sigma ({unit})")
        ax.set_xlabel("captures")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=6.5, ncol=3)
        ax.set_yscale("log")
        for axis in (ax.yaxis,):
            axis.set_major_formatter(ScalarFormatter())
            axis.set_minor_formatter(ScalarFormatter())
        ax.tick_params(axis="y", which="minor", labelsize=7)
    ax_t.set_title(f"{camera} at pan = tilt = 0: predicted sigma (with the registration) against captures\n"
                   "planned solid, median of random plans dashed, the registration's share dotted", fontsize=9)


def plan_png(run, size_in=(15.0, 8.0)) -> bytes:
    """PNG bytes of a :class:`lasercal.pipeline.plan.PlanRun`."""
    rig, targets = run.rig, run.targets
    scene = Scene(targets={tid: (p, k) for tid, p, k in zip(targets.ids, targets.centres_body, targets.kinds)},
                  fiducials={f"F{i + 1}": p for i, p in enumerate(np.asarray(run.fiducials_body).reshape(-1, 3))}
                  if run.fiducials_body is not None else {})
    fids = getattr(run.session.robot, "fiducials", ())
    if fids:
        scene.fiducials = {f.id: f.xyz_m for f in fids}
    for k, name in enumerate(rig.cameras):
        cam = rig.cameras[name]
        if rig.mounts[name] == "body":
            scene.cameras.append(CameraView(name, rig.T_body_cam(name), cam.K, (cam.width, cam.height),
                                            camera_colour(k), f"{name} (fixed)"))
            continue
        for c in run.captures:
            if rig.mounts[name] in c.pan_tilt:
                scene.cameras.append(CameraView(name, rig.T_body_cam(name, c.pan_tilt), cam.K,
                                                (cam.width, cam.height), camera_colour(k),
                                                f"{name} at the planned positions"))
    fig = Figure(figsize=size_in, layout="constrained")
    grid = fig.add_gridspec(2, 2, width_ratios=[1.5, 1])
    ax = fig.add_subplot(grid[:, 0])
    pts = run.scan_points_body
    if pts is not None and len(pts):
        far = np.linalg.norm(pts[:, :2] - targets.centres_body[:, :2].mean(axis=0), axis=1)
        keep = far < 2.0 * np.max(np.linalg.norm(targets.centres_body[:, :2] - targets.centres_body[:, :2].mean(0),
                                                 axis=1)) + 3.0
        ax.scatter(pts[keep, 0], pts[keep, 1], s=0.2, color="#bbbbbb", rasterized=True, label="scan (subsample)")
    reach = float(np.max(np.linalg.norm(targets.centres_body - rig.T_body_cam(next(iter(rig.cameras)))[:3, 3],
                                        axis=1))) if len(targets) else 5.0
    draw_scene(ax, scene, "xy", frustum_m=reach)
    mode = "evaluated" if run.job.evaluate else f"{run.job.criterion}-optimal"
    ax.set_title(f"{run.session.robot.name}: {len(run.captures)} captures ({mode}); targets and frustums from above",
                 fontsize=10)
    ax.legend(fontsize=8, loc="upper left")
    ptu_cams = [c for c in rig.cameras if rig.mounts[c] != "body"]
    ax_t, ax_r = fig.add_subplot(grid[0, 1]), fig.add_subplot(grid[1, 1])
    if run.curve and ptu_cams:
        draw_sigma_curve(ax_t, ax_r, run.curve, ptu_cams[0], len(run.captures))
    else:
        cams = list(run.prediction.cameras)
        S = np.array([run.prediction.cameras[c].sigma for c in cams]) * 1e3
        for ax_, sl, unit in ((ax_t, slice(0, 3), "mm"), (ax_r, slice(3, 6), "mrad")):
            x = np.arange(3)
            for k, c in enumerate(cams):
                ax_.bar(x + 0.8 * k / max(len(cams), 1), S[k, sl], width=0.8 / max(len(cams), 1),
                        color=camera_colour(k), label=c)
            ax_.set_xticks(x + 0.4 - 0.4 / max(len(cams), 1), AXIS_LABELS[sl])
            ax_.set_ylabel(f"predicted sigma ({unit})")
            ax_.legend(fontsize=8)
            ax_.grid(alpha=0.3, axis="y")
        ax_t.set_title("predicted sigma per camera (pan-tilt cameras at pan = tilt = 0)", fontsize=9)
    return png_bytes(fig)
