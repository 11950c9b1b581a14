"""Camera models read from ROS camera_info; projection and unprojection through OpenCV.

Points are in the camera's optical frame (z forward, x right, y down), metres; pixels follow OpenCV (the centre of
the top-left pixel is (0, 0)). Distortion models: ``plumb_bob`` (k1 k2 p1 p2 k3), ``rational_polynomial``
(k1 k2 p1 p2 k3 k4 k5 k6) through ``cv2.projectPoints``; ``equidistant`` (k1 k2 k3 k4) through ``cv2.fisheye``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import cv2
import numpy as np

DISTORTION_SIZES = {"plumb_bob": (5,), "rational_polynomial": (8, 12, 14), "equidistant": (4,)}


@dataclass(frozen=True)
class CameraModel:
    """A pinhole camera with lens distortion.

    Attributes
    ----------
    width, height : int, pixels
    K : (3, 3) float64 camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``
    dist : (n,) float64 distortion coefficients in the order of ``distortion_model``
    distortion_model : "plumb_bob" | "rational_polynomial" | "equidistant"
    name : camera_name of the camera_info file
    """

    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray
    distortion_model: str = "plumb_bob"
    name: str = "camera"
    extra: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        dist = np.asarray(self.dist, dtype=np.float64).ravel()
        if self.distortion_model not in DISTORTION_SIZES:
            raise ValueError(f"distortion_model={self.distortion_model!r} but expected one of "
                             f"{sorted(DISTORTION_SIZES)}")
        if dist.size not in DISTORTION_SIZES[self.distortion_model]:
            raise ValueError(f"{dist.shape=} but {self.distortion_model} expects "
                             f"{' or '.join(map(str, DISTORTION_SIZES[self.distortion_model]))} coefficients")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # --- intrinsics -------------------------------------------------------------------------------------------
    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def fov_deg(self) -> tuple[float, float]:
        """Horizontal and vertical field of view of the undistorted pinhole, degrees."""
        return (float(np.degrees(2 * np.arctan(self.width / (2 * self.fx)))),
                float(np.degrees(2 * np.arctan(self.height / (2 * self.fy)))))

    # --- projection ---------------------------------------------------------------------------------------------
    def project(self, points_in_cam) -> np.ndarray:
        """(N, 3) points in the optical frame -> (N, 2) pixels. Points behind the camera give NaN."""
        p = np.asarray(points_in_cam, dtype=np.float64).reshape(-1, 3)
        uv = np.full((len(p), 2), np.nan)
        front = p[:, 2] > 1e-9
        if np.any(front):
            uv[front] = self._project_front(p[front])
        return uv

    def _project_front(self, p: np.ndarray) -> np.ndarray:
        zero = np.zeros(3)
        if self.distortion_model == "equidistant":
            uv, _ = cv2.fisheye.projectPoints(p.reshape(-1, 1, 3), zero, zero, self.K, self.dist)
        else:
            uv, _ = cv2.projectPoints(p.reshape(-1, 1, 3), zero, zero, self.K, self.dist)
        return uv.reshape(-1, 2)

    def project_with_jacobian(self, points_in_cam) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) -> pixels (N, 2) and d(uv)/d(point) (N, 2, 3), by OpenCV's analytic derivatives."""
        p = np.asarray(points_in_cam, dtype=np.float64).reshape(-1, 3)
        uv = self.project(p)
        # d(uv)/d(translation) of projectPoints at zero pose equals d(uv)/d(point).
        J = np.empty((len(p), 2, 3))
        for i, pi in enumerate(p):
            zero = np.zeros(3)
            if self.distortion_model == "equidistant":
                # fisheye jacobian columns: f (2), c (2), k (4), rvec (3), tvec (3), alpha (1)
                _, jac = cv2.fisheye.projectPoints(pi.reshape(1, 1, 3), zero, zero, self.K, self.dist)
                J[i] = jac[:, 11:14]
            else:
                # projectPoints jacobian columns: rvec (3), tvec (3), f (2), c (2), dist (n)
                _, jac = cv2.projectPoints(pi.reshape(1, 1, 3), zero, zero, self.K, self.dist)
                J[i] = jac[:, 3:6]
        return uv, J

    def unproject(self, uv) -> np.ndarray:
        """(N, 2) pixels -> (N, 3) rays in the optical frame, normalised so that z = 1."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        if self.distortion_model == "equidistant":
            xy = cv2.fisheye.undistortPoints(uv, self.K, self.dist)
        else:
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
            xy = cv2.undistortPoints(uv, self.K, self.dist, None, None, None, crit)
        xy = xy.reshape(-1, 2)
        return np.column_stack([xy, np.ones(len(xy))])

    def in_image(self, uv, margin_px: float = 0.0) -> np.ndarray:
        """(N,) bool: the pixel lies inside the image, ``margin_px`` away from the border."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        ok = np.isfinite(uv).all(axis=1)
        with np.errstate(invalid="ignore"):
            ok &= (uv[:, 0] >= -0.5 + margin_px) & (uv[:, 0] <= self.width - 0.5 - margin_px)
            ok &= (uv[:, 1] >= -0.5 + margin_px) & (uv[:, 1] <= self.height - 0.5 - margin_px)
        return ok

    # --- camera_info ---------------------------------------------------------------------------------------------
    @classmethod
    def from_camera_info(cls, info: Mapping) -> "CameraModel":
        """Build from a parsed ROS camera_info mapping (camera_calibration_parsers layout). Raises ``KeyError`` or
        ``ValueError`` on malformed input; :mod:`lasercal.model.intrinsics` turns those into messages with the file.
        """
        K = np.asarray(info["camera_matrix"]["data"], dtype=np.float64)
        if K.size != 9:
            raise ValueError(f"camera_matrix.data has {K.size} values but expected 9")
        model = info.get("distortion_model") or "plumb_bob"
        dist = np.asarray(info.get("distortion_coefficients", {}).get("data", []) or [], dtype=np.float64)
        if dist.size == 0:
            dist = np.zeros(DISTORTION_SIZES.get(model, (5,))[0])
        known = {"image_width", "image_height", "camera_name", "camera_matrix", "distortion_model",
                 "distortion_coefficients", "rectification_matrix", "projection_matrix"}
        extra = {k: v for k, v in info.items() if k not in known}
        return cls(width=int(info["image_width"]), height=int(info["image_height"]), K=K.reshape(3, 3),
                   dist=dist, distortion_model=model, name=str(info.get("camera_name", "camera")), extra=extra)

    def to_camera_info(self) -> dict:
        """The camera_info mapping (row-major matrices, monocular: R = I, P = [K | 0])."""
        P = np.hstack([self.K, np.zeros((3, 1))])
        return {
            "image_width": self.width,
            "image_height": self.height,
            "camera_name": self.name,
            "camera_matrix": {"rows": 3, "cols": 3, "data": [float(v) for v in self.K.ravel()]},
            "distortion_model": self.distortion_model,
            "distortion_coefficients": {"rows": 1, "cols": int(self.dist.size),
                                        "data": [float(v) for v in self.dist]},
            "rectification_matrix": {"rows": 3, "cols": 3, "data": [float(v) for v in np.eye(3).ravel()]},
            "projection_matrix": {"rows": 3, "cols": 4, "data": [float(v) for v in P.ravel()]},
        }


def project_points(camera: CameraModel, T_cam_x, points_in_x) -> np.ndarray:
    """Project (N, 3) points given in frame x through ``T_cam_x`` into (N, 2) pixels (NaN behind the camera)."""
    T = np.asarray(T_cam_x, dtype=np.float64)
    p = np.asarray(points_in_x, dtype=np.float64).reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
    return camera.project(p)
