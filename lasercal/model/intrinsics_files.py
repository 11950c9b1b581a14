"""Intrinsics from the files the robot stack already has: what a robot file's ``intrinsics:`` may name.

``read_intrinsics(spec, base)`` accepts (FORMATS.md, Additions):

- a ROS camera_info YAML (camera_calibration_parsers layout; :mod:`lasercal.model.intrinsics`);
- an OpenCV FileStorage YAML or XML, as ``samples/cpp/calibration.cpp`` and lasercal's own ``export --format
  opencv`` write it (``image_width``, ``image_height``, ``camera_matrix``, ``distortion_coefficients``; the old
  CamelCase keys ``image_Width``, ``Camera_Matrix``, ``Distortion_Coefficients`` too), read with ``cv2.FileStorage``;
- a Kalibr camchain, one camera named after ``#``: ``camchain.yaml#cam0`` (``camera_model: pinhole``,
  ``intrinsics: [fu, fv, pu, pv]``, ``distortion_model: radtan | equidistant``, ``distortion_coeffs``,
  ``resolution: [w, h]``, the types Kalibr's ConfigReader checks); without ``#camN`` the file must hold one camera;
- an mrcal ``.cameramodel`` (``lensmodel`` LENSMODEL_PINHOLE, OPENCV4, OPENCV5, OPENCV8, OPENCV12; ``intrinsics``
  ``[fx, fy, cx, cy, distortion...]``, ``imagersize``), read as mrcal does (a Python literal).

Every reader gives a :class:`~lasercal.geometry.camera.CameraModel` in the OpenCV pixel convention (the centre of the
top-left pixel is (0, 0), which all four formats share) and refuses what lasercal cannot represent with one error
naming the file, the key and the fix. Which reader is used: ``#camN`` or a camchain layout -> Kalibr;
``.cameramodel`` -> mrcal; ``.xml``, a first line ``%YAML:1.0`` (OpenCV's directive, which YAML readers refuse) or
``!!opencv-matrix`` tags -> OpenCV; otherwise camera_info.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np

from ..errors import InputError, ValidationError
from ..geometry.camera import CameraModel
from .intrinsics import camera_from_info
from .yamlio import Fields, read_yaml

MRCAL_LENSMODELS = {"LENSMODEL_PINHOLE": ("plumb_bob", 0), "LENSMODEL_OPENCV4": ("plumb_bob", 4),
                    "LENSMODEL_OPENCV5": ("plumb_bob", 5), "LENSMODEL_OPENCV8": ("rational_polynomial", 8),
                    "LENSMODEL_OPENCV12": ("rational_polynomial", 12)}
"""mrcal lens models lasercal reads: camera_info distortion model and the number of coefficients mrcal stores
(OPENCV4 is plumb_bob with k3 = 0; PINHOLE has none)."""

KALIBR_DISTORTIONS = {"radtan": ("plumb_bob", 4), "equidistant": ("equidistant", 4), "none": ("plumb_bob", 0)}
"""Kalibr distortion models of a pinhole camera: radtan (k1 k2 r1 r2) is plumb_bob with k3 = 0."""

_CAM_KEY = re.compile(r"cam\d+")


def split_spec(spec: str) -> tuple[str, str | None]:
    """``'camchain.yaml#cam1'`` -> ``('camchain.yaml', 'cam1')``; no ``#``: ``(spec, None)``."""
    path, sep, name = str(spec).rpartition("#")
    if not sep:
        return str(spec), None
    return path, name


