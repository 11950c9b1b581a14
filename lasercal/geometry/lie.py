"""Rotation and rigid-motion math with its Jacobians: the one home every solver takes it from.

Rotations are 3x3 matrices, rotation vectors ``w`` (3,) in radians (axis times angle) only inside optimisers. The
exponential ``exp_so3(w) = R`` and the logarithm ``log_so3(R) = w`` are the SO(3) maps; lasercal perturbs a rigid
motion by a rotation vector and a translation SEPARATELY (SO(3) x R^3, not the coupled SE(3) exponential), because
that is what the per-axis deviation of ../shared/FORMATS.md means and what its covariances are reported in.

Perturbations
-------------
- LEFT, about the reference frame's axes (the per-axis deviation of FORMATS.md, for ``T_body_cam`` the body axes):
  ``dev = [dx, dy, dz, droll, dpitch, dyaw]``; :func:`perturb` gives ``R = exp(dev[3:]) R0``, ``t = t0 + dev[:3]``;
  :func:`deviation` inverts it: ``[t - t0, log(R R0^T)]``. Order x, y, z, roll, pitch, yaw (REP 103).
- RIGHT, in the child frame of a factor (the pan-tilt chain's factors, :mod:`lasercal.solve.covariance`):
  :func:`T_from_right_perturbation` ``[exp(w), v]``, applied as ``T = T0 @ [exp(w), v]``; :func:`right_deviation`
  inverts it.

Jacobians
---------
``exp(w + dw) = exp(J_l(w) dw) exp(w) = exp(w) exp(J_r(w) dw)`` to first order, with the left Jacobian
:func:`so3_left_jacobian` and the right one :func:`so3_right_jacobian` ``J_r(w) = J_l(-w) = J_l(w)^T``; their
inverses map a small rotation back to a change of the rotation vector. ``skew(a) @ b == cross(a, b)``, so the
derivative of ``R p`` with respect to a left rotation ``dw`` is ``-skew(R p)``.

Whitening
---------
:func:`whitener` ``W = L^-1`` of a covariance ``C = L L^T`` (lower Cholesky factor): ``W^T W = C^-1``, so ``W r`` of a
residual ``r`` with covariance ``C`` has unit covariance and ``|W r|^2`` is its chi2.

Two exponentials, on purpose: scipy's ``Rotation`` (:func:`perturb`, :func:`log_so3`, what the library should use)
and the closed form :func:`exp_so3` (Rodrigues, equal to scipy's to 4.4e-16 per element over 10^4 random vectors),
written out for the inner loops of the joint and power-up solves where scipy's per-call overhead was a quarter of the
solve time (measured). :func:`perturb_rodrigues` is :func:`perturb` with it. They differ in the last bit, so each
call site keeps the one it was written with: results stay identical to the digit.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

SMALL_ANGLE_RAD = 1e-8
"""Below this rotation angle the Jacobians use their second-order Taylor form (the closed form divides by the angle
cubed and loses all digits there)."""


def _T(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _vec(v, n: int, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (n,):
        raise ValueError(f"{name}.shape={a.shape} but expected ({n},)")
    return a


# --- SO(3) ----------------------------------------------------------------------------------------------------------

def skew(v) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices, ``skew(a) @ b == cross(a, b)``."""
    v = np.asarray(v, dtype=np.float64)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def exp_so3(w) -> np.ndarray:
    """(3,) rotation vector, radians -> (3, 3) rotation matrix (Rodrigues' closed form).

    The same as ``Rotation.from_rotvec(w).as_matrix()`` to 4.4e-16, written out because it sits in the inner loop of
    the joint solve, where scipy's per-call overhead (~70 us) was a quarter of the solve time (measured).
    """
    w = np.asarray(w, dtype=np.float64)
    th2 = float(w @ w)
    W = skew(w)
    if th2 < 1e-16:
        return np.eye(3) + W + 0.5 * (W @ W)
    th = np.sqrt(th2)
    return np.eye(3) + np.sin(th) / th * W + (1 - np.cos(th)) / th2 * (W @ W)


def log_so3(R) -> np.ndarray:
    """(3, 3) rotation matrix -> (3,) rotation vector, radians, angle in [0, pi] (scipy's ``as_rotvec``)."""
    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_rotvec()


def so3_left_jacobian(w) -> np.ndarray:
    """(3,) rotation vector -> (3, 3) ``J_l`` with ``exp(w + dw) = exp(J_l dw) exp(w)`` to first order.

    ``J_l = I + (1 - cos th) / th^2 W + (th - sin th) / th^3 W^2``, ``W = skew(w)``, ``th = |w|``. scipy has none.
    Between 1e-8 and about 1e-4 rad, ``1 - cos th`` loses digits (an absolute error of ``J_l`` up to ~2e-9, measured
    in tests/test_geometry.py); kept as it is, since the joint solve's results depend on it to the last digit (at the
    solution, where the covariance is taken, ``th = 0`` and the Taylor branch is exact).
    """
    w = np.asarray(w, dtype=np.float64)
    th = float(np.linalg.norm(w))
    W = skew(w)
    if th < SMALL_ANGLE_RAD:
        return np.eye(3) + 0.5 * W
    return (np.eye(3) + (1 - np.cos(th)) / th ** 2 * W + (th - np.sin(th)) / th ** 3 * (W @ W))


def so3_right_jacobian(w) -> np.ndarray:
    """(3,) rotation vector -> (3, 3) ``J_r = J_l^T`` with ``exp(w + dw) = exp(w) exp(J_r dw)`` to first order."""
    return so3_left_jacobian(w).T


