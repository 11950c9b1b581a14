"""Sub-pixel silhouette edges of round targets and the 3D models fitted to them (sphere: tangent cone; disk: circle).

From a seed (:mod:`lasercal.image.blobs.candidates`), :func:`blob_edges` finds one sub-pixel edge point per sector of
the outline: a few rounds of per-sector fits of a blurred step ``a + b * Phi(-(d - delta) / s) + c * d`` to the
pixels near the current outline (``d`` is the radial distance of a pixel from the outline, ``s`` the edge blur,
shared by the blob; visible blobs add a Lambertian limb term), around an image-space ellipse refitted each round.
:func:`fit_models` then fits the 3D silhouette models to the undistorted edge directions (``camera.unproject``):

- sphere (:func:`fit_cone`): the silhouette is the tangent cone, a circle on the unit sphere of directions; the cone
  axis is the direction of the true 3D centre (exact for any position in the image and any lens distortion), and
  the half-angle gives the range ``R / sin(alpha)`` from the known diameter;
- disk (:func:`fit_disk`): a circle of known radius in a plane; its pose (centre, normal) is fitted to the edge
  rays by the Sampson distance to the imaged conic. A conic has two poses (tilt +-tau about its major axis) that
  differ in where the disk centre projects; without a prior on the normal the midpoint is reported and the half
  difference enters the covariance (flag ``tilt_ambiguous``).

The image-space ellipse of the edge points (its centre is what a plain ellipse detector would report) is kept for
diagnostics: the difference to the cone axis is the perspective and distortion offset, largest in the image
corners. Sub-pixel edges instead of thresholded centroids: a lit sphere is brighter on one side, which moves an
intensity or threshold centroid by up to half a pixel; the per-sector step fits have their own level and contrast,
so shading only matters through the sectors it makes ambiguous (those are rejected by their contrast).

Pixels, OpenCV convention; ``noise`` is the per-pixel noise standard deviation in the image's unit; camera-frame
directions are unit 3-vectors.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.special import ndtr

from ...geometry.camera import CameraModel
from .candidates import bilinear, circle_fit

BLUR_CANDIDATES_PX = (0.4, 0.6, 0.85, 1.2)
"""Edge blur s (Gaussian sigma, px) tried for a blob before a parabola refines the best: from a sharp lens on the
pixel box (0.4) to a soft thermal PSF (1.2)."""
EDGE_STEP_NOISE = 8.0
"""A sector is an edge when its step height exceeds 8 noise sigma: weaker steps give sigmas comparable to the
shading offsets the per-sector fit is meant to avoid."""
EDGE_FIT_NOISE = 1.5
EDGE_FIT_OF_STEP = 0.03
"""The step model must explain a sector to the noise: residual variance below (1.5 noise)^2 + (3 % of the step)^2
(smooth shading fitted by a step of the blob's blur leaves residuals far above the pixel noise)."""
EDGE_MIN_PIXELS = 5
"""Pixels a sector needs for its 4-5 parameter step fit to leave degrees of freedom."""
SECTOR_ARC_PX = 1.5
SECTORS_MIN, SECTORS_MAX = 12, 48
"""One sector per 1.5 px of outline, 12 to 48: about independent pixels per sector, enough sectors to reject the
shaded and occluded ones."""
EDGE_BAND_PX = (1.6, 4.5, 3.0)
"""Half width of the band of pixels around the outline used by the step fits, px: at least 1.6, at most 4.5 in the
first round (the seed's circle may be off) and 3.0 later; 0.6 of the radius in between."""
MIN_EDGE_FRACTION = 0.4
MIN_EDGE_FRACTION_LIMB = 0.3
"""Sectors that must give an edge for an outline: 40 % (30 % for a visible blob, whose shaded side fades)."""
OUTLIER_SIGMA = 3.5
"""Robust rejection of edge points, in MAD-sigmas of the normalised residuals (at least 3.5 sigma)."""
CONE_CAUCHY_SCALE = 3.0
"""Cauchy loss scale of the first cone fit, in edge sigmas: shaded or occluded edges stop pulling."""
MIN_COVERAGE = 0.6
MIN_COVERAGE_LIMB = 0.45
"""A fit is ``ok`` when its inlier edges cover 60 % of the sectors (45 % for a visible blob)."""
MAX_RMS = (0.1, 0.03)
MAX_RMS_LIMB = (0.25, 0.04)
"""A fit is ``ok`` when the RMS distance of its inlier edges from the silhouette is below 0.1 px + 3 % of the radius
(0.25 px + 4 % for a visible blob, whose limb shading leaves larger residuals)."""
DISK_TILT_TIE = (0.25, 2.0)
"""The two disk tilts both fit when their costs (half the chi2) differ by less than 25 % of the better one plus 2."""
TILT_AMBIGUOUS_PX = 0.02
"""Flag ``tilt_ambiguous`` when the two tilts put the centre more than 0.02 px apart (far below the noise
otherwise)."""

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



# --- sub-pixel edges ----------------------------------------------------------------------------------------------

def _coarse_circle(img: np.ndarray, uv0: np.ndarray, r0: float) -> tuple[np.ndarray, float] | None:
    """Circle through the strongest radial gradients on 48 rays from ``uv0`` (robust to partial segmentation)."""
    n_rays = 48
    t = np.linspace(0, 2 * np.pi, n_rays, endpoint=False)
    dirs = np.column_stack([np.cos(t), np.sin(t)])
    radii = np.arange(0.5, 2.2 * r0 + 3, 0.25)
    pts = uv0 + dirs[:, None, :] * radii[None, :, None]
    prof = bilinear(img, pts.reshape(-1, 2)).reshape(n_rays, len(radii))
    g = np.abs(np.gradient(prof, axis=1))
    k = np.argmax(g, axis=1)
    strength = g[np.arange(n_rays), k]
    good = strength > 0.25 * np.median(strength)
    edge = uv0 + dirs * radii[k][:, None]
    edge = edge[good]
    if len(edge) < 6:
        return None
    c, r = circle_fit(edge)
    for _ in range(2):
        res = np.hypot(*(edge - c).T) - r
        keep = np.abs(res) < max(1.0, 2.5 * 1.4826 * np.median(np.abs(res)))
        if keep.sum() < 6:
            break
        c, r = circle_fit(edge[keep])
    return c, r


_LIMB_X = np.linspace(-8.0, 12.0, 2001)
_LIMB_Z = np.linspace(-6.0, 6.0, 481)
_LIMB_W = np.exp(-0.5 * _LIMB_Z ** 2)
_LIMB_G = (np.sqrt(np.maximum(_LIMB_X[:, None] + _LIMB_Z[None, :], 0.0)) @ _LIMB_W) / _LIMB_W.sum()


def _limb(x: np.ndarray) -> np.ndarray:
    """G(x) = E[sqrt(max(x + Z, 0))], Z ~ N(0, 1): a sqrt(u) limb profile blurred by a unit Gaussian (tabulated;
    beyond the table sqrt(x), which G approaches there)."""
    return np.where(x > _LIMB_X[-1], np.sqrt(np.maximum(x, 0.0)), np.interp(x, _LIMB_X, _LIMB_G))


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
        cands = np.array(BLUR_CANDIDATES_PX)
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
    fits_step = var < (EDGE_FIT_NOISE * noise) ** 2 + (EDGE_FIT_OF_STEP * b) ** 2
    ok = interior & (counts >= EDGE_MIN_PIXELS) & (curv > 0) & np.isfinite(sigma) & \
        (np.abs(b) > EDGE_STEP_NOISE * noise) & fits_step
    return pts, sigma, b, ok, blur


# --- 3D silhouette models -----------------------------------------------------------------------------------------

def unit(v):
    """``v`` (..., 3) scaled to unit length along its last axis."""
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def orthonormal_basis(a):
    """Two unit vectors orthogonal to the unit vector a (and to each other)."""
    h = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
    p = unit(np.cross(a, h))
    return p, np.cross(a, p)


def _angular_scale(camera: CameraModel, e: np.ndarray, a: np.ndarray) -> np.ndarray:
    """(n,) px per radian of moving the rays e radially away from the direction a (through the lens)."""
    t = e * (e @ a)[:, None] - a
    t = unit(t + 1e-15)
    eps = 1e-5
    uv0 = camera.project(e)
    uv1 = camera.project(unit(e + eps * t))
    return np.hypot(*(uv1 - uv0).T) / eps


def fit_cone(camera: CameraModel, edges_uv: np.ndarray, sigma_px: np.ndarray):
    """Right circular cone (axis a, half-angle alpha) through the edge rays, robustly.

    Returns (a (3,), alpha, cov of the 2 axis tangent parameters and alpha (3, 3), residuals px, inlier mask,
    tangent basis (p, q)).
    """
    e = unit(camera.unproject(edges_uv))
    a0 = unit(e.mean(axis=0))
    p, q = orthonormal_basis(a0)
    inl = np.ones(len(e), bool)
    x = np.array([0.0, 0.0, float(np.median(np.arccos(np.clip(e @ a0, -1, 1))))])
    for it in range(4):
        scale = _angular_scale(camera, e, unit(a0 + x[0] * p + x[1] * q))
        s_ang = sigma_px / scale
        inliers_now = np.flatnonzero(inl)   # bound as defaults: fun and jac of this round keep these inliers

        def fun(x, idx=inliers_now):
            a = unit(a0 + x[0] * p + x[1] * q)
            ang = np.arctan2(np.linalg.norm(np.cross(e[idx], a), axis=1), e[idx] @ a)
            return (ang - x[2]) / s_ang[idx]

        def jac(x, idx=inliers_now):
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
            sol = least_squares(fun, x, jac=jac, loss="cauchy", f_scale=CONE_CAUCHY_SCALE, x_scale=[1e-3, 1e-3, 1e-3])
        else:
            sol = least_squares(fun, x, jac=jac, method="lm", x_scale=[1e-3, 1e-3, 1e-3])
        x = sol.x
        a = unit(a0 + x[0] * p + x[1] * q)
        ang = np.arctan2(np.linalg.norm(np.cross(e, a), axis=1), e @ a)
        res_px = (ang - x[2]) * scale
        z = res_px / sigma_px
        mad = 1.4826 * np.median(np.abs(z[inl]))
        new = np.abs(z) <= OUTLIER_SIGMA * max(mad, 1.0)
        if new.sum() < 6:
            break
        if it > 0 and np.array_equal(new, inl):
            break
        inl = new
    idx = np.flatnonzero(inl)
    sol = least_squares(lambda x: fun(x, idx), x, jac=lambda x: jac(x, idx), method="lm", x_scale=[1e-3, 1e-3, 1e-3])
    x = sol.x
    a = unit(a0 + x[0] * p + x[1] * q)
    ang = np.arctan2(np.linalg.norm(np.cross(e, a), axis=1), e @ a)
    res_px = (ang - x[2]) * scale
    J = sol.jac
    n, k = J.shape
    chi2 = float(sol.fun @ sol.fun) / max(n - k, 1)
    cov = np.linalg.pinv(J.T @ J) * chi2
    return a, float(x[2]), cov, res_px, inl, (a0, p, q), x


def cone_outline(camera: CameraModel, a: np.ndarray, alpha: float, n: int = 180) -> np.ndarray:
    p, q = orthonormal_basis(a)
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    d = a[None] * np.cos(alpha) + np.sin(alpha) * (np.cos(t)[:, None] * p + np.sin(t)[:, None] * q)
    return camera.project(d)


def _disk_conic(C, n, r):
    """Conic (3x3) in normalised coordinates (x, y, 1) of the circle (centre C, unit normal n, radius r)."""
    u, v = orthonormal_basis(n)
    Hm = np.column_stack([u, v, C])
    Hi = np.linalg.inv(Hm)
    return Hi.T @ np.diag([1.0, 1.0, -r * r]) @ Hi


def _disk_params(x, frame):
    """x = (cx, cy, log depth, tilt_x, tilt_y) in the looking-at frame -> centre C, normal n (camera frame)."""
    R = frame
    C_l = np.exp(x[2]) * np.array([x[0], x[1], 1.0])
    n_l = unit(np.array([x[3], x[4], -1.0]))
    return R @ C_l, R @ n_l


def fit_disk(camera: CameraModel, edges_uv: np.ndarray, sigma_px: np.ndarray, radius_m: float):
    """Pose of a circle of known radius through the edge rays: both solutions of the tilt ambiguity.

    Returns list of (cost, C (3,), n (3,), cov of C's projection (2, 2) px^2, residuals px) sorted by cost.
    """
    e = unit(camera.unproject(edges_uv))
    z = unit(e.mean(axis=0))
    p, q = orthonormal_basis(z)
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
            dx = np.zeros(5)
            dx[k] = 1e-6
            Ck, _ = _disk_params(sol.x + dx, frame)
            Juv[:, k] = (camera.project(Ck[None])[0] - uv0) / 1e-6
        cov_uv = Juv @ cov_x @ Juv.T
        sols.append((float(sol.cost), C, nrm, cov_uv, sol.fun / w_i, uv0))
    sols.sort(key=lambda s: s[0])
    return sols


def disk_outline(camera: CameraModel, C, n, r, m: int = 180) -> np.ndarray:
    u, v = orthonormal_basis(n)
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
        n_sectors = int(np.clip(round(2 * np.pi * r / SECTOR_ARC_PX), SECTORS_MIN, SECTORS_MAX))
        band_min, band_first, band_later = EDGE_BAND_PX
        half_width = float(np.clip(0.6 * r, band_min, band_later if rnd else band_first))
        se = _sector_edges(img, c, outline, n_sectors, half_width, blur, noise, limb)
        if se is None:
            return None
        pts, sig, b, ok, blur = se
        # consistent polarity: the majority sign of the step heights
        sgn = np.sign(np.median(b[ok])) if ok.any() else 1.0
        if not limb:   # a lit sphere may be brighter than the background on one side and darker on the other
            ok &= np.sign(b) == sgn
        if ok.sum() < max(6, (MIN_EDGE_FRACTION_LIMB if limb else MIN_EDGE_FRACTION) * n_sectors):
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
            new = z <= max(OUTLIER_SIGMA * 1.4826 * np.median(z[keep]), OUTLIER_SIGMA)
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
                uv1 = camera.project(unit(a0 + (x[0] + (k == 0) * 1e-7) * p + (x[1] + (k == 1) * 1e-7) * q)[None])[0]
                Juv[:, k] = (uv1 - uv) / 1e-7
            cov = Juv @ cov3[:2, :2] @ Juv.T
            rng_m = (size_m / 2) / np.sin(max(alpha, 1e-9))
            extra = {"axis": a, "alpha_rad": alpha}
            flags = []
        else:
            sols = fit_disk(camera, E, S, size_m / 2)
            cost0, C, nrm, cov, res_px, uv_a = sols[0]
            _, C2, nrm2, cov2, _, uv_b = sols[1]
            tie_rel, tie_abs = DISK_TILT_TIE
            if abs(sols[1][0] - cost0) < tie_rel * max(cost0, 1e-9) + tie_abs:
                # both tilts fit: report the midpoint; half the split enters the covariance
                uv = 0.5 * (uv_a + uv_b)
                half = 0.5 * (uv_a - uv_b)
                cov = 0.5 * (cov + cov2) + np.outer(half, half)
                amb = float(np.hypot(*half))
            else:
                uv, amb = uv_a, 0.0
            zr = np.abs(res_px / S)
            inl = zr <= max(OUTLIER_SIGMA * 1.4826 * np.median(zr), OUTLIER_SIGMA)
            rng_m = float(np.linalg.norm(C))
            extra = {"center_cam": C, "normal_cam": nrm, "tilt_split_px": 2 * amb, "cost": cost0,
                     "alternatives": [{"uv": uv_a, "cov": sols[0][3], "normal_cam": nrm},
                                      {"uv": uv_b, "cov": cov2, "normal_cam": nrm2}]}
            flags = ["tilt_ambiguous"] if 2 * amb > TILT_AMBIGUOUS_PX else []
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
        rms_px, rms_of_radius = MAX_RMS_LIMB if limb else MAX_RMS
        rms_max = rms_px + rms_of_radius * r
        good = coverage >= (MIN_COVERAGE_LIMB if limb else MIN_COVERAGE) and rms < rms_max and \
            bool(np.all(np.isfinite(cov)))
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


