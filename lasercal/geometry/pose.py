"""Rigid poses as 4x4 float64 matrices.

Convention (../shared/FORMATS.md): ``T_a_b`` maps points expressed in frame b into frame a, ``p_a = T_a_b @ p_b``;
compose with matching inner letters, ``T_a_c = T_a_b @ T_b_c``. Rotations are handled by scipy's ``Rotation``;
quaternions carry their order in the name (``quat_xyzw`` is ROS order, ``quat_wxyz`` is E57 order); Euler angles
appear only as URDF ``rpy_rad`` (fixed axes x, then y, then z: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``).

The per-axis deviation (``deviation``, ``perturb``) and ``skew`` are defined in :mod:`lasercal.geometry.lie` with the
rest of the rotation math and its Jacobians, and importable from here too.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from .lie import deviation, perturb, skew  # noqa: F401  (defined with the rest of the rotation math in lie.py)

AXES = ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad")
"""Names of the six per-axis deviation components, in REP 103 covariance order."""


def _vec(v, n: int, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (n,):
        raise ValueError(f"{name}.shape={a.shape} but expected ({n},)")
    return a


def check_T(T) -> np.ndarray:
    """Return ``T`` as a (4, 4) float64 array, raising ``ValueError`` if it is not a rigid transform."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T.shape={T.shape} but expected (4, 4)")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("T[:3, :3] is not a rotation matrix")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError("T[3] must be [0, 0, 0, 1]")
    return T


def T_from_R_t(R, t) -> np.ndarray:
    """(3, 3) rotation and (3,) translation -> (4, 4) transform."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = _vec(t, 3, "t")
    return T


def invert(T_a_b) -> np.ndarray:
    """``T_b_a`` from ``T_a_b`` (closed form, exact for rigid transforms)."""
    T_a_b = np.asarray(T_a_b, dtype=np.float64)
    R = T_a_b[:3, :3]
    T_b_a = np.eye(4)
    T_b_a[:3, :3] = R.T
    T_b_a[:3, 3] = -R.T @ T_a_b[:3, 3]
    return T_b_a


def transform_points(T_a_b, points_in_b) -> np.ndarray:
    """Map (N, 3) points from frame b into frame a."""
    T_a_b = np.asarray(T_a_b, dtype=np.float64)
    p = np.asarray(points_in_b, dtype=np.float64)
    return p @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def inverse_transform_points(T_a_b, points_in_a) -> np.ndarray:
    """Map (N, 3) points from frame a into frame b, ``R^T (p_a - t)``, without forming ``T_b_a`` (e.g.
    ``points_in_cam = inverse_transform_points(T_body_cam, points_in_body)``)."""
    T_a_b = np.asarray(T_a_b)
    return (points_in_a - T_a_b[:3, 3]) @ T_a_b[:3, :3]


# --- quaternions -------------------------------------------------------------------------------------------------

def canonical_quat_xyzw(quat_xyzw) -> np.ndarray:
    """Unit quaternion (x, y, z, w) with w >= 0 (the file convention of FORMATS.md)."""
    q = _vec(quat_xyzw, 4, "quat_xyzw")
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"quat_xyzw={q.tolist()} has zero or invalid norm")
    q = q / n
    if q[3] < 0 or (q[3] == 0 and q[np.flatnonzero(q)[0]] < 0):
        q = -q
    return q


def T_from_xyz_quat(xyz_m, quat_xyzw) -> np.ndarray:
    """``{xyz_m, quat_xyzw}`` (ROS order) -> (4, 4). The quaternion is normalised."""
    q = canonical_quat_xyzw(quat_xyzw)
    return T_from_R_t(Rotation.from_quat(q).as_matrix(), xyz_m)


def xyz_quat_from_T(T) -> tuple[np.ndarray, np.ndarray]:
    """(4, 4) -> ``(xyz_m (3,), quat_xyzw (4,))`` with ``qw >= 0``."""
    T = np.asarray(T, dtype=np.float64)
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    return T[:3, 3].copy(), canonical_quat_xyzw(q)


def quat_xyzw_from_wxyz(quat_wxyz) -> np.ndarray:
    """E57 order (w, x, y, z) -> ROS order (x, y, z, w)."""
    w, x, y, z = _vec(quat_wxyz, 4, "quat_wxyz")
    return np.array([x, y, z, w])


def quat_wxyz_from_xyzw(quat_xyzw) -> np.ndarray:
    """ROS order (x, y, z, w) -> E57 order (w, x, y, z)."""
    x, y, z, w = _vec(quat_xyzw, 4, "quat_xyzw")
    return np.array([w, x, y, z])


# --- URDF roll-pitch-yaw -----------------------------------------------------------------------------------------

def R_from_rpy(rpy_rad) -> np.ndarray:
    """URDF fixed-axis roll, pitch, yaw -> rotation ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    return Rotation.from_euler("xyz", _vec(rpy_rad, 3, "rpy_rad")).as_matrix()


