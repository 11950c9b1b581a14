"""Strict reading and atomic writing of ROS camera_info YAML (camera_calibration_parsers layout).

Matrices are row-major; the camera frame is the optical frame (z forward, x right, y down); pixels follow OpenCV.
A missing ``distortion_model`` means plumb_bob; missing distortion coefficients mean zeros.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np

from ..geometry.camera import DISTORTION_SIZES, CameraModel
from .yamlio import Fields, number_list, read_yaml, write_yaml_atomic


def _matrix(f: Fields, name: str, shape: tuple[int, int] | None, required: bool) -> np.ndarray | None:
    """Read ``{rows, cols, data}``; ``shape`` None accepts any rows x cols matching the data."""
    m = f.sub(name, required=required)
    if m is None:
        return None
    rows, cols = m.req("rows", int), m.req("cols", int)
    data = m.req("data", number_list)
    m.done()
    if shape is not None and (rows, cols) != shape:
        raise f.error(name, f"is {rows}x{cols}, expected {shape[0]}x{shape[1]}",
                      fix=f"set rows: {shape[0]}, cols: {shape[1]}")
    if len(data) != rows * cols:
        raise m.error("data", f"has {len(data)} values but rows x cols = {rows * cols}",
                      fix="give rows * cols values, row-major")
    return data


def camera_from_info(info, path) -> CameraModel:
    """Validate a parsed camera_info mapping (read from ``path``, used in messages) into a :class:`CameraModel`."""
    f = Fields(info, path)
    width, height = f.req("image_width", int), f.req("image_height", int)
    for name, v in (("image_width", width), ("image_height", height)):
        if v <= 0:
            raise f.error(name, f"must be a positive number of pixels, got {v}", fix="give the image size in pixels")
    camera_name = f.opt("camera_name", str, "camera")
    K = _matrix(f, "camera_matrix", (3, 3), True).reshape(3, 3)
    model = f.opt("distortion_model", str, "plumb_bob")
    if model not in DISTORTION_SIZES:
        raise f.error("distortion_model", f"unknown distortion model {model!r}",
                      fix=f"use one of: {', '.join(DISTORTION_SIZES)}")
    dist = _matrix(f, "distortion_coefficients", None, False)
    if dist is None or dist.size == 0:
        dist = np.zeros(DISTORTION_SIZES[model][0])
    if dist.size not in DISTORTION_SIZES[model]:
        sizes = " or ".join(map(str, DISTORTION_SIZES[model]))
        raise f.error("distortion_coefficients", f"has {dist.size} values but {model} takes {sizes}",
                      fix="give the coefficients of the model (plumb_bob: k1 k2 p1 p2 k3)")
    _matrix(f, "rectification_matrix", (3, 3), False)
    _matrix(f, "projection_matrix", (3, 4), False)
    f.done()
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise f.error("camera_matrix", f"focal lengths fx={K[0, 0]}, fy={K[1, 1]} must be positive",
                      fix="data is row-major [fx, 0, cx, 0, fy, cy, 0, 0, 1]")
    if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise f.error("camera_matrix", f"is not a camera matrix: {K.ravel().tolist()}",
                      fix="data is row-major [fx, 0, cx, 0, fy, cy, 0, 0, 1]")
    return CameraModel(width=width, height=height, K=K, dist=dist, distortion_model=model, name=camera_name)


def load_camera_info(path) -> CameraModel:
    """Read a ROS camera_info YAML strictly; errors name the file and key."""
    return camera_from_info(read_yaml(path), path)


def write_camera_info(path, camera: CameraModel, header_lines: Iterable[str] = ()) -> Path:
    """Write ``camera`` as camera_info YAML atomically (readable by camera_calibration_parsers)."""
    return write_yaml_atomic(path, camera.to_camera_info(), header_lines=header_lines)
