"""Kalibr camchain YAML export.

``camN``: ``camera_model: pinhole``, ``intrinsics: [fu, fv, pu, pv]`` (floats), ``distortion_model: radtan`` (from
plumb_bob: k1 k2 p1 p2) or ``equidistant`` (k1..k4), ``distortion_coeffs``, ``resolution: [w, h]`` (ints),
``rostopic``, ``cam_overlaps`` and, for n >= 1, ``T_cn_cnm1 = T_cam_n_cam_(n-1)`` (maps cam n-1 points into cam n)
as 4 rows of 4 floats. Default order: thermal cameras first (cam0), then visible ones.

Decisions: radtan has no k3, so a plumb_bob k3 != 0 is refused unless ``drop_k3`` (then a warning gives the largest
pixel shift this causes at the image border). A pan-tilt camera's pose depends on its angles: ``T_cn_cnm1`` is taken
at ``pan_rad``, ``tilt_rad`` (default 0, 0), written in a comment. ``cam_overlaps`` lists the cameras whose image
sees some of this camera's rays between 1 m and 100 m (a 9 x 9 pixel grid), at the same angles.
"""

from __future__ import annotations

import io

import numpy as np

from ..errors import InputError
from ..geometry.camera import CameraModel
from ..geometry.pose import invert
from . import select_cameras

OVERLAP_DEPTHS_M = (1.0, 3.0, 10.0, 30.0, 100.0)


def default_order(cal, robot, cameras=None) -> list[str]:
    """``cameras`` as given, else thermal cameras then visible ones (calibration order within each)."""
    if cameras:
        return select_cameras(cal, cameras)
    names = list(cal.cameras)
    return ([c for c in names if robot.cameras[c].modality == "thermal"]
            + [c for c in names if robot.cameras[c].modality != "thermal"])


def _border_pixels(model: CameraModel, n: int = 9) -> np.ndarray:
    u = np.linspace(0, model.width - 1, n)
    v = np.linspace(0, model.height - 1, n)
    return np.array([(a, b) for a in u for b in v])


def k3_shift_px(model: CameraModel) -> float:
    """Largest pixel shift over a grid covering the image when plumb_bob's k3 is set to zero."""
    rays = model.unproject(_border_pixels(model))
    dropped = CameraModel(model.width, model.height, model.K, np.r_[model.dist[:4], 0.0], "plumb_bob", model.name)
    return float(np.nanmax(np.linalg.norm(dropped.project(rays) - model.project(rays), axis=1)))


def kalibr_distortion(model: CameraModel, camera: str, drop_k3: bool, notes: list[str]) -> tuple[str, list[float]]:
    """(distortion_model, distortion_coeffs) for Kalibr; raises InputError for what Kalibr cannot hold."""
    d = [float(v) for v in model.dist]
    if model.distortion_model == "equidistant":
        return "equidistant", d
    if model.distortion_model == "rational_polynomial" and any(d[5:]):
        raise InputError(f"camera {camera} uses rational_polynomial distortion with k4..k6 = {d[5:8]}, which "
                         "Kalibr's pinhole models cannot hold", key="distortion_model",
                         fix="recalibrate its intrinsics as plumb_bob (lasercal intrinsics) for Kalibr")
    if d[4] != 0.0:
        shift = k3_shift_px(model)
        msg = f"camera {camera}: Kalibr's radtan has no k3; dropping k3 = {d[4]:g} moves pixels by up to {shift:.2f} px"
        if not drop_k3:
            raise InputError(msg, key="distortion_coefficients",
                             fix="pass --drop-k3 to export without it, or recalibrate with k3 fixed at 0 "
                                 "(lasercal intrinsics --fix-k3)")
        notes.append(msg)
    return "radtan", d[:4]


def _sees(models, T_body_cams, i: int, j: int) -> bool:
    """Some ray of camera i (9 x 9 pixel grid, 1 to 100 m) lands in camera j's image."""
    rays = models[i].unproject(_border_pixels(models[i]))
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    points_in_i = np.concatenate([rays * z for z in OVERLAP_DEPTHS_M])
    T_j_i = invert(T_body_cams[j]) @ T_body_cams[i]
    p = points_in_i @ T_j_i[:3, :3].T + T_j_i[:3, 3]
    return bool(models[j].in_image(models[j].project(p)).any())


def _overlaps(models, T_body_cams, i: int) -> list[int]:
    """Cameras sharing part of the view of camera i (either sees the other's rays: a symmetric relation)."""
    return [j for j in range(len(models))
            if j != i and (_sees(models, T_body_cams, i, j) or _sees(models, T_body_cams, j, i))]


def camchain(cal, robot, cameras=None, *, pan_rad: float = 0.0, tilt_rad: float = 0.0, drop_k3: bool = False,
             rostopics: dict[str, str] | None = None) -> tuple[dict, list[str], list[str]]:
    """The camchain mapping, the camera order, and notes (warnings) for the user."""
    order = default_order(cal, robot, cameras)
    rostopics = dict(rostopics or {})
    notes: list[str] = []
    models = [robot.cameras[c].intrinsics for c in order]
    T_body_cams = [cal.T_body_cam(c, pan_rad, tilt_rad) for c in order]
    data = {}
    for n, cam in enumerate(order):
        m = models[n]
        dist_model, coeffs = kalibr_distortion(m, cam, drop_k3, notes)
        entry = {}
        if n > 0:
            T_cn_cnm1 = invert(T_body_cams[n]) @ T_body_cams[n - 1]
            entry["T_cn_cnm1"] = [[float(v) for v in row] for row in T_cn_cnm1]
        entry.update({
            "cam_overlaps": _overlaps(models, T_body_cams, n),
            "camera_model": "pinhole",
            "distortion_coeffs": [float(v) for v in coeffs],
            "distortion_model": dist_model,
            "intrinsics": [m.fx, m.fy, m.cx, m.cy],
            "resolution": [int(m.width), int(m.height)],
            "rostopic": rostopics.pop(cam, f"/{cam}/image_raw"),
        })
        data[f"cam{n}"] = entry
    if rostopics:
        raise InputError(f"--rostopic names camera(s) {', '.join(rostopics)} not in the camchain", key="--rostopic",
                         fix=f"use one of: {', '.join(order)}")
    return data, order, notes


def camchain_yaml(cal, robot, cameras=None, *, pan_rad=0.0, tilt_rad=0.0, drop_k3=False, rostopics=None,
                  header_lines=()) -> tuple[str, list[str]]:
    """camchain YAML text and notes."""
    from ..model.yamlio import _dump_yaml

    data, order, notes = camchain(cal, robot, cameras, pan_rad=pan_rad, tilt_rad=tilt_rad, drop_k3=drop_k3,
                                  rostopics=rostopics)
    lines = list(header_lines)
    for n, cam in enumerate(order):
        res = cal.cameras[cam]
        where = (f", on pan-tilt '{res.mount}': poses at pan {pan_rad!r} rad, tilt {tilt_rad!r} rad "
                 "(choose with --pan-rad/--tilt-rad)") if res.mount != "body" else ""
        lines.append(f"cam{n} = {cam} ({robot.cameras[cam].modality}, frame {res.frame}){where}")
    lines.append("T_cn_cnm1 maps points of cam(n-1) into cam n (Kalibr's direction)")
    lines += [f"note: {s}" for s in notes]
    stream = io.StringIO()
    for line in lines:
        stream.write(f"# {line}\n")
    _dump_yaml(data, stream)
    return stream.getvalue(), notes
