"""Fusion of what several images saw at each scan point: one value per point from many views.

A pure function on arrays (:func:`fuse_views`): each view gives the rows of the points it sees, a value per row
(a temperature, or an RGB triple) and a weight per row; the result per point is either the weighted mean with its
weighted standard deviation (the spread between the views, kept so a reader sees where the views disagree) or the
value of the single best-weighted view (``method="best"``: the most frontal, nearest view). Points no view saw are
NaN. Means are accumulated one view at a time (West's weighted form of Welford's update), so memory is one
accumulator per point whatever the number of views, and the spread is exact in float32.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np

METHODS = ("mean", "best")


@dataclass(frozen=True)
class ViewSamples:
    """One view's samples: ``index`` (M,) int64 point rows (each point at most once), ``values`` (M, C) float32
    (rows with a NaN are skipped), ``weight`` (M,) > 0 per image.

    ``count`` > 1 stands for that many images taken from one pose (a fixed camera's captures): ``values`` is then
    their mean, ``variance`` (M, C) their variance per point (or None), and each counts with ``weight``."""

    index: np.ndarray
    values: np.ndarray
    weight: np.ndarray
    count: int = 1
    variance: np.ndarray | None = None


@dataclass(frozen=True)
class Fused:
    """Per point: ``value`` (N, C) float32 (NaN where no view saw it), ``spread`` (N, C) float32 weighted standard
    deviation between views (0 for one view, NaN where none; None for ``method="best"`` or when not kept),
    ``weight`` (N,) total weight, ``n_views`` (N,) int32 views that saw the point."""

    value: np.ndarray
    spread: np.ndarray | None
    weight: np.ndarray
    n_views: np.ndarray


class FusionAccumulator:
    """The streaming form of :func:`fuse_views`: ``add`` one view at a time, then ``result``."""

    def __init__(self, n: int, channels: int, method: str = "mean", keep_spread: bool = True):
        if method not in METHODS:
            raise ValueError(f"method={method!r} but expected one of {METHODS}")
        self.method = method
        self.weight = np.zeros(n, dtype=np.float32)
        self.mean = np.zeros((n, channels), dtype=np.float32)
        self.m2 = np.zeros((n, channels), dtype=np.float32) if keep_spread and method == "mean" else None
        self.n_views = np.zeros(n, dtype=np.int32)

    def add(self, view: ViewSamples) -> None:
        idx = np.asarray(view.index, dtype=np.int64)
        if idx.size == 0:
            return
        x = np.asarray(view.values, dtype=np.float32).reshape(len(idx), -1)
        w = np.asarray(view.weight, dtype=np.float32)
        if not (np.all(np.isfinite(w)) and np.all(w > 0)):
            raise ValueError("view weights must be finite and positive")
        good = np.isfinite(x).all(axis=1)
        idx, x, w = idx[good], x[good], w[good]
        self.n_views[idx] += int(view.count)
        w = w * np.float32(view.count)                 # a group of images weighs as its images together
        if self.method == "best":
            better = w > self.weight[idx]
            self.mean[idx[better]] = x[better]
            self.weight[idx[better]] = w[better]
            return
        w_old = self.weight[idx]
        w_new = w_old + w
        delta = x - self.mean[idx]
        mean_new = self.mean[idx] + delta * (w / w_new)[:, None]
        if self.m2 is not None:
            # Chan's merge of two weighted groups: the new group's own spread plus the shift between the groups
            self.m2[idx] += (w[:, None] * delta) * (x - mean_new)
            if view.variance is not None:
                self.m2[idx] += w[:, None] * np.asarray(view.variance, dtype=np.float32).reshape(len(good), -1)[good]
        self.mean[idx] = mean_new
        self.weight[idx] = w_new

    def result(self) -> Fused:
        """The fused values (the accumulator's arrays are handed over, not copied: add no more views)."""
        seen = self.weight > 0
        value = self.mean
        value[~seen] = np.nan
        spread = None
        if self.m2 is not None:
            spread = np.full_like(self.m2, np.nan)
            spread[seen] = np.sqrt(np.maximum(self.m2[seen], 0.0) / self.weight[seen, None])
        return Fused(value=value, spread=spread, weight=self.weight, n_views=self.n_views)


def fuse_views(n_points: int, views: Iterable[ViewSamples], channels: int = 1, method: str = "mean",
               keep_spread: bool = True) -> Fused:
    """Fuse ``views`` over ``n_points`` points (see the module docstring).

    views : iterable of :class:`ViewSamples` (consumed once; a generator keeps one view in memory at a time)
    channels : C, values per sample (1 for temperature, 3 for RGB)
    method : "mean" (weighted mean and spread) or "best" (the value of the view with the largest weight)
    """
    if method not in METHODS:
        raise ValueError(f"method={method!r} but expected one of {METHODS}")
    acc = FusionAccumulator(int(n_points), int(channels), method, keep_spread)
    for view in views:
        acc.add(view)
    return acc.result()
