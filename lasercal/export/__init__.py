"""Export a calibration to the robot stack: URDF / xacro, ROS 2 static transforms, camera_info, Kalibr, OpenCV, JSON.

One module per target format (``urdf``, ``tf2``, ``ros2`` (bring-up: URDF + robot_state_publisher launch),
``camera_info``, ``kalibr``, ``opencv``, ``mrcal``, ``json_export``, ``autoware``, ``cloudcompare``), each a pure
function ``Calibration (+ Robot for intrinsics) -> text``. Start at :func:`lasercal.export.render.render_export`:
one export of a calibration file to ``{file name: bytes}`` (the format dispatch and option checks);
:mod:`lasercal.commands.export` only prints or writes what it returns.
This module holds what they share: frame names of the exported trees, the fixed link -> optical rotation, number
formatting, where the intrinsics come from, and the per-camera covariance.

Frames (FORMATS.md): ``T_a_b`` maps b points into a. The calibration gives ``T_body_cam`` (body -> optical frame)
for a fixed camera and the chain ``T_body_pan @ Rz(pan) @ T_pan_tilt @ Ry(tilt) @ T_tilt_cam`` for a pan-tilt camera.

Decision, camera links: as ROS users expect (REP 103, most camera descriptions), every camera gets a body-aligned
``<camera>_link`` (x forward, y left, z up) carrying the calibrated pose, and the optical frame named by the
calibration (``thermal_optical``) is its child through the standard fixed rotation rpy = (-pi/2, 0, -pi/2). The
product of the two is the calibrated ``T_body_cam`` to 1e-15 (the link pose is computed as
``T_body_cam @ inv(T_link_optical)`` from the exact matrix). ``camera_links=False`` attaches the optical frame
directly.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import InputError
from ..provenance import command_line, utc_timestamp

R_LINK_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""Rotation of an optical frame (z forward, x right, y down) in its body-aligned link (x forward, y left, z up):
columns are the optical axes in link coordinates; equals URDF rpy (-pi/2, 0, -pi/2), quat_xyzw (-0.5, 0.5, -0.5, 0.5).
"""
RPY_LINK_OPTICAL = (-math.pi / 2, 0.0, -math.pi / 2)
T_LINK_OPTICAL = np.eye(4)
T_LINK_OPTICAL[:3, :3] = R_LINK_OPTICAL

FORMATS = ("urdf", "xacro", "tf2", "ros2", "camera_info", "kalibr", "opencv", "mrcal", "json", "autoware",
           "cloudcompare")
NEEDS_INTRINSICS = ("camera_info", "kalibr", "opencv", "mrcal")
FOLDER_FORMATS = ("ros2", "cloudcompare")
"""Formats written as a folder of files (``--out DIR`` required)."""
"""Formats that need the cameras' intrinsics (from the robot description); json includes them when available."""


# --- names of exported frames and joints ------------------------------------------------------------------------------

def camera_link(camera: str) -> str:
    """Body-aligned link of a camera: ``<camera>_link``."""
    return f"{camera}_link"


def pan_link(ptu: str) -> str:
    """Link that turns with the pan joint (the calibration's pan frame rotated by ``Rz(pan)``)."""
    return f"{ptu}_pan_link"


def tilt_link(ptu: str) -> str:
    """Link that turns with the tilt joint (the calibration's tilt frame rotated by ``Ry(tilt)``)."""
    return f"{ptu}_tilt_link"


def use_camera_link(cal, camera: str, camera_links: bool) -> bool:
    """Whether ``camera`` gets a ``<camera>_link``: asked for, and the name is free (not a calibrated frame)."""
    if not camera_links:
        return False
    taken = {cal.body_frame} | {c.frame for c in cal.cameras.values()}
    return camera_link(camera) not in taken


# --- numbers ---------------------------------------------------------------------------------------------------------

def num(v) -> str:
    """Shortest text that reads back as the same float64 (repr); -0.0 is written as 0.0."""
    return repr(float(v) + 0.0)


def nums(values, sep: str = " ") -> str:
    return sep.join(num(v) for v in values)


# --- calibration access --------------------------------------------------------------------------------------------

def select_cameras(cal, cameras=None, path=None) -> list[str]:
    """The cameras to export, in the calibration's order (or the order given); unknown names are an error."""
    if not cameras:
        return list(cal.cameras)
    out = []
    for name in cameras:
        if name not in cal.cameras:
            raise InputError(f"calibration has no camera '{name}'", path=path, key="--camera",
                             fix=f"use one of: {', '.join(cal.cameras)}")
        if name not in out:
            out.append(name)
    return out


