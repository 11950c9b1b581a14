"""Covariance of the joint solve and its propagation to camera poses.

The joint solve (:mod:`lasercal.solve.joint`) whitens every residual by the sigma of its input, so the covariance of
its parameters is ``(J^T J)^-1`` at the solution (Gauss-Newton / Cramer-Rao form). This module holds that matrix,
the parametrisation of a pan-tilt chain it refers to, and the Jacobians that carry it to a camera pose:

- a fixed camera's pose is parametrised directly in per-axis deviation coordinates (FORMATS.md): ``[dx, dy, dz]``
  added to the body-frame translation and ``[droll, dpitch, dyaw] = rotvec(R R0^T)`` about the body axes. Its 6x6
  block IS the covariance of the per-axis deviation, in the order x, y, z, roll, pitch, yaw.
- a pan-tilt chain ``T_body_pan @ Rz(pan) @ T_pan_tilt @ Ry(tilt) @ T_tilt_cam`` is parametrised by right
  perturbations of its three factors, ``T_body_pan = T_body_pan0 @ [exp(w_pan), v_pan]`` (a rotation vector
  ``w`` and a translation ``v`` in the factor's child frame), likewise for ``T_pan_tilt`` (tilt frame) and
  ``T_tilt_cam`` (optical frame): 18 components, of which 4 are gauge freedoms that no observation can see:

  1. ``w_pan.z``  rotating the pan frame about its own z (the pan axis) is the same as a constant pan zero offset:
     ``T_body_pan Rz(a) Rz(pan) Rz(-a) T_pan_tilt == T_body_pan Rz(pan) T_pan_tilt``;
  2. ``v_pan.z``  sliding the pan frame along the pan axis (``Tz(d)`` commutes with ``Rz(pan)``);
  3. ``w_tilt.y`` rotating the tilt frame about its own y (the tilt axis), a constant tilt zero offset;
  4. ``v_tilt.y`` sliding the tilt frame along the tilt axis.

  These four are fixed at their initial (nominal) values: the pan and tilt frames keep the nominal origin along
  their axis and the nominal zero about it, and the zero offsets of the unit are absorbed by the free components of
  the next factor. The remaining 14 (:data:`CHAIN_FREE`) are the identifiable parameters of a two-revolute chain
  (4 per revolute axis + 6, the count of Hayati and Mooring). Only poses derived from the chain are meaningful
  (``T_body_cam`` at given angles); the individual factors depend on this gauge choice, so compare chains by the
  poses they give, never factor by factor.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..geometry.lie import T_from_right_perturbation
from ..geometry.pantilt import (CHAIN_COMPONENTS, PanTiltChain, chain_pose_jacobian_full,  # noqa: F401
                                chain_prefixes)

CHAIN_GAUGE = (2, 5, 7, 10)
"""Indices into :data:`CHAIN_COMPONENTS` held fixed: T_body_pan.rz, T_body_pan.tz, T_pan_tilt.ry, T_pan_tilt.ty."""

CHAIN_FREE = np.array([i for i in range(18) if i not in CHAIN_GAUGE])
"""Indices into :data:`CHAIN_COMPONENTS` of the 14 free chain parameters, in parameter-vector order."""

E_Y = np.array([0.0, 1.0, 0.0])
E_Z = np.array([0.0, 0.0, 1.0])

def chain_components(params14) -> np.ndarray:
    """(14,) free chain parameters -> (6, 3) ``[w_pan, v_pan, w_tilt, v_tilt, w_cam, v_cam]`` (gauge ones zero)."""
    full = np.zeros(18)
    full[CHAIN_FREE] = np.asarray(params14, dtype=np.float64)
    return full.reshape(6, 3)


def chain_from_params(chain0: PanTiltChain, params14) -> PanTiltChain:
    """The chain ``chain0`` with each factor right-perturbed by the free parameters (see the module docstring)."""
    c = chain_components(params14)
    return PanTiltChain(chain0.T_body_pan @ T_from_right_perturbation(c[0], c[1]),
                        chain0.T_pan_tilt @ T_from_right_perturbation(c[2], c[3]),
                        chain0.T_tilt_cam @ T_from_right_perturbation(c[4], c[5]))


def chain_pose_jacobian(chain: PanTiltChain, pan_rad: float, tilt_rad: float):
    """Derivative of the camera pose of a chain with respect to its free parameters and the joint angles.

    Returns ``(T_body_cam (4, 4), G_chain (6, 14), G_angles (6, 2))``: the per-axis deviation
    ``deviation(T(params), T(0))`` (order x, y, z, roll, pitch, yaw) to first order in the 14 free parameters of
    :func:`chain_from_params` around ``chain`` and in ``(pan, tilt)``
    (:func:`lasercal.geometry.pantilt.chain_pose_jacobian_full`, restricted to :data:`CHAIN_FREE`).
    """
    T, G, G_angles = chain_pose_jacobian_full(chain, pan_rad, tilt_rad)
    return T, G[:, CHAIN_FREE], G_angles


def covariance_from_jacobian(J, rcond: float = 1e-12):
    """``(J^T J)^-1`` of a whitened Jacobian (m, n), dense or sparse.

    Returns ``(cov (n, n), information (n, n), rank, eigenvalues)``. The information matrix is scaled to unit
    diagonal (so metres and radians do not set the conditioning) and inverted through its eigen-decomposition; a
    rank-deficient problem (eigenvalue below ``rcond`` times the largest) gets the pseudo-inverse and its
    ``rank`` tells. ``J^T J`` rather than an SVD of J: n x n instead of m x n, a few hundred parameters.
    """
    info = J.T @ J
    info = info.toarray() if hasattr(info, "toarray") else np.asarray(info, dtype=np.float64)
    d = np.sqrt(np.diag(info))
    d = np.where(d > 0, d, 1.0)
    lam, V = np.linalg.eigh(info / np.outer(d, d))
    keep = lam > rcond * max(lam.max(initial=0.0), 1e-300)
    inv = np.where(keep, 1.0 / np.where(keep, lam, 1.0), 0.0)
    cov = (V * inv) @ V.T / np.outer(d, d)
    return 0.5 * (cov + cov.T), info, int(keep.sum()), lam


def sigma6(cov6) -> np.ndarray:
    """(6, 6) -> (6,) standard deviations."""
    return np.sqrt(np.clip(np.diag(np.asarray(cov6)), 0.0, None))


@dataclass(frozen=True, eq=False)
class ParameterCovariance:
    """The covariance of the joint parameters, with what is needed to propagate it to any camera pose.

    Attributes
    ----------
    matrix : (n, n) covariance of the parameter vector (local coordinates at the estimate; units m and rad)
    information : (n, n) ``J^T J`` of the whitened problem (its inverse is ``matrix`` up to ``scale``)
    blocks : name -> slice into the parameter vector. Names: ``camera/NAME`` (fixed camera, 6: dx dy dz droll
        dpitch dyaw), ``chain/PTU`` (14, :data:`CHAIN_FREE`), ``angles/CAPTURE/PTU`` (2: pan, tilt),
        ``targets`` (3 N: x y z of each target in the body frame)
    mounts : camera -> "body" or a pan-tilt name
    poses : fixed camera -> T_body_cam (4, 4) at which the covariance is taken
    chains : pan-tilt -> PanTiltChain at which the covariance is taken
    angles : capture -> pan-tilt -> (pan, tilt) estimates, radians in the unit's reported scale
    rank : numerical rank of J (n when every parameter is determined)
    scale : factor applied to ``(J^T J)^-1`` (1, or the reduced chi2 when asked for)
    """

    matrix: np.ndarray
    information: np.ndarray
    blocks: dict
    mounts: dict
    poses: dict
    chains: dict
    angles: dict
    rank: int
    scale: float = 1.0
    angle_sigma_rad: dict = field(default_factory=dict)

    @property
    def n_params(self) -> int:
        return int(self.matrix.shape[0])

    def block(self, *names: str) -> np.ndarray:
        """Joint covariance of the named blocks, in the order given."""
        idx = np.concatenate([np.arange(self.n_params)[self.blocks[n]] for n in names])
        return self.matrix[np.ix_(idx, idx)]

    def target_cov(self) -> np.ndarray:
        """(N, 3, 3) marginal covariance of each refined target position (body frame, m^2)."""
        s = self.blocks["targets"]
        C = self.matrix[s, s]
        n = C.shape[0] // 3
        return np.array([C[3 * i:3 * i + 3, 3 * i:3 * i + 3] for i in range(n)])

    def pose_cov(self, camera: str, pan_rad: float | None = None, tilt_rad: float | None = None,
                 include_angle_noise: bool = False):
        """``(T_body_cam (4, 4), cov6 (6, 6))`` of a camera, per-axis deviation order x y z roll pitch yaw.

        A fixed camera ignores the angles. A pan-tilt camera needs ``pan_rad`` and ``tilt_rad`` (as the unit reports
        them; any angles, captured or not): the chain's covariance is propagated through
        ``T_body_pan @ Rz(pan) @ T_pan_tilt @ Ry(tilt) @ T_tilt_cam``. This is the uncertainty of the MODEL at those
        angles, what a comparison with the true chain at the same angles sees. ``include_angle_noise`` adds the
        unit's own angle noise (``angle_sigma_rad``: encoder noise, or the per-move repeatability without pose
        return): the uncertainty of the true pose after a future move reported as (pan, tilt).
        """
        mount = self.mounts[camera]
        if mount == "body":
            return self.poses[camera].copy(), self.block(f"camera/{camera}")
        if pan_rad is None or tilt_rad is None:
            raise ValueError(f"camera {camera!r} is on pan-tilt {mount!r}: pose_cov needs pan_rad and tilt_rad")
        T, G, G_angles = chain_pose_jacobian(self.chains[mount], float(pan_rad), float(tilt_rad))
        cov = G @ self.block(f"chain/{mount}") @ G.T
        if include_angle_noise:
            s = float(self.angle_sigma_rad.get(mount, 0.0))
            cov = cov + s ** 2 * (G_angles @ G_angles.T)
        return T, 0.5 * (cov + cov.T)

    def capture_pose_cov(self, camera: str, capture: str):
        """``(T_body_cam, cov6)`` of the JOINT estimate of a camera at one capture (chain at the capture's estimated
        angles, with the covariance of both the chain and those angles)."""
        mount = self.mounts[camera]
        if mount == "body":
            return self.pose_cov(camera)
        pan, tilt = self.angles[capture][mount]
        T, G, G_angles = chain_pose_jacobian(self.chains[mount], pan, tilt)
        GG = np.hstack([G, G_angles])
        cov = GG @ self.block(f"chain/{mount}", f"angles/{capture}/{mount}") @ GG.T
        return T, 0.5 * (cov + cov.T)
