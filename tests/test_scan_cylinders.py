"""Pipes are not spheres: a cylinder of the sphere's radius (and of other radii) fits a sphere's cap across its axis
but goes on along it, which the isolation test (points just outside the fitted sphere, in 3D) sees. The real pump
E57 (../shared/realdata/e57_pump) gave three such spheres on its pipes before that test ran on organised scans."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from lasercal.geometry.pose import T_from_R_t
from lasercal.scan.targets import DetectOptions, DetectReport, detect_targets
from lasercal.sim.layout import add_ground_and_walls, add_sphere_target, materials
from lasercal.sim.scanner import ScannerOptions, simulate_scan
from lasercal.sim.scene import Scene
from test_scan_targets import DIAMETER_M, SIGMA_M, scan_from_organised

pytestmark = pytest.mark.slow   # a scan is simulated and searched

RADIUS_M = DIAMETER_M / 2
PIPE_RADII_M = (0.5 * RADIUS_M, RADIUS_M, 1.5 * RADIUS_M, 2.0 * RADIUS_M)


def _pipe_site():
    """Ground and walls, pipes of PIPE_RADII_M (vertical ones 4-5.5 m away, horizontal ones 6 m away), and three
    sphere targets on stands between them. Returns (scene, sphere centres (K, 3) body = scan frame)."""
    scene = Scene()
    mats = materials(scene)
    ground_z = -1.25
    add_ground_and_walls(scene, mats, ground_z)
    for k, r in enumerate(PIPE_RADII_M):
        y = -1.5 + k
        scene.add_cylinder([4.0 + 0.5 * k, y, ground_z], [0, 0, 1], r, 2.5, mats["stand"], owner="pipe")
        scene.add_cylinder([6.0, y - 0.4, -0.6 + 0.35 * k], [0, 1, 0], r, 0.8, mats["stand"], owner="pipe")
    centres = np.array([[4.5, -1.0, 0.0], [5.0, 0.0, -0.3], [5.5, 1.0, 0.1]])
    for k, c in enumerate(centres):
        add_sphere_target(scene, mats, f"S{k + 1}", c, DIAMETER_M, ground_z, "sphere", True, False)
    return scene, centres


@functools.lru_cache(maxsize=2)
def _pipe_scan(sigma_m):
    scene, centres = _pipe_site()
    T_body_scanner = T_from_R_t(np.eye(3), [0.0, 0.0, 0.3])
    opts = ScannerOptions(step_deg=0.06, azimuth_deg=(-30.0, 30.0), elevation_deg=(-35.0, 15.0),
                          range_sigma_m=sigma_m)
    org = simulate_scan(scene, T_body_scanner, opts, rng=5)
    return org, T_body_scanner, centres


@pytest.mark.parametrize("organised", [True, False])
@pytest.mark.parametrize("sigma_m", [SIGMA_M, 2 * SIGMA_M])
def test_pipes_give_no_sphere_and_spheres_are_found(organised, sigma_m):
    """At 2 mm a sphere fitted to a pipe already fails on its residuals (7-8 mm); at 4 mm (a noisier scanner, or
    the pump's real pipes, whose spheres fit at 5-6 mm) only the isolation test turns them down."""
    org, T_body_scanner, centres = _pipe_scan(sigma_m)
    scan = scan_from_organised(org, T_body_scanner, organised=organised)
    report = DetectReport()
    found = detect_targets(scan, {"kind": "sphere", "diameter_m": DIAMETER_M},
                           options=DetectOptions(range_sigma_m=sigma_m), report=report)
    d = np.linalg.norm(np.array([f.center for f in found]).reshape(-1, 1, 3) - centres[None], axis=2)
    false = [(f.center, f.n_points, f.rms_m) for f, row in zip(found, d) if row.min() > 0.01]
    assert not false
    assert d.shape[0] >= len(centres) and np.all(d.min(axis=0) < 2 * sigma_m), d
    if sigma_m > SIGMA_M:  # the pipes were candidates that passed the residual test: isolation turned them down
        assert any(r.test == "isolation" for r in report.rejections), [r.line() for r in report.rejections]
