"""Flat targets in a part: two-by-two checkerboard quadrant targets and disks.

Candidates come from intensity regions (:mod:`lasercal.scan.context`: edge-free connected pixels of the grid, or
components of a k-nearest-neighbour graph), the fits from :mod:`lasercal.scan.planar`.

Quadrant targets. A printed two-by-two target shows two dark squares of side a = size / 2 touching at a corner
(its bright squares usually merge with the white board around). Candidate centres:

- PAIRS of dark squares a diagonal apart (sqrt(2) a, from their own measured sizes, so that a target whose size
  differs from the given one within ``DetectOptions.size_ratio`` is found as well), coplanar and alike;
- CORNERS of a dark square without a partner (the other one hidden by an occluder, cut up by dropouts, or merged
  with a dark background): the corners of its minimum-area rectangle on its plane. A square seen obliquely is
  still a square on its own plane.

Each candidate must pass a cheap sector test (dark along its diagonal, bright across) before the saddle fit, and
the fit must pass the tests below; every candidate that fails says which test and with which numbers
(:class:`lasercal.scan.detection.DetectReport`).

Disks: regions of the disk's size and shape; a fit with the radius free must find the given radius, then a fit with
it fixed gives the centre; the board around must be uniform.
"""

from __future__ import annotations

import numpy as np

from . import planar
from .context import PartContext, _grid_region_points, _intensity_regions, _neighbourhood, _pairs_within
from .detection import DetectOptions, DetectReport, Found, dedupe
from .noise import correct_range_bias

# --- thresholds ----------------------------------------------------------------------------------------------------

SQUARE_STD_TOL = 0.4
"""Relative tolerance on a square region's in-plane std (edge pixels are left out of regions, so cores come out a
little small; planar.blob_kind)."""
FLAT_STD_MAX_M = 0.008
"""A region whose points depart from their plane by more than this (std) is not a printed target."""
SQUARE_MIN_ASPECT = 0.45
"""Smallest ratio of a dark square region's two in-plane stds: a square half hidden by an occluder is a 2:1
rectangle (0.5), less a margin for the sampling."""
PAIR_SIZE_RATIO_MAX = 1.5
"""Two dark squares of one target have the same size: the larger may be at most this times the other (one may be
partly hidden)."""
PAIR_DIAGONAL_RANGE = (0.7, 1.3)
"""The distance of two dark squares' centroids, over the diagonal sqrt(2) a expected from their sizes."""
PAIR_MIN_NORMAL_COS = 0.95
"""The two dark squares of a target lie on one plane: their normals within 18 deg ..."""
PAIR_MAX_OUT_OF_PLANE = 0.2
"""... and the line between them in that plane (its component along the normal below this fraction of it)."""
PAIR_INTENSITY_RATIO = (0.6, 1.6)
"""The two dark squares of a target are printed alike: their mean intensities within this ratio."""
RECT_GROW_SPACINGS = 1.0
"""A region is the edge-free core of a square, one pixel in from each edge: its rectangle is grown by this many
spacings on each side to put the corners back."""
QUADRANT_REACH = 0.75
"""A quadrant target's neighbourhood: points within this many sides of the centre (the print and the board around
it, whose edge measures the size)."""
DISK_REACH = 1.0
"""A disk's neighbourhood: points within this many diameters of its centre (the disk and its board)."""
QUADRANT_AGREEMENT_MIN = 0.75
"""Cheap sector test: in every sector around a candidate that holds points, at least this fraction must be dark
along its diagonal and bright across it. Two dark blobs that happen to sit a diagonal apart fail it, and so does
the corner of a lone dark blob with bright board beyond; a true target agrees on ~all."""
SECTOR_RADII = (0.05, 0.4)
"""The sector test uses points between these fractions of the size from the candidate centre ..."""
SECTOR_MARGIN = 0.05
"""... and off the 45-deg lines between sectors by more than this fraction of the size (blurred edges)."""
SECTOR_PLANE_GATE_M = 0.01
"""The sector test keeps the points within this distance (or 4 out-of-plane stds of the candidate's region) of the
region's plane (an occluder in front, the post, the background are off it)."""
SECTOR_MIN_POINTS = 8
"""A sector with fewer points than this is taken as hidden (by an occluder, by dropouts) rather than tested on its
own (its points still count in the pooled agreement)."""
MIN_QUADRANTS = 3
"""A quadrant target's fit needs this many quadrants with points: one may be hidden by an occluder (the centre is
then still fixed by two edges; its covariance says how well)."""
MIN_SECTORS = 2
"""The sector test needs this many sectors with enough points, a dark and a bright one among them (two may be hidden
but for a strip next to the centre)."""
MAX_CENTRE_SHIFT = 0.25
"""A fit may move the centre by at most this fraction of the size from its candidate."""
MAX_SIGMA_FRACTION = 0.1
"""A centre whose sqrt(trace(cov)) exceeds this fraction of the size is not measured (degenerate, far too few or
too mixed points)."""
PLANE_RMS_MAX_SIGMAS = 4.0
"""The target plane's RMS may be at most this many range sigmas (a printed target is flat)."""
CONTRAST_MIN_NOISE = 4.0
"""The fitted intensity contrast must exceed this many RMS intensity residuals (else texture, not a print)."""
DISK_RADIUS_TOL = 0.06
"""A disk's radius fitted free must be within this fraction of the given one."""
DISK_BOARD_UNIFORMITY = 0.15
"""The board around a disk is uniform: its intensity spread, and the fit's RMS, below this fraction of the
contrast (a quadrant of a checkerboard, the other pattern of the same size, is not)."""
UNKNOWN_INCIDENCE_DEG = 45.0
"""Where the scanner position is unknown, targets are taken as seen at this incidence (CONVENTIONS.md's limit for
setting them up) when their point spacing along the tilted axis is estimated."""
MIN_NEIGHBOURHOOD_POINTS = 16
"""Fewer points than this around a candidate and it is not fitted."""


