"""One part of a scan as the target search sees it: :class:`PartContext`.

A part's points in a local frame (the file frame shifted by a local origin: UTM coordinates lose precision in the
squares of a fit), its scanner origin when known, and, for organised parts, the grid images (point index, range,
intensity; the reader's own, :class:`lasercal.scan.read.GridImages`) with the grid's angular steps. Candidate
searches walk the images in blocks of rows; fits ask for the points of a window or a neighbourhood.

Also here: the intensity regions of a part (edge-free connected pixels of the grid, or components of a
k-nearest-neighbour graph for unorganised clouds), which the flat-target search starts from.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from . import planar

class PartContext:
    """A part's points in a local frame, its scanner origin and (when organised) its range / intensity images.

    Memory (organised parts, N points on a grid of C cells): the images are 12 C bytes (point index, range,
    intensity); no per-point array is copied: local coordinates, elevations and azimuths are computed for the
    points asked for (:meth:`pts`, :meth:`cos_el`), and whole-cloud passes go chunk by chunk.
    """

    def __init__(self, part, index: int = 0):
        self.part = part
        self.index = index
        points = part.points
        self.points = points
        self.n = len(points)
        T = np.asarray(part.T_file_scan, dtype=np.float64)
        has_pose = not np.allclose(T, np.eye(4))
        self.R_file_scan = T[:3, :3]
        self.station_estimated = False
        if part.is_organised or has_pose:
            self.local_origin = T[:3, 3].copy()
            self.origin = np.zeros(3)  # the scanner, in the local frame
        else:
            from .station import estimate_station

            station = estimate_station(points) if self.n >= 100 else None
            if station is not None:  # a sensor-frame export: the station is where the rings are sharp
                self.local_origin = station
                self.origin = np.zeros(3)
                self.station_estimated = True
            else:
                self.local_origin = np.round(np.median(points, axis=0), 0) if self.n else np.zeros(3)
                self.origin = None
        self._sampling = None
        self._local = None
        self.intensity = part.intensity
        self.grid = None
        self._tree = None
        self._rc = None
        self._regions = None
        if part.is_organised and self.n >= 16:
            self._build_grid(part.row, part.col, tuple(int(v) for v in part.grid), part.images)
        elif self.origin is not None and self.n >= 16:
            # unorganised but from one known station: re-grid it by beam angles and take the fast path
            virtual = self._virtual_grid()
            if virtual is not None:
                self._build_grid(*virtual)

    def sampling(self):
        """The part's angular sampling seen from its station (:func:`lasercal.scan.station.angular_sampling`, on
        every point up to SAMPLING_POINTS, else a stride), or None when the station is unknown; computed once."""
        if self._sampling is None and self.origin is not None:
            from .station import angular_sampling

            idx = np.arange(0, self.n, max(1, self.n // SAMPLING_POINTS))
            self._sampling = angular_sampling(self.scanner_xyz(self.pts(idx)), np.zeros(3)) or False
            if self._sampling and len(idx) < self.n:
                s = self._sampling  # the stride thins each line: scale its azimuth step back
                self._sampling = type(s)(s.azimuth_step_rad * len(idx) / self.n, s.line_spacing_rad, s.n_lines)
        return self._sampling or None

    @property
    def local(self) -> np.ndarray:
        """(N, 3) every point in the local frame (a copy, made on first use: the unorganised paths need it)."""
        if self._local is None:
            self._local = self.points - self.local_origin
        return self._local

    def to_file(self, center_local) -> np.ndarray:
        """(3,) a local point in the file frame."""
        return self.local_origin + np.asarray(center_local, dtype=np.float64)

    def pts(self, idx) -> np.ndarray:
        """(K, 3) points ``idx`` (indices or a mask) in the local frame."""
        if self._local is not None:
            return self._local[idx]
        return self.points[idx] - self.local_origin

    # local frame -> scanner frame directions
    def scanner_xyz(self, local):
        # einsum, not matmul: (N, 3) @ (3, 3) goes through BLAS at ~0.3 us a row here, einsum ~8x faster
        return np.einsum("ij,jk->ik", np.asarray(local) - self.origin, self.R_file_scan)

    def _range_el_az(self, idx):
        """(range, elevation, azimuth) (K,) float64 of points ``idx`` seen from the scanner."""
        s = self.scanner_xyz(self.pts(idx))
        rng = np.linalg.norm(s, axis=1)
        el = np.arcsin(np.clip(s[:, 2] / np.maximum(rng, 1e-9), -1, 1))
        return rng, el, np.arctan2(s[:, 1], s[:, 0])

    def cos_el(self, idx) -> np.ndarray:
        """cos(elevation) of points ``idx`` in the scanner frame."""
        return np.cos(self._range_el_az(np.atleast_1d(idx))[1])

    def azimuth(self, center_local) -> float:
        if self.origin is None:
            return float(np.arctan2(center_local[1], center_local[0]))
        s = self.scanner_xyz(center_local[None])[0]
        return float(np.arctan2(s[1], s[0]))

    def _virtual_grid(self):
        """(row, col, shape) of a spherical grid for an unorganised single-station cloud, or None."""
        from scipy.spatial import cKDTree

        s = self.scanner_xyz(self.local)
        rng = np.linalg.norm(s, axis=1)
        if np.median(rng) > _MAX_STATION_RANGE_M:
            return None
        az = np.arctan2(s[:, 1], s[:, 0])
        el = np.arcsin(np.clip(s[:, 2] / np.maximum(rng, 1e-9), -1, 1))
        dirs = s / np.maximum(rng, 1e-9)[:, None]
        sample = np.random.default_rng(0).choice(self.n, size=min(self.n, 4000), replace=False)
        dist, _ = cKDTree(dirs).query(dirs[sample], k=2)
        step = float(np.median(dist[:, 1]))  # nearest-neighbour angle on a regular grid: the step
        if not step > 0:
            return None
        row = np.rint((el.max() - el) / step).astype(np.int64)
        col = np.rint((az - az.min()) / step).astype(np.int64)
        shape = (int(row.max()) + 1, int(col.max()) + 1)
        if len(np.unique(row)) < VIRTUAL_GRID_MIN_ROW_FILL * shape[0]:  # rings far apart: a multi-beam LiDAR
            return None
        if shape[0] * shape[1] > 4 * self.n + 10_000_000:  # sparse or merged cloud: not one station's grid
            return None
        return row.astype(np.int32), col.astype(np.int32), shape

    def _build_grid(self, row, col, shape, images=None):
        """Take (or build) the grid images of the part and the grid's angular steps.

        ``images``: the reader's :class:`lasercal.scan.read.GridImages` (no copy is made), or None to build them
        here from ``row``, ``col``. A grid whose rows do not follow elevation is turned round (a copy)."""
        from .read import GridImages

        sub = np.arange(0, self.n, max(1, self.n // _GRID_CHECK_POINTS))
        rng_sub, el_sub, _ = self._range_el_az(sub)
        if np.median(rng_sub) > _MAX_STATION_RANGE_M:  # the grid's scanner is not at the pose: unorganised
            return
        if images is None or images.shape != tuple(shape):
            ranges = np.empty(self.n, dtype=np.float32)
            for a in range(0, self.n, _CHUNK):
                d = self.points[a:a + _CHUNK] - self.local_origin
                ranges[a:a + _CHUNK] = np.sqrt(np.einsum("ij,ij->i", d, d))
            images = GridImages.from_points(shape, row, col, ranges, self.intensity)
        # rows must follow elevation (FARO); a transposed grid is turned round
        if _axis_change(row[sub], col[sub], el_sub) == 1:
            row, col = col, row
            images = GridImages(index=np.ascontiguousarray(images.index.T),
                                range_m=np.ascontiguousarray(images.range_m.T),
                                intensity=(None if images.intensity is None
                                           else np.ascontiguousarray(images.intensity.T)))
        idx = images.index
        step_row = _median_step(idx, lambda k: self._range_el_az(k)[1], axis=0)
        step_col = _median_step(idx, lambda k: self._range_el_az(k)[2], axis=1, wrap=True)
        if not (step_row > 0 and step_col > 0):
            return
        self._row, self._col = row, col
        self.grid = {"idx": idx, "range": images.range_m, "intensity": images.intensity, "step_row": step_row,
                     "step_col": step_col}

    def direction_tree(self):
        """KD-tree of the unit directions of every point from the station (scanner frame); built once."""
        if getattr(self, "_dir_tree", None) is None:
            from scipy.spatial import cKDTree

            s = self.scanner_xyz(self.local)
            self._dir_tree = cKDTree(s / np.maximum(np.linalg.norm(s, axis=1), 1e-9)[:, None])
        return self._dir_tree

    def tree(self):
        if self._tree is None:
            from scipy.spatial import cKDTree
            self._tree = cKDTree(self.local)
        return self._tree

    def window(self, r0: float, c0: float, half_rows: float, half_cols: float) -> np.ndarray:
        """Point indices of the grid window centred on (r0, c0)."""
        g = self.grid
        rows, cols = g["idx"].shape
        a, b = max(int(np.floor(r0 - half_rows)), 0), min(int(np.ceil(r0 + half_rows)) + 1, rows)
        c, d = max(int(np.floor(c0 - half_cols)), 0), min(int(np.ceil(c0 + half_cols)) + 1, cols)
        w = g["idx"][a:b, c:d].ravel()
        return w[w >= 0]

    def rc(self) -> np.ndarray:
        """(N, 2) int32 (row, col) of every point in the (possibly transposed) grid."""
        if self._rc is None:
            self._rc = np.column_stack([self._row, self._col]).astype(np.int32)
        return self._rc


_CHUNK = 1 << 18
"""Points or image cells per step of a whole-scan pass: bounds the temporaries (~2 MB each) at any scan size
(numpy's per-call cost is still small against a quarter million cells)."""
_GRID_CHECK_POINTS = 20_000
"""Points sampled to check that an organised part's scanner sits at its pose and which grid axis is elevation."""
_STEP_SAMPLE_CELLS = 50_000
"""Cells drawn to estimate a grid's angular steps (a median over about as many neighbour pairs)."""
_MAX_STATION_RANGE_M = 5000.0
"""A part whose median range from its pose exceeds this is not seen from that pose (a merged or georeferenced
cloud without its station): it is treated as unorganised."""


def _row_blocks(rows: int, cols: int):
    """(start, stop) row ranges of about _CHUNK cells."""
    step = max(1, _CHUNK // max(cols, 1))
    return [(a, min(a + step, rows)) for a in range(0, rows, step)]


def _axis_change(row, col, el) -> int:
    """Which grid axis (0 rows, 1 cols) elevation changes along the most, from a sample of points."""
    A = np.column_stack([row.astype(float), col.astype(float), np.ones(len(row))])
    coef, *_ = np.linalg.lstsq(A, el, rcond=None)
    return 0 if abs(coef[0]) >= abs(coef[1]) else 1


def _median_step(idx, angle_of, axis: int, wrap: bool = False) -> float:
    """Median |angle difference| between neighbouring points along ``axis`` of the index image.

    ``angle_of(k)`` gives the angle of points ``k``. Estimated from random neighbour pairs (``_STEP_SAMPLE_CELLS``
    cells drawn, the pairs with two returns kept): the median of a regular grid's step needs no more, and the cost
    no longer grows with the scan.
    """
    rows, cols = idx.shape
    n_rows, n_cols = (rows - 1, cols) if axis == 0 else (rows, cols - 1)
    if n_rows <= 0 or n_cols <= 0:
        return float("nan")
    if n_rows * n_cols <= _STEP_SAMPLE_CELLS:
        r, c = np.divmod(np.arange(n_rows * n_cols), n_cols)
    else:
        draw = np.random.default_rng(0).integers(0, n_rows * n_cols, _STEP_SAMPLE_CELLS)
        r, c = np.divmod(draw, n_cols)
    a = idx[r, c]
    b = idx[r + 1, c] if axis == 0 else idx[r, c + 1]
    ok = (a >= 0) & (b >= 0)
    if not np.any(ok):
        return float("nan")
    d = angle_of(b[ok]) - angle_of(a[ok])
    if wrap:
        d = np.angle(np.exp(1j * d))
    return float(np.median(np.abs(d)))



def _neighbourhood(ctx: PartContext, center_local, reach: float, pix=None) -> np.ndarray:
    """Indices of the points within ``reach`` of ``center_local``; ``pix`` (row, col) of it on the grid."""
    if ctx.grid is not None:
        g = ctx.grid
        r0, c0 = pix
        s = ctx.scanner_xyz(np.asarray(center_local)[None])[0]
        rng = float(np.linalg.norm(s))
        cos_el = np.hypot(s[0], s[1]) / max(rng, 1e-9)
        ang = reach / max(rng, 1e-3)
        w = ctx.window(r0, c0, ang / g["step_row"] + 1, ang / (g["step_col"] * max(cos_el, 0.05)) + 1)
    else:
        w = np.asarray(ctx.tree().query_ball_point(center_local, reach), dtype=np.int64)
    if len(w):
        w = w[np.linalg.norm(ctx.pts(w) - center_local, axis=1) < reach]
    return w


def _pairs_within(points, max_dist: float, ids) -> list[tuple[int, int]]:
    """Pairs ``(ids[i], ids[j])``, i < j in lexicographic order, of points closer than about ``max_dist``
    (a KD-tree pre-selection with 1 % slack: the caller applies the exact test)."""
    if len(ids) < 2:
        return []
    from scipy.spatial import cKDTree

    pairs = cKDTree(points).query_pairs(1.01 * max_dist, output_type="ndarray")
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    return [(ids[i], ids[j]) for i, j in pairs.tolist()]



SAMPLING_POINTS = 200_000
"""Points used to measure an unorganised part's angular sampling."""
VIRTUAL_GRID_MIN_ROW_FILL = 0.5
"""An unorganised single-station cloud is re-gridded by beam angles only when at least this fraction of the rows of
the grid holds points: a multi-beam LiDAR's rings, degrees apart at a fraction of a degree of azimuth step, are no
grid (its rows would be mostly empty)."""
RANGE_JUMP_STEPS = 5.0
"""A range jump between neighbouring pixels is an edge when it exceeds this many times range * step (and 2 cm): a
surface inclined up to 79 deg (tan = 5) stays one region, beyond the flat targets' incidence limit and its margin
(find_flat: regions seen more obliquely are no candidates, so a floor seen at grazing incidence, whose rows would
otherwise split into square fragments, costs nothing)."""


def _grid_regions(ctx: PartContext) -> dict:
    """Intensity regions of the grid, once per part: ``labels`` (rows, cols) int32 (0: edge / none), ``n``,
    and per label ``count`` (pixels) and ``area_m2`` (sum of the pixels' footprints at normal incidence,
    range^2 * step_row * step_col * cos(elevation): at most the region's true area)."""
    g = ctx.grid
    if "regions" not in g:
        free, _ = planar.edge_free_mask_grid(g["intensity"], g["range"],
                                             range_jump_per_m=RANGE_JUMP_STEPS * max(g["step_row"], g["step_col"]))
        lab_img, n = ndimage.label(free)
        del free
        rows, cols = lab_img.shape
        cos_el_rows = _row_cos_el(ctx)
        count = np.zeros(n + 1)
        area = np.zeros(n + 1)
        for r0, r1 in _row_blocks(rows, cols):
            lab = lab_img[r0:r1].ravel()
            on = lab > 0
            n_on = int(np.count_nonzero(on))
            count[0] += len(lab) - n_on
            if n_on == 0:
                continue
            # the block's labels span lo..hi: its counts are summed over that span, not over all n labels (a full
            # dome holds ~10^5 regions, and two (n + 1)-long sums a block were half this pass)
            lab_on = lab[on]
            lo, hi = int(lab_on.min()), int(lab_on.max())
            rng = g["range"][r0:r1].astype(np.float64)
            foot = (rng * rng * cos_el_rows[r0:r1, None]).ravel()[on]
            count[lo:hi + 1] += np.bincount(lab_on - lo, minlength=hi - lo + 1)
            area[lo:hi + 1] += np.bincount(lab_on - lo, weights=foot, minlength=hi - lo + 1)
        area *= g["step_row"] * g["step_col"]
        g["regions"] = {"labels": lab_img, "n": int(n), "count": count, "area_m2": area}
    return g["regions"]


def _row_cos_el(ctx: PartContext) -> np.ndarray:
    """(rows,) cos(elevation) of each grid row (rows follow elevation), from one point of the row; 1 if empty."""
    idx = ctx.grid["idx"]
    rows, cols = idx.shape
    first = np.full(rows, -1, dtype=np.int64)
    for r0, r1 in _row_blocks(rows, cols):
        has = idx[r0:r1] >= 0
        j = np.argmax(has, axis=1)
        k = idx[r0:r1][np.arange(r1 - r0), j]
        first[r0:r1] = np.where(has[np.arange(r1 - r0), j], k, -1)
    out = np.ones(rows)
    ok = first >= 0
    if np.any(ok):
        out[ok] = ctx.cos_el(first[ok])
    return out


def _grid_region_points(ctx: PartContext, expected_std_m: float, min_count: int):
    """The points of the grid regions that can be a flat target of in-plane std ``expected_std_m``.

    Regions are dropped before their moments are computed when they have fewer than ``min_count`` pixels, or
    more than 64 pixels AND a footprint area above twice the largest area :func:`planar.blob_kind` accepts
    (:func:`planar.blob_max_area`): the ground, walls and hulls, which hold most of the scan. Every region that
    could pass blob_kind is kept whole, so the statistics of the kept regions are those of the full pass.

    Returns ``(labels (M,) int64, point indices (M,) ascending, pixel (row, col) (M, 2) float64, n_labels,
    spacing_of)``.
    """
    g = ctx.grid
    reg = _grid_regions(ctx)
    lab_img, n = reg["labels"], reg["n"]
    possible = (reg["count"] >= min_count) & ((reg["count"] <= 64)
                                             | (reg["area_m2"] <= 2 * planar.blob_max_area(expected_std_m)))
    possible[0] = False
    rows, cols = lab_img.shape
    flat = np.concatenate([np.flatnonzero(possible[lab_img[r0:r1].ravel()]) + r0 * cols
                           for r0, r1 in _row_blocks(rows, cols)] or [np.zeros(0, np.int64)])
    pidx = g["idx"].ravel()[flat]
    order = np.argsort(pidx, kind="stable")  # point order, as the whole-cloud pass summed them
    pidx, flat = pidx[order], flat[order]
    labels = lab_img.ravel()[flat].astype(np.int64)
    pix_rc = np.column_stack([flat // cols, flat % cols]).astype(np.float64)
    step = np.sqrt(g["step_row"] * g["step_col"])

    def spacing_of(c):
        return float(np.linalg.norm(c - ctx.origin) * step)

    return labels, pidx, pix_rc, n, spacing_of


def _intensity_regions(ctx: PartContext, size: float):
    """Labels (N,) int of intensity regions of an unorganised part's points (0: edge / none), their count, and a
    function centre -> point spacing there. (Organised parts: :func:`_grid_region_points`.)"""
    labels, n, spacing = _cloud_regions(ctx, size)
    return labels, n, lambda c: spacing


def _cloud_regions(ctx: PartContext, size: float):
    """Intensity regions of an unorganised cloud on its k-nearest-neighbour graph, restricted to the points near
    intensity contrast (voxels of side size/4 whose intensity range is large, and their neighbours)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if getattr(ctx, "_regions", None) is not None and ctx._regions[0] == size:
        return ctx._regions[1:]
    pts, I = ctx.local, ctx.intensity.astype(np.float64)
    voxel = size / 4
    key = np.floor(pts / voxel).astype(np.int64)
    key -= key.min(axis=0)
    span = key.max(axis=0) + 3
    flat = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]
    uniq, inv = np.unique(flat, return_inverse=True)
    inv = inv.ravel()
    vmin = np.full(len(uniq), np.inf)
    vmax = np.full(len(uniq), -np.inf)
    np.minimum.at(vmin, inv, I)
    np.maximum.at(vmax, inv, I)
    contrast = (vmax - vmin) > 0.2 * np.maximum(vmax, 1e-6)
    hot = set(uniq[contrast].tolist())
    offsets = [(dx * span[1] + dy) * span[2] + dz for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)]
    near = {k + o for k in hot for o in offsets}
    cand = np.isin(flat, np.fromiter(near, dtype=np.int64, count=len(near))) if near else np.zeros(len(pts), bool)
    ci = np.nonzero(cand)[0]
    labels = np.zeros(ctx.n, dtype=np.int64)
    if len(ci) < 8:
        ctx._regions = (size, labels, 0, 0.005)
        return labels, 0, 0.005
    from scipy.spatial import cKDTree

    sub = pts[ci]
    tree = cKDTree(sub)
    k = min(9, len(ci))
    dist, nb = tree.query(sub, k=k)
    spacing = float(np.median(dist[:, 1]))
    # sigma of the intensity noise from nearest-neighbour differences
    dI1 = np.abs(I[ci] - I[ci][nb[:, 1]])
    sigma_I = max(1.4826 * np.median(dI1) / np.sqrt(2), 1e-3)
    Ia, Ib = I[ci][:, None], I[ci][nb]
    dI = np.abs(Ia - Ib)
    edge = (dI > 0.2 * np.fmax(Ia, Ib)) & (dI > 5 * sigma_I) & (dist < 3 * spacing)
    edge_pt = np.any(edge[:, 1:5], axis=1)
    keep = ~edge_pt
    ii = np.repeat(np.arange(len(ci)), k - 1)
    jj = nb[:, 1:].ravel()
    good = (dist[:, 1:].ravel() < 2.5 * spacing) & keep[ii] & keep[jj] & ~edge[:, 1:].ravel()
    graph = coo_matrix((np.ones(np.count_nonzero(good)), (ii[good], jj[good])), shape=(len(ci), len(ci)))
    n, lab = connected_components(graph, directed=False)
    lab = lab + 1
    lab[~keep] = 0
    labels[ci] = lab
    ctx._regions = (size, labels, int(n), spacing)
    return labels, int(n), spacing
