"""Sub-pixel chessboard corners: several refinements, and the one whose corners the board's smooth image fits best.

No single refinement is best on every camera (measured on rendered boards with known corners and on the real sets
of ../shared/realdata, RMS reprojection error after calibration):

- ``cornerSubPix`` (gradients orthogonal to the corner direction over a window) is the most precise on sharp
  visible boards, but a window that reaches a third edge (a neighbouring corner: skewed views, small squares) pulls
  the corner by pixels -- OpenCV's tutorial window of 11 px moves 12 of the 702 corners of its 13 sample views by
  more than 1 px from these (up to 6.3 px in left02, 3.4 px in left13), which alone lifts the tutorial's fx by
  2.7 px (536.07 against 533.41 with those corners replaced; RMS 0.41 against 0.19 px), and on rendered views like
  the samples it misplaces corners by up to 5 px against lasercal's 0.1 px (tests/test_intrinsics.py) -- and a
  window inside a blurred core (4x upscaled thermal video) sees no edges at all;
- the quadratic saddle fit on a smoothed image (ROCHADE, Placht et al. 2014) is the most precise on blurred
  corners, but finds the *intensity* saddle, which moves off the geometric corner when opposite squares differ in
  level (a sun-heated board: thermal_board_czha626);
- the detector's own corners (``findChessboardCornersSB``'s are sub-pixel already: a fit over whole edges) are the
  best where the squares are saturated or unequal (an intersection of edge lines was tried as well and lost to it
  on rendered 8-bit AGC frames with saturated, unequal squares: 1-1.8 px against 0.4-0.5 px, so it is not kept).

:func:`refine_corners` computes each and keeps, per view, the set that the board's image fits best: a cubic
polynomial map from grid to pixels (perspective plus lens distortion over one board to ~0.1 px) fitted by least
squares; the residual measures corner noise and misplacement, which is what the choice should minimise. Windows are
per corner, from the distance to the nearest other corner (``spacing_px``), so near and far squares of a tilted
board each get their own.

Pixels are OpenCV's (the centre of the top-left pixel is (0, 0)); ``ij`` are the corners' integer grid positions.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

SUBPIX_WINDOW_FRACTIONS = (0.25, 0.45)
"""cornerSubPix half-windows, as fractions of the distance to the nearest other corner: inside the four squares
around the corner (a third edge enters beyond ~0.5)."""

SADDLE_RADIUS_FRACTION = 0.25
"""Radius of the quadratic saddle fit, fraction of the nearest-corner distance (its smoothing is a third of it)."""

MIN_WINDOW_PX = 2
MAX_WINDOW_PX = 15

MAX_SADDLE_RADIUS_PX = 60.0
"""Largest saddle-fit radius, px (squares of 240 px and more): a wider disc adds nothing to a corner's position, and
a corner far from every other one (a scrambled grid) would otherwise ask for a disc wider than the image."""

REMAP_MAX_COLUMNS = 16384
"""Samples per cv2.remap call along one row of the sample map (OpenCV asserts its maps are under 32767 wide)."""


@dataclass(frozen=True)
class Refined:
    """The chosen corners of one view: uv (N, 2) px, method (name of the refinement), fit_rms_px (RMS residual of
    the smooth board fit, per coordinate... as a 2D RMS, px), candidates {method: fit_rms_px} of every refinement
    tried."""

    uv: np.ndarray
    method: str
    fit_rms_px: float
    candidates: dict


def refine_corners(gray: np.ndarray, uv: np.ndarray, ij: np.ndarray, detector_label: str = "detector") -> Refined:
    """The best-fitting refinement of corners ``uv`` (N, 2) at grid positions ``ij`` (N, 2) in ``gray`` (uint8 or
    float); see the module docstring."""
    img8 = np.asarray(gray)
    if img8.dtype != np.uint8:
        raise ValueError(f"{img8.dtype=} but cornerSubPix needs the 8-bit detection image")
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    ij = np.asarray(ij, int).reshape(-1, 2)
    spacing = spacing_px(uv)
    cands = {detector_label: uv}
    for frac in SUBPIX_WINDOW_FRACTIONS:
        cands[f"cornerSubPix {frac:g}"] = subpix(img8, uv, np.clip(np.round(frac * spacing), MIN_WINDOW_PX,
                                                                     MAX_WINDOW_PX))
    f = img8.astype(np.float32)
    cands["saddle fit"] = saddle_quadratic(f, uv, np.clip(SADDLE_RADIUS_FRACTION * spacing, 2.0,
                                                          MAX_SADDLE_RADIUS_PX))
    scores = {}
    for name, c in cands.items():
        ok = np.all(np.isfinite(c), axis=1) & (np.linalg.norm(c - uv, axis=1) < 0.5 * spacing)
        if not ok.all():
            continue                       # a refinement that lost or moved a corner far is not a candidate
        scores[name] = smooth_fit_rms(c, ij)
    best = min(scores, key=scores.get)
    return Refined(cands[best], best, float(scores[best]), scores)


def spacing_px(uv: np.ndarray) -> np.ndarray:
    """(N,) distance from each corner to the nearest other corner, px."""
    d, _ = cKDTree(uv).query(uv, k=2)
    return d[:, 1]


def subpix(img8: np.ndarray, uv: np.ndarray, half_windows) -> np.ndarray:
    """cv2.cornerSubPix with a half-window per corner (grouped by size)."""
    out = np.asarray(uv, np.float64).copy()
    half_windows = np.broadcast_to(np.asarray(half_windows, int), (len(out),))
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3)
    h, w = img8.shape
    for win in np.unique(half_windows):
        sel = np.nonzero(half_windows == win)[0]
        inside = [k for k in sel if win + 1 <= out[k, 0] <= w - 2 - win and win + 1 <= out[k, 1] <= h - 2 - win]
        if not inside:
            continue
        c = out[inside].astype(np.float32).reshape(-1, 1, 2)
        out[inside] = cv2.cornerSubPix(img8, c, (int(win), int(win)), (-1, -1), criteria).reshape(-1, 2)
    return out


def saddle_quadratic(f: np.ndarray, uv: np.ndarray, radii, iterations: int = 3) -> np.ndarray:
    """Saddle points of a weighted quadratic fit ``I = a x^2 + b xy + c y^2 + d x + e y + f`` to the image smoothed
    by a third of the radius, in a disc of ``radii`` px around each corner (re-centred ``iterations`` times); NaN
    where the fit is not a saddle or leaves the image. Corners are fitted together, grouped by smoothing scale."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    radii = np.broadcast_to(np.asarray(radii, float), (len(uv),))
    out = np.full((len(uv), 2), np.nan)
    # smoothing scales on a sqrt(2) ladder (a few blurs per view), each blur over the corners' bounding box only
    scales = 0.5 * np.sqrt(2.0) ** np.round(2 * np.log2(np.maximum(radii / 3.0, 0.5) / 0.5))
    H_img, W_img = f.shape
    for s in np.unique(scales):
        sel = np.nonzero(scales == s)[0]
        r = radii[sel]
        R = int(np.ceil(r.max()))
        pad = R + int(np.ceil(4 * s)) + 2
        x0 = max(int(np.floor(uv[sel, 0].min())) - pad, 0)
        y0 = max(int(np.floor(uv[sel, 1].min())) - pad, 0)
        x1 = min(int(np.ceil(uv[sel, 0].max())) + pad + 1, W_img)
        y1 = min(int(np.ceil(uv[sel, 1].max())) + pad + 1, H_img)
        g = cv2.GaussianBlur(f[y0:y1, x0:x1], (0, 0), float(s))
        h, w = g.shape
        dy, dx = np.mgrid[-R:R + 1, -R:R + 1].astype(np.float64)
        dx, dy = dx.ravel(), dy.ravel()
        d2 = dx * dx + dy * dy
        wgt = np.exp(-d2[None, :] / (2 * (r[:, None] / 1.5) ** 2)) * (d2[None, :] <= (r * r)[:, None])
        A = np.column_stack([dx * dx, dx * dy, dy * dy, dx, dy, np.ones_like(dx)])      # (P, 6)
        AtWA = A.T[None, :, :] @ (wgt[:, :, None] * A[None, :, :])                   # (K, 6, 6)
        q = uv[sel] - [x0, y0]
        alive = np.ones(len(sel), bool)
        for _ in range(iterations):
            mx = (q[:, 0:1] + dx[None, :]).astype(np.float32)
            my = (q[:, 1:2] + dy[None, :]).astype(np.float32)
            alive &= (q[:, 0] - R >= 0) & (q[:, 1] - R >= 0) & (q[:, 0] + R <= w - 1) & (q[:, 1] + R <= h - 1)
            vals = _remap_rows(g, mx, my)                                              # (K, P)
            AtWb = (wgt * vals) @ A                                                    # (K, 6)
            try:
                coef = np.linalg.solve(AtWA, AtWb[..., None])[..., 0]
            except np.linalg.LinAlgError:
                alive[:] = False
                break
            a, b, c, d, e = (coef[:, i] for i in range(5))
            det = 4 * a * c - b * b
            alive &= det < 0
            with np.errstate(divide="ignore", invalid="ignore"):
                step = np.column_stack([(-2 * c * d + b * e) / det, (b * d - 2 * a * e) / det])
            step[~alive] = 0.0
            q = q + step
            if np.all(np.hypot(step[:, 0], step[:, 1]) < 1e-3):
                break
        q = q + [x0, y0]
        alive &= np.hypot(*(q - uv[sel]).T) <= r
        out[sel[alive]] = q[alive]
    return out


