"""Where an unorganised cloud was scanned from, and how densely: :func:`estimate_station`, :func:`angular_sampling`.

A scanner samples directions, not space: a terrestrial scanner on a regular grid of azimuth and elevation, a
multi-beam LiDAR on fixed rings of elevation and a regular azimuth step. Seen from the true station, the points'
elevation angles therefore pile up on a few exact values (range noise is along the rays and does not move them);
seen from anywhere else they smear. :func:`estimate_station` tests the candidate a sensor-frame export implies (its
file origin) by that sharpness; :func:`angular_sampling` measures the steps, from which a target's expected point
count, its number of scan lines, and the range out to which a kind can be detected at all follow.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SHARPNESS_BIN_DEG = 0.01
"""Histogram bin of elevation angles for the sharpness test (below any scanner's step, above its angle noise)."""
MIN_SHARPNESS = 3.0
"""A candidate station is accepted when the elevation histogram from it is at least this many times sharper than a
uniform spread over the same span (sum of squared bin fractions times the number of bins: 1 when uniform; a 0.036
deg TLS grid gives ~3.6, a 32-beam LiDAR ~100)."""
SAMPLE_POINTS = 50_000
"""Points sampled for the tests (random, fixed seed)."""


def _angles(points, origin):
    rel = np.asarray(points, dtype=np.float64) - origin
    rng = np.linalg.norm(rel, axis=1)
    ok = rng > 1e-6
    el = np.degrees(np.arcsin(np.clip(rel[ok, 2] / rng[ok], -1, 1)))
    az = np.degrees(np.arctan2(rel[ok, 1], rel[ok, 0]))
    return el, az, rng[ok]


def _sample(points, n=SAMPLE_POINTS):
    if len(points) <= n:
        return np.asarray(points)
    idx = np.sort(np.random.default_rng(0).choice(len(points), n, replace=False))
    return np.asarray(points)[idx]


def elevation_sharpness(points, origin) -> float:
    """How much sharper the elevation histogram of ``points`` seen from ``origin`` is than a uniform one (1)."""
    el, _, _ = _angles(_sample(points), origin)
    if len(el) < 100:
        return 0.0
    lo, hi = np.percentile(el, [1, 99])
    keep = (el >= lo) & (el <= hi)
    bins = max(int(np.ceil((hi - lo) / SHARPNESS_BIN_DEG)), 1)
    counts, _ = np.histogram(el[keep], bins=bins, range=(lo, hi + 1e-9))
    p = counts / max(counts.sum(), 1)
    return float(np.sum(p * p) * bins)


def estimate_station(points, candidates=None) -> np.ndarray | None:
    """(3,) the station (file frame) an unorganised cloud was scanned from, or None when no candidate passes.

    ``candidates`` (K, 3): positions to test; default the file origin (a sensor-frame export: LiDAR drivers and
    many scanner exports write points in the sensor's own frame). A candidate inside the cloud's bounding box whose
    elevation histogram is at least MIN_SHARPNESS times sharper than uniform is the station."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 100:
        return None
    cands = np.zeros((1, 3)) if candidates is None else np.asarray(candidates, dtype=np.float64).reshape(-1, 3)
    lo, hi = np.percentile(pts, [0.5, 99.5], axis=0)
    best, best_score = None, MIN_SHARPNESS
    for c in cands:
        if np.any(c < lo - 1.0) or np.any(c > hi + 1.0):
            continue
        score = elevation_sharpness(pts, c)
        if score >= best_score:
            best, best_score = c.copy(), score
    return best


@dataclass(frozen=True)
class AngularSampling:
    """The angular sampling of a cloud seen from its station.

    azimuth_step_rad : median azimuth step between neighbouring points of one scan line
    line_spacing_rad : (L,) elevation gaps between neighbouring scan lines (rings), sorted ascending
    n_lines : number of distinct scan lines
    """

    azimuth_step_rad: float
    line_spacing_rad: np.ndarray
    n_lines: int

    @property
    def finest_line_spacing_rad(self) -> float:
        return float(self.line_spacing_rad[0]) if len(self.line_spacing_rad) else float("nan")

    @property
    def median_line_spacing_rad(self) -> float:
        return float(np.median(self.line_spacing_rad)) if len(self.line_spacing_rad) else float("nan")


def angular_sampling(points, origin) -> AngularSampling | None:
    """The scan lines (elevation clusters) and azimuth step of a cloud seen from ``origin``, or None."""
    el, az, _ = _angles(_sample(points), origin)
    if len(el) < 100:
        return None
    lines = np.unique(np.round(el / SHARPNESS_BIN_DEG).astype(np.int64))
    # merge bins closer than 3 bins (one line's angle noise) into lines
    if len(lines) == 0:
        return None
    breaks = np.flatnonzero(np.diff(lines) > 3) + 1
    centres = np.array([g.mean() for g in np.split(lines, breaks)]) * SHARPNESS_BIN_DEG
    spacing = np.sort(np.radians(np.diff(centres)))
    # azimuth step: within the most populated line, the median gap between consecutive azimuths
    line_of = np.searchsorted((centres[:-1] + centres[1:]) / 2, el)
    biggest = np.bincount(line_of).argmax()
    a = np.sort(np.radians(az[line_of == biggest]))
    step = float(np.median(np.diff(a))) if len(a) > 2 else float("nan")
    # a sample of the cloud thins each line: scale the step by the sampling fraction
    frac = len(el) / max(len(points), 1)
    return AngularSampling(azimuth_step_rad=step * frac, line_spacing_rad=spacing, n_lines=len(centres))


__all__ = ["AngularSampling", "angular_sampling", "elevation_sharpness", "estimate_station"]
