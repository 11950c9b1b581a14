"""Detect calibration targets in one thermal or visible image, to sub-pixel accuracy, with a covariance each.

Entry point :func:`detect_targets`. Kinds (FORMATS.md target specs): ``sphere`` (heated sphere, diameter),
``circle`` (heated flat disk, diameter), ``checkerboard`` (2 x 2 quadrant target, side). ``Detection.uv`` is the
image of the target's TRUE 3D centre (what PnP needs), not a blob centroid: see :mod:`lasercal.image.blobs` for the
silhouette models (sphere: cone axis, disk: circle pose; visible spheres: a pixel model of the lit sphere) and
:mod:`lasercal.image.saddle` for quadrant targets.

The detector works on the raw values as float (thermal counts / 100 = kelvin, visible grey levels), not on a
stretched 8-bit image: a 50 mK NETD is below one 8-bit step of a typical stretch, and quantisation would cost
precision. The per-pixel noise is measured on the image (MAD of neighbour differences).

Rejections: a candidate that fits but must not be used is returned with ``flags`` (and ``usable`` False) when
``keep_rejected=True``, otherwise dropped; reasons: ``border`` (outline within 2 px of the image border),
``merged`` (another blob touches it, or its component has a second lobe), ``saturated`` (clipped pixels inside),
``size`` (radius implausible for 3-15 m or for ``expected``), ``not_round`` (poor outline fit).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Iterable, Mapping, Sequence

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from ..geometry.camera import CameraModel
from .blobs import BlobFit, blob_edges, dog_candidates, fit_models, fit_sphere_pixels, quick_circle
from .saddle import fit_saddle, saddle_candidates

KINDS = ("sphere", "circle", "checkerboard")
DEFAULT_SIZES_M = {"sphere": 0.145, "circle": 0.1, "checkerboard": 0.2}
RANGE_M = (3.0, 15.0)
# fraction of quick_circle's rays that must agree on a round outline: a lit sphere's shaded side fades into the
# background in the visible image, and its pixel-model fit (not the rays) then decides whether it is a sphere
_MIN_AGREE = {"thermal": 0.75, "visible": 0.25}


@dataclass(frozen=True)
class Detection:
    """One target in one image.

    uv : (2,) float, px, OpenCV convention (centre of the top-left pixel is (0, 0)): image of the 3D centre
    cov : (2, 2) float, px^2, covariance of ``uv`` from the fit
    kind : "sphere" | "circle" | "checkerboard"
    radius_px : blob: mean radius of the outline; checkerboard: half side (centre to pattern end), px
    score : larger is better (contrast over noise)
    flags : () for a clean detection, else reasons (see module doc); ``usable`` is False for rejections
    ellipse : blobs: ((cx, cy), (width, height), angle_deg) of the image-space outline ellipse, else None
    uv_ellipse : blobs: centre of that ellipse (no perspective correction), else None
    range_m : distance implied by the known size (blobs), metres, NaN if unknown
    target_id : the ``target_id`` of the prediction this detection was associated with (``expected``), else None
    """

    uv: np.ndarray
    cov: np.ndarray
    kind: str
    radius_px: float
    score: float
    flags: tuple[str, ...] = ()
    ellipse: tuple | None = None
    uv_ellipse: np.ndarray | None = None
    range_m: float = float("nan")
    target_id: str | None = None
    extra: dict = field(default_factory=dict, compare=False, repr=False)

    REJECT = ("border", "merged", "saturated", "size", "not_round", "not_quadrant", "no_board", "unexpected",
              "bad_cov")

    @property
    def usable(self) -> bool:
        return not any(f in self.REJECT for f in self.flags)

    @property
    def sigma_px(self) -> np.ndarray:
        return np.sqrt(np.diag(self.cov))


def image_noise(image: np.ndarray) -> float:
    """Per-pixel noise standard deviation from the MAD of horizontal neighbour differences."""
    img = np.asarray(image, dtype=np.float64)
    d = np.diff(img, axis=1).ravel()
    mad = np.median(np.abs(d - np.median(d)))
    if mad == 0:   # quantised, nearly flat image
        mad = np.mean(np.abs(d)) / 1.25
    return float(max(1.4826 * mad / np.sqrt(2), 1e-6))


def _as_float(image: np.ndarray, modality: str) -> tuple[np.ndarray, float]:
    img = np.asarray(image)
    if img.ndim == 3:
        img = img[..., :3].mean(axis=2)
    if img.ndim != 2:
        raise ValueError(f"{img.shape=} but expected (H, W) or (H, W, 3)")
    if img.dtype == np.uint16:
        sat = 65535.0
    elif img.dtype == np.uint8:
        sat = 255.0
    else:
        sat = np.inf
    f = img.astype(np.float64)
    if modality == "thermal" and img.dtype == np.uint16:
        f = f / 100.0   # centikelvin counts -> kelvin (any linear scale works; this keeps numbers readable)
        sat = sat / 100.0
    elif modality == "thermal" and img.dtype == np.uint8:
        # 8-bit thermal is AGC video: its top code is where the AGC clips the hottest objects in view -- the heated
        # targets -- by design, not a sensor limit; their edges (what the fits use) are intact, so clipping is not
        # a reason to reject them (FORMATS.md: 8- and 16-bit thermal are both accepted everywhere)
        sat = np.inf
    return f, sat


def plausible_radius_px(camera: CameraModel, size_m: float, range_m: tuple[float, float] = RANGE_M):
    """(min, max) image radius of a target of diameter/side ``size_m`` between ``range_m``, px, with a margin
    for the lens (distortion changes the local scale by up to ~25 % in the corners)."""
    f = 0.5 * (camera.fx + camera.fy)
    return 0.7 * f * (size_m / 2) / range_m[1], 1.3 * f * (size_m / 2) / range_m[0]


@dataclass(frozen=True)
class ExpectedTarget:
    """A target predicted in the image from a nominal camera pose.

    uv : (2,) predicted image of the centre, px; radius_px : predicted radius (blobs) or half side (checkerboards);
    kind : "sphere" | "circle" | "checkerboard" or None (any); normal_cam : (3,) unit normal of a disk in the
    camera frame or None (resolves the disk tilt ambiguity); target_id : the caller's label, returned in
    ``Detection.target_id``.
    """

    uv: np.ndarray
    radius_px: float
    kind: str | None = None
    normal_cam: np.ndarray | None = None
    target_id: str | None = None


def _coerce_expected(expected) -> list[ExpectedTarget]:
    out = []
    for k, e in enumerate(expected):
        if isinstance(e, ExpectedTarget):
            t = e
        elif isinstance(e, Mapping):
            t = ExpectedTarget(np.asarray(e["uv"], float), float(e["radius_px"]), e.get("kind"),
                               None if e.get("normal_cam") is None else np.asarray(e["normal_cam"], float),
                               e.get("target_id", e.get("id")))
        else:
            e = list(e)
            if len(e) < 3:
                raise ValueError(f"expected[{k}]={e!r} but expected (u, v, radius_px[, kind][, nx, ny, nz])")
            kind, rest = None, e[3:]
            if rest and isinstance(rest[0], str):
                kind, rest = rest[0], rest[1:]
            normal = np.asarray(rest[:3], float) if len(rest) >= 3 else None
            t = ExpectedTarget(np.array([float(e[0]), float(e[1])]), float(e[2]), kind, normal)
        if t.kind is not None and t.kind not in KINDS:
            raise ValueError(f"expected[{k}].kind={t.kind!r}; use one of {KINDS}")
        out.append(t)
    return out


def detect_targets(image: np.ndarray, camera: CameraModel, modality: str, kinds: Sequence[str] = KINDS,
                   sizes: Mapping[str, float] | None = None, expected: Iterable | None = None,
                   keep_rejected: bool = False, range_m: tuple[float, float] = RANGE_M,
                   search_radius_px: float | None = None) -> list[Detection]:
    """Targets in one image.

    Parameters
    ----------
    image : (H, W) uint16 thermal counts (centikelvin), uint8 / float visible grey, or float
    camera : the camera's model (distortion is used: the silhouette models work on undistorted rays)
    modality : "thermal" | "visible"
    kinds : which target kinds to look for
    sizes : {kind: size_m}: sphere and circle diameters, checkerboard side (defaults :data:`DEFAULT_SIZES_M`)
    expected : optional predictions from a nominal pose: :class:`ExpectedTarget`, mappings with its fields, or
        tuples (u, v, radius_px[, kind][, nx, ny, nz]). Candidates are searched within ``search_radius_px`` of the
        predictions; the common image motion of the predictions (shift, roll, scale of a pose error) is estimated
        from the candidates by consensus, and each prediction then takes the candidate of its kind at its corrected
        place. Detections carry ``extra["expected_index"]`` and ``target_id``; candidates that match no
        prediction are flagged ``unexpected``.
    keep_rejected : return rejected detections with their flags instead of dropping them
    range_m : plausible range (without ``expected``)
    search_radius_px : how far a target may lie from its prediction, px (default: 5 deg of pose error, f * 0.087)

    Returns
    -------
    list of :class:`Detection`, sorted by descending score.
    """
    if modality not in ("thermal", "visible"):
        raise ValueError(f"modality={modality!r} but expected 'thermal' or 'visible'")
    unknown = set(kinds) - set(KINDS)
    if unknown:
        raise ValueError(f"kinds={tuple(kinds)} has unknown {sorted(unknown)}; use some of {KINDS}")
    sizes = {**DEFAULT_SIZES_M, **(sizes or {})}
    img, sat = _as_float(image, modality)
    if img.shape != (camera.height, camera.width):
        raise ValueError(f"image shape {img.shape} but the camera model is {camera.height}x{camera.width}")
    noise = image_noise(img)
    # float32 once (24-bit mantissa: 1e-4 K on thermal counts, far below the noise); every fit samples this copy
    ctx = _Context(np.ascontiguousarray(img, dtype=np.float32), sat, camera, modality, sizes, noise)
    if expected is None:
        out = _detect_blind(ctx, kinds, range_m)
    else:
        exp = [e for e in _coerce_expected(expected) if e.kind is None or e.kind in kinds]
        gate = float(search_radius_px) if search_radius_px is not None else \
            0.5 * (camera.fx + camera.fy) * np.radians(5.0)
        out = _detect_expected(ctx, kinds, exp, gate)
    out = [d if _cov_ok(d.cov) else replace(d, flags=tuple(d.flags) + ("bad_cov",)) for d in out]
    out.sort(key=lambda d: -d.score)
    return out if keep_rejected else [d for d in out if d.usable]


def _cov_ok(cov) -> bool:
    """Finite, symmetric, positive definite: a fit that did not converge cleanly can give a degenerate one."""
    cov = np.asarray(cov, float)
    if cov.shape != (2, 2) or not np.all(np.isfinite(cov)) or abs(cov[0, 1] - cov[1, 0]) > 1e-9 * abs(cov).max():
        return False
    return cov[0, 0] > 0 and cov[0, 0] * cov[1, 1] - cov[0, 1] * cov[1, 0] > 0


@dataclass
class _Context:
    img: np.ndarray
    sat: float
    camera: CameraModel
    modality: str
    sizes: dict
    noise: float


# --- candidates ---------------------------------------------------------------------------------------------------

def _blob_candidates(ctx: _Context, r_lo: float, r_hi: float, roi=None) -> list[tuple[np.ndarray, float, float]]:
    """Round blobs that pass the cheap tests: (centre (2,), radius px, polarity) each.

    DoG seeds (:func:`lasercal.image.blobs.dog_candidates`), then :func:`quick_circle`: most rays from the seed
    must find a step on one circle; heated targets are brighter than their surroundings in the thermal image.
    """
    # the visible image has more structure (stands, shadows, edges) competing for the strongest seeds
    seeds = dog_candidates(ctx.img, ctx.noise, r_lo, r_hi, roi=roi, threshold_sigma=8.0,
                           max_candidates=400 if ctx.modality == "visible" else 200)
    out = []
    for s in seeds:
        if ctx.modality == "thermal" and s.polarity < 0:
            continue    # heated targets are warmer than their surroundings (and the ray test below says so too)
        if any(np.hypot(*(s.uv - o[0])) < 0.4 * o[1] for o in out):
            continue    # inside a blob already taken
        q = quick_circle(ctx.img, s.uv, s.radius_px, ctx.noise, min_rays=_MIN_AGREE[ctx.modality])
        if q is None:
            continue
        c, r, agree, step = q
        if agree < _MIN_AGREE[ctx.modality] or not (0.8 * r_lo <= r <= 1.25 * r_hi) or \
                np.hypot(*(c - s.uv)) > 0.6 * r + 1:
            continue
        if ctx.modality == "thermal" and step < 0:
            continue
        if any(np.hypot(*(c - o[0])) < 0.5 * max(r, o[1]) for o in out):
            continue
        out.append((c, r, float(np.sign(step))))
    return out


def _saddle_candidates(ctx: _Context, half_lo: float, half_hi: float, roi=None) -> list[np.ndarray]:
    seeds = saddle_candidates(ctx.img, ctx.noise, radius_px=float(np.clip(0.3 * half_lo, 1.5, 6.0)), roi=roi,
                              max_candidates=150)
    out = []
    for s in seeds:
        if any(np.hypot(*(s - o)) < 0.5 * half_lo for o in out):
            continue
        out.append(s)
    return out


# --- fits ---------------------------------------------------------------------------------------------------------

def _fit_blob(ctx: _Context, uv, r, kind: str | None, blob_kinds, exp_t: ExpectedTarget | None = None,
              polarity: float = 0.0):
    """Full fit of a round candidate; (kind, BlobFit, fits) or None.

    Thermal blobs and visible disks: sub-pixel edges and the silhouette models. Visible spheres (a known sphere,
    or an unknown blob brighter than its surroundings: the disks are dark plates on light boards there): the
    pixel model of a lit sphere (:func:`lasercal.image.blobs.fit_sphere_pixels`), since its shaded side leaves
    too few clean edges.
    """
    limb = ctx.modality == "visible"
    if limb and "sphere" in blob_kinds and (kind == "sphere" or (kind is None and (
            polarity > 0 or "circle" not in blob_kinds))):
        f = fit_sphere_pixels(ctx.img, ctx.camera, uv, r, ctx.noise, ctx.sizes["sphere"])
        return None if f is None else ("sphere", f, {"sphere": f})
    edges = blob_edges(ctx.img, uv, r, ctx.noise, limb=limb, r_min_px=max(1.5, 0.5 * r))
    if edges is None:
        return None
    models = {}
    if kind in (None, "sphere") and "sphere" in blob_kinds:
        models["sphere"] = ctx.sizes["sphere"]
    if kind in (None, "circle") and "circle" in blob_kinds:
        models["disk"] = ctx.sizes["circle"]
    fits = fit_models(ctx.camera, edges, models, limb=limb)
    if not fits:
        return None
    k = kind if kind is not None else _blob_kind(ctx, fits, edges)
    f = fits.get("sphere" if k == "sphere" else "disk")
    if f is None:
        return None
    if k == "circle" and exp_t is not None and exp_t.normal_cam is not None:
        f = _pick_disk_tilt(f, exp_t.normal_cam)
    return k, f, fits


def _blob_kind(ctx: _Context, fits, edges) -> str:
    """Sphere or disk from the outline alone (no prediction).

    A disk seen at an angle is an ellipse on the sphere of directions, a sphere never is: the disk model
    (5 parameters) must explain the edges significantly better than the cone (3 parameters), an F-test on the
    edge residuals. A nearly frontal disk is a circle either way; in the visible image the heated plates are dark
    on a light board, which settles it there.
    """
    s, d = fits.get("sphere"), fits.get("disk")
    if s is None or d is None:
        return "sphere" if d is None else "circle"
    n = min(s.extra["n_edges"], d.extra["n_edges"])
    red_s = s.extra["chi2"] / max(s.extra["n_edges"] - 3, 1)
    red_d = d.extra["chi2"] / max(d.extra["n_edges"] - 5, 1)
    F = (red_s * (n - 3) - red_d * (n - 5)) / 2 / max(red_d, 1.0)
    if F > 15.0 and d.ok:
        return "circle"
    if ctx.modality == "visible" and s.contrast < 0:
        return "circle"
    return "sphere"


def _board_around(ctx: _Context, uv, r) -> bool:
    """A dark disk on a light board: the ring just outside the disk is lighter than both the disk and the
    surroundings beyond the board (the board extends 2.5 disk radii from the centre)."""
    t = np.linspace(0, 2 * np.pi, 48, endpoint=False)

    def ring(a, b):
        rr = np.linspace(a, b, 4) * r
        p = uv + np.stack([np.cos(t)[:, None] * rr[None], np.sin(t)[:, None] * rr[None]], -1).reshape(-1, 2)
        H, W = ctx.img.shape
        p = p[(p[:, 0] >= 0) & (p[:, 0] <= W - 1) & (p[:, 1] >= 0) & (p[:, 1] <= H - 1)]
        if len(p) < 20:
            return np.array([np.nan])
        m = p.astype(np.float32).reshape(-1, 1, 2)
        return cv2.remap(ctx.img, m[..., 0], m[..., 1], cv2.INTER_LINEAR).ravel()

    inner = np.median(ring(0.0, 0.6))
    board = ring(1.4, 2.2)
    beyond = np.median(ring(4.0, 4.8))
    contrast = np.median(board) - inner
    if not np.isfinite(contrast) or contrast < 8 * ctx.noise:
        return False
    uniform = 1.4826 * np.median(np.abs(board - np.median(board))) < 0.2 * contrast + 3 * ctx.noise
    return bool(uniform and np.isfinite(beyond) and abs(np.median(board) - beyond) > 0.15 * contrast)


def _blob_detection(ctx: _Context, kind: str, f: BlobFit, others, r_pred: float | None, extra: dict) -> Detection:
    H, W = ctx.img.shape
    flags = list(f.flags)
    (cx, cy), (w, h), _ = f.ellipse
    rr = 0.5 * max(w, h) + 2.0
    if cx - rr < -0.5 or cy - rr < -0.5 or cx + rr > W - 0.5 or cy + rr > H - 0.5:
        flags.append("border")
    pol = np.sign(f.contrast)
    if any(np.hypot(*(f.uv - c)) > 0.5 * max(f.radius_px, rc) and
           np.hypot(*(f.uv - c)) < f.radius_px + rc + 2.5 and (pc == pol or ctx.modality == "thermal")
           for c, rc, pc in others):
        flags.append("merged")
    if not f.ok:
        flags.append("not_round")
    if np.isfinite(ctx.sat):
        x0, x1 = int(max(cx - w / 2, 0)), int(min(cx + w / 2 + 1, W))
        y0, y1 = int(max(cy - h / 2, 0)), int(min(cy + h / 2 + 1, H))
        yy, xx = np.mgrid[y0:y1, x0:x1]
        m = (xx - cx) ** 2 + (yy - cy) ** 2 <= (0.5 * min(w, h)) ** 2
        if m.any() and np.mean(ctx.img[y0:y1, x0:x1][m] >= ctx.sat) > 0.02:
            flags.append("saturated")
    if r_pred is not None and not 0.7 * r_pred <= f.radius_px <= 1.4 * r_pred:
        flags.append("size")
    if ctx.modality == "visible" and kind == "circle" and not _board_around(ctx, f.uv, f.radius_px):
        flags.append("no_board")   # a dark round blob without its board: a sphere's shadow, a hole
    score = abs(f.contrast) / ctx.noise * f.coverage
    return Detection(uv=f.uv, cov=f.cov, kind=kind, radius_px=f.radius_px, score=float(score),
                     flags=tuple(dict.fromkeys(flags)), ellipse=f.ellipse, uv_ellipse=f.uv_ellipse,
                     range_m=f.range_m, extra={"fit": f, **extra})


def _fit_board(ctx: _Context, seed, half_lo, half_hi, half_pred=None):
    window = float(np.clip(0.45 * (half_pred or half_lo), 3.0, 14.0))
    fit = fit_saddle(ctx.img, seed, ctx.noise, window_px=window, half_size_range_px=(0.6 * half_lo, half_hi))
    if fit is None or not fit.ok:
        return None
    window2 = float(np.clip(0.55 * fit.half_size_px, 3.0, 25.0))
    if abs(window2 - window) > 1.0:
        fit2 = fit_saddle(ctx.img, fit.uv, ctx.noise, window_px=window2, half_size_range_px=(0.6 * half_lo, half_hi))
        if fit2 is not None and fit2.ok:
            fit = fit2
    return fit


def _board_detection(ctx: _Context, fit, half_pred, extra) -> Detection:
    H, W = ctx.img.shape
    flags = list(fit.flags)
    hs = fit.half_size_px
    if fit.uv[0] - hs < 0 or fit.uv[1] - hs < 0 or fit.uv[0] + hs > W - 1 or fit.uv[1] + hs > H - 1:
        flags.append("border")
    if half_pred is not None and not 0.65 * half_pred <= hs <= 1.5 * half_pred:
        flags.append("size")
    return Detection(uv=fit.uv, cov=fit.cov, kind="checkerboard", radius_px=hs,
                     score=float(abs(fit.contrast) / ctx.noise),
                     flags=tuple(flags), extra={"fit": fit, **extra})


# --- blind mode ---------------------------------------------------------------------------------------------------

def _detect_blind(ctx: _Context, kinds, range_m) -> list[Detection]:
    blob_kinds = [k for k in ("sphere", "circle") if k in kinds]
    out: list[Detection] = []
    boards = []
    if "checkerboard" in kinds:
        lo, hi = plausible_radius_px(ctx.camera, ctx.sizes["checkerboard"], range_m)
        for s in _saddle_candidates(ctx, lo, hi):
            if any(np.hypot(*(s - d.uv)) < 0.5 * lo for d in out):
                continue
            fit = _fit_board(ctx, s, lo, hi)
            if fit is None or any(np.hypot(*(fit.uv - d.uv)) < 0.5 * lo for d in out):
                continue
            out.append(_board_detection(ctx, fit, None, {}))
        boards = [d for d in out if d.usable]
    if blob_kinds:
        r_lo = min(plausible_radius_px(ctx.camera, ctx.sizes[k], range_m)[0] for k in blob_kinds)
        r_hi = max(plausible_radius_px(ctx.camera, ctx.sizes[k], range_m)[1] for k in blob_kinds)
        cands = _blob_candidates(ctx, r_lo, r_hi)
        # a quadrant of a detected checkerboard is not a blob
        cands = [c for c in cands if not any(np.hypot(*(c[0] - b.uv)) < 1.6 * b.radius_px for b in boards)]
        others = list(cands)
        for c, r, pol in cands:
            res = _fit_blob(ctx, c, r, None, blob_kinds, polarity=pol)
            if res is None:
                continue
            kind, f, _ = res
            if any(np.hypot(*(f.uv - d.uv)) < 0.5 * max(f.radius_px, d.radius_px) for d in out
                   if d.kind != "checkerboard"):
                continue
            lo, hi = plausible_radius_px(ctx.camera, ctx.sizes[kind], range_m)
            d = _blob_detection(ctx, kind, f, others, None, {})
            if not lo <= f.radius_px <= hi:
                d = replace(d, flags=d.flags + ("size",))
            out.append(d)
    return out


# --- with predictions ---------------------------------------------------------------------------------------------

def _family(kind):
    return None if kind is None else ("board" if kind == "checkerboard" else "blob")


def _similarity(P, C):
    """Least-squares 2D similarity (scale-rotation A (2, 2), shift t (2,)) with C ~ P @ A.T + t."""
    mp, mc = P.mean(0), C.mean(0)
    p, c = P - mp, C - mc
    a = np.sum(p * c) / max(np.sum(p * p), 1e-9)
    b = np.sum(p[:, 0] * c[:, 1] - p[:, 1] * c[:, 0]) / max(np.sum(p * p), 1e-9)
    A = np.array([[a, -b], [b, a]])
    return A, mc - mp @ A.T


# Thresholds of the prediction mode. Radii are relative to the predicted radius; distances in px.
EXPECTED_SEED_RADII = (0.6, 1.5)
"""Candidates (and quadrant fits) are searched from 0.6x the smallest to 1.5x the largest predicted radius: room for
the error of the nominal range and lens scale, and for the coarse radii of the seeds."""
COMPATIBLE_RADII = (0.6, 1.6)
"""A blob candidate can be a prediction's target when its seed radius is 0.6-1.6x the predicted radius."""
BLOB_NEAR_SADDLE = 1.8
"""A blob seed within 1.8 seed radii of a saddle seed is a quadrant of a checkerboard, not a blob."""
CONSENSUS_TOL_PX = (6.0, 0.2)
"""Consensus on the common image motion: a predicted target agrees with a shift when a compatible candidate lies
within max(6 px, 0.2 x the gate) of it."""
MATCH_TOL_PX = (4.0, 0.1)
"""After the similarity fit has removed the common motion, a prediction takes a candidate within
max(4 px, 0.1 x the gate) of its corrected place."""
MAX_SCALE_CHANGE = 0.2
"""A fitted similarity whose area scale is off 1 by more than 20 % is degenerate: keep the shift only."""
ROI_MARGIN = (1.5, 2.0)
"""Seeds are looked for within the gate + 1.5 predicted radii + 2 px of each prediction (the whole target)."""
SAME_FEATURE = 0.5
"""Two detections closer than half the larger radius are one image feature: the nearer prediction keeps it."""
FIT_SLACK_PX = 2.0
"""A fitted centre may lie up to 2 px beyond the match tolerance from its corrected prediction (seed to fit)."""


