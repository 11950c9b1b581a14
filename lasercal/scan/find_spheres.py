"""Sphere targets in a part: seeds (range-image minima, or normal votes in a cloud), fits and the tests that keep
false spheres out. The fit itself is :func:`lasercal.scan.sphere.fit_sphere`."""

from __future__ import annotations

import numpy as np

from . import planar, sphere
from .context import PartContext
from .detection import DetectOptions, DetectReport, Found, dedupe
from .noise import correct_range_bias


def find_spheres(ctx: PartContext, radius: float, opt: DetectOptions, report: DetectReport) -> list[Found]:
    fits = []
    if ctx.grid is not None:
        g = ctx.grid

        def cos_el_of(ri, ci):
            return ctx.cos_el(g["idx"][ri, ci])

        seeds = sphere.sphere_seeds_grid(g["range"], cos_el_of, g["step_row"], g["step_col"], radius)
        for ri, ci in seeds:
            k = g["idx"][ri, ci]
            p = ctx.pts(k)
            u = (p - ctx.origin) / np.linalg.norm(p - ctx.origin)
            d = float(g["range"][ri, ci])
            c0 = ctx.origin + u * (d + radius)
            alpha = np.arcsin(min(radius / (d + radius), 1.0))
            cos_el = max(ctx.cos_el(k)[0], 0.05)
            w = ctx.window(ri, ci, 1.7 * alpha / g["step_row"], 1.7 * alpha / (g["step_col"] * cos_el))
            f = _fit_and_check_sphere(ctx, w, radius, c0, opt, grid=True)
            if f is not None:
                fits.append(f)
    else:
        seeds = sphere.sphere_seeds_cloud(ctx.local, radius, ctx.origin)
        tree = ctx.tree()
        for c0 in seeds:
            w = np.asarray(tree.query_ball_point(c0, 2.0 * radius), dtype=np.int64)
            if len(w) < opt.min_points:
                continue
            f = _fit_and_check_sphere(ctx, w, radius, c0, opt, grid=False)
            if f is not None:
                fits.append(f)
    return dedupe(fits, radius)


_PRECHECK_POINTS = 256
"""Points of a seed's neighbourhood the cheap rejection tests use (a strided subsample)."""
_FIRST_PASS_POINTS = 2048
"""At most this many points (strided) in the first sphere fit, from the guessed centre."""
_FINAL_POINTS = 8192
"""At most this many points (strided) in the final fit: a near sphere holds tens of thousands, and past a few
thousand the centre is bias- not noise-limited (its sigma ~ 2 mm / sqrt(n) is then below 0.03 mm)."""


def _strided(pts: np.ndarray, cap: int) -> np.ndarray:
    return pts if len(pts) <= cap else pts[::-(-len(pts) // cap)]


def _planar_patch(pts: np.ndarray, opt: DetectOptions) -> bool:
    """True when nearly all of ``pts`` lie on one plane at the noise level: a floor or wall patch, not a sphere
    (a sphere's front within R + 3 cm of its centre departs from any plane by a good fraction of R)."""
    plane = planar.fit_plane(pts)
    if plane is None:
        return False
    _, _, rms, inl = plane
    return rms < 3 * opt.range_sigma_m and np.count_nonzero(inl) >= 0.85 * len(pts)


def _fit_and_check_sphere(ctx, w, radius, c0, opt: DetectOptions, grid: bool) -> Found | None:
    """Fit a sphere of ``radius`` near ``c0`` to the points ``w`` (indices) and run the tests that keep false
    spheres out; the _Found, or None."""
    noise = opt.noise
    inten = ctx.intensity[w] if ctx.intensity is not None else None
    nbhd = correct_range_bias(noise, ctx.pts(w), ctx.origin, inten)
    near = np.linalg.norm(nbhd - c0, axis=1) < radius + 0.03
    pts = nbhd[near]
    pts_i = inten[near] if inten is not None else None
    if len(pts) < opt.min_points:
        return None
    # cheap rejections on a subsample before any fit on all points: most seeds are noise minima of the floor
    if len(pts) > _PRECHECK_POINTS:
        sub = _strided(pts, _PRECHECK_POINTS)
        if _planar_patch(sub, opt):
            return None
        quick = sphere.fit_sphere(sub, radius, c0, ctx.origin, noise=noise,
                                  intensity=_strided(pts_i, _PRECHECK_POINTS) if pts_i is not None else None,
                                  gate_m=radius / 3, max_outer=3)
        if quick is None or quick.sigma0_m > 4 * opt.range_sigma_m or np.linalg.norm(quick.center - c0) > radius:
            return None
        c0_fit = quick.center
    else:
        c0_fit = c0
    fit = sphere.fit_sphere(_strided(pts, _FIRST_PASS_POINTS), radius, c0_fit, ctx.origin, noise=noise,
                            intensity=_strided(pts_i, _FIRST_PASS_POINTS) if pts_i is not None else None,
                            gate_m=radius / 3)
    if fit is None or not fit.converged and np.linalg.norm(fit.center - c0) > radius:
        return None
    # second pass around the fitted centre (the first window was centred on a guess)
    shell = np.abs(np.linalg.norm(nbhd - fit.center, axis=1) - radius) < 0.02
    pts = _strided(nbhd[shell], _FINAL_POINTS)
    pts_i = _strided(inten[shell], _FINAL_POINTS) if inten is not None else None
    if len(pts) < opt.min_points:
        return None
    fit = sphere.fit_sphere(pts, radius, fit.center, ctx.origin, noise=noise, intensity=pts_i, gate_m=0.01)
    if fit is None or fit.n_points < opt.min_points or np.linalg.norm(fit.center - c0) > radius:
        return None
    if fit.sigma0_m > 3 * opt.range_sigma_m:
        return None
    if not np.all(np.isfinite(fit.cov)) or np.sqrt(np.trace(fit.cov)) > radius / 5:
        return None
    if ctx.origin is not None:
        sup = sphere.sphere_support(nbhd, fit.center, radius, ctx.origin, fit.sigma0_m)
        if sup["violations"] > max(2, 0.05 * sup["support"]):
            return None
        # most beams through the silhouette end on the sphere (a sphere hidden behind a surface is no target)
        if sup["support"] < 0.5 * (sup["support"] + sup["occluded"] + sup["violations"]):
            return None
        if grid:
            g = ctx.grid
            dist = np.linalg.norm(fit.center - ctx.origin)
            alpha = np.arcsin(min(radius / dist, 1.0))
            s = ctx.scanner_xyz(fit.center[None])[0]
            cos_el = max(np.sqrt(s[0] ** 2 + s[1] ** 2) / dist, 0.05)
            expected = np.pi * alpha ** 2 * (1 - sphere.MIN_COS_INCIDENCE ** 2) / (g["step_row"] * g["step_col"]
                                                                                     * cos_el)
            if fit.n_points + sup["occluded"] < opt.min_coverage * expected:
                return None
    normals = (pts[fit.inliers] - fit.center) / radius
    if np.linalg.norm(normals.mean(axis=0)) > 0.93:  # a cap narrower than ~40 deg: a bump on a surface
        return None
    return Found("sphere", fit.center, fit.cov, fit.n_points, fit.rms_m)
