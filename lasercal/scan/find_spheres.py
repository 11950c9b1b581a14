"""Sphere targets in a part: seeds (range-image minima, or normal votes in a cloud), fits and the tests that keep
false spheres out. The fit itself is :func:`lasercal.scan.sphere.fit_sphere`."""

from __future__ import annotations

import numpy as np

from . import planar, sphere
from .context import PartContext
from .detection import DetectOptions, DetectReport, Found, dedupe
from .noise import correct_range_bias


def find_spheres(ctx: PartContext, radius: float, opt: DetectOptions, report: DetectReport) -> list[Found]:
    """Spheres of ``radius`` in one part (local frame); kinds the part cannot show are noted in ``report``."""
    if radius < MIN_RADIUS_SIGMAS * opt.range_sigma_m:
        report.notes.append(
            f"part {ctx.index}: spheres of {2000 * radius:.0f} mm cannot be told from other surfaces at "
            f"{opt.range_sigma_m * 1000:.0f} mm range noise (their radius must be >= {MIN_RADIUS_SIGMAS:g} x the "
            f"noise: spheres of >= {2000 * MIN_RADIUS_SIGMAS * opt.range_sigma_m:.0f} mm, or a scanner of <= "
            f"{1000 * radius / MIN_RADIUS_SIGMAS:.1f} mm noise); none searched for")
        return []
    if ctx.grid is None:
        note = _sampling_note(ctx, radius, opt)
        if note:
            report.notes.append(note)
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
            f = _fit_and_check_sphere(ctx, w, radius, c0, opt, grid=True, report=report)
            if f is not None:
                fits.append(f)
    else:
        if ctx.origin is not None:  # a known (or estimated) station: seeds from the ranges in direction space
            seeds = _station_seeds(ctx, radius)
        else:
            seeds, votes = sphere.sphere_seeds_cloud(ctx.local, radius, ctx.origin, return_votes=True)
            seeds = _concentrated(ctx, seeds, votes, radius)
        tree = ctx.tree()
        neighbourhoods = tree.query_ball_point(seeds, 2.0 * radius) if len(seeds) else []
        for c0, w in zip(seeds, neighbourhoods):
            w = np.asarray(w, dtype=np.int64)
            if len(w) < opt.min_points:
                continue
            f = _fit_and_check_sphere(ctx, w, radius, c0, opt, grid=False, report=report)
            if f is not None:
                fits.append(f)
    return dedupe(fits, radius)


MAX_NOISE_SIGMAS = 3.0
"""A sphere's residuals may be at most this many range sigmas (a sphere fits at the noise level)."""
MAX_SIGMA_FRACTION = 0.2
"""A centre whose sqrt(trace(cov)) exceeds this fraction of the radius is not measured."""
MIN_EDGE_EVIDENCE = 9.0
"""... and better than two planes (an edge or a corner) by this chi-square (3 sigma: a second line of defence behind
the isolation test, which keeps edges out where the station is known; two planes bent over a few scan lines
approximate a small cap)."""
EVIDENCE_POINTS = 512
"""At most this many inliers (strided) enter the sphere-against-plane(s) comparisons."""
EVIDENCE_CLIP_SIGMAS = 2.5
"""In the model comparisons a point costs at most this many sigmas squared (a few points of another surface must
not let a sphere win by bending towards them)."""
MIN_EVIDENCE = 25.0
"""A sphere must explain its points better than a plane by this chi-square (5 sigma): with few points at a noise
near the radius (a LiDAR's 2 cm on a 7 cm sphere) a patch of wall fits a sphere as well as a plane."""
MAX_MEAN_NORMAL = 0.93
"""The inliers' normals must spread: a mean normal longer than this is a cap narrower than ~40 deg (a bump)."""
CAP_MIN_SPREAD_RAD = 0.1
"""The inliers' normals must spread over a cap in both directions, by at least this (6 deg std) ..."""
CAP_MIN_ASPECT = 0.2
"""... and the narrower spread at least this fraction of the wider: the arc of one scan line (a LiDAR ring on the
ground) has normals along a curve, not over a cap."""
MAX_VIOLATION_FRACTION = 0.05
"""At most this fraction (of the supporting points, and at least 2) of beams may pass through the sphere."""
MIN_SUPPORT_FRACTION = 0.5
"""At least this fraction of the beams through the silhouette must end on the sphere."""
SHELL_OUTER = 1.5
"""The 3D isolation test's shell just outside a fitted sphere, where a free sphere has no points but its stand's,
reaches this many radii from its centre (measured: true spheres 0-7 % of their own points there on simulated LiDAR
clouds and TLS scans; box edges on LiDAR 74-250 %, simulated pipes at 4 mm noise 32-48 %, the real pump's 89-102 %;
the limit is MAX_ATTACHED_FRACTION)."""
MIN_SCAN_LINES = 3
"""Unorganised clouds: a sphere's points must lie on at least this many scan lines (rings)."""
EXPECT_RING = (1.3, 2.5)
"""The ring (in angular radii of the sphere) around it where an unorganised cloud's density of directions is
measured for its expected point count."""
MIN_RADIUS_SIGMAS = 10.0
"""A sphere whose radius is below this many range sigmas is not searched for: its cap departs from a plane by about
R / 2 and from the edge of a box by far less, which that noise hides in the tens of points a sparse cloud puts on
it (measured on 32- and 64-beam clouds: at R / sigma = 7.5, 300 mm spheres at 2 cm, box edges beat true spheres on
the two-plane test; at 15 none does)."""


