"""Sub-pixel centres of round targets (spheres, flat disks) from their silhouette edges.

Pipeline for one image (float, one channel, any unit; ``noise`` is the per-pixel noise in that unit):

1. :func:`blob_candidates` -- white and black top-hat (a rectangular opening larger than the largest plausible
   blob removes walls, floor and other extended structure), threshold far above the noise, connected components;
   long thin components (stands, wall edges) are dropped here, every other component gives one seed per lobe of
   its distance transform (two lobes: two touching targets, flagged ``merged`` later).
2. :func:`fit_blob` -- edge-based refinement from a seed: a coarse circle from the strongest radial gradients,
   then a few rounds of (a) per-sector fits of a blurred step ``a + b * Phi(-(d - delta) / s) + c * d`` to the
   pixels near the current outline (``d`` is the radial distance of a pixel from the outline, ``s`` the edge
   blur, shared by the blob), giving one sub-pixel edge point per sector with its standard deviation, and (b) a
   fit of the 3D silhouette model to the undistorted edge directions (``camera.unproject``):

   - sphere: the silhouette is the tangent cone, a circle on the unit sphere of directions; the cone axis is the
     direction of the true 3D centre (exact for any position in the image and any lens distortion), and the
     half-angle gives the range ``R / sin(alpha)`` from the known diameter;
   - disk: a circle of known radius in a plane; its pose (centre, normal) is fitted to the edge rays by the
     Sampson distance to the imaged conic. A conic has two poses (tilt +-tau about its major axis) that differ
     in where the disk centre projects; without a prior on the normal the midpoint is reported and the half
     difference enters the covariance (flag ``tilt_ambiguous``).

   The image-space ellipse of the edge points (its centre is what a plain ellipse detector would report) is kept
   for diagnostics: the difference to the cone axis is the perspective and distortion offset, largest in the
   image corners.

Sub-pixel edges instead of thresholded centroids: a lit sphere is brighter on one side, which moves an intensity
or threshold centroid by up to half a pixel; the per-sector step fits have their own level and contrast, so
shading only matters through the sectors it makes ambiguous (those are rejected by their contrast).

3. :func:`fit_sphere_pixels` -- visible spheres: a lit sphere's shaded side fades into the background and leaves
   too few clean edge sectors, so the whole window is fitted as an image instead (the cone, a Lambertian interior,
   a background plane, the pixel box and blur; see the section comment there).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.special import ndtr

from ..geometry.camera import CameraModel


@dataclass(frozen=True)
class BlobSeed:
    """A connected component (or one lobe of it) worth fitting.

    uv : (2,) seed centre, px; radius_px : seed radius, px; polarity : +1 brighter, -1 darker than around
    label_mask : (h, w) bool mask of the component in its bounding box ``bbox = (x0, y0, w, h)``
    n_lobes : lobes found in the component (> 1: touching targets)
    """

    uv: np.ndarray
    radius_px: float
    polarity: int
    bbox: tuple[int, int, int, int]
    label_mask: np.ndarray
    n_lobes: int = 1
    touches_border: bool = False
    strength: float = 0.0


@dataclass(frozen=True)
class BlobFit:
    """Result of :func:`fit_blob`.

    uv : (2,) image of the 3D centre (cone axis for spheres, disk centre for disks), px
    cov : (2, 2) covariance of ``uv``, px^2 (fit residuals and Jacobian)
    uv_ellipse : (2,) centre of the image-space ellipse fitted to the edge points (no perspective correction), px
    ellipse : ((cx, cy), (full_width, full_height), angle_deg) image-space ellipse (cv2 RotatedRect layout)
    radius_px : mean radius of the image-space ellipse, px
    range_m : distance of the 3D centre from the camera implied by the known size, metres
    edges_uv : (n, 2) accepted sub-pixel edge points, px
    edge_sigma_px : (n,) their standard deviations from the step fits
    coverage : fraction of sectors (around the outline) with an accepted edge
    rms_px : RMS distance of the accepted edge points from the fitted silhouette, px
    contrast : median step height of the accepted sectors (image unit, signed: + bright blob)
    blur_px : fitted edge blur s, px
    model : "sphere" | "disk"
    ok : the fit converged to a round outline
    flags : reasons the fit is doubtful
    """

    uv: np.ndarray
    cov: np.ndarray
    uv_ellipse: np.ndarray
    ellipse: tuple
    radius_px: float
    range_m: float
    edges_uv: np.ndarray
    edge_sigma_px: np.ndarray
    coverage: float
    rms_px: float
    contrast: float
    blur_px: float
    model: str
    ok: bool
    flags: tuple[str, ...] = ()
    extra: dict = field(default_factory=dict, compare=False)


# --- candidates ---------------------------------------------------------------------------------------------------

def blob_candidates(image: np.ndarray, noise: float, r_min_px: float, r_max_px: float,
                    threshold_sigma: float = 12.0, max_elongation: float = 3.0, max_seeds: int = 60) -> list[BlobSeed]:
    """Seeds of round blobs of radius ``r_min_px .. r_max_px`` (both polarities).

    image : (H, W) float; noise : per-pixel noise standard deviation in the image's unit.
    """
    img = np.asarray(image, dtype=np.float32)
    H, W = img.shape
    se = int(2 * np.ceil(1.3 * r_max_px) + 3)
    se = min(se, (min(H, W) // 2) * 2 - 1)
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (se, se))
    smooth = cv2.GaussianBlur(img, (0, 0), 1.0)
    # Gaussian(1 px) of white noise: sigma / (2 sqrt(pi)) = 0.28 sigma
    thr = threshold_sigma * 0.28 * noise
    seeds: list[BlobSeed] = []
    for polarity, op in ((1, cv2.MORPH_TOPHAT), (-1, cv2.MORPH_BLACKHAT)):
        hat = cv2.morphologyEx(smooth, op, kernel, borderType=cv2.BORDER_REPLICATE)
        # seeds far above the background of the top-hat itself (vignetting, curved horizons leave some)
        hat_bg = 1.4826 * float(np.median(np.abs(hat - np.median(hat))))
        mask = (hat > max(thr, 8.0 * hat_bg)).astype(np.uint8)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        for k in range(1, n):
            x0, y0, w, h, area = (int(v) for v in stats[k])
            if max(w, h) > 5 * r_max_px:
                continue
            # the blob's own region: above 30 % of its peak, around the seed component
            g = int(np.ceil(r_max_px))
            bx0, by0 = max(0, x0 - g), max(0, y0 - g)
            bx1, by1 = min(W, x0 + w + g), min(H, y0 + h + g)
            sub = hat[by0:by1, bx0:bx1]
            seed_m = labels[by0:by1, bx0:bx1] == k
            peak = float(sub[seed_m].max())
            n2, lab2 = cv2.connectedComponents((sub > 0.3 * peak).astype(np.uint8), connectivity=8)
            ids = np.unique(lab2[seed_m & (sub > 0.3 * peak)])
            comp_half = np.isin(lab2, ids[ids > 0])
            area = int(comp_half.sum())
            if area < max(5.0, 0.5 * np.pi * (0.6 * r_min_px) ** 2) or area > 5.0 * np.pi * r_max_px ** 2:
                continue
            x0, y0 = bx0, by0
            w, h = bx1 - bx0, by1 - by0
            comp = comp_half
            ys, xs = np.nonzero(comp_half)
            if len(xs) < 5:
                continue
            cov = np.cov(np.vstack([xs, ys]).astype(float)) + np.eye(2) / 12
            ev = np.linalg.eigvalsh(cov)
            if np.sqrt(ev[1] / max(ev[0], 1e-9)) > max_elongation:
                continue
            touches = bool(xs.min() + x0 <= 0 or ys.min() + y0 <= 0 or xs.max() + x0 >= W - 1 or
                           ys.max() + y0 >= H - 1)
            lobes = [lb for lb in _lobes(comp_half) if lb[1] >= 0.6 * r_min_px]
            for (cx, cy), r in lobes:
                seeds.append(BlobSeed(np.array([x0 + cx, y0 + cy], float), max(r, 1.5), polarity,
                                      (x0, y0, w, h), comp, n_lobes=len(lobes),
                                      touches_border=touches, strength=peak * area))
    seeds.sort(key=lambda s: -s.strength)
    return seeds[:max_seeds]


def dog_candidates(image: np.ndarray, noise: float, r_min_px: float, r_max_px: float,
                   threshold_sigma: float = 10.0, scale_step: float = 1.25, max_candidates: int = 200,
                   roi: np.ndarray | None = None) -> list[BlobSeed]:
    """Seeds of round blobs of radius ``r_min_px .. r_max_px`` (both polarities) from a scale-normalised
    difference-of-Gaussians stack (a uniform disk of radius r responds most at sigma = r / sqrt(2)).

    Large scales are computed on a Gaussian pyramid (cv2.pyrDown) so that a visible image costs a few tens of ms.
    A seed's strength is its DoG response over the response's own noise (measured per scale by the MAD);
    ``roi`` : optional (H, W) bool mask of where seeds may lie.
    """
    img = np.asarray(image, dtype=np.float32)
    H, W = img.shape
    s_lo, s_hi = max(r_min_px / np.sqrt(2), 0.8), max(r_max_px / np.sqrt(2), 1.0)
    sigmas = s_lo * scale_step ** np.arange(int(np.ceil(np.log(s_hi / s_lo) / np.log(scale_step))) + 1)
    k = 1.3
    pyr = [img]
    while len(pyr) < 6 and min(pyr[-1].shape) > 40:
        pyr.append(cv2.pyrDown(pyr[-1]))
    found = []
    for s in sigmas:
        lev = int(np.clip(np.floor(np.log2(s / 1.6)), 0, len(pyr) - 1)) if s > 1.6 else 0
        f = 2.0 ** lev
        base = pyr[lev]
        # pyrDown already blurred by ~1 px at its level: subtract that in quadrature
        s_l = s / f
        s0 = np.sqrt(max(s_l ** 2 - (1.0 if lev else 0.0), 0.25))
        s1 = np.sqrt(max((k * s_l) ** 2 - (1.0 if lev else 0.0), 0.3))
        g0 = cv2.GaussianBlur(base, (0, 0), s0)
        g1 = cv2.GaussianBlur(base, (0, 0), s1)
        dog = g0 - g1
        mad = 1.4826 * float(np.median(np.abs(dog[::2, ::2] - np.median(dog[::2, ::2]))))
        sd = max(mad, 1e-12)
        for pol, resp in ((1, dog), (-1, -dog)):
            dil = cv2.dilate(resp, np.ones((3, 3), np.uint8))
            pk = (resp >= dil) & (resp > threshold_sigma * sd)
            ys, xs = np.nonzero(pk)
            u, v = (xs + 0.5) * f - 0.5, (ys + 0.5) * f - 0.5
            if roi is not None:
                inside = roi[np.clip(np.rint(v).astype(int), 0, H - 1), np.clip(np.rint(u).astype(int), 0, W - 1)]
                xs, ys, u, v = xs[inside], ys[inside], u[inside], v[inside]
            z = resp[ys, xs] / sd
            top = np.argsort(-z)[:max_candidates]
            found += [(float(z[i]), float(u[i]), float(v[i]), float(s * np.sqrt(2)), pol, 0.0) for i in top]
    found.sort(key=lambda t: -t[0])
    found = found[:4 * max_candidates]
    seeds: list[BlobSeed] = []
    kept = np.zeros((0, 4))   # u, v, r, polarity
    for z, u, v, r, pol, val in found:
        if len(kept):
            rr = 0.7 * np.maximum(r, kept[:, 2])
            if np.any((np.hypot(kept[:, 0] - u, kept[:, 1] - v) < rr) & (kept[:, 3] == pol)):
                continue
        kept = np.vstack([kept, [u, v, r, pol]])
        seeds.append(BlobSeed(np.array([u, v]), r, pol, (0, 0, 0, 0), np.zeros((0, 0), bool), strength=z))
        if len(seeds) >= max_candidates:
            break
    return seeds


def quick_circle(image: np.ndarray, uv0, r0: float, noise: float, n_rays: int = 32, min_rays: float = 0.4):
    """Cheap roundness test of a seed: the strongest radial step on ``n_rays`` rays, a robust circle through them
    (at least a fraction ``min_rays`` of the rays must have a step).

    Returns (centre (2,), radius px, fraction of rays that agree with the circle, signed median step) or None.
    A round blob gives agreeing rays all around; a bar, an L-corner or a square quadrant does not.
    """
    img = np.asarray(image, dtype=np.float32)
    uv0 = np.asarray(uv0, float)
    t = np.linspace(0, 2 * np.pi, n_rays, endpoint=False)
    dirs = np.column_stack([np.cos(t), np.sin(t)])
    radii = np.arange(0.25 * r0, 1.9 * r0 + 2.5, 0.5)
    pts = uv0 + dirs[:, None, :] * radii[None, :, None]
    prof = _bilinear(img, pts.reshape(-1, 2)).reshape(n_rays, len(radii))
    g = -np.gradient(prof, axis=1)           # > 0 for a bright blob
    med = np.median(g)
    pol = 1.0 if np.sum(np.max(g, axis=1)) >= np.sum(-np.min(g, axis=1)) else -1.0
    gp = g * pol
    k = np.argmax(gp, axis=1)
    strength = gp[np.arange(n_rays), k]
    good = strength > max(4 * noise, 0.3 * np.median(strength))
    edge = uv0 + dirs * radii[k][:, None]
    if good.sum() < min_rays * n_rays:
        return None
    c, r = _circle_fit(edge[good])
    for _ in range(2):
        res = np.hypot(*(edge - c).T) - r
        keep = good & (np.abs(res) < max(1.0, 0.12 * r))
        if keep.sum() < min_rays * n_rays:
            return None
        c, r = _circle_fit(edge[keep])
    res = np.hypot(*(edge - c).T) - r
    agree = good & (np.abs(res) < max(1.0, 0.12 * r))
    step = float(np.median(strength[agree])) * pol * 0.5 * (radii[1] - radii[0]) * 4
    return c, float(r), float(agree.mean()), step


def _lobes(mask: np.ndarray) -> list[tuple[tuple[float, float], float]]:
    """Centres and radii of the round lobes of a binary mask (peaks of its distance transform)."""
    m = np.pad(mask.astype(np.uint8), 1)
    dt = cv2.distanceTransform(m, cv2.DIST_L2, 5)
    dmax = float(dt.max())
    if dmax <= 0:
        return []
    peaks = (dt >= cv2.dilate(dt, np.ones((3, 3), np.uint8))) & (dt >= 0.55 * dmax)
    ys, xs = np.nonzero(peaks)
    order = np.argsort(-dt[ys, xs])
    lobes: list[tuple[tuple[float, float], float]] = []
    for i in order:
        x, y, r = float(xs[i] - 1), float(ys[i] - 1), float(dt[ys[i], xs[i]])
        if all(np.hypot(x - c[0], y - c[1]) > 1.2 * max(r, rr) for c, rr in lobes):
            # a lobe must be separated from the others by a neck (the mask thins between them)
            if lobes:
                c, rr = lobes[0]
                n_s = 20
                line = [dt[int(round(y + 1 + (c[1] - y) * t)), int(round(x + 1 + (c[0] - x) * t))]
                        for t in np.linspace(0, 1, n_s)]
                if min(line) > 0.75 * min(r, rr):
                    continue
            lobes.append(((x, y), r + 0.5))
    return lobes


# --- sub-pixel edges ----------------------------------------------------------------------------------------------

def _bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    m = uv.astype(np.float32).reshape(-1, 1, 2)
    return cv2.remap(img, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).ravel()


def _coarse_circle(img: np.ndarray, uv0: np.ndarray, r0: float) -> tuple[np.ndarray, float] | None:
    """Circle through the strongest radial gradients on 48 rays from ``uv0`` (robust to partial segmentation)."""
    n_rays = 48
    t = np.linspace(0, 2 * np.pi, n_rays, endpoint=False)
    dirs = np.column_stack([np.cos(t), np.sin(t)])
    radii = np.arange(0.5, 2.2 * r0 + 3, 0.25)
    pts = uv0 + dirs[:, None, :] * radii[None, :, None]
    prof = _bilinear(img, pts.reshape(-1, 2)).reshape(n_rays, len(radii))
    g = np.abs(np.gradient(prof, axis=1))
    k = np.argmax(g, axis=1)
    strength = g[np.arange(n_rays), k]
    good = strength > 0.25 * np.median(strength)
    edge = uv0 + dirs * radii[k][:, None]
    edge = edge[good]
    if len(edge) < 6:
        return None
    c, r = _circle_fit(edge)
    for _ in range(2):
        res = np.hypot(*(edge - c).T) - r
        keep = np.abs(res) < max(1.0, 2.5 * 1.4826 * np.median(np.abs(res)))
        if keep.sum() < 6:
            break
        c, r = _circle_fit(edge[keep])
    return c, r


def _circle_fit(p: np.ndarray) -> tuple[np.ndarray, float]:
    """Algebraic (Kasa) circle fit, (n, 2) -> centre, radius."""
    m = p.mean(axis=0)
    q = p - m
    A = np.column_stack([2 * q, np.ones(len(q))])
    b = (q ** 2).sum(axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:2]
    return c + m, float(np.sqrt(max(sol[2] + c @ c, 1e-12)))


_LIMB_X = np.linspace(-8.0, 12.0, 2001)
_LIMB_Z = np.linspace(-6.0, 6.0, 481)
_LIMB_W = np.exp(-0.5 * _LIMB_Z ** 2)
_LIMB_G = (np.sqrt(np.maximum(_LIMB_X[:, None] + _LIMB_Z[None, :], 0.0)) @ _LIMB_W) / _LIMB_W.sum()


def _limb(x: np.ndarray) -> np.ndarray:
    """G(x) = E[sqrt(max(x + Z, 0))], Z ~ N(0, 1): a sqrt(u) limb profile blurred by a unit Gaussian."""
    return np.interp(x, _LIMB_X, _LIMB_G, right=np.nan) if False else np.where(
        x > _LIMB_X[-1], np.sqrt(np.maximum(x, 0.0)), np.interp(x, _LIMB_X, _LIMB_G))


def _sector_edges(img: np.ndarray, centre: np.ndarray, outline: np.ndarray, n_sectors: int, half_width: float,
                  blur: float | None, noise: float, limb: bool = False):
    """Per-sector sub-pixel edge offsets from the current outline.

    outline : (m, 2) closed polyline of the current silhouette model, px (around ``centre``)
    Returns edge points (n_sectors, 2), their sigma (n_sectors,), step heights, accepted mask, blur s.
    """
    rel = outline - centre
    ang_o = np.arctan2(rel[:, 1], rel[:, 0])
    rad_o = np.hypot(rel[:, 0], rel[:, 1])
    order = np.argsort(ang_o)
    ang_o, rad_o = ang_o[order], rad_o[order]
    r_max = rad_o.max() + half_width + 1
    H, W = img.shape
    x0, x1 = int(max(0, np.floor(centre[0] - r_max))), int(min(W - 1, np.ceil(centre[0] + r_max)))
    y0, y1 = int(max(0, np.floor(centre[1] - r_max))), int(min(H - 1, np.ceil(centre[1] + r_max)))
    ys, xs = np.mgrid[y0:y1 + 1, x0:x1 + 1]
    du, dv = xs.ravel() - centre[0], ys.ravel() - centre[1]
    ang = np.arctan2(dv, du)
    rho = np.hypot(du, dv)
    rho_b = np.interp(ang, ang_o, rad_o, period=2 * np.pi)
    d = rho - rho_b
    sel = np.abs(d) <= half_width
    vals = img[ys.ravel()[sel], xs.ravel()[sel]].astype(np.float64)
    d, ang = d[sel], ang[sel]
    sector = np.floor((ang + np.pi) / (2 * np.pi) * n_sectors).astype(int) % n_sectors
    counts = np.bincount(sector, minlength=n_sectors)
    M = int(counts.max()) if counts.size else 0
    if M < 4:
        return None
    # pad into (K, M) arrays
    order = np.argsort(sector, kind="stable")
    sector, d, vals = sector[order], d[order], vals[order]
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(len(sector)) - starts[sector]
    D = np.zeros((n_sectors, M))
    V = np.zeros((n_sectors, M))
    Wm = np.zeros((n_sectors, M))
    D[sector, slot], V[sector, slot], Wm[sector, slot] = d, vals, 1.0

    coarse_step, step = 0.25, 0.04
    grid_c = np.arange(-half_width + 0.5, half_width - 0.5 + 1e-9, coarse_step)

    def profile_sse(s, grid):
        # basis per (sector, grid, pixel) with u = delta - d (> 0 inside): 1, Phi(u / s) (the step),
        # sqrt(s) G(u / s) (a Lambertian limb: the surface brightness grows like sqrt(R - rho) inside the outline),
        # d (shading, vignetting); the linear coefficients are solved per sector and grid offset.
        # grid : (G,) offsets shared by the sectors or (K, G) per sector
        g = grid if grid.ndim == 2 else np.broadcast_to(grid, (n_sectors, len(grid)))
        U = (g[:, :, None] - D[:, None, :]) / s                               # (K, G, M)
        basis = [np.broadcast_to(Wm[:, None, :], U.shape), ndtr(U) * Wm[:, None, :],
                 np.broadcast_to((D * Wm)[:, None, :], U.shape)]
        if limb:
            basis.append(np.sqrt(s) * _limb(U) * Wm[:, None, :])
        nb = len(basis)
        A = np.empty(U.shape[:2] + (nb, nb))
        bb = np.empty(U.shape[:2] + (nb,))
        y = (V * Wm)[:, None, :]
        for i in range(nb):
            bb[..., i] = (basis[i] * y).sum(-1)
            for j in range(i, nb):
                A[..., i, j] = A[..., j, i] = (basis[i] * basis[j]).sum(-1)
        A = A + np.eye(nb) * 1e-9
        coef = np.linalg.solve(A, bb[..., None])[..., 0]                      # (K, G, nb)
        yy = (V * V * Wm).sum(-1)[:, None]
        sse = yy - (coef * bb).sum(-1)
        return np.maximum(sse, 0.0), coef

    if blur is None:
        cands = np.array([0.4, 0.6, 0.85, 1.2])
        tot = []
        for s in cands:
            sse, _ = profile_sse(s, grid_c)
            tot.append(np.sum(np.sort(sse.min(axis=1))[: max(3, int(0.7 * n_sectors))]))
        i = int(np.argmin(tot))
        blur = float(cands[i])
        if 0 < i < len(cands) - 1:  # parabola through the three best
            a_, b_, c_ = np.polyfit(cands[i - 1:i + 2], tot[i - 1:i + 2], 2)
            if a_ > 0:
                blur = float(np.clip(-b_ / (2 * a_), cands[i - 1], cands[i + 1]))
    # coarse search of the edge offset per sector, then a fine grid around the coarse minimum
    sse_c, _ = profile_sse(blur, grid_c)
    jc = np.argmin(sse_c, axis=1)
    fine = np.arange(-6, 7) * step
    grid = np.clip(grid_c[jc][:, None] + fine[None, :], grid_c[0], grid_c[-1])
    sse, coef = profile_sse(blur, grid)
    K = n_sectors
    j = np.argmin(sse, axis=1)
    jj = np.clip(j, 1, grid.shape[1] - 2)
    kk = np.arange(K)
    y0_, y1_, y2_ = sse[kk, jj - 1], sse[kk, jj], sse[kk, jj + 1]
    curv = (y0_ - 2 * y1_ + y2_) / step ** 2 / 2                                   # SSE ~ c2 (delta - d*)^2
    shift = np.where(curv > 0, (y0_ - y2_) / (4 * curv * step + 1e-300), 0.0)   # parabola vertex
    shift = np.clip(shift, -step, step)
    delta = grid[kk, jj] + shift
    n_px = counts.astype(float)
    dof = np.maximum(n_px - (5 if limb else 4), 1)
    sse_min = y1_ - curv * shift ** 2
    var = np.maximum(sse_min, 1e-30) / dof
    sigma = np.sqrt(var / np.maximum(curv, 1e-30))
    b = coef[kk, jj, 1]
    mid = (np.arange(K) + 0.5) / K * 2 * np.pi - np.pi
    rho_mid = np.interp(mid, ang_o, rad_o, period=2 * np.pi)
    # a blurred convex outline crosses its half level inside the true one by ~ s^2 / (2 R)
    R_mean = max(float(rad_o.mean()), 1.0)
    rho_e = rho_mid + delta + blur ** 2 / (2 * R_mean)
    pts = centre + np.column_stack([np.cos(mid), np.sin(mid)]) * rho_e[:, None]
    interior = (jc > 0) & (jc < len(grid_c) - 1)
    # a sector is an edge when a sharp step explains it to the noise level (smooth shading fails this: a step of
    # the blob's blur fitted to a ramp leaves residuals far above the pixel noise)
    fits_step = var < (1.5 * noise) ** 2 + (0.03 * b) ** 2
    ok = interior & (counts >= 5) & (curv > 0) & np.isfinite(sigma) & (np.abs(b) > 8 * noise) & fits_step
    return pts, sigma, b, ok, blur


# --- 3D silhouette models -----------------------------------------------------------------------------------------

def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _basis(a):
    """Two unit vectors orthogonal to the unit vector a (and to each other)."""
    h = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
    p = _unit(np.cross(a, h))
    return p, np.cross(a, p)


def _angular_scale(camera: CameraModel, e: np.ndarray, a: np.ndarray) -> np.ndarray:
    """(n,) px per radian of moving the rays e radially away from the direction a (through the lens)."""
    t = e * (e @ a)[:, None] - a
    t = _unit(t + 1e-15)
    eps = 1e-5
    uv0 = camera.project(e)
    uv1 = camera.project(_unit(e + eps * t))
    return np.hypot(*(uv1 - uv0).T) / eps


def fit_cone(camera: CameraModel, edges_uv: np.ndarray, sigma_px: np.ndarray):
    """Right circular cone (axis a, half-angle alpha) through the edge rays, robustly.

    Returns (a (3,), alpha, cov of the 2 axis tangent parameters and alpha (3, 3), residuals px, inlier mask,
    tangent basis (p, q)).
    """
    e = _unit(camera.unproject(edges_uv))
    a0 = _unit(e.mean(axis=0))
    p, q = _basis(a0)
    inl = np.ones(len(e), bool)
    x = np.array([0.0, 0.0, float(np.median(np.arccos(np.clip(e @ a0, -1, 1))))])
    for it in range(4):
        scale = _angular_scale(camera, e, _unit(a0 + x[0] * p + x[1] * q))
        s_ang = sigma_px / scale

        def fun(x, idx=np.flatnonzero(inl)):
            a = _unit(a0 + x[0] * p + x[1] * q)
            ang = np.arctan2(np.linalg.norm(np.cross(e[idx], a), axis=1), e[idx] @ a)
            return (ang - x[2]) / s_ang[idx]

        def jac(x, idx=np.flatnonzero(inl)):
            # analytic (forward differences cost 3 more evaluations per step): d ang = -(e . da) / sin(ang)
            m = a0 + x[0] * p + x[1] * q
            mn = np.linalg.norm(m)
            a = m / mn
            ei = e[idx]
            sin = np.maximum(np.linalg.norm(np.cross(ei, a), axis=1), 1e-12)
            J = np.empty((len(idx), 3))
            for k, b in ((0, p), (1, q)):
                J[:, k] = -(ei @ ((b - a * (a @ b)) / mn)) / sin / s_ang[idx]
            J[:, 2] = -1.0 / s_ang[idx]
            return J
        if it == 0:   # robust start: edges on a shaded or occluded part of the outline are outliers
            sol = least_squares(fun, x, jac=jac, loss="cauchy", f_scale=3.0, x_scale=[1e-3, 1e-3, 1e-3])
        else:
            sol = least_squares(fun, x, jac=jac, method="lm", x_scale=[1e-3, 1e-3, 1e-3])
        x = sol.x
        a = _unit(a0 + x[0] * p + x[1] * q)
        ang = np.arctan2(np.linalg.norm(np.cross(e, a), axis=1), e @ a)
        res_px = (ang - x[2]) * scale
        z = res_px / sigma_px
        mad = 1.4826 * np.median(np.abs(z[inl]))
        new = np.abs(z) <= 3.5 * max(mad, 1.0)
        if new.sum() < 6:
            break
        if it > 0 and np.array_equal(new, inl):
            break
        inl = new
    idx = np.flatnonzero(inl)
    sol = least_squares(lambda x: fun(x, idx), x, jac=lambda x: jac(x, idx), method="lm", x_scale=[1e-3, 1e-3, 1e-3])
    x = sol.x
    a = _unit(a0 + x[0] * p + x[1] * q)
    ang = np.arctan2(np.linalg.norm(np.cross(e, a), axis=1), e @ a)
    res_px = (ang - x[2]) * scale
    J = sol.jac
    n, k = J.shape
    chi2 = float(sol.fun @ sol.fun) / max(n - k, 1)
    cov = np.linalg.pinv(J.T @ J) * chi2
    return a, float(x[2]), cov, res_px, inl, (a0, p, q), x


def cone_outline(camera: CameraModel, a: np.ndarray, alpha: float, n: int = 180) -> np.ndarray:
    p, q = _basis(a)
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    d = a[None] * np.cos(alpha) + np.sin(alpha) * (np.cos(t)[:, None] * p + np.sin(t)[:, None] * q)
    return camera.project(d)


def _disk_conic(C, n, r):
    """Conic (3x3) in normalised coordinates (x, y, 1) of the circle (centre C, unit normal n, radius r)."""
    u, v = _basis(n)
    Hm = np.column_stack([u, v, C])
    Hi = np.linalg.inv(Hm)
    return Hi.T @ np.diag([1.0, 1.0, -r * r]) @ Hi


def _disk_params(x, frame):
    """x = (cx, cy, log depth, tilt_x, tilt_y) in the looking-at frame -> centre C, normal n (camera frame)."""
    R = frame
    C_l = np.exp(x[2]) * np.array([x[0], x[1], 1.0])
    n_l = _unit(np.array([x[3], x[4], -1.0]))
    return R @ C_l, R @ n_l


def fit_disk(camera: CameraModel, edges_uv: np.ndarray, sigma_px: np.ndarray, radius_m: float):
    """Pose of a circle of known radius through the edge rays: both solutions of the tilt ambiguity.

    Returns list of (cost, C (3,), n (3,), cov of C's projection (2, 2) px^2, residuals px) sorted by cost.
    """
    e = _unit(camera.unproject(edges_uv))
    z = _unit(e.mean(axis=0))
    p, q = _basis(z)
    frame = np.column_stack([p, q, z])          # looking-at frame: columns are its axes in the camera frame
    el = e @ frame
    xy = el[:, :2] / el[:, 2:3]
    # ellipse in the looking-at gnomonic plane for the initial guesses
    sc = 1.0 / max(np.ptp(xy), 1e-9)
    (ex, ey), (w, h), ang = cv2.fitEllipseDirect((xy * sc * 1000).astype(np.float32))
    ex, ey, w, h = ex / sc / 1000, ey / sc / 1000, w / sc / 1000, h / sc / 1000
    A, B = max(w, h) / 2, min(w, h) / 2
    major = np.radians(ang) + (0 if w >= h else np.pi / 2)
    m_dir = np.array([np.cos(major), np.sin(major)])
    tau = np.arccos(np.clip(B / A, 0, 1))
    depth0 = radius_m / A
    fpx = 0.5 * (camera.fx + camera.fy)
    scale = _angular_scale(camera, e, z)
    w_i = 1.0 / (sigma_px / scale * fpx)

    def fun(x):
        C, nrm = _disk_params(x, frame)
        Q = _disk_conic(C @ frame, nrm @ frame, radius_m)  # in the looking-at frame
        X = np.column_stack([xy, np.ones(len(xy))])
        g = X @ Q
        alg = np.einsum("ij,ij->i", g, X)
        grad = 2 * np.hypot(g[:, 0], g[:, 1])
        return alg / grad * fpx * w_i

    sols = []
    perp = np.array([-m_dir[1], m_dir[0]])
    for sign in (1.0, -1.0):
        t = sign * np.tan(tau) * perp
        x0 = np.array([ex, ey, np.log(depth0), t[0], t[1]])
        sol = least_squares(fun, x0, method="lm")
        C, nrm = _disk_params(sol.x, frame)
        J = sol.jac
        chi2 = float(sol.fun @ sol.fun) / max(len(sol.fun) - 5, 1)
        cov_x = np.linalg.pinv(J.T @ J) * chi2
        # Jacobian of the projected centre with respect to x
        uv0 = camera.project(C[None])[0]
        Juv = np.zeros((2, 5))
        for k in range(5):
            dx = np.zeros(5); dx[k] = 1e-6
            Ck, _ = _disk_params(sol.x + dx, frame)
            Juv[:, k] = (camera.project(Ck[None])[0] - uv0) / 1e-6
        cov_uv = Juv @ cov_x @ Juv.T
        sols.append((float(sol.cost), C, nrm, cov_uv, sol.fun / w_i, uv0))
    sols.sort(key=lambda s: s[0])
    return sols


def disk_outline(camera: CameraModel, C, n, r, m: int = 180) -> np.ndarray:
    u, v = _basis(n)
    t = np.linspace(0, 2 * np.pi, m, endpoint=False)
    pts = C[None] + r * (np.cos(t)[:, None] * u + np.sin(t)[:, None] * v)
    return camera.project(pts)


# --- the whole fit ------------------------------------------------------------------------------------------------

def blob_edges(image: np.ndarray, seed_uv, seed_radius_px: float, noise: float, n_rounds: int = 3,
               limb: bool = False, r_min_px: float = 1.5):
    """Sub-pixel silhouette edge points of a round blob from a seed, or None when no outline is found.

    Rounds of per-sector step fits (:func:`_sector_edges`) around an image-space ellipse that is refitted to the
    edges each round. Returns a dict: edges_uv (n, 2) px, sigma_px (n,), step (n,) signed step heights, n_sectors,
    blur_px, ellipse (cv2 RotatedRect layout) and radius_px of the image-space ellipse.
    """
    img = np.ascontiguousarray(image, dtype=np.float32)
    coarse = _coarse_circle(img, np.asarray(seed_uv, float), float(seed_radius_px))
    if coarse is None:
        return None
    c, r = coarse
    if not (np.isfinite(r) and max(1.0, 0.6 * r_min_px) < r < 4 * seed_radius_px + 5):
        return None
    t = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    outline = c + r * np.column_stack([np.cos(t), np.sin(t)])
    blur = None
    out = None
    for rnd in range(n_rounds):
        n_sectors = int(np.clip(round(2 * np.pi * r / 1.5), 12, 48))
        half_width = float(np.clip(0.6 * r, 1.6, 3.0 if rnd else 4.5))
        se = _sector_edges(img, c, outline, n_sectors, half_width, blur, noise, limb)
        if se is None:
            return None
        pts, sig, b, ok, blur = se
        # consistent polarity: the majority sign of the step heights
        sgn = np.sign(np.median(b[ok])) if ok.any() else 1.0
        if not limb:   # a lit sphere may be brighter than the background on one side and darker on the other
            ok &= np.sign(b) == sgn
        if ok.sum() < max(6, (0.3 if limb else 0.4) * n_sectors):
            return None
        E, S = pts[ok], np.maximum(sig[ok], 0.01)
        # image-space ellipse of the edges, robustly (occluders and shading leave outlying sectors)
        keep = np.ones(len(E), bool)
        for _ in range(2):
            (ex, ey), (w, h), ang = cv2.fitEllipseDirect(E[keep].astype(np.float32))
            if not (np.isfinite(w) and np.isfinite(h) and w > 0 and h > 0):
                return None
            res = _ellipse_residual(E, (ex, ey), (w, h), ang)
            z = np.abs(res) / S
            new = z <= max(3.5 * 1.4826 * np.median(z[keep]), 3.5)
            if new.sum() < 6 or np.array_equal(new, keep):
                break
            keep = new
        c = np.array([ex, ey])
        a_, b_ = w / 2, h / 2
        th = np.radians(ang)
        outline = c + np.column_stack([a_ * np.cos(t), b_ * np.sin(t)]) @ np.array(
            [[np.cos(th), np.sin(th)], [-np.sin(th), np.cos(th)]])
        r = float(0.5 * (a_ + b_))
        if not (np.isfinite(r) and r > 0.5):
            return None
        out = {"edges_uv": E, "sigma_px": S, "step": b[ok], "n_sectors": n_sectors, "blur_px": float(blur),
               "ellipse": ((float(ex), float(ey)), (float(w), float(h)), float(ang)), "radius_px": r,
               "ellipse_inliers": keep}
    return out


def _ellipse_residual(p, centre, size, angle_deg):
    """Approximate signed distances (n,) of points from an ellipse (cv2 RotatedRect layout), px."""
    th = np.radians(angle_deg)
    q = p - np.asarray(centre)
    x = q[:, 0] * np.cos(th) + q[:, 1] * np.sin(th)
    y = -q[:, 0] * np.sin(th) + q[:, 1] * np.cos(th)
    a, b = size[0] / 2, size[1] / 2
    f = np.sqrt((x / a) ** 2 + (y / b) ** 2)
    rho = np.hypot(x, y)
    return rho - rho / np.maximum(f, 1e-12)


def fit_models(camera: CameraModel, edges: dict, models: dict, limb: bool = False) -> dict:
    """Fit the 3D silhouette models to the edges of :func:`blob_edges`.

    models : {"sphere": diameter_m, "disk": diameter_m} (either or both)
    Returns {model: BlobFit}.
    """
    E, S, b = edges["edges_uv"], edges["sigma_px"], edges["step"]
    n_sectors = edges["n_sectors"]
    out = {}
    for model, size_m in models.items():
        if model == "sphere":
            a, alpha, cov3, res_px, inl, (a0, p, q), x = fit_cone(camera, E, S)
            uv = camera.project(a[None])[0]
            Juv = np.zeros((2, 2))
            for k in range(2):
                uv1 = camera.project(_unit(a0 + (x[0] + (k == 0) * 1e-7) * p + (x[1] + (k == 1) * 1e-7) * q)[None])[0]
                Juv[:, k] = (uv1 - uv) / 1e-7
            cov = Juv @ cov3[:2, :2] @ Juv.T
            rng_m = (size_m / 2) / np.sin(max(alpha, 1e-9))
            extra = {"axis": a, "alpha_rad": alpha}
            flags = []
        else:
            sols = fit_disk(camera, E, S, size_m / 2)
            cost0, C, nrm, cov, res_px, uv_a = sols[0]
            _, C2, nrm2, cov2, _, uv_b = sols[1]
            if abs(sols[1][0] - cost0) < 0.25 * max(cost0, 1e-9) + 2.0:
                # both tilts fit: report the midpoint; half the split enters the covariance
                uv = 0.5 * (uv_a + uv_b)
                half = 0.5 * (uv_a - uv_b)
                cov = 0.5 * (cov + cov2) + np.outer(half, half)
                amb = float(np.hypot(*half))
            else:
                uv, amb = uv_a, 0.0
            zr = np.abs(res_px / S)
            inl = zr <= max(3.5 * 1.4826 * np.median(zr), 3.5)
            rng_m = float(np.linalg.norm(C))
            extra = {"center_cam": C, "normal_cam": nrm, "tilt_split_px": 2 * amb, "cost": cost0,
                     "alternatives": [{"uv": uv_a, "cov": sols[0][3], "normal_cam": nrm},
                                      {"uv": uv_b, "cov": cov2, "normal_cam": nrm2}]}
            flags = ["tilt_ambiguous"] if 2 * amb > 0.02 else []
        Ein = E[inl]
        if len(Ein) < 6:
            continue
        (ex, ey), (w, h), ang = cv2.fitEllipseDirect(Ein.astype(np.float32))
        r = 0.25 * (w + h)
        coverage = float(inl.sum()) / n_sectors
        rms = float(np.sqrt(np.mean(res_px[inl] ** 2)))
        chi2 = float(np.sum((res_px[inl] / S[inl]) ** 2))
        extra["chi2"] = chi2
        extra["n_edges"] = int(inl.sum())
        rms_max = (0.25 + 0.04 * r) if limb else (0.1 + 0.03 * r)
        good = coverage >= (0.45 if limb else 0.6) and rms < rms_max and bool(np.all(np.isfinite(cov)))
        out[model] = BlobFit(uv=np.asarray(uv, float), cov=np.asarray(cov, float),
                             uv_ellipse=np.array([ex, ey], float),
                             ellipse=((float(ex), float(ey)), (float(w), float(h)), float(ang)), radius_px=float(r),
                             range_m=float(rng_m), edges_uv=Ein, edge_sigma_px=S[inl], coverage=coverage, rms_px=rms,
                             contrast=float(np.median(b)), blur_px=edges["blur_px"], model=model, ok=bool(good),
                             flags=tuple(flags), extra=extra)
    return out


def fit_blob(image: np.ndarray, camera: CameraModel, seed_uv, seed_radius_px: float, model: str,
             size_m: float, noise: float, n_rounds: int = 3, limb: bool = False,
             r_min_px: float = 1.5) -> BlobFit | None:
    """Edge-based fit of one silhouette model ("sphere" or "disk", diameter ``size_m``) from a seed; None when no
    outline is found. See :func:`blob_edges` and :func:`fit_models`."""
    edges = blob_edges(image, seed_uv, seed_radius_px, noise, n_rounds, limb, r_min_px)
    if edges is None:
        return None
    return fit_models(camera, edges, {model: size_m}, limb).get(model)


# --- pixel model of a lit sphere ----------------------------------------------------------------------------------
#
# A lit sphere in a visible image fades into the background on its shaded side, so per-sector edge tests reject
# most of its outline there, and relaxed tests let shading pull the edges. Instead the window of pixels around the
# sphere is fitted as an image: the silhouette cone (axis a, half-angle alpha, on the undistorted rays, so the axis
# is the direction of the TRUE 3D centre), a Lambertian interior ``k + max(0, w . n)`` with n the sphere normal
# seen by each pixel (k: ambient, w: light direction times strength, camera frame), a background plane, the pixel
# box (S x S sub-samples near the outline) and a Gaussian blur. Where the interior matches the background the
# outline carries no information and biases nothing; everywhere else it constrains the cone. Pixels the model does
# not hold (the sphere's stand, shadows and steps in the background, occluders) are rejected by a redescending
# loss and then by a 3.5 sigma cut grown by one pixel; the covariance is the plain least-squares one of the rest,
# with the residual variance. On the simulated sessions: 0.04-0.05 px median, |e| / sigma 95 % at ~3.

_SUB = 3                      # sub-samples per pixel side within the band around the outline
_BAND_PX = 1.3                # half width of that band, px
_N_GEOM = 4                   # nonlinear parameters: axis offsets (2, px), half-angle (px), blur (px)


@dataclass
class _SphereWindow:
    """Pixels around a sphere and their sample rays (fixed while the parameters change)."""

    values: np.ndarray        # (n_pix,) image values
    rays: np.ndarray          # (n_smp, 3) unit rays of the samples, camera frame
    offsets: np.ndarray       # (n_smp, 2) sample position - origin, in units of the seed radius
    pixel: np.ndarray         # (n_smp,) index of the sample's pixel
    weight: np.ndarray        # (n_smp,) 1 / samples of that pixel
    sigma_box: np.ndarray     # (n_smp,) std of the sample's own box, px
    uv_pix: np.ndarray        # (n_pix, 2) pixel coordinates


def _sphere_window(img, camera: CameraModel, centre_px, r_px: float, margin_px: float, subsample: bool,
                   origin_px, unit_px: float):
    """Pixels within ``r_px + margin_px`` of ``centre_px``; background offsets are taken from ``origin_px`` in
    units of ``unit_px`` (fixed over the stages of a fit, so the plane's parameters keep their meaning)."""
    H, W = img.shape
    R = r_px + margin_px
    x0, x1 = int(max(0, np.floor(centre_px[0] - R))), int(min(W - 1, np.ceil(centre_px[0] + R)))
    y0, y1 = int(max(0, np.floor(centre_px[1] - R))), int(min(H - 1, np.ceil(centre_px[1] + R)))
    ys, xs = np.mgrid[y0:y1 + 1, x0:x1 + 1]
    rho = np.hypot(xs - centre_px[0], ys - centre_px[1])
    sel = rho <= R
    u, v, rho = xs[sel].astype(float), ys[sel].astype(float), rho[sel]
    vals = img[ys[sel], xs[sel]].astype(np.float64)
    band = np.abs(rho - r_px) < _BAND_PX if subsample else np.zeros(len(u), bool)
    ib, isg = np.flatnonzero(band), np.flatnonzero(~band)
    g = (np.arange(_SUB) + 0.5) / _SUB - 0.5
    gu, gv = np.meshgrid(g, g)
    su = (u[ib, None] + gu.ravel()[None]).ravel()
    sv = (v[ib, None] + gv.ravel()[None]).ravel()
    smp_u = np.concatenate([u[isg], su])
    smp_v = np.concatenate([v[isg], sv])
    pix = np.concatenate([isg, np.repeat(ib, _SUB * _SUB)])
    wgt = np.concatenate([np.ones(len(isg)), np.full(len(su), 1.0 / _SUB ** 2)])
    sbox = np.concatenate([np.full(len(isg), 1 / np.sqrt(12)), np.full(len(su), 1 / _SUB / np.sqrt(12))])
    rays = _unit(camera.unproject(np.column_stack([smp_u, smp_v])))
    off = np.column_stack([smp_u - origin_px[0], smp_v - origin_px[1]]) / unit_px
    return _SphereWindow(vals, rays, off, pix, wgt, sbox, np.column_stack([u, v]))


class _SphereModel:
    """Predicted pixel values of a :class:`_SphereWindow` for parameters
    ``x = (s1, s2, alpha_px, blur_px, k, w0, w1, w2, c, gu, gv)``: the axis ``unit(a0 + (s1 p + s2 q) / f)``, the
    half-angle ``alpha_px / f`` (f: px per radian at the sphere), interior ``k + max(0, w . n)``, background
    ``c + gu * du + gv * dv`` (du, dv: the window's offsets)."""

    def __init__(self, win: _SphereWindow, a0, f_px_per_rad: float, fixed_blur: float | None = None):
        self.win, self.a0, self.f = win, a0, float(f_px_per_rad)
        self.p, self.q = _basis(a0)
        self.fixed_blur = fixed_blur
        self.n_pix = len(win.values)

    def axis(self, x):
        return _unit(self.a0 + (x[0] * self.p + x[1] * self.q) / self.f)

    def _geometry(self, x, deriv: bool = False):
        """Coverage (n_smp,) and sphere normal (n_smp, 3) of each sample; with ``deriv`` also their derivatives
        with respect to x[0:4], (n_smp, 4) and (n_smp, 4, 3) (analytic: forward differences cost 4 more
        evaluations per iteration)."""
        win = self.win
        m = self.a0 + (x[0] * self.p + x[1] * self.q) / self.f
        m_norm = float(np.linalg.norm(m))
        a = m / m_norm
        alpha = max(x[2] / self.f, 1e-6)
        e = win.rays
        c = np.minimum(e @ a, 1.0)
        s = np.sqrt(np.maximum(1.0 - c * c, 1e-30))      # float64: 1e-12 relative at the ~0.01 rad of a sphere
        ang = np.arccos(c)
        blur = self.fixed_blur if self.fixed_blur is not None else x[3]
        sig2 = win.sigma_box ** 2 + blur ** 2
        sig = np.sqrt(sig2)
        z = -(ang - alpha) * self.f / sig
        cover = ndtr(z)
        # sphere normal seen along each ray (R = 1, centre at D a, D = 1 / sin alpha); the rim normal outside
        D = 1.0 / np.sin(alpha)
        disc = 1.0 - (s * D) ** 2
        inside = disc > 0
        sq = np.sqrt(np.where(inside, disc, 0.0))
        t = D * c - sq
        norm = np.where(inside, 1.0, D * s)
        n = (t[:, None] * e - D * a[None]) / norm[:, None]
        if not deriv:
            return cover, n
        phi = np.exp(-0.5 * z * z) / np.sqrt(2 * np.pi)
        dcover = np.empty((len(e), 4))
        dn = np.empty((len(e), 4, 3))
        sqc = np.maximum(sq, 1e-4)       # only guards the division: the limb has a sqrt singularity at the rim
        for k, b in ((0, self.p), (1, self.q)):
            da = (b - a * (a @ b)) / (self.f * m_norm)
            dc = e @ da
            ds = -c * dc / s
            dcover[:, k] = phi * (self.f / sig) * (dc / s)        # d ang = -dc / s
            dt = D * dc - c * D * D * dc / sqc
            dn_in = dt[:, None] * e - D * da[None]
            dn_out = (dc[:, None] * e - da[None] - n * ds[:, None]) / s[:, None]   # outside: n = (c e - a) / s
            dn[:, k] = np.where(inside[:, None], dn_in, dn_out)
        # half-angle (per px of alpha_px): dD / dalpha = -D^2 cos(alpha)
        dD = -D * D * np.cos(alpha) / self.f
        dcover[:, 2] = phi / sig
        dsq = -(s * s) * D * dD / sqc
        dt = dD * c - dsq
        dn[:, 2] = np.where(inside[:, None], dt[:, None] * e - dD * a[None], 0.0)   # the rim normal: no alpha
        dcover[:, 3] = 0.0 if self.fixed_blur is not None else phi * (-z * blur / sig2)
        dn[:, 3] = 0.0
        return cover, n, dcover, dn

    def _parts(self, x, deriv: bool = False):
        g = self._geometry(x, deriv)
        cover, n = g[0], g[1]
        lit = n @ x[5:8]
        pos = lit > 0
        interior = x[4] + np.where(pos, lit, 0.0)
        bg = x[8] + self.win.offsets @ x[9:11]
        return (cover, n, pos, interior, bg) + tuple(g[2:])

    def _accumulate(self, v):
        return np.bincount(self.win.pixel, weights=self.win.weight * v, minlength=self.n_pix)

    def predict(self, x):
        cover, _, _, interior, bg = self._parts(x)
        return self._accumulate(cover * interior + (1 - cover) * bg)

    def jacobian(self, x, free):
        """(n_pix, len(free)) derivatives of :meth:`predict`, analytic."""
        cover, n, pos, interior, bg, dcover, dn = self._parts(x, deriv=True)
        w = np.where(pos[:, None], x[None, 5:8], 0.0)
        cols = []
        for k in free:
            if k < _N_GEOM:
                cols.append(self._accumulate(dcover[:, k] * (interior - bg) + cover * np.einsum("ij,ij->i", dn[:, k], w)))
            elif k == 4:
                cols.append(self._accumulate(cover))
            elif k < 8:
                cols.append(self._accumulate(cover * pos * n[:, k - 5]))
            elif k == 8:
                cols.append(self._accumulate(1 - cover))
            else:
                cols.append(self._accumulate((1 - cover) * self.win.offsets[:, k - 9]))
        return np.column_stack(cols)

    def linear_start(self, x):
        """Linear parameters for the geometry of ``x`` by least squares (interior without the max)."""
        cover, n, _, _, _ = self._parts(x)
        A = np.column_stack([cover, cover[:, None] * n, 1 - cover, (1 - cover)[:, None] * self.win.offsets])
        A = np.stack([self._accumulate(A[:, j]) for j in range(A.shape[1])], axis=1)
        N = A.T @ A
        sol = np.linalg.solve(N + 1e-9 * np.trace(N) * np.eye(len(N)), A.T @ self.win.values)
        y = np.array(x, float)
        y[4:] = sol
        return y


def _dilate_pixels(uv_pix: np.ndarray, flag: np.ndarray) -> np.ndarray:
    """``flag`` (n,) of pixels at integer coordinates ``uv_pix`` (n, 2), grown by their 8 neighbours."""
    if not flag.any():
        return flag
    ij = np.rint(uv_pix).astype(int)
    lo = ij.min(axis=0)
    ij = ij - lo + 1
    grid = np.zeros((ij[:, 1].max() + 2, ij[:, 0].max() + 2), np.uint8)
    grid[ij[flag, 1], ij[flag, 0]] = 1
    grid = cv2.dilate(grid, np.ones((3, 3), np.uint8))
    return grid[ij[:, 1], ij[:, 0]].astype(bool)


def _robust_lm(model: "_SphereModel", x, free, values, scale: float, max_iter: int, tol_px: float = 2e-4,
               loss: str = "soft_l1", mask: np.ndarray | None = None):
    """Levenberg-Marquardt on a robust cost by IRLS with the normal equations: ``loss`` "soft_l1" (weights
    ``1 / sqrt(1 + (r / scale)^2)``), "cauchy" (``1 / (1 + (r / scale)^2)``) or "linear"; ``mask`` (n_pix,) bool
    selects the pixels that count.

    Written out because scipy's TRF spends ~15 ms per iteration in an SVD of the (n_pix, 11) Jacobian here, where
    the 11 x 11 normal equations take microseconds; the costs are scipy's ``loss`` functions.
    """
    x = np.array(x, float)
    free = np.asarray(free)
    keep = np.ones(len(values)) if mask is None else mask.astype(float)

    def cost(r):
        z2 = (r / scale) ** 2 * keep
        if loss == "cauchy":
            return float(np.sum(np.log1p(z2)))
        if loss == "linear":
            return float(np.sum(z2))
        return float(np.sum(np.sqrt(1.0 + z2) - 1.0))

    def weights(r):
        z2 = (r / scale) ** 2
        if loss == "cauchy":
            return keep / (1.0 + z2)
        if loss == "linear":
            return keep
        return keep / np.sqrt(1.0 + z2)

    r = model.predict(x) - values
    c = cost(r)
    lam = 1e-3
    for _ in range(max_iter):
        J = model.jacobian(x, free)
        w = weights(r)
        A = J.T @ (J * w[:, None])
        g = J.T @ (w * r)
        d = np.maximum(np.diag(A), 1e-12)
        for _ in range(8):
            try:
                step = -np.linalg.solve(A + lam * np.diag(d), g)
            except np.linalg.LinAlgError:
                return x, False
            x1 = x.copy()
            x1[free] += step
            if not np.all(np.isfinite(x1)) or x1[2] <= 0.5:
                lam *= 10
                continue
            r1 = model.predict(x1) - values
            c1 = cost(r1)
            if c1 <= c:
                x, r, c = x1, r1, c1
                lam = max(lam / 4, 1e-7)
                break
            lam *= 10
        else:
            return x, True          # no step lowers the cost: converged (or stuck)
        geom = [i for i, k in enumerate(free) if k < 3]
        if np.max(np.abs(step[geom])) < tol_px:
            break
    return x, True


def fit_sphere_pixels(image: np.ndarray, camera: CameraModel, seed_uv, seed_radius_px: float, noise: float,
                      diameter_m: float) -> BlobFit | None:
    """Fit a lit sphere's image (see the section comment) from a seed within ~2 px / 25 % of its outline.

    Returns a :class:`BlobFit` (model "sphere"; ``uv`` the projected cone axis, ``cov`` from the pixel model's
    Jacobian and the residual variance; ``coverage`` the fraction of the outline where the interior one pixel
    inside differs from the background by more than 6 noise sigma; ``contrast`` the median of that difference) or
    None when the fit fails; ``edges_uv`` is the fitted outline (there are no measured edge points), ``rms_px``
    NaN. ``extra`` holds ``rms_dn`` (residual RMS of the inlier pixels, image unit), ``outliers`` (fraction of
    pixels rejected: stands, occluders, background structure) and ``params`` (the model's 11 parameters).
    ``ok`` needs 40 % of the outline informative, a residual RMS near the noise, 75 % inlier pixels and a blur
    below ~1 px (a larger one is a fit that slid into a background step).
    """
    img = np.asarray(image, dtype=np.float32)
    c0 = np.asarray(seed_uv, float)
    r0 = float(seed_radius_px)
    if not (np.all(np.isfinite(c0)) and np.isfinite(r0) and r0 > 1.5):
        return None
    a0 = _unit(camera.unproject(c0[None])[0])
    t4 = np.linspace(0, 2 * np.pi, 4, endpoint=False)
    rim = _unit(camera.unproject(c0 + r0 * np.column_stack([np.cos(t4), np.sin(t4)])))
    alpha0 = float(np.mean(np.arccos(np.clip(rim @ a0, -1, 1))))
    f = r0 / max(alpha0, 1e-9)           # px per radian at the sphere
    x = np.array([0.0, 0.0, r0, 0.3, 0, 0, 0, 0, 0, 0, 0])
    margin = max(4.0, 0.4 * r0)
    scale = 2.5 * noise
    # coarse (whole pixels, a wide fixed blur: a wide basin), then fine (sub-sampled band, blur free)
    model = None
    for stage, (sub, blur, free, n_it, tol) in enumerate(((False, 1.2, [0, 1, 2, 4, 5, 6, 7, 8, 9, 10], 10, 0.03),
                                                          (True, None, list(range(11)), 15, 3e-3))):
        if model is not None:    # recentre the window (and the axis parametrisation) on the estimate
            a0 = model.axis(x)
            c_px, r_px = camera.project(a0[None])[0], x[2]
            x[0] = x[1] = 0.0
        else:
            c_px, r_px = c0, r0
        win = _sphere_window(img, camera, c_px, r_px, margin, sub, c0, r0)
        if len(win.values) < 30:
            return None
        model = _SphereModel(win, a0, f, fixed_blur=blur)
        if stage == 0:
            x = model.linear_start(x)
        x, ok = _robust_lm(model, x, free, win.values, scale, n_it, tol)
        if not (ok and np.all(np.isfinite(x)) and 0.4 * r0 < x[2] < 2.0 * r0 + 3):
            return None
    # a redescending loss, then outliers (stands, shadows, background steps: with their mixed neighbour pixels)
    # out and a plain least-squares fit of the rest, whose Jacobian gives the covariance
    x, _ = _robust_lm(model, x, np.arange(11), win.values, scale, 8, 2e-3, loss="cauchy")
    res = model.predict(x) - win.values
    mad = 1.4826 * np.median(np.abs(res))
    inl = ~_dilate_pixels(win.uv_pix, np.abs(res) > 3.5 * max(mad, noise))
    if inl.sum() < 30:
        return None
    x, _ = _robust_lm(model, x, np.arange(11), win.values, noise, 6, 1e-3, loss="linear", mask=inl)
    res = model.predict(x) - win.values
    free = np.arange(11)
    J = model.jacobian(x, free)[inl]
    r_in = res[inl]
    dof = max(int(inl.sum()) - len(free), 1)
    s2 = float(r_in @ r_in) / dof
    try:
        cov_x = np.linalg.inv(J.T @ J) * s2
    except np.linalg.LinAlgError:
        return None
    a = model.axis(x)
    uv = camera.project(a[None])[0]
    Juv = np.zeros((2, 2))
    for k in range(2):
        x1 = np.array(x, float)
        x1[k] += 1e-3
        Juv[:, k] = (camera.project(model.axis(x1)[None])[0] - uv) / 1e-3
    cov = Juv @ cov_x[:2, :2] @ Juv.T
    alpha = x[2] / f
    outline = cone_outline(camera, a, alpha, 90)
    (ex, ey), (w, h), ang = cv2.fitEllipseDirect(outline.astype(np.float32))
    # contrast along the outline: the interior one pixel inside against the background just outside
    D = 1.0 / np.sin(alpha)
    p, q = _basis(a)
    tt = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    ring = np.cos(tt)[:, None] * p + np.sin(tt)[:, None] * q
    e_in = _unit(a[None] * np.cos(alpha - 1.0 / f) + np.sin(alpha - 1.0 / f) * ring)
    e_rim = a[None] * np.cos(alpha) + np.sin(alpha) * ring
    c_in = e_in @ a
    t_in = D * c_in - np.sqrt(np.maximum(1.0 - (np.sqrt(1 - c_in ** 2) / np.sin(alpha)) ** 2, 0.0))
    n_in = _unit(t_in[:, None] * e_in - D * a[None])
    i_in = x[4] + np.maximum(n_in @ x[5:8], 0.0)
    bg_rim = x[8] + (camera.project(e_rim) - c0) @ x[9:11] / r0
    step = i_in - bg_rim
    informative = float(np.mean(np.abs(step) > 6 * noise))
    rms = float(np.sqrt(np.mean(r_in ** 2)))
    # a blur of more than a pixel or two is a fit that went astray (into a background step), not the lens
    ok = bool(informative >= 0.4 and rms < 1.5 * noise + 0.03 * np.median(np.abs(step)) and
              np.all(np.isfinite(cov)) and inl.mean() > 0.75 and abs(x[3]) < max(1.2, 0.08 * x[2]))
    return BlobFit(uv=uv, cov=cov, uv_ellipse=np.array([ex, ey], float),
                   ellipse=((float(ex), float(ey)), (float(w), float(h)), float(ang)), radius_px=float(0.25 * (w + h)),
                   range_m=float((diameter_m / 2) / np.sin(alpha)), edges_uv=outline,
                   edge_sigma_px=np.full(len(outline), np.nan), coverage=informative, rms_px=float("nan"),
                   contrast=float(np.median(step)), blur_px=float(abs(x[3])), model="sphere", ok=ok,
                   extra={"axis": a, "alpha_rad": float(alpha), "rms_dn": rms, "outliers": float(1 - inl.mean()),
                          "n_pixels": int(len(inl)), "params": x, "chi2": float(r_in @ r_in) / max(noise ** 2, 1e-12),
                          "n_edges": int(inl.sum())})
