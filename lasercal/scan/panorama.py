"""A scan as a picture to pick in: the organised grid as an intensity (or range) panorama, an unorganised cloud as
a rendered equirectangular view from the scanner origin.

:func:`panorama` -> :class:`Panorama`: an 8-bit image and, per pixel, the index of the scan point shown there
(-1: no return), so a click is a scan point and a 3D point is a pixel. The view is the one from the scanner: up is
the scanner's +z (elevation), azimuth increases to the LEFT (as seen from inside the sphere of the scan, not
mirrored). Grids stored with elevation along the columns are transposed, grids stored bottom-up or azimuth-left
flipped, so every scanner's panorama looks the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_PIXELS = 16_000_000
"""Largest panorama served (a FARO scan at full resolution is 40 Mpx): above it the grid is taken every k-th cell."""
RENDER_MAX_WIDTH = 4096
"""Width cap of the rendered view of an unorganised cloud (px)."""
FAR_ORIGIN_M = 1000.0
"""A cloud whose median point is farther than this from its file origin has no usable scanner position (a
georeferenced PLY): its view is rendered from the points' median instead."""
STRETCH_PERCENTILES = (1.0, 99.0)
"""Intensity stretch to 8 bits: robust minimum and maximum (a few specular returns must not darken the rest)."""


