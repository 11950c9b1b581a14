"""ROS 2 static transforms of a calibration: command lines, a parameters YAML, a Python launch file.

Each static transform is ``T_parent_child`` (maps child points into the parent, as tf2 publishes it). Fixed camera:
``body -> <cam>_link`` (calibrated) and ``<cam>_link -> <frame>`` (the optical rotation; without camera links one
``body -> <frame>``). A pan-tilt camera's pose depends on the joint angles, so only the fixed pieces of its chain
are static, with intermediate frames::

    body -> <ptu>_pan_base             T_body_pan              (static)
    <ptu>_pan_base -> <ptu>_pan_link   Rz(pan)                 joint <ptu>_pan_joint, NOT published here
    <ptu>_pan_link -> <ptu>_tilt_base  T_pan_tilt              (static)
    <ptu>_tilt_base -> <ptu>_tilt_link Ry(tilt)                joint <ptu>_tilt_joint, NOT published here
    <ptu>_tilt_link -> <cam>_link      T_tilt_cam inv(T_link_optical)   (static) -> <frame> (static)

The two joint transforms must come from the joint states (the PTU driver's tf, or a joint-state-to-tf node), with
the angles as the unit reports them; for robot_state_publisher use the ``urdf`` export instead, which carries the
whole chain. Rotation as quaternion (``--qx ..``) or as roll-pitch-yaw (``--roll ..``; tf2's setRPY, the URDF
fixed-axis convention).
"""

from __future__ import annotations

import re
import shlex
from dataclasses import dataclass

import numpy as np

from ..geometry.pose import invert, rpy_from_R, xyz_quat_from_T
from . import (T_LINK_OPTICAL, camera_link, num, pan_base, pan_link, select_cameras, tilt_base, tilt_link,
               use_camera_link)

PARTS = ("cmd", "params", "launch")
FILE_NAMES = {"cmd": "static_transforms.sh", "params": "static_transforms.yaml",
              "launch": "static_transforms.launch.py"}


@dataclass(frozen=True, eq=False)
class StaticTransform:
    """``T_parent_child`` (4, 4), published by the node ``node``."""

    parent: str
    child: str
    T_parent_child: np.ndarray
    node: str


def _node_name(child: str) -> str:
    name = "static_tf_" + re.sub(r"\W", "_", child)
    return re.sub(r"_+", "_", name)


def static_transforms(cal, cameras=None, camera_links: bool = True) -> list[StaticTransform]:
    """The fixed transforms of the calibrated cameras (see the module docstring for the tree)."""
    out = []

    def add(parent, child, T):
        out.append(StaticTransform(parent, child, np.asarray(T, dtype=np.float64), _node_name(child)))

    for cam in select_cameras(cal, cameras):
        res = cal.cameras[cam]
        if res.mount == "body":
            parent, T_parent_cam = cal.body_frame, res.T_body_cam
        else:
            ptu, chain = res.mount, cal.pan_tilts[res.mount]
            add(cal.body_frame, pan_base(ptu), chain.T_body_pan)
            add(pan_link(ptu), tilt_base(ptu), chain.T_pan_tilt)
            parent, T_parent_cam = tilt_link(ptu), chain.T_tilt_cam
        if use_camera_link(cal, cam, camera_links):
            add(parent, camera_link(cam), T_parent_cam @ invert(T_LINK_OPTICAL))
            add(camera_link(cam), res.frame, T_LINK_OPTICAL)
        else:
            add(parent, res.frame, T_parent_cam)
    return out


def joint_notes(cal, cameras=None) -> list[str]:
    """Lines telling which transforms are joints (not published here) and where they must come from."""
    lines = []
    for cam in select_cameras(cal, cameras):
        ptu = cal.cameras[cam].mount
        if ptu == "body":
            continue
        lines += [f"camera {cam} is on pan-tilt '{ptu}': its pose depends on the joint angles. Not published here:",
                  f"  {pan_base(ptu)} -> {pan_link(ptu)} = Rz(pan)   (joint {ptu}_pan_joint, axis 0 0 1)",
                  f"  {tilt_base(ptu)} -> {tilt_link(ptu)} = Ry(tilt) (joint {ptu}_tilt_joint, axis 0 1 0)",
                  "  with the angles as the unit reports them (radians): publish them from the joint states "
                  "(the PTU driver's tf),",
                  "  or use 'lasercal export --format urdf' with robot_state_publisher, which carries the whole chain."]
    return lines


