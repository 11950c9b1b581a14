"""Capture plans and camera frame streams.

Plans (what the robot's pan-tilt is commanded to, capture by capture):
- ``calibration``: a sweep over pan-tilt positions that each see enough targets;
- ``fixed``: one position imaged repeatedly over time (ROAZ II Test 1);
- ``excursion``: the unit driven away to a random position and back to the same commanded position
  (ROAZ II Test 2);
- ``powerup``: a few captures taken after start-up, at spread positions (the quick check);
- ``positions``: the pan-tilt positions given, in order (e.g. a plan from ``lasercal plan``).

Streams: each camera runs at its own rate; the thermal camera stops for 1.5-2 s at each non-uniformity correction
(NUC). A capture is taken when the unit has settled, on a thermal frame, with the visible frame nearest in time.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

PLANS = ("calibration", "fixed", "excursion", "powerup", "positions")


@dataclass(frozen=True)
class PlannedCapture:
    id: str
    commanded: tuple[float, float] | None   # (pan, tilt) radians, None for a robot without pan-tilt
    group: str                              # commanded position label (repeatability groups)
    excursion: tuple[float, float] | None = None  # where the unit went before coming back (excursion plan)


def candidate_angles(score: Callable[[float, float], int], min_targets: int,
                     pan_range=(-0.45, 0.45), tilt_range=(-0.20, 0.10), n_pan=9, n_tilt=4):
    """Grid of (pan, tilt) with the number of targets each sees, best first; only those seeing enough."""
    out = []
    for pan in np.linspace(*pan_range, n_pan):
        for tilt in np.linspace(*tilt_range, n_tilt):
            n = score(float(pan), float(tilt))
            if n >= min_targets:
                out.append((float(pan), float(tilt), n))
    return out


def make_plan(plan: str, n_captures: int, rng: np.random.Generator,
              score: Callable[[float, float], int] | None, min_targets: int = 6,
              positions: Sequence[tuple[float, float]] = ()) -> list[PlannedCapture]:
    """The captures of ``plan``. ``score(pan, tilt)`` counts the targets the pan-tilt camera would see (None when
    the robot has no pan-tilt: every capture then has ``commanded=None``). ``positions`` (pan, tilt) radians: the
    captures of plan ``positions`` (``n_captures`` is then ignored); captures at one position share a group."""
    if plan not in PLANS:
        raise ValueError(f"plan={plan!r} but expected one of {PLANS}")
    if plan == "positions":
        return positions_plan(positions)
    ids = [f"c{k + 1:03d}" for k in range(n_captures)]
    if score is None:
        return [PlannedCapture(i, None, "fixed") for i in ids]
    cands = candidate_angles(score, min_targets)
    if not cands:
        cands = candidate_angles(score, 4)
    if not cands:
        raise ValueError("no pan-tilt position sees 4 or more targets; move the targets in front of the cameras")
    best = max(cands, key=lambda c: c[2])
    home = (round(best[0], 4), round(best[1], 4))
    if plan == "calibration":
        # spread: order candidates by angle and take evenly spaced ones
        cands.sort(key=lambda c: (c[0], c[1]))
        idx = np.unique(np.round(np.linspace(0, len(cands) - 1, min(n_captures, len(cands)))).astype(int))
        chosen = [cands[i] for i in idx]
        while len(chosen) < n_captures:  # more captures than positions: revisit
            chosen.append(chosen[len(chosen) % len(idx)])
        return [PlannedCapture(i, (round(c[0], 4), round(c[1], 4)), f"p{k:02d}")
                for k, (i, c) in enumerate(zip(ids, chosen))]
    if plan == "fixed":
        return [PlannedCapture(i, home, "home") for i in ids]
    if plan == "excursion":
        out = []
        for i in ids:
            away = cands[int(rng.integers(len(cands)))]
            out.append(PlannedCapture(i, home, "home", excursion=(away[0], away[1])))
        return out
    # powerup: spread positions, at most 3 distinct
    cands.sort(key=lambda c: -c[2])
    picks = [cands[0]]
    for c in cands[1:]:
        if all(abs(c[0] - p[0]) + abs(c[1] - p[1]) > 0.15 for p in picks):
            picks.append(c)
        if len(picks) == n_captures:
            break
    while len(picks) < n_captures:
        picks.append(cands[len(picks) % len(cands)])
    return [PlannedCapture(i, (round(c[0], 4), round(c[1], 4)), f"p{k:02d}") for k, (i, c) in
            enumerate(zip(ids, picks))]


def positions_plan(positions: Sequence[tuple[float, float]]) -> list[PlannedCapture]:
    """One capture per (pan, tilt) in ``positions`` (radians, commanded), in order; repeated positions share a
    repeatability group."""
    pos = [(float(p), float(t)) for p, t in positions]
    if not pos:
        raise ValueError("plan 'positions' needs at least one (pan, tilt) position")
    groups: dict[tuple[float, float], str] = {}
    return [PlannedCapture(f"c{k + 1:03d}", (round(p, 6), round(t, 6)),
                           groups.setdefault((round(p, 6), round(t, 6)), f"p{len(groups):02d}"))
            for k, (p, t) in enumerate(pos)]


@dataclass(frozen=True)
class StreamOptions:
    """thermal_hz, visible_hz : frame rates; nuc_every_s : (min, max) time between NUCs;
    nuc_duration_s : (min, max) length of a NUC gap; settle_s : time between captures (move and settle)."""

    thermal_hz: float = 9.0
    visible_hz: float = 15.0
    nuc_every_s: tuple[float, float] = (12.0, 25.0)
    nuc_duration_s: tuple[float, float] = (1.5, 2.0)
    settle_s: float = 3.0
    clock_jitter_s: float = 0.002


def make_streams(duration_s: float, rng: np.random.Generator, options: StreamOptions):
    """Frame time stamps (seconds from the session start) of both streams, and the thermal NUC gaps.

    Returns ``(thermal_s, visible_s, nucs)`` with ``nucs`` a list of (start_s, end_s).
    """
    nucs = []
    t = rng.uniform(*options.nuc_every_s) * 0.5
    while t < duration_s:
        d = rng.uniform(*options.nuc_duration_s)
        nucs.append((t, t + d))
        t += d + rng.uniform(*options.nuc_every_s)

    def frames(hz):
        n = int(duration_s * hz) + 1
        s = np.arange(n) / hz + rng.uniform(0, 1 / hz)
        return s + rng.normal(scale=options.clock_jitter_s, size=n)

    thermal = frames(options.thermal_hz)
    keep = np.ones(len(thermal), bool)
    for a, b in nucs:
        keep &= ~((thermal >= a) & (thermal < b))
    visible = frames(options.visible_hz)
    return thermal[keep], np.sort(visible), nucs


def capture_frames(n_captures: int, thermal_s: np.ndarray, visible_s: np.ndarray, options: StreamOptions):
    """For each capture, the (thermal frame index, visible frame index) taken after the unit settled: the first
    thermal frame after each settle time (so never inside a NUC), and the visible frame nearest to it."""
    out = []
    for k in range(n_captures):
        t = (k + 1) * options.settle_s
        i = int(np.searchsorted(thermal_s, t))
        i = min(i, len(thermal_s) - 1)
        j = int(np.argmin(np.abs(visible_s - thermal_s[i])))
        out.append((i, j))
    return out
