"""Detect calibration targets in one thermal or visible image, to sub-pixel accuracy, with a covariance each.

Entry point :func:`detect_targets`. Kinds (FORMATS.md target specs): ``sphere`` (heated sphere, diameter),
``circle`` (heated flat disk, diameter), ``checkerboard`` (2 x 2 quadrant target, side). ``Detection.uv`` is the
image of the target's TRUE 3D centre (what PnP needs), not a blob centroid: see :mod:`lasercal.image.blobs` for the
silhouette models (sphere: cone axis, disk: circle pose) and :mod:`lasercal.image.saddle` for quadrant targets.

The detector works on the raw values as float (thermal counts / 100 = kelvin, visible grey levels), not on a
stretched 8-bit image: a 50 mK NETD is below one 8-bit step of a typical stretch, and quantisation would cost
precision. The per-pixel noise is measured on the image (MAD of neighbour differences).

Rejections: a candidate that fits but must not be used is returned with ``flags`` (and ``usable`` False) when
``keep_rejected=True``, otherwise dropped; reasons: ``border`` (outline within 2 px of the image border),
``merged`` (another blob touches it, or its component has a second lobe), ``saturated`` (clipped pixels inside),
``size`` (radius implausible for 3-15 m or for ``expected``), ``not_round`` (poor outline fit).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

import numpy as np

from ..geometry.camera import CameraModel
from .blobs import BlobFit, blob_candidates, fit_blob
from .saddle import fit_saddle, saddle_candidates

KINDS = ("sphere", "circle", "checkerboard")
DEFAULT_SIZES_M = {"sphere": 0.145, "circle": 0.1, "checkerboard": 0.2}
RANGE_M = (3.0, 15.0)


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
    extra: dict = field(default_factory=dict, compare=False, repr=False)

    REJECT = ("border", "merged", "saturated", "size", "not_round", "not_quadrant")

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
    return f, sat


def plausible_radius_px(camera: CameraModel, size_m: float, range_m: tuple[float, float] = RANGE_M):
    """(min, max) image radius of a target of diameter/side ``size_m`` between ``range_m``, px, with a margin
    for the lens (distortion changes the local scale by up to ~25 % in the corners)."""
    f = 0.5 * (camera.fx + camera.fy)
    return 0.7 * f * (size_m / 2) / range_m[1], 1.3 * f * (size_m / 2) / range_m[0]


def detect_targets(image: np.ndarray, camera: CameraModel, modality: str, kinds: Sequence[str] = KINDS,
                   sizes: Mapping[str, float] | None = None, expected: Iterable | None = None,
                   keep_rejected: bool = False, range_m: tuple[float, float] = RANGE_M) -> list[Detection]:
    """Targets in one image.

    Parameters
    ----------
    image : (H, W) uint16 thermal counts (centikelvin), uint8 / float visible grey, or float
    camera : the camera's model (distortion is used: the silhouette models work on undistorted rays)
    modality : "thermal" | "visible"
    kinds : which target kinds to look for
    sizes : {kind: size_m}: sphere and circle diameters, checkerboard side (defaults :data:`DEFAULT_SIZES_M`)
    expected : optional iterable of (u, v, radius_px) predicted from a nominal pose; detections far from every
        prediction or of a different size are flagged ``size``. An optional 4th..6th element, the target's unit
        normal in the camera frame, resolves the two-fold tilt ambiguity of disks.
    keep_rejected : return rejected detections with their flags instead of dropping them
    range_m : plausible range (without ``expected``)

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
    exp = [np.asarray(e, float) for e in expected] if expected is not None else None
    out: list[Detection] = []
    blob_kinds = [k for k in ("sphere", "circle") if k in kinds]
    if blob_kinds:
        out += _detect_blobs(img, sat, camera, modality, blob_kinds, sizes, noise, exp, range_m)
    if "checkerboard" in kinds:
        out += _detect_saddles(img, camera, sizes["checkerboard"], noise, exp, range_m)
    out = _resolve_overlaps(out)
    out.sort(key=lambda d: -d.score)
    return out if keep_rejected else [d for d in out if d.usable]


# --- blobs --------------------------------------------------------------------------------------------------------