# --- entry point ---------------------------------------------------------------------------------------------------

def find_flat(ctx: PartContext, kind: str, size: float, opt: DetectOptions, report: DetectReport) -> list[Found]:
    """Checkerboard quadrant targets of side ``size`` or disks of diameter ``size`` in one part (local frame)."""
    if ctx.intensity is None:
        report.notes.append(f"part {ctx.index}: no intensity, so no {kind} target can be found (they are found by "
                            f"their printed pattern); export the scan with intensity")
        return []
    ratio = opt.size_ratio if kind == "checkerboard" else 1.0
    if kind == "checkerboard":
        std_hi = (size / 2 * ratio) / np.sqrt(12)
    else:
        std_hi = (size / 2) / 2
    # a quadrant may be cut by an occluder (a post in front): its fragments are kept so that a lone dark quadrant's
    # corners can still be tried
    keep_count = 1 if kind == "checkerboard" else opt.min_quadrant_points
    if ctx.grid is not None:
        labels, sel, pix_rc, n_labels, spacing_of = _grid_region_points(ctx, std_hi, keep_count)
    else:
        all_labels, n_labels, spacing_of = _intensity_regions(ctx, size)
        sel = np.flatnonzero(all_labels > 0)
        labels, pix_rc = all_labels[sel], None
    if n_labels == 0:
        return []
    regions = _Regions(ctx, labels, sel, pix_rc, n_labels, spacing_of, opt)
    if kind == "checkerboard":
        candidates = _quadrant_candidates(regions, size, ratio, opt, report)
    else:
        candidates = _disk_candidates(regions, size, opt, report)
    found = []
    areas: dict[int, tuple] = {}  # the corners of one region share one neighbourhood gather
    for cand in candidates:
        area = None
        if cand.group is not None:
            if cand.group not in areas:
                areas[cand.group] = _gather(ctx, cand.group_center, cand.group_reach, cand.pix, opt)
            area = areas[cand.group]
        f = _fit_candidate(ctx, kind, size, cand, spacing_of(cand.center), opt, report, area)
        if f is not None:
            found.append(f)
    return dedupe(found, size / 4)


def _gather(ctx: PartContext, center, reach: float, pix, opt: DetectOptions):
    """(indices, points corrected for the dark range bias, intensities) within ``reach`` of ``center``."""
    w = _neighbourhood(ctx, center, reach, pix)
    inten = ctx.intensity[w].astype(np.float64)
    return w, correct_range_bias(opt.noise, ctx.pts(w), ctx.origin, inten), inten


