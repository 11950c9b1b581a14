"""Sphere targets of a known diameter in a laser scan: candidate search and a fixed-radius least-squares fit.

Frames: every array here is in a LOCAL frame, the file frame shifted by a local origin chosen by the caller (UTM
coordinates lose precision in the squares of a fit). ``origin`` is the scanner position in that local frame, or
None when it is unknown (a registered or merged cloud).

Measurement model (:mod:`lasercal.scan.noise`): the noise is along the beam, ``sigma_i`` from the range, the
incidence and the intensity of each point. With a known scanner origin the fit minimises range residuals along each
ray, ``r_i = rho_i - t_i(c)``, where ``t_i(c)`` is the range at which ray i meets the sphere of centre ``c``: the
residual model matches the noise, so ``(J^T W J)^-1`` is the covariance of the model, scaled up by the fit's
variance factor when its residuals are larger and raised by the per-target floor. Without an origin, the residual
is the distance to the sphere surface, ``|p_i - c| - R``.

Candidate search:

- organised scans (:func:`sphere_seeds_grid`): in the range image, a sphere's nearest point is a local range
  minimum whose surroundings at 1.4 angular radii are background (farther by more than R/2, or no return) and whose
  inner ring at half a radius is on the sphere. Vectorised over the whole image; only the survivors are fitted.
- unorganised clouds (:func:`sphere_seeds_cloud`): normals (open3d) vote for a centre ``R`` behind each point; a
  voxel hash of the votes gives the candidates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .noise import MIN_COS_FOR_SIGMA, MIN_INTENSITY_FOR_SIGMA, TlsNoise, floor_cov, point_range_sigma, scale_up

MIN_COS_INCIDENCE = 0.2
"""Points whose beam meets the fitted sphere more grazing than this (78 deg) are left out: mixed pixels live there."""


@dataclass(frozen=True)
class SphereFit:
    """Result of :func:`fit_sphere` (local frame).

    center : (3,) float64 fitted centre
    cov : (3, 3) float64 covariance of the centre, m^2: ``max(vf, 1) (J^T W J)^-1`` plus the per-target floor
    inliers : (N,) bool, the points used in the final fit
    rms_m : RMS of the inliers' residuals (range residuals along the rays when the origin is known), metres
    sigma0_m : noise level the covariance stands for: ``range_sigma_m * sqrt(max(vf, 1))``
    converged : the Gauss-Newton step fell below 1 um
    variance_factor : chi-square per degree of freedom of the inliers under the noise model (vf)
    """

    center: np.ndarray
    cov: np.ndarray
    inliers: np.ndarray
    rms_m: float
    sigma0_m: float
    converged: bool
    variance_factor: float = 1.0

    @property
    def n_points(self) -> int:
        return int(np.count_nonzero(self.inliers))


def _rays(points, origin):
    """(rho (N,), u (N, 3)): range and unit direction of each point from ``origin``."""
    rel = points - origin
    rho = np.linalg.norm(rel, axis=1)
    return rho, rel / rho[:, None]


def _ray_model(points, center, radius, origin, rays=None):
    """Range residuals of points along their rays from ``origin`` to the sphere (center, radius): the model written
    out step by step; the fit uses :func:`_residuals`, the same numbers in fewer array passes
    (tests/test_scan_fast_paths.py holds one to the other).

    ``rays``: :func:`_rays` of the points, when already computed (they do not depend on the centre).
    Returns ``(r, J, cos_inc, hit)``: (N,) residual measured - predicted range, (N, 3) d r / d center,
    (N,) cosine of the incidence at the predicted hit, (N,) bool ray meets the sphere.
    """
    rho, u = _rays(points, origin) if rays is None else rays
    q = center - origin
    b = u @ q
    disc = b * b - (q @ q - radius * radius)
    hit = disc > 0
    sq = np.sqrt(np.where(hit, disc, 0.0))
    t = b - sq
    r = rho - t
    with np.errstate(divide="ignore", invalid="ignore"):
        dt_dc = u - (b[:, None] * u - q) / sq[:, None]
    J = np.where(hit[:, None], -dt_dc, 0.0)
    return r, J, sq / radius, hit


def _surface_model(points, center, radius):
    d = points - center
    dist = np.linalg.norm(d, axis=1)
    return dist - radius, -d / np.maximum(dist, 1e-12)[:, None]


def fit_sphere(points, radius: float, center0, origin=None, *, range_sigma_m: float = 0.002,
               grazing_exponent: float = 0.5, trim_sigmas: float = 3.5, gate_m: float | None = None,
               max_outer: int = 6, max_iter: int = 15, noise: TlsNoise | None = None,
               intensity=None) -> SphereFit | None:
    """Least-squares centre of a sphere of KNOWN radius, trimming outliers (stand, board, mixed edge pixels).

    Parameters
    ----------
    points : (N, 3) float64, local frame, metres (the neighbourhood of one candidate; clutter allowed)
    radius : sphere radius, metres (fixed)
    center0 : (3,) starting centre, within about R/2 of the truth
    origin : (3,) scanner position in the local frame, or None (unknown: surface-distance residuals)
    noise : the scanner's noise model (default: ``TlsNoise(range_sigma_m, grazing_exponent)``)
    intensity : (N,) normalised intensities of the points (the noise model may use them), or None
    trim_sigmas : residuals beyond this many (robust) sigmas are outliers
    gate_m : first-pass outlier gate, metres (default R / 3)

    Returns
    -------
    SphereFit, or None when fewer than 6 points support the sphere.
    """
    points = np.asarray(points, dtype=np.float64)
    c = np.asarray(center0, dtype=np.float64).copy()
    n = len(points)
    if n < 6:
        return None
    if noise is None:
        noise = TlsNoise(range_sigma_m=range_sigma_m, grazing_exponent=grazing_exponent)
    if intensity is not None:
        intensity = np.asarray(intensity, dtype=np.float64)
    gate = radius / 3 if gate_m is None else gate_m
    rays = _rays(points, origin) if origin is not None else None  # fixed for the whole fit
    strength = _strength_factor(noise, intensity) if origin is not None else None  # fixed too
    sel = np.ones(n, dtype=bool)
    scale = None
    converged = False
    for outer in range(max_outer):
        # inner Gauss-Newton on a fixed selection: only the selected points are evaluated (the same sums as
        # over all points with the others masked out, at the cost of the selection)
        if outer == 0:
            p_sel, rays_sel, i_sel, s_sel = points, rays, intensity, strength
        else:
            p_sel = points[sel]
            rays_sel = (rays[0][sel], rays[1][sel]) if rays is not None else None
            i_sel = intensity[sel] if intensity is not None else None
            s_sel = strength[sel] if strength is not None else None
        for _ in range(max_iter):
            r, J, g, ok = _residuals(p_sel, c, radius, origin, noise, rays_sel, i_sel, s_sel)
            use = ok if outer > 0 else sel & ok
            if np.count_nonzero(use) < 6:
                return None
            w = g * use  # the weights, zero for the points left out (no copies of the selection)
            Jw = J * w[:, None]
            step = _solve3(Jw.T @ Jw, -(Jw.T @ (r * w)))
            if step is None:
                return None
            step_norm = float(np.sqrt(step @ step))
            if step_norm > radius:  # do not jump off the candidate
                step *= radius / step_norm
            c = c + step
            converged = step_norm < 1e-6
            if converged:
                break
        r, J, g, ok = _residuals(points, c, radius, origin, noise, rays, intensity, strength)
        z = r * g  # residuals in sigmas of the noise model
        inl = ok & ((np.abs(r) < gate) if scale is None else (np.abs(z) < trim_sigmas * scale))
        if np.count_nonzero(inl) < 6:
            return None
        # the robust spread of z, at least a quarter of the model's (a fit cannot be 4x better than the scanner)
        scale = max(1.4826 * np.median(np.abs(z[inl])), 0.25)
        new_sel = ok & (np.abs(z) < trim_sigmas * scale)
        if outer > 0 and np.array_equal(new_sel, sel):
            break
        sel = new_sel
    # r, J, g, ok are those at the final centre (it has not moved since they were computed)
    use = sel & ok
    m = int(np.count_nonzero(use))
    if m < 6:
        return None
    Jw, zw = J[use] * g[use, None], r[use] * g[use]
    H = Jw.T @ Jw
    vf = float(zw @ zw / max(m - 3, 1))
    try:
        cov = scale_up(np.linalg.inv(H), vf) + floor_cov(noise, c, origin)
    except np.linalg.LinAlgError:
        return None
    rms = float(np.sqrt(np.mean(r[use] ** 2)))
    return SphereFit(center=c, cov=cov, inliers=use, rms_m=rms, sigma0_m=noise.range_sigma_m * np.sqrt(max(vf, 1.0)),
                     converged=converged, variance_factor=vf)


def _solve3(H: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """x with ``H x = b`` for a symmetric 3x3 ``H`` (normal equations), by its adjugate in Python floats: the
    Gauss-Newton step of every iteration, where numpy.linalg.solve's per-call overhead is most of the cost.
    None when H is singular."""
    (a, d, e), (_, b_, f), (_, _, c) = H.tolist()
    # cofactors of the symmetric matrix [[a, d, e], [d, b_, f], [e, f, c]]
    A, B, C = b_ * c - f * f, a * c - e * e, a * b_ - d * d
    D, E, F = e * f - d * c, d * f - b_ * e, d * e - a * f
    det = a * A + d * D + e * E
    if not det != 0.0 or not np.isfinite(det):
        return None
    x, y, z = b.tolist()
    return np.array([A * x + D * y + E * z, D * x + B * y + F * z, E * x + F * y + C * z]) / det


def _residuals(points, c, radius, origin, noise: TlsNoise, rays=None, intensity=None, strength=None):
    """(r, J, g, ok): residuals (metres), Jacobian, weights 1 / sigma_i of the noise model, and usable flags.

    ``strength``: :func:`_strength_factor` of ``intensity``, when already computed (it does not depend on the
    centre). Rows of ``J`` and ``g`` where ``ok`` is False are finite but meaningless (every caller masks them)."""
    if origin is None:
        d = points - c
        dist = np.sqrt(np.einsum("ij,ij->i", d, d))
        J = -d / np.maximum(dist, 1e-12)[:, None]
        # the scanner's direction is unknown: the noise taken at normal incidence
        if intensity is None or not noise.intensity_exponent:
            g = np.full(len(dist), 1.0 / point_range_sigma(noise, 0.0, 1.0))
        else:
            g = 1.0 / point_range_sigma(noise, np.zeros(len(dist)), np.ones(len(dist)), intensity)
        return dist - radius, J, g, np.ones(len(dist), dtype=bool)
    rho, u = _rays(points, origin) if rays is None else rays
    # the ray model of _ray_model in fewer array passes (one call per Gauss-Newton step: its cost is the fit's):
    # t = b - sq, d t / d c = u - (b u - q) / sq, so J = -dt/dc = (b / sq - 1) u - q / sq
    q = c - origin
    b = u @ q
    sq = np.sqrt(np.maximum(b * b - (q @ q - radius * radius), 0.0))
    cos_inc = sq / radius
    ok = cos_inc >= MIN_COS_INCIDENCE  # implies the ray meets the sphere (sq > 0)
    inv_sq = 1.0 / np.where(ok, sq, 1.0)
    J = u * (b * inv_sq - 1.0)[:, None] - inv_sq[:, None] * q
    if strength is None:
        strength = _strength_factor(noise, intensity)
    return rho - b + sq, J, 1.0 / _sigma_of(noise, rho, cos_inc, strength), ok


def _strength_factor(noise: TlsNoise, intensity):
    """(N,) the intensity part of :func:`lasercal.scan.noise.point_range_sigma`, or None (fixed over a fit)."""
    if intensity is None or not noise.intensity_exponent:
        return None
    inten = np.maximum(np.asarray(intensity, dtype=np.float64), MIN_INTENSITY_FOR_SIGMA)
    return (noise.reference_intensity / inten) ** noise.intensity_exponent


def _sigma_of(noise: TlsNoise, rho, cos_inc, strength):
    """:func:`lasercal.scan.noise.point_range_sigma` with its intensity part precomputed (``strength``)."""
    cos_eff = np.clip(cos_inc, MIN_COS_FOR_SIGMA, 1.0)
    sigma = noise.range_sigma_m / cos_eff ** noise.grazing_exponent
    if strength is not None:
        sigma = sigma * strength
    if noise.encoder_sigma_rad:
        tan_inc = np.sqrt(1.0 - cos_eff ** 2) / cos_eff
        sigma = np.hypot(sigma, rho * noise.encoder_sigma_rad * tan_inc)
    return sigma


def sphere_support(points, center, radius, origin, sigma_m: float) -> dict:
    """How the neighbourhood of a fitted sphere agrees with a solid sphere seen from ``origin``.

    For every point whose ray passes within 0.9 R of the centre: ``support`` (range within 4 sigma of the sphere's
    front), ``occluded`` (nearer: something in front, allowed) and ``violations`` (farther: a solid sphere would
    hide it, so there is no sphere there). Returns a dict of those three counts.
    """
    rel = points - origin
    rho = np.linalg.norm(rel, axis=1)
    u = rel / rho[:, None]
    q = center - origin
    b = u @ q
    disc = b * b - (q @ q - (0.9 * radius) ** 2)
    inside = disc > 0
    disc_full = b * b - (q @ q - radius ** 2)
    t = b - np.sqrt(np.maximum(disc_full, 0.0))
    cos_inc = np.sqrt(np.maximum(disc_full, 0.0)) / radius
    tol = 4 * sigma_m / np.maximum(cos_inc, 0.3) ** 0.5 + 0.002
    dr = rho - t
    return {"support": int(np.count_nonzero(inside & (np.abs(dr) <= tol))),
            "occluded": int(np.count_nonzero(inside & (dr < -tol))),
            "violations": int(np.count_nonzero(inside & (dr > tol)))}


# --- candidates on an organised grid -------------------------------------------------------------------------------

def _minimum_filter5(img: np.ndarray) -> np.ndarray:
    """The 5 x 5 minimum of ``img`` (2-D), borders by the nearest pixel: ``scipy.ndimage.minimum_filter(img, size=5,
    mode="nearest")``, the same values, as the minimum of shifted slices along each axis (measured 4.7x faster on a
    1000 x 4000 float32 image: eight whole-array passes, where scipy's 1-D filters walk the lines one by one)."""
    if img.size == 0:
        return img.copy()
    padded = np.pad(img, 2, mode="edge")
    rows, cols = img.shape
    down = padded[0:rows].copy()
    for k in range(1, 5):
        np.minimum(down, padded[k:k + rows], out=down)
    out = down[:, 0:cols].copy()
    for k in range(1, 5):
        np.minimum(out, down[:, k:k + cols], out=out)
    return out


SEED_BLOCK_CELLS = 1 << 18
"""Image cells per block of the range-minimum search (bounds its temporaries to a few MB at any scan size)."""
_RING_ANGLES = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)
_INNER_ANGLES = np.linspace(0.0, 2 * np.pi, 8, endpoint=False) + np.pi / 8


