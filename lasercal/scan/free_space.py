"""What the scanner knows to be empty: space between the scanner and the surfaces it hit is free; space just
behind a scanned surface (as seen from the scanner) is unknown, and may hold the unscanned back of that object.

A camera elsewhere sees faces of objects the scanner never saw (the far side of a crate, the limb of a tank). Those
faces have no scan points, so a depth buffer of the scan cannot hide what lies behind them: the wall behind the
crate's unscanned face would show through. :func:`in_object_shadow` tells, for points in space, whether they lie
in that unknown zone of some scan station (within :data:`OBJECT_DEPTH_M` behind the surface the station saw in
that direction, or 1.5 times the object's width there) and no station saw through them.
:mod:`lasercal.scan.visibility` samples each camera ray in front
of a far point there: a ray that crosses the zone may be blocked by an unscanned face, and the point is then not
given to that camera.

Each station is a spherical range image (:class:`StationImage`): the organised grid of the scan when it has one
(the angles of its rows and columns are measured from the points), else the points binned at the scan's own
angular step. Frames: body frame in, the station's own frame (E57 azimuth from +x about +z, elevation from the
xy plane) inside.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

OBJECT_DEPTH_M = 1.0
"""How deep behind a scanned surface an unscanned part of the same object may reach at most (crates, machines,
people: under a metre along a scanner ray); space deeper in a scanner's shadow is taken to be empty."""
DEPTH_PER_WIDTH = 1.5
"""An object is taken to be at most 1.5 times as deep as it is wide (its narrower extent in the scanner's view): a
post 0.2 m wide hides nothing 0.3 m behind it."""
JUMP_REL = 0.03
"""Neighbouring returns more than 3 % (plus JUMP_ABS_M) apart in range belong to different surfaces (object
widths)."""
JUMP_ABS_M = 0.05
SURFACE_MARGIN_M = 0.03
"""A point this close to a scanned surface (in front or behind) is on it (15 sigma of a 2 mm range noise)."""