@dataclass(frozen=True, eq=False)
class Panorama:
    """One scan station as an image.

    image : (H, W) uint8 display image (intensity, else range)
    index : (H, W) int64, index into ``Scan.points`` of the point shown at each pixel, -1 where none
    origin : (3,) float64, file frame: the viewpoint (the scanner's position)
    part : index of the scan part (station)
    kind : "grid" (the scanner's organised grid) or "rendered" (an unorganised cloud seen from ``origin``)
    name : the part's name
    """

    image: np.ndarray
    index: np.ndarray
    origin: np.ndarray
    part: int
    kind: str
    name: str

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in px."""
        return int(self.image.shape[1]), int(self.image.shape[0])

    def point_near(self, x: float, y: float, radius_px: float = 3.0) -> int | None:
        """Index of the scan point shown nearest to pixel (x, y) (pixel centres at integers), within
        ``radius_px``; None where there is no return that close."""
        h, w = self.index.shape
        r = int(np.ceil(radius_px))
        xi, yi = int(round(x)), int(round(y))
        x0, x1, y0, y1 = max(xi - r, 0), min(xi + r + 1, w), max(yi - r, 0), min(yi + r + 1, h)
        if x0 >= x1 or y0 >= y1:
            return None
        win = self.index[y0:y1, x0:x1]
        yy, xx = np.nonzero(win >= 0)
        if not len(yy):
            return None
        d2 = (xx + x0 - x) ** 2 + (yy + y0 - y) ** 2
        k = int(np.argmin(d2))
        if d2[k] > radius_px ** 2:
            return None
        return int(win[yy[k], xx[k]])

    def directions(self, points_all):
        """``(tree, pixels, step_rad)``: a KD-tree of the unit directions (from ``origin``) of the shown points,
        their (x, y) pixels, and the angle of one pixel. Built once per panorama (scipy's cKDTree)."""
        cached = self.__dict__.get("_directions")
        if cached is None:
            from scipy.spatial import cKDTree

            yy, xx = np.nonzero(self.index >= 0)
            shown = np.asarray(points_all, float)[self.index[yy, xx]] - self.origin
            dirs = shown / np.linalg.norm(shown, axis=1, keepdims=True)
            cached = (cKDTree(dirs), np.stack([xx, yy], axis=1), _pixel_angle(dirs, self.index.shape))
            self.__dict__["_directions"] = cached
        return cached

    def pixels_of(self, points_file, points_all) -> np.ndarray:
        """(N, 2) px (x, y) where ``points_file`` (N, 3) would appear: the pixel whose scan point (of
        ``points_all``, the scan's points) lies in the direction closest to it, seen from ``origin``; NaN when the
        direction is outside the panorama (more than 2 pixels' angle from any shown point)."""
        pts = np.asarray(points_file, float).reshape(-1, 3)
        out = np.full((len(pts), 2), np.nan)
        if not len(pts) or not (self.index >= 0).any():
            return out
        tree, pix, step = self.directions(points_all)
        t = pts - self.origin
        t = t / np.linalg.norm(t, axis=1, keepdims=True)
        dist, k = tree.query(t, distance_upper_bound=2.0 * step + 1e-9)
        ok = np.isfinite(dist)
        out[ok] = pix[k[ok]]
        return out


def _pixel_angle(dirs: np.ndarray, shape) -> float:
    """A typical angle between neighbouring pixels' directions (rad): the panorama's angular extent over its size."""
    lo, hi = dirs.min(axis=0), dirs.max(axis=0)
    extent = float(np.linalg.norm(hi - lo))
    return max(extent / max(shape), 1e-5)


def _stretch(values: np.ndarray) -> np.ndarray:
    v = np.asarray(values, float)
    ok = np.isfinite(v)
    if not ok.any():
        return np.zeros(v.shape, np.uint8)
    lo, hi = np.percentile(v[ok], STRETCH_PERCENTILES)
    if hi <= lo:
        hi = lo + 1.0
    out = np.clip((v - lo) / (hi - lo), 0.0, 1.0) * 255.0
    return np.where(ok, out, 0).astype(np.uint8)


def _display(values: np.ndarray, index: np.ndarray, ranges: np.ndarray | None) -> np.ndarray:
    img = np.full(index.shape, np.nan)
    ok = index >= 0
    img[ok] = values[index[ok]]
    if ranges is not None:   # a range image: near is bright, log scale so the near field keeps its detail
        img[ok] = -np.log(np.maximum(img[ok], 0.1))
    return _stretch(img)


def _orient(index: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Transpose / flip a grid of point indices so rows go down in elevation and columns left in azimuth."""
    ok = index >= 0
    rr, cc = np.nonzero(ok)
    if len(rr) < 3:
        return index
    p = local[index[ok]]
    el = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
    az = np.unwrap(np.arctan2(p[:, 1], p[:, 0])[np.lexsort((rr, cc))])  # along columns: continuous azimuth
    cc_sorted = np.sort(cc)

    def corr(a, b):
        a, b = a - a.mean(), b - b.mean()
        den = np.sqrt((a * a).sum() * (b * b).sum())
        return float((a * b).sum() / den) if den > 0 else 0.0

    if abs(corr(el, cc)) > abs(corr(el, rr)):
        return _orient(index.T, local)
    if corr(el, rr) > 0:          # row 0 at the bottom
        index = index[::-1]
    if corr(az, cc_sorted.astype(float)) > 0:   # azimuth increases to the right: flip to the inside view
        index = index[:, ::-1]
    return index


def panorama(scan, part: int = 0, *, use_intensity: bool = True) -> Panorama:
    """The panorama of ``scan.parts[part]`` (a :class:`lasercal.scan.read.Scan`); indices are into
    ``scan.points``."""
    p = scan.parts[part]
    start = sum(q.n_points for q in scan.parts[:part])
    T = np.asarray(p.T_file_scan, float)
    origin = T[:3, 3].copy()
    local = (p.points - origin) @ T[:3, :3]
    ranges = np.linalg.norm(local, axis=1)
    values = p.intensity if (use_intensity and p.intensity is not None) else ranges
    is_range = values is ranges
    if p.is_organised:
        row, col = p.organised()
        index = np.full(p.grid, -1, dtype=np.int64)
        index[row, col] = np.arange(p.n_points)
        stride = int(np.ceil(np.sqrt(index.size / MAX_PIXELS))) if index.size > MAX_PIXELS else 1
        index = _orient(index[::stride, ::stride], local)
        image = _display(np.asarray(values, float), index, ranges if is_range else None)
        glob = np.where(index >= 0, index + start, -1)
        return Panorama(image, glob, origin, part, "grid", p.name)
    # unorganised: an equirectangular z-buffer seen from the scanner (or from the points' median)
    if np.median(ranges) > FAR_ORIGIN_M:
        origin = np.median(p.points, axis=0)
        T = np.eye(4)
        local = p.points - origin
        ranges = np.linalg.norm(local, axis=1)
        values = p.intensity if (use_intensity and p.intensity is not None) else ranges
        is_range = values is ranges
    az = np.arctan2(local[:, 1], local[:, 0])
    centre = np.angle(np.exp(1j * az).mean())
    az = (az - centre + np.pi) % (2 * np.pi) - np.pi
    el = np.arctan2(local[:, 2], np.hypot(local[:, 0], local[:, 1]))
    span_az, span_el = max(np.ptp(az), 1e-3), max(np.ptp(el), 1e-3)
    step = max(np.sqrt(span_az * span_el / max(p.n_points, 1)) * 1.5, span_az / RENDER_MAX_WIDTH)
    w, h = int(span_az / step) + 1, int(span_el / step) + 1
    cols = ((az.max() - az) / step).astype(np.int64)            # azimuth increases to the left
    rows = ((el.max() - el) / step).astype(np.int64)
    index = np.full((h, w), -1, dtype=np.int64)
    order = np.argsort(-ranges)                                  # far first: the nearest point is written last
    index[rows[order], cols[order]] = order
    image = _display(np.asarray(values, float), index, ranges if is_range else None)
    glob = np.where(index >= 0, index + start, -1)
    return Panorama(image, glob, origin, part, "rendered", p.name)
