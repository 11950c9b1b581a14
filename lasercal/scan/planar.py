"""Flat scan targets: two-by-two checkerboard quadrant targets and disks (heated plates) on a backing board.

Frames: arrays are in a LOCAL frame (the file frame minus a local origin chosen by the caller); ``origin`` is the
scanner position there, or None when unknown.

Both fits run in two steps:

1. the target plane, fitted to the points of the target face (orthogonal least squares, trimmed at 3.5 sigma). A
   quadrant target's plane is that of its BRIGHT quadrants: weak returns read long (the dark quadrants lie a
   millimetre or so behind, :mod:`lasercal.scan.noise`), and the offset is measured and reported;
2. the centre on that plane from the INTENSITY of the returns: every point is put on the plane along its own ray
   (so its range noise, and the dark quadrants' range bias, drop out and only the beam direction counts) and a
   blurred intensity model is fitted by least squares (analytic Jacobians): a saddle ``m + A tanh(x'/w) tanh(y'/w)``
   for the quadrant target (``x', y'`` the two edge lines through the centre, at an angle ``theta``), a disk edge
   ``b + (a - b) S((R - |q - c|) / w)`` of known (or fitted) radius R for the disk.

The covariance of the centre (:func:`fit_checkerboard`, :func:`fit_disk`) adds:

- the in-plane part of the intensity fit, as a heteroscedasticity-consistent (sandwich) covariance
  (:func:`lasercal.scan.noise.sandwich_cov`): the residuals are large at the edges (mixed pixels, encoder jitter,
  the blur's shape) and small inside, and the edge points are the ones that place the centre;
- the sampling limit: an edge lies somewhere in the gap W between the last sample seen on one side and the first
  on the other. Where the edges run along the scan lines every line has the same phase, so the lines do not
  average it (uniform, W^2 / 12). A blurred edge (the beam spot, mixed pixels) is interpolated by the fit between
  samples: the phase error of a sampled edge of Gaussian blur sigma_b falls as exp(-2 pi^2 sigma_b^2 / W^2) (the
  sampling's first alias), sigma_b = 0.8 w for the fitted tanh width w;
- the plane-offset uncertainty, which moves the centre along the viewing ray (``sigma_d / cos(inc)``);
- the per-target floor of the noise model.

Candidates come from intensity regions: pixels (organised) or points (unorganised) are split at strong intensity
edges and range jumps, and the regions of the right size and flatness are kept: dark squares of side size/2 for a
quadrant target, a disk of the known diameter for a circle (:func:`region_stats`, :func:`blob_kind`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from .noise import TlsNoise, floor_cov, footprint_m, point_range_sigma, sandwich_cov

FACE_RADIUS_FRACTION = 0.42
"""A quadrant target's plane is fitted to the points within this fraction of its side from the centre: inside the
printed square (its corners are at 0.71), clear of the board's and the post's edges."""
CORE_RADIUS_FRACTION = 0.2
"""The points within this fraction of the side from a candidate centre give the first plane, which the face points
must lie on (an occluder in front covering part of the face is left out)."""
QUADRANT_CHECK_POINTS = 5
"""A quadrant with fewer points than this clear of the edges is not checked against the fitted saddle (hidden)."""
MIXED_PIXEL_SPACINGS = 1.5
"""Points within this many spacings of an occluder's edge are left out of a flat fit (mixed pixels)."""
FIT_RADIUS_FRACTION = 0.4
"""The saddle is fitted to the points within this fraction of the side from the centre (the inscribed disk of the
pattern, less a margin for the blur at its outer edge)."""
BRIGHT_PLANE_MIN_POINTS = 12
"""Fewer bright face points than this and the plane is fitted to all face points (the dark range bias then averages
in; the offset is not measured)."""
PLANE_GATE_M = 0.004
"""Points farther than this (or 5 plane RMS) from the target plane are not on the target (an occluder, the post)."""
SADDLE_START_TURNS_RAD = (0.0, np.pi / 8, -np.pi / 8)
"""Edge angles tried from the candidate's diagonal: a start within pi/16 of the truth converges."""
BLUR_MAX_M = 0.05
"""Upper bound of the fitted edge blur w (a target this blurred is no longer measured by its edges)."""
BLUR_MIN_SPACINGS = 0.2
"""Lower bound of the fitted edge blur w, in point spacings: a sharper tanh leaves the centre's Jacobian zero between
samples (the fit has nothing to hold on to); a sharp edge is then placed by the sampling-limit term."""
UNRESOLVED_BLUR_FACTOR = 1.05
"""A fitted blur within this factor of its lower bound is not resolved: the edge is taken as sharp."""

SIDE_SPLIT_MIN_GAIN = 0.5
"""The outer edge of a quadrant target is only measured when splitting the dark quadrants' points at it explains at
least this fraction of the bright points among them (the board or whatever surrounds the print)."""


@dataclass(frozen=True)
class FlatFit:
    """Result of :func:`fit_checkerboard` or :func:`fit_disk` (local frame).

    center : (3,) float64; cov : (3, 3) m^2; normal : (3,) unit, towards the scanner
    n_points : points in the intensity fit; rms_m : RMS of the plane fit, metres
    rms_intensity : RMS of the intensity model; contrast : |A| or |a - b|, intensity units
    incidence_deg : angle between the beam to the centre and the normal
    quadrant_counts : checkerboard: (4,) points per quadrant; disk: (n_inside, n_outside)
    background_spread : disk only: robust spread (1.4826 MAD) of the intensity of the board around the disk
    size_m : fitted size: a checkerboard's side from its outer edge (NaN when the print's edge is not seen), a
        disk's diameter when its radius was fitted (``fit_radius``), else the given one
    dark_offset_m : checkerboard: how far behind the bright quadrants' plane the dark ones read, along the
        normal, metres (the scanner's range bias on dark surfaces; NaN when not measured)
    blur_m : fitted edge blur w, metres
    quadrant_agreement : checkerboard: the smallest fraction, over its quadrants with points, of points (clear of
        the edges) on the side of the mean intensity the fitted saddle gives them
    """

    center: np.ndarray
    cov: np.ndarray
    normal: np.ndarray
    n_points: int
    rms_m: float
    rms_intensity: float
    contrast: float
    incidence_deg: float
    quadrant_counts: tuple
    background_spread: float = float("nan")
    size_m: float = float("nan")
    dark_offset_m: float = float("nan")
    blur_m: float = float("nan")
    quadrant_agreement: float = float("nan")