def read_intrinsics(spec: str, base: Path | None = None) -> tuple[Path, CameraModel]:
    """``(file path, CameraModel)`` of an ``intrinsics:`` entry (relative to ``base``, a folder); see the module
    docstring for the formats. Raises :class:`InputError` (missing file) or :class:`ValidationError`."""
    path_text, camera = split_spec(spec)
    path = Path(path_text).expanduser()
    if base is not None and not path.is_absolute():
        path = Path(base) / path
    if not path.is_file():
        raise InputError(f"intrinsics file {path} not found",
                         fix="the path is relative to the robot file; make one with 'lasercal intrinsics'")
    suffix = path.suffix.lower()
    if suffix == ".cameramodel":
        if camera is not None:
            raise ValidationError(f"an mrcal .cameramodel holds one camera; '#{camera}' does not apply",
                                  path=str(path), fix="leave out the '#...'")
        return path, read_mrcal(path)
    if suffix == ".xml" or _is_opencv_yaml(path):
        if camera is not None:
            raise ValidationError(f"an OpenCV FileStorage file holds one camera; '#{camera}' does not apply",
                                  path=str(path), fix="leave out the '#...'")
        return path, read_opencv(path)
    data = read_yaml(path)
    if camera is not None or _looks_like_camchain(data):
        return path, kalibr_camera(data, path, camera)
    return path, camera_from_info(data, path)


# --- OpenCV FileStorage --------------------------------------------------------------------------------------------

def _is_opencv_yaml(path: Path) -> bool:
    """OpenCV's YAML: its ``%YAML:1.0`` directive (OpenCV 3/4), or matrices tagged ``!!opencv-matrix`` (OpenCV 5
    writes ``%YAML 1.2``)."""
    with open(path, "rb") as f:
        data = f.read(1 << 20)
    return data.lstrip().startswith(b"%YAML:") or b"!!opencv-matrix" in data


def _fs_node(fs, names: tuple[str, ...]):
    for name in names:
        node = fs.getNode(name)
        if not node.empty():
            return name, node
    return names[0], None


def read_opencv(path) -> CameraModel:
    """An OpenCV FileStorage YAML / XML camera calibration (see the module docstring) through ``cv2.FileStorage``."""
    import cv2

    path = Path(path)
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as exc:
        msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else "unreadable"
        raise ValidationError(f"OpenCV cannot read it as FileStorage: {msg}", path=str(path),
                              fix="give an OpenCV FileStorage YAML/XML (as calibration.cpp writes)") from None
    try:
        if not fs.isOpened():
            raise ValidationError("OpenCV cannot open it as FileStorage", path=str(path),
                                  fix="give an OpenCV FileStorage YAML/XML (as calibration.cpp writes)")
        key_w, w = _fs_node(fs, ("image_width", "image_Width"))
        key_h, h = _fs_node(fs, ("image_height", "image_Height"))
        key_k, k = _fs_node(fs, ("camera_matrix", "Camera_Matrix"))
        key_d, d = _fs_node(fs, ("distortion_coefficients", "Distortion_Coefficients"))
        for key, node in ((key_w, w), (key_h, h), (key_k, k)):
            if node is None:
                raise ValidationError("is missing", path=str(path), key=key,
                                      fix="an OpenCV calibration file has image_width, image_height, camera_matrix "
                                          "and distortion_coefficients")
        width, height = w.real(), h.real()
        K = k.mat()
        D = d.mat() if d is not None else None
        fisheye = not fs.getNode("fisheye_model").empty() and fs.getNode("fisheye_model").real() != 0
        model_node = fs.getNode("distortion_model")
        stated_model = model_node.string() if not model_node.empty() and model_node.isString() else None
        name_node = fs.getNode("camera_name")
        name = name_node.string() if not name_node.empty() and name_node.isString() else path.stem
    finally:
        fs.release()
    for key, v in ((key_w, width), (key_h, height)):
        if not (v > 0 and float(v).is_integer()):
            raise ValidationError(f"must be a positive whole number of pixels, got {v}", path=str(path), key=key,
                                  fix="give the image size in pixels")
    if K is None or K.shape != (3, 3):
        raise ValidationError(f"is not a 3x3 matrix ({None if K is None else K.shape})", path=str(path), key=key_k,
                              fix="write camera_matrix as a 3x3 !!opencv-matrix")
    dist = np.zeros(0) if D is None else np.asarray(D, dtype=np.float64).ravel()
    model, dist = _opencv_distortion(dist, fisheye, stated_model, path, key_d)
    return _camera(int(width), int(height), np.asarray(K, dtype=np.float64), dist, model, name, path, key_k)


