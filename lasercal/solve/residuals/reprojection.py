"""Reprojection residuals: ``L^-1 (uv_pred - uv)`` of a camera's detections, ``L L^T`` each one's 2x2 covariance.

The predicted pixel of target ``p_body`` is ``project(R^T (p_body - t))`` at the camera's pose ``[R, t] = T_body_cam``:

- a fixed camera's pose is its centre pose left-perturbed by the per-axis deviation ``dev`` of its 6 parameters
  (:func:`lasercal.geometry.lie.perturb_rodrigues`): ``d p_cam / d dt = -R^T``, ``d p_cam / d w = R^T [p - t]x J_l(w)``;
- a pan-tilt camera's pose is the chain ``P1 Rz(pan) P3 Ry(tilt) P5`` of its three factors, each right-perturbed
  (:func:`lasercal.solve.covariance.chain_from_params`), at the capture's angles: a right perturbation ``(w, v)`` of
  factor j moves the point in frame j by ``q_j x J_r(w) dw`` and ``-exp(w)^T dv``.
"""

from __future__ import annotations

import cv2
import numpy as np

from ...geometry.camera import CameraModel
from ...geometry.lie import exp_so3, perturb_rodrigues, skew, so3_left_jacobian, so3_right_jacobian
from ..covariance import CHAIN_FREE, E_Y, E_Z, chain_components, chain_from_params, chain_prefixes
from .jacobian import JacobianTriplets, ParameterLayout


def project_batch(camera: CameraModel, points_in_cam: np.ndarray):
    """(n, 3) -> uv (n, 2), d(uv)/d(point) (n, 2, 3).

    Same model and derivatives as ``CameraModel.project_with_jacobian`` but one ``cv2.projectPoints`` call for all
    points (its Jacobian with respect to the translation at a zero pose is d(uv)/d(point)); that method loops in
    Python, ~40x slower for the few hundred points a Jacobian evaluation needs. Points at or behind the camera are
    projected by the same formula (finite values) so that the optimiser can walk back; they are not NaN.
    """
    p = np.array(points_in_cam, dtype=np.float64).reshape(-1, 3)
    z = p[:, 2]
    tiny = np.abs(z) < 1e-6
    p[tiny, 2] = np.where(z[tiny] < 0, -1e-6, 1e-6)
    if len(p) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2, 3))
    zero = np.zeros(3)
    if camera.distortion_model == "equidistant":
        uv, jac = cv2.fisheye.projectPoints(p.reshape(-1, 1, 3), zero, zero, camera.K, camera.dist)
        cols = slice(11, 14)
    else:
        uv, jac = cv2.projectPoints(p.reshape(-1, 1, 3), zero, zero, camera.K, camera.dist)
        cols = slice(3, 6)
    return uv.reshape(-1, 2), jac[:, cols].reshape(-1, 2, 3)


def fixed_camera_terms(camera: CameraModel, T_body_cam0: np.ndarray, dev: np.ndarray, points_body: np.ndarray,
                       W: np.ndarray, uv_obs: np.ndarray):
    """Whitened reprojection residuals of a fixed camera at ``perturb_rodrigues(T_body_cam0, dev)`` and their
    Jacobians.

    Returns ``e`` (n, 2) ``W (uv_pred - uv_obs)``, ``J_dev`` (n, 2, 6) ``d e / d dev`` (translation, then rotation),
    ``J_point`` (n, 2, 3) ``d e / d points_body`` and ``uv_pred`` (n, 2). ``W`` (n, 2, 2) whiteners.
    """
    T = perturb_rodrigues(T_body_cam0, dev)
    R, t = np.ascontiguousarray(T[:3, :3]), T[:3, 3]   # contiguous: the batched products below take the BLAS path
    q = points_body - t
    uv, Juv = project_batch(camera, q @ R)
    J_point = (W @ Juv) @ R.T                       # d e / d p_body (p_cam = R^T (p - t))
    J_dev = np.concatenate([-J_point, J_point @ skew(q) @ so3_left_jacobian(dev[3:])], axis=2)
    e = np.einsum("nij,nj->ni", W, uv - uv_obs)
    return e, J_dev, J_point, uv


