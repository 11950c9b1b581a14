"""Find targets in a laser scan, with covariances: :func:`detect_targets`.

Kinds (FORMATS.md "Target spec"): spheres of a known diameter, two-by-two checkerboard quadrant targets of side
``size_m``, flat disks of a known diameter. Every detection is a :class:`ScanTarget` in the FILE frame (float64: UTM
coordinates keep their millimetres) with a 3x3 covariance from its fit.

Two paths, same fits (:mod:`lasercal.scan.sphere`, :mod:`lasercal.scan.planar`):

- FAST PATH, organised scans (E57 rowIndex/columnIndex, organised PCD): the points are scattered into the
  scanner's range / intensity images, candidates are found with whole-image numpy / scipy.ndimage operations, and
  only candidate neighbourhoods are fitted. Cost: a few passes over the image, below the cost of reading the file.
- GENERAL PATH, unorganised clouds (PLY, LAS, XYZ, or parts without a grid): normal voting (spheres) and intensity
  regions on a k-nearest-neighbour graph (flat targets), candidates fitted the same way.

The scanner position of a part is the translation of its ``T_file_scan`` for organised parts and for parts with a
pose; otherwise it is unknown and the fits fall back to isotropic surface residuals.

Checks that keep false targets out: the fitted sphere must explain its silhouette (no points seen THROUGH it:
"free-space violations"), hold at least half the points a sphere there should show, fit at the noise level; flat
targets must be planar, of the right size, show high intensity contrast explained by the model, four quadrants of
at least 4 points each (checkerboard) at an incidence below ``max_incidence_deg``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy import ndimage

from ..errors import InputError
from . import planar, sphere
from .noise import TlsNoise

Progress = Callable[[int, int], None]
KIND_ORDER = ("sphere", "checkerboard", "circle")


@dataclass(frozen=True)
class ScanTarget:
    """One target found in the scan.

    id : "T01", "T02", ... (by part, then kind, then azimuth)
    kind : "sphere" | "checkerboard" | "circle"
    center : (3,) float64, FILE frame, metres (centre of the sphere / the quadrant crossing / the disk)
    cov : (3, 3) float64 covariance of ``center``, m^2
    n_points : points in the final fit
    rms_m : RMS residual, metres (sphere: range residuals along the rays; flat: distance to the fitted plane)
    normal : (3,) unit normal of a flat target, towards the scanner; zeros for spheres
    part : index of the scan (``Scan.parts``) it was found in
    """

    id: str
    kind: str
    center: np.ndarray
    cov: np.ndarray
    n_points: int
    rms_m: float
    normal: np.ndarray
    part: int

    @property
    def sigma_m(self) -> np.ndarray:
        """(3,) standard deviations of x, y, z, metres."""
        return np.sqrt(np.clip(np.diag(self.cov), 0.0, None))


@dataclass(frozen=True)
class DetectOptions:
    """Tuning of :func:`detect_targets` (defaults: FARO Focus3D class, 2 mm range noise).

    Noise model (:mod:`lasercal.scan.noise`, :class:`~lasercal.scan.noise.TlsNoise`):
    range_sigma_m : range noise at normal incidence (on a return of ``reference_intensity``); covariances are the
        model's, scaled up by each fit's variance factor when its residuals are larger
    grazing_exponent : noise grows as 1 / cos(incidence) ** exponent
    intensity_exponent, reference_intensity : noise grows as (reference_intensity / intensity) ** exponent
    encoder_sigma_rad : angular noise of each point, radians
    beam_diameter_m, beam_divergence_rad : the beam's spot (edge blur, mixed pixels)
    angular_floor_rad, range_floor_m : per-target floor of the covariance (across / along the ray)

    Tests:
    min_points : fewer supporting points than this and a candidate is dropped
    min_coverage : a sphere must show at least this fraction of the points the grid should put on it
    max_incidence_deg : flat targets seen more obliquely are dropped. CONVENTIONS.md asks for <= 45 deg when
        targets are set up; a target found at a steeper angle is still measured (its covariance grows with the
        spacing along its tilted axis), up to this limit where the quadrants' points get too sparse and mixed
    min_quadrant_points : points per quadrant of a checkerboard (and a quarter of the points inside a disk)
    min_quadrant_spacings : a quadrant must be at least this many point spacings wide (along its tilted axis) to
        be searched for: candidates are the quadrants' edge-free cores, one pixel in from every edge, and a
        narrower quadrant leaves a core of one or two pixels, which any speck of texture matches. 4 spacings is
        >= 16 points a quadrant; 0.1 deg finds 200 mm targets out to ~14 m.
    min_disk_spacings : the same for a disk's diameter; 4.5 spacings is >= 16 points on the disk (4 a quadrant),
        which the disk's free-radius check needs to tell a disk of the right size from another dark blob.
    size_ratio : checkerboards whose fitted side lies within [size / ratio, size * ratio] of the given one are
        found (their fitted size is reported): prints are scaled, the spec is misremembered
    """

    range_sigma_m: float = 0.002
    grazing_exponent: float = 0.5
    intensity_exponent: float = 0.0
    reference_intensity: float = 0.8
    encoder_sigma_rad: float = 0.0
    beam_diameter_m: float = 0.0038
    beam_divergence_rad: float = 0.00019
    angular_floor_rad: float = 5e-6
    range_floor_m: float = 1e-4
    min_points: int = 12
    min_coverage: float = 0.5
    max_incidence_deg: float = 70.0
    min_quadrant_points: int = 4
    min_quadrant_spacings: float = 4.0
    min_disk_spacings: float = 4.5
    size_ratio: float = 1.6

    @property
    def noise(self) -> TlsNoise:
        """The noise model these options describe."""
        return TlsNoise(range_sigma_m=self.range_sigma_m, grazing_exponent=self.grazing_exponent,
                        intensity_exponent=self.intensity_exponent, reference_intensity=self.reference_intensity,
                        encoder_sigma_rad=self.encoder_sigma_rad, beam_diameter_m=self.beam_diameter_m,
                        beam_divergence_rad=self.beam_divergence_rad, angular_floor_rad=self.angular_floor_rad,
                        range_floor_m=self.range_floor_m)


@dataclass
class _Found:
    kind: str
    center_local: np.ndarray
    cov: np.ndarray
    n_points: int
    rms_m: float
    normal: np.ndarray = field(default_factory=lambda: np.zeros(3))


# --- spec --------------------------------------------------------------------------------------------------------

def _specs(spec) -> list[tuple[str, float]]:
    """Normalise ``spec`` (TargetSpec, dict, or a sequence of them) to ``[(kind, size_m)]``."""
    items = spec if isinstance(spec, (list, tuple)) else [spec]
    out = []
    for s in items:
        if isinstance(s, dict):
            kind = s.get("kind")
            size = s.get("size_m") if kind == "checkerboard" else s.get("diameter_m")
        else:
            kind = getattr(s, "kind", None)
            size = getattr(s, "size_m", None) if kind == "checkerboard" else getattr(s, "diameter_m", None)
        if kind == "picked":
            raise InputError("targets of kind 'picked' are not detected in the scan",
                             fix="read them with lasercal.scan.read_picks, or give kind sphere|checkerboard|circle")
        if kind not in KIND_ORDER:
            raise InputError(f"unknown target kind {kind!r}", fix=f"use one of {', '.join(KIND_ORDER)}")
        if size is None or not np.isfinite(size) or not 0.005 <= float(size) <= 2.0:
            key = "size_m" if kind == "checkerboard" else "diameter_m"
            raise InputError(f"target {key}={size!r} is not a size in metres",
                             fix=f"give {key} in metres, e.g. {0.2 if kind == 'checkerboard' else 0.145}")
        out.append((kind, float(size)))
    if not out:
        raise InputError("no target kind given", fix="give at least one {kind: sphere, diameter_m: 0.145}")
    return out


# --- entry point -------------------------------------------------------------------------------------------------

def detect_targets(scan, spec, progress: Progress | None = None,
                   options: DetectOptions | None = None) -> list[ScanTarget]:
    """Find the targets of ``spec`` in every part of ``scan``.

    Parameters
    ----------
    scan : lasercal.scan.read.Scan
    spec : TargetSpec or dict ``{kind, diameter_m | size_m}``, or a sequence of them (several kinds in one pass)
    progress : optional ``progress(done, total)`` called as parts and stages finish
    options : DetectOptions

    Returns
    -------
    list of ScanTarget, file frame, ids T01.. by part, kind and azimuth. Empty when nothing was found.
    """
    specs = _specs(spec)
    options = options or DetectOptions()
    total = max(len(scan.parts) * (1 + len(specs)), 1)
    done = 0
    found: list[tuple[int, float, int, _Found, np.ndarray]] = []
    for ip, part in enumerate(scan.parts):
        ctx = _PartContext(part)
        done += 1
        if progress is not None:
            progress(done, total)
        for kind, size in specs:
            if ctx.n == 0:
                hits = []
            elif kind == "sphere":
                hits = _spheres(ctx, size / 2, options)
            else:
                hits = _flat(ctx, kind, size, options)
            for h in hits:
                found.append((ip, KIND_ORDER.index(kind), ctx.azimuth(h.center_local), h, ctx.local_origin))
            done += 1
            if progress is not None:
                progress(done, total)
    found.sort(key=lambda f: (f[0], f[1], f[2]))
    out = []
    for k, (ip, _, _, h, local_origin) in enumerate(found, start=1):
        out.append(ScanTarget(id=f"T{k:02d}", kind=h.kind, center=local_origin + h.center_local, cov=h.cov,
                              n_points=int(h.n_points), rms_m=float(h.rms_m), normal=np.asarray(h.normal, float),
                              part=ip))
    return out


# --- one part ----------------------------------------------------------------------------------------------------

class _PartContext:
    """A part's points in a local frame, its scanner origin and (when organised) its range / intensity images.

    Memory (organised parts, N points on a grid of C cells): the images are 12 C bytes (point index, range,
    intensity); no per-point array is copied: local coordinates, elevations and azimuths are computed for the
    points asked for (:meth:`pts`, :meth:`cos_el`), and whole-cloud passes go chunk by chunk.
    """

    def __init__(self, part):
        self.part = part
        points = part.points
        self.points = points
        self.n = len(points)
        T = np.asarray(part.T_file_scan, dtype=np.float64)
        has_pose = not np.allclose(T, np.eye(4))
        self.R_file_scan = T[:3, :3]
        if part.is_organised or has_pose:
            self.local_origin = T[:3, 3].copy()
            self.origin = np.zeros(3)  # the scanner, in the local frame
        else:
            self.local_origin = np.round(np.median(points, axis=0), 0) if self.n else np.zeros(3)
            self.origin = None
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

    @property
    def local(self) -> np.ndarray:
        """(N, 3) every point in the local frame (a copy, made on first use: the unorganised paths need it)."""
        if self._local is None:
            self._local = self.points - self.local_origin
        return self._local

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
                                intensity=None if images.intensity is None else np.ascontiguousarray(images.intensity.T))
        idx = images.index
        step_row = _median_step(idx, lambda k: self._range_el_az(k)[1], axis=0)
        step_col = _median_step(idx, lambda k: self._range_el_az(k)[2], axis=1, wrap=True)
        if not (step_row > 0 and step_col > 0):
            return
        self._row, self._col = row, col
        self.grid = {"idx": idx, "range": images.range_m, "intensity": images.intensity, "step_row": step_row,
                     "step_col": step_col}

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


_CHUNK = 1 << 20
"""Points or image cells per step of a whole-scan pass: bounds the temporaries (~10 MB each) at any scan size."""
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


# --- spheres -----------------------------------------------------------------------------------------------------

def _spheres(ctx: _PartContext, radius: float, opt: DetectOptions) -> list[_Found]:
    fits = []
    if ctx.grid is not None:
        g = ctx.grid

        def cos_el_of(ri, ci):
            return ctx.cos_el(g["idx"][ri, ci])

        seeds = sphere.sphere_seeds_grid(g["range"], cos_el_of, g["step_row"], g["step_col"], radius)
        for ri, ci in seeds:
            k = g["idx"][ri, ci]
            p = ctx.pts(k)
            u = (p - ctx.origin) / np.linalg.norm(p - ctx.origin)
            d = float(g["range"][ri, ci])
            c0 = ctx.origin + u * (d + radius)
            alpha = np.arcsin(min(radius / (d + radius), 1.0))
            cos_el = max(ctx.cos_el(k)[0], 0.05)
            w = ctx.window(ri, ci, 1.7 * alpha / g["step_row"], 1.7 * alpha / (g["step_col"] * cos_el))
            f = _fit_and_check_sphere(ctx, w, radius, c0, opt, grid=True)
            if f is not None:
                fits.append(f)
    else:
        seeds = sphere.sphere_seeds_cloud(ctx.local, radius, ctx.origin)
        tree = ctx.tree()
        for c0 in seeds:
            w = np.asarray(tree.query_ball_point(c0, 2.0 * radius), dtype=np.int64)
            if len(w) < opt.min_points:
                continue
            f = _fit_and_check_sphere(ctx, w, radius, c0, opt, grid=False)
            if f is not None:
                fits.append(f)
    return _dedupe(fits, radius)


_PRECHECK_POINTS = 256
"""Points of a seed's neighbourhood the cheap rejection tests use (a strided subsample)."""
_FIRST_PASS_POINTS = 2048
"""At most this many points (strided) in the first sphere fit, from the guessed centre."""
_FINAL_POINTS = 8192
"""At most this many points (strided) in the final fit: a near sphere holds tens of thousands, and past a few
thousand the centre is bias- not noise-limited (its sigma ~ 2 mm / sqrt(n) is then below 0.03 mm)."""