def so3_left_jacobian_inv(w) -> np.ndarray:
    """(3,) rotation vector -> (3, 3) ``J_l^-1``: a small left rotation ``e`` of ``exp(w)`` is the change
    ``dw = J_l^-1 e`` of its rotation vector, ``exp(e) exp(w) = exp(w + J_l^-1 e)``.

    ``J_l^-1 = I - W / 2 + (1 / th^2 - (1 + cos th) / (2 th sin th)) W^2`` (angles below pi).
    """
    w = np.asarray(w, dtype=np.float64)
    th = float(np.linalg.norm(w))
    W = skew(w)
    if th < SMALL_ANGLE_RAD:
        return np.eye(3) - 0.5 * W
    return np.eye(3) - 0.5 * W + (1 / th ** 2 - (1 + np.cos(th)) / (2 * th * np.sin(th))) * (W @ W)


def so3_right_jacobian_inv(w) -> np.ndarray:
    """(3,) rotation vector -> (3, 3) ``J_r^-1 = (J_l^-1)^T``: ``exp(w) exp(e) = exp(w + J_r^-1 e)``."""
    return so3_left_jacobian_inv(w).T


def rotation_about_axis(axis: int, angle_rad: float) -> np.ndarray:
    """(4, 4) rotation by ``angle_rad`` about x (0), y (1) or z (2), in closed form (no scipy call: the pan-tilt
    chain's joints in the inner loops). :func:`lasercal.geometry.pose.rot_z` and friends are the scipy ones."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    T = np.eye(4)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    T[i, i], T[i, j], T[j, i], T[j, j] = c, -s, s, c
    return T


# --- left perturbation: the per-axis deviation of FORMATS.md ---------------------------------------------------------

def deviation(T_body_cam, T_body_cam_ref) -> np.ndarray:
    """Per-axis deviation of an estimate from a reference, both in the body frame (FORMATS.md).

    Returns (6,) ``[x, y, z, roll, pitch, yaw]``: translation ``t - t0`` in metres along the body axes and rotation
    ``rotvec(R @ R0^T)`` in radians about the body axes (REP 103 covariance order).
    """
    T = np.asarray(T_body_cam, dtype=np.float64)
    T0 = np.asarray(T_body_cam_ref, dtype=np.float64)
    rot = log_so3(T[:3, :3] @ T0[:3, :3].T)
    return np.concatenate([T[:3, 3] - T0[:3, 3], rot])


def perturb(T_body_cam, dev) -> np.ndarray:
    """Inverse of :func:`deviation`: the pose whose deviation from ``T_body_cam`` is ``dev`` (6,) (scipy's
    exponential)."""
    T0 = np.asarray(T_body_cam, dtype=np.float64)
    dev = _vec(dev, 6, "deviation")
    R = Rotation.from_rotvec(dev[3:]).as_matrix() @ T0[:3, :3]
    return _T(R, T0[:3, 3] + dev[:3])


def perturb_rodrigues(T_body_cam, dev) -> np.ndarray:
    """:func:`perturb` with the closed-form exponential :func:`exp_so3` (the solvers' inner loops; equal to
    :func:`perturb` up to rounding, a few 1e-16 per rotation element)."""
    T0 = np.asarray(T_body_cam, dtype=np.float64)
    dev = np.asarray(dev, dtype=np.float64)
    return _T(exp_so3(dev[3:]) @ T0[:3, :3], T0[:3, 3] + dev[:3])


# --- right perturbation: a factor moved in its child frame ----------------------------------------------------------

def T_from_right_perturbation(w, v) -> np.ndarray:
    """(3,), (3,) -> (4, 4) ``[exp(w), v]`` (rotation vector, radians; translation, metres), applied on the right:
    ``T = T0 @ T_from_right_perturbation(w, v)`` moves ``T0`` in its child frame."""
    return _T(exp_so3(w), v)


def right_deviation(T, T0) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of the right perturbation: ``(w, v)`` with ``T = T0 @ [exp(w), v]`` (``w = log(R0^T R)`` radians,
    ``v = R0^T (t - t0)`` metres, both in the child frame of ``T0``)."""
    from .pose import invert  # pose imports this module: a call-time import keeps the two free of a cycle

    D = invert(T0) @ np.asarray(T, dtype=np.float64)
    return log_so3(D[:3, :3]), D[:3, 3].copy()


# --- a rigid motion about a pivot ---------------------------------------------------------------------------------

def pivot_motion_jacobian(t_body_x, pivot_body) -> np.ndarray:
    """(6, 6) d(deviation of a pose) / d(small rigid motion ``(v, w)`` of everything about ``pivot_body``).

    A rigid motion ``p -> c + exp(w) (p - c) + v`` (``v`` metres, ``w`` a rotation vector about the body axes,
    radians; ``c = pivot_body`` (3,)) moves a pose whose origin is at ``t_body_x`` (3,) by the per-axis deviation
    ``[v + w x (t - c), w]`` to first order: rows x y z roll pitch yaw, columns v then w. It is how an error of the
    scan registration (a rigid error of every scan target, its covariance taken at the fiducials' centroid) reaches
    a camera pose that was fitted to those targets.
    """
    A = np.eye(6)
    A[:3, 3:] = -skew(_vec(t_body_x, 3, "t_body_x") - _vec(pivot_body, 3, "pivot_body"))
    return A


# --- whitening ------------------------------------------------------------------------------------------------------

def whitener(cov) -> np.ndarray:
    """(..., k, k) covariances -> (..., k, k) ``W = L^-1``, ``L`` the lower Cholesky factor of each: ``W^T W = cov^-1``.

    Raises ``numpy.linalg.LinAlgError`` when a covariance is not positive definite (only its lower triangle is read).
    """
    return np.linalg.inv(np.linalg.cholesky(cov))
