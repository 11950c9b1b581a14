"""Pure math: poses (``T_a_b``), rotation math with its Jacobians, camera models, the pan-tilt chain. No files, no
printing.

- :mod:`~lasercal.geometry.pose`: 4x4 poses, their conversions (quaternions, URDF rpy, ``rt``), the file form;
- :mod:`~lasercal.geometry.lie`: SO(3) exp/log, left/right Jacobians, the per-axis deviation (left perturbation) and
  the right perturbation, ``skew``, whitening: what every solver uses;
- :mod:`~lasercal.geometry.camera`: ``CameraModel`` (camera_info, project / unproject through OpenCV);
- :mod:`~lasercal.geometry.pantilt`: the pan-tilt chain of FORMATS.md.
"""

from .camera import CameraModel, project_points
from .lie import (exp_so3, log_so3, perturb_rodrigues, right_deviation, skew, so3_left_jacobian,
                  so3_left_jacobian_inv, so3_right_jacobian, so3_right_jacobian_inv, T_from_right_perturbation,
                  whitener)
from .pantilt import PanTiltChain
from .pose import (AXES, T_from_pose_dict, T_from_R_t, T_from_rt, T_from_xyz_quat, T_from_xyz_rpy, deviation,
                   deviation_dict, invert, inverse_transform_points, perturb, pose_dict, rt_from_T, transform_points,
                   xyz_quat_from_T, xyz_rpy_from_T)

__all__ = ["AXES", "CameraModel", "PanTiltChain", "T_from_R_t", "T_from_pose_dict", "T_from_right_perturbation",
           "T_from_rt", "T_from_xyz_quat", "T_from_xyz_rpy", "deviation", "deviation_dict", "exp_so3", "invert",
           "inverse_transform_points", "log_so3", "perturb", "perturb_rodrigues", "pose_dict", "project_points",
           "right_deviation", "rt_from_T", "skew", "so3_left_jacobian", "so3_left_jacobian_inv", "so3_right_jacobian",
           "so3_right_jacobian_inv", "transform_points", "whitener", "xyz_quat_from_T", "xyz_rpy_from_T"]