def _opencv_distortion(dist: np.ndarray, fisheye: bool, stated: str | None, path, key: str):
    """OpenCV's coefficient vector -> (camera_info model, coefficients)."""
    n = dist.size
    if fisheye or stated == "equidistant":
        if n != 4:
            raise ValidationError(f"a fisheye (equidistant) model has 4 coefficients, got {n}", path=str(path),
                                  key=key, fix="give k1 k2 k3 k4")
        return "equidistant", dist
    if stated not in (None, "plumb_bob", "rational_polynomial"):
        raise ValidationError(f"distortion_model {stated!r} is not one lasercal reads", path=str(path),
                              key="distortion_model", fix="use plumb_bob, rational_polynomial or equidistant")
    if n in (0, 4, 5):
        return "plumb_bob", np.concatenate([dist, np.zeros(5 - n)])
    if n in (8, 12, 14):
        return "rational_polynomial", dist
    raise ValidationError(f"has {n} coefficients; OpenCV's models have 4, 5, 8, 12 or 14", path=str(path), key=key,
                          fix="write the coefficients as cv2.calibrateCamera returns them")


def _camera(width, height, K, dist, model, name, path, key) -> CameraModel:
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0 or K[0, 1] != 0:
        raise ValidationError(f"is not a pinhole camera matrix: {K.ravel().tolist()}", path=str(path), key=key,
                              fix="[fx, 0, cx, 0, fy, cy, 0, 0, 1] with positive focal lengths")
    if not (np.isfinite(K).all() and np.isfinite(dist).all()):
        raise ValidationError("holds a non-finite number", path=str(path), key=key, fix="check the calibration")
    return CameraModel(width=width, height=height, K=K, dist=dist, distortion_model=model, name=name)


# --- Kalibr camchain -----------------------------------------------------------------------------------------------

def _looks_like_camchain(data) -> bool:
    return isinstance(data, dict) and bool(data) and all(_CAM_KEY.fullmatch(str(k)) for k in data) and all(
        isinstance(v, dict) and "intrinsics" in v for v in data.values())


def _kalibr_list(f: Fields, name: str, n: int, kind) -> list:
    """A list of ``n`` values of ``kind`` (int, or float which also takes whole numbers), as Kalibr's ConfigReader
    requires them."""
    v = f.req(name, list)

    def ok(x) -> bool:
        if isinstance(x, bool):
            return False
        return isinstance(x, int) if kind is int else isinstance(x, (int, float)) and np.isfinite(x)

    if len(v) != n or not all(ok(x) for x in v):
        what = "whole numbers" if kind is int else "finite numbers"
        raise f.error(name, f"must be a list of {n} {what}, got {v!r}", fix="as Kalibr writes it")
    return [kind(x) for x in v]


