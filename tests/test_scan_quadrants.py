"""Quadrant (two-by-two checkerboard) targets where wave 1 missed them: seen obliquely, partly hidden, with holes in
the returns, of another size than the given one, and as unorganised text crops such as a scanner's acceptance test
exports (x y z r g b intensity, no scanner position).

Scans come from the realistic scanner (lasercal.sim.scanner.ScannerOptions.realistic: beam footprint and mixed
pixels, strength-dependent noise, dark range bias, encoder noise). Tolerances: the centre within 4 reported sigma
and within the sampling limit (one point spacing along the tilted axis); the fitted side within two spacings.
"""

from __future__ import annotations

import numpy as np
import pytest

from lasercal.scan.read import read_scan
from lasercal.scan.targets import DetectOptions, DetectReport, detect_targets
from lasercal.sim.repeat import Placement, scan_part, target_scene
from lasercal.sim.scanner import ScannerOptions, simulate_scan

STEP_DEG = 0.036


def scan_target(p: Placement, seed: int, occluder=None, holes: float = 0.0, step_deg: float = STEP_DEG):
    """One window scan of a placed target; ``occluder`` (u0, u1, v0, v1) in target-plane fractions of the side
    hides that part of it behind a board 5 cm in front (seen from the scanner: the shadow is shifted by the
    parallax, 5 cm x tan(incidence)); ``holes`` drops that fraction of the dark returns."""
    scene, centre = target_scene(p)
    if occluder is not None:
        t = scene.target("T")
        n = t.normal_body
        u = np.cross([0.0, 0.0, 1.0], n)
        u /= np.linalg.norm(u)
        v = np.cross(n, u)
        u0, u1, v0, v1 = (f * p.size_m for f in occluder)
        c = centre + 0.05 * n + (u0 + u1) / 2 * u + (v0 + v1) / 2 * v
        mats = {m.name: i for i, m in enumerate(scene.materials)}
        scene.add_rect(c, u, v, (u1 - u0) / 2, (v1 - v0) / 2, mats["wall"], owner="occluder")
    az = np.degrees(np.arctan2(centre[1], centre[0]))
    el = np.degrees(np.arctan2(centre[2], np.hypot(centre[0], centre[1])))
    half = np.degrees(1.1 * p.size_m / p.distance_m)
    rng = np.random.default_rng(seed)
    da, de = rng.uniform(0, step_deg, 2)
    opts = ScannerOptions.realistic(step_deg=step_deg, azimuth_deg=(az - half + da, az + half + da),
                                    elevation_deg=(el - half + de, el + half + de))
    org = simulate_scan(scene, np.eye(4), opts, rng=seed)
    if holes:
        dark = (~org.invalid) & (org.intensity < 0.3) & (scene.owners(org.prim) == "T")
        drop = dark & (rng.random(dark.shape) < holes)
        org.invalid = org.invalid | drop
        org.xyz[drop] = 0.0
    T_file_scan = np.eye(4)
    return scan_part(org, T_file_scan), centre, org, scene


def _found(scan, size, centre, **kw):
    report = DetectReport()
    found = detect_targets(scan, {"kind": "checkerboard", "size_m": size}, options=DetectOptions(**kw), report=report)
    near = [f for f in found if np.linalg.norm(f.center - centre) < 0.05]
    return near, found, report


def _check_centre(t, centre, p: Placement, spacings: float = 1.0):
    err = t.center - centre
    h = p.distance_m * np.radians(STEP_DEG) / max(np.cos(np.radians(p.incidence_deg)), 0.3)
    assert np.linalg.norm(err) < spacings * h + 1e-3, (err, h)
    z = np.linalg.solve(np.linalg.cholesky(t.cov), err)
    assert np.linalg.norm(z) < 4.0, z


@pytest.mark.parametrize("incidence_deg", [45.0, 60.0])
def test_found_obliquely(incidence_deg):
    p = Placement("checkerboard", 0.2, 8.0, incidence_deg, azimuth_deg=5.0)
    for seed in (1, 2):
        scan, centre, _, _ = scan_target(p, seed)
        near, found, report = _found(scan, 0.2, centre)
        assert len(near) == 1 and len(found) == 1, [r.line() for r in report.rejections]
        _check_centre(near[0], centre, p)
        assert abs(near[0].incidence_deg - incidence_deg) < 2.0


@pytest.mark.parametrize("occluder", [(-0.6, -0.1, -0.6, 0.6), (-0.6, 0.6, 0.1, 0.6), (-0.6, -0.08, 0.1, 0.6)],
                         ids=["left 40 %", "top 40 %", "top-left quadrant and more"])