def _detect_expected(ctx: _Context, kinds, exp: list[ExpectedTarget], gate: float) -> list[Detection]:
    if not exp:
        return []
    H, W = ctx.img.shape
    P = np.array([e.uv for e in exp])
    R = np.array([e.radius_px for e in exp])
    fam = [_family(e.kind) for e in exp]
    blob_kinds = [k for k in ("sphere", "circle") if k in kinds]
    roi = np.zeros((H, W), np.uint8)
    for e in exp:
        cv2.circle(roi, (int(round(e.uv[0])), int(round(e.uv[1]))),
                   int(gate + ROI_MARGIN[0] * e.radius_px + ROI_MARGIN[1]), 1, -1)
    roi = roi.astype(bool)
    cands = []   # (uv, r, family, polarity)
    rb = [e.radius_px for e, f in zip(exp, fam) if f in (None, "blob")]
    if rb and blob_kinds:
        blob_c = _blob_candidates(ctx, EXPECTED_SEED_RADII[0] * min(rb), EXPECTED_SEED_RADII[1] * max(rb), roi)
        cands += [(c, r, "blob", pol) for c, r, pol in blob_c]
    rq = [e.radius_px for e, f in zip(exp, fam) if f in (None, "board")]
    if rq and "checkerboard" in kinds:
        cands += [(s, None, "board", 0.0) for s in _saddle_candidates(ctx, EXPECTED_SEED_RADII[0] * min(rq),
                                                                     EXPECTED_SEED_RADII[1] * max(rq), roi)]
    # quadrants of a checkerboard look like blobs to the DoG: a blob seed right next to a saddle is not a blob
    sad = [c[0] for c in cands if c[2] == "board"]
    cands = [c for c in cands if c[2] == "board" or not any(np.hypot(*(c[0] - s)) < BLOB_NEAR_SADDLE * c[1]
                                                            for s in sad)]

    def compatible(i, j):
        c, r, f, _ = cands[j]
        if fam[i] is not None and fam[i] != f:
            return False
        return r is None or COMPATIBLE_RADII[0] * R[i] <= r <= COMPATIBLE_RADII[1] * R[i]

    # consensus on the common motion: every compatible (prediction, candidate) pair proposes a shift
    tol1 = max(CONSENSUS_TOL_PX[0], CONSENSUS_TOL_PX[1] * gate)
    C = np.array([c[0] for c in cands]) if cands else np.zeros((0, 2))
    comp = np.array([[compatible(i, j) for j in range(len(cands))] for i in range(len(exp))], bool).reshape(
        len(exp), len(cands))
    best = None
    for i in range(len(exp)):
        for j in np.flatnonzero(comp[i]):
            dv = C[j] - P[i]
            if np.hypot(*dv) > gate:
                continue
            D = np.hypot(*(C[None, :, :] - (P + dv)[:, None, :]).transpose(2, 0, 1))
            D = np.where(comp, D, np.inf)
            dmin = D.min(axis=1) if len(cands) else np.full(len(exp), np.inf)
            n_in = int(np.sum(dmin < tol1))
            cost = float(np.sum(np.minimum(dmin, tol1)))
            if best is None or (n_in, -cost) > (best[0], -best[1]):
                best = (n_in, cost, dv)
    A, t = np.eye(2), np.zeros(2)
    if best is not None:
        t = best[2]
        tol = tol1
        for _ in range(3):
            Q = P @ A.T + t
            D = np.where(comp, np.hypot(*(C[None] - Q[:, None]).transpose(2, 0, 1)), np.inf)
            ii, jj = linear_sum_assignment(np.minimum(D, 1e6))
            m = D[ii, jj] < tol
            ii, jj = ii[m], jj[m]
            if len(ii) >= 3:
                A, t = _similarity(P[ii], C[jj])
                if abs(np.linalg.det(A) - 1) > MAX_SCALE_CHANGE:   # a degenerate fit; keep the shift
                    A, t = np.eye(2), np.mean(C[jj] - P[ii], axis=0)
            elif len(ii):
                A, t = np.eye(2), np.mean(C[jj] - P[ii], axis=0)
            tol = max(MATCH_TOL_PX[0], MATCH_TOL_PX[1] * gate)
    Q = P @ A.T + t
    tol = max(MATCH_TOL_PX[0], MATCH_TOL_PX[1] * gate) if best is not None else gate
    if len(cands):
        D = np.where(comp, np.hypot(*(C[None] - Q[:, None]).transpose(2, 0, 1)), np.inf)
        ii, jj = linear_sum_assignment(np.minimum(D, 1e6))
        match = {int(i): int(j) for i, j in zip(ii, jj) if D[i, j] < tol}
    else:
        match = {}
    others = [o for o in blob_c] if rb and blob_kinds else []
    out: list[Detection] = []
    for i, e in enumerate(exp):
        extra = {"expected_index": i}
        j = match.get(i)
        seed = C[j] if j is not None else Q[i]
        if not (-e.radius_px <= seed[0] <= W - 1 + e.radius_px and -e.radius_px <= seed[1] <= H - 1 + e.radius_px):
            continue
        fi = fam[i] if fam[i] is not None else (cands[j][2] if j is not None else None)
        if fi in (None, "blob") and blob_kinds:
            r0 = cands[j][1] if j is not None else e.radius_px
            if j is None and ctx.modality == "visible" and e.kind == "sphere" and "sphere" in blob_kinds:
                # the pixel model converges from several px off: fit it at the corrected prediction directly
                r0, pol = e.radius_px * np.sqrt(abs(np.linalg.det(A))), 1.0
            elif j is None:   # nothing found at the corrected prediction: a direct, cheap look there
                q = quick_circle(ctx.img, seed, e.radius_px, ctx.noise, min_rays=_MIN_AGREE[ctx.modality])
                if q is None or q[2] < _MIN_AGREE[ctx.modality] or \
                        np.hypot(*(q[0] - seed)) > tol or \
                        (ctx.modality == "thermal" and q[3] < 0):
                    continue
                seed, r0, pol = q[0], q[1], float(np.sign(q[3]))
            else:
                pol = cands[j][3]
            res = _fit_blob(ctx, seed, r0, e.kind, blob_kinds, e, pol)
            if res is None:
                continue
            kind, f, _ = res
            if np.hypot(*(f.uv - Q[i])) > tol + FIT_SLACK_PX:
                continue
            out.append(replace(_blob_detection(ctx, kind, f, others, e.radius_px * np.sqrt(abs(np.linalg.det(A))),
                                               extra), target_id=e.target_id))
        elif fi == "board":
            fit = _fit_board(ctx, seed, EXPECTED_SEED_RADII[0] * e.radius_px, EXPECTED_SEED_RADII[1] * e.radius_px,
                             e.radius_px)
            if fit is None or np.hypot(*(fit.uv - Q[i])) > tol + FIT_SLACK_PX:
                continue
            out.append(replace(_board_detection(ctx, fit, e.radius_px * np.sqrt(abs(np.linalg.det(A))), extra),
                               target_id=e.target_id))
    # one detection per image feature: two predictions on one blob keep the nearer one
    out.sort(key=lambda d: np.hypot(*(d.uv - Q[d.extra["expected_index"]])))
    kept = []
    for d in out:
        if any(np.hypot(*(d.uv - k.uv)) < SAME_FEATURE * max(d.radius_px, k.radius_px) for k in kept):
            continue
        kept.append(d)
    return kept


def _pick_disk_tilt(fit: BlobFit, normal_cam) -> BlobFit:
    """Use the expected normal to choose between the two disk poses."""
    alts = fit.extra.get("alternatives")
    if not alts:
        return fit
    n_exp = np.asarray(normal_cam, float) / np.linalg.norm(normal_cam)
    best = max(alts, key=lambda a: abs(float(a["normal_cam"] @ n_exp)))
    flags = tuple(f for f in fit.flags if f != "tilt_ambiguous")
    return replace(fit, uv=best["uv"], cov=best["cov"], flags=flags)