def _sampling_note(ctx, radius: float, opt: DetectOptions) -> str | None:
    """What an unorganised part's sampling lets a sphere of ``radius`` show, in words (or None)."""
    if ctx.origin is None:
        return (f"part {ctx.index}: unorganised, station unknown: no free-space test and no expected point count; "
                f"spheres are kept only where their points cover a cap and beat a plane (give the scan's pose, or "
                f"export it in the scanner's frame)")
    smp = ctx.sampling()
    if smp is None or not np.isfinite(smp.azimuth_step_rad):
        return None
    fine, med, az = smp.finest_line_spacing_rad, smp.median_line_spacing_rad, smp.azimuth_step_rad

    def reach(step):  # the range at which 2 alpha spans MIN_SCAN_LINES steps of ``step``
        return radius / np.sin(min(MIN_SCAN_LINES * step / 2, np.pi / 2))

    r_fine, r_med, r_az = reach(fine), reach(med), reach(az)
    return (f"part {ctx.index}: {'estimated' if ctx.station_estimated else 'known'} station, {smp.n_lines} scan "
            f"lines {np.degrees(fine):.2f}-{np.degrees(smp.line_spacing_rad[-1]):.2f} deg apart (median "
            f"{np.degrees(med):.2f}), azimuth step {np.degrees(az):.3f} deg: spheres of {2000 * radius:.0f} mm show "
            f">= {MIN_SCAN_LINES} scan lines within {min(r_fine, r_az):.1f} m where the lines are densest, "
            f"{min(r_med, r_az):.1f} m at the median spacing; beyond, they are not detectable (they need lines "
            f"<= {np.degrees(2 * np.arcsin(radius / 10.0) / MIN_SCAN_LINES):.2f} deg apart at 10 m)")


SEED_NEIGHBOURS = 8
"""Unorganised clouds seen from a known station: a seed is a point nearer than its this many nearest neighbours in
direction (the front of a sphere is a local minimum of range over its silhouette)."""
SEED_RING = (1.2, 1.6)
"""... whose surroundings between these multiples of the sphere's angular radius are background (farther by more
than R / 2) for at least SEED_BACKGROUND_FRACTION of the points there (or hold none: sky, no return)."""
SEED_BACKGROUND_FRACTION = 0.6
SEED_SEARCH_RING = (1.5, 2.0)
SEED_SEARCH_BACKGROUND = 0.5
"""The seeds' own test is looser (a wider ring, half background): the front point of a noisy sphere may lie half its
angular radius off its centre, and the fitted sphere is tested again with SEED_RING."""
MAX_ATTACHED_FRACTION = 0.25
"""Unorganised clouds: at most this fraction of the returns just outside a fitted sphere's silhouette (SEED_RING) may
lie at its front's range, within R / 2 (the post it stands on, a bracket): more is a surface that goes on past it."""


