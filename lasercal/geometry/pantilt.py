"""The pan-tilt kinematic chain of FORMATS.md.

``T_body_cam(pan, tilt) = T_body_pan @ Rz(pan) @ T_pan_tilt @ Ry(tilt) @ T_tilt_cam``, with ``pan`` and ``tilt`` in
radians as reported by the unit: the pan axis is the z axis of the pan frame, the tilt axis the y axis of the tilt
frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .pose import rot_y, rot_z


@dataclass(frozen=True)
class PanTiltChain:
    """The three fixed transforms of a pan-tilt unit carrying one camera.

    T_body_pan : (4, 4) maps pan-frame points into the body frame (at pan = 0)
    T_pan_tilt : (4, 4) maps tilt-frame points into the pan frame (at tilt = 0)
    T_tilt_cam : (4, 4) maps optical-frame points of the camera into the tilt frame
    """

    T_body_pan: np.ndarray
    T_pan_tilt: np.ndarray
    T_tilt_cam: np.ndarray

    def __post_init__(self):
        for name in ("T_body_pan", "T_pan_tilt", "T_tilt_cam"):
            T = np.asarray(getattr(self, name), dtype=np.float64)
            if T.shape != (4, 4):
                raise ValueError(f"{name}.shape={T.shape} but expected (4, 4)")
            object.__setattr__(self, name, T)

    def T_body_cam(self, pan_rad: float, tilt_rad: float) -> np.ndarray:
        """(4, 4) camera pose in the body frame at the given joint angles (radians)."""
        return T_body_cam(self.T_body_pan, self.T_pan_tilt, self.T_tilt_cam, pan_rad, tilt_rad)


def T_body_cam(T_body_pan, T_pan_tilt, T_tilt_cam, pan_rad: float, tilt_rad: float) -> np.ndarray:
    """Evaluate the chain ``T_body_pan @ Rz(pan) @ T_pan_tilt @ Ry(tilt) @ T_tilt_cam``."""
    return (np.asarray(T_body_pan, dtype=np.float64) @ rot_z(pan_rad) @ np.asarray(T_pan_tilt, dtype=np.float64)
            @ rot_y(tilt_rad) @ np.asarray(T_tilt_cam, dtype=np.float64))