@dataclass(frozen=True)
class FitFailure:
    """Why a flat fit gave no result: ``test`` (short name) and ``detail`` (with the numbers)."""

    test: str
    detail: str


# --- plane ---------------------------------------------------------------------------------------------------------

def fit_plane(points, trim_sigmas: float = 3.5, iterations: int = 4):
    """Orthogonal least-squares plane with trimming. Returns ``(centroid, normal, rms, inliers)`` or None."""
    points = np.asarray(points, dtype=np.float64)
    sel = np.ones(len(points), dtype=bool)
    for _ in range(iterations):
        if np.count_nonzero(sel) < 5:
            return None
        c = points[sel].mean(axis=0)
        _, _, vt = np.linalg.svd(points[sel] - c, full_matrices=False)
        n = vt[2]
        d = (points - c) @ n
        s = max(1.4826 * np.median(np.abs(d[sel])), 1e-4)
        new = np.abs(d) < trim_sigmas * s
        if np.array_equal(new, sel):
            break
        sel = new
    if np.count_nonzero(sel) < 5:
        return None
    c = points[sel].mean(axis=0)
    _, _, vt = np.linalg.svd(points[sel] - c, full_matrices=False)
    n = vt[2]
    rms = float(np.sqrt(np.mean(((points[sel] - c) @ n) ** 2)))
    return c, n, rms, sel


def _on_plane(points, c, n, origin):
    """Points moved onto the plane (c, n): along their rays from ``origin``, or orthogonally when it is None."""
    if origin is None:
        return points - np.outer((points - c) @ n, n)
    rel = points - origin
    denom = rel @ n
    t = ((c - origin) @ n) / np.where(np.abs(denom) > 1e-12, denom, np.nan)
    return origin + t[:, None] * rel


def _plane_axes(n, hint=None):
    """Two unit in-plane axes (e1, e2) with e1 x e2 = n; e1 along ``hint`` projected on the plane if given."""
    if hint is None or np.linalg.norm(hint - (hint @ n) * n) < 1e-9:
        hint = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        hint = np.cross(hint, n)
    e1 = hint - (hint @ n) * n
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def _offset_cov(center, n, origin, sigma_offset):
    """Covariance of a centre found on a plane whose offset has std ``sigma_offset``: along the ray (or normal)."""
    if origin is None:
        return sigma_offset ** 2 * np.outer(n, n)
    u = center - origin
    u = u / np.linalg.norm(u)
    cos_inc = max(abs(u @ n), 0.2)
    return (sigma_offset / cos_inc) ** 2 * np.outer(u, u)


def _incidence_deg(center, n, origin):
    if origin is None:
        return float("nan")
    u = center - origin
    u = u / np.linalg.norm(u)
    return float(np.degrees(np.arccos(min(1.0, abs(u @ n)))))


def _facing(n, center, origin):
    if origin is not None and n @ (origin - center) < 0:
        return -n
    return n


def _offset_sigma(points, intensity, pc, n, origin, rms, n_used, noise: TlsNoise, at=None) -> float:
    """Std of a fitted plane's offset at the point ``at`` (default: the points' centroid ``pc``), from ``n_used``
    points of RMS ``rms``: the larger of the residuals' and the noise model's sigma (never below the scanner), times
    sqrt(1/n + the tilt's lever: sum_k (d . e_k)^2 / S_kk), d = at - pc, e_k, S_kk the points' in-plane principal
    axes and scatter sums (a plane seen on one side of a half-hidden target is extrapolated to its centre)."""
    if origin is not None:
        rng = np.linalg.norm(points - origin, axis=1)
        cos_inc = np.abs((points - origin) @ n) / np.maximum(rng, 1e-9)
    else:
        rng, cos_inc = np.zeros(len(points)), np.ones(len(points))
    # a range error moves a point along its ray: its distance to the plane by the range error times cos(inc)
    model = float(np.sqrt(np.mean((point_range_sigma(noise, rng, cos_inc, intensity) * cos_inc) ** 2)))
    factor = 1.0 / max(n_used, 1)
    if at is not None and len(points) >= 3:
        rel = points - pc
        rel_in = rel - np.outer(rel @ n, n)
        w, V = np.linalg.eigh(rel_in.T @ rel_in)
        d = np.asarray(at) - pc
        for k in (1, 2):  # the two in-plane axes (the smallest eigenvalue is the normal's, ~0)
            if w[k] > 0:
                factor += float(d @ V[:, k]) ** 2 / w[k]
    return max(rms, model) * np.sqrt(factor)


EDGE_PHASE_Q = np.arange(33) * 0.025
"""Blur-to-spacing ratios sigma_b / W of :data:`EDGE_PHASE_SIGMA`."""
EDGE_PHASE_SIGMA = np.array([
    0.2887, 0.2448, 0.2083, 0.1698, 0.1308, 0.0917, 0.0531, 0.0377, 0.0377, 0.0377, 0.0348, 0.0306, 0.0271,
    0.0241, 0.0216, 0.0195, 0.0177, 0.0162, 0.0149, 0.0137, 0.0126, 0.0116, 0.0106, 0.0097, 0.0088, 0.0079,
    0.0071, 0.0063, 0.0056, 0.0049, 0.0042, 0.0036, 0.0031])
"""Std (in units of the spacing W) of the position of one straight edge fitted with the tanh model of blur
``w >= BLUR_MIN_SPACINGS * W``, over uniformly distributed sampling phases, when the true edge is that of a
Gaussian beam spot of std sigma_b (an erf profile): from 1/sqrt(12) (a sharp edge: the edge anywhere in the gap)
down to the tanh-erf shape mismatch of a well sampled blur. Computed with scipy's least_squares at 16 phases for
each ratio (tests/test_scan_sigma.py recomputes it), made non-increasing (the envelope of a small dip where the
two shapes happen to agree)."""