def _kind_of(fit_s: BlobFit | None, fit_d: BlobFit | None, blob_kinds, modality, polarity) -> str:
    if len(blob_kinds) == 1:
        return blob_kinds[0]
    # a disk seen at an angle is an ellipse on the sphere of directions; a sphere never is
    if fit_d is not None:
        (_, _), (w, h), _ = fit_d.ellipse
        tilt_split = fit_d.extra.get("tilt_split_px", 0.0)
        nrm = fit_d.extra.get("normal_cam")
        C = fit_d.extra.get("center_cam")
        if nrm is not None and C is not None:
            cos_t = abs(float(nrm @ (C / np.linalg.norm(C))))
            if cos_t < 0.9:
                return "circle"
    if modality == "visible" and polarity < 0 and fit_s is not None and fit_s.contrast < 0:
        return "circle"   # dark round blob on a light board (heated plates are dark in the visible)
    return "sphere"


def _detect_blobs(img, sat, camera, modality, blob_kinds, sizes, noise, exp, range_m) -> list[Detection]:
    r_lo = min(plausible_radius_px(camera, sizes[k], range_m)[0] for k in blob_kinds)
    r_hi = max(plausible_radius_px(camera, sizes[k], range_m)[1] for k in blob_kinds)
    seeds = blob_candidates(img, noise, r_lo, r_hi)
    fits = []
    for seed in seeds:
        fit_s = fit_blob(img, camera, seed.uv, seed.radius_px, "sphere", sizes.get("sphere", 0.145), noise,
                         limb=(modality == "visible"), r_min_px=r_lo) if "sphere" in blob_kinds else None
        base = fit_s
        fit_d = None
        if "circle" in blob_kinds and ("sphere" not in blob_kinds or (base is not None and base.ok)):
            fit_d = fit_blob(img, camera, seed.uv, seed.radius_px, "disk", sizes["circle"], noise, r_min_px=r_lo)
        cands = [f for f in (fit_s, fit_d) if f is not None]
        if not cands:
            continue
        kind = _kind_of(fit_s, fit_d, blob_kinds, modality, seed.polarity)
        fit = fit_s if kind == "sphere" else fit_d
        if fit is None:
            fit = cands[0]
            kind = "sphere" if fit.model == "sphere" else "circle"
        if not fit.ok and not (fit_s is not None and fit_s.ok) and not (fit_d is not None and fit_d.ok):
            continue   # not a round target at all (box corner, wall edge, noise): no detection
        if kind == "circle" and exp is not None and fit_d is not None:
            fit = _pick_disk_tilt(fit, exp)
        fits.append((fit, kind, seed))
    # duplicates (both polarities of one lit sphere, two seeds of one blob): keep the best
    fits.sort(key=lambda t: (not t[0].ok, t[0].rms_px / max(t[0].coverage, 1e-3)))
    kept: list = []
    for f, k, s in fits:
        if any(np.hypot(*(f.uv - g.uv)) < 0.5 * max(f.radius_px, g.radius_px) for g, _, _ in kept):
            continue
        kept.append((f, k, s))
    H, W = img.shape
    dets = []
    for f, kind, seed in kept:
        flags = list(f.flags)
        (cx, cy), (w, h), _ = f.ellipse
        rr = 0.5 * max(w, h) + 2.0
        if cx - rr < -0.5 or cy - rr < -0.5 or cx + rr > W - 0.5 or cy + rr > H - 0.5 or seed.touches_border:
            flags.append("border")
        if seed.n_lobes > 1 or any(
                g is not f and np.hypot(*(f.uv - g.uv)) < f.radius_px + g.radius_px + 2.5 for g, _, _ in kept):
            flags.append("merged")
        if not f.ok:
            flags.append("not_round")
        if np.isfinite(sat):
            yy, xx = np.mgrid[0:H, 0:W]
            m = (xx - cx) ** 2 + (yy - cy) ** 2 <= (0.5 * min(w, h)) ** 2
            if m.any() and np.mean(img[m] >= sat) > 0.02:
                flags.append("saturated")
        lo, hi = plausible_radius_px(camera, sizes[kind], range_m)
        if exp is not None:
            if not _matches_expected(f.uv, f.radius_px, exp):
                flags.append("size")
        elif not lo <= f.radius_px <= hi:
            flags.append("size")
        score = abs(f.contrast) / noise * f.coverage
        dets.append(Detection(uv=f.uv, cov=f.cov, kind=kind, radius_px=f.radius_px, score=float(score),
                              flags=tuple(dict.fromkeys(flags)), ellipse=f.ellipse, uv_ellipse=f.uv_ellipse,
                              range_m=f.range_m, extra={"fit": f}))
    return dets


