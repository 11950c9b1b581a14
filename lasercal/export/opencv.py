"""OpenCV FileStorage YAML export, as samples/cpp/calibration.cpp writes it, plus the calibrated extrinsics.

Per camera: ``image_width``, ``image_height``, ``camera_matrix`` (3x3), ``distortion_coefficients`` (n x 1, OpenCV
order: plumb_bob k1 k2 p1 p2 k3; equidistant k1..k4 for ``cv2.fisheye``, with ``fisheye_model: 1``), and
``T_body_cam`` (4x4, maps optical-frame points into the body frame; body and optical frame named in
``body_frame`` / ``camera_frame``). For a pan-tilt camera ``T_body_cam`` is at ``pan_rad``, ``tilt_rad`` (written in
the file) and the chain ``T_body_pan``, ``T_pan_tilt``, ``T_tilt_cam`` follows
(``T_body_pan @ Rz(pan) @ T_pan_tilt @ Ry(tilt) @ T_tilt_cam``). Numbers are written as OpenCV does (``%.16e``,
round-trip float64).
"""

from __future__ import annotations

import datetime as _dt

import numpy as np


def _real(v) -> str:
    return "%.16e" % float(v)


def _matrix(name: str, M) -> list[str]:
    M = np.atleast_2d(np.asarray(M, dtype=np.float64))
    return [f"{name}: !!opencv-matrix", f"   rows: {M.shape[0]}", f"   cols: {M.shape[1]}", "   dt: d",
            "   data: [ " + ", ".join(_real(v) for v in M.ravel()) + " ]"]


def _string(s: str) -> str:
    return '"' + str(s).replace("\\", "\\\\").replace('"', '\\"') + '"'


def intrinsics_yaml(model, *, header_lines=(), fields=(), time_text: str | None = None) -> str:
    """One FileStorage document (``%YAML:1.0``) with a camera's intrinsics only, as OpenCV's
    samples/cpp/calibration.cpp writes them: ``calibration_time``, ``image_width``, ``image_height``,
    ``camera_name``, ``camera_matrix``, ``distortion_model``, ``distortion_coefficients``, then ``fields``:
    (name, value) pairs in order, a value being an int, a float, a string or an array (written as a matrix; 1-D
    arrays as a column), e.g. ``nr_of_frames``, ``square_size``, ``avg_reprojection_error``,
    ``per_view_reprojection_errors``. ``cv2.FileStorage`` reads it."""
    now = time_text or _dt.datetime.now(_dt.timezone.utc).strftime("%a %b %d %H:%M:%S %Y")
    out = ["%YAML:1.0", "---"]
    out += [f"# {line}" for line in header_lines]
    out += [f"calibration_time: {_string(now)}"]
    out += _camera_lines(model)
    for name, value in fields:
        out += _field(name, value)
    return "\n".join(out) + "\n"


def _camera_lines(model) -> list[str]:
    out = [f"image_width: {int(model.width)}", f"image_height: {int(model.height)}",
           f"camera_name: {_string(model.name)}"]
    if model.distortion_model == "equidistant":
        out.append("fisheye_model: 1")
    out += _matrix("camera_matrix", model.K)
    out.append(f"distortion_model: {_string(model.distortion_model)}")
    out += _matrix("distortion_coefficients", np.asarray(model.dist).reshape(-1, 1))
    return out


def _field(name: str, value) -> list[str]:
    if isinstance(value, (bool, np.bool_)):
        return [f"{name}: {int(value)}"]
    if isinstance(value, (int, np.integer)):
        return [f"{name}: {int(value)}"]
    if isinstance(value, (float, np.floating)):
        return [f"{name}: {_real(value)}"]
    if isinstance(value, str):
        return [f"{name}: {_string(value)}"]
    arr = np.asarray(value, dtype=np.float64)
    return _matrix(name, arr.reshape(-1, 1) if arr.ndim == 1 else arr)


def opencv_yaml(cal, camera: str, model, *, pan_rad: float = 0.0, tilt_rad: float = 0.0, header_lines=()) -> str:
    """One FileStorage document (``%YAML:1.0``) for ``camera`` with intrinsics ``model`` (CameraModel)."""
    res = cal.cameras[camera]
    now = _dt.datetime.now(_dt.timezone.utc).strftime("%a %b %d %H:%M:%S %Y")
    out = ["%YAML:1.0", "---"]
    out += [f"# {line}" for line in header_lines]
    out += [f"calibration_time: {_string(now)}", f"image_width: {int(model.width)}",
            f"image_height: {int(model.height)}", f"camera_name: {_string(camera)}"]
    if model.distortion_model == "equidistant":
        out.append("fisheye_model: 1")
    out += _matrix("camera_matrix", model.K)
    out.append(f"distortion_model: {_string(model.distortion_model)}")
    out += _matrix("distortion_coefficients", np.asarray(model.dist).reshape(-1, 1))
    out += [f"body_frame: {_string(cal.body_frame)}", f"camera_frame: {_string(res.frame)}",
            f"mount: {_string(res.mount)}"]
    if res.mount != "body":
        out += [f"pan_rad: {_real(pan_rad)}", f"tilt_rad: {_real(tilt_rad)}"]
    out += _matrix("T_body_cam", cal.T_body_cam(camera, pan_rad, tilt_rad))
    if res.mount != "body":
        chain = cal.pan_tilts[res.mount]
        for name in ("T_body_pan", "T_pan_tilt", "T_tilt_cam"):
            out += _matrix(name, getattr(chain, name))
    if res.rms_px is not None:
        out.append(f"extrinsic_rms_px: {_real(res.rms_px)}")
    return "\n".join(out) + "\n"