def _remap_rows(g: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``g`` at (mx, my) (K, P) float32 px, as float64, in slices of REMAP_MAX_COLUMNS columns
    and rows (OpenCV's remap takes maps under 32767 on a side)."""
    out = np.empty(mx.shape, np.float64)
    step = REMAP_MAX_COLUMNS
    for r0 in range(0, mx.shape[0], step):
        for c0 in range(0, mx.shape[1], step):
            sl = np.s_[r0:r0 + step, c0:c0 + step]
            out[sl] = cv2.remap(g, np.ascontiguousarray(mx[sl]), np.ascontiguousarray(my[sl]), cv2.INTER_LINEAR)
    return out


def smooth_fit_rms(uv: np.ndarray, ij: np.ndarray) -> float:
    """RMS 2D residual (px, corrected for the fitted coefficients) of the smoothest fitting map from grid to pixels:
    cubic in (i, j) with enough corners, quadratic with fewer, a homography with fewer still."""
    res, dof = smooth_fit_residuals(uv, ij)
    return float(np.sqrt((res ** 2).sum() / max(dof, 1)))


def smooth_fit_residuals(uv: np.ndarray, ij: np.ndarray) -> tuple[np.ndarray, int]:
    """(N, 2) residuals of :func:`smooth_fit_rms`'s fit and its degrees of freedom (2 N - coefficients)."""
    uv = np.asarray(uv, float)
    ij = np.asarray(ij, float)
    n_i, n_j = len(np.unique(ij[:, 0])), len(np.unique(ij[:, 1]))
    if len(uv) >= 24 and min(n_i, n_j) >= 4:
        degree = 3
    elif len(uv) >= 12 and min(n_i, n_j) >= 3:
        degree = 2
    else:
        H, _ = cv2.findHomography(ij, uv, 0)
        if H is None:
            return np.zeros_like(uv), 0
        p = np.column_stack([ij, np.ones(len(ij))]) @ H.T
        return uv - p[:, :2] / p[:, 2:3], 2 * len(uv) - 8
    resid, n_coef = _residual_projector(ij, degree)
    return resid @ uv, 2 * len(uv) - 2 * n_coef


_PROJECTORS: dict = {}


def _residual_projector(ij: np.ndarray, degree: int) -> tuple[np.ndarray, int]:
    """(N, N) I - A A^+ of the polynomial design matrix A of grid positions ``ij`` (cached: every refinement and
    check of a view fits the same positions), and the number of coefficients per coordinate."""
    key = (ij.tobytes(), ij.shape, degree)
    hit = _PROJECTORS.get(key)
    if hit is None:
        span = np.maximum(np.ptp(ij, axis=0), 1.0)
        x, y = (2 * (ij - ij.min(axis=0)) / span - 1).T
        A = np.column_stack([x ** a * y ** b for a in range(degree + 1) for b in range(degree + 1)
                             if a + b <= degree])
        hit = (np.eye(len(ij)) - A @ np.linalg.pinv(A), A.shape[1])
        if len(_PROJECTORS) > 64:
            _PROJECTORS.clear()
        _PROJECTORS[key] = hit
    return hit