def _strided(pts: np.ndarray, cap: int) -> np.ndarray:
    return pts if len(pts) <= cap else pts[::-(-len(pts) // cap)]


def _planar_patch(pts: np.ndarray, opt: DetectOptions) -> bool:
    """True when nearly all of ``pts`` lie on one plane at the noise level: a floor or wall patch, not a sphere
    (a sphere's front within R + 3 cm of its centre departs from any plane by a good fraction of R)."""
    plane = planar.fit_plane(pts)
    if plane is None:
        return False
    _, _, rms, inl = plane
    return rms < 3 * opt.range_sigma_m and np.count_nonzero(inl) >= 0.85 * len(pts)


def _fit_and_check_sphere(ctx, w, radius, c0, opt: DetectOptions, grid: bool) -> _Found | None:
    """Fit a sphere of ``radius`` near ``c0`` to the points ``w`` (indices) and run the tests that keep false
    spheres out; the _Found, or None."""
    nbhd = ctx.pts(w)
    inten = ctx.intensity[w] if ctx.intensity is not None else None
    noise = opt.noise
    near = np.linalg.norm(nbhd - c0, axis=1) < radius + 0.03
    pts = nbhd[near]
    pts_i = inten[near] if inten is not None else None
    if len(pts) < opt.min_points:
        return None
    # cheap rejections on a subsample before any fit on all points: most seeds are noise minima of the floor
    if len(pts) > _PRECHECK_POINTS:
        sub = _strided(pts, _PRECHECK_POINTS)
        if _planar_patch(sub, opt):
            return None
        quick = sphere.fit_sphere(sub, radius, c0, ctx.origin, noise=noise,
                                  intensity=_strided(pts_i, _PRECHECK_POINTS) if pts_i is not None else None,
                                  gate_m=radius / 3, max_outer=3)
        if quick is None or quick.sigma0_m > 4 * opt.range_sigma_m or np.linalg.norm(quick.center - c0) > radius:
            return None
        c0_fit = quick.center
    else:
        c0_fit = c0
    fit = sphere.fit_sphere(_strided(pts, _FIRST_PASS_POINTS), radius, c0_fit, ctx.origin, noise=noise,
                            intensity=_strided(pts_i, _FIRST_PASS_POINTS) if pts_i is not None else None,
                            gate_m=radius / 3)
    if fit is None or not fit.converged and np.linalg.norm(fit.center - c0) > radius:
        return None
    # second pass around the fitted centre (the first window was centred on a guess)
    shell = np.abs(np.linalg.norm(nbhd - fit.center, axis=1) - radius) < 0.02
    pts = _strided(nbhd[shell], _FINAL_POINTS)
    pts_i = _strided(inten[shell], _FINAL_POINTS) if inten is not None else None
    if len(pts) < opt.min_points:
        return None
    fit = sphere.fit_sphere(pts, radius, fit.center, ctx.origin, noise=noise, intensity=pts_i, gate_m=0.01)
    if fit is None or fit.n_points < opt.min_points or np.linalg.norm(fit.center - c0) > radius:
        return None
    if fit.sigma0_m > 3 * opt.range_sigma_m:
        return None
    if not np.all(np.isfinite(fit.cov)) or np.sqrt(np.trace(fit.cov)) > radius / 5:
        return None
    if ctx.origin is not None:
        sup = sphere.sphere_support(nbhd, fit.center, radius, ctx.origin, fit.sigma0_m)
        if sup["violations"] > max(2, 0.05 * sup["support"]):
            return None
        # most beams through the silhouette end on the sphere (a sphere hidden behind a surface is no target)
        if sup["support"] < 0.5 * (sup["support"] + sup["occluded"] + sup["violations"]):
            return None
        if grid:
            g = ctx.grid
            dist = np.linalg.norm(fit.center - ctx.origin)
            alpha = np.arcsin(min(radius / dist, 1.0))
            s = ctx.scanner_xyz(fit.center[None])[0]
            cos_el = max(np.sqrt(s[0] ** 2 + s[1] ** 2) / dist, 0.05)
            expected = np.pi * alpha ** 2 * (1 - sphere.MIN_COS_INCIDENCE ** 2) / (g["step_row"] * g["step_col"]
                                                                                     * cos_el)
            if fit.n_points + sup["occluded"] < opt.min_coverage * expected:
                return None
    normals = (pts[fit.inliers] - fit.center) / radius
    if np.linalg.norm(normals.mean(axis=0)) > 0.93:  # a cap narrower than ~40 deg: a bump on a surface
        return None
    return _Found("sphere", fit.center, fit.cov, fit.n_points, fit.rms_m)


def _dedupe(fits: list[_Found], min_sep: float) -> list[_Found]:
    fits = sorted(fits, key=lambda f: -f.n_points)
    kept: list[_Found] = []
    for f in fits:
        if all(np.linalg.norm(f.center_local - k.center_local) > min_sep for k in kept):
            kept.append(f)
    return kept


# --- flat targets ------------------------------------------------------------------------------------------------

def _flat(ctx: _PartContext, kind: str, size: float, opt: DetectOptions) -> list[_Found]:
    if ctx.intensity is None:
        return []
    expected_std = (size / 2) / np.sqrt(12) if kind == "checkerboard" else (size / 2) / 2
    min_count = opt.min_quadrant_points
    # a quadrant may be cut by an occluder (a post in front): its fragments down to one pixel can still pair with
    # a whole dark quadrant (the fit then decides), so checkerboards keep every region
    keep_count = 1 if kind == "checkerboard" else min_count
    if ctx.grid is not None:
        labels, sel, pix_rc, n_labels, spacing_of = _grid_region_points(ctx, expected_std, keep_count)
    else:
        all_labels, n_labels, spacing_of = _intensity_regions(ctx, size)
        sel = all_labels > 0
        labels, pix_rc = all_labels[sel], None
    if n_labels == 0:
        return []
    count, mean, eigval, eigvec = planar.region_stats(labels, ctx.pts(sel), n_labels)
    inten = np.bincount(labels, weights=ctx.intensity[sel], minlength=n_labels + 1) / np.maximum(count, 1)
    if pix_rc is not None:
        pix = np.column_stack([np.bincount(labels, weights=pix_rc[:, a], minlength=n_labels + 1)
                               for a in range(2)]) / np.maximum(count, 1)[:, None]
    else:
        pix = np.zeros((n_labels + 1, 2))
    nrm = eigvec[:, :, 0]
    # the point spacing at each region along its tilted axis: the coarser it is, the more of a small target the
    # edge pixels take (planar.sampled_min_std); fine scans keep the relative tolerance of blob_kind
    h_tilt = _region_spacing(ctx, mean, nrm, spacing_of, opt.max_incidence_deg)
    shape, part = ("square", size / 2) if kind == "checkerboard" else ("disk", size)
    resolved = part / h_tilt >= (opt.min_quadrant_spacings if kind == "checkerboard" else opt.min_disk_spacings)
    blob = planar.blob_kind(eigval, expected_std, sampled_min_std_m=planar.sampled_min_std(shape, part, h_tilt),
                            spacing_m=h_tilt) & (count >= min_count) & resolved
    blob[0] = False
    ids = np.nonzero(blob)[0]
    candidates = []  # (center0, diagonal0)
    if kind == "checkerboard":
        diag = size / 2 * np.sqrt(2)
        paired = set()
        for a, b in _pairs_within(mean[ids], 1.3 * diag, ids):
            dvec = mean[b] - mean[a]
            dist = np.linalg.norm(dvec)
            if not 0.7 * diag < dist < 1.3 * diag:
                continue
            if abs(nrm[a] @ nrm[b]) < 0.95 or abs(dvec @ nrm[a]) > 0.2 * dist:
                continue
            if not 0.6 < (inten[a] + 1e-6) / (inten[b] + 1e-6) < 1.6:
                continue
            candidates.append(((mean[a] + mean[b]) / 2, dvec / dist, (pix[a] + pix[b]) / 2))
            paired.update((a, b))
        # a whole dark quadrant with no partner: its partner may be cut by an occluder into fragments too small
        # to be a blob; pair it with the largest fragment at the diagonal, in its plane, of similar intensity
        lone = np.array([i for i in ids if i not in paired], dtype=np.int64)
        frag = np.flatnonzero((count >= 1) & ~blob & (np.arange(len(count)) > 0))
        if len(lone) and len(frag):
            from scipy.spatial import cKDTree

            near = cKDTree(mean[frag]).query_ball_point(mean[lone], 1.3 * diag)
            for a, js in zip(lone.tolist(), near):
                best = None
                for b in frag[np.asarray(js, dtype=np.int64)].tolist():
                    dvec = mean[b] - mean[a]
                    dist = np.linalg.norm(dvec)
                    if not 0.6 * diag < dist < 1.3 * diag or abs(dvec @ nrm[a]) > 0.2 * dist:
                        continue
                    if not 0.5 < (inten[a] + 1e-6) / (inten[b] + 1e-6) < 2.0:
                        continue
                    if best is None or count[b] > count[best]:
                        best = b
                if best is not None:
                    dvec = mean[best] - mean[a]
                    candidates.append(((mean[a] + mean[best]) / 2, dvec / np.linalg.norm(dvec),
                                       (pix[a] + pix[best]) / 2))
    else:
        candidates = [(mean[i], None, pix[i]) for i in ids]
    found = []
    for c0, diag0, pix0 in candidates:
        reach = 0.75 * size if kind == "checkerboard" else 1.0 * size
        w = _neighbourhood(ctx, c0, reach, pix0)
        if len(w) < 16:
            continue
        pts, I = ctx.pts(w), ctx.intensity[w].astype(np.float64)
        spacing = spacing_of(c0)
        if kind == "checkerboard":
            if not _looks_like_quadrants(pts, I, c0, diag0, size):
                continue
            f = planar.fit_checkerboard(pts, I, size, c0, ctx.origin, diag0, spacing, opt.range_sigma_m)
            ok = f is not None and _check_checkerboard(f, c0, size, opt)
        else:
            free = planar.fit_disk(pts, I, size, c0, ctx.origin, spacing, opt.range_sigma_m, fit_radius=True)
            ok = free is not None and abs(free.quadrant_counts[2] / 1000 - size / 2) < 0.06 * size / 2
            f = planar.fit_disk(pts, I, size, free.center if ok else c0, ctx.origin, spacing,
                                opt.range_sigma_m) if ok else None
            ok = ok and f is not None and _check_disk(f, c0, size, opt)
        if ok:
            found.append(_Found(kind, f.center, f.cov, f.n_points, f.rms_m, f.normal))
    return _dedupe(found, size / 4)


def _looks_like_quadrants(pts, intensity, c0, diag0, size: float, min_agreement: float = 0.75) -> bool:
    """Cheap test of a quadrant-target candidate before its fit: around ``c0`` the points along the dark diagonal
    ``diag0`` must be dark and those along the other diagonal bright. Points between 0.1 and 0.4 size from c0 and
    off the 45-deg lines between the sectors are split at their median intensity; True when at least
    ``min_agreement`` of them fall on the side their sector says. Two dark blobs that happen to sit a diagonal
    apart (texture on a far wall, a disk beside a post) fail it; a true target agrees on ~all its points."""
    rel = pts - c0
    _, _, vt = np.linalg.svd(rel - rel.mean(axis=0), full_matrices=False)
    n = vt[2]
    d = diag0 - (diag0 @ n) * n
    d /= np.linalg.norm(d)
    e = np.cross(n, d)
    x, y = rel @ d, rel @ e
    r = np.hypot(x, y)
    use = (r > 0.1 * size) & (r < 0.4 * size) & (np.abs(np.abs(x) - np.abs(y)) > 0.05 * size)
    if np.count_nonzero(use) < 8:
        return False
    dark = intensity[use] < np.median(intensity[use])
    return float(np.mean(dark == (np.abs(x[use]) > np.abs(y[use])))) >= min_agreement


def _region_spacing(ctx: _PartContext, mean, normal, spacing_of, max_incidence_deg: float) -> np.ndarray:
    """(L,) point spacing (m) at regions of centre ``mean`` (L, 3) and unit ``normal`` (L, 3), along their tilted
    axis: h / cos(incidence), the incidence capped at ``max_incidence_deg`` (a region seen more obliquely is
    dropped later anyway). Without a scanner position the incidence is taken as that cap."""
    cap = np.cos(np.radians(max_incidence_deg))
    if ctx.origin is None:
        return np.full(len(mean), spacing_of(np.zeros(3)) / cap)
    ray = mean - ctx.origin
    dist = np.linalg.norm(ray, axis=1)
    cos_inc = np.abs(np.einsum("ij,ij->i", ray, normal)) / np.maximum(dist, 1e-9)
    if ctx.grid is not None:
        h = dist * np.sqrt(ctx.grid["step_row"] * ctx.grid["step_col"])
    else:
        h = np.full(len(mean), spacing_of(np.zeros(3)))
    return np.maximum(h, 1e-9) / np.maximum(cos_inc, cap)


def _check_flat(f, c0, size, opt) -> bool:
    if not np.all(np.isfinite(f.cov)) or np.sqrt(np.trace(f.cov)) > size / 10:
        return False
    if np.linalg.norm(f.center - c0) > size / 4:
        return False
    if f.rms_m > 4 * opt.range_sigma_m:
        return False
    if np.isfinite(f.incidence_deg) and f.incidence_deg > opt.max_incidence_deg:
        return False
    return f.contrast > 4 * f.rms_intensity


def _check_checkerboard(f, c0, size, opt) -> bool:
    return _check_flat(f, c0, size, opt) and min(f.quadrant_counts) >= opt.min_quadrant_points


def _check_disk(f, c0, size, opt) -> bool:
    # the board around a disk is uniform (a quadrant of a checkerboard, the other pattern of the same size, is not)
    return (_check_flat(f, c0, size, opt) and f.quadrant_counts[0] >= opt.min_quadrant_points * 4
            and f.background_spread < 0.15 * f.contrast and f.rms_intensity < 0.15 * f.contrast)


def _neighbourhood(ctx: _PartContext, center_local, reach: float, pix=None) -> np.ndarray:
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


def _grid_regions(ctx: _PartContext) -> dict:
    """Intensity regions of the grid, once per part: ``labels`` (rows, cols) int32 (0: edge / none), ``n``,
    and per label ``count`` (pixels) and ``area_m2`` (sum of the pixels' footprints at normal incidence,
    range^2 * step_row * step_col * cos(elevation): at most the region's true area)."""
    g = ctx.grid
    if "regions" not in g:
        free, _ = planar.edge_free_mask_grid(g["intensity"], g["range"])
        lab_img, n = ndimage.label(free)
        del free
        rows, cols = lab_img.shape
        cos_el_rows = _row_cos_el(ctx)
        count = np.zeros(n + 1)
        area = np.zeros(n + 1)
        for r0, r1 in _row_blocks(rows, cols):
            lab = lab_img[r0:r1].ravel()
            count += np.bincount(lab, minlength=n + 1)
            rng = g["range"][r0:r1].astype(np.float64)
            foot = (rng * rng * cos_el_rows[r0:r1, None]).ravel()
            area += np.bincount(lab, weights=np.where(lab > 0, foot, 0.0), minlength=n + 1)
        area *= g["step_row"] * g["step_col"]
        g["regions"] = {"labels": lab_img, "n": int(n), "count": count, "area_m2": area}
    return g["regions"]


def _row_cos_el(ctx: _PartContext) -> np.ndarray:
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


def _grid_region_points(ctx: _PartContext, expected_std_m: float, min_count: int):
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


def _intensity_regions(ctx: _PartContext, size: float):
    """Labels (N,) int of intensity regions of an unorganised part's points (0: edge / none), their count, and a
    function centre -> point spacing there. (Organised parts: :func:`_grid_region_points`.)"""
    labels, n, spacing = _cloud_regions(ctx, size)
    return labels, n, lambda c: spacing


def _cloud_regions(ctx: _PartContext, size: float):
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


def angular_step_rad(part) -> float | None:
    """The angular step of an organised part (radians, between rows), or None for an unorganised one."""
    ctx = _PartContext(part)
    if ctx.grid is None:
        return None
    return float(ctx.grid["step_row"])


def expected_sphere_points(step_rad: float, diameter_m: float, range_m: float) -> float:
    """Points a sphere of ``diameter_m`` shows at ``range_m`` on a grid of step ``step_rad`` (about)."""
    alpha = np.arcsin(min(diameter_m / 2 / range_m, 1.0))
    return float(np.pi * alpha ** 2 / step_rad ** 2)


__all__ = ["DetectOptions", "ScanTarget", "angular_step_rad", "detect_targets", "expected_sphere_points"]
