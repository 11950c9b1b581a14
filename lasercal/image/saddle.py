"""Centres of two-by-two quadrant (checkerboard) targets: the saddle point where the four quadrants meet.

1. :func:`saddle_candidates` -- a quadrant kernel ``sign(x) sign(y)`` (and its 45 degree twin) in a Gaussian
   window responds to a saddle and not to straight edges, lines or line crossings (their integrals against the
   kernel vanish); an L-corner of a box gives a quarter of the response and fails the quadrant test below.
2. :func:`fit_saddle` -- least-squares fit of a blurred saddle to the pixels of a disc around the candidate:
   ``I = a + b * erf(d1 / (sqrt(2) s)) * erf(d2 / (sqrt(2) s)) + gx * x + gy * y``, with ``d1, d2`` the signed
   distances to two lines through the centre ``p`` (angles ``theta1, theta2``, any angle between them, so a
   tilted board fits) and ``s`` the edge blur. The model is point-symmetric about ``p``, so perspective and
   blur do not bias the centre. The covariance of ``p`` is ``(J^T J)^-1 * SSE / (n - 9)`` from the fit.
3. The quadrant test: the four sectors between the fitted lines alternate (opposite sectors alike, neighbours
   differ by the fitted contrast), and the alternation extends over the target's half size, which is measured
   along the sector diagonals (``half_size_px``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.special import erf


@dataclass(frozen=True)
class SaddleFit:
    """uv (2,) px; cov (2, 2) px^2; angles_rad (2,) of the two edge lines; blur_px; contrast (image unit);
    half_size_px: distance from the centre to the end of the pattern along the quadrant diagonals (mean);
    rms : fit residual RMS (image unit); ok : a quadrant target."""

    uv: np.ndarray
    cov: np.ndarray
    angles_rad: np.ndarray
    blur_px: float
    contrast: float
    half_size_px: float
    rms: float
    ok: bool
    flags: tuple[str, ...] = ()


def _kernels(radius: float):
    r = int(np.ceil(2 * radius))
    y, x = np.mgrid[-r:r + 1, -r:r + 1].astype(np.float64)
    w = np.exp(-(x * x + y * y) / (2 * radius ** 2))
    w[r, :] = 0
    w[:, r] = 0
    k0 = np.sign(x) * np.sign(y) * w
    u, v = (x + y), (x - y)
    w45 = w.copy()
    w45[np.abs(u) < 0.5] = 0
    w45[np.abs(v) < 0.5] = 0
    k45 = np.sign(u) * np.sign(v) * w45
    return (k0 / np.abs(k0).sum()).astype(np.float32), (k45 / np.abs(k45).sum()).astype(np.float32)


def saddle_candidates(image: np.ndarray, noise: float, radius_px: float = 3.0, threshold_sigma: float = 10.0,
                      max_candidates: int = 200, roi: np.ndarray | None = None) -> list[np.ndarray]:
    """(2,) integer-pixel seeds of saddle points (strongest first); ``roi`` : optional (H, W) bool mask of where
    seeds may lie."""
    img = np.asarray(image, dtype=np.float32)
    k0, k45 = _kernels(radius_px)
    r0 = cv2.filter2D(img, cv2.CV_32F, k0, borderType=cv2.BORDER_REPLICATE)
    r45 = cv2.filter2D(img, cv2.CV_32F, k45, borderType=cv2.BORDER_REPLICATE)
    resp = np.hypot(r0, r45)
    noise_resp = noise * float(np.sqrt((k0.astype(np.float64) ** 2).sum()))
    peak = (resp >= cv2.dilate(resp, np.ones((5, 5), np.uint8))) & (resp > threshold_sigma * noise_resp)
    if roi is not None:
        peak &= roi
    ys, xs = np.nonzero(peak)
    order = np.argsort(-resp[ys, xs])
    out = []
    H, W = img.shape
    t = np.arange(24) * (2 * np.pi / 24) + np.pi / 24
    for i in order:
        if len(out) >= max_candidates:
            break
        x, y = xs[i], ys[i]
        ok = True
        for ring_r in (1.6 * radius_px, 2.4 * radius_px):
            pts = np.column_stack([x + ring_r * np.cos(t), y + ring_r * np.sin(t)])
            if pts.min() < 0 or pts[:, 0].max() > W - 1 or pts[:, 1].max() > H - 1:
                ok = False
                break
            m = pts.astype(np.float32).reshape(-1, 1, 2)
            ring = cv2.remap(img, m[..., 0], m[..., 1], cv2.INTER_LINEAR).ravel()
            # four alternating quadrants: the ring correlates with the 4-cycle cos(2 t - phi), not with cos(t);
            # and the alternation fills the ring (a square wave: |c2| = (2 / pi) n std), where a thin bar through
            # the point (a stand) gives two narrow dips only (|c2| ~ n std sqrt(w / (1 - w)) for a width w)
            c2 = np.abs(np.sum(ring * np.exp(-2j * t)))
            c1 = np.abs(np.sum(ring * np.exp(-1j * t)))
            sd = float(np.std(ring))
            if not (c2 > 2.0 * c1 and c2 > 6 * noise * np.sqrt(len(t)) and c2 > 0.5 * len(t) * sd):
                ok = False
                break
        if ok:
            out.append(np.array([x, y], float))
    return out


def _model(x, X, Y):
    px, py, t1, t2, s, a, b, gx, gy = x
    dx, dy = X - px, Y - py
    d1 = -np.sin(t1) * dx + np.cos(t1) * dy
    d2 = -np.sin(t2) * dx + np.cos(t2) * dy
    k = 1.0 / (np.sqrt(2.0) * max(abs(s), 0.05))
    return a + b * erf(d1 * k) * erf(d2 * k) + gx * dx + gy * dy


def _model_jac(x, X, Y):
    """(n, 9) derivatives of :func:`_model` (analytic: the forward differences cost 9 model evaluations each)."""
    px, py, t1, t2, s, a, b, gx, gy = x
    dx, dy = X - px, Y - py
    s1, c1, s2, c2 = np.sin(t1), np.cos(t1), np.sin(t2), np.cos(t2)
    d1 = -s1 * dx + c1 * dy
    d2 = -s2 * dx + c2 * dy
    sa = max(abs(s), 0.05)
    k = 1.0 / (np.sqrt(2.0) * sa)
    E1, E2 = erf(d1 * k), erf(d2 * k)
    G1 = 2 / np.sqrt(np.pi) * k * np.exp(-(d1 * k) ** 2)      # dE1 / dd1
    G2 = 2 / np.sqrt(np.pi) * k * np.exp(-(d2 * k) ** 2)
    dk_ds = 0.0 if abs(s) < 0.05 else -k / sa * np.sign(s)
    J = np.empty((len(X), 9))
    J[:, 0] = b * (G1 * s1 * E2 + E1 * G2 * s2) - gx
    J[:, 1] = b * (-G1 * c1 * E2 - E1 * G2 * c2) - gy
    J[:, 2] = b * G1 * (-c1 * dx - s1 * dy) * E2
    J[:, 3] = b * E1 * G2 * (-c2 * dx - s2 * dy)
    J[:, 4] = b * (G1 * d1 / k * E2 + E1 * G2 * d2 / k) * dk_ds
    J[:, 5] = 1.0
    J[:, 6] = E1 * E2
    J[:, 7] = dx
    J[:, 8] = dy
    return J


def fit_saddle(image: np.ndarray, seed_uv, noise: float, window_px: float = 5.0,
               half_size_range_px: tuple[float, float] = (3.0, 60.0)) -> SaddleFit | None:
    """Sub-pixel saddle centre near ``seed_uv`` from the pixels within ``window_px``; None if the fit fails."""
    img = np.asarray(image)
    H, W = img.shape
    seed = np.asarray(seed_uv, float)
    r = float(window_px)
    x0, x1 = int(np.floor(seed[0] - r - 1)), int(np.ceil(seed[0] + r + 1))
    y0, y1 = int(np.floor(seed[1] - r - 1)), int(np.ceil(seed[1] + r + 1))
    if x0 < 0 or y0 < 0 or x1 >= W or y1 >= H:
        return None
    Y, X = np.mgrid[y0:y1 + 1, x0:x1 + 1].astype(np.float64)
    sel = (X - seed[0]) ** 2 + (Y - seed[1]) ** 2 <= r * r
    X, Y, V = X[sel], Y[sel], img[y0:y1 + 1, x0:x1 + 1][sel].astype(np.float64)
    # initial lines: axis-aligned or diagonal, whichever the quadrant means support better
    dx, dy = X - seed[0], Y - seed[1]
    best = None
    for t in (0.0, np.pi / 4):
        c, s_ = np.cos(t), np.sin(t)
        u, v = c * dx + s_ * dy, -s_ * dx + c * dy
        sgn = np.sign(u) * np.sign(v)
        bq = 0.5 * (V[sgn > 0].mean() - V[sgn < 0].mean()) if (sgn > 0).any() and (sgn < 0).any() else 0.0
        if best is None or abs(bq) > abs(best[1]):
            best = (t, bq)
    t, bq = best
    x_init = np.array([seed[0], seed[1], t, t + np.pi / 2, 0.8, float(np.median(V)), bq, 0.0, 0.0])
    try:
        sol = least_squares(lambda x: _model(x, X, Y) - V, x_init, jac=lambda x: _model_jac(x, X, Y), method="lm",
                            max_nfev=40, x_scale=[
            0.5, 0.5, 0.1, 0.1, 0.2, abs(bq) + 1e-6, abs(bq) + 1e-6, abs(bq) / r + 1e-9, abs(bq) / r + 1e-9])
    except Exception:
        return None
    x = sol.x
    n, k = len(V), len(x)
    sse = float(sol.fun @ sol.fun)
    rms = np.sqrt(sse / max(n - k, 1))
    J = sol.jac
    try:
        cov_all = np.linalg.inv(J.T @ J) * sse / max(n - k, 1)
    except np.linalg.LinAlgError:
        return None
    uv = x[:2]
    cov = cov_all[:2, :2]
    flags = []
    ang = np.array([x[2], x[3]])
    between = abs(np.sin(x[2] - x[3]))
    ok = (np.hypot(*(uv - seed)) < 0.6 * r and between > 0.5 and abs(x[6]) > 8 * noise and
          rms < 3.0 * noise + 0.1 * abs(x[6]) and np.all(np.isfinite(cov)) and abs(x[4]) < 0.5 * r)
    half = _half_size(img, uv, ang, x[6], x[5], half_size_range_px) if ok else None
    if ok and half is None:
        ok = False
        flags.append("not_quadrant")
    return SaddleFit(uv=uv, cov=cov, angles_rad=ang, blur_px=abs(float(x[4])), contrast=float(2 * x[6]),
                     half_size_px=float(half or 0.0), rms=float(rms), ok=bool(ok), flags=tuple(flags))


def _half_size(img, uv, ang, b, a, rng_px) -> float | None:
    """Mean extent of the pattern along the four quadrant diagonals; None if the quadrants do not alternate."""
    H, W = img.shape
    d1 = np.array([np.cos(ang[0]), np.sin(ang[0])])
    d2 = np.array([np.cos(ang[1]), np.sin(ang[1])])
    ext = []
    radii = np.arange(1.0, rng_px[1] * 1.6, 0.5)
    for s1, s2 in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        diag = s1 * d1 + s2 * d2
        diag /= np.linalg.norm(diag)
        pts = uv + radii[:, None] * diag
        inside = (pts[:, 0] >= 0) & (pts[:, 0] <= W - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= H - 1)
        if inside.sum() < 3 or not np.all(np.isfinite(pts)):
            return None
        m = pts[inside].astype(np.float32).reshape(-1, 1, 2)
        prof = cv2.remap(np.asarray(img, np.float32), m[..., 0], m[..., 1], cv2.INTER_LINEAR).ravel()
        # expected quadrant level: sign of erf(d1) erf(d2) along the diagonal between the lines
        p0 = uv + 2.0 * diag
        sgn = np.sign(np.dot(p0 - uv, np.array([-d1[1], d1[0]])) * np.dot(p0 - uv, np.array([-d2[1], d2[0]])))
        level = (prof - a) * sgn * np.sign(b) / max(abs(b), 1e-12)
        good = level > 0.5
        if len(good) < 3 or not good[:3].any():
            return None
        # first run of samples (from the centre) on the expected side
        start = int(np.argmax(good))
        end = start + int(np.argmin(good[start:])) if not good[start:].all() else len(good)
        ext.append(radii[min(end, len(radii) - 1)] / np.sqrt(2) * np.sqrt(1 + abs(np.dot(d1, d2))))
    ext = np.array(ext)
    # a quadrant whose level matches the backing board has no visible end (thermal: the low-emissivity squares
    # mirror the surroundings): accept when one pair of opposite diagonals agrees and lies in range
    pairs = [ext[[0, 2]], ext[[1, 3]]]
    good = [p for p in pairs if p.max() <= 1.25 * p.min() + 1.0 and rng_px[0] <= p.mean() <= rng_px[1]]
    if not good:
        return None
    ext = np.concatenate(good)
    return float(np.mean(ext))
