"""ROS 2 bring-up of a calibration: the URDF and a Python launch file that starts robot_state_publisher with it.

``lasercal export CAL --format ros2 --out DIR`` writes::

    DIR/<robot>.urdf          the URDF export (:mod:`lasercal.export.urdf`): every calibrated frame, the pan-tilt
                              joints revolute (pan about 0 0 1, tilt about 0 1 0, positions = reported angles)
    DIR/bringup.launch.py     robot_state_publisher (robot_description = that URDF), and a joint state source

    ros2 launch DIR/bringup.launch.py                               # pan-tilt joints held at the fixed angles
    ros2 launch DIR/bringup.launch.py ptu_pan_rad:=0.3 ptu_tilt_rad:=-0.1
    ros2 launch DIR/bringup.launch.py use_ptu_driver:=true          # the PTU driver publishes /joint_states

robot_state_publisher publishes the fixed joints on /tf_static and the pan-tilt joints on /tf from
``sensor_msgs/JointState`` messages on ``/joint_states``. Without a driver, joint_state_publisher publishes them at
fixed angles (its ``zeros.<joint>`` parameters, the launch arguments ``<ptu>_pan_rad`` / ``<ptu>_tilt_rad``, default
the export's ``--pan-rad`` / ``--tilt-rad`` or 0). With ``use_ptu_driver:=true`` it is not started: the PTU driver
must publish ``/joint_states`` with the names ``<ptu>_pan_joint`` and ``<ptu>_tilt_joint`` and the positions as the
unit reports them, in radians (the calibration's chain takes the reported angles; its zero offsets are in the chain).
A driver that uses other joint names or another topic is adapted with a remapping or a relay; a driver that
publishes its own tf for the head must not run beside this (two parents for one frame).
"""

from __future__ import annotations

import re

from . import num, pan_link, select_cameras

LAUNCH_NAME = "bringup.launch.py"

LAUNCH_TEMPLATE = '''"""ROS 2 bring-up of the lasercal calibration of robot @ROBOT@: robot_state_publisher with
@URDF@ (beside this file) and, unless use_ptu_driver:=true, joint_state_publisher holding the pan-tilt joints at
fixed angles.

    ros2 launch ./bringup.launch.py
    ros2 launch ./bringup.launch.py @EXAMPLE@
    ros2 launch ./bringup.launch.py use_ptu_driver:=true

With use_ptu_driver:=true the PTU driver publishes sensor_msgs/JointState on /joint_states with the names
@JOINT_NAMES@ and the positions as the unit reports them (radians).
"""
#@HEADER@
import os

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import UnlessCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

URDF_FILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), @URDF_LITERAL@)
JOINT_ANGLES = @JOINT_ANGLES@
"""joint name -> (launch argument, default angle in radians as the unit reports it)"""


def generate_launch_description():
    with open(URDF_FILE) as f:
        robot_description = f.read()
    arguments = [DeclareLaunchArgument('use_ptu_driver', default_value='false',
                                       description='true: the PTU driver publishes /joint_states')]
    arguments += [DeclareLaunchArgument(arg, default_value=repr(angle),
                                        description=f'{joint} position, radians as the unit reports it')
                  for joint, (arg, angle) in JOINT_ANGLES.items()]
    robot_state_publisher = Node(
        package='robot_state_publisher', executable='robot_state_publisher', name='robot_state_publisher',
        output='screen', parameters=[{'robot_description': ParameterValue(robot_description, value_type=str)}])
    actions = arguments + [robot_state_publisher]
    if JOINT_ANGLES:
        actions.append(Node(
            package='joint_state_publisher', executable='joint_state_publisher', name='joint_state_publisher',
            output='screen', arguments=[URDF_FILE],
            parameters=[{f'zeros.{joint}': ParameterValue(LaunchConfiguration(arg), value_type=float)
                         for joint, (arg, _) in JOINT_ANGLES.items()}],
            condition=UnlessCondition(LaunchConfiguration('use_ptu_driver'))))
    return LaunchDescription(actions)
'''


def urdf_name(cal) -> str:
    """File name of the URDF in the bring-up folder: ``<robot>.urdf`` (``robot.urdf`` for an unusual name)."""
    return f"{cal.robot}.urdf" if re.fullmatch(r"[A-Za-z0-9_.-]+", cal.robot) else "robot.urdf"


def joint_angles(cal, cameras=None, pan_rad: float = 0.0, tilt_rad: float = 0.0) -> dict[str, tuple[str, float]]:
    """``{joint: (launch argument, default angle)}`` of the pan-tilt joints of the exported cameras."""
    out = {}
    for cam in select_cameras(cal, cameras):
        ptu = cal.cameras[cam].mount
        if ptu != "body":
            out[f"{ptu}_pan_joint"] = (f"{ptu}_pan_rad", float(pan_rad))
            out[f"{ptu}_tilt_joint"] = (f"{ptu}_tilt_rad", float(tilt_rad))
    return out


def launch_py(cal, cameras=None, pan_rad: float = 0.0, tilt_rad: float = 0.0, header_lines=()) -> str:
    """The bring-up launch file (see the module docstring)."""
    angles = joint_angles(cal, cameras, pan_rad, tilt_rad)
    example = " ".join(f"{arg}:=0.1" for arg, _ in angles.values()) or "(no pan-tilt joints)"
    header = "".join(f"# {line}\n" for line in header_lines)
    if angles:
        ptus = sorted({j.rsplit("_", 2)[0] for j in angles})
        header += "".join(f"# joints of '{p}' drive {pan_link(p)} and the links below it\n" for p in ptus)
    literal = "{" + ", ".join(f"{j!r}: ({a!r}, {num(v)})" for j, (a, v) in angles.items()) + "}"
    text = LAUNCH_TEMPLATE
    for key, value in (("@ROBOT@", cal.robot), ("@URDF@", urdf_name(cal)), ("@URDF_LITERAL@", repr(urdf_name(cal))),
                       ("@EXAMPLE@", example), ("@JOINT_NAMES@", ", ".join(angles) or "(none)"),
                       ("@JOINT_ANGLES@", literal)):
        text = text.replace(key, value)
    return text.replace("#@HEADER@\n", header)
