"""Per-capture camera pose from 3D targets in the body frame and their pixels (PnP), with an honest covariance.

Robust start by pycolmap's LO-RANSAC P3P (``pycolmap.estimate_and_refine_absolute_pose``) on undistorted pixels of a
pinhole camera with the same ``K``: ``CameraModel.unproject`` inverts the lens model exactly (to 1e-12 px), so the
minimal solver sees the true bearing geometry for every distortion model lasercal reads. The final fit is a weighted
Gauss-Newton (``scipy.optimize.least_squares``) in distorted pixels through ``CameraModel.project_with_jacobian``:
pycolmap's refiner cannot weight each point by its own 2x2 pixel covariance (nor propagate the scan's 3x3 point
covariance), and the covariance must be ``(J^T W J)^-1`` of exactly that weighted problem.

The pose parameters are the per-axis deviation of FORMATS.md, applied on the left by :func:`lasercal.geometry.lie.
perturb`: ``[x, y, z]`` translation along the body axes (metres), ``[roll, pitch, yaw]`` rotation about the body
axes (radians). The covariance and sigma are in that parametrisation and order.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pycolmap
from scipy.optimize import least_squares

from ..errors import DegenerateError
from ..geometry.camera import CameraModel
from ..geometry.lie import perturb, skew, whitener
from ..geometry.pose import invert, inverse_transform_points

DEFAULT_THRESHOLD_PX = 2.0
"""Inlier threshold when no pixel covariance is given (sub-pixel target detectors)."""

MIN_PIXEL_SPREAD_PX = 1.0
"""RMS distance of the pixels from their centroid below which the pose is not determined."""


@dataclass(frozen=True)
class PnPResult:
    """A camera pose in the body frame from one image, with its diagnostics.

    Attributes
    ----------
    T_body_cam : (4, 4) float64, maps optical-frame points into the body frame
    cov : (6, 6) covariance of the per-axis deviation ``[x, y, z, roll, pitch, yaw]`` (m, rad; FORMATS.md)
    sigma : (6,) square roots of the diagonal of ``cov``
    inliers : (N,) bool, the points used in the final fit
    residuals_px : (N, 2) observed minus projected pixels at ``T_body_cam`` for every point (NaN behind the camera)
    rms_px : RMS of the inlier residual norms, pixels
    worst_px : largest inlier residual norm, pixels
    n_inliers : number of inliers
    threshold_px : inlier threshold used, pixels
    variance_factor : chi-square of the weighted inlier residuals per degree of freedom (about 1 when the pixel
        covariance is right). With ``uv_cov=None`` the covariance is already scaled by it.
    """

    T_body_cam: np.ndarray
    cov: np.ndarray
    sigma: np.ndarray
    inliers: np.ndarray
    residuals_px: np.ndarray
    rms_px: float
    worst_px: float
    n_inliers: int
    threshold_px: float
    variance_factor: float

    def summary(self) -> str:
        n = len(self.inliers)
        return (f"RMS reprojection error: {self.rms_px:.3g} px, worst {self.worst_px:.3g} px, "
                f"{n - self.n_inliers} outliers of {n}")


# --- validation --------------------------------------------------------------------------------------------------

def _check_inputs(points_body, uv, uv_cov, points_cov):
    points_body = np.asarray(points_body, dtype=np.float64)
    uv = np.asarray(uv, dtype=np.float64)
    if points_body.ndim != 2 or points_body.shape[1] != 3:
        raise ValueError(f"{points_body.shape=} but expected (N, 3)")
    if uv.shape != (len(points_body), 2):
        raise ValueError(f"{uv.shape=} but expected ({len(points_body)}, 2) to match points_body")
    if not (np.isfinite(points_body).all() and np.isfinite(uv).all()):
        raise ValueError("points_body and uv must be finite; drop the targets that were not measured")
    if uv_cov is not None:
        uv_cov = np.asarray(uv_cov, dtype=np.float64)
        if uv_cov.shape != (len(uv), 2, 2):
            raise ValueError(f"{uv_cov.shape=} but expected ({len(uv)}, 2, 2)")
    if points_cov is not None:
        points_cov = np.asarray(points_cov, dtype=np.float64)
        if points_cov.shape != (len(uv), 3, 3):
            raise ValueError(f"{points_cov.shape=} but expected ({len(uv)}, 3, 3)")
    return points_body, uv, uv_cov, points_cov


def check_pnp_geometry(points_body: np.ndarray, uv: np.ndarray, what: str = "PnP") -> None:
    """Raise :class:`DegenerateError` if the points cannot determine a camera pose.

    Refused: fewer than 4 points, collinear 3D points (rotation about their line is free), pixels all within about
    a pixel of each other (the targets subtend nothing; range and rotation are not separable).
    """
    n = len(points_body)
    if n < 4:
        raise DegenerateError(f"{what}: {n} point(s) but a camera pose needs at least 4 targets seen in the image",
                              fix="capture from where more targets are in view, or add targets")
    centred = points_body - points_body.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    if s[0] < 1e-9 or s[1] < 1e-3 * s[0]:
        raise DegenerateError(f"{what}: the {n} targets are collinear (singular values {s[0]:.3g}, {s[1]:.3g} m), "
                              "so the rotation about their line is not determined",
                              fix="use targets that are spread across the scene, not along one line")
    spread_px = float(np.sqrt(((uv - uv.mean(axis=0)) ** 2).sum(axis=1).mean()))
    if spread_px < MIN_PIXEL_SPREAD_PX:
        raise DegenerateError(f"{what}: all {n} targets image within {spread_px:.2g} px of one pixel",
                              fix="bring the targets closer or spread them across the field of view")


# --- model: pixels as a function of the deviation -------------------------------------------------------------------

def pixel_jacobian(camera: CameraModel, T_body_cam, points_body) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels of body points and their derivatives at ``T_body_cam``.

    Returns
    -------
    uv : (N, 2) projected pixels
    J_dev : (N, 2, 6) d(uv)/d(deviation), deviation applied by ``perturb(T_body_cam, dev)``
    J_point : (N, 2, 3) d(uv)/d(p_body)
    """
    T = np.asarray(T_body_cam, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    d = points_body - t                       # body-frame vector camera -> point
    p_cam = d @ R                             # R^T d
    uv, J_proj = camera.project_with_jacobian(p_cam)
    # p_cam = R0^T exp(-w) (p - t0 - dt): d p_cam/d dt = -R0^T, d p_cam/d w = R0^T [p - t0]x
    dp_dt = np.broadcast_to(-R.T, (len(d), 3, 3))
    dp_dw = R.T @ skew(d)
    J_dev = np.concatenate([J_proj @ dp_dt, J_proj @ dp_dw], axis=2)
    J_point = J_proj @ R.T
    return uv, J_dev, J_point


def _whiteners(cov: np.ndarray) -> np.ndarray:
    """(N, 2, 2) covariances -> (N, 2, 2) ``L^-1`` with ``cov = L L^T``, or a ValueError naming the input."""
    try:
        return whitener(cov)
    except np.linalg.LinAlgError as err:
        raise ValueError("uv_cov must be symmetric positive definite for every point") from err


def _weighted_fit(camera, T0, points_body, uv, uv_cov, points_cov):
    """Gauss-Newton (scipy LM) on whitened pixel residuals. Returns T, cov (unscaled), chi2."""
    def whitener_at(T):
        cov = uv_cov.copy()
        if points_cov is not None:
            _, _, J_point = pixel_jacobian(camera, T, points_body)
            cov = cov + J_point @ points_cov @ np.transpose(J_point, (0, 2, 1))
        return _whiteners(cov)

    Winv = whitener_at(T0)

    def fun(x):
        uv_hat = camera.project(inverse_transform_points(perturb(T0, x), points_body))
        r = np.nan_to_num(uv - uv_hat, nan=1e6)
        return np.einsum("nij,nj->ni", Winv, r).ravel()

    def jac(x):
        _, J_dev, _ = pixel_jacobian(camera, perturb(T0, x), points_body)
        return -np.einsum("nij,njk->nik", Winv, J_dev).reshape(-1, 6)

    sol = least_squares(fun, np.zeros(6), jac=jac, method="lm", xtol=1e-10, ftol=1e-12, gtol=1e-12, max_nfev=100)
    T = perturb(T0, sol.x)
    Winv = whitener_at(T)
    uv_hat, J_dev, _ = pixel_jacobian(camera, T, points_body)
    A = np.einsum("nij,njk->nik", Winv, J_dev).reshape(-1, 6)
    r = np.einsum("nij,nj->ni", Winv, uv - uv_hat).ravel()
    JtJ = A.T @ A
    # scale columns so metres and radians are compared fairly before judging the rank
    scale = np.sqrt(np.diag(JtJ))
    if not np.all(scale > 0) or np.linalg.cond(JtJ / np.outer(scale, scale)) > 1e12:
        raise DegenerateError("PnP: the targets do not determine all six pose axes (singular normal equations)",
                              fix="use more targets spread in depth and across the image")
    cov = np.linalg.inv(JtJ)
    return T, 0.5 * (cov + cov.T), float(r @ r)


# --- robust start -----------------------------------------------------------------------------------------------

def _pinhole_colmap(camera: CameraModel) -> pycolmap.Camera:
    return pycolmap.Camera(model="PINHOLE", width=camera.width, height=camera.height,
                           params=[camera.fx, camera.fy, camera.cx, camera.cy])


def undistorted_pixels(camera: CameraModel, uv) -> np.ndarray:
    """(N, 2) pixels -> (N, 2) pixels of the distortion-free pinhole with the same ``K``."""
    rays = camera.unproject(uv)
    return rays[:, :2] * [camera.fx, camera.fy] + [camera.cx, camera.cy]


def _ransac_start(camera, points_body, uv, threshold_px, seed):
    """pycolmap LO-RANSAC + refine on undistorted pixels. Returns (T_body_cam, inliers) or None."""
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = float(threshold_px)
    options.ransac.random_seed = int(seed)
    options.ransac.min_inlier_ratio = 0.1
    result = pycolmap.estimate_and_refine_absolute_pose(undistorted_pixels(camera, uv), points_body,
                                                        _pinhole_colmap(camera), options)
    if result is None:
        return None
    T_cam_body = np.eye(4)
    T_cam_body[:3, :] = result["cam_from_world"].matrix()
    return invert(T_cam_body), np.asarray(result["inlier_mask"], dtype=bool).ravel()


def _sqpnp_start(camera, points_body, uv):
    """OpenCV SQPnP on all points (no outliers expected). Returns T_body_cam or None."""
    xy = camera.unproject(uv)[:, :2]
    ok, rvec, tvec = cv2.solvePnP(points_body.reshape(-1, 1, 3), xy.reshape(-1, 1, 2), np.eye(3), None,
                                  flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        return None
    T_cam_body = np.eye(4)
    T_cam_body[:3, :3] = cv2.Rodrigues(rvec)[0]
    T_cam_body[:3, 3] = tvec.ravel()
    return invert(T_cam_body)


def default_threshold_px(uv_cov) -> float:
    """Inlier threshold: 4.3 sigma of the noisiest point (chi-square 2 dof at 0.9999), at least 1 px; 2 px
    without a covariance."""
    if uv_cov is None:
        return DEFAULT_THRESHOLD_PX
    sigma_max = float(np.sqrt(np.linalg.eigvalsh(np.asarray(uv_cov)).max()))
    return max(1.0, 4.3 * sigma_max)


# --- public ---------------------------------------------------------------------------------------------------------

def solve_pnp(points_body, uv, camera: CameraModel, uv_cov=None, T_body_cam_guess=None, ransac: bool = True,
              threshold_px: float | None = None, *, points_cov=None, seed: int = 0,
              max_refits: int = 5) -> PnPResult:
    """Camera pose in the body frame from N target positions and their pixels.

    Parameters
    ----------
    points_body : (N, 3) float, target centres in the body frame, metres
    uv : (N, 2) float, their detected pixels (OpenCV convention, distorted image)
    camera : the camera's intrinsics
    uv_cov : (N, 2, 2) float or None, pixel covariances (px^2). None: isotropic, with the variance estimated from
        the inlier residuals (needs N >= 4; the covariance is scaled by ``variance_factor``).
    T_body_cam_guess : (4, 4) or None, starting pose (used when ``ransac`` is False, or if RANSAC fails)
    ransac : robust start (pycolmap LO-RANSAC). False: every point is assumed correct.
    threshold_px : inlier threshold on the residual norm; default :func:`default_threshold_px`
    points_cov : (N, 3, 3) or None, covariance of ``points_body`` (m^2), propagated into the pixel weights
    seed : RANSAC random seed (results are reproducible)
    max_refits : refit on all inliers at most this many times

    Returns
    -------
    PnPResult

    Raises
    ------
    DegenerateError : fewer than 4 (inlier) points, collinear targets, all pixels at nearly one place, or no pose.
    """
    points_body, uv, uv_cov, points_cov = _check_inputs(points_body, uv, uv_cov, points_cov)
    check_pnp_geometry(points_body, uv)
    n = len(points_body)
    thr = float(threshold_px) if threshold_px is not None else default_threshold_px(uv_cov)

    start = None
    if ransac:
        start = _ransac_start(camera, points_body, uv, thr, seed)
    if start is None and T_body_cam_guess is not None:
        start = (np.asarray(T_body_cam_guess, dtype=np.float64), np.ones(n, dtype=bool))
    if start is None and not ransac:
        T = _sqpnp_start(camera, points_body, uv)
        start = None if T is None else (T, np.ones(n, dtype=bool))
    if start is None:
        raise DegenerateError(f"PnP: no camera pose explains at least 4 of the {n} points within {thr:.3g} px",
                              fix="check the correspondences, the intrinsics and the detection threshold")
    T, inliers = start
    if not ransac:
        inliers = np.ones(n, dtype=bool)

    iso = uv_cov is None
    for _ in range(max_refits):
        idx = np.flatnonzero(inliers)
        if len(idx) < 4:
            raise DegenerateError(f"PnP: only {len(idx)} of {n} points agree within {thr:.3g} px",
                                  fix="check the correspondences, the intrinsics and the detection threshold")
        check_pnp_geometry(points_body[idx], uv[idx], what="PnP inliers")
        cov_i = np.broadcast_to(np.eye(2), (len(idx), 2, 2)).copy() if iso else uv_cov[idx]
        pc_i = None if points_cov is None else points_cov[idx]
        T, cov, chi2 = _weighted_fit(camera, T, points_body[idx], uv[idx], cov_i, pc_i)
        residuals = uv - camera.project(inverse_transform_points(T, points_body))
        with np.errstate(invalid="ignore"):
            new_inliers = np.linalg.norm(residuals, axis=1) < thr
        if not ransac or np.array_equal(new_inliers, inliers):
            break
        inliers = new_inliers

    idx = np.flatnonzero(inliers)
    dof = 2 * len(idx) - 6
    variance_factor = chi2 / dof if dof > 0 else float("nan")
    if iso:
        cov = cov * variance_factor
    norms = np.linalg.norm(residuals[idx], axis=1)
    return PnPResult(T_body_cam=T, cov=cov, sigma=np.sqrt(np.diag(cov)), inliers=inliers, residuals_px=residuals,
                     rms_px=float(np.sqrt(np.mean(norms ** 2))), worst_px=float(norms.max()),
                     n_inliers=int(len(idx)), threshold_px=thr, variance_factor=float(variance_factor))