def sphere_seeds_grid(range_img, cos_el_img_fn, step_row_rad: float, step_col_rad: float, radius: float,
                      min_radius_px: float = 1.5) -> np.ndarray:
    """Candidate sphere front points in a range image.

    Parameters
    ----------
    range_img : (rows, cols) float32 range, metres, NaN for no return; rows go with elevation, columns with azimuth
    cos_el_img_fn : callable (rows_idx, cols_idx) -> cos(elevation) of those pixels (columns shrink by cos(el))
    step_row_rad, step_col_rad : angular step between rows and between columns (at the horizon)
    radius : sphere radius, metres
    min_radius_px : spheres smaller than this many pixels in radius are not searched for

    Returns
    -------
    (K, 2) int64 ``(row, col)`` of the seeds, nearest first, one per sphere-sized neighbourhood.
    """
    rows, cols = range_img.shape
    # local minima of the range, in blocks of rows with a 2-row halo (the 5 x 5 filter sees the same pixels)
    ri, ci = [], []
    block = max(1, SEED_BLOCK_CELLS // max(cols, 1))
    for r0 in range(0, rows, block):
        r1 = min(r0 + block, rows)
        h0, h1 = max(r0 - 2, 0), min(r1 + 2, rows)
        rng = np.where(np.isfinite(range_img[h0:h1]), range_img[h0:h1], np.inf).astype(np.float32, copy=False)
        local_min = (rng == _minimum_filter5(rng)) & np.isfinite(rng)
        r, c = np.nonzero(local_min[r0 - h0:r1 - h0])
        ri.append(r + r0)
        ci.append(c)
    ri, ci = np.concatenate(ri), np.concatenate(ci)
    if len(ri) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    d = range_img[ri, ci].astype(np.float64)
    alpha = np.arcsin(np.clip(radius / (d + radius), 0, 1))  # angular radius of the silhouette
    cos_el = np.maximum(cos_el_img_fn(ri, ci), 0.05)
    a_row = alpha / step_row_rad
    a_col = alpha / (step_col_rad * cos_el)
    keep = np.minimum(a_row, a_col) >= min_radius_px
    ri, ci, d, a_row, a_col = ri[keep], ci[keep], d[keep], a_row[keep], a_col[keep]

    def sample(sl, frac, angles):
        rr = np.rint(ri[sl, None] + frac * a_row[sl, None] * np.sin(angles)[None]).astype(np.int64)
        cc = np.rint(ci[sl, None] + frac * a_col[sl, None] * np.cos(angles)[None]).astype(np.int64)
        inside = (rr >= 0) & (rr < rows) & (cc >= 0) & (cc < cols)
        vals = np.full(rr.shape, np.nan, dtype=np.float32)
        vals[inside] = range_img[rr[inside], cc[inside]]
        return vals, inside

    # in chunks of minima (a noisy range image has a local minimum every few pixels: millions in a full scan)
    ok = np.zeros(len(ri), dtype=bool)
    for a in range(0, len(ri), 1 << 16):
        sl = slice(a, a + (1 << 16))
        # inner ring: on the sphere (valid, between the front and the middle); the cheaper test, first
        inner, _ = sample(sl, 0.5, _INNER_ANGLES)
        dd = d[sl, None]
        on = np.isfinite(inner) & (inner > dd - 0.02) & (inner < dd + 0.5 * radius)
        cand = np.flatnonzero(np.count_nonzero(on, axis=1) >= 6) + a
        if len(cand) == 0:
            continue
        # outer ring: background (no return, or farther than the sphere's middle; a sphere beside a wall or a hull
        # still has most of its ring free). Samples outside the image are unknown, not background: at the edge of
        # the scan window (the floor at its -60 deg bottom row) a half-ring of them made every noise minimum a seed
        outer, inside = sample(cand, 1.45, _RING_ANGLES)
        background = inside & (~np.isfinite(outer) | (outer > d[cand, None] + 0.5 * radius))
        ok[cand[np.count_nonzero(background, axis=1) >= 9]] = True
    ri, ci, d, a_row, a_col = ri[ok], ci[ok], d[ok], a_row[ok], a_col[ok]
    # non-maximum suppression: nearest first, one seed per silhouette
    order = np.argsort(d)
    taken = np.zeros(len(order), dtype=bool)
    seeds = []
    for k in order:
        if taken[k]:
            continue
        seeds.append((ri[k], ci[k]))
        near = (np.abs(ri - ri[k]) <= a_row[k]) & (np.abs(ci - ci[k]) <= a_col[k])
        taken |= near
    return np.array(seeds, dtype=np.int64).reshape(-1, 2)


# --- candidates in an unorganised cloud ----------------------------------------------------------------------------

NORMAL_NEIGHBOURS = 12
"""Neighbours (within R / 2) of each point's normal in the voting: 12 give a normal to a few degrees on a sphere of
TLS noise, at half the cost of 24."""


def sphere_seeds_cloud(points, radius: float, origin=None, voxel_m: float | None = None,
                       min_votes: int = 8, return_votes: bool = False):
    """Candidate sphere centres of an unorganised cloud by normal voting.

    Each point's normal (open3d, from neighbours within R/2) is turned towards the scanner (``origin``; towards
    the outside of the point's neighbourhood when unknown, both ways) and votes for a centre R behind the point.
    Votes are counted in a voxel hash of side ``voxel_m`` (default R/3); voxels with at least ``min_votes`` votes
    that are the best of their 3x3x3 neighbourhood are the candidates.

    points : (N, 3) float64 local frame. Returns (K, 3) float64 candidate centres, most votes first (and their
    (K,) vote counts with ``return_votes``).
    """
    import open3d as o3d

    points = np.asarray(points, dtype=np.float64)
    empty = (np.zeros((0, 3)), np.zeros(0)) if return_votes else np.zeros((0, 3))
    if len(points) < min_votes:
        return empty
    voxel = radius / 3 if voxel_m is None else voxel_m
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius / 2, max_nn=NORMAL_NEIGHBOURS))
    normals = np.asarray(pcd.normals)
    if origin is not None:
        towards = np.einsum("ij,ij->i", normals, np.asarray(origin) - points) < 0
        normals[towards] *= -1  # now pointing towards the scanner (out of the sphere)
        votes = points - radius * normals
    else:
        votes = np.concatenate([points - radius * normals, points + radius * normals])
    key_xyz = np.floor(votes / voxel).astype(np.int64)
    lo = key_xyz.min(axis=0)
    key_xyz -= lo
    span = key_xyz.max(axis=0) + 3
    keys = (key_xyz[:, 0] * span[1] + key_xyz[:, 1]) * span[2] + key_xyz[:, 2]
    uniq, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
    strong = np.flatnonzero(counts >= min_votes)
    if len(strong) == 0:
        return empty
    # local maximum among the 26 neighbours, by sorted-key look-up (vectorised over the strong voxels)
    is_max = np.ones(len(strong), dtype=bool)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                if (dx, dy, dz) == (0, 0, 0):
                    continue
                nb = uniq[strong] + (dx * span[1] + dy) * span[2] + dz
                j = np.minimum(np.searchsorted(uniq, nb), len(uniq) - 1)
                there = uniq[j] == nb
                is_max &= ~there | (counts[j] <= counts[strong])
    cand = strong[is_max]
    cand = cand[np.argsort(-counts[cand], kind="stable")]
    mean = np.column_stack([np.bincount(inv.ravel(), weights=votes[:, a], minlength=len(uniq)) for a in range(3)])
    centres = mean[cand] / counts[cand, None]
    return (centres, counts[cand]) if return_votes else centres
