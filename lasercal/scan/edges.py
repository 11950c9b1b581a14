"""Edges of a laser scan that a camera should also see: depth discontinuities (the near side of an occluding
contour) and intensity edges (reflectance boundaries on one surface), found on each station's grid.

Pairs of neighbouring returns along the grid's rows and columns are tested:

- depth edge: the ranges differ by more than :data:`JUMP_REL` (plus :data:`JUMP_ABS_M`). The edge point is on the
  near surface, along the beam halfway between the two returns (the true contour lies anywhere between the two
  beams, and halfway is its unbiased estimate: the near return itself would sit half a step inside the object on
  every contour), at the near surface's range extrapolated half a step from its last returns. Kept only when the near
  surface is not grazing the scanner just before
  the edge (:data:`GRAZING_SLOPE_MAX`): a grazing near side is the limb of a curved object (post, tank, person),
  whose contour seen from a camera metres away is elsewhere on the surface (the parallax of a limb is about
  ``r (1 - cos(angle between the views))``, pixels for a 0.3 m tank). Its near side must also span
  :data:`MIN_RUN_CELLS` returns (thinner objects give a contour pair a camera cannot separate).
- intensity edge: both returns on one surface (no jump around them, no crease: :data:`KINK_TOL_M`), intensities
  differing by more than
  :data:`INTENSITY_STEP` and by more than the neighbouring pairs (a local maximum along the line); the edge point
  is placed like a depth edge's: along the beam halfway between them, at the nearer surface's range extrapolated
  half a step (the midpoint of a pair across the rim of a feature proud of its background by 2 cm, a poster on a
  wall, would be 1 cm behind the rim and shifted by the parallax between scanner and camera: 0.3 mrad at 14 m
  seen 25 deg apart).

Organised scans use their grid (rowIndex / columnIndex); others are first binned at the scan's angular step as
seen from their station. Frames: body frame in and out (metres).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

JUMP_REL = 0.03
"""Neighbouring returns more than 3 % (plus JUMP_ABS_M) apart in range are on different surfaces: well above the
range noise and the range change of a surface at 85 deg incidence over one step (tan 85 * step, under 1 %)."""
JUMP_ABS_M = 0.05
GRAZING_SLOPE_MAX = 1.7
"""Range change per metre across the near surface just before a depth edge above which it grazes the scanner
(tan 60 deg): the edge is then a limb, not a crease, and is dropped."""
MIN_RUN_CELLS = 3
"""The near side of a depth edge must span this many returns without a jump."""
KINK_TOL_M = 0.012
"""An intensity edge must not sit on a crease: the range steps just before and just after it agree within 1.2 cm
(3 sigma of their difference for a 2 mm range noise). At a crease (the floor meeting a crate) the boundary is
where the two planes meet, which neither return's extrapolation finds; a step with equal slopes on both sides
(the rim of a poster proud of a wall) is kept."""
INTENSITY_STEP = 0.08
"""A reflectance boundary: normalised intensities of neighbours differ by 0.08 (8 sigma of a 0.01 intensity
noise, and more than the change of a smooth surface's return over one step)."""
DEPTH, INTENSITY = 0, 1
KINDS = {DEPTH: "depth", INTENSITY: "intensity"}


@dataclass(frozen=True, eq=False)
class ScanEdges:
    """Edge points of a scan.

    points_body : (M, 3) float64 edge points, body frame
    kind : (M,) int8, DEPTH or INTENSITY
    across_body : (M, 3) float64 a point just across the edge at the edge's own range (on the far return's beam for a
        depth edge: empty space beside the contour; the second return of an intensity pair): with the edge point
        it gives the edge's normal direction in an image, towards the far side
    """

    points_body: np.ndarray
    kind: np.ndarray
    across_body: np.ndarray

    @property
    def n(self) -> int:
        return len(self.points_body)

    def count(self, kind: int) -> int:
        return int(np.count_nonzero(self.kind == kind))


def _grid_of(part_points, origin, row, col, grid, step_rad):
    """(rows, cols) point index grid (-1: no return) of a station, binning unorganised points at ``step_rad``."""
    if row is None or grid is None:
        local = part_points - origin
        az = np.arctan2(local[:, 1], local[:, 0])
        el = np.arctan2(local[:, 2], np.hypot(local[:, 0], local[:, 1]))
        ref = float(np.angle(np.mean(np.exp(1j * az))))
        az = ref + np.mod(az - ref + np.pi, 2 * np.pi) - np.pi
        col = np.floor((az - az.min()) / step_rad).astype(np.int64)
        row = np.floor((el.max() - el) / step_rad).astype(np.int64)
        grid = (int(row.max()) + 1, int(col.max()) + 1)
    index = np.full(grid, -1, dtype=np.int64)
    index[np.asarray(row), np.asarray(col)] = np.arange(len(part_points))
    return index


def _between_beams(near: np.ndarray, other: np.ndarray, origin: np.ndarray, range_m: np.ndarray) -> np.ndarray:
    """The edge between two neighbouring returns: along the beam halfway between them (the boundary lies anywhere
    between the two beams), at ``range_m`` (M,)."""
    mid = (near - origin) / np.linalg.norm(near - origin, axis=1)[:, None] + \
        (other - origin) / np.linalg.norm(other - origin, axis=1)[:, None]
    return origin + mid / np.linalg.norm(mid, axis=1)[:, None] * np.asarray(range_m)[:, None]


def _pairs(index: np.ndarray, rng: np.ndarray, inten: np.ndarray | None, axis: int, points: np.ndarray,
           origin: np.ndarray):
    """Depth and intensity edges between neighbours along ``axis`` of one station's grid."""
    idx = index if axis == 1 else index.T
    rows, cols = idx.shape
    valid = idx >= 0
    r = np.where(valid, rng[np.maximum(idx, 0)], np.nan)
    a, b = r[:, :-1], r[:, 1:]
    both = valid[:, :-1] & valid[:, 1:]
    with np.errstate(invalid="ignore"):
        jump = both & (np.abs(a - b) > JUMP_REL * np.minimum(a, b) + JUMP_ABS_M)
    same = both & ~jump
    out_p, out_k, out_x = [], [], []

    # --- depth edges: the near side of each jump, with its limb and width tests ------------------------------------
    jr, jc = np.nonzero(jump)
    near_left = a[jr, jc] < b[jr, jc]                       # the near return is at column jc (else jc + 1)
    c_near = np.where(near_left, jc, jc + 1)
    c_far = np.where(near_left, jc + 1, jc)
    back = np.where(near_left, -1, 1)                       # direction away from the edge, into the near surface
    ok = np.ones(len(jr), dtype=bool)
    r_near = r[jr, c_near]
    step_m = np.zeros(len(jr))
    for k in range(1, MIN_RUN_CELLS):
        c_k = c_near + back * k
        inside = (c_k >= 0) & (c_k < cols)
        c_k = np.clip(c_k, 0, cols - 1)
        # the pair (c_k, c_k - back) must be on one surface
        lo = np.minimum(c_k, c_k - back * 1)
        lo = np.clip(lo, 0, cols - 2)
        ok &= inside & same[jr, lo]
        if k == 2:
            step_m = r_near - r[jr, c_k]                    # range change over two returns towards the edge
    if MIN_RUN_CELLS >= 3:
        i_near = idx[jr, c_near]
        i_back = idx[jr, np.clip(c_near + 2 * back, 0, cols - 1)]
        lateral = np.linalg.norm(points[np.maximum(i_near, 0)] - points[np.maximum(i_back, 0)], axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            slope = step_m / np.sqrt(np.maximum(lateral ** 2 - step_m ** 2, 1e-12))
        ok &= ~(slope > GRAZING_SLOPE_MAX)
    jr, c_near, c_far, step_m = jr[ok], c_near[ok], c_far[ok], step_m[ok]
    if jr.size:
        i_near, i_far = idx[jr, c_near], idx[jr, c_far]
        # the near surface continues for half a step past its last return: its range there, extrapolated from the
        # last three returns (a face seen obliquely recedes towards its edge; the last return's own range would put
        # the edge nearer the scanner, and a camera elsewhere would see it shifted into the object)
        r_edge = rng[i_near] + 0.25 * np.nan_to_num(step_m)
        out_p.append(_between_beams(points[i_near], points[i_far], origin, r_edge))
        out_k.append(np.full(len(jr), DEPTH, dtype=np.int8))
        d_far = points[i_far] - origin
        out_x.append(origin + d_far / np.linalg.norm(d_far, axis=1)[:, None] * r_edge[:, None])

    # --- intensity edges on one surface -------------------------------------------------------------------------------
    if inten is not None:
        I = np.where(valid, inten[np.maximum(idx, 0)], np.nan)
        dI = np.where(same, np.abs(I[:, 1:] - I[:, :-1]), 0.0)
        prev = np.zeros_like(dI)
        nxt = np.zeros_like(dI)
        prev[:, 1:] = dI[:, :-1]
        nxt[:, :-1] = dI[:, 1:]
        flat_around = np.zeros_like(same)
        flat_around[:, 1:-1] = same[:, :-2] & same[:, 2:]
        no_kink = np.zeros_like(same)
        with np.errstate(invalid="ignore"):
            no_kink[:, 1:-1] = np.abs((r[:, 3:] - r[:, 2:-1]) - (r[:, 1:-2] - r[:, :-3])) <= KINK_TOL_M
        edge = (dI > INTENSITY_STEP) & (dI >= prev) & (dI > nxt) & same & flat_around & no_kink
        er, ec = np.nonzero(edge)
        if er.size:
            ia, ib = idx[er, ec], idx[er, ec + 1]
            a_near = rng[ia] <= rng[ib]
            i_near, i_other = np.where(a_near, ia, ib), np.where(a_near, ib, ia)
            i_back = np.where(a_near, idx[er, np.maximum(ec - 1, 0)], idx[er, np.minimum(ec + 2, cols - 1)])
            # the near surface extrapolated half a step to the boundary: a coplanar boundary (paint on a wall) and
            # the rim of a feature proud of its background (a poster) alike
            r_edge = rng[i_near] + 0.5 * (rng[i_near] - rng[i_back])
            out_p.append(_between_beams(points[i_near], points[i_other], origin, r_edge))
            out_k.append(np.full(len(er), INTENSITY, dtype=np.int8))
            out_x.append(points[i_other])
    return out_p, out_k, out_x


def scan_edges(points_body: np.ndarray, intensity: np.ndarray | None, parts, slices, origins_body,
               step_rad) -> ScanEdges:
    """Edges of every station of a scan (see the module docstring).

    points_body : (N, 3) float64; intensity : (N,) or None; parts : lasercal.scan.read.ScanPart list (grid
    indices); slices : each part's rows of ``points_body``; origins_body : (K, 3); step_rad : (K,) angular steps.
    """
    P, K, X = [], [], []
    for part, sl, origin, step in zip(parts, slices, np.asarray(origins_body), np.atleast_1d(step_rad)):
        pts = points_body[sl]
        if len(pts) < 10:
            continue
        organised = part.is_organised
        index = _grid_of(pts, origin, part.row if organised else None, part.col if organised else None,
                         part.grid if organised else None, float(step))
        rng = np.linalg.norm(pts - origin, axis=1)
        inten = intensity[sl] if intensity is not None else None
        for axis in (1, 0):
            p, k, x = _pairs(index, rng, inten, axis, pts, origin)
            P += p
            K += k
            X += x
    if not P:
        return ScanEdges(np.zeros((0, 3)), np.zeros(0, np.int8), np.zeros((0, 3)))
    return ScanEdges(np.concatenate(P), np.concatenate(K), np.concatenate(X))