@dataclass(frozen=True, eq=False)
class StationImage:
    """One scan station as a range image.

    T_station_body : (4, 4) body -> station frame
    az_col : (cols,) increasing (unwrapped) azimuth of each column, rad
    el_row : (rows,) decreasing elevation of each row, rad
    range_min : (rows, cols) float32 range of each cell (the nearest return in it; inf: no return)
    zone_m : (rows, cols) float32 how deep the unknown space behind each cell's surface is taken to be:
        DEPTH_PER_WIDTH times the narrower extent (across rows or columns) of the surface, at most OBJECT_DEPTH_M
    """

    T_station_body: np.ndarray
    az_col: np.ndarray
    el_row: np.ndarray
    range_min: np.ndarray
    zone_m: np.ndarray

    def __post_init__(self):
        # columns and rows at a constant step (a scanner's grid) are looked up by arithmetic, else by interpolation
        for name, ang in (("_col", self.az_col), ("_row", self.el_row)):
            n = len(ang)
            step = (ang[-1] - ang[0]) / max(n - 1, 1)
            linear = n < 2 or np.max(np.abs(ang - (ang[0] + step * np.arange(n)))) < 0.25 * abs(step)
            object.__setattr__(self, name, (float(ang[0]), float(step) if step else 1.0, bool(linear)))

    @staticmethod
    def _index(values, table, spec) -> np.ndarray:
        a0, step, linear = spec
        if linear:
            i = np.rint((values - a0) / step)
        elif table[-1] >= table[0]:
            i = np.rint(np.interp(values, table, np.arange(len(table))))
        else:
            i = np.rint(np.interp(values, table[::-1], np.arange(len(table))[::-1]))
        return np.clip(i, 0, len(table) - 1).astype(np.intp)

    def lookup(self, points_body: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(range, surface range, zone depth, inside)`` (each (M,)) of body points along this station's rays."""
        T = self.T_station_body
        local = (np.asarray(points_body, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        x, y, z = local[:, 0], local[:, 1], local[:, 2]
        rho = np.sqrt(x * x + y * y)
        r = np.sqrt(rho * rho + z * z)
        el = np.arctan2(z, rho)
        step_c, step_r = abs(self._col[1]), abs(self._row[1])
        lo = min(self.az_col[0], self.az_col[-1]) - step_c
        hi = max(self.az_col[0], self.az_col[-1])
        az = lo + np.mod(np.arctan2(y, x) - lo, 2 * np.pi)          # into the unwrapped range of the columns
        e_lo, e_hi = min(self.el_row[0], self.el_row[-1]), max(self.el_row[0], self.el_row[-1])
        inside = (az <= hi + step_c) & (el <= e_hi + step_r) & (el >= e_lo - step_r)
        col = self._index(az, self.az_col, self._col)
        row = self._index(el, self.el_row, self._row)
        return r, self.range_min[row, col], self.zone_m[row, col], inside


ANGLE_SAMPLE = 2_000_000
"""The angles of an organised grid's rows and columns are measured on at most this many of its points."""


def station_image(points_body: np.ndarray, T_body_station: np.ndarray, row=None, col=None, grid=None,
                  step_rad: float | None = None, range_image: np.ndarray | None = None) -> StationImage:
    """The range image of one station from its points (N, 3) in the body frame.

    row, col, grid : the scan's organised grid (as read from E57), or None to bin the points at ``step_rad``.
    range_image : (rows, cols) the grid's range from the station, NaN where no return (the reader's
        lasercal.scan.read.GridImages.range_m), or None to compute it from the points (the same values: a rigid
        transform keeps ranges; giving it saves a pass over the scan).
    """
    T_station_body = np.linalg.inv(np.asarray(T_body_station, dtype=np.float64))
    pts = np.asarray(points_body, dtype=np.float64)
    given = range_image is not None and grid is not None and tuple(np.shape(range_image)) == tuple(grid)
    r = None if given else np.linalg.norm(pts - np.asarray(T_body_station, dtype=np.float64)[:3, 3], axis=1)

    def angles(q):
        local = (T_station_body[:3, :3] @ q.T).T + T_station_body[:3, 3]   # (3, 3) x (3, N): the fast product
        return (np.arctan2(local[:, 1], local[:, 0]),
                np.arctan2(local[:, 2], np.hypot(local[:, 0], local[:, 1])))

    if row is None or grid is None:
        az, el = angles(pts)
        step = float(step_rad or 0.001)
        ref = float(np.angle(np.mean(np.exp(1j * az))))
        az_u = ref + np.mod(az - ref + np.pi, 2 * np.pi) - np.pi
        a0 = az_u.min()
        col = np.floor((az_u - a0) / step).astype(np.int64)
        row = np.floor((el.max() - el) / step).astype(np.int64)
        grid = (int(row.max()) + 1, int(col.max()) + 1)
        az_col = a0 + (np.arange(grid[1]) + 0.5) * step
        el_row = el.max() - (np.arange(grid[0]) + 0.5) * step
    else:
        rows, cols = grid
        # measured angles of the grid, on a subsample: circular mean azimuth per column, mean elevation per row
        sub = slice(None, None, max(1, len(pts) // ANGLE_SAMPLE))
        az, el = angles(pts[sub])
        cs, rs = np.asarray(col[sub], dtype=np.int64), np.asarray(row[sub], dtype=np.int64)
        c_sum = np.bincount(cs, np.cos(az), cols) + 1j * np.bincount(cs, np.sin(az), cols)
        have = np.flatnonzero(np.bincount(cs, minlength=cols) > 0)
        az_col = np.interp(np.arange(cols), have, np.unwrap(np.angle(c_sum[have])))
        e_n = np.bincount(rs, minlength=rows)
        e_have = np.flatnonzero(e_n > 0)
        el_row = np.interp(np.arange(rows), e_have, np.bincount(rs, el, rows)[e_have] / e_n[e_have])
    rows, cols = grid
    if given:
        rng = np.where(np.isnan(range_image), np.float32(np.inf), range_image).astype(np.float32, copy=False)
    else:
        rng = np.full(rows * cols, np.inf, dtype=np.float32)
        np.minimum.at(rng, np.asarray(row, dtype=np.int64) * cols + np.asarray(col, dtype=np.int64),
                      r.astype(np.float32))
        rng = rng.reshape(rows, cols)
    step_c = abs(az_col[-1] - az_col[0]) / max(cols - 1, 1)
    step_r = abs(el_row[0] - el_row[-1]) / max(rows - 1, 1)
    width = np.minimum(_extent_m(rng, step_c, axis=1), _extent_m(rng, step_r, axis=0))
    zone = np.minimum(DEPTH_PER_WIDTH * width, OBJECT_DEPTH_M).astype(np.float32)
    return StationImage(T_station_body, az_col, el_row, rng, zone)


def _extent_m(rng: np.ndarray, step_rad: float, axis: int) -> np.ndarray:
    """(rows, cols) length (m) of the run of one surface through each cell along ``axis`` (runs end at range jumps
    and at cells without a return)."""
    a = rng if axis == 1 else rng.T
    finite = np.isfinite(a)
    jump = np.ones(a.shape, dtype=bool)                          # a run starts at column 0 and after each jump
    with np.errstate(invalid="ignore"):
        jump[:, 1:] = ~(finite[:, 1:] & finite[:, :-1] &
                        (np.abs(a[:, 1:] - a[:, :-1]) <= JUMP_REL * np.minimum(a[:, 1:], a[:, :-1]) + JUMP_ABS_M))
    run = np.cumsum(jump.ravel()).reshape(a.shape) - 1           # run id of each cell, row-major
    length = np.bincount(run.ravel())
    out = (length[run] * step_rad * np.where(finite, a, 0.0)).astype(np.float32)
    return out if axis == 1 else out.T


def in_object_shadow(stations: list[StationImage], points_body: np.ndarray,
                     depth_m: float = OBJECT_DEPTH_M) -> np.ndarray:
    """(M,) bool: the points lie just behind a scanned surface (within ``depth_m``) for some station, and in front
    of the surface of none (no station saw through them)."""
    p = np.asarray(points_body, dtype=np.float64)
    suspicious = np.zeros(len(p), dtype=bool)
    free = np.zeros(len(p), dtype=bool)
    for st in stations:
        r, surface, zone, inside = st.lookup(p)
        free |= inside & (r < surface - SURFACE_MARGIN_M)
        suspicious |= inside & (r > surface + SURFACE_MARGIN_M) & (r <= surface + np.minimum(zone, depth_m))
    return suspicious & ~free