def _station_seeds(ctx, radius: float) -> np.ndarray:
    """(K, 3) candidate sphere centres (local frame) of an unorganised cloud seen from its station, nearest first
    (see SEED_NEIGHBOURS, SEED_RING): the grid path's range-minimum test, on the directions of the points."""
    s = ctx.scanner_xyz(ctx.local)
    rng = np.linalg.norm(s, axis=1)
    u = s / np.maximum(rng, 1e-9)[:, None]
    tree = ctx.direction_tree()
    k = min(SEED_NEIGHBOURS + 1, ctx.n)
    _, nb = tree.query(u, k=k)
    nb_rng = rng[nb[:, 1:]]
    # nearer than its neighbours; a neighbour nearer by more than R / 2 is an occluder in front, not the sphere
    nb_rng = np.where(nb_rng < (rng - radius / 2)[:, None], np.inf, nb_rng)
    cand = np.flatnonzero(rng <= nb_rng.min(axis=1))
    if len(cand) == 0:
        return np.zeros((0, 3))
    alpha = np.arcsin(np.clip(radius / (rng[cand] + radius), 0, 1))
    lists = tree.query_ball_point(u[cand], 2 * np.sin(SEED_SEARCH_RING[1] * alpha / 2))
    keep = np.zeros(len(cand), dtype=bool)
    for j, (c, a, near) in enumerate(zip(cand, alpha, lists)):
        near = np.asarray(near, dtype=np.int64)
        ang = np.arccos(np.clip(u[near] @ u[c], -1, 1))
        ring = near[ang > SEED_SEARCH_RING[0] * a]
        keep[j] = len(ring) == 0 or np.mean(rng[ring] > rng[c] + radius / 2) >= SEED_SEARCH_BACKGROUND
    cand, alpha = cand[keep], alpha[keep]
    order = np.argsort(rng[cand])
    centres_s = u[cand] * (rng[cand] + radius)[:, None]
    seeds, taken = [], np.zeros(len(cand), dtype=bool)
    for j in order:  # one seed per sphere-sized neighbourhood, nearest first
        if taken[j]:
            continue
        seeds.append(centres_s[j])
        taken |= np.linalg.norm(centres_s - centres_s[j], axis=1) < radius
    seeds_s = np.array(seeds).reshape(-1, 3)
    return ctx.origin + seeds_s @ ctx.R_file_scan.T


_PRECHECK_POINTS = 256
"""Points of a seed's neighbourhood the cheap rejection tests use (a strided subsample)."""
_FIRST_PASS_POINTS = 2048
"""At most this many points (strided) in the first sphere fit, from the guessed centre."""
_FINAL_POINTS = 8192
"""At most this many points (strided) in the final fit: a near sphere holds tens of thousands, and past a few
thousand the centre is bias- not noise-limited (its sigma ~ 2 mm / sqrt(n) is then below 0.03 mm)."""


