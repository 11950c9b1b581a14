"""Candidates of round blobs: where a target may be, before any sub-pixel fit.

:func:`dog_candidates` finds seeds of both polarities on a scale-normalised difference-of-Gaussians stack;
:func:`quick_circle` is the cheap roundness test a seed must pass before the fits of
:mod:`lasercal.image.blobs.silhouette` or :mod:`lasercal.image.blobs.sphere_pixels` are tried. Image coordinates are
pixels, OpenCV convention (the centre of the top-left pixel is (0, 0)); ``noise`` is the per-pixel noise standard
deviation in the image's own unit.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

DOG_THRESHOLD_SIGMA = 10.0
"""Default seed threshold, in sigmas of the DoG response's own noise (its MAD per scale): far above the noise peaks
of a whole image, since every seed costs a roundness test (the detector passes its own, lower, value)."""
DOG_SCALE_STEP = 1.25
"""Ratio of successive DoG scales: about three scales per octave, so every radius in range lies near one."""
DOG_SIGMA_RATIO = 1.3
"""Ratio of the two Gaussians of one DoG level: close to 1, so the DoG is a good scale-normalised Laplacian."""
PYRAMID_FROM_SIGMA_PX = 1.6
"""Scales above this (px) are computed on a cv2.pyrDown level where they are again about 1.6 px wide."""
PYRDOWN_BLUR_VAR_PX2 = 1.0
"""Blur variance a pyrDown level already carries, in its own pixels^2 (its 5-tap kernel: sigma ~1 px)."""
PYRAMID_LEVELS = 6
PYRAMID_MIN_SIDE_PX = 40
"""Pyramid depth: at most 6 levels, none with a side under 40 px (smaller levels hold no plausible target)."""
SEED_SEPARATION = 0.7
"""Two seeds of one polarity closer than 0.7 of the larger radius are the same blob (the DoG peaks of one disk
spread over neighbouring scales and pixels)."""

QUICK_STEP_NOISE = 4.0
"""A ray's strongest radial step counts when it exceeds 4 noise sigma (and 30 % of the median ray's step):
below that a noise peak can win the argmax."""
QUICK_STEP_OF_MEDIAN = 0.3
QUICK_CIRCLE_TOL = 0.12
"""A ray agrees with the circle within 12 % of its radius (at least 1 px): loose enough for the slightly elliptical
outline of an off-axis target through the lens, tight enough that a bar or an L-corner does not agree all round."""


@dataclass(frozen=True)
class BlobSeed:
    """A place worth fitting: uv (2,) seed centre, px; radius_px : seed radius, px; polarity : +1 brighter,
    -1 darker than around; strength : DoG response over its noise."""

    uv: np.ndarray
    radius_px: float
    polarity: int
    strength: float = 0.0


def dog_candidates(image: np.ndarray, noise: float, r_min_px: float, r_max_px: float,
                   threshold_sigma: float = DOG_THRESHOLD_SIGMA, scale_step: float = DOG_SCALE_STEP,
                   max_candidates: int = 200, roi: np.ndarray | None = None) -> list[BlobSeed]:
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
    k = DOG_SIGMA_RATIO
    pyr = [img]
    while len(pyr) < PYRAMID_LEVELS and min(pyr[-1].shape) > PYRAMID_MIN_SIDE_PX:
        pyr.append(cv2.pyrDown(pyr[-1]))
    found = []
    for s in sigmas:
        lev = int(np.clip(np.floor(np.log2(s / PYRAMID_FROM_SIGMA_PX)), 0, len(pyr) - 1)) \
            if s > PYRAMID_FROM_SIGMA_PX else 0
        f = 2.0 ** lev
        base = pyr[lev]
        # pyrDown already blurred by ~1 px at its level: subtract that in quadrature
        s_l = s / f
        s0 = np.sqrt(max(s_l ** 2 - (PYRDOWN_BLUR_VAR_PX2 if lev else 0.0), 0.25))
        s1 = np.sqrt(max((k * s_l) ** 2 - (PYRDOWN_BLUR_VAR_PX2 if lev else 0.0), 0.3))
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
            found += [(float(z[i]), float(u[i]), float(v[i]), float(s * np.sqrt(2)), pol) for i in top]
    found.sort(key=lambda t: -t[0])
    found = found[:4 * max_candidates]
    seeds: list[BlobSeed] = []
    kept = np.zeros((0, 4))   # u, v, r, polarity
    for z, u, v, r, pol in found:
        if len(kept):
            rr = SEED_SEPARATION * np.maximum(r, kept[:, 2])
            if np.any((np.hypot(kept[:, 0] - u, kept[:, 1] - v) < rr) & (kept[:, 3] == pol)):
                continue
        kept = np.vstack([kept, [u, v, r, pol]])
        seeds.append(BlobSeed(np.array([u, v]), r, pol, strength=z))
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
    prof = bilinear(img, pts.reshape(-1, 2)).reshape(n_rays, len(radii))
    g = -np.gradient(prof, axis=1)           # > 0 for a bright blob
    pol = 1.0 if np.sum(np.max(g, axis=1)) >= np.sum(-np.min(g, axis=1)) else -1.0
    gp = g * pol
    k = np.argmax(gp, axis=1)
    strength = gp[np.arange(n_rays), k]
    good = strength > max(QUICK_STEP_NOISE * noise, QUICK_STEP_OF_MEDIAN * np.median(strength))
    edge = uv0 + dirs * radii[k][:, None]
    if good.sum() < min_rays * n_rays:
        return None
    c, r = circle_fit(edge[good])
    for _ in range(2):
        res = np.hypot(*(edge - c).T) - r
        keep = good & (np.abs(res) < max(1.0, QUICK_CIRCLE_TOL * r))
        if keep.sum() < min_rays * n_rays:
            return None
        c, r = circle_fit(edge[keep])
    res = np.hypot(*(edge - c).T) - r
    agree = good & (np.abs(res) < max(1.0, QUICK_CIRCLE_TOL * r))
    step = float(np.median(strength[agree])) * pol * 0.5 * (radii[1] - radii[0]) * 4
    return c, float(r), float(agree.mean()), step


def bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Values of ``img`` (H, W) float32 at the points ``uv`` (n, 2) px, bilinear, replicated border."""
    m = uv.astype(np.float32).reshape(-1, 1, 2)
    return cv2.remap(img, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).ravel()


def circle_fit(p: np.ndarray) -> tuple[np.ndarray, float]:
    """Algebraic (Kasa) circle fit, (n, 2) -> centre, radius."""
    m = p.mean(axis=0)
    q = p - m
    A = np.column_stack([2 * q, np.ones(len(q))])
    b = (q ** 2).sum(axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:2]
    return c + m, float(np.sqrt(max(sol[2] + c @ c, 1e-12)))
