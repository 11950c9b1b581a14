"""What a camera sees of a scan: the points in its view, where they fall in the image, and which of them are hidden
behind a nearer surface (occlusion from the scan itself, through a depth buffer per image).

A scan is a set of samples, not a surface, and it was taken from elsewhere (the scanner stands metres from the
camera), so a camera can see "through" the gaps between the samples of a near surface to samples of a far one.
The depth buffer therefore splats each sample over its footprint: a sample ``s`` metres from its neighbours,
``z`` metres in front of the camera, covers about ``f * s / z`` pixels, and is drawn as a square of that size
(times :data:`FOOTPRINT_SAFETY`, for surfaces seen more obliquely by the scanner than by the camera). ``s`` comes
from the scanner's angular step (:class:`ScanSampling`). A point is visible when its depth is within
:func:`occlusion_tolerance_m` of the buffer at its pixel (the splats of its own surface lower the buffer by the
surface's slope over a footprint).

Speed: points are culled by blocks of consecutive points (:class:`PointBlocks`: a scanner's export is spatially
coherent, so a block's bounding sphere is small; culling is exact whatever the order) against the camera's view
cone before anything is transformed; projection uses :func:`lasercal.geometry.projection.project_many`; the buffer
is a scatter-min (``np.minimum.at``) per footprint size and a min filter (``cv2.erode``) per size.

Frames: points in the body frame (float64, metres); ``T_cam_body`` maps body points into the optical frame; pixels
in the OpenCV convention.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry.camera import CameraModel
from ..geometry.projection import project_many, transform_to_camera, view_cone

BLOCK_POINTS = 4096
"""Consecutive points per culling block (about a thousandth of a second of a TLS column: a few cm at 10 m)."""
FOOTPRINT_SAFETY = 1.5
"""Splats are this much larger than the nominal footprint: a surface seen more obliquely by the scanner than by
the camera spreads its samples wider, and an unfilled gap lets the background through."""
MAX_SPLAT_RADIUS_PX = 12
"""Largest splat half-width; nearer surfaces (under a metre from the camera) are drawn with gaps filled by it."""
OCCLUSION_ABS_M = 0.02
"""Depth margin of a visible point over the buffer: 10 sigma of a 2 mm scanner range noise."""
OCCLUSION_SLOPE_PX = 1.0
"""A surface's depth within a footprint varies by ``z * ifov * tan(incidence)`` per pixel: at least this many
pixels' worth (``tan 45 deg``) is allowed on top of :data:`OCCLUSION_ABS_M`, per pixel of splat radius plus two."""
SLOPE_SAFETY = 1.5
"""... or 1.5 times the depth slope the buffer itself shows around the pixel (its median over 5 x 5 pixels, so a
depth edge does not count but a grazing floor does), whichever is larger."""
UNSCANNED_RADIUS_RAD = 0.06
"""A face the scanner never saw lies beside scanned parts of its object in the image: points with a nearer surface
within this angle (3.4 deg) have their camera ray checked against the scanner's unknown space."""
UNSCANNED_SAMPLES = 16
"""Samples along such a ray, log-spaced from the nearby nearer surface's depth to just before the point."""
UNSCANNED_NEAR_REL = 0.05
"""A nearby surface counts as nearer when it is 5 % (plus 0.1 m) nearer than the point."""