def test_found_half_hidden(occluder):
    """An occluder 5 cm in front hides 40 % of the target (up to 1-2 cm from its centre, so that both edge lines are
    still seen there; hidden exactly through the centre, one edge is not seen at all and the centre is not
    determined: its covariance says so). Over four scans: every one found, within 1.5 spacings, and the errors
    normalised by the reported covariance have an RMS below 1.6 per axis and none beyond 5 (the occluder's own
    mixed pixels, left out within 1.5 spacings of its edge, are not in the noise model: measured 1.2-1.55 x)."""
    p = Placement("checkerboard", 0.2, 7.0, 0.0)
    z_all = []
    for seed in (3, 4, 5, 6):
        scan, centre, org, scene = scan_target(p, seed, occluder=occluder)
        on_target = int(np.count_nonzero((scene.owners(org.prim) == "T") & ~org.invalid))
        assert on_target > 400
        near, found, report = _found(scan, 0.2, centre)
        assert len(near) == 1 and len(found) == 1, [r.line() for r in report.rejections]
        err = near[0].center - centre
        h = p.distance_m * np.radians(STEP_DEG)
        assert np.linalg.norm(err) < 1.5 * h + 1e-3, (err, h)
        z_all.append(np.linalg.solve(np.linalg.cholesky(near[0].cov), err))
    z_all = np.array(z_all)
    assert np.sqrt(np.mean(z_all ** 2)) < 1.6, z_all
    assert np.max(np.linalg.norm(z_all, axis=1)) < 5.0, z_all


def test_found_with_holes():
    """30 % of the dark quadrants' returns missing (black print near the scanner's detection threshold)."""
    p = Placement("checkerboard", 0.2, 8.0, 30.0)
    for seed in (4, 5):
        scan, centre, _, _ = scan_target(p, seed, holes=0.3)
        near, found, report = _found(scan, 0.2, centre)
        assert len(near) == 1 and len(found) == 1, [r.line() for r in report.rejections]
        _check_centre(near[0], centre, p)


@pytest.mark.parametrize("true_size, given", [(0.15, 0.2), (0.25, 0.2), (0.12, 0.08)])
def test_other_size_found_and_measured(true_size, given):
    p = Placement("checkerboard", true_size, 6.0, 15.0)
    scan, centre, _, _ = scan_target(p, 6)
    near, found, report = _found(scan, given, centre)
    assert len(near) == 1 and len(found) == 1, [r.line() for r in report.rejections]
    h = p.distance_m * np.radians(STEP_DEG)
    assert abs(near[0].size_m - true_size) < 2 * h, (near[0].size_m, true_size)


@pytest.mark.slow
@pytest.mark.parametrize("size", [0.08, 0.12, 0.16, 0.2])
def test_clean_targets_with_1000_points_never_missed(size):
    """Every clean two-by-two target of 8-20 cm with >= 1000 returns, at incidences up to 50 deg and any sampling
    phase, is found (the given size is the true one)."""
    d_max = size / (np.sqrt(1000) * np.radians(STEP_DEG))  # about 1000 points at normal incidence
    for k, (dist, inc) in enumerate([(0.5 * d_max, 0.0), (0.8 * d_max, 30.0), (0.6 * d_max, 50.0)]):
        p = Placement("checkerboard", size, float(dist), inc, azimuth_deg=3.0 * k)
        scan, centre, org, scene = scan_target(p, 10 + k)
        n = int(np.count_nonzero((scene.owners(org.prim) == "T") & ~org.invalid))
        if n < 1000:
            continue
        near, found, report = _found(scan, size, centre)
        assert len(near) == 1 and len(found) == 1, (size, dist, inc, n, [r.line() for r in report.rejections])


def test_unfound_target_says_which_test_failed():
    """A target beyond the incidence limit is reported with the test and its numbers."""
    p = Placement("checkerboard", 0.2, 5.0, 60.0)
    scan, centre, _, _ = scan_target(p, 7)
    near, found, report = _found(scan, 0.2, centre, max_incidence_deg=45.0)
    assert not near
    lines = [r.line() for r in report.rejections if np.linalg.norm(r.center - centre) < 0.1]
    assert any("incidence" in line and "> 45 deg" in line for line in lines), lines


def test_text_crop_round_trip(tmp_path):
    """A real-looking acceptance-test crop: the points of one target and its surroundings, exported as text
    ``x y z r g b intensity`` (UTM coordinates, mm resolution, 12-bit intensity, no header, no scanner position),
    read back and measured: the quadrant target is found within the sampling limit, its size measured."""
    p = Placement("checkerboard", 0.2, 6.0, 25.0)
    scan, centre, _, _ = scan_target(p, 8)
    utm = np.array([512345.0, 4612345.0, 120.0])
    pts = scan.points + utm
    keep = np.linalg.norm(scan.points - centre, axis=1) < 0.3
    rgb = np.clip(np.rint(scan.intensity[keep, None] * [230, 225, 220]), 0, 255).astype(int)
    inten = np.rint(scan.intensity[keep] * 2047).astype(int)
    path = tmp_path / "target_07_scan2.txt"
    with open(path, "w") as fh:
        for (x, y, z), (r, g, b), i in zip(pts[keep], rgb, inten):
            fh.write(f"{x:.4f} {y:.4f} {z:.4f} {r} {g} {b} {i}\n")
    back = read_scan(path)
    assert back.n_points == int(np.count_nonzero(keep))
    assert back.parts[0].grid is None and back.color is not None
    np.testing.assert_allclose(back.points, pts[keep], atol=6e-5)  # 0.1 mm rounding
    np.testing.assert_allclose(back.intensity, inten / 4095, atol=1e-6)
    found = detect_targets(back, {"kind": "checkerboard", "size_m": 0.2})
    assert len(found) == 1
    err = found[0].center - (centre + utm)
    h = p.distance_m * np.radians(STEP_DEG) / np.cos(np.radians(p.incidence_deg))
    assert np.linalg.norm(err) < h, (err, h)
    assert abs(found[0].size_m - 0.2) < 2 * h