def arguments(t: StaticTransform, rotation: str = "quat") -> list[str]:
    """static_transform_publisher flag arguments (after ``ros2 run tf2_ros static_transform_publisher``)."""
    xyz, q = xyz_quat_from_T(t.T_parent_child)
    args = ["--x", num(xyz[0]), "--y", num(xyz[1]), "--z", num(xyz[2])]
    if rotation == "quat":
        args += ["--qx", num(q[0]), "--qy", num(q[1]), "--qz", num(q[2]), "--qw", num(q[3])]
    elif rotation == "rpy":
        r, p, y = rpy_from_R(t.T_parent_child[:3, :3])
        args += ["--roll", num(r), "--pitch", num(p), "--yaw", num(y)]
    else:
        raise ValueError(f"rotation={rotation!r} but expected 'quat' or 'rpy'")
    return args + ["--frame-id", t.parent, "--child-frame-id", t.child]


def _comment(lines, mark="#") -> str:
    return "".join(f"{mark} {line}\n" if line else f"{mark}\n" for line in lines)


def shell_script(cal, transforms, rotation="quat", header_lines=(), cameras=None) -> str:
    """A POSIX shell script: one ``ros2 run tf2_ros static_transform_publisher`` line per transform."""
    text = "#!/bin/sh\n" + _comment(header_lines)
    text += _comment(["One static_transform_publisher per fixed transform T_parent_child (maps child points into "
                      "the parent).", *joint_notes(cal, cameras)])
    for t in transforms:
        argv = ["ros2", "run", "tf2_ros", "static_transform_publisher", *arguments(t, rotation)]
        text += shlex.join(argv) + " &\n"
    return text + "wait\n"


def params_yaml(cal, transforms, header_lines=(), cameras=None) -> str:
    """ROS 2 parameters file: one node entry per transform (``translation.*``, ``rotation.*``, frame ids)."""
    import io

    from ..model.yamlio import _dump_yaml

    data = {}
    for t in transforms:
        xyz, q = xyz_quat_from_T(t.T_parent_child)
        data[t.node] = {"ros__parameters": {
            "translation": {"x": float(xyz[0]), "y": float(xyz[1]), "z": float(xyz[2])},
            "rotation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
            "frame_id": t.parent, "child_frame_id": t.child}}
    stream = io.StringIO()
    _dump_yaml(data, stream)
    usage = ["Use one entry per node, e.g.:",
             f"  ros2 run tf2_ros static_transform_publisher --ros-args -r __node:={transforms[0].node} "
             "--params-file static_transforms.yaml" if transforms else "",
             *joint_notes(cal, cameras)]
    return _comment(header_lines) + _comment(usage) + stream.getvalue()


def launch_py(cal, transforms, rotation="quat", header_lines=(), cameras=None) -> str:
    """A ROS 2 Python launch file starting one static_transform_publisher Node per transform."""
    lines = ['"""Static transforms of the lasercal calibration (ros2 launch static_transforms.launch.py)."""',
             _comment(header_lines).rstrip("\n"), _comment(joint_notes(cal, cameras)).rstrip("\n"),
             "from launch import LaunchDescription", "from launch_ros.actions import Node", "", "",
             "def generate_launch_description():", "    return LaunchDescription(["]
    for t in transforms:
        lines.append(f"        Node(package='tf2_ros', executable='static_transform_publisher', name={t.node!r},")
        lines.append(f"             arguments={arguments(t, rotation)!r}),")
    lines.append("    ])")
    return "\n".join(line for line in lines if line is not None) + "\n"


def render(cal, part: str, *, cameras=None, camera_links=True, rotation="quat", header_lines=()) -> str:
    """One artefact (``cmd``, ``params`` or ``launch``) as text."""
    transforms = static_transforms(cal, cameras, camera_links)
    if part == "cmd":
        return shell_script(cal, transforms, rotation, header_lines, cameras)
    if part == "params":
        return params_yaml(cal, transforms, header_lines, cameras)
    if part == "launch":
        return launch_py(cal, transforms, rotation, header_lines, cameras)
    raise ValueError(f"part={part!r} but expected one of {PARTS}")