@dataclass(frozen=True)
class PointBlocks:
    """Bounding spheres of consecutive blocks of points: ``centre`` (B, 3), ``radius`` (B,), ``size`` points per
    block (the last one shorter), ``n`` points in all."""

    centre: np.ndarray
    radius: np.ndarray
    size: int
    n: int

    @classmethod
    def from_points(cls, points, size: int = BLOCK_POINTS) -> "PointBlocks":
        """Blocks of ``size`` consecutive rows of ``points`` (N, 3)."""
        p = np.asarray(points)
        n = len(p)
        nb = -(-n // size)
        lo = np.empty((nb, 3))
        hi = np.empty((nb, 3))
        full = n // size
        if full:
            view = p[:full * size].reshape(full, size, 3)
            lo[:full] = view.min(axis=1)
            hi[:full] = view.max(axis=1)
        if nb > full:
            lo[full] = p[full * size:].min(axis=0)
            hi[full] = p[full * size:].max(axis=0)
        return cls(centre=(lo + hi) / 2, radius=np.linalg.norm(hi - lo, axis=1) / 2, size=size, n=n)

    def in_cone(self, T_body_cam, half_angle_rad: float, max_range_m: float = np.inf) -> np.ndarray:
        """(N_in,) int64 indices of the points of every block that meets the cone of ``half_angle_rad`` about the
        camera's optical axis (a superset of the points in view)."""
        T = np.asarray(T_body_cam, dtype=np.float64)
        w = self.centre - T[:3, 3]
        dist = np.linalg.norm(w, axis=1)
        along = w @ T[:3, 2]
        inside = dist <= self.radius
        with np.errstate(invalid="ignore", divide="ignore"):
            angle = np.arccos(np.clip(along / np.maximum(dist, 1e-12), -1.0, 1.0))
            spread = np.arcsin(np.clip(self.radius / np.maximum(dist, 1e-12), 0.0, 1.0))
        keep = inside | ((angle - spread <= half_angle_rad) & (dist - self.radius <= max_range_m))
        blocks = np.flatnonzero(keep)
        if blocks.size == 0:
            return np.zeros(0, dtype=np.int64)
        starts = blocks * self.size
        stops = np.minimum(starts + self.size, self.n)
        lengths = stops - starts
        # concatenated ranges without a Python loop: a running index corrected at each block start
        idx = np.ones(int(lengths.sum()), dtype=np.int64)
        idx[0] = starts[0]
        bounds = np.cumsum(lengths)[:-1]
        idx[bounds] = starts[1:] - stops[:-1] + 1
        return np.cumsum(idx)


@dataclass(frozen=True)
class ScanSampling:
    """How far apart a scan's samples are: for the points in ``slices[k]``, ``step_rad[k] * |p - origin_body[k]|``
    (a scanner's constant angular step), metres. ``origin_body`` (K, 3): each scan station in the body frame."""

    slices: tuple[slice, ...]
    origin_body: np.ndarray
    step_rad: np.ndarray

    def spacing_m(self, index: np.ndarray, points_body: np.ndarray) -> np.ndarray:
        """(M,) sample spacing at the points ``points_body`` (M, 3), which are rows ``index`` (M,) of the scan."""
        out = np.empty(len(index), dtype=np.float32)
        for k, sl in enumerate(self.slices):
            sel = (index >= sl.start) & (index < sl.stop)
            if sel.any():
                rng = np.linalg.norm(points_body[sel] - self.origin_body[k], axis=1)
                out[sel] = self.step_rad[k] * rng
        return out


def estimate_step_rad(points_body: np.ndarray, origin_body: np.ndarray, n_sample: int = 20000, seed: int = 0
                      ) -> float:
    """A scan's angular sampling step (rad): the median ratio of nearest-neighbour distance to range, over a random
    sample of points scaled to the full density (the sample is sparser than the scan by ``sqrt(N / n_sample)``)."""
    from scipy.spatial import cKDTree

    p = np.asarray(points_body)
    n = len(p)
    if n < 10:
        return 0.001
    m = min(n, n_sample * 8)
    rng = np.random.default_rng(seed)
    # a dense local sample: take contiguous runs (a scanner's export is ordered), so neighbours are real neighbours
    starts = rng.integers(0, max(n - 64, 1), size=max(m // 64, 1))
    idx = np.unique((starts[:, None] + np.arange(64)[None, :]).ravel())
    idx = idx[idx < n]
    local = p[idx] - p[idx[0]]
    dist, _ = cKDTree(local).query(local, k=2)
    rng_m = np.linalg.norm(p[idx] - origin_body, axis=1)
    ratio = dist[:, 1] / np.maximum(rng_m, 1e-3)
    ratio = ratio[np.isfinite(ratio) & (ratio > 0)]
    return float(np.median(ratio)) if ratio.size else 0.001


def occlusion_tolerance_m(depth_m, splat_radius_px, ifov_rad: float, slope_m_per_px=0.0) -> np.ndarray:
    """Depth margin (m) by which a point may lie behind the buffer and still count as visible: the range noise, plus
    the surface's depth change over the splat (``splat_radius_px + 2`` pixels: the splat, its pixel and the
    silhouette pixel of the 3 x 3 test) at the larger of a 45 deg slope and the local slope of the buffer."""
    per_px = np.maximum(OCCLUSION_SLOPE_PX * np.asarray(depth_m) * ifov_rad,
                        SLOPE_SAFETY * np.asarray(slope_m_per_px))
    return OCCLUSION_ABS_M + (np.asarray(splat_radius_px) + 2.0) * per_px


def depth_slope(buffer: np.ndarray) -> np.ndarray:
    """(H, W) float32 depth change per pixel of the surfaces in ``buffer`` (m/px): the larger of the horizontal
    and vertical central differences, median-filtered over 5 x 5 pixels (a depth edge is a minority there)."""
    d = np.where(np.isfinite(buffer), buffer, np.float32(0)).astype(np.float32)
    gx = np.zeros_like(d)
    gy = np.zeros_like(d)
    gx[:, 1:-1] = np.abs(d[:, 2:] - d[:, :-2]) / 2
    gy[1:-1, :] = np.abs(d[2:, :] - d[:-2, :]) / 2
    g = np.maximum(gx, gy)
    g[~np.isfinite(buffer)] = 0.0
    return cv2.medianBlur(g, 5)


@dataclass(frozen=True)
class View:
    """What one image sees of the scan.

    index : (M,) int64 rows of the scan's point array that project into the image
    uv : (M, 2) float32 pixels (lens model applied)
    depth_m : (M,) float32 depth along the optical axis
    range_m : (M,) float32 distance from the camera centre
    splat_px : (M,) int16 splat half-width of each point in the depth buffer
    visible : (M,) bool, not hidden behind a nearer surface
    depth_buffer : (H, W) float32 depth of the nearest surface per pixel (inf where the scan has none)
    """

    index: np.ndarray
    uv: np.ndarray
    depth_m: np.ndarray
    range_m: np.ndarray
    splat_px: np.ndarray
    visible: np.ndarray
    depth_buffer: np.ndarray

    def visible_index(self) -> np.ndarray:
        return self.index[self.visible]


def view_of_scan(camera: CameraModel, T_body_cam, points_body: np.ndarray, blocks: PointBlocks,
                 sampling: ScanSampling, stations=None, max_range_m: float = np.inf) -> View:
    """Project the scan into one image and decide which points are visible (see the module docstring).

    camera : lens model; T_body_cam : (4, 4) camera pose in the body frame; points_body : (N, 3) float64;
    blocks : :class:`PointBlocks` of ``points_body``; sampling : the scan's :class:`ScanSampling`;
    stations : the scan stations' range images (lasercal.scan.free_space.StationImage), or None: then faces the
    scanner never saw cannot hide anything (:func:`hidden_by_unscanned` is skipped).
    """
    T_body_cam = np.asarray(T_body_cam, dtype=np.float64)
    T_cam_body = np.linalg.inv(T_body_cam)
    cone = view_cone(camera)
    cand = blocks.in_cone(T_body_cam, cone.half_angle_rad, max_range_m)
    p_cam = transform_to_camera(T_cam_body, points_body[cand])
    uv, ok = project_many(camera, p_cam)
    ok &= camera.in_image(uv)
    index = cand[ok]
    uv = uv[ok]
    p_cam = p_cam[ok]
    depth = p_cam[:, 2]
    rng_m = np.linalg.norm(p_cam, axis=1)
    f_px = 0.5 * (camera.fx + camera.fy)
    spacing = sampling.spacing_m(index, points_body[index])
    footprint_px = f_px * spacing / np.maximum(rng_m, 1e-3)
    splat = np.clip(np.ceil(FOOTPRINT_SAFETY * footprint_px / 2 - 0.5), 0, MAX_SPLAT_RADIUS_PX).astype(np.int16)
    buffer = depth_buffer(camera.height, camera.width, uv, depth, splat)
    col = np.clip(np.rint(uv[:, 0]), 0, camera.width - 1).astype(np.intp)
    row = np.clip(np.rint(uv[:, 1]), 0, camera.height - 1).astype(np.intp)
    # against the nearest surface within one pixel: a silhouette's outer pixel mixes both surfaces, and a face
    # the scanner saw edge-on may be thinner than a footprint
    nearest = cv2.erode(buffer, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=float(np.inf))
    slope = depth_slope(buffer)
    visible = depth <= nearest[row, col] + occlusion_tolerance_m(depth, splat, 1.0 / f_px, slope[row, col])
    if stations:
        visible &= ~hidden_by_unscanned(stations, T_body_cam, points_body[index], depth, uv, buffer, f_px, visible)
    return View(index=index, uv=uv, depth_m=depth, range_m=rng_m.astype(np.float32), splat_px=splat,
                visible=visible, depth_buffer=buffer)


def hidden_by_unscanned(stations, T_body_cam, points_body, depth_m, uv, buffer, f_px: float,
                        candidates: np.ndarray) -> np.ndarray:
    """(M,) bool: the camera ray to the point crosses space just behind a scanned surface that no scan station saw
    through (:func:`lasercal.scan.free_space.in_object_shadow`): an unscanned face may hide the point.

    Only ``candidates`` (M,) with a nearer surface within :data:`UNSCANNED_RADIUS_RAD` in the image are tested.
    """
    from .free_space import in_object_shadow

    H, W = buffer.shape
    r_px = max(1, int(round(UNSCANNED_RADIUS_RAD * f_px)))
    finite = np.where(np.isfinite(buffer), buffer, np.float32(1e9)).astype(np.float32)
    near = cv2.erode(finite, np.ones((2 * r_px + 1, 2 * r_px + 1), np.uint8))
    col = np.clip(np.rint(uv[:, 0]), 0, W - 1).astype(np.intp)
    row = np.clip(np.rint(uv[:, 1]), 0, H - 1).astype(np.intp)
    z_near = near[row, col].astype(np.float64)
    z = np.asarray(depth_m, dtype=np.float64)
    z_end = z - np.maximum(0.3, 0.03 * z)
    test = np.flatnonzero(candidates & (z_near * (1 + UNSCANNED_NEAR_REL) + 0.1 < z) & (z_end > z_near))
    hidden = np.zeros(len(z), dtype=bool)
    if test.size == 0:
        return hidden
    eye = np.asarray(T_body_cam, dtype=np.float64)[:3, 3]
    frac = np.linspace(0.0, 1.0, UNSCANNED_SAMPLES)
    for s in range(0, test.size, 1 << 17):
        t = test[s:s + (1 << 17)]
        lo, hi = np.log(z_near[t]), np.log(z_end[t])
        z_s = np.exp(lo[:, None] + (hi - lo)[:, None] * frac[None, :])            # (m, S) sample depths
        scale = z_s / z[t][:, None]
        ray = points_body[t] - eye
        samples = eye + ray[:, None, :] * scale[:, :, None]
        shadow = in_object_shadow(stations, samples.reshape(-1, 3)).reshape(len(t), -1)
        hidden[t] = shadow.any(axis=1)
    return hidden


def depth_buffer(height: int, width: int, uv: np.ndarray, depth_m: np.ndarray, splat_px: np.ndarray) -> np.ndarray:
    """(H, W) float32 nearest depth per pixel: each point drawn as a square of half-width ``splat_px`` (pixels),
    then single-pixel holes (no point, nearer surfaces all around) filled with their 3x3 minimum."""
    buffer = np.full((height, width), np.inf, dtype=np.float32)
    col = np.clip(np.rint(uv[:, 0]), 0, width - 1).astype(np.intp)
    row = np.clip(np.rint(uv[:, 1]), 0, height - 1).astype(np.intp)
    flat = row * width + col
    depth_m = np.asarray(depth_m, dtype=np.float32)
    for r in np.unique(splat_px):
        sel = splat_px == r
        layer = np.full(height * width, np.inf, dtype=np.float32)
        np.minimum.at(layer, flat[sel], depth_m[sel])
        layer = layer.reshape(height, width)
        if r > 0:
            kernel = np.ones((2 * int(r) + 1, 2 * int(r) + 1), np.uint8)
            layer = cv2.erode(layer, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=float(np.inf))
        np.minimum(buffer, layer, out=buffer)
    holes = ~np.isfinite(buffer)
    if holes.any():
        filled = cv2.erode(buffer, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT,
                           borderValue=float(np.inf))
        buffer[holes] = filled[holes]
    return buffer


def points_visible(camera: CameraModel, T_body_cam, buffer: np.ndarray, points_body: np.ndarray, stations=None
                   ) -> np.ndarray:
    """(M,) bool: points (not necessarily scan points: edge points between two returns) that fall in the image and
    are not hidden, by the same test as :func:`view_of_scan` against its ``buffer`` (a splat of one pixel)."""
    T_body_cam = np.asarray(T_body_cam, dtype=np.float64)
    p_cam = transform_to_camera(np.linalg.inv(T_body_cam), points_body, np.float64)
    uv, ok = project_many(camera, p_cam, np.float64)
    ok &= camera.in_image(uv)
    out = np.zeros(len(p_cam), dtype=bool)
    sel = np.flatnonzero(ok)
    if sel.size == 0:
        return out
    H, W = buffer.shape
    f_px = 0.5 * (camera.fx + camera.fy)
    nearest = cv2.erode(buffer, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=float(np.inf))
    col = np.clip(np.rint(uv[sel, 0]), 0, W - 1).astype(np.intp)
    row = np.clip(np.rint(uv[sel, 1]), 0, H - 1).astype(np.intp)
    depth = p_cam[sel, 2]
    vis = depth <= nearest[row, col] + occlusion_tolerance_m(depth, 1, 1.0 / f_px, depth_slope(buffer)[row, col])
    if stations:
        vis &= ~hidden_by_unscanned(stations, T_body_cam, np.asarray(points_body)[sel], depth, uv[sel],
                                    buffer, f_px, vis)
    out[sel] = vis
    return out
