"""The data model: typed, validated records of the files in FORMATS.md, strict readers and atomic writers.

Every loader validates at the boundary and raises :class:`lasercal.errors.ValidationError` / ``InputError`` naming
the file, the dotted key and the fix. Writers are atomic (temp file + fsync + rename).
"""

from .calibration import (CameraResult, CaptureResult, Calibration, calibration_from_dict, load_calibration,
                          write_calibration)
from .details import DETAILS_NAME, CalibrationDetails, load_details, write_details
from .intrinsics import camera_from_info, load_camera_info, write_camera_info
from .robot import CameraSpec, Fiducial, PanTiltSpec, Radiometry, Robot, load_robot, robot_from_dict
from .session import SCAN_EXTENSIONS, Capture, Session, load_session, session_from_dict, write_session
from .targets import TargetSpec, parse_target_spec
from .yamlio import (Fields, pose_field, read_pose, read_yaml, require_finite, write_bytes_atomic, write_json_atomic,
                     write_yaml_atomic)

__all__ = [
    "Calibration", "calibration_from_dict", "CalibrationDetails", "camera_from_info", "CameraResult", "CameraSpec",
    "Capture", "CaptureResult", "DETAILS_NAME", "Fiducial", "Fields", "load_calibration", "load_camera_info",
    "load_details", "load_robot", "load_session", "PanTiltSpec", "Radiometry", "parse_target_spec", "pose_field",
    "read_pose", "read_yaml", "require_finite", "Robot", "robot_from_dict", "SCAN_EXTENSIONS", "Session",
    "session_from_dict", "TargetSpec", "write_bytes_atomic", "write_calibration", "write_camera_info", "write_details",
    "write_json_atomic", "write_session", "write_yaml_atomic",
]
