"""The scan as a picture to pick in (lasercal/scan/panorama.py): the organised grid and the rendered view of an
unorganised cloud, both seen from the scanner (up is up, azimuth to the left), pixel <-> scan point both ways."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from lasercal.scan.panorama import panorama
from lasercal.scan.read import read_scan

DEMO = Path(__file__).resolve().parents[1] / "scans" / "roaz2_demo"


@pytest.fixture(scope="module")
def scan():
    return read_scan(DEMO / "scan.e57")


def unorganised(scan):
    part = replace(scan.parts[0], row=None, col=None, grid=None)
    return replace(scan, parts=[part])


def scanner_angles(scan, points):
    T = scan.parts[0].T_file_scan
    local = (np.asarray(points) - T[:3, 3]) @ T[:3, :3]
    return np.arctan2(local[:, 1], local[:, 0]), np.arctan2(local[:, 2], np.hypot(local[:, 0], local[:, 1]))


@pytest.mark.parametrize("kind", ["grid", "rendered"])
def test_seen_from_the_scanner(scan, kind):
    s = scan if kind == "grid" else unorganised(scan)
    p = panorama(s)
    assert p.kind == kind and p.image.dtype == np.uint8 and p.image.shape == p.index.shape
    yy, xx = np.nonzero(p.index >= 0)
    az, el = scanner_angles(s, s.points[p.index[yy, xx]])
    assert np.corrcoef(yy, el)[0, 1] < -0.95          # rows go down in elevation
    assert np.corrcoef(xx, az)[0, 1] < -0.95          # azimuth increases to the left
    if kind == "grid":
        assert (p.index >= 0).sum() == s.n_points     # every point of the grid is a pixel


@pytest.mark.parametrize("kind", ["grid", "rendered"])
def test_pixel_point_round_trip(scan, kind):
    s = scan if kind == "grid" else unorganised(scan)
    p = panorama(s)
    rng = np.random.default_rng(0)
    yy, xx = np.nonzero(p.index >= 0)
    k = rng.choice(len(yy), 200, replace=False)
    pts = s.points[p.index[yy[k], xx[k]]]
    px = p.pixels_of(pts, s.points)
    assert np.isfinite(px).all()
    assert np.abs(px - np.stack([xx[k], yy[k]], axis=1)).max() <= 1.0   # the same pixel (a neighbour at worst)
    for j in k[:20]:
        assert p.point_near(xx[j] + 0.3, yy[j] - 0.2) == p.index[yy[j], xx[j]]
    assert p.point_near(-50, -50) is None
    far = s.parts[0].T_file_scan[:3, 3] + np.array([0, 0, -100.0])       # straight down: not in view
    assert np.isnan(p.pixels_of(far[None], s.points)).all()
