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
UNSCANNED_MAX_RAYS = 120_000
"""Rays marched per image at most: a large image is marched on a coarser pixel grid (every k-th pixel in each
direction) and each marched depth holds for its k x k block, taking the block's smallest (conservative)."""
UNSCANNED_STEP_M = 0.06
"""Such a pixel's ray is marched in steps of 6 cm (half the unknown depth behind the thinnest objects, 0.12 m for
a post 8 cm wide) from the nearby nearer surface's depth to just before its own surface."""
UNSCANNED_NEAR_REL = 0.05
"""A nearby surface counts as nearer when it is 5 % (plus 0.1 m) nearer than the point."""


GRID_TILE_CELLS = 64
"""Side of the square tiles of an organised scan's grid that make its culling blocks (64 x 64 cells: 2.3 deg at
the FARO 1/5 step, so a block's sphere is small wherever the scan runs; consecutive points of a full-dome scan
span whole columns, floor to roof, and every such block meets every camera's cone)."""


@dataclass(frozen=True)
class PointBlocks:
    """Bounding spheres of blocks of points: ``centre`` (B, 3), ``radius`` (B,), ``n`` points in all; blocks are
    either ``size`` consecutive points (the last one shorter; ``labels`` None) or given by ``labels`` (N,) int32,
    the block of each point (tiles of a scanner's grid: :meth:`from_parts`)."""

    centre: np.ndarray
    radius: np.ndarray
    size: int
    n: int
    labels: np.ndarray | None = None

    @classmethod
    def from_parts(cls, points, parts, tile: int = GRID_TILE_CELLS, size: int = BLOCK_POINTS) -> "PointBlocks":
        """Blocks of the scan ``points`` (N, 3) made of ``parts``: a list of ``(slice, row, col, grid)`` per part
        (the part's rows of ``points``; ``row``/``col`` (M,) its points' grid cells and ``grid`` (rows, cols), or
        None for an unorganised part). An organised part's blocks are ``tile`` x ``tile`` tiles of its grid, an
        unorganised one's ``size`` consecutive points."""
        p = np.asarray(points)
        labels = np.empty(len(p), dtype=np.int32)
        offset = 0
        for sl, row, col, grid in parts:
            m = sl.stop - sl.start
            if grid is not None and row is not None:
                tiles_c = -(-int(grid[1]) // tile)
                labels[sl] = offset + (np.asarray(row) // tile) * tiles_c + np.asarray(col) // tile
                offset += -(-int(grid[0]) // tile) * tiles_c
            else:
                labels[sl] = offset + np.arange(m) // size
                offset += -(-m // size)
        return cls.from_labels(p, labels, offset)

    @classmethod
    def from_labels(cls, points, labels: np.ndarray, n_blocks: int, chunk: int = 1 << 21) -> "PointBlocks":
        """Blocks given by ``labels`` (N,) in [0, n_blocks): each block's sphere about its points' centroid (empty
        blocks get radius -1 and are never in a cone)."""
        p = np.asarray(points)
        count = np.bincount(labels, minlength=n_blocks)
        centre = np.column_stack([np.bincount(labels, p[:, k], minlength=n_blocks) for k in range(3)])
        centre /= np.maximum(count, 1)[:, None]
        r2 = np.zeros(n_blocks)
        for s in range(0, len(p), chunk):
            lab = labels[s:s + chunk]
            d = p[s:s + chunk] - centre[lab]
            np.maximum.at(r2, lab, np.einsum("ij,ij->i", d, d))
        radius = np.where(count > 0, np.sqrt(r2) * (1 + 1e-9) + 1e-9, -1.0)
        return cls(centre=centre, radius=radius, size=0, n=len(p), labels=labels)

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
        if self.labels is not None:
            keep &= self.radius >= 0
            return np.flatnonzero(keep[self.labels]).astype(np.int64, copy=False)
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
    unknown_depth : (H, W) float32 depth beyond which a face the scanner never saw may hide things (inf: none;
        :func:`unscanned_depth`)
    """

    index: np.ndarray
    uv: np.ndarray
    depth_m: np.ndarray
    range_m: np.ndarray
    splat_px: np.ndarray
    visible: np.ndarray
    depth_buffer: np.ndarray
    unknown_depth: np.ndarray | None = None

    def visible_index(self) -> np.ndarray:
        return self.index[self.visible]


def view_of_scan(camera: CameraModel, T_body_cam, points_body: np.ndarray, blocks: PointBlocks,
                 sampling: ScanSampling, stations=None, max_range_m: float = np.inf) -> View:
    """Project the scan into one image and decide which points are visible (see the module docstring).

    camera : lens model; T_body_cam : (4, 4) camera pose in the body frame; points_body : (N, 3) float64;
    blocks : :class:`PointBlocks` of ``points_body``; sampling : the scan's :class:`ScanSampling`;
    stations : the scan stations' range images (lasercal.scan.free_space.StationImage), or None: then faces the
    scanner never saw cannot hide anything (:func:`unscanned_depth` is skipped).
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
    unknown = unscanned_depth(camera, T_body_cam, buffer, stations)
    visible &= depth <= unknown[row, col] + OCCLUSION_ABS_M
    return View(index=index, uv=uv, depth_m=depth, range_m=rng_m.astype(np.float32), splat_px=splat,
                visible=visible, depth_buffer=buffer, unknown_depth=unknown)


def unscanned_depth(camera: CameraModel, T_body_cam, buffer: np.ndarray, stations) -> np.ndarray:
    """(H, W) float32: per pixel, the depth along its ray where it first enters space just behind a scanned surface
    that no scan station saw through (:func:`lasercal.scan.free_space.in_object_shadow`), inf where it does not
    before its own surface: anything behind that depth may be hidden by a face the scanner never saw.

    Only pixels with a nearer surface within :data:`UNSCANNED_RADIUS_RAD` in the image are marched (unscanned faces
    lie beside scanned parts of their object), in steps of :data:`UNSCANNED_STEP_M`.
    """
    from .free_space import in_object_shadow

    H, W = buffer.shape
    out = np.full((H, W), np.inf, dtype=np.float32)
    if not stations:
        return out
    f_px = 0.5 * (camera.fx + camera.fy)
    r_px = max(1, int(round(UNSCANNED_RADIUS_RAD * f_px)))
    finite = np.where(np.isfinite(buffer), buffer, np.float32(1e9)).astype(np.float32)
    near = cv2.erode(finite, np.ones((2 * r_px + 1, 2 * r_px + 1), np.uint8))
    k = max(1, int(np.ceil(np.sqrt(H * W / UNSCANNED_MAX_RAYS))))
    if k > 1:   # a block's rays run from its nearest nearby surface to its farthest own surface
        blk = np.ones((k, k), np.uint8)
        far = np.where(finite < 1e8, finite, np.float32(0))
        finite_k = cv2.dilate(far, blk, anchor=(0, 0))[::k, ::k]
        finite_k[finite_k <= 0] = 1e9
        near_k = cv2.erode(near, blk, anchor=(0, 0))[::k, ::k]
    else:
        finite_k, near_k = finite, near
    z_end_k = finite_k - np.maximum(0.3, 0.03 * finite_k)
    hk, wk = finite_k.shape
    cand = np.flatnonzero((((near_k * (1 + UNSCANNED_NEAR_REL) + 0.1) < finite_k) & (z_end_k > near_k)
                           & (finite_k < 1e8)).ravel())
    if cand.size == 0:
        return out
    v, u = np.divmod(cand, wk)
    centre = (k - 1) / 2.0
    rays = camera.unproject(np.column_stack([u * k + centre, v * k + centre]).astype(np.float64))  # z = 1
    T = np.asarray(T_body_cam, dtype=np.float64)
    rays_body = rays @ T[:3, :3].T
    eye = T[:3, 3]
    z = near_k.ravel()[cand].astype(np.float64)
    end = z_end_k.ravel()[cand]
    first = np.full(cand.size, np.inf)
    active = np.arange(cand.size)
    while active.size:
        pts = eye + rays_body[active] * z[active, None]
        hit = in_object_shadow(stations, pts)
        first[active[hit]] = z[active[hit]]
        z[active] += UNSCANNED_STEP_M
        active = active[~hit & (z[active] < end[active])]
    small = np.full(hk * wk, np.inf, dtype=np.float32)
    small[cand] = first
    small = small.reshape(hk, wk)
    if k == 1:
        return small
    big = np.repeat(np.repeat(small, k, axis=0), k, axis=1)[:H, :W]
    # a block's value also covers the neighbouring blocks' border pixels (its rays stood for their centre)
    return cv2.erode(big, np.ones((k + 1, k + 1), np.uint8), borderType=cv2.BORDER_REPLICATE)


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


def points_visible(camera: CameraModel, T_body_cam, view: View, points_body: np.ndarray) -> np.ndarray:
    """(M,) bool: points (not necessarily scan points: edge points between two returns) that fall in the image and
    are not hidden, by the same test as :func:`view_of_scan` against its ``view`` (a splat of one pixel)."""
    T_body_cam = np.asarray(T_body_cam, dtype=np.float64)
    p_cam = transform_to_camera(np.linalg.inv(T_body_cam), points_body, np.float64)
    uv, ok = project_many(camera, p_cam, np.float64)
    ok &= camera.in_image(uv)
    out = np.zeros(len(p_cam), dtype=bool)
    sel = np.flatnonzero(ok)
    if sel.size == 0:
        return out
    buffer = view.depth_buffer
    H, W = buffer.shape
    f_px = 0.5 * (camera.fx + camera.fy)
    nearest = cv2.erode(buffer, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=float(np.inf))
    col = np.clip(np.rint(uv[sel, 0]), 0, W - 1).astype(np.intp)
    row = np.clip(np.rint(uv[sel, 1]), 0, H - 1).astype(np.intp)
    depth = p_cam[sel, 2]
    vis = depth <= nearest[row, col] + occlusion_tolerance_m(depth, 1, 1.0 / f_px, depth_slope(buffer)[row, col])
    if view.unknown_depth is not None:
        vis &= depth <= view.unknown_depth[row, col] + OCCLUSION_ABS_M
    out[sel] = vis
    return out


EDGE_RAY_STEP_M = 0.01
"""Rays just beyond a contour are sampled every centimetre near the contour's own depth (where the unscanned rest
of its object would be: a ray grazing a crease crosses it over a few centimetres only)."""
CONTOUR_OFFSET_PX = 2.0
"""The far side of a contour is tested this far beyond it in the image (past the blur of the edge)."""


def contour_seen(camera: CameraModel, T_body_cam, view: View, edge_points_body: np.ndarray,
                 across_body: np.ndarray, stations=None, depth_m: float = 1.0) -> np.ndarray:
    """(M,) bool: the camera sees a scan depth edge as a contour of its own: just beyond the edge point in the image
    (:data:`CONTOUR_OFFSET_PX` towards ``across_body``, a point beside the contour at its depth) the camera looks
    past the near object, i.e. the depth buffer there is well behind the edge, and the ray there does not cross the
    unknown space behind the near object's scanned surface within ``depth_m`` of the edge (where its unscanned rest
    may be: a crease the camera sees between two faces, or the top of a crate seen from above the scanner)."""
    from .free_space import JUMP_ABS_M, JUMP_REL, in_object_shadow

    T_body_cam = np.asarray(T_body_cam, dtype=np.float64)
    T_cam_body = np.linalg.inv(T_body_cam)
    P = np.asarray(edge_points_body, dtype=np.float64)
    X = np.asarray(across_body, dtype=np.float64)
    p_cam = transform_to_camera(T_cam_body, P, np.float64)
    x_cam = transform_to_camera(T_cam_body, X, np.float64)
    uv_p, ok = project_many(camera, p_cam, np.float64)
    uv_x, ok_x = project_many(camera, x_cam, np.float64)
    step_px = np.linalg.norm(uv_x - uv_p, axis=1)
    out = np.zeros(len(P), dtype=bool)
    ok &= ok_x & (step_px > 1e-6)
    sel = np.flatnonzero(ok)
    if sel.size == 0:
        return out
    s = CONTOUR_OFFSET_PX / step_px[sel]
    q_cam = p_cam[sel] + (x_cam[sel] - p_cam[sel]) * s[:, None]
    uv_q, ok_q = project_many(camera, q_cam, np.float64)
    ok_q &= camera.in_image(uv_q)
    H, W = view.depth_buffer.shape
    col = np.clip(np.rint(uv_q[:, 0]), 0, W - 1).astype(np.intp)
    row = np.clip(np.rint(uv_q[:, 1]), 0, H - 1).astype(np.intp)
    z = p_cam[sel, 2]
    beyond = view.depth_buffer[row, col] > z * (1 + JUMP_REL) + JUMP_ABS_M
    res = ok_q & beyond
    if stations and res.any():
        t_idx = np.flatnonzero(res)
        eye = T_body_cam[:3, 3]
        q_body = q_cam[t_idx] @ T_body_cam[:3, :3].T + eye
        ray = q_body - eye
        d_q = np.linalg.norm(ray, axis=1)
        ray /= d_q[:, None]
        hidden = np.zeros(len(t_idx), dtype=bool)
        n = int(np.ceil((depth_m + 0.05) / EDGE_RAY_STEP_M))
        active = np.arange(len(t_idx))
        for k in range(n):
            t = d_q[active] - 0.05 + k * EDGE_RAY_STEP_M
            hit = in_object_shadow(stations, eye + ray[active] * t[:, None])
            hidden[active[hit]] = True
            active = active[~hit]
            if active.size == 0:
                break
        res[t_idx] &= ~hidden
    out[sel] = res
    return out