def _matches_expected(uv, radius_px, exp, pos_tol_px: float | None = None) -> bool:
    for e in exp:
        tol = pos_tol_px if pos_tol_px is not None else max(8.0, 1.5 * e[2])
        if np.hypot(uv[0] - e[0], uv[1] - e[1]) <= tol and 0.65 * e[2] <= radius_px <= 1.5 * e[2]:
            return True
    return False


def _pick_disk_tilt(fit: BlobFit, exp) -> BlobFit:
    """Use the expected normal (if given for the nearest prediction) to choose between the two disk poses."""
    alts = fit.extra.get("alternatives")
    if not alts:
        return fit
    near = min(exp, key=lambda e: np.hypot(fit.uv[0] - e[0], fit.uv[1] - e[1]))
    if len(near) < 6:
        return fit
    n_exp = near[3:6] / np.linalg.norm(near[3:6])
    best = max(alts, key=lambda a: abs(float(a["normal_cam"] @ n_exp)))
    from dataclasses import replace
    flags = tuple(f for f in fit.flags if f != "tilt_ambiguous")
    return replace(fit, uv=best["uv"], cov=best["cov"], flags=flags)


# --- checkerboards ------------------------------------------------------------------------------------------------

def _detect_saddles(img, camera, size_m, noise, exp, range_m) -> list[Detection]:
    lo, hi = plausible_radius_px(camera, size_m, range_m)
    H, W = img.shape
    dets = []
    seeds = saddle_candidates(img, noise, radius_px=max(1.5, 0.35 * lo))
    for seed in seeds:
        if any(np.hypot(*(seed - d.uv)) < 0.5 * lo for d in dets):
            continue
        window = float(np.clip(0.7 * lo, 3.0, 12.0))
        fit = fit_saddle(img, seed, noise, window_px=window, half_size_range_px=(0.6 * lo, hi))
        if fit is None or not fit.ok:
            continue
        # second pass with a window matched to the measured size
        window2 = float(np.clip(0.6 * fit.half_size_px, 3.0, 20.0))
        if abs(window2 - window) > 1.0:
            fit2 = fit_saddle(img, fit.uv, noise, window_px=window2, half_size_range_px=(0.6 * lo, hi))
            if fit2 is not None and fit2.ok:
                fit = fit2
        if any(np.hypot(*(fit.uv - d.uv)) < 0.5 * lo for d in dets):
            continue
        flags = []
        hs = fit.half_size_px
        if fit.uv[0] - hs < 0 or fit.uv[1] - hs < 0 or fit.uv[0] + hs > W - 1 or fit.uv[1] + hs > H - 1:
            flags.append("border")
        if exp is not None and not _matches_expected(fit.uv, hs, exp):
            flags.append("size")
        score = abs(fit.contrast) / noise
        dets.append(Detection(uv=fit.uv, cov=fit.cov, kind="checkerboard", radius_px=hs, score=float(score),
                              flags=tuple(flags), extra={"fit": fit}))
    return dets


def _resolve_overlaps(dets: list[Detection]) -> list[Detection]:
    """A saddle inside a blob or a blob on a checkerboard quadrant: keep the better-supported one."""
    out = []
    for d in dets:
        clash = [e for e in dets if e is not d and e.kind != d.kind and
                 np.hypot(*(d.uv - e.uv)) < max(d.radius_px, e.radius_px)]
        if d.kind != "checkerboard" and any(e.kind == "checkerboard" and e.usable for e in clash):
            continue   # a quadrant of a checkerboard mistaken for a blob
        out.append(d)
    return out