def _sampling_sigma(W: float, blur_m: float, blur_lo_m: float) -> float:
    """Std of an edge's position from sampling it every ``W`` when its fitted blur is ``blur_m`` (module docstring;
    sigma_b = 0.8 w for the tanh width w). A blur at its lower bound ``blur_lo_m`` is not resolved by the data: the
    edge may be sharp, and is taken as such."""
    if not W > 0:
        return 0.0
    q = 0.0 if blur_m <= UNRESOLVED_BLUR_FACTOR * blur_lo_m else 0.8 * blur_m / W
    return W * float(np.interp(q, EDGE_PHASE_Q, EDGE_PHASE_SIGMA))


# --- checkerboard (2 x 2 quadrant target) --------------------------------------------------------------------------

def fit_checkerboard(points, intensity, size_m: float, center0, origin=None, diagonal0=None,
                     spacing_m: float = 0.005, noise: TlsNoise | None = None) -> FlatFit | FitFailure:
    """Centre of a two-by-two quadrant target of side ``size_m`` from its points and intensities.

    points : (N, 3) local frame, the neighbourhood of one candidate (within about size_m of ``center0``, more when
        the outer edge is to be measured: ``size_m`` need only be within about 20 % of the true side)
    intensity : (N,) return intensity
    center0 : (3,) starting centre (within about size/8); diagonal0 : (3,) direction from one dark quadrant to the
        other (optional: fixes the starting edge angle); spacing_m : point spacing on the target (starting blur)
    noise : the scanner's noise model

    Returns FlatFit, or FitFailure saying which step failed.
    """
    noise = noise or TlsNoise()
    points = np.asarray(points, dtype=np.float64)
    intensity = np.asarray(intensity, dtype=np.float64)
    center0 = np.asarray(center0, dtype=np.float64)
    dist0 = np.linalg.norm(points - center0, axis=1)
    face = dist0 < FACE_RADIUS_FRACTION * size_m
    # an occluder in front may cover part of the face: keep the points on the plane of the centre's surroundings
    core = _majority_plane(points[dist0 < CORE_RADIUS_FRACTION * size_m], center0, origin,
                           gate_m=max(PLANE_GATE_M, 2 * float(point_range_sigma(noise, 0.0, 1.0))))
    clear = np.ones(len(points), dtype=bool)
    if core is not None:
        off_plane = (points - core[0]) @ core[1]
        gate0 = max(5 * core[2], PLANE_GATE_M)
        face &= np.abs(off_plane) < gate0
        clear = _clear_of_occluders(points, np.abs(off_plane) > 3 * gate0, spacing_m, origin)
        face &= clear
    if np.count_nonzero(face) < 16:
        return FitFailure("points", f"{np.count_nonzero(face)} points on the target face (need >= 16)")
    plane = _reference_plane(points[face], intensity[face], origin)
    if plane is None:
        return FitFailure("plane", "no plane through the target face")
    pc, n, rms_plane, plane_pts, plane_int, dark_offset = plane
    e1, e2 = _plane_axes(n, diagonal0)
    center0 = _on_plane(center0[None], pc, n, origin)[0]
    # all points onto the plane, along their rays; the fit uses a disk inside the two-by-two square
    on = _on_plane(points, pc, n, origin)
    rel = on - center0
    dist_plane = np.abs((points - pc) @ n)
    gate = max(5 * rms_plane, PLANE_GATE_M) + (abs(dark_offset) if np.isfinite(dark_offset) else 0.0)
    x_all, y_all = rel @ e1, rel @ e2
    on_target = np.isfinite(x_all) & (dist_plane < gate)
    on_target &= clear
    use = (np.hypot(x_all, y_all) < FIT_RADIUS_FRACTION * size_m) & on_target
    if np.count_nonzero(use) < 16:
        return FitFailure("points", f"{np.count_nonzero(use)} points on the target plane within "
                                    f"{FIT_RADIUS_FRACTION:.2f} x size of the centre (need >= 16)")
    x, y, I = x_all[use], y_all[use], intensity[use]
    theta0 = np.pi / 4 if diagonal0 is not None else 0.0  # e1 runs along a diagonal: the edges are at 45 deg
    # coarse to fine: a wide blur first (a smooth cost that pulls in from size/8 away), then the blur free
    w_coarse = np.log(max(2 * spacing_m, 0.04 * size_m))
    w_lo = np.log(max(BLUR_MIN_SPACINGS * spacing_m, 1e-4))
    lim = 0.2 * size_m
    best = None
    for turn in SADDLE_START_TURNS_RAD:
        p0 = np.array([0.0, 0.0, theta0 + turn, np.mean(I), -(np.ptp(I) / 2)])
        try:
            res = least_squares(_saddle_residuals_fixed_w, p0, jac=_saddle_jac_fixed_w, args=(x, y, I, w_coarse),
                                method="trf", bounds=([-lim, -lim, -np.inf, -np.inf, -np.inf],
                                                      [lim, lim, np.inf, np.inf, np.inf]),
                                x_scale=[0.01, 0.01, 0.1, 0.1, 0.1], ftol=START_FIT_TOL, xtol=START_FIT_TOL)
        except ValueError:
            continue
        if best is None or res.cost < best.cost:
            best = res
    if best is None:
        return FitFailure("saddle fit", "the intensity saddle model did not fit")
    # fine: a blur of its own for each edge (the spot is stretched along a tilted axis), Huber cost
    w_start = max(w_coarse - 1.0, w_lo + 1e-6)
    p1 = np.concatenate([best.x, [w_start, w_start]])
    bounds = ([-lim, -lim, -np.inf, -np.inf, -np.inf, w_lo, w_lo],
              [lim, lim, np.inf, np.inf, np.inf, np.log(BLUR_MAX_M), np.log(BLUR_MAX_M)])
    scale = [0.01, 0.01, 0.1, 0.1, 0.1, 1.0, 1.0]
    try:
        plain = least_squares(_saddle_residuals, p1, jac=_saddle_jac, args=(x, y, I), method="trf", bounds=bounds,
                              x_scale=scale)
        huber_c = _huber_threshold(plain.fun)
        best = plain
        if np.any(plain.x[5:] > w_lo + np.log(UNRESOLVED_BLUR_FACTOR)):
            # a blurred edge has mixed pixels, some far off the model: a robust refit. A sharp edge's samples
            # either side carry its position, and a robust cost would discount exactly those.
            best = least_squares(_saddle_residuals, plain.x, jac=_saddle_jac, args=(x, y, I), method="trf",
                                 bounds=bounds, x_scale=scale, loss="huber", f_scale=huber_c,
                                 max_nfev=HUBER_MAX_EVALUATIONS)
        else:
            huber_c = None
    except ValueError:
        return FitFailure("saddle fit", "the intensity saddle model did not fit")
    x0, y0, th, m, A, logw1, logw2 = best.x
    blur1, blur2 = float(np.exp(logw1)), float(np.exp(logw2))
    blur = float(np.sqrt(blur1 * blur2))
    resid = best.fun
    sigma_I = float(np.sqrt(resid @ resid / max(len(resid) - 7, 1)))
    cov_p = sandwich_cov(best.jac, resid, 7, huber_c)
    if cov_p is None or not np.all(np.isfinite(cov_p)):
        return FitFailure("saddle fit", "the saddle's centre is not determined (degenerate points)")
    # points per quadrant, in the fitted edge frame
    d1 = np.array([np.cos(th), np.sin(th)])
    d2 = np.array([-np.sin(th), np.cos(th)])
    xr = d1[0] * (x - x0) + d1[1] * (y - y0)
    yr = d2[0] * (x - x0) + d2[1] * (y - y0)
    quads = [(np.sign(xr) == sx) & (np.sign(yr) == sy) for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    counts = tuple(int(np.count_nonzero(q)) for q in quads)
    # each quadrant's points away from the edges must be on the side the fitted saddle says (an L-shaped corner of
    # a dark square on a bright board fits a saddle too, with its fourth quadrant wrong)
    clear_of_edges = (np.abs(xr) > 2 * blur1) & (np.abs(yr) > 2 * blur2)
    matches = np.sign(I - m) == np.sign(A) * np.sign(xr) * np.sign(yr)
    agreement = [float(np.mean(matches[q & clear_of_edges])) for q in quads
                 if np.count_nonzero(q & clear_of_edges) >= QUADRANT_CHECK_POINTS]
    quadrant_agreement = min(agreement) if agreement else float("nan")
    # Sampling limit (module docstring): the gap between the samples on the two sides of each edge line
    center = center0 + x0 * e1 + y0 * e2
    D1, D2 = d1[0] * e1 + d1[1] * e2, d2[0] * e1 + d2[1] * e2
    W1, W2 = _spacing_across(spacing_m, D1, center, origin), _spacing_across(spacing_m, D2, center, origin)
    # a sharp edge (its blur not resolved) lies anywhere in the gap between the samples seen on its two sides: the
    # middle of the gap is the best place for it (the tanh at its lower bound need not be there)
    side = np.sign(A) * np.sign(I - m)
    blur_lo = float(np.exp(w_lo))
    shift = np.zeros(2)
    sharp = blur1 <= UNRESOLVED_BLUR_FACTOR * blur_lo and blur2 <= UNRESOLVED_BLUR_FACTOR * blur_lo
    if sharp:  # no edge of the target is blurred: the scanner's spot is below its sampling (else see below)
        shift = _mid_gap(xr, yr, side, size_m) * d1 + _mid_gap(yr, xr, side, size_m) * d2
    if np.any(shift):
        x0, y0 = x0 + shift[0], y0 + shift[1]
        center = center0 + x0 * e1 + y0 * e2
    resolved = (blur1 > UNRESOLVED_BLUR_FACTOR * blur_lo, blur2 > UNRESOLVED_BLUR_FACTOR * blur_lo)
    if any(resolved) and not all(resolved):
        # the scanner's spot blurs this target, though one edge's blur is not resolved by its samples: that edge
        # is blurred by the spot at least (the noise model's beam), not sharp
        rng_c = float(np.linalg.norm(center - origin)) if origin is not None else 0.0
        spot = float(footprint_m(noise, rng_c)) / 4 / 0.8
        blur1, blur2 = (blur1 if resolved[0] else max(spot, 1.1 * UNRESOLVED_BLUR_FACTOR * blur_lo),
                        blur2 if resolved[1] else max(spot, 1.1 * UNRESOLVED_BLUR_FACTOR * blur_lo))
    quant = (_sampling_sigma(W1, blur1, blur_lo) ** 2 * np.outer(D1, D1)
             + _sampling_sigma(W2, blur2, blur_lo) ** 2 * np.outer(D2, D2))
    # the noise part, per edge, from the information a blurred edge gives on average over the sampling phase
    # (module docstring): phase-stable, where J^T J of one fit swings with where the samples happen to fall
    v1 = _edge_noise_var(xr, resid, blur1, W1, A)
    v2 = _edge_noise_var(yr, resid, blur2, W2, A)
    cov = v1 * np.outer(D1, D1) + v2 * np.outer(D2, D2) + quant
    sigma_offset = _offset_sigma(plane_pts, plane_int, pc, n, origin, rms_plane, len(plane_pts), noise, at=center)
    cov = cov + _offset_cov(center, n, origin, sigma_offset) + floor_cov(noise, center, origin)
    # the outer edge of the print, from the dark quadrants (all points on the plane, not only the fitted disk)
    rel_c = (on - center)[on_target]
    size_fit = _fitted_side(rel_c @ D1, rel_c @ D2, intensity[on_target], m, A)
    return FlatFit(center=center, cov=cov, normal=n, n_points=int(len(x)), rms_m=rms_plane, rms_intensity=sigma_I,
                   contrast=float(abs(A)), incidence_deg=_incidence_deg(center, n, origin), quadrant_counts=counts,
                   size_m=size_fit, dark_offset_m=dark_offset, blur_m=blur, quadrant_agreement=quadrant_agreement)


def _majority_plane(points, center, origin, gate_m: float = 0.004, tries: int = 64):
    """The plane most of ``points`` lie on (an occluder in front, a surface behind are a minority around a target's
    centre), or None: the best of ``tries`` planes through random point triples by the count of points within
    ``gate_m`` (a fixed seed: the same points give the same plane), refitted by :func:`fit_plane` on them."""
    n = len(points)
    if n < 8:
        return None
    rng = np.random.default_rng(0)
    tri = rng.integers(0, n, (tries, 3))
    a, b, c = points[tri[:, 0]], points[tri[:, 1]], points[tri[:, 2]]
    normals = np.cross(b - a, c - a)
    norm = np.linalg.norm(normals, axis=1)
    ok = norm > 1e-12
    if not np.any(ok):
        return fit_plane(points)
    normals, a = normals[ok] / norm[ok, None], a[ok]
    dist = np.abs(np.einsum("ij,kj->ki", points, normals) - np.einsum("ij,ij->i", a, normals)[:, None])
    counts = np.count_nonzero(dist < gate_m, axis=1)
    best = int(np.argmax(counts))
    inl = dist[best] < 3 * gate_m
    return fit_plane(points[inl]) if np.count_nonzero(inl) >= 8 else fit_plane(points)


def _clear_of_occluders(points, off_plane, spacing_m: float, origin) -> np.ndarray:
    """(N,) bool: points farther than MIXED_PIXEL_SPACINGS point spacings, across the beam, from every point off the
    target's plane (an occluder in front, a post): a spot that straddles the occluder's edge returns a mixed range
    and intensity, which would pull the plane and the edges. Across the beam is measured between the points' rays
    (angle times range) when the scanner position is known, else in 3D."""
    clear = np.ones(len(points), dtype=bool)
    if not np.any(off_plane) or not np.any(~off_plane):
        return clear
    from scipy.spatial import cKDTree

    reach = MIXED_PIXEL_SPACINGS * spacing_m
    on = np.flatnonzero(~off_plane)
    if origin is not None:
        rel = points - origin
        rng = np.linalg.norm(rel, axis=1)
        dirs = rel / rng[:, None]
        d, _ = cKDTree(dirs[off_plane]).query(dirs[on], distance_upper_bound=2 * reach / rng[on].min())
        clear[on] = d * rng[on] > reach
    else:
        d, _ = cKDTree(points[off_plane]).query(points[on], distance_upper_bound=2 * reach)
        clear[on] = d > reach
    clear[off_plane] = False
    return clear


def _reference_plane(points, intensity, origin):
    """The plane of a quadrant target's face: of its bright points when there are enough (dark returns read long),
    else of all; its normal faces the scanner. Returns ``(centroid, normal, rms, points used, their intensities,
    dark_offset_m)`` or None; ``dark_offset_m`` is the median distance of the dark points BEHIND that plane (away
    from the scanner; NaN when not measured)."""
    lo, hi = np.percentile(intensity, [10, 90])
    bright = intensity > (lo + hi) / 2
    dark = ~bright
    if np.count_nonzero(bright) >= BRIGHT_PLANE_MIN_POINTS and np.count_nonzero(dark) >= BRIGHT_PLANE_MIN_POINTS:
        plane = fit_plane(points[bright])
        if plane is not None:
            pc, n, rms, inl = plane
            n = _facing(n, pc, origin)
            d_dark = (points[dark] - pc) @ n
            behind = -float(np.median(d_dark))
            # the plane of the bright quadrants only: the dark ones' offset is the scanner's bias, and moving them
            # back by their own measured offset would add nothing to the plane's offset but a false confidence
            return pc, n, rms, points[bright][inl], intensity[bright][inl], behind
    plane = fit_plane(points)
    if plane is None:
        return None
    pc, n, rms, inl = plane
    return pc, _facing(n, pc, origin), rms, points[inl], intensity[inl], float("nan")


def _fitted_side(along1, along2, intensity, m, A) -> float:
    """Side of a quadrant target from its outer edge: in the dark quadrants (the edge frame's sectors where the
    saddle model is dark), points inside the print are dark and those beyond its edge are not; the side is twice
    the split of ``max(|along1|, |along2|)`` that best separates them. NaN when no such edge is seen."""
    model_dark = np.sign(A) * np.sign(along1) * np.sign(along2) < 0
    rho = np.maximum(np.abs(along1), np.abs(along2))[model_dark]
    is_dark = (np.sign(A) * (intensity - m) < 0)[model_dark]
    if len(rho) < 16 or np.count_nonzero(~is_dark) < 4 or np.count_nonzero(is_dark) < 8:
        return float("nan")
    order = np.argsort(rho)
    rho, is_dark = rho[order], is_dark[order]
    # errors of a split after k points: bright points inside + dark points outside
    bright_inside = np.concatenate([[0], np.cumsum(~is_dark)])
    dark_outside = np.concatenate([[0], np.cumsum(is_dark[::-1])])[::-1]
    errors = bright_inside + dark_outside
    k = int(np.argmin(errors))
    n_bright = int(np.count_nonzero(~is_dark))
    if k == 0 or k == len(rho) or n_bright - errors[k] + dark_outside[k] < SIDE_SPLIT_MIN_GAIN * n_bright:
        return float("nan")
    return float(rho[k - 1] + rho[k])  # twice the midpoint


def _mid_gap(across, along, side, size_m) -> float:
    """Midpoint of the gap, across the edge line ``across = 0``, between the points seen on its two sides (``side``
    (N,) +1/-1 from the intensity; the side of ``across`` it implies flips with ``along``); 0 when there is none."""
    near = (np.abs(along) > 0.05 * size_m) & (np.abs(across) < 0.1 * size_m)
    implied = side[near] * np.sign(along[near])
    a = across[near]
    pos, neg = a[implied > 0], a[implied < 0]
    if len(pos) == 0 or len(neg) == 0:
        return 0.0
    lo, hi = np.max(neg), np.min(pos)
    return float((lo + hi) / 2) if hi > lo else 0.0


def _spacing_across(spacing_m: float, direction, center, origin) -> float:
    """Point spacing on a plane along the in-plane unit ``direction`` at ``center``: the spacing at normal
    incidence ``spacing_m`` stretched by 1 / sin(angle between the direction and the ray) (unknown ray: as is)."""
    if origin is None:
        return float(spacing_m)
    u = center - origin
    u = u / np.linalg.norm(u)
    return float(spacing_m / np.sqrt(max(1.0 - float(direction @ u) ** 2, 0.1)))


def _edge_noise_var(across, resid, blur: float, W: float, A: float) -> float:
    """Variance of one edge line's position from the noise: Fisher information of a tanh edge of blur w, amplitude
    A, sampled every W across it on each of n crossing lines, averaged over the sampling phase:
    ``n 4 A^2 / (3 w W sigma^2)``. sigma is the RMS residual of the points within 2 w of the edge (the edge's own
    noise: mixed pixels, encoder jitter), n the points within W / 2 of it (one a crossing line)."""
    band = np.abs(across) < 2 * blur
    if not np.any(band) or not A:
        return 0.0
    sigma2 = float(np.mean(resid[band] ** 2))
    n = max(int(np.count_nonzero(np.abs(across) < W / 2)), 1)
    return 3 * blur * W * sigma2 / (4 * A * A * n)


HUBER_SIGMAS = 3.0
"""Intensity residuals beyond this many robust sigmas (1.4826 MAD) get a linear, not quadratic, cost in the edge
fits: mixed pixels far off the model (a spot on two surfaces at once) must not pull the centre."""


START_FIT_TOL = 1e-4
"""Relative ftol / xtol (scipy's least_squares) of the fits that only start another fit or check a size (the
checkerboard's coarse saddles, the disk's free-radius fit): 1e-4 of the cost or the parameters is far below what
those decide (which start is best, a size within 6 %), and the fit that gives the centre and its covariance keeps
scipy's default 1e-8."""
HUBER_MAX_EVALUATIONS = 25
"""The robust refit starts from the least-squares solution; a few mixed pixels move it in a few steps (the trf
iterations' step-size control otherwise crawls at the end)."""


def _huber_threshold(resid) -> float:
    """Huber threshold of an intensity fit from its residuals (HUBER_SIGMAS robust sigmas; at least 1e-3)."""
    r = np.asarray(resid)
    return max(HUBER_SIGMAS * 1.4826 * float(np.median(np.abs(r - np.median(r)))), 1e-3)


def _saddle_parts(p, x, y):
    x0, y0, th = p[0], p[1], p[2]
    c, s = np.cos(th), np.sin(th)
    dx, dy = x - x0, y - y0
    return c, s, c * dx + s * dy, -s * dx + c * dy


def _saddle_residuals(p, x, y, I):
    """Residuals of ``m + A tanh(x'/w1) tanh(y'/w2) - I``, p = (x0, y0, theta, m, A, log w1, log w2)."""
    m, A = p[3], p[4]
    w1, w2 = np.exp(p[5]), np.exp(p[6])
    _, _, xr, yr = _saddle_parts(p, x, y)
    return m + A * np.tanh(xr / w1) * np.tanh(yr / w2) - I


def _saddle_jac(p, x, y, I):
    A = p[4]
    w1, w2 = np.exp(p[5]), np.exp(p[6])
    c, s, xr, yr = _saddle_parts(p, x, y)
    tx, ty = np.tanh(xr / w1), np.tanh(yr / w2)
    sx, sy = 1 - tx * tx, 1 - ty * ty
    df_dxr = A * sx * ty / w1
    df_dyr = A * tx * sy / w2
    return np.column_stack([-c * df_dxr + s * df_dyr,           # x0
                            -s * df_dxr - c * df_dyr,           # y0
                            df_dxr * yr - df_dyr * xr,          # theta
                            np.ones_like(x),                    # m
                            tx * ty,                            # A
                            -df_dxr * xr,                       # log w1
                            -df_dyr * yr])                      # log w2


def _saddle_residuals_fixed_w(p, x, y, I, logw):
    return _saddle_residuals(np.append(p, [logw, logw]), x, y, I)


def _saddle_jac_fixed_w(p, x, y, I, logw):
    return _saddle_jac(np.append(p, [logw, logw]), x, y, I)[:, :5]


# --- disk ----------------------------------------------------------------------------------------------------------

def fit_disk(points, intensity, diameter_m: float, center0, origin=None, spacing_m: float = 0.005,
             noise: TlsNoise | None = None, fit_radius: bool = False) -> FlatFit | FitFailure:
    """Centre of a flat disk of known diameter whose intensity differs from its backing board.

    points, intensity : the neighbourhood of one candidate (within about diameter_m of ``center0``), local frame
    The plane is fitted to the disk's own face (it may stand proud of the board); the edge from intensity.
    With ``fit_radius`` the radius is a free parameter too (a check on the size): FlatFit.size_m is then the
    fitted diameter.
    """
    noise = noise or TlsNoise()
    points = np.asarray(points, dtype=np.float64)
    intensity = np.asarray(intensity, dtype=np.float64)
    center0 = np.asarray(center0, dtype=np.float64)
    R = diameter_m / 2
    dist0 = np.linalg.norm(points - center0, axis=1)
    core = dist0 < DISK_CORE_FRACTION * R
    if np.count_nonzero(core) < 5:
        return FitFailure("points", f"{np.count_nonzero(core)} points inside the disk (need >= 5)")
    I_disk = np.median(intensity[core])
    ring = (dist0 > DISK_RING_FRACTIONS[0] * R) & (dist0 < DISK_RING_FRACTIONS[1] * R)
    if np.count_nonzero(ring) < 5:
        return FitFailure("points", f"{np.count_nonzero(ring)} points on the board around the disk (need >= 5)")
    I_board = np.median(intensity[ring])
    spread = float(1.4826 * np.median(np.abs(intensity[ring] - I_board)))
    plane = fit_plane(points[core])
    if plane is None:
        return FitFailure("plane", "no plane through the disk's face")
    pc, n, rms_plane, plane_in = plane
    n = _facing(n, pc, origin)
    e1, e2 = _plane_axes(n)
    center0 = _on_plane(center0[None], pc, n, origin)[0]
    on = _on_plane(points, pc, n, origin)
    rel = on - center0
    x, y = rel @ e1, rel @ e2
    # the board lies a few mm behind the disk's plane: both belong to the target
    dist_plane = np.abs((points - pc) @ n)
    use = (np.hypot(x, y) < 1.8 * R) & np.isfinite(x) & (dist_plane < max(5 * rms_plane, DISK_BOARD_GATE_M))
    if np.count_nonzero(use) < 16:
        return FitFailure("points", f"{np.count_nonzero(use)} points on the disk and its board (need >= 16)")
    x, y, I = x[use], y[use], intensity[use]
    w_lo = np.log(max(BLUR_MIN_SPACINGS * spacing_m, 1e-4))
    p0 = [0.0, 0.0, I_disk, I_board, np.log(max(spacing_m, 1e-3))]
    lo = [-0.5 * R, -0.5 * R, -np.inf, -np.inf, w_lo]
    hi = [0.5 * R, 0.5 * R, np.inf, np.inf, np.log(BLUR_MAX_M)]
    scale = [0.01, 0.01, 0.1, 0.1, 1.0]
    if fit_radius:
        p0, lo, hi, scale = p0 + [R], lo + [0.5 * R], hi + [1.5 * R], scale + [0.01]
    try:
        tol = START_FIT_TOL if fit_radius else 1e-8  # the free-radius fit checks the size and starts the fixed one
        res = least_squares(_disk_residuals, np.array(p0), jac=_disk_jac, args=(x, y, I, R), method="trf",
                            bounds=(lo, hi), x_scale=scale, ftol=tol, xtol=tol)
        huber_c = _huber_threshold(res.fun)
        if fit_radius or res.x[4] <= w_lo + np.log(UNRESOLVED_BLUR_FACTOR):
            huber_c = None  # the size check needs no robust refit, and a sharp edge none (see fit_checkerboard)
        else:
            res = least_squares(_disk_residuals, res.x, jac=_disk_jac, args=(x, y, I, R), method="trf",
                                bounds=(lo, hi), x_scale=scale, loss="huber", f_scale=huber_c,
                                max_nfev=HUBER_MAX_EVALUATIONS)
    except ValueError:
        return FitFailure("edge fit", "the disk's intensity edge model did not fit")
    x0, y0, a, b, logw = res.x[:5]
    blur = float(np.exp(logw))
    radius = float(res.x[5]) if fit_radius else R
    resid = res.fun
    sigma_I = float(np.sqrt(resid @ resid / max(len(resid) - len(p0), 1)))
    cov_p = sandwich_cov(res.jac, resid, len(p0), huber_c)
    if cov_p is None or not np.all(np.isfinite(cov_p)):
        return FitFailure("edge fit", "the disk's centre is not determined (degenerate points)")
    center = center0 + x0 * e1 + y0 * e2
    r = np.hypot(x - x0, y - y0)
    counts = (int(np.count_nonzero(r < radius)), int(np.count_nonzero(r >= radius)))
    E = np.column_stack([e1, e2])
    # Sampling limit: each scan line places the edge only to within one point spacing h (module docstring); along
    # a circle the phases of the ~2R/h crossings of each axis vary, so they average, but not as independent noise
    # (the fit's J^T J assumes that): counted as 2R/h crossings per axis. h grows on a tilted plane.
    inc = _incidence_deg(center, n, origin)
    h = spacing_m / np.sqrt(max(np.cos(np.radians(inc)), 0.3)) if np.isfinite(inc) else spacing_m
    quant_var = _sampling_sigma(h, blur, float(np.exp(w_lo))) ** 2 / max(2 * radius / h, 1.0)
    cov = E @ (cov_p[:2, :2] + quant_var * np.eye(2)) @ E.T
    sigma_offset = _offset_sigma(points[core][plane_in], intensity[core][plane_in], pc, n, origin, rms_plane,
                                 int(np.count_nonzero(plane_in)), noise, at=center)
    cov = cov + _offset_cov(center, n, origin, sigma_offset) + floor_cov(noise, center, origin)
    return FlatFit(center=center, cov=cov, normal=n, n_points=int(len(x)), rms_m=rms_plane, rms_intensity=sigma_I,
                   contrast=float(abs(a - b)), incidence_deg=inc, quadrant_counts=counts, background_spread=spread,
                   size_m=2 * radius, blur_m=blur)


DISK_CORE_FRACTION = 0.7
"""The disk's plane and intensity are taken from the points within this fraction of its radius (clear of the rim
and its mixed pixels)."""
DISK_RING_FRACTIONS = (1.3, 2.0)
"""The board's intensity is taken from the points between these multiples of the disk's radius."""
DISK_BOARD_GATE_M = 0.012
"""The board may lie this far behind the disk's face (a disk proud of its board) and still belong to the target."""


def _disk_residuals(p, x, y, I, R):
    x0, y0, a, b, logw = p[:5]
    radius = p[5] if len(p) > 5 else R
    w = np.exp(logw)
    r = np.hypot(x - x0, y - y0)
    return b + (a - b) * 0.5 * (1 + np.tanh((radius - r) / w)) - I


def _disk_jac(p, x, y, I, R):
    x0, y0, a, b, logw = p[:5]
    radius = p[5] if len(p) > 5 else R
    w = np.exp(logw)
    dx, dy = x - x0, y - y0
    r = np.maximum(np.hypot(dx, dy), 1e-12)
    t = np.tanh((radius - r) / w)
    S = 0.5 * (1 + t)
    dS = 0.5 * (1 - t * t) / w  # dS / d(radius - r)
    cols = [(a - b) * dS * dx / r,                 # x0: d(radius - r)/dx0 = dx / r
            (a - b) * dS * dy / r,                 # y0
            S, 1 - S,                              # a, b
            -(a - b) * dS * (radius - r)]          # log w
    if len(p) > 5:
        cols.append((a - b) * dS)                  # radius
    return np.column_stack(cols)


# --- candidate regions ---------------------------------------------------------------------------------------------

def region_stats(labels, points, n_labels: int):
    """Per-region moments of labelled points, vectorised.

    labels : (N,) int, 0 = no region, 1..n_labels; points : (N, 3) local frame
    Returns ``(count (L+1,), mean (L+1, 3), eigval (L+1, 3) ascending, eigvec (L+1, 3, 3))``, index = label.
    """
    labels = np.asarray(labels).ravel()
    L = n_labels + 1
    count = np.bincount(labels, minlength=L).astype(np.float64)
    safe = np.maximum(count, 1)
    mean = np.column_stack([np.bincount(labels, weights=points[:, a], minlength=L) for a in range(3)]) / safe[:, None]
    cov = np.empty((L, 3, 3))
    for a in range(3):
        da = points[:, a] - mean[labels, a]
        for b in range(a, 3):
            db = points[:, b] - mean[labels, b]
            v = np.bincount(labels, weights=da * db, minlength=L) / safe
            cov[:, a, b] = v
            cov[:, b, a] = v
    eigval, eigvec = np.linalg.eigh(cov)
    return count, mean, np.maximum(eigval, 0.0), eigvec


def blob_kind(eigval, expected_std_m: float, tol: float = 0.4, flat_m: float = 0.008,
              sampled_min_std_m=None, spacing_m=None) -> np.ndarray:
    """(L,) bool: flat regions whose two in-plane standard deviations match ``expected_std_m`` within ``tol``
    (relative; edge pixels are left out of regions, so they come out a little small).

    On a coarse grid the missing edge pixels are a large part of a small target: ``sampled_min_std_m`` (L,) is the
    smallest in-plane std the edge-free core of a true target can show at its point spacing
    (:func:`sampled_min_std`); the lower bound is the smaller of it and ``expected (1 - tol)``, so fine scans are
    tested as before. ``spacing_m`` (L,), the point spacing along the region's narrow axis, loosens the aspect test
    by the quarter pixel a core of two or three pixels a side can be off by.
    """
    s = np.sqrt(eigval)
    lo, hi = expected_std_m * (1 - tol), expected_std_m * (1 + tol * 0.5)
    if sampled_min_std_m is not None:
        lo = np.minimum(lo, sampled_min_std_m)
    slack = 0.0 if spacing_m is None else 0.25 * np.asarray(spacing_m)
    return (s[:, 0] < flat_m) & (s[:, 1] > lo) & (s[:, 2] < hi) & (s[:, 1] > 0.6 * s[:, 2] - slack)


def sampled_min_std(shape: str, size_m: float, spacing_m) -> np.ndarray:
    """Smallest in-plane std (m) of the edge-free core of a flat target part sampled at ``spacing_m`` (array).

    shape "square": a square of side ``size_m`` (a quadrant). An interval of length a sampled every h holds at
    least a/h - 1 samples; dropping the edge pixel at each end (an edge to a 4-neighbour) leaves m >= a/h - 3,
    and m samples h apart have std h sqrt((m^2 - 1) / 12).
    shape "disk": a disk of diameter ``size_m``. Pixels within about 1.5 h of the rim touch it and are dropped; the
    core is a disk of radius >= R - 1.5 h, std along any axis its radius / 2.
    ``spacing_m`` should be the spacing along the region's tilted axis (h / cos(incidence)).
    """
    h = np.maximum(np.asarray(spacing_m, dtype=np.float64), 1e-6)
    if shape == "square":
        m = size_m / h - 3
        return h * np.sqrt(np.maximum(m * m - 1, 0.0) / 12)
    if shape == "disk":
        return np.maximum(size_m / 2 - 1.5 * h, 0.0) / 2
    raise ValueError(f"{shape=} but expected 'square' or 'disk'")


def blob_max_area(expected_std_m: float, tol: float = 0.4) -> float:
    """The largest area (m^2) of a flat region that :func:`blob_kind` can accept.

    For a plane set of area A the disk has the least second moment, so ``var_1 + var_2 >= A / (2 pi)``;
    blob_kind caps both in-plane standard deviations at ``hi = expected (1 + tol / 2)``: ``A <= 4 pi hi^2``.
    """
    hi = expected_std_m * (1 + tol * 0.5)
    return float(4 * np.pi * hi * hi)


def edge_free_mask_grid(intensity_img, range_img, rel_contrast: float = 0.2, noise_sigmas: float = 5.0,
                        range_jump_m: float = 0.02, range_jump_per_m: float = 0.0):
    """(rows, cols) bool: valid pixels with no strong intensity edge or range jump to any valid 4-neighbour.

    An intensity edge between a and b: ``|Ia - Ib| > rel_contrast * max(Ia, Ib)`` and ``> noise_sigmas * sigma_I``,
    sigma_I estimated from the whole image (robust). A range jump: ``|ra - rb| > max(range_jump_m, range_jump_per_m
    * min(ra, rb))`` (the second term lets a steeply inclined surface through: its neighbours' ranges differ by
    range * step * tan(incidence)). A neighbour without a return is no edge: holes in the returns (dropouts on
    black, a speck of dust) leave their surroundings whole, so a dark quadrant with holes is still one region.
    The image is walked in blocks of rows (temporaries of a few MB whatever the scan size).
    """
    I = intensity_img
    rows, cols = I.shape
    blocks = _row_blocks(rows, cols)
    # sigma_I from horizontal neighbour differences: every one, or every stride-th of them (row-major) over 2 M
    counts = [int(np.count_nonzero(np.isfinite(np.diff(I[r0:r1], axis=1)))) for r0, r1 in blocks]
    total = sum(counts)
    stride = total // 1_000_000 if total > 2_000_000 else 1
    sample, offset = [], 0
    for (r0, r1), n in zip(blocks, counts):
        if n:
            dh = np.abs(np.diff(I[r0:r1], axis=1))
            sample.append(dh[np.isfinite(dh)][(-offset) % stride::stride])
        offset += n
    sample = np.concatenate(sample) if sample else np.zeros(0, dtype=I.dtype)
    sigma_I = 1.4826 * np.median(sample) / np.sqrt(2) if sample.size else 0.01
    sigma_I = max(float(sigma_I), 1e-3)
    free = np.isfinite(I) & np.isfinite(range_img)
    noise_floor = np.float32(noise_sigmas * sigma_I)

    def edges(Ia, Ib, ra, rb):
        # comparisons with NaN (no return) are False: no edge
        dI = np.abs(Ia - Ib)
        edge = (dI > rel_contrast * np.fmax(Ia, Ib)) & (dI > noise_floor)
        dr = np.abs(ra - rb)
        if range_jump_per_m:
            edge |= dr > np.maximum(range_jump_m, range_jump_per_m * np.fmin(ra, rb))
        else:
            edge |= dr > range_jump_m
        return ~edge

    for r0, r1 in blocks:
        # along the rows (column neighbours) ...
        keep = edges(I[r0:r1, :-1], I[r0:r1, 1:], range_img[r0:r1, :-1], range_img[r0:r1, 1:])
        free[r0:r1, :-1] &= keep
        free[r0:r1, 1:] &= keep
        # ... and across them (row r with row r + 1)
        r1b = min(r1, rows - 1)
        if r1b > r0:
            keep = edges(I[r0:r1b], I[r0 + 1:r1b + 1], range_img[r0:r1b], range_img[r0 + 1:r1b + 1])
            free[r0:r1b] &= keep
            free[r0 + 1:r1b + 1] &= keep
    return free, sigma_I


def _row_blocks(rows: int, cols: int, cells: int = 1 << 18):
    """(start, stop) row ranges of about ``cells`` image cells."""
    step = max(1, cells // max(cols, 1))
    return [(a, min(a + step, rows)) for a in range(0, rows, step)]