class _Candidate:
    """A candidate centre (local frame), its dark diagonal (checkerboards), grid pixel, estimated size, and the
    normal of the region(s) it came from."""

    __slots__ = ("center", "diagonal", "pix", "size", "source", "normal", "group", "group_center", "group_reach")

    def __init__(self, center, diagonal, pix, size, source, normal=None, group=None, group_center=None,
                 group_reach=0.0):
        self.center, self.diagonal, self.pix, self.size, self.source = center, diagonal, pix, size, source
        self.normal = normal
        self.group, self.group_center, self.group_reach = group, group_center, group_reach


class _Regions:
    """Moments of a part's intensity regions (index = label; 0 is no region)."""

    def __init__(self, ctx, labels, sel, pix_rc, n_labels, spacing_of, opt: DetectOptions):
        self.ctx, self.labels, self.sel = ctx, labels, sel
        self.count, self.mean, self.eigval, self.eigvec = planar.region_stats(labels, ctx.pts(sel), n_labels)
        safe = np.maximum(self.count, 1)
        self.intensity = np.bincount(labels, weights=ctx.intensity[sel], minlength=n_labels + 1) / safe
        if pix_rc is not None:
            self.pix = np.column_stack([np.bincount(labels, weights=pix_rc[:, a], minlength=n_labels + 1)
                                        for a in range(2)]) / safe[:, None]
        else:
            self.pix = np.zeros((n_labels + 1, 2))
        self.normal = self.eigvec[:, :, 0]
        self.std = np.sqrt(self.eigval)  # ascending: out of plane, narrow, wide
        # the point spacing at each region along its tilted axis: the coarser it is, the more of a small target
        # the edge pixels take (planar.sampled_min_std)
        self.h_tilt = _region_spacing(ctx, self.mean, self.normal, spacing_of, opt.max_incidence_deg)

    def points_of(self, label_ids) -> dict[int, np.ndarray]:
        """Point indices of the regions ``label_ids``."""
        want = np.isin(self.labels, label_ids)
        lab, idx = self.labels[want], self.sel[want]
        order = np.argsort(lab, kind="stable")
        lab, idx = lab[order], idx[order]
        cuts = np.flatnonzero(np.diff(lab)) + 1
        return {int(g[0]): i for g, i in zip(np.split(lab, cuts), np.split(idx, cuts)) if len(g)}


# --- candidates ----------------------------------------------------------------------------------------------------

