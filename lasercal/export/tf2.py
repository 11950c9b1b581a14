"""ROS 2 static transforms of a calibration: command lines, a parameters YAML, a Python launch file.

Each static transform is ``T_parent_child`` (maps child points into the parent, as tf2 publishes it). The frames are
the URDF export's (:mod:`lasercal.export.urdf`), so the two can be mixed: a fixed camera gives ``body -> <cam>_link``
(calibrated) and ``<cam>_link -> <frame>`` (the optical rotation; without camera links one ``body -> <frame>``). A
pan-tilt camera's pose depends on the joint angles, so only the fixed joints of its chain are static::

    body -> <ptu>_pan_link             T_body_pan @ Rz(pan)     joint <ptu>_pan_joint: robot_state_publisher
    <ptu>_pan_link -> <ptu>_tilt_link  T_pan_tilt @ Ry(tilt)    joint <ptu>_tilt_joint: robot_state_publisher
    <ptu>_tilt_link -> <cam>_link      T_tilt_cam inv(T_link_optical)   (static) -> <frame> (static)

The two joint transforms come from robot_state_publisher with the URDF export and joint states (the PTU driver's,
or fixed angles: ``lasercal export --format ros2``'s bring-up launch file), with the angles as the unit reports them.
With ``pan_rad`` / ``tilt_rad`` given (a unit parked at fixed angles), they are published here as static
transforms too, at those angles. Rotation as quaternion (``--qx ..``) or as roll-pitch-yaw (``--roll ..``; tf2's
setRPY, the URDF fixed-axis convention).

The parameters file is laid out for the composable node ``tf2_ros::StaticTransformBroadcasterNode`` (parameters
``translation.{x,y,z}``, ``rotation.{x,y,z,w}``, ``frame_id``, ``child_frame_id``), one entry per node name; the
``static_transform_publisher`` executable takes command-line flags only and ignores a parameters file, so the launch
file loads the entries into a component container: ``ros2 launch ./static_transforms.launch.py`` (reads
``static_transforms.yaml`` beside it, or ``params_file:=FILE``).
"""

from __future__ import annotations

import re
import shlex
from dataclasses import dataclass

import numpy as np

from ..geometry.pose import invert, rot_y, rot_z, rpy_from_R, xyz_quat_from_T
from . import T_LINK_OPTICAL, camera_link, num, pan_link, select_cameras, tilt_link, use_camera_link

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


def static_transforms(cal, cameras=None, camera_links: bool = True, pan_rad: float | None = None,
                      tilt_rad: float | None = None) -> list[StaticTransform]:
    """The fixed transforms of the calibrated cameras (see the module docstring for the tree); with ``pan_rad`` and
    ``tilt_rad`` also the pan-tilt joints at those angles (radians, as the unit reports them)."""
    out = []

    def add(parent, child, T):
        if not any(t.parent == parent and t.child == child for t in out):  # one unit may carry several cameras
            out.append(StaticTransform(parent, child, np.asarray(T, dtype=np.float64), _node_name(child)))

    for cam in select_cameras(cal, cameras):
        res = cal.cameras[cam]
        if res.mount == "body":
            parent, T_parent_cam = cal.body_frame, res.T_body_cam
        else:
            ptu, chain = res.mount, cal.pan_tilts[res.mount]
            if pan_rad is not None and tilt_rad is not None:
                add(cal.body_frame, pan_link(ptu), chain.T_body_pan @ rot_z(pan_rad))
                add(pan_link(ptu), tilt_link(ptu), chain.T_pan_tilt @ rot_y(tilt_rad))
            parent, T_parent_cam = tilt_link(ptu), chain.T_tilt_cam
        if use_camera_link(cal, cam, camera_links):
            add(parent, camera_link(cam), T_parent_cam @ invert(T_LINK_OPTICAL))
            add(camera_link(cam), res.frame, T_LINK_OPTICAL)
        else:
            add(parent, res.frame, T_parent_cam)
    return out


def joint_notes(cal, cameras=None, pan_rad: float | None = None, tilt_rad: float | None = None) -> list[str]:
    """Lines telling which transforms are joints and where they come from."""
    lines = []
    for ptu in dict.fromkeys(cal.cameras[c].mount for c in select_cameras(cal, cameras)):
        if ptu == "body":
            continue
        cams = ", ".join(c for c in select_cameras(cal, cameras) if cal.cameras[c].mount == ptu)
        if pan_rad is not None and tilt_rad is not None:
            lines += [f"pan-tilt '{ptu}' (camera {cams}) is published here at FIXED angles pan {num(pan_rad)} rad, "
                      f"tilt {num(tilt_rad)} rad:",
                      f"  {cal.body_frame} -> {pan_link(ptu)} = T_body_pan Rz(pan), {pan_link(ptu)} -> "
                      f"{tilt_link(ptu)} = T_pan_tilt Ry(tilt); do not run a joint state source as well."]
            continue
        lines += [f"pan-tilt '{ptu}' (camera {cams}): its joints are not static and not published here:",
                  f"  {cal.body_frame} -> {pan_link(ptu)} = T_body_pan Rz(pan)   (joint {ptu}_pan_joint, "
                  "axis 0 0 1)",
                  f"  {pan_link(ptu)} -> {tilt_link(ptu)} = T_pan_tilt Ry(tilt) (joint {ptu}_tilt_joint, "
                  "axis 0 1 0)",
                  "  robot_state_publisher publishes them from the URDF export and the joint states (angles as the "
                  "unit reports them, radians):",
                  "  'lasercal export --format ros2 --out DIR' writes that bring-up (URDF and launch file); or give "
                  "--pan-rad/--tilt-rad for a unit at fixed angles."]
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


