"""The pixel model of a lit sphere: visible spheres fitted as an image, not by their edges.

A lit sphere in a visible image fades into the background on its shaded side, so per-sector edge tests
(:mod:`lasercal.image.blobs.silhouette`) reject most of its outline there, and relaxed tests let shading pull the
edges. Instead the window of pixels around the sphere is fitted as an image: the silhouette cone (axis a,
half-angle alpha, on the undistorted rays, so the axis is the direction of the TRUE 3D centre), a Lambertian
interior ``k + max(0, w . n)`` with n the sphere normal seen by each pixel (k: ambient, w: light direction times
strength, camera frame), a background plane, the pixel box (S x S sub-samples near the outline) and a Gaussian
blur. Where the interior matches the background the outline carries no information and biases nothing;
everywhere else it constrains the cone. Pixels the model does not hold (the sphere's stand, shadows and steps in
the background, occluders) are rejected by a redescending loss and then by a 3.5 sigma cut grown by one pixel;
the covariance is the plain least-squares one of the rest, with the residual variance. On the simulated
sessions: 0.04-0.05 px median, |e| / sigma 95 % at ~3.

Entry point :func:`fit_sphere_pixels` (from a seed within ~2 px / 25 % of the outline); pixels, OpenCV convention.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.special import ndtr

from ...geometry.camera import CameraModel
from .silhouette import BlobFit, cone_outline, orthonormal_basis, unit

_SUB = 3                      # sub-samples per pixel side within the band around the outline
_BAND_PX = 1.3                # half width of that band, px
_N_GEOM = 4                   # nonlinear parameters: axis offsets (2, px), half-angle (px), blur (px)

LOSS_SCALE_NOISE = 2.5
"""Scale of the soft-l1 and Cauchy losses, in noise sigmas: pixels within ~2.5 sigma count fully."""
OUTLIER_SIGMA = 3.5
"""Pixels beyond 3.5 MAD-sigmas (at least the noise) after the robust fit are outliers, with their 8 neighbours."""
INFORMATIVE_NOISE = 6.0
"""The outline is informative where the interior one pixel inside differs from the background just outside by
more than 6 noise sigma (there it constrains the cone to well under a pixel)."""
MIN_INFORMATIVE = 0.4
"""``ok`` needs 40 % of the outline informative (a sphere whose shaded side fades still has its lit half)."""
MAX_RMS_NOISE = 1.5
MAX_RMS_OF_STEP = 0.03
"""``ok`` needs the inlier residual RMS below 1.5 noise + 3 % of the median outline step (shading the model
does not hold exactly scales with the contrast)."""
MIN_INLIER_FRACTION = 0.75
"""``ok`` needs 75 % of the window's pixels inliers; fewer means the window is mostly something else."""
MAX_BLUR = (1.2, 0.08)
"""``ok`` needs a fitted blur below max(1.2 px, 8 % of the radius): more is a fit that slid into a background step,
not the lens."""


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
    rays = unit(camera.unproject(np.column_stack([smp_u, smp_v])))
    off = np.column_stack([smp_u - origin_px[0], smp_v - origin_px[1]]) / unit_px
    return _SphereWindow(vals, rays, off, pix, wgt, sbox, np.column_stack([u, v]))


class _SphereModel:
    """Predicted pixel values of a :class:`_SphereWindow` for parameters
    ``x = (s1, s2, alpha_px, blur_px, k, w0, w1, w2, c, gu, gv)``: the axis ``unit(a0 + (s1 p + s2 q) / f)``, the
    half-angle ``alpha_px / f`` (f: px per radian at the sphere), interior ``k + max(0, w . n)``, background
    ``c + gu * du + gv * dv`` (du, dv: the window's offsets)."""

    def __init__(self, win: _SphereWindow, a0, f_px_per_rad: float, fixed_blur: float | None = None):
        self.win, self.a0, self.f = win, a0, float(f_px_per_rad)
        self.p, self.q = orthonormal_basis(a0)
        self.fixed_blur = fixed_blur
        self.n_pix = len(win.values)

    def axis(self, x):
        return unit(self.a0 + (x[0] * self.p + x[1] * self.q) / self.f)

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
                d_shading = np.einsum("ij,ij->i", dn[:, k], w)
                cols.append(self._accumulate(dcover[:, k] * (interior - bg) + cover * d_shading))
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
    a0 = unit(camera.unproject(c0[None])[0])
    t4 = np.linspace(0, 2 * np.pi, 4, endpoint=False)
    rim = unit(camera.unproject(c0 + r0 * np.column_stack([np.cos(t4), np.sin(t4)])))
    alpha0 = float(np.mean(np.arccos(np.clip(rim @ a0, -1, 1))))
    f = r0 / max(alpha0, 1e-9)           # px per radian at the sphere
    x = np.array([0.0, 0.0, r0, 0.3, 0, 0, 0, 0, 0, 0, 0])
    margin = max(4.0, 0.4 * r0)
    scale = LOSS_SCALE_NOISE * noise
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
    inl = ~_dilate_pixels(win.uv_pix, np.abs(res) > OUTLIER_SIGMA * max(mad, noise))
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
    p, q = orthonormal_basis(a)
    tt = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    ring = np.cos(tt)[:, None] * p + np.sin(tt)[:, None] * q
    e_in = unit(a[None] * np.cos(alpha - 1.0 / f) + np.sin(alpha - 1.0 / f) * ring)
    e_rim = a[None] * np.cos(alpha) + np.sin(alpha) * ring
    c_in = e_in @ a
    t_in = D * c_in - np.sqrt(np.maximum(1.0 - (np.sqrt(1 - c_in ** 2) / np.sin(alpha)) ** 2, 0.0))
    n_in = unit(t_in[:, None] * e_in - D * a[None])
    i_in = x[4] + np.maximum(n_in @ x[5:8], 0.0)
    bg_rim = x[8] + (camera.project(e_rim) - c0) @ x[9:11] / r0
    step = i_in - bg_rim
    informative = float(np.mean(np.abs(step) > INFORMATIVE_NOISE * noise))
    rms = float(np.sqrt(np.mean(r_in ** 2)))
    blur_px, blur_of_radius = MAX_BLUR
    ok = bool(informative >= MIN_INFORMATIVE and
              rms < MAX_RMS_NOISE * noise + MAX_RMS_OF_STEP * np.median(np.abs(step)) and
              np.all(np.isfinite(cov)) and inl.mean() > MIN_INLIER_FRACTION and
              abs(x[3]) < max(blur_px, blur_of_radius * x[2]))
    return BlobFit(uv=uv, cov=cov, uv_ellipse=np.array([ex, ey], float),
                   ellipse=((float(ex), float(ey)), (float(w), float(h)), float(ang)), radius_px=float(0.25 * (w + h)),
                   range_m=float((diameter_m / 2) / np.sin(alpha)), edges_uv=outline,
                   edge_sigma_px=np.full(len(outline), np.nan), coverage=informative, rms_px=float("nan"),
                   contrast=float(np.median(step)), blur_px=float(abs(x[3])), model="sphere", ok=ok,
                   extra={"axis": a, "alpha_rad": float(alpha), "rms_dn": rms, "outliers": float(1 - inl.mean()),
                          "n_pixels": int(len(inl)), "params": x, "chi2": float(r_in @ r_in) / max(noise ** 2, 1e-12),
                          "n_edges": int(inl.sum())})