class FixedCameraReprojection:
    """The detections of one camera on the body: rows ``rows`` and ``rows + 1`` (n,) of each, its 6 pose columns,
    the 3 columns of each detection's target."""

    def __init__(self, camera: CameraModel, T_body_cam0: np.ndarray, pose_cols: slice, rows: np.ndarray,
                 W: np.ndarray, uv: np.ndarray, targets: np.ndarray, layout: ParameterLayout):
        self.camera, self.T0, self.pose_cols = camera, T_body_cam0, pose_cols
        self.rows, self.W, self.uv, self.targets = rows, W, uv, targets
        self.pose_columns = np.arange(pose_cols.start, pose_cols.stop)
        self.target_columns = layout.target_columns(targets)

    def evaluate(self, x: np.ndarray, targets_body: np.ndarray, res: np.ndarray, jac: JacobianTriplets) -> None:
        e, J_dev, J_point, _ = fixed_camera_terms(self.camera, self.T0, x[self.pose_cols], targets_body[self.targets],
                                                  self.W, self.uv)
        jac.put_blocks(self.rows, self.pose_columns, J_dev)
        jac.put_blocks(self.rows, self.target_columns, J_point)
        res[self.rows] = e[:, 0]
        res[self.rows + 1] = e[:, 1]


class PanTiltReprojection:
    """The detections of the camera on one pan-tilt: rows ``rows`` and ``rows + 1`` (n,) of each, the chain's 14
    columns, the (pan, tilt) columns of each detection's capture, the 3 columns of its target."""

    def __init__(self, camera: CameraModel, chain0, chain_cols: slice, angle_index: np.ndarray, rows: np.ndarray,
                 W: np.ndarray, uv: np.ndarray, targets: np.ndarray, layout: ParameterLayout):
        self.camera, self.chain0, self.chain_cols = camera, chain0, chain_cols
        self.rows, self.W, self.uv, self.targets = rows, W, uv, targets
        self.angle_start = layout.angle_start
        self.captures, self.capture_of = np.unique(angle_index, return_inverse=True)
        self.chain_columns = np.arange(chain_cols.start, chain_cols.stop)
        self.angle_columns = layout.angle_columns(angle_index)
        self.target_columns = layout.target_columns(targets)

    def evaluate(self, x: np.ndarray, targets_body: np.ndarray, res: np.ndarray, jac: JacobianTriplets) -> None:
        s = self.chain_cols
        comps = chain_components(x[s])               # (6, 3) w/v of the three factors
        chain = chain_from_params(self.chain0, x[s])
        a0 = self.angle_start
        pre = np.array([chain_prefixes(chain, *x[a0 + 2 * u:a0 + 2 * u + 2]) for u in self.captures])  # (K, 5, 4, 4)
        P = pre[self.capture_of]                      # (n, 5, 4, 4)
        Rj, tj = P[:, :, :3, :3], P[:, :, :3, 3]
        Rc = Rj[:, 4]
        p_body = targets_body[self.targets]
        q = np.einsum("nkji,nkj->nki", Rj, p_body[:, None, :] - tj)   # (n, 5, 3) point in each prefix frame
        uv, Juv = project_batch(self.camera, q[:, 4])
        WJRc = (self.W @ Juv) @ np.transpose(Rc, (0, 2, 1))            # d e / d p_body
        full = np.zeros((len(self.rows), 2, 18))
        for f, j in enumerate((0, 2, 4)):             # right perturbation (w, v) of factor f, child frame j
            w = comps[2 * f]
            A = WJRc @ Rj[:, j]                       # d e / d(point in body) rotated into frame j
            full[:, :, 6 * f:6 * f + 3] = A @ skew(q[:, j]) @ so3_right_jacobian(w)
            full[:, :, 6 * f + 3:6 * f + 6] = -A @ exp_so3(w).T
        jac.put_blocks(self.rows, self.chain_columns, full[:, :, CHAIN_FREE])
        d_pan = (WJRc @ Rj[:, 1]) @ skew(q[:, 1]) @ E_Z
        d_tilt = (WJRc @ Rj[:, 3]) @ skew(q[:, 3]) @ E_Y
        jac.put_blocks(self.rows, self.angle_columns, np.stack([d_pan, d_tilt], axis=2))
        jac.put_blocks(self.rows, self.target_columns, WJRc)
        e = np.einsum("nij,nj->ni", self.W, uv - self.uv)
        res[self.rows] = e[:, 0]
        res[self.rows + 1] = e[:, 1]
