"""Repeatability statistics of per-capture camera poses (ROAZ II Tests 1 and 2).

Pure functions on arrays: a group of captures taken at one commanded pan-tilt position (or of a fixed camera)
gives one camera pose per capture, ``T_body_cam`` (4, 4), each with the covariance of its estimate from the
detection noise alone (6, 6), and optionally the calibration's pose at that capture's angles. Per-axis deviations
follow FORMATS.md (translation ``t - t0`` in metres, rotation ``rotvec(R @ R0^T)`` in radians, body axes, order
x y z roll pitch yaw).

What the spread is made of: ``std^2 = mechanism^2 + estimation^2`` per axis (independent errors). The estimation
part is what repeated captures of a perfectly still camera would scatter by: the mean over the group of each
capture's covariance diagonal. What is left (``sqrt(max(std^2 - est^2, 0))``) is the mechanism's own repeatability.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from ..geometry.pose import AXES, deviation, mean_pose


@dataclass(frozen=True, eq=False)
class GroupStats:
    """Repeatability of one group of captures (one commanded position).

    Attributes
    ----------
    capture_ids : the captures, in order
    pan_rad, tilt_rad : the commanded (or mean reported) position, None for a fixed camera
    T_body_cam_mean : (4, 4) mean pose of the group
    dev_from_mean : (n, 6) per-capture deviation from the group mean
    dev_from_calibration : (n, 6) per-capture deviation from the calibration's pose at that capture's angles,
        or None without a calibration
    std : (6,) sample standard deviation about the group mean (ddof 1)
    mean_from_calibration : (6,) mean deviation from the calibration (a bias of the unit, or the calibration), or
        None
    max_abs : (6,) largest absolute deviation from the group mean
    estimation_std : (6,) spread the estimation noise alone explains: sqrt(mean of the covariance diagonals)
    mechanism_std : (6,) sqrt(max(std^2 - estimation_std^2, 0))
    passed : (6,) bool per axis against ``tolerance`` (std <= tolerance), None without a tolerance
    tolerance : (6,) or None
    """

    capture_ids: tuple
    pan_rad: float | None
    tilt_rad: float | None
    T_body_cam_mean: np.ndarray
    dev_from_mean: np.ndarray
    dev_from_calibration: np.ndarray | None
    std: np.ndarray
    mean_from_calibration: np.ndarray | None
    max_abs: np.ndarray
    estimation_std: np.ndarray
    mechanism_std: np.ndarray
    passed: np.ndarray | None
    tolerance: np.ndarray | None

    @property
    def n(self) -> int:
        return len(self.capture_ids)


def group_stats(capture_ids: Sequence[str], T_body_cam: Sequence[np.ndarray], cov_estimation: Sequence[np.ndarray],
                T_body_cam_calibration: Sequence[np.ndarray] | None = None, tolerance=None,
                pan_rad: float | None = None, tilt_rad: float | None = None) -> GroupStats:
    """Statistics of one group.

    Parameters
    ----------
    capture_ids : n ids
    T_body_cam : n (4, 4) per-capture pose estimates (maps optical-frame points into the body frame)
    cov_estimation : n (6, 6) covariances of those estimates from the detection noise alone (per-axis deviation
        coordinates)
    T_body_cam_calibration : n (4, 4) calibrated poses at each capture's angles, or None
    tolerance : (6,) allowed standard deviation per axis (m, rad), or None
    """
    Ts = np.asarray(T_body_cam, dtype=np.float64)
    C = np.asarray(cov_estimation, dtype=np.float64)
    n = len(capture_ids)
    if Ts.shape != (n, 4, 4):
        raise ValueError(f"T_body_cam.shape={Ts.shape} but expected ({n}, 4, 4)")
    if C.shape != (n, 6, 6):
        raise ValueError(f"cov_estimation.shape={C.shape} but expected ({n}, 6, 6)")
    if n < 2:
        raise ValueError(f"{n} captures in the group; a spread needs at least 2")
    T_mean = mean_pose(Ts)
    d_mean = np.array([deviation(T, T_mean) for T in Ts])
    std = d_mean.std(axis=0, ddof=1)
    est = np.sqrt(np.mean(np.diagonal(C, axis1=1, axis2=2), axis=0))
    mech = np.sqrt(np.maximum(std ** 2 - est ** 2, 0.0))
    d_cal = mean_cal = None
    if T_body_cam_calibration is not None:
        Tc = np.asarray(T_body_cam_calibration, dtype=np.float64)
        if Tc.shape != (n, 4, 4):
            raise ValueError(f"T_body_cam_calibration.shape={Tc.shape} but expected ({n}, 4, 4)")
        d_cal = np.array([deviation(T, T0) for T, T0 in zip(Ts, Tc)])
        mean_cal = d_cal.mean(axis=0)
    tol = passed = None
    if tolerance is not None:
        tol = np.asarray(tolerance, dtype=np.float64).reshape(6)
        passed = std <= tol
    return GroupStats(tuple(capture_ids), pan_rad, tilt_rad, T_mean, d_mean, d_cal, std, mean_cal,
                      np.abs(d_mean).max(axis=0), est, mech, passed, tol)


def group_by_angles(angles: Mapping[str, tuple[float, float] | None], radius_rad: float = 0.005) -> list[list[str]]:
    """Group capture ids by pan-tilt position: captures within ``radius_rad`` (both angles) of a group's first
    capture join it. Commanded angles repeat exactly; reported ones (encoders) scatter by the unit's repeatability.
    Captures without angles (a fixed camera) form one group. Groups keep the captures' order."""
    groups: list[tuple[tuple | None, list[str]]] = []
    for cid, a in angles.items():
        for key, members in groups:
            if (a is None and key is None) or (a is not None and key is not None
                                               and abs(a[0] - key[0]) <= radius_rad
                                               and abs(a[1] - key[1]) <= radius_rad):
                members.append(cid)
                break
        else:
            groups.append((None if a is None else tuple(a), [cid]))
    return [m for _, m in groups]


def stats_dict(g: GroupStats) -> dict:
    """The FORMATS.md group record (JSON-ready); ``per_capture[i].deviation`` is from the group mean,
    ``from_calibration`` from the calibration's pose at that capture's angles."""
    def axes(v):
        return None if v is None else {k: float(x) for k, x in zip(AXES, v)}

    out = {"pan_rad": g.pan_rad, "tilt_rad": g.tilt_rad, "n": g.n, "std": axes(g.std),
           "mean_from_calibration": axes(g.mean_from_calibration), "max_abs": axes(g.max_abs),
           "estimation_std": axes(g.estimation_std), "mechanism_std": axes(g.mechanism_std),
           "tolerance": axes(g.tolerance),
           "pass": None if g.passed is None else {k: bool(x) for k, x in zip(AXES, g.passed)},
           "per_capture": [{"capture": cid, "deviation": axes(g.dev_from_mean[i]),
                            "from_calibration": None if g.dev_from_calibration is None
                            else axes(g.dev_from_calibration[i])} for i, cid in enumerate(g.capture_ids)]}
    return out
