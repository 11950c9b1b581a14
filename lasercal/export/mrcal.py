"""mrcal ``.cameramodel`` export of one camera: its intrinsics (from the robot description) and, as mrcal's
extrinsics, its calibrated pose with the body frame as mrcal's reference frame.

mrcal stores ``extrinsics = rt_cam_ref``: the rotation vector and translation that map reference-frame points into
the camera, ``p_cam = R(r) p_ref + t``; here ``ref`` is the calibration's body frame, so ``rt_cam_ref`` is the
``rt`` form of ``inv(T_body_cam)`` (a pan-tilt camera at ``pan_rad``, ``tilt_rad``). Lens models: plumb_bob ->
LENSMODEL_OPENCV5 (k1 k2 p1 p2 k3), rational_polynomial with 8 or 12 coefficients -> LENSMODEL_OPENCV8 / OPENCV12;
equidistant (OpenCV's fisheye) and the 14-coefficient tilted model have no mrcal equivalent and are refused. Both
use OpenCV's pixel convention (the centre of the top-left pixel is (0, 0)). The file is a Python literal, as mrcal
writes and reads it (``mrcal.cameramodel(FILE)``); numbers are written in full (repr, round-trip float64).
"""

from __future__ import annotations

from ..errors import InputError
from ..geometry.pose import invert, rt_from_T
from . import num

LENSMODELS = {("plumb_bob", 5): "LENSMODEL_OPENCV5", ("rational_polynomial", 8): "LENSMODEL_OPENCV8",
              ("rational_polynomial", 12): "LENSMODEL_OPENCV12"}


def lensmodel(model, camera: str) -> str:
    """The mrcal lens model of a CameraModel; InputError when mrcal has none."""
    key = (model.distortion_model, int(model.dist.size))
    if key not in LENSMODELS:
        raise InputError(f"camera '{camera}' has a {model.distortion_model} lens with {model.dist.size} "
                         f"coefficients, which mrcal has no model for", key="--format mrcal",
                         fix="export it as camera_info or opencv instead (mrcal has LENSMODEL_OPENCV5/8/12)")
    return LENSMODELS[key]


def cameramodel_text(cal, camera: str, model, *, pan_rad: float = 0.0, tilt_rad: float = 0.0,
                     header_lines=()) -> str:
    """The ``.cameramodel`` text of ``camera`` with intrinsics ``model`` (CameraModel)."""
    name = lensmodel(model, camera)
    res = cal.cameras[camera]
    T_body_cam = cal.T_body_cam(camera, pan_rad, tilt_rad)
    rt_cam_body = rt_from_T(invert(T_body_cam))
    intrinsics = [model.fx, model.fy, model.cx, model.cy, *model.dist]
    where = f" at pan {num(pan_rad)} rad, tilt {num(tilt_rad)} rad" if res.mount != "body" else ""
    lines = [f"# {line}" for line in header_lines]
    lines += [f"# camera '{camera}' (frame {res.frame}) of robot '{cal.robot}'{where}; mrcal's reference frame is the "
              f"body frame '{cal.body_frame}'",
              "{",
              f"    'lensmodel':  {name!r},",
              "    # intrinsics are fx,fy,cx,cy,distortion0,distortion1,....",
              "    'intrinsics': [ " + ", ".join(num(v) for v in intrinsics) + ",],",
              "    # extrinsics are rt_fromref: body-frame points into the camera, p_cam = R(r) p_body + t",
              "    'extrinsics': [ " + ", ".join(num(v) for v in rt_cam_body) + ",],",
              f"    'imagersize': [ {int(model.width)}, {int(model.height)},],",
              "}"]
    return "\n".join(lines) + "\n"
