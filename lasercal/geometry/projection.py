"""Projection of many points (millions) through a camera model, vectorised in numpy, and the view cone that culls
them first.

:meth:`lasercal.geometry.camera.CameraModel.project` goes through ``cv2.projectPoints``, exact but slow for
scan-sized inputs (measured here: 7.3 s for 2 M points in float64, 4.5 s in float32; the polynomial below: 0.18 s
in float32, agreeing to 2e-5 px). :func:`project_many` evaluates the same lens models term by term (OpenCV's
formulas: ``plumb_bob`` and ``rational_polynomial`` with its thin-prism terms, ``equidistant`` as cv2.fisheye),
and falls back to OpenCV only for the tilted-sensor model (14 coefficients). ``tests/test_projection.py`` checks
it against OpenCV on random points for every model.

Polynomial lens models fold back outside the calibrated field: a point far outside the image can map inside it.
:func:`project_many` therefore accepts only points whose undistorted normalised radius is within the image's own
(the corners, unprojected, plus :data:`FIELD_MARGIN`), where the models are monotonic.

Frames: points in the camera's optical frame (z forward, x right, y down), metres; pixels in the OpenCV convention
(the centre of the top-left pixel is (0, 0)).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .camera import CameraModel

FIELD_MARGIN = 1.08
"""Points are projected out to 8 % beyond the undistorted radius of the image corners (a few pixels outside the
image edge at most, where a lens model is still monotonic)."""
MIN_DEPTH_M = 0.05
"""Points nearer than this to the camera's image plane are not projected (behind or on the lens)."""


@dataclass(frozen=True)
class ViewCone:
    """The camera's field as a cone about its optical axis and a normalised-radius bound.

    half_angle_rad : half opening of the cone that contains every image pixel's ray (with :data:`FIELD_MARGIN`)
    r2_max : largest accepted ``(x/z)^2 + (y/z)^2`` (undistorted, normalised)
    """

    half_angle_rad: float
    r2_max: float


def view_cone(camera: CameraModel) -> ViewCone:
    """The :class:`ViewCone` of ``camera`` (from its border pixels, unprojected through the lens model)."""
    return _view_cone_cached(camera.width, camera.height, camera.K.tobytes(), camera.dist.tobytes(),
                             camera.distortion_model)


@lru_cache(maxsize=16)
def _view_cone_cached(width, height, K_bytes, dist_bytes, model) -> ViewCone:
    camera = CameraModel(width, height, np.frombuffer(K_bytes).reshape(3, 3), np.frombuffer(dist_bytes), model)
    n = 64
    u = np.linspace(-0.5, width - 0.5, n)
    v = np.linspace(-0.5, height - 0.5, n)
    border = np.concatenate([np.column_stack([u, np.full(n, -0.5)]), np.column_stack([u, np.full(n, height - 0.5)]),
                             np.column_stack([np.full(n, -0.5), v]), np.column_stack([np.full(n, width - 0.5), v])])
    rays = camera.unproject(border)
    r2 = float(np.max(rays[:, 0] ** 2 + rays[:, 1] ** 2)) * FIELD_MARGIN ** 2
    return ViewCone(half_angle_rad=float(np.arctan(np.sqrt(r2))), r2_max=r2)


def project_many(camera: CameraModel, points_in_cam, dtype=np.float32) -> tuple[np.ndarray, np.ndarray]:
    """Project (N, 3) optical-frame points to pixels.

    Parameters
    ----------
    camera : the lens model
    points_in_cam : (N, 3) float32 or float64, metres, optical frame
    dtype : float type of the computation and of ``uv`` (float32 is exact to about 1e-4 px for images of a few
        thousand pixels and halves the memory traffic)

    Returns
    -------
    uv : (N, 2) pixels (NaN where not ``ok``)
    ok : (N,) bool, the point is in front (z > MIN_DEPTH_M) and within the lens model's field (:class:`ViewCone`);
        it may still fall a few pixels outside the image
    """
    p = np.asarray(points_in_cam)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{p.shape=} but expected (N, 3)")
    p = p.astype(dtype, copy=False)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_z = np.where(z > MIN_DEPTH_M, 1.0 / z, 0.0).astype(dtype, copy=False)
    x = p[:, 0] * inv_z
    y = p[:, 1] * inv_z
    r2 = x * x + y * y
    ok = (z > MIN_DEPTH_M) & (r2 <= view_cone(camera).r2_max)
    xd, yd = _distort(camera, x, y, r2, dtype)
    if xd is None:                    # a model evaluated by OpenCV (tilted sensor)
        uv = np.full((len(p), 2), np.nan, dtype=dtype)
        if ok.any():
            uv[ok] = camera.project(p[ok].astype(np.float64)).astype(dtype)
        return uv, ok
    K = camera.K
    uv = np.empty((len(p), 2), dtype=dtype)
    uv[:, 0] = K[0, 0] * xd + K[0, 2]          # OpenCV ignores a skew term K[0, 1]
    uv[:, 1] = K[1, 1] * yd + K[1, 2]
    uv[~ok] = np.nan
    return uv, ok


