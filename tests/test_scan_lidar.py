"""Sparse multi-beam LiDAR clouds (unorganised PCD, sensor frame, 1-2 cm range noise): the calibration site seen by a
32- and a 64-beam sensor on a tripod, its lowest rings on the ground 3-5 m away.

Wave 1 found 48 false spheres on such clouds (arcs of the ground rings). Here: no false sphere in any scene, every
sphere the cloud can show is found (enough rings over its cap and enough points to beat a plane at that noise:
lasercal.scan.find_spheres), and spheres the noise or the sampling cannot show are reported as not detectable,
with what they would need.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest

from lasercal.geometry.pose import invert, transform_points
from lasercal.model import load_robot
from lasercal.scan.find_spheres import MIN_EVIDENCE
from lasercal.scan.read import read_scan
from lasercal.scan.targets import DetectOptions, DetectReport, detect_targets
from lasercal.sim.lidar import LidarOptions, lidar_site, simulate_lidar, write_pcd

ROBOT = Path(__file__).resolve().parents[1] / "robots" / "roaz2.yaml"


@functools.lru_cache(maxsize=4)
def _scene(seed, beams, sigma, diameter):
    robot = load_robot(ROBOT)
    rng = np.random.default_rng(seed)
    scene, T_body_sensor = lidar_site(robot, rng, sphere_diameter_m=diameter)
    opts = (LidarOptions.hdl64 if beams == 64 else LidarOptions.vlp32c)(range_sigma_m=sigma)
    cloud = simulate_lidar(scene, T_body_sensor, opts, rng=seed)
    return scene, T_body_sensor, cloud


def _truth(scene, T_body_sensor, cloud, diameter, sigma):
    """(centres (K, 3) sensor frame, must_find (K,) bool) of the spheres of ``diameter``: a sphere must be found
    when >= 4 rings cross it and it holds 1.5 x the points a cap needs to beat a plane by MIN_EVIDENCE."""
    owners = scene.owners(cloud.prim)
    T = invert(T_body_sensor)
    n_need = MIN_EVIDENCE * 18 * sigma ** 2 / (diameter / 2) ** 2
    centres, must = [], []
    for t in scene.targets:
        if t.kind != "sphere" or abs(t.size_m - diameter) > 1e-6:
            continue
        on = owners == t.id
        centres.append(transform_points(T, t.center_body[None])[0])
        must.append(len(set(cloud.ring[on].tolist())) >= 4 and np.count_nonzero(on) >= max(1.5 * n_need, 20))
    return np.array(centres).reshape(-1, 3), np.array(must, dtype=bool)


def _detect(tmp_path, cloud, diameter, sigma, name="lidar.pcd"):
    path = tmp_path / name
    write_pcd(path, cloud.points, cloud.intensity)
    scan = read_scan(path)
    report = DetectReport()
    found = detect_targets(scan, {"kind": "sphere", "diameter_m": diameter},
                           options=DetectOptions(range_sigma_m=sigma), report=report)
    return scan, found, report


@pytest.mark.parametrize("beams, sigma, diameter", [(64, 0.01, 0.3), (32, 0.01, 0.3), (32, 0.02, 0.5),
                                                     (64, 0.02, 0.5)])
@pytest.mark.parametrize("seed", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_lidar_spheres_found_and_no_false_ones(tmp_path, beams, sigma, diameter, seed):
    scene, T_body_sensor, cloud = _scene(seed, beams, sigma, diameter)
    truth, must = _truth(scene, T_body_sensor, cloud, diameter, sigma)
    scan, found, report = _detect(tmp_path, cloud, diameter, sigma)
    assert 25_000 < scan.n_points < 200_000
    d = np.linalg.norm(np.array([f.center for f in found]).reshape(-1, 1, 3) - truth[None], axis=2)
    false = [f for f, row in zip(found, d) if row.min() > 0.05]
    assert not false, [(f.center, f.n_points) for f in false]
    missed = [k for k in np.flatnonzero(must) if d.shape[0] == 0 or d[:, k].min() > 0.05]
    assert not missed, ([truth[k] for k in missed], [r.line() for r in report.rejections])
    assert np.count_nonzero(must) >= 3  # the scenes hold spheres the cloud can show
    # the centres within a fraction of the noise (tens of points)
    assert all(row.min() < 2 * sigma for row in d)
    assert any("scan lines" in n for n in report.notes)


@pytest.mark.parametrize("beams", [32, 64])
@pytest.mark.parametrize("diameter", [0.145, 0.3])
def test_small_spheres_at_lidar_noise_not_detectable_and_no_false_ones(tmp_path, beams, diameter):
    """The site's 145 mm fiducials and 300 mm spheres at 2 cm noise (wave 1's failure: --range-sigma 0.02): no
    search, and a note saying what they would need."""
    scene, T_body_sensor, cloud = _scene(1, beams, 0.02, 0.5)
    _, found, report = _detect(tmp_path, cloud, diameter, 0.02)
    assert found == []
    assert any(f"spheres of {diameter * 1000:.0f} mm cannot be told from other surfaces at 20 mm" in n
               and ">= 400 mm" in n for n in report.notes), report.notes


def test_lidar_cloud_in_a_map_frame_has_no_false_spheres(tmp_path):
    """The same cloud moved into a map frame (no station): the voting path, with the cap and plane tests only."""
    scene, T_body_sensor, cloud = _scene(4, 64, 0.01, 0.3)
    shifted = cloud.points + np.array([350.0, -120.0, 12.0])
    truth, must = _truth(scene, T_body_sensor, cloud, 0.3, 0.01)
    path = tmp_path / "map.pcd"
    write_pcd(path, shifted.astype(np.float64) - np.array([350.0, -120.0, 12.0]) + np.array([350.0, -120.0, 12.0]),
              cloud.intensity)
    scan = read_scan(path)
    report = DetectReport()
    found = detect_targets(scan, {"kind": "sphere", "diameter_m": 0.3}, options=DetectOptions(range_sigma_m=0.01),
                           report=report)
    assert any("station unknown" in n for n in report.notes)
    centres = truth + np.array([350.0, -120.0, 12.0])
    for f in found:
        assert np.min(np.linalg.norm(centres - f.center, axis=1)) < 0.05, (f.center, f.n_points)


def test_lidar_cloud_in_a_map_frame_with_its_viewpoint(tmp_path):
    """The cloud in a map frame with the sensor's pose as the PCD VIEWPOINT: read as the part's pose, so the
    station is known and the spheres are found as in the sensor frame."""
    scene, T_body_sensor, cloud = _scene(1, 64, 0.01, 0.3)
    truth, must = _truth(scene, T_body_sensor, cloud, 0.3, 0.01)
    T_map_sensor = np.eye(4)
    T_map_sensor[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T_map_sensor[:3, 3] = [12.5, -3.25, 0.75]
    path = tmp_path / "map_viewpoint.pcd"
    write_pcd(path, transform_points(T_map_sensor, cloud.points), cloud.intensity, T_file_sensor=T_map_sensor)
    scan = read_scan(path)
    np.testing.assert_allclose(scan.parts[0].T_file_scan, T_map_sensor, atol=1e-9)
    found = detect_targets(scan, {"kind": "sphere", "diameter_m": 0.3}, options=DetectOptions(range_sigma_m=0.01))
    centres = transform_points(T_map_sensor, truth)
    d = np.linalg.norm(np.array([f.center for f in found]).reshape(-1, 1, 3) - centres[None], axis=2)
    assert all(row.min() < 0.05 for row in d)
    assert all(d[:, k].min() < 0.05 for k in np.flatnonzero(must))
