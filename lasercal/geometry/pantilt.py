"""The pan-tilt kinematic chain of FORMATS.md.

``T_body_cam(pan, tilt) = T_body_pan @ Rz(pan) @ T_pan_tilt @ Ry(tilt) @ T_tilt_cam``, with ``pan`` and ``tilt`` in
radians as reported by the unit: the pan axis is the z axis of the pan frame, the tilt axis the y axis of the tilt
frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .lie import rotation_about_axis, skew
from .pose import rot_y, rot_z

CHAIN_FACTORS = ("T_body_pan", "T_pan_tilt", "T_tilt_cam")
CHAIN_COMPONENTS = tuple(f"{factor}.{c}" for factor in CHAIN_FACTORS for c in ("rx", "ry", "rz", "tx", "ty", "tz"))
"""The 18 right-perturbation components of a chain: per factor a rotation vector ``w`` then a translation ``v``, in
the factor's child frame: ``T_factor = T_factor0 @ [exp(w), v]``
(:func:`lasercal.geometry.lie.T_from_right_perturbation`)."""

_E_Y = np.array([0.0, 1.0, 0.0])
_E_Z = np.array([0.0, 0.0, 1.0])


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


def chain_prefixes(chain: PanTiltChain, pan_rad: float, tilt_rad: float) -> np.ndarray:
    """(5, 4, 4) prefix products ``P1 = T_body_pan``, ``P2 = P1 Rz(pan)``, ``P3 = P2 T_pan_tilt``,
    ``P4 = P3 Ry(tilt)``, ``P5 = P4 T_tilt_cam = T_body_cam``."""
    P = np.empty((5, 4, 4))
    P[0] = chain.T_body_pan
    P[1] = P[0] @ rotation_about_axis(2, pan_rad)      # rot_z, without scipy's per-call overhead
    P[2] = P[1] @ chain.T_pan_tilt
    P[3] = P[2] @ rotation_about_axis(1, tilt_rad)     # rot_y
    P[4] = P[3] @ chain.T_tilt_cam
    return P


def chain_pose_jacobian_full(chain: PanTiltChain, pan_rad: float, tilt_rad: float):
    """Derivative of the camera pose of a chain with respect to the 18 :data:`CHAIN_COMPONENTS` and the angles.

    Returns ``(T_body_cam (4, 4), G (6, 18), G_angles (6, 2))``: the per-axis deviation (FORMATS.md; rows x, y, z,
    roll, pitch, yaw about the body axes) of ``T_body_cam(pan, tilt)`` to first order in the right perturbations of
    the three factors (columns in :data:`CHAIN_COMPONENTS` order) and in ``(pan, tilt)`` (radians).
    """
    P = chain_prefixes(chain, pan_rad, tilt_rad)
    T = P[4]
    G = np.zeros((6, 18))

    def block(j):  # right perturbation (eta, u) of prefix j: rows translation then rotation
        R_j = P[j][:3, :3]
        t_S = (np.linalg.inv(P[j]) @ T)[:3, 3]  # translation of S_j = P_j^-1 T
        d_eta = np.vstack([-R_j @ skew(t_S), R_j])
        d_u = np.vstack([R_j, np.zeros((3, 3))])
        return d_eta, d_u

    for k, j in enumerate((0, 2, 4)):
        d_eta, d_u = block(j)
        G[:, 6 * k:6 * k + 3] = d_eta
        G[:, 6 * k + 3:6 * k + 6] = d_u
    G_angles = np.column_stack([block(1)[0] @ _E_Z, block(3)[0] @ _E_Y])
    return T, G, G_angles