def kalibr_camera(data, path, camera: str | None) -> CameraModel:
    """Camera ``camera`` (``cam0``, ...) of a parsed Kalibr camchain; None: the only one."""
    if not isinstance(data, dict) or not data:
        raise ValidationError("is not a Kalibr camchain (cam0: {...})", path=str(path), fix="give camchain.yaml#cam0")
    if camera is None:
        if len(data) != 1:
            raise ValidationError(f"is a Kalibr camchain of {len(data)} cameras ({', '.join(map(str, data))})",
                                  path=str(path), fix=f"name one: {Path(path).name}#{next(iter(data))}")
        camera = str(next(iter(data)))
    if camera not in data:
        raise ValidationError(f"has no camera '{camera}' (has: {', '.join(map(str, data))})", path=str(path),
                              fix=f"name one of them after '#', e.g. {Path(path).name}#{next(iter(data))}")
    f = Fields(data[camera], path, camera)
    model = f.req("camera_model", str)
    if model != "pinhole":
        raise f.error("camera_model", f"is {model!r}; lasercal reads Kalibr's pinhole cameras",
                      fix="calibrate with camera_model pinhole, or give the intrinsics as camera_info")
    fu, fv, pu, pv = _kalibr_list(f, "intrinsics", 4, float)
    dmodel = f.req("distortion_model", str)
    if dmodel not in KALIBR_DISTORTIONS:
        raise f.error("distortion_model", f"is {dmodel!r}; lasercal reads {', '.join(KALIBR_DISTORTIONS)}",
                      fix="calibrate with radtan or equidistant")
    info_model, n = KALIBR_DISTORTIONS[dmodel]
    coeffs = _kalibr_list(f, "distortion_coeffs", n, float) if n else []
    width, height = _kalibr_list(f, "resolution", 2, int)
    # the other keys (rostopic, cam_overlaps, T_cn_cnm1, timeshift_cam_imu, ...) are Kalibr's and not needed here
    if info_model == "plumb_bob":
        dist = np.zeros(5)
        dist[:len(coeffs)] = coeffs
    else:
        dist = np.array(coeffs)
    K = np.array([[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]])
    return _camera(width, height, K, dist, info_model, camera, path, f"{camera}.intrinsics")


# --- mrcal .cameramodel --------------------------------------------------------------------------------------------

def read_mrcal(path) -> CameraModel:
    """An mrcal ``.cameramodel`` (a Python literal dict, read with ``ast.literal_eval`` as mrcal does)."""
    path = Path(path)
    try:
        model = ast.literal_eval(path.read_text(encoding="utf-8"))
    except (ValueError, SyntaxError, MemoryError, RecursionError) as exc:
        raise ValidationError(f"is not an mrcal cameramodel ({type(exc).__name__})", path=str(path),
                              fix="give a .cameramodel as mrcal writes it") from None
    if not isinstance(model, dict):
        raise ValidationError("is not an mrcal cameramodel (a dict)", path=str(path),
                              fix="give a .cameramodel as mrcal writes it")
    for old in ("distortion_model", "lens_model"):   # mrcal's own legacy names
        if old in model and "lensmodel" not in model:
            model["lensmodel"] = str(model.pop(old)).replace("DISTORTION", "LENSMODEL")
    for key in ("lensmodel", "intrinsics", "imagersize"):
        if key not in model:
            raise ValidationError("is missing", path=str(path), key=key, fix="give a .cameramodel as mrcal writes it")
    lensmodel = model["lensmodel"]
    if lensmodel not in MRCAL_LENSMODELS:
        raise ValidationError(f"lens model {lensmodel!r} has no camera_info equivalent", path=str(path),
                              key="lensmodel",
                              fix=f"use one of {', '.join(MRCAL_LENSMODELS)} (mrcal-convert-lensmodel)")
    info_model, n = MRCAL_LENSMODELS[lensmodel]
    intr = model["intrinsics"]
    if not (isinstance(intr, (list, tuple)) and len(intr) == 4 + n
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in intr)):
        raise ValidationError(f"{lensmodel} has {4 + n} numbers fx fy cx cy + {n} distortion, got {intr!r}",
                              path=str(path), key="intrinsics", fix="give a .cameramodel as mrcal writes it")
    size = model["imagersize"]
    if not (isinstance(size, (list, tuple)) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
        raise ValidationError(f"must be [width, height] in pixels, got {size!r}", path=str(path), key="imagersize",
                              fix="give a .cameramodel as mrcal writes it")
    fx, fy, cx, cy = (float(v) for v in intr[:4])
    dist = np.array([float(v) for v in intr[4:]])
    if info_model == "plumb_bob":
        dist = np.concatenate([dist, np.zeros(5 - n)])
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return _camera(int(size[0]), int(size[1]), K, dist, info_model, path.stem, path, "intrinsics")