def _quadrant_candidates(reg: _Regions, size: float, ratio: float, opt: DetectOptions,
                         report: DetectReport) -> list[_Candidate]:
    """Candidate centres of quadrant targets: pairs of dark squares a diagonal apart, and corners of lone ones."""
    s = reg.std
    # a square's side from its wide std (also for a half-hidden square): a region is the edge-free core, one
    # spacing in from each edge, and a core of m samples h apart has std ~ m h / sqrt(12)
    a_est = np.sqrt(12) * s[:, 2] + 2 * RECT_GROW_SPACINGS * reg.h_tilt
    a_lo, a_hi = size / 2 / ratio, size / 2 * ratio
    lo = np.minimum(a_lo / np.sqrt(12) * (1 - SQUARE_STD_TOL), planar.sampled_min_std("square", a_lo, reg.h_tilt))
    hi = a_hi / np.sqrt(12) * (1 + SQUARE_STD_TOL / 2)
    slack = 0.25 * reg.h_tilt
    square = ((s[:, 0] < FLAT_STD_MAX_M) & (s[:, 2] > lo) & (s[:, 2] < hi)
              & (s[:, 1] > SQUARE_MIN_ASPECT * s[:, 2] - slack)
              & (reg.count >= opt.min_quadrant_points)
              & (np.maximum(a_est, size / 2) / reg.h_tilt >= opt.min_quadrant_spacings))
    square[0] = False
    square &= _incidence_ok(reg, square, "checkerboard", opt, report)
    ids = np.flatnonzero(square)
    out, paired = [], set()
    diag_max = PAIR_DIAGONAL_RANGE[1] * np.sqrt(2) * a_hi
    for a, b in _pairs_within(reg.mean[ids], diag_max, ids):
        big, small = max(a_est[a], a_est[b]), min(a_est[a], a_est[b])
        if big > PAIR_SIZE_RATIO_MAX * small:
            continue
        side = big  # the larger of the two: the other may be partly hidden
        dvec = reg.mean[b] - reg.mean[a]
        dist = np.linalg.norm(dvec)
        if not PAIR_DIAGONAL_RANGE[0] * np.sqrt(2) * side < dist < PAIR_DIAGONAL_RANGE[1] * np.sqrt(2) * side:
            continue
        if abs(reg.normal[a] @ reg.normal[b]) < PAIR_MIN_NORMAL_COS:
            continue
        if abs(dvec @ reg.normal[a]) > PAIR_MAX_OUT_OF_PLANE * dist:
            continue
        ratio = (reg.intensity[a] + 1e-6) / (reg.intensity[b] + 1e-6)
        if not PAIR_INTENSITY_RATIO[0] < ratio < PAIR_INTENSITY_RATIO[1]:
            continue
        out.append(_Candidate((reg.mean[a] + reg.mean[b]) / 2, dvec / dist, (reg.pix[a] + reg.pix[b]) / 2,
                              float(np.clip(dist * np.sqrt(2), 2 * a_lo, 2 * a_hi)), "pair",
                              (reg.normal[a], max(reg.std[a, 0], reg.std[b, 0]))))
        paired.update((a, b))
    # a lone square gives corners only when it is a whole quadrant's worth of points (4 spacings a side): the tiny
    # cores a coarse or grazing sampling leaves are paired or nothing
    lone = [i for i in ids.tolist() if i not in paired and reg.count[i] >= opt.min_quadrant_spacings ** 2]
    if lone:
        pts_of = reg.points_of(lone)
        for i in lone:
            guess = float(np.clip(2 * a_est[i], 2 * a_lo, 2 * a_hi))
            corners = _square_corners(reg.ctx.pts(pts_of[i]), reg.mean[i], reg.eigvec[i],
                                      RECT_GROW_SPACINGS * reg.h_tilt[i])
            reach = max((np.linalg.norm(c - reg.mean[i]) for c, _ in corners), default=0.0) + QUADRANT_REACH * guess
            for corner, diagonal in corners:
                out.append(_Candidate(corner, diagonal, reg.pix[i], guess, "corner", (reg.normal[i], reg.std[i, 0]),
                                      group=i, group_center=reg.mean[i], group_reach=reach))
    return out


INCIDENCE_MARGIN_DEG = 5.0
"""Regions seen more obliquely than max_incidence_deg plus this margin are no candidates (the floor, far off: its
rows split into square fragments at grazing incidence); the fit's own incidence test decides near the limit."""


def _incidence_ok(reg: "_Regions", keep, kind: str, opt: DetectOptions, report: DetectReport) -> np.ndarray:
    """(L,) bool: regions seen within the incidence limit (and margin); the others among ``keep`` are reported."""
    inc = _region_incidence_deg(reg)
    ok = inc <= opt.max_incidence_deg + INCIDENCE_MARGIN_DEG
    # reported for regions of a quadrant's worth of points (the fragments of a floor at grazing incidence are many)
    for i in np.flatnonzero(keep & ~ok & (reg.count >= opt.min_quadrant_spacings ** 2)):
        report.reject(kind, reg.ctx.index, reg.ctx.to_file(reg.mean[i]), "incidence",
                      f"a region of the target's size seen at {inc[i]:.1f} deg > {opt.max_incidence_deg:g} deg "
                      f"(max_incidence_deg) + {INCIDENCE_MARGIN_DEG:g}")
    return ok


def _region_incidence_deg(reg: "_Regions") -> np.ndarray:
    """(L,) incidence of each region's plane (0 when the station is unknown)."""
    if reg.ctx.origin is None:
        return np.zeros(len(reg.mean))
    ray = reg.mean - reg.ctx.origin
    cos = np.abs(np.einsum("ij,ij->i", ray, reg.normal)) / np.maximum(np.linalg.norm(ray, axis=1), 1e-9)
    return np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))