def shell_script(cal, transforms, rotation="quat", header_lines=(), cameras=None, notes=()) -> str:
    """A POSIX shell script: one ``ros2 run tf2_ros static_transform_publisher`` line per transform."""
    text = "#!/bin/sh\n" + _comment(header_lines)
    text += _comment(["One static_transform_publisher per fixed transform T_parent_child (maps child points into "
                      "the parent).", *notes])
    for t in transforms:
        argv = ["ros2", "run", "tf2_ros", "static_transform_publisher", *arguments(t, rotation)]
        text += shlex.join(argv) + " &\n"
    return text + "wait\n"


def node_parameters(t: StaticTransform) -> dict:
    """The ``ros__parameters`` of one ``tf2_ros::StaticTransformBroadcasterNode`` (floats, frame ids)."""
    xyz, q = xyz_quat_from_T(t.T_parent_child)
    return {"translation": {"x": float(xyz[0]), "y": float(xyz[1]), "z": float(xyz[2])},
            "rotation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
            "frame_id": t.parent, "child_frame_id": t.child}


def params_yaml(cal, transforms, header_lines=(), cameras=None, notes=()) -> str:
    """ROS 2 parameters file: one entry per ``tf2_ros::StaticTransformBroadcasterNode`` node name."""
    import io

    from ..model.yamlio import _dump_yaml

    data = {t.node: {"ros__parameters": node_parameters(t)} for t in transforms}
    stream = io.StringIO()
    _dump_yaml(data, stream)
    usage = ["Parameters of the composable node tf2_ros::StaticTransformBroadcasterNode, one entry per node name",
             "(the static_transform_publisher executable takes flags only and ignores a parameters file). Run:",
             f"  ros2 launch ./{FILE_NAMES['launch']}            (this file beside it; or params_file:=FILE)",
             "which loads one component per entry into a container (rclcpp_components' component_container).",
             *notes]
    return _comment(header_lines) + _comment(usage) + stream.getvalue()


LAUNCH_TEMPLATE = '''"""Static transforms of the lasercal calibration, as composable
tf2_ros::StaticTransformBroadcasterNode components in one container: one component per entry of the parameters file
(node name: ros__parameters).

    ros2 launch ./static_transforms.launch.py                      # static_transforms.yaml beside this file
    ros2 launch ./static_transforms.launch.py params_file:=FILE    # another parameters file of that layout
"""
#@HEADER@
import os

import yaml
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import ComposableNodeContainer
from launch_ros.descriptions import ComposableNode

PARAMS_FILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'static_transforms.yaml')


def _flat(params, prefix=''):
    """Nested parameters -> {'translation.x': 1.0, ...}: the names the node declares."""
    out = {}
    for key, value in params.items():
        if isinstance(value, dict):
            out.update(_flat(value, prefix + key + '.'))
        else:
            out[prefix + key] = float(value) if isinstance(value, (int, float)) else value
    return out


def _container(context):
    path = LaunchConfiguration('params_file').perform(context)
    with open(path) as f:
        entries = yaml.safe_load(f)
    nodes = [ComposableNode(package='tf2_ros', plugin='tf2_ros::StaticTransformBroadcasterNode', name=name,
                            parameters=[_flat(entry['ros__parameters'])])
             for name, entry in entries.items()]
    return [ComposableNodeContainer(name='lasercal_static_transforms', namespace='', package='rclcpp_components',
                                    executable='component_container', composable_node_descriptions=nodes,
                                    output='screen')]


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=PARAMS_FILE,
                              description='parameters file of tf2_ros::StaticTransformBroadcasterNode entries'),
        OpaqueFunction(function=_container),
    ])
'''


def launch_py(cal, transforms, rotation="quat", header_lines=(), cameras=None, notes=()) -> str:
    """A ROS 2 Python launch file loading the parameters file's entries as composable static broadcasters."""
    del cal, transforms, rotation, cameras  # the launch file reads the transforms from the parameters file
    return LAUNCH_TEMPLATE.replace("#@HEADER@\n", _comment([*header_lines, *notes]))


def render(cal, part: str, *, cameras=None, camera_links=True, rotation="quat", header_lines=(), pan_rad=None,
           tilt_rad=None) -> str:
    """One artefact (``cmd``, ``params`` or ``launch``) as text."""
    transforms = static_transforms(cal, cameras, camera_links, pan_rad, tilt_rad)
    notes = joint_notes(cal, cameras, pan_rad, tilt_rad)
    if part == "cmd":
        return shell_script(cal, transforms, rotation, header_lines, cameras, notes)
    if part == "params":
        return params_yaml(cal, transforms, header_lines, cameras, notes)
    if part == "launch":
        return launch_py(cal, transforms, rotation, header_lines, cameras, notes)
    raise ValueError(f"part={part!r} but expected one of {PARTS}")
