"""The simulated laser scanner against analytic ground truth, and the E57 / PLY writers as round trips.

Tolerances follow from the injected noise: 2 mm range sigma at normal incidence (FARO Focus3D class).
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lasercal.geometry.pose import T_from_R_t, invert, transform_points
from lasercal.sim.scanfiles import write_e57, write_ply
from lasercal.sim.scanner import ScannerOptions, grid_shape, range_sigma, simulate_scan
from lasercal.sim.scene import Scene
from lasercal.sim.layout import materials

SIGMA_M = 0.002  # injected range noise at normal incidence, 2 mm


def _scene() -> tuple[Scene, int, int]:
    scene = Scene()
    grey = scene.material("grey", reflectance=0.5, albedo=0.5, temperature_c=15.0)
    white = scene.material("white", reflectance=0.9, albedo=0.9, temperature_c=30.0)
    return scene, grey, white


def _T_body_scanner(yaw_rad=0.3, xyz=(0.4, -0.2, 1.5)) -> np.ndarray:
    """A non-identity scanner pose: yawed and slightly tilted (a tripod is never perfectly level)."""
    R = Rotation.from_euler("xyz", [0.01, -0.02, yaw_rad]).as_matrix()
    return T_from_R_t(R, xyz)


def _options_towards(T_body_scanner, target_body, half_window_deg, step_deg, **kw) -> ScannerOptions:
    """Options whose sector is centred on ``target_body`` as seen from the scanner."""
    p = transform_points(invert(T_body_scanner), np.asarray(target_body, float)[None])[0]
    az = np.degrees(np.arctan2(p[1], p[0]))
    el = np.degrees(np.arctan2(p[2], np.hypot(p[0], p[1])))
    return ScannerOptions(step_deg=step_deg, azimuth_deg=(az - half_window_deg, az + half_window_deg),
                          elevation_deg=(el - half_window_deg, el + half_window_deg), **kw)


def test_sphere_points_lie_on_true_surface():
    scene, _, white = _scene()
    center_body = np.array([5.0, 1.5, 1.2])
    radius = 0.0725  # 145 mm sphere
    scene.add_sphere(center_body, radius, white, owner="S1")
    T = _T_body_scanner()
    options = _options_towards(T, center_body, 1.0, 0.01)
    scan = simulate_scan(scene, T, options, rng=7)

    on_sphere = ~scan.invalid & (scan.prim == 0)
    p = transform_points(T, scan.xyz[on_sphere])
    dist = np.linalg.norm(p - center_body, axis=1)
    # incidence from the true hit of each reported beam (not from the noisy point: that would bias the selection)
    d = (scan.xyz[on_sphere] / scan.range_m[on_sphere][:, None]) @ T[:3, :3].T
    oc = T[:3, 3] - center_body
    b = d @ oc
    t_true = -b - np.sqrt(b * b - (oc @ oc - radius ** 2))
    normal_true = (T[:3, 3] + t_true[:, None] * d - center_body) / radius
    cos_inc = np.abs(np.einsum("ij,ij->i", normal_true, d))
    near_normal = cos_inc > 0.95
    residual = dist[near_normal] - radius
    n = residual.size
    assert n > 1000
    # a range error d along the ray moves the point off the sphere by d * cos(inc)
    expected_std = np.sqrt(np.mean((range_sigma(options, 5.0, cos_inc[near_normal]) * cos_inc[near_normal]) ** 2))
    assert 1.9e-3 < expected_std < 2.1e-3  # about 2 mm
    # std within 20 % of the injected noise (about 0.4 mm); mean within 3 sigma / sqrt(n) (about 0.15 mm)
    assert abs(residual.std() / expected_std - 1.0) < 0.2, (residual.std(), expected_std)
    assert abs(residual.mean()) < 3 * expected_std / np.sqrt(n), residual.mean()
    # every point that hit the sphere is within 5 sigma of its surface along the ray (5 * 2 mm / cos)
    assert np.all(np.abs(dist - radius) < 5 * SIGMA_M / np.sqrt(np.maximum(cos_inc, 0.1)) + 1e-4)


def _plane_range_residuals(scene, T, options, prim_index, center_body, normal_body, rng):
    """Measured minus true range along each reported beam, for valid returns on one flat primitive."""
    scan = simulate_scan(scene, T, options, rng=rng)
    m = ~scan.invalid & (scan.prim == prim_index)
    d = scan.xyz[m] / scan.range_m[m][:, None]  # reported unit directions, scanner frame
    n_s = T[:3, :3].T @ normal_body
    c_s = transform_points(invert(T), center_body[None])[0]
    t_true = (c_s @ n_s) / (d @ n_s)
    cos_inc = np.abs(d @ n_s)
    return scan.range_m[m] - t_true, cos_inc


def test_grazing_incidence_is_noisier():
    T = _T_body_scanner(yaw_rad=0.0, xyz=(0.0, 0.0, 1.5))
    center = np.array([8.0, 0.0, 1.5])
    results = {}
    for label, tilt_deg in (("normal", 0.0), ("grazing", 80.0)):
        scene, grey, _ = _scene()
        # a 1 m panel in front of the scanner, its normal turned by tilt_deg away from the beam about z
        normal = Rotation.from_euler("z", tilt_deg, degrees=True).apply([-1.0, 0.0, 0.0])
        u = np.cross([0.0, 0.0, 1.0], normal)
        scene.add_rect(center, u, [0.0, 0.0, 1.0], 2.0, 0.5, grey, owner="panel")
        options = _options_towards(T, center, 3.0, 0.05)
        results[label] = _plane_range_residuals(scene, T, options, 0, center, normal, rng=11)
    res_n, cos_n = results["normal"]
    res_g, cos_g = results["grazing"]
    assert len(res_n) > 1000 and len(res_g) > 1000
    assert cos_n.min() > 0.99 and cos_g.max() < 0.25
    # normal incidence: 2 mm within 10 % (n > 1000: the std of the std is about 2 %)
    assert abs(res_n.std() / SIGMA_M - 1.0) < 0.1, res_n.std()
    # grazing (about 80 deg, cos = 0.17): the model's 2 mm / sqrt(cos) = about 4.8 mm, within 10 %
    expected_g = np.sqrt(np.mean(range_sigma(ScannerOptions(), 8.0, cos_g) ** 2))
    assert abs(res_g.std() / expected_g - 1.0) < 0.1, (res_g.std(), expected_g)
    assert res_g.std() > 2.0 * res_n.std()


def test_weak_and_out_of_range_returns_drop_out():
    scene, grey, _ = _scene()
    black = scene.material("black", reflectance=0.01, albedo=0.02, temperature_c=15.0)
    scene.add_rect([6.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], 0.5, 0.5, black, owner="black")  # too dark
    scene.add_rect([0.3, 0.2, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], 0.1, 0.1, grey, owner="near")  # < 0.6 m
    scene.add_rect([150.0, -30.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], 20.0, 20.0, grey, owner="far")  # > 120 m
    options = ScannerOptions(step_deg=0.5, azimuth_deg=(-30.0, 80.0), elevation_deg=(-10.0, 10.0))
    scan = simulate_scan(scene, np.eye(4), options, rng=3)
    for k in range(3):
        hit = scan.prim == k
        assert hit.sum() > 10, k
        assert np.all(scan.invalid[hit]), k
    assert np.all(scan.xyz[scan.invalid] == 0) and np.all(scan.intensity[scan.invalid] == 0)


def test_invalid_returns_stay_in_grid():
    scene, grey, _ = _scene()
    scene.add_rect([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], 50.0, 50.0, grey, owner="floor")
    options = ScannerOptions(step_deg=0.5, azimuth_deg=(-10.0, 10.0), elevation_deg=(-20.0, 30.0))
    scan = simulate_scan(scene, _T_body_scanner(), options, rng=1)
    assert (scan.rows, scan.cols) == (101, 41) == grid_shape(options)
    for a in (scan.range_m, scan.azimuth_rad, scan.elevation_rad, scan.intensity, scan.invalid, scan.prim):
        assert a.shape == (101, 41)
    assert scan.xyz.shape == (101, 41, 3) and scan.xyz.dtype == np.float64
    assert scan.intensity.dtype == np.float32 and scan.prim.dtype == np.int32
    # row 0 is the highest elevation, columns go with increasing azimuth
    assert np.isclose(np.degrees(scan.elevation_rad[0, 0]), 30.0)
    assert np.isclose(np.degrees(scan.elevation_rad[-1, 0]), -20.0)
    assert np.all(np.diff(scan.azimuth_rad, axis=1) > 0) and np.all(np.diff(scan.elevation_rad, axis=0) < 0)
    # upper rows see the sky (the tripod is tilted by about 1 deg); the floor near the horizon is too grazing to
    # return (reflectance 0.5 * cos(89 deg) < 0.02), below -10 deg it always returns
    sky = np.degrees(scan.elevation_rad) > 1.0
    ground = np.degrees(scan.elevation_rad) < -10.0
    assert np.all(scan.invalid[sky]) and np.all(scan.prim[sky] == -1) and np.all(scan.xyz[sky] == 0)
    assert np.all(~scan.invalid[ground])
    # valid points sit on their reported beam direction
    v = ~scan.invalid
    assert np.allclose(np.arctan2(scan.xyz[v][:, 1], scan.xyz[v][:, 0]), scan.azimuth_rad[v], atol=1e-12)
    assert np.allclose(np.linalg.norm(scan.xyz[v], axis=1), scan.range_m[v], atol=1e-12)
    # the default dome: FARO 1/5 resolution over 360 x 150 deg
    assert grid_shape(ScannerOptions()) == (4167, 10000)


@pytest.mark.slow
def test_deterministic_for_a_seed():
    scene, grey, white = _scene()
    scene.add_rect([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], 50.0, 50.0, grey, owner="floor")
    scene.add_sphere([3.0, 0.5, 1.0], 0.0725, white, owner="S1")
    options = ScannerOptions(step_deg=0.2, azimuth_deg=(-20.0, 40.0), elevation_deg=(-40.0, 5.0),
                             encoder_sigma_deg=0.0015)
    T = _T_body_scanner()
    calls = []
    a = simulate_scan(scene, T, options, rng=np.random.default_rng(42), progress=lambda d, n: calls.append((d, n)))
    b = simulate_scan(scene, T, options, rng=42, chunk_rays=1000)  # chunking does not change the draws
    c = simulate_scan(scene, T, options, rng=43)
    for name in ("xyz", "range_m", "intensity", "invalid", "prim"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert not np.array_equal(a.xyz, c.xyz)
    assert calls[-1] == (a.rows * a.cols,) * 2 and all(d1 < d2 for (d1, _), (d2, _) in zip(calls, calls[1:]))


def _georeferenced_scans():
    scene, grey, white = _scene()
    scene.add_rect([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], 30.0, 30.0, grey, owner="floor")
    scene.add_rect([12.0, 0.0, 2.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], 30.0, 4.0, white, owner="wall")
    options = ScannerOptions(step_deg=0.25, azimuth_deg=(-60.0, 60.0), elevation_deg=(-50.0, 40.0))
    scans = []
    rng = np.random.default_rng(5)
    for k in range(2):
        T = _T_body_scanner(yaw_rad=0.4 * k, xyz=(0.5 * k, 0.0, 1.5))
        scan = simulate_scan(scene, T, options, rng=rng)
        # UTM-like georeference: a rotation about z (plus, for the second scan, a small tilt) and a large offset
        R = Rotation.from_euler("zyx", [0.7 + k, 0.003 * k, -0.002 * k]).as_matrix()
        T_file_scan = T_from_R_t(R, [500123.4567 + 10 * k, 4600321.7891, 101.25])
        scans.append((f"scan{k:03d}", scan, T_file_scan))
    return scans


@pytest.mark.slow
def test_e57_round_trip_georeferenced(tmp_path):
    pye57 = pytest.importorskip("pye57")
    scans = _georeferenced_scans()
    path = tmp_path / "scan.e57"
    path.write_bytes(b"previous")  # replaced atomically
    write_e57(path, scans)
    assert sorted(os.listdir(tmp_path)) == ["scan.e57"]  # no temporary file left behind

    e57 = pye57.E57(str(path))
    assert e57.scan_count == len(scans)
    for i, (name, scan, T_file_scan) in enumerate(scans):
        header = e57.get_header(i)
        assert header["name"].value() == name
        assert header.point_count == scan.rows * scan.cols  # invalid points are written too
        assert (header.rowMaximum, header.columnMaximum) == (scan.rows - 1, scan.cols - 1)
        rot = header.node["pose"]["rotation"]
        quat_wxyz = np.array([rot[k].value() for k in "wxyz"])
        tr = header.node["pose"]["translation"]
        t_file = np.array([tr[k].value() for k in "xyz"])
        R_file_scan = Rotation.from_quat(np.r_[quat_wxyz[1:], quat_wxyz[0]]).as_matrix()

        raw = e57.read_scan_raw(i)
        r, c = raw["rowIndex"].astype(int), raw["columnIndex"].astype(int)
        assert sorted(zip(r, c)) == [(a, b) for a in range(scan.rows) for b in range(scan.cols)]
        assert np.array_equal(raw["cartesianInvalidState"] != 0, scan.invalid[r, c])
        assert set(np.unique(raw["cartesianInvalidState"])) <= {0, 2}  # 2: no return, the zero vector has no direction
        local = np.c_[raw["cartesianX"], raw["cartesianY"], raw["cartesianZ"]]
        assert np.array_equal(local, scan.xyz[r, c])  # float64, bit exact
        assert np.array_equal(raw["sphericalRange"], scan.range_m[r, c])
        assert np.array_equal(raw["intensity"], scan.intensity[r, c])
        valid = raw["cartesianInvalidState"] == 0
        # file-frame points: pose from the file applied here in float64 vs the truth; below 1e-6 m (1 um) at UTM
        p_file = local[valid] @ R_file_scan.T + t_file
        p_true = transform_points(T_file_scan, scan.xyz[r, c][valid])
        assert np.abs(p_file - p_true).max() < 1e-6
        # pye57's own reader (invalid points filtered, pose applied) agrees at the same level
        read = e57.read_scan(i, intensity=True, row_column=True)
        p_pye57 = np.c_[read["cartesianX"], read["cartesianY"], read["cartesianZ"]]
        assert len(p_pye57) == scan.n_valid
        order = np.lexsort((read["columnIndex"], read["rowIndex"]))
        assert np.abs(p_pye57[order] - transform_points(T_file_scan, scan.valid_points())).max() < 1e-6


def test_ply_round_trip_float64(tmp_path):
    o3d = pytest.importorskip("open3d")
    scans = _georeferenced_scans()
    _, scan, T_file_scan = scans[1]
    points = transform_points(T_file_scan, scan.valid_points())  # UTM-scale coordinates
    intensity = scan.intensity[~scan.invalid]
    path = tmp_path / "scan.ply"
    write_ply(path, points, intensity)
    assert sorted(os.listdir(tmp_path)) == ["scan.ply"]
    cloud = o3d.t.io.read_point_cloud(str(path))
    assert cloud.point.positions.dtype == o3d.core.Dtype.Float64
    assert np.array_equal(cloud.point.positions.numpy(), points)  # bit exact, so well below 1 um
    assert np.array_equal(cloud.point.intensity.numpy().ravel(), intensity)


def test_writers_reject_bad_input(tmp_path):
    with pytest.raises(ValueError, match="expected"):
        write_ply(tmp_path / "x.ply", np.zeros((4, 2)))
    with pytest.raises(ValueError, match="empty"):
        write_e57(tmp_path / "x.e57", [])
    with pytest.raises(ValueError, match="OrganisedScan"):
        write_e57(tmp_path / "x.e57", [("a", np.zeros((3, 3)), np.eye(4))])
    assert os.listdir(tmp_path) == []


def test_e57_compact_forms_round_trip(tmp_path):
    """Cartesian-only and scaled-integer (0.1 mm step) E57 files read back through lasercal's reader: float64 at
    UTM scale, within half a step per axis (0.05 mm, rotated into the file frame: < 0.09 mm), same grid."""
    from lasercal.scan.read import read_scan

    scene = Scene()
    mats = materials(scene)
    scene.add_sphere([5, 0, 0], 0.0725, mats["sphere"])
    scene.add_rect([8, 0, 0], [0, 1, 0], [0, 0, 1], 4, 4, mats["wall"])
    scan = simulate_scan(scene, np.eye(4), ScannerOptions(step_deg=0.2, azimuth_deg=(-20, 20),
                                                          elevation_deg=(-15, 15)), np.random.default_rng(0))
    T = T_from_R_t(Rotation.from_rotvec([0, 0, 0.7]).as_matrix(), [531234.5, 4571234.25, 12.0])
    full, compact = tmp_path / "full.e57", tmp_path / "compact.e57"
    write_e57(full, [("a", scan, T)])
    write_e57(compact, [("a", scan, T)], spherical=False, coordinate_step_m=1e-4)
    assert compact.stat().st_size < full.stat().st_size / 3
    a, b = read_scan(full), read_scan(compact)
    assert a.points.dtype == b.points.dtype == np.float64 and len(a.points) == len(b.points) == scan.n_valid
    assert np.abs(a.points - b.points).max() < 9e-5
    assert b.parts[0].grid == (scan.rows, scan.cols)