def check_angles(pan_rad, tilt_rad) -> tuple[float, float]:
    for name, v in (("--pan-rad", pan_rad), ("--tilt-rad", tilt_rad)):
        if not math.isfinite(v):
            raise InputError(f"{name} {v} is not a finite angle", key=name, fix="give radians")
    return float(pan_rad), float(tilt_rad)


def header_lines(kind: str, calibration_path=None, command: str | None = None) -> list[str]:
    """Provenance lines for a file header: what it is, from which calibration, version and command (None: this
    process's, :func:`lasercal.provenance.command_line`)."""
    if command is None:
        command = command_line()
    lines = [f"{kind}, exported {utc_timestamp()} by lasercal {__version__}"]
    if calibration_path is not None:
        lines.append(f"from {Path(calibration_path)}")
    lines.append(f"command: {command}")
    return lines


# --- intrinsics ------------------------------------------------------------------------------------------------------

def find_robot_file(cal, calibration_path=None, robot_path=None) -> Path | None:
    """The robot description holding the intrinsics: ``robot_path`` (``--robot``) if given, else the calibration's
    ``robot_file`` (absolute, or relative to the calibration file's folder); None if neither."""
    if robot_path is not None:
        return Path(robot_path)
    if cal.robot_file is None:
        return None
    p = Path(cal.robot_file).expanduser()
    if not p.is_absolute():
        base = Path(calibration_path).parent if calibration_path is not None else Path.cwd()
        p = base / p
    return p


def load_intrinsics_robot(cal, calibration_path=None, robot_path=None, cameras=(), required: bool = True):
    """The :class:`~lasercal.model.robot.Robot` whose camera_info files hold the intrinsics of ``cameras``.

    Returns None when none is available and ``required`` is False. Raises :class:`InputError` when none is available
    (naming both ways to give one), when the robot is another one than the calibration's, or when it lacks a camera.
    """
    from ..model.robot import load_robot

    path = find_robot_file(cal, calibration_path, robot_path)
    if path is None:
        if not required:
            return None
        raise InputError(f"no intrinsics available: the calibration of '{cal.robot}' names its robot by name only "
                         "and has no 'robot_file'", path=calibration_path,
                         fix=f"give --robot robots/{cal.robot}.yaml (the robot description with the camera_info files)")
    if not path.is_file():
        where = "--robot" if robot_path is not None else "robot_file"
        raise InputError(f"robot description {path} not found", path=calibration_path, key=where,
                         fix=f"give --robot robots/{cal.robot}.yaml")
    robot = load_robot(path)
    if robot.name != cal.robot:
        raise InputError(f"robot description is of '{robot.name}' but the calibration is of '{cal.robot}'",
                         path=str(path), key="name", fix=f"give --robot robots/{cal.robot}.yaml")
    for cam in cameras:
        if cam not in robot.cameras:
            raise InputError(f"robot '{robot.name}' has no camera '{cam}' (the calibration has)", path=str(path),
                             key="cameras", fix="give the robot description the calibration was made with")
    return robot


# --- covariance ------------------------------------------------------------------------------------------------------

COVARIANCE_ORDER = ("x", "y", "z", "rotX", "rotY", "rotZ")


def camera_covariance(cal, camera: str, calibration_path=None, pan_rad: float = 0.0,
                      tilt_rad: float = 0.0) -> tuple[np.ndarray | None, str]:
    """(6, 6) covariance of ``T_body_cam`` of ``camera`` in REP 103 order and where it came from.

    Order x, y, z (metres, body axes) and rotX, rotY, rotZ (radians, the rotation vector of ``R @ R0^T``: a small
    rotation about the body = parent frame's axes), as geometry_msgs/PoseWithCovariance wants it. The calibration's
    full covariance when it has one (:meth:`lasercal.model.Calibration.pose_cov`: a fixed camera's ``covariance``
    block, a pan-tilt camera's chain covariance at ``pan_rad``, ``tilt_rad``), else built diagonal from ``sigma``
    (correlations unknown), else None.
    """
    res = cal.cameras[camera]
    _, cov = cal.pose_cov(camera, pan_rad, tilt_rad)
    if cov is not None:
        if res.mount == "body":
            return cov, "calibration covariance (covariance)"
        return cov, f"pan-tilt chain covariance at the angles (pan_tilt_covariance.{res.mount})"
    if res.sigma is not None:
        from ..geometry.pose import deviation_from_dict

        return np.diag(deviation_from_dict(res.sigma) ** 2), "diagonal from per-axis sigma (correlations unknown)"
    return None, "none (the calibration has no sigma for this camera)"