def _distort(camera: CameraModel, x, y, r2, dtype):
    """Distorted normalised coordinates (OpenCV's formulas), or (None, None) for a model left to OpenCV."""
    d = camera.dist.astype(dtype)
    if camera.distortion_model == "equidistant":
        r = np.sqrt(r2)
        theta = np.arctan(r)
        t2 = theta * theta
        theta_d = theta * (1 + t2 * (d[0] + t2 * (d[1] + t2 * (d[2] + t2 * d[3]))))
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(r > 1e-8, theta_d / r, 1.0).astype(dtype, copy=False)
        return x * scale, y * scale
    if d.size == 14:
        return None, None
    k1, k2, p1, p2, k3 = d[:5]
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    if d.size >= 8:
        k4, k5, k6 = d[5:8]
        radial = radial / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xy2 = 2 * x * y
    xd = x * radial + p1 * xy2 + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + p2 * xy2
    if d.size >= 12:
        s1, s2, s3, s4 = d[8:12]
        r4 = r2 * r2
        xd = xd + s1 * r2 + s2 * r4
        yd = yd + s3 * r2 + s4 * r4
    return xd, yd


def transform_to_camera(T_cam_body, points_body, dtype=np.float32) -> np.ndarray:
    """(N, 3) body-frame points -> optical frame of ``T_cam_body`` (4, 4), in ``dtype``.

    The camera centre is subtracted in float64 first, so georeferenced or far-from-origin coordinates keep their
    precision when the result is float32.
    """
    T = np.asarray(T_cam_body, dtype=np.float64)
    R = T[:3, :3]
    centre_body = -R.T @ T[:3, 3]
    rel = (np.asarray(points_body) - centre_body).astype(dtype, copy=False)
    # R @ rel.T, a (3, 3) x (3, N) product, is about 10 x faster than rel @ R.T, an (N, 3) x (3, 3) one
    out = np.empty((3, len(rel)), dtype=np.result_type(rel.dtype, dtype))
    np.matmul(R.astype(out.dtype), rel.T, out=out)
    return np.ascontiguousarray(out.T)


def projection_jacobian_rotation(camera: CameraModel, T_body_cam, points_body, step_rad: float = 1e-6
                                 ) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of body-frame points and their derivative with respect to a small rotation of the camera about its
    own centre, in body axes (the correction ``[roll, pitch, yaw]`` of FORMATS.md's per-axis deviation:
    ``R_body_cam' = Rotation(w) @ R_body_cam``).

    Returns ``uv`` (N, 2) float64 and ``J`` (N, 2, 3) px/rad, by central differences of :func:`project_many` in
    float64 (a few hundred thousand points at most: edge points, not scans).
    """
    from scipy.spatial.transform import Rotation

    T = np.asarray(T_body_cam, dtype=np.float64)
    p = np.asarray(points_body, dtype=np.float64).reshape(-1, 3)
    rel = p - T[:3, 3]

    def uv_at(w):
        R = Rotation.from_rotvec(w).as_matrix() @ T[:3, :3]
        return project_many(camera, rel @ R, dtype=np.float64)[0]

    uv = uv_at(np.zeros(3))
    J = np.empty((len(p), 2, 3))
    for k in range(3):
        e = np.zeros(3)
        e[k] = step_rad
        J[:, :, k] = (uv_at(e) - uv_at(-e)) / (2 * step_rad)
    return uv, J