def _strided(pts: np.ndarray, cap: int) -> np.ndarray:
    return pts if len(pts) <= cap else pts[::-(-len(pts) // cap)]


VOTE_CONCENTRATION = 2.0
"""Voting seeds are kept when their votes are at least this many times what a plane through the same density of
points would put in one vote voxel (a plane's normals vote into a sheet, a sphere's into one point)."""


def _concentrated(ctx, seeds, votes, radius: float) -> np.ndarray:
    """The voting seeds whose votes stand out from what a plane of the local point density gives a voxel
    (VOTE_CONCENTRATION): most seeds of a large cloud are sheets of votes behind walls and floors."""
    if len(seeds) == 0:
        return seeds
    n_near = ctx.tree().query_ball_point(seeds, 2 * radius, return_length=True)
    # points per vote voxel (side R / 3) of a plane: density over the disk of radius 2R times the voxel's face;
    # without a scanner both normal directions vote, so votes count double
    plane_votes = n_near / (np.pi * 4.0) / 9.0 * (1 if ctx.origin is not None else 2)
    return seeds[votes >= VOTE_CONCENTRATION * plane_votes]


def _planar_patch(pts: np.ndarray, opt: DetectOptions) -> bool:
    """True when nearly all of ``pts`` lie on one plane at the noise level: a floor or wall patch, not a sphere
    (a sphere's front within R + 3 cm of its centre departs from any plane by a good fraction of R). One SVD of the
    points (no trimming: a sphere-sized patch of floor is one plane, and the test must be cheap: it sees most
    seeds)."""
    if len(pts) < 5:
        return False
    rel = pts - pts.mean(axis=0)
    n = np.linalg.svd(rel, full_matrices=False)[2][2]
    on_plane = np.abs(rel @ n) < PLANAR_PATCH_SIGMAS * opt.range_sigma_m
    return np.count_nonzero(on_plane) >= PLANAR_PATCH_FRACTION * len(pts)


PLANAR_PATCH_SIGMAS = 3.0
PLANAR_PATCH_FRACTION = 0.85
"""A seed's neighbourhood with this fraction of its points within this many range sigmas of one plane is a patch of
floor or wall."""


def _fit_and_check_sphere(ctx, w, radius, c0, opt: DetectOptions, grid: bool, report: DetectReport) -> Found | None:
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
    failed = _failed_test(ctx, fit, pts, nbhd, radius, opt, grid)
    if failed is not None:
        report.reject("sphere", ctx.index, ctx.to_file(fit.center), *failed)
        return None
    return Found("sphere", fit.center, fit.cov, fit.n_points, fit.rms_m, size_m=2 * radius)


def _failed_test(ctx, fit, pts, nbhd, radius, opt: DetectOptions, grid: bool) -> tuple[str, str] | None:
    """``(test, detail)`` of the first test a fitted sphere fails, or None (module docstring)."""
    if fit.sigma0_m > MAX_NOISE_SIGMAS * opt.range_sigma_m:
        return "noise", (f"residuals at {fit.sigma0_m * 1000:.1f} mm > {MAX_NOISE_SIGMAS:g} x the range sigma "
                         f"{opt.range_sigma_m * 1000:.1f} mm")
    sig = float(np.sqrt(np.trace(fit.cov))) if np.all(np.isfinite(fit.cov)) else float("inf")
    if sig > MAX_SIGMA_FRACTION * radius:
        return "sigma", f"sqrt(trace(cov)) {sig * 1000:.1f} mm > {MAX_SIGMA_FRACTION:g} x the radius"
    inl = pts[fit.inliers]
    # the model comparisons on at most EVIDENCE_POINTS (strided): a true sphere's gain grows with its points, and a
    # few hundred of a dense cap already give thousands
    sub = _strided(inl, EVIDENCE_POINTS)
    sigma = max(fit.sigma0_m, opt.range_sigma_m)
    first = _best_plane(sub, 1.5 * sigma, tries=128)  # shared by both comparisons
    evidence, n_need = _evidence_over_plane(sub, fit.center, radius, sigma, first)
    if evidence < MIN_EVIDENCE:
        return "not a plane", (f"{len(sub)} points fit a plane nearly as well as the sphere (chi-square gain "
                               f"{evidence:.1f} < {MIN_EVIDENCE:g}; "
                               f"at {max(fit.sigma0_m, opt.range_sigma_m) * 1000:.0f} mm "
                               f"noise a {2000 * radius:.0f} mm sphere needs ~{n_need:.0f} points on its cap)")
    edge = _evidence_over_edge(sub, fit.center, radius, sigma, first)
    if edge < MIN_EDGE_EVIDENCE:
        return "not an edge", (f"two planes (an edge, a corner) fit its {len(sub)} points nearly as well as the "
                               f"sphere (chi-square gain {edge:.1f} < {MIN_EDGE_EVIDENCE:g})")
    normals = (inl - fit.center) / radius
    mean_normal = normals.mean(axis=0)
    if np.linalg.norm(mean_normal) > MAX_MEAN_NORMAL:
        return "cap", (f"the points cover a cap narrower than ~40 deg (mean normal {np.linalg.norm(mean_normal):.2f} "
                       f"> {MAX_MEAN_NORMAL}): a bump on a surface")
    spread = _cap_spread(normals, mean_normal)
    if spread[0] < CAP_MIN_SPREAD_RAD or spread[0] < CAP_MIN_ASPECT * spread[1]:
        return "cap", (f"the points lie along a curve, not over a cap (normal spread {np.degrees(spread[0]):.1f} x "
                       f"{np.degrees(spread[1]):.1f} deg; need >= {np.degrees(CAP_MIN_SPREAD_RAD):.0f} deg and "
                       f">= {CAP_MIN_ASPECT:g} of the wider): a scan line's arc is not a sphere")
    # isolation in 3D, on every path: the direction-space test below counts only returns at the front's range, and
    # a face seen obliquely recedes past R / 2 within its ring (a box's edge); a pipe goes on along its axis
    shell = _shell_fraction(nbhd, fit.center, radius, max(fit.sigma0_m, opt.range_sigma_m), len(inl))
    if shell > MAX_ATTACHED_FRACTION:
        return "isolation", (f"{shell:.0%} as many points as the sphere holds lie just outside it (allowed "
                             f"{MAX_ATTACHED_FRACTION:.0%}): a sphere stands free, this surface goes on (an edge, "
                             f"a pipe)")
    if ctx.origin is None:
        return None
    sup = sphere.sphere_support(nbhd, fit.center, radius, ctx.origin, fit.sigma0_m)
    if sup["violations"] > max(2, MAX_VIOLATION_FRACTION * sup["support"]):
        return "free space", (f"{sup['violations']} returns seen through the sphere's silhouette (allowed "
                              f"{max(2, int(MAX_VIOLATION_FRACTION * sup['support']))}): nothing solid is there")
    # most beams through the silhouette end on the sphere (a sphere hidden behind a surface is no target)
    seen = sup["support"] + sup["occluded"] + sup["violations"]
    if sup["support"] < MIN_SUPPORT_FRACTION * seen:
        return "support", f"{sup['support']} of {seen} beams through its silhouette end on it (need half)"
    dist = float(np.linalg.norm(fit.center - ctx.origin))
    alpha = float(np.arcsin(min(radius / dist, 1.0)))
    if grid:
        g = ctx.grid
        s = ctx.scanner_xyz(fit.center[None])[0]
        cos_el = max(np.sqrt(s[0] ** 2 + s[1] ** 2) / dist, 0.05)
        expected = np.pi * alpha ** 2 * (1 - sphere.MIN_COS_INCIDENCE ** 2) / (g["step_row"] * g["step_col"] * cos_el)
    else:
        attached = _attached_fraction(ctx, fit.center, radius, alpha)
        if attached > MAX_ATTACHED_FRACTION:
            return "isolation", (f"{attached:.0%} of the returns just outside its silhouette lie at its front's "
                                 f"range (allowed {MAX_ATTACHED_FRACTION:.0%}): a sphere stands free, this surface "
                                 f"goes on (an edge, a corner)")
        lines = _scan_lines(ctx, pts[fit.inliers], alpha)
        if lines < MIN_SCAN_LINES:
            return "scan lines", (f"its points lie on {lines} scan line(s) (need >= {MIN_SCAN_LINES}): at "
                                  f"{dist:.1f} m the cloud's rings are too far apart to show a sphere of "
                                  f"{2000 * radius:.0f} mm")
        expected = _expected_points(ctx, fit.center, alpha)
    if fit.n_points + sup["occluded"] < opt.min_coverage * expected:
        return "point count", (f"{fit.n_points} points (+{sup['occluded']} hidden) where the sampling there puts "
                               f"{expected:.0f} on a sphere (need {opt.min_coverage:.0%})")
    return None


def _evidence_over_plane(points, center, radius: float, sigma: float, best=None) -> tuple[float, float]:
    """(chi-square gain of the sphere over a plane on ``points``, the points a sphere cap would need for a gain of
    MIN_EVIDENCE). Both models by orthogonal distances at noise ``sigma``; on a uniformly sampled cap a plane
    leaves a residual variance of about R^2 / 18 (the cap's sagitta less its mean and tilt), so the expected gain
    is n R^2 / (18 sigma^2). ``best``: :func:`_best_plane` of the points at a 1.5 sigma gate, when already
    computed."""
    n_need = MIN_EVIDENCE * 18 * sigma ** 2 / radius ** 2
    plane = planar.fit_plane(points, trim_sigmas=1e9, iterations=1) if len(points) >= 5 else None
    if plane is None:
        return 0.0, n_need
    pc, nrm, rms, _ = plane
    c2 = (EVIDENCE_CLIP_SIGMAS * sigma) ** 2
    ssr_plane = float(np.sum(np.minimum(((points - pc) @ nrm) ** 2, c2)))
    if best is None:
        best = _best_plane(points, 1.5 * sigma, tries=128)
    if best is not None:
        ssr_plane = min(ssr_plane, float(np.sum(np.minimum(((points - best[0]) @ best[1]) ** 2, c2))))
    ssr_sphere = float(np.sum(np.minimum((np.linalg.norm(points - center, axis=1) - radius) ** 2, c2)))
    return (ssr_plane - ssr_sphere) / sigma ** 2, n_need


def _best_plane(points, gate: float, tries: int = 64, seed: int = 0):
    """(centroid, normal, inlier mask) of the plane through the most points within ``gate`` (RANSAC over ``tries``
    random triples, refitted on its inliers), or None."""
    n = len(points)
    if n < 3:
        return None
    tri = np.random.default_rng(seed).integers(0, n, (tries, 3))
    a, b, c = points[tri[:, 0]], points[tri[:, 1]], points[tri[:, 2]]
    nrm = np.cross(b - a, c - a)
    norm = np.linalg.norm(nrm, axis=1)
    ok = norm > 1e-12
    if not np.any(ok):
        return None
    nrm, a = nrm[ok] / norm[ok, None], a[ok]
    dist = np.abs(nrm @ points.T - np.einsum("ij,ij->i", a, nrm)[:, None])  # BLAS: 4x the einsum here
    inl = dist[int(np.argmax(np.count_nonzero(dist < gate, axis=1)))] < gate
    if np.count_nonzero(inl) < 3:
        return None
    pc = points[inl].mean(axis=0)
    normal = np.linalg.svd(points[inl] - pc, full_matrices=False)[2][2]
    return pc, normal, np.abs((points - pc) @ normal) < gate


def _evidence_over_edge(points, center, radius: float, sigma: float, first=None) -> float:
    """Chi-square gain of the sphere over the best pair of planes (an edge or a corner of two surfaces: each point
    taken by the nearer plane) on ``points`` at noise ``sigma``. Started from the plane through the most points
    within 1.5 sigma and the best plane of the rest, then refined k-planes style (points to the nearer plane,
    both refitted) a few times. ``first``: that plane (:func:`_best_plane` at 1.5 sigma), when already computed."""
    if first is None:
        first = _best_plane(points, 1.5 * sigma, tries=128)
    if first is None:
        return 0.0
    rest = ~first[2]
    second = _best_plane(points[rest], 1.5 * sigma, tries=128, seed=1) if np.count_nonzero(rest) >= 3 else None
    planes = [first[:2]] + ([second[:2]] if second is not None else [])
    for _ in range(EDGE_REFINE_STEPS):
        d = np.stack([((points - pc) @ n) ** 2 for pc, n in planes])
        owner = np.argmin(d, axis=0)
        refit = []
        for k in range(len(planes)):
            mine = points[owner == k]
            if len(mine) >= 3:
                pc = mine.mean(axis=0)
                refit.append((pc, np.linalg.svd(mine - pc, full_matrices=False)[2][2]))
        planes = refit or planes
    c2 = (EVIDENCE_CLIP_SIGMAS * sigma) ** 2
    ssr_edge = float(np.sum(np.minimum(np.min(np.stack([((points - pc) @ n) ** 2 for pc, n in planes]), axis=0),
                                       c2)))
    ssr_sphere = float(np.sum(np.minimum((np.linalg.norm(points - center, axis=1) - radius) ** 2, c2)))
    return (ssr_edge - ssr_sphere) / sigma ** 2


EDGE_REFINE_STEPS = 5
"""k-planes refinement steps of the two-plane (edge) model."""


def _cap_spread(normals, mean_normal) -> np.ndarray:
    """(2,) standard deviations (radians, smaller first) of unit ``normals`` (N, 3) in the tangent plane of their
    mean direction."""
    m = mean_normal / max(np.linalg.norm(mean_normal), 1e-12)
    t = normals - np.outer(normals @ m, m)
    if len(t) < 3:
        return np.zeros(2)
    w = np.linalg.eigvalsh(np.cov(t.T))
    return np.sqrt(np.clip(w[-2:], 0.0, None))


def _scan_lines(ctx, points, alpha: float) -> int:
    """Distinct scan lines (elevations from the station, in the scanner frame) among ``points``: values more than
    alpha / 6 apart (a sphere crossed by three lines has them at most 2 alpha / 3 apart)."""
    s = ctx.scanner_xyz(points)
    el = np.sort(np.arcsin(np.clip(s[:, 2] / np.maximum(np.linalg.norm(s, axis=1), 1e-9), -1, 1)))
    if len(el) == 0:
        return 0
    return 1 + int(np.count_nonzero(np.diff(el) > alpha / 6))


def _attached_fraction(ctx, center, radius: float, alpha: float) -> float:
    """Fraction of the returns in the ring SEED_RING around a sphere's silhouette that lie at its front's range
    (within R / 2): a surface that goes on past the silhouette (0 when the ring holds none)."""
    tree = ctx.direction_tree()
    s = ctx.scanner_xyz(center[None])[0]
    dist = float(np.linalg.norm(s))
    u = s / dist
    near = np.asarray(tree.query_ball_point(u, 2 * np.sin(SEED_RING[1] * alpha / 2)), dtype=np.int64)
    if len(near) == 0:
        return 0.0
    p = ctx.scanner_xyz(ctx.pts(near))
    rng = np.linalg.norm(p, axis=1)
    ang = np.arccos(np.clip((p / rng[:, None]) @ u, -1, 1))
    ring = ang > SEED_RING[0] * alpha
    if not np.any(ring):
        return 0.0
    return float(np.mean(np.abs(rng[ring] - (dist - radius)) < radius / 2))


def _shell_fraction(points, center, radius: float, sigma: float, n_on: int) -> float:
    """Points between R + 3 sigma and 1.5 R from the centre (3D, independent of the station and of the viewing
    angle), over the points on the sphere: a free sphere has none there but its stand's; a surface that goes on past
    it (an edge of a box, a pipe along its axis) has."""
    d = np.linalg.norm(points - center, axis=1)
    n_shell = int(np.count_nonzero((d > radius + 3 * sigma) & (d < SHELL_OUTER * radius)))
    return n_shell / max(n_on, 1)


def _expected_points(ctx, center, alpha: float) -> float:
    """Points a sphere of angular radius ``alpha`` at ``center`` should show, from the density of directions of the
    cloud in the ring between 1.3 and 2.5 alpha around it (sky there lowers it: lenient, never strict)."""
    tree = ctx.direction_tree()
    u = ctx.scanner_xyz(center[None])[0]
    u = u / np.linalg.norm(u)

    def chord(a):
        return 2 * np.sin(a / 2)

    outer = len(tree.query_ball_point(u, chord(EXPECT_RING[1] * alpha)))
    inner = len(tree.query_ball_point(u, chord(EXPECT_RING[0] * alpha)))
    ring_area = EXPECT_RING[1] ** 2 - EXPECT_RING[0] ** 2
    return (outer - inner) / ring_area * (1 - sphere.MIN_COS_INCIDENCE ** 2)