def _square_corners(points, mean, eigvec, grow_m: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """The corners of the minimum-area rectangle of a region's points on its plane (grown by ``grow_m`` a side),
    each with the unit direction from it into the region: ``[(corner (3,), diagonal (3,))]``."""
    import cv2

    e_wide, e_narrow = eigvec[:, 2], eigvec[:, 1]
    rel = points - mean
    uv = np.column_stack([rel @ e_wide, rel @ e_narrow]).astype(np.float32)
    if len(uv) < 3:
        return []
    (cu, cv), (w, h), angle = cv2.minAreaRect(uv)
    box = cv2.boxPoints(((cu, cv), (w + 2 * grow_m, h + 2 * grow_m), angle))
    out = []
    for u, v in box:
        corner = mean + u * e_wide + v * e_narrow
        inward = mean + cu * e_wide + cv * e_narrow - corner
        norm = np.linalg.norm(inward)
        if norm > 0:
            out.append((corner, inward / norm))
    return out


def _disk_candidates(reg: _Regions, size: float, opt: DetectOptions, report: DetectReport) -> list[_Candidate]:
    expected_std = (size / 2) / 2
    resolved = size / reg.h_tilt >= opt.min_disk_spacings
    blob = planar.blob_kind(reg.eigval, expected_std,
                            sampled_min_std_m=planar.sampled_min_std("disk", size, reg.h_tilt),
                            spacing_m=reg.h_tilt) & (reg.count >= opt.min_quadrant_points) & resolved
    blob[0] = False
    blob &= _incidence_ok(reg, blob, "circle", opt, report)
    return [_Candidate(reg.mean[i], None, reg.pix[i], size, "region") for i in np.flatnonzero(blob)]


# --- fit and tests -------------------------------------------------------------------------------------------------

def _fit_candidate(ctx: PartContext, kind: str, size: float, cand: _Candidate, spacing: float, opt: DetectOptions,
                   report: DetectReport, area=None) -> Found | None:
    """Fit one candidate and test it; a Found, or None with the failed test in ``report``. ``area``: a gathered
    neighbourhood (:func:`_gather`) that holds the candidate's."""
    noise = opt.noise

    def reject(test, detail, center=cand.center):
        report.reject(kind, ctx.index, ctx.to_file(center), test, detail)
        return None

    guess = cand.size
    reach = (QUADRANT_REACH if kind == "checkerboard" else DISK_REACH) * guess
    if area is None:
        w, pts, inten = _gather(ctx, cand.center, reach, cand.pix, opt)
    else:
        near = np.einsum("ij,ij->i", area[1] - cand.center, area[1] - cand.center) < reach * reach
        w, pts, inten = area[0][near], area[1][near], area[2][near]
    if len(w) < MIN_NEIGHBOURHOOD_POINTS:
        return reject("points", f"{len(w)} points within {reach * 1000:.0f} mm (need >= {MIN_NEIGHBOURHOOD_POINTS})")
    if kind == "checkerboard":
        agree, sectors = _sector_agreement(pts, inten, cand.center, cand.diagonal, guess, cand.normal)
        if sectors < MIN_SECTORS or agree < QUADRANT_AGREEMENT_MIN:
            return reject("quadrant pattern", f"{sectors} of 4 sectors around it hold >= {SECTOR_MIN_POINTS} points, "
                                              f"the worst matches the pattern at {agree:.0%} (need >= {MIN_SECTORS} "
                                              f"sectors, a dark and a bright one, each and all together >= "
                                              f"{QUADRANT_AGREEMENT_MIN:.0%} dark along the diagonal, bright across)")
        f = planar.fit_checkerboard(pts, inten, guess, cand.center, ctx.origin, cand.diagonal, spacing, noise)
        if isinstance(f, planar.FlatFit) and np.isfinite(f.size_m) and abs(f.size_m / guess - 1) > 0.15:
            # the first fit's disk was sized on a guess: fit again on the measured side
            refit = planar.fit_checkerboard(pts, inten, f.size_m, f.center, ctx.origin, cand.diagonal, spacing, noise)
            if isinstance(refit, planar.FlatFit):
                f = refit
    else:
        free = planar.fit_disk(pts, inten, size, cand.center, ctx.origin, spacing, noise, fit_radius=True)
        if isinstance(free, planar.FitFailure):
            return reject(free.test, free.detail)
        if abs(free.size_m / size - 1) > DISK_RADIUS_TOL:
            return reject("size", f"fitted diameter {free.size_m * 1000:.1f} mm, given {size * 1000:.1f} mm "
                                  f"(within {DISK_RADIUS_TOL:.0%})", free.center)
        f = planar.fit_disk(pts, inten, size, free.center, ctx.origin, spacing, noise)
        if isinstance(f, planar.FlatFit):
            f = planar.FlatFit(**{**f.__dict__, "size_m": free.size_m})
    if isinstance(f, planar.FitFailure):
        return reject(f.test, f.detail)
    failed = _failed_test(f, kind, cand.center, size, opt)
    if failed is not None:
        return reject(*failed, f.center)
    return Found(kind, f.center, f.cov, f.n_points, f.rms_m, f.normal, size_m=f.size_m, incidence_deg=f.incidence_deg)


def _failed_test(f: planar.FlatFit, kind: str, c0, size: float, opt: DetectOptions) -> tuple[str, str] | None:
    """``(test, detail)`` of the first test a fitted flat target fails, or None."""
    sig = float(np.sqrt(np.trace(f.cov))) if np.all(np.isfinite(f.cov)) else float("inf")
    if not sig <= MAX_SIGMA_FRACTION * size:
        return "sigma", f"sqrt(trace(cov)) {sig * 1000:.1f} mm > {MAX_SIGMA_FRACTION:.0%} of the size"
    shift = float(np.linalg.norm(f.center - c0))
    if shift > MAX_CENTRE_SHIFT * size:
        return "centre shift", f"the fit moved {shift * 1000:.0f} mm from its candidate (> {MAX_CENTRE_SHIFT} size)"
    if f.rms_m > PLANE_RMS_MAX_SIGMAS * opt.range_sigma_m:
        return "plane rms", (f"plane RMS {f.rms_m * 1000:.2f} mm > {PLANE_RMS_MAX_SIGMAS:g} x the range sigma "
                             f"{opt.range_sigma_m * 1000:.2f} mm")
    if np.isfinite(f.incidence_deg) and f.incidence_deg > opt.max_incidence_deg:
        return "incidence", f"{f.incidence_deg:.1f} deg > {opt.max_incidence_deg:g} deg (max_incidence_deg)"
    if not f.contrast > CONTRAST_MIN_NOISE * f.rms_intensity:
        return "contrast", (f"intensity contrast {f.contrast:.3f} <= {CONTRAST_MIN_NOISE:g} x the fit's RMS "
                            f"{f.rms_intensity:.3f}")
    if kind == "checkerboard":
        if not f.quadrant_agreement >= QUADRANT_AGREEMENT_MIN:
            return "quadrant pattern", (f"after the fit, only {f.quadrant_agreement:.0%} of one quadrant's points "
                                        f"are on the side the saddle gives them (need >= "
                                        f"{QUADRANT_AGREEMENT_MIN:.0%}): not four alternating quadrants")
        with_points = sum(c >= opt.min_quadrant_points for c in f.quadrant_counts)
        if with_points < MIN_QUADRANTS:
            return "quadrant points", (f"points per quadrant {list(f.quadrant_counts)}: {with_points} quadrants "
                                       f"with >= {opt.min_quadrant_points} (need {MIN_QUADRANTS})")
        if np.isfinite(f.size_m) and not 1 / opt.size_ratio <= f.size_m / size <= opt.size_ratio:
            return "size", (f"fitted side {f.size_m * 1000:.0f} mm is {f.size_m / size:.2f} x the given "
                            f"{size * 1000:.0f} mm (accepted {1 / opt.size_ratio:.2f}-{opt.size_ratio:.2f}, "
                            f"DetectOptions.size_ratio)")
        return None
    if f.quadrant_counts[0] < 4 * opt.min_quadrant_points:
        return "disk points", f"{f.quadrant_counts[0]} points inside the disk (need >= {4 * opt.min_quadrant_points})"
    if not f.background_spread < DISK_BOARD_UNIFORMITY * f.contrast:
        return "board", (f"intensity spread of the board around it {f.background_spread:.3f} >= "
                         f"{DISK_BOARD_UNIFORMITY:.0%} of the contrast {f.contrast:.3f}")
    if not f.rms_intensity < DISK_BOARD_UNIFORMITY * f.contrast:
        return "edge fit", (f"the edge model's RMS {f.rms_intensity:.3f} >= {DISK_BOARD_UNIFORMITY:.0%} of the "
                            f"contrast {f.contrast:.3f}")
    return None


def _sector_agreement(pts, intensity, c0, diag0, size: float, normal=None) -> tuple[float, int]:
    # normal: (unit normal, out-of-plane std) of the candidate's region, or None (fit a plane here)
    """How well the points around ``c0`` match a quadrant pattern whose dark diagonal is ``diag0``.

    The points on the plane around ``c0`` (an occluder in front is left out), between SECTOR_RADII of the size and
    off the sector boundaries, are split at their median intensity; in each of the four sectors (two along the
    diagonal, dark; two across, bright) the fraction that matches its sector is counted. Returns the smallest
    fraction over the sectors that hold points, and how many sectors hold points (a sector hidden by an occluder
    holds none, a strip of one near the centre too few to be tested on its own: it counts in the pooled fraction).
    (0, 0) when fewer than 8 points qualify."""
    rel_all = pts - c0
    if normal is not None:  # the candidate's own region gives the plane (cheap: most candidates fail here)
        n = np.asarray(normal[0], dtype=np.float64)
        n = n / np.linalg.norm(n)
        on = np.abs(rel_all @ n) < max(SECTOR_PLANE_GATE_M, 4 * float(normal[1]))
    else:
        dist = np.sqrt(np.einsum("ij,ij->i", rel_all, rel_all))
        near = dist < planar.CORE_RADIUS_FRACTION * size  # the centre's surroundings: mostly the target itself
        plane = planar.fit_plane(pts[near]) if np.count_nonzero(near) >= 8 else None
        if plane is None:
            return 0.0, 0
        pc, n, rms, _ = plane
        on = np.abs((pts - pc) @ n) < max(5 * rms, planar.PLANE_GATE_M)  # not an occluder in front
    rel = rel_all[on]
    d = diag0 - (diag0 @ n) * n
    d /= np.linalg.norm(d)
    e = np.cross(n, d)
    x, y = rel @ d, rel @ e
    r = np.hypot(x, y)
    use = ((r > SECTOR_RADII[0] * size) & (r < SECTOR_RADII[1] * size)
           & (np.abs(np.abs(x) - np.abs(y)) > SECTOR_MARGIN * size))
    if np.count_nonzero(use) < 8:
        return 0.0, 0
    x, y, I = x[use], y[use], intensity[on][use]
    dark = I < np.median(I)
    along = np.abs(x) > np.abs(y)
    matches = dark == along
    sector = np.where(along, np.where(x > 0, 0, 1), np.where(y > 0, 2, 3))
    fractions, kinds = [float(np.mean(matches))], set()
    # a sector is tested on its own with SECTOR_MIN_POINTS, or an eighth of the points on a coarse scan (whose
    # quadrants hold only a few each)
    min_points = max(3, min(SECTOR_MIN_POINTS, len(matches) // 8))
    for k in range(4):
        in_k = sector == k
        if np.count_nonzero(in_k) >= min_points:
            fractions.append(float(np.mean(matches[in_k])))
            kinds.add(k < 2)
    n_tested = len(fractions) - 1
    if len(kinds) < 2:  # no dark and bright sector both tested: fewer than MIN_SECTORS count
        n_tested = min(n_tested, MIN_SECTORS - 1)
    return min(fractions), n_tested


def _region_spacing(ctx: PartContext, mean, normal, spacing_of, max_incidence_deg: float) -> np.ndarray:
    """(L,) point spacing (m) at regions of centre ``mean`` (L, 3) and unit ``normal`` (L, 3), along their tilted
    axis: h / cos(incidence), the incidence capped at ``max_incidence_deg`` (a region seen more obliquely is
    dropped later anyway). Without a scanner position the incidence is taken as UNKNOWN_INCIDENCE_DEG."""
    cap = np.cos(np.radians(max_incidence_deg))
    if ctx.origin is None:
        return np.full(len(mean), spacing_of(np.zeros(3)) / np.cos(np.radians(UNKNOWN_INCIDENCE_DEG)))
    ray = mean - ctx.origin
    dist = np.linalg.norm(ray, axis=1)
    cos_inc = np.abs(np.einsum("ij,ij->i", ray, normal)) / np.maximum(dist, 1e-9)
    if ctx.grid is not None:
        h = dist * np.sqrt(ctx.grid["step_row"] * ctx.grid["step_col"])
    else:
        h = np.full(len(mean), spacing_of(np.zeros(3)))
    return np.maximum(h, 1e-9) / np.maximum(cos_inc, cap)
