"""Pure math: poses (``T_a_b``), camera models, the pan-tilt chain. No files, no printing."""

from .camera import CameraModel, project_points
from .pantilt import PanTiltChain
from .pose import (AXES, T_from_pose_dict, T_from_R_t, T_from_rt, T_from_xyz_quat, T_from_xyz_rpy, deviation,
                   deviation_dict, invert, pose_dict, rt_from_T, transform_points, xyz_quat_from_T, xyz_rpy_from_T)

__all__ = ["AXES", "CameraModel", "PanTiltChain", "T_from_R_t", "T_from_pose_dict", "T_from_rt", "T_from_xyz_quat",
           "T_from_xyz_rpy", "deviation", "deviation_dict", "invert", "pose_dict", "project_points", "rt_from_T",
           "transform_points", "xyz_quat_from_T", "xyz_rpy_from_T"]
