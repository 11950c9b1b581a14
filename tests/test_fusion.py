"""Fusion of views against a direct numpy computation of the weighted mean and spread."""

from __future__ import annotations

import numpy as np
import pytest

from lasercal.scan.fusion import FusionAccumulator, ViewSamples, fuse_views


def _views(rng, n, k):
    views = []
    for _ in range(k):
        idx = np.sort(rng.choice(n, size=n // 2, replace=False))
        vals = rng.normal(300.0, 2.0, size=(len(idx), 1)).astype(np.float32)
        w = rng.uniform(0.1, 2.0, size=len(idx)).astype(np.float32)
        views.append(ViewSamples(idx, vals, w))
    return views


def test_weighted_mean_and_spread():
    rng = np.random.default_rng(0)
    n = 500
    views = _views(rng, n, 6)
    fused = fuse_views(n, views)
    W = np.zeros(n)
    S = np.zeros(n)
    for v in views:
        np.add.at(W, v.index, v.weight)
        np.add.at(S, v.index, v.weight * v.values[:, 0])
    mean = np.where(W > 0, S / np.maximum(W, 1e-30), np.nan)
    V = np.zeros(n)
    for v in views:
        np.add.at(V, v.index, v.weight * (v.values[:, 0] - mean[v.index]) ** 2)
    spread = np.where(W > 0, np.sqrt(V / np.maximum(W, 1e-30)), np.nan)
    seen = W > 0
    assert np.array_equal(np.isfinite(fused.value[:, 0]), seen)
    assert np.abs(fused.value[seen, 0] - mean[seen]).max() < 1e-3     # float32 of values near 300 K
    assert np.abs(fused.spread[seen, 0] - spread[seen]).max() < 1e-3
    counts = np.zeros(n, int)
    for v in views:
        counts[v.index] += 1
    assert np.array_equal(fused.n_views, counts)


def test_best_view_and_nan_samples():
    idx = np.array([0, 1, 2])
    a = ViewSamples(idx, np.array([[1.0], [2.0], [np.nan]], np.float32), np.array([1.0, 3.0, 1.0], np.float32))
    b = ViewSamples(idx, np.array([[5.0], [6.0], [7.0]], np.float32), np.array([2.0, 1.0, 1.0], np.float32))
    fused = fuse_views(4, [a, b], method="best")
    assert fused.value[:3, 0].tolist() == [5.0, 2.0, 7.0]
    assert np.isnan(fused.value[3, 0]) and fused.n_views.tolist() == [2, 2, 1, 0]
    with pytest.raises(ValueError):
        FusionAccumulator(3, 1, method="median")
    with pytest.raises(ValueError):
        fuse_views(3, [ViewSamples(idx, np.ones((3, 1)), np.array([1.0, 0.0, 1.0]))])


def test_a_group_of_images_fuses_as_its_images():
    """k images from one pose given as their mean and variance (count=k) fuse exactly as the k images one by one."""
    rng = np.random.default_rng(2)
    n = 300
    idx = np.arange(n)
    other = ViewSamples(idx, rng.normal(300, 1, (n, 1)).astype(np.float32), np.full(n, 0.5, np.float32))
    frames = rng.normal(301, 0.2, (5, n, 1)).astype(np.float32)
    w = np.full(n, 2.0, np.float32)
    one_by_one = fuse_views(n, [other] + [ViewSamples(idx, f, w) for f in frames])
    grouped = fuse_views(n, [other, ViewSamples(idx, frames.mean(0), w, count=5, variance=frames.var(0))])
    assert np.allclose(one_by_one.value, grouped.value, atol=1e-4)
    assert np.allclose(one_by_one.spread, grouped.spread, atol=1e-4)
    assert np.array_equal(one_by_one.n_views, grouped.n_views)