def rpy_from_R(R) -> np.ndarray:
    """Rotation -> URDF ``[roll, pitch, yaw]`` (pitch in [-pi/2, pi/2])."""
    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_euler("xyz")


def T_from_xyz_rpy(xyz_m, rpy_rad) -> np.ndarray:
    """URDF ``<origin xyz rpy>`` -> (4, 4)."""
    return T_from_R_t(R_from_rpy(rpy_rad), xyz_m)


def xyz_rpy_from_T(T) -> tuple[np.ndarray, np.ndarray]:
    """(4, 4) -> URDF ``(xyz_m, rpy_rad)``."""
    T = np.asarray(T, dtype=np.float64)
    return T[:3, 3].copy(), rpy_from_R(T[:3, :3])


# --- rotation vectors (optimiser parameters) ---------------------------------------------------------------------

def T_from_rt(rt) -> np.ndarray:
    """(6,) ``[rx, ry, rz, tx, ty, tz]`` (rotation vector then translation, mrcal's ``rt``) -> (4, 4)."""
    rt = _vec(rt, 6, "rt")
    return T_from_R_t(Rotation.from_rotvec(rt[:3]).as_matrix(), rt[3:])


def rt_from_T(T) -> np.ndarray:
    """(4, 4) -> (6,) ``[rx, ry, rz, tx, ty, tz]``."""
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]])


def rot_x(angle_rad: float) -> np.ndarray:
    """(4, 4) rotation about x."""
    return T_from_R_t(Rotation.from_rotvec([angle_rad, 0, 0]).as_matrix(), np.zeros(3))


def rot_y(angle_rad: float) -> np.ndarray:
    """(4, 4) rotation about y."""
    return T_from_R_t(Rotation.from_rotvec([0, angle_rad, 0]).as_matrix(), np.zeros(3))


def rot_z(angle_rad: float) -> np.ndarray:
    """(4, 4) rotation about z."""
    return T_from_R_t(Rotation.from_rotvec([0, 0, angle_rad]).as_matrix(), np.zeros(3))


# --- per-axis deviation (``deviation`` and ``perturb`` are in lie.py, imported above) --------------------------------

def deviation_dict(dev) -> dict[str, float]:
    """(6,) deviation or sigma -> ``{x_m, y_m, z_m, roll_rad, pitch_rad, yaw_rad}``."""
    dev = _vec(dev, 6, "deviation")
    return {k: float(v) for k, v in zip(AXES, dev)}


def deviation_from_dict(d: Mapping[str, float]) -> np.ndarray:
    """``{x_m, ..., yaw_rad}`` -> (6,)."""
    return np.array([float(d[k]) for k in AXES])


# --- file form -------------------------------------------------------------------------------------------------------

def pose_dict(T, **extra) -> dict:
    """(4, 4) -> ``{xyz_m: [...], quat_xyzw: [...]}`` (plain floats, qw >= 0), plus any extra keys."""
    xyz, q = xyz_quat_from_T(T)
    out = {"xyz_m": [float(v) for v in xyz], "quat_xyzw": [float(v) for v in q]}
    out.update(extra)
    return out


def T_from_pose_dict(d: Mapping) -> np.ndarray:
    """``{xyz_m, quat_xyzw}`` or ``{xyz_m, rpy_rad}`` -> (4, 4). No validation beyond shapes (see lasercal.model)."""
    if "quat_xyzw" in d:
        return T_from_xyz_quat(d["xyz_m"], d["quat_xyzw"])
    if "rpy_rad" in d:
        return T_from_xyz_rpy(d["xyz_m"], d["rpy_rad"])
    raise ValueError("pose needs 'xyz_m' and either 'quat_xyzw' or 'rpy_rad'")


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``T_world_cam`` of an optical camera (z forward, x right, y down) at ``eye`` looking at ``target``."""
    eye = _vec(eye, 3, "eye")
    z = _vec(target, 3, "target") - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, _vec(up, 3, "up"))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to 'up'")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return T_from_R_t(np.column_stack([x, y, z]), eye)


def mean_pose(Ts: Sequence[np.ndarray]) -> np.ndarray:
    """Chordal mean of poses (rotation mean by scipy, translation mean)."""
    Ts = np.asarray(Ts, dtype=np.float64)
    R = Rotation.from_matrix(Ts[:, :3, :3]).mean().as_matrix()
    return T_from_R_t(R, Ts[:, :3, 3].mean(axis=0))
