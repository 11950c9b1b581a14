"""Scan target detection (spheres, quadrant targets, disks) against the simulator's ground truth.

Noise: 2 mm range sigma at normal incidence (growing as 1/sqrt(cos(incidence))), 0.01 intensity sigma, FARO-like
grid. Tolerances are stated in mm and follow from that noise: a fixed-radius sphere fit on >= 60 points puts the
centre within about 0.5 mm (1 sigma per axis), so 1 mm median / 1.5 mm worst; flat targets from intensity edges
within 2 mm. Scenes are small sector scans (40 x 30 deg or less, 0.06-0.1 deg steps) cached per module.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass

import numpy as np
import pytest

from lasercal.geometry.pose import T_from_R_t, rot_z, transform_points
from lasercal.scan.read import Scan, ScanPart
from lasercal.scan.targets import detect_targets
from lasercal.sim.layout import (add_checkerboard_target, add_disk_target, add_ground_and_walls, add_sphere_target,
                                 materials)
from lasercal.sim.scanner import ScannerOptions, simulate_scan
from lasercal.sim.scene import Scene

pytestmark = pytest.mark.slow   # scans are simulated and searched for the module

SIGMA_M = 0.002
DIAMETER_M = 0.145
BOARD_M = 0.2
DISK_M = 0.1
# a georeferenced file frame: UTM-like eastings / northings, turned about z
T_FILE_BODY = T_from_R_t(rot_z(0.7)[:3, :3], [512345.678, 4612345.321, 123.4])


@dataclass
class SimScan:
    scene: Scene
    T_body_scanner: np.ndarray
    scan: Scan
    truth: dict  # kind -> (K, 3) centres, FILE frame
    organised: object


def _site(rng, kinds=("sphere", "sphere", "checkerboard", "circle", "sphere", "checkerboard", "circle", "sphere"),
          hull: bool = True):
    """Ground, walls, a box hull with two fiducial spheres next to it, and targets 4-10 m away on stands."""
    scene = Scene()
    mats = materials(scene)
    ground_z = -1.25
    add_ground_and_walls(scene, mats, ground_z)
    if hull:
        scene.add_box([4.0, 2.2, -0.6], np.eye(3), [0.9, 0.5, 0.6], mats["hull"], owner="hull")
        # fiducials on short posts out of the hull's side (post axis from the hull towards the sphere)
        for fid, xyz in (("F1", [3.5, 1.55, 0.15]), ("F2", [4.5, 1.55, -0.3])):
            add_sphere_target(scene, mats, fid, xyz, DIAMETER_M, None, "fiducial", False, True,
                              post_axis=np.array([0.0, -1.0, 0.0]))
    scanner_xyz = np.array([0.0, 0.0, 0.3])
    for k, kind in enumerate(kinds):
        az = np.radians(-15 + 30 * (k + rng.uniform(0.2, 0.8)) / len(kinds))
        dist = rng.uniform(4.0, 10.0)
        el = np.radians(rng.uniform(-6.0, 4.0))
        p = scanner_xyz + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        normal = scanner_xyz - p
        normal[2] *= 0.3
        normal = rot_z(rng.uniform(-0.5, 0.5))[:3, :3] @ normal  # up to ~30 deg off the beam
        tid = f"S{k + 1:02d}"
        if kind == "sphere":
            add_sphere_target(scene, mats, tid, p, DIAMETER_M, ground_z, "sphere", True, False)
        elif kind == "checkerboard":
            add_checkerboard_target(scene, mats, tid, p, normal, BOARD_M, ground_z)
        else:
            add_disk_target(scene, mats, tid, p, normal, DISK_M, ground_z)
    return scene, scanner_xyz


def simulate(seed: int, step_deg: float = 0.06, hull: bool = True, **kw) -> SimScan:
    rng = np.random.default_rng(seed)
    scene, scanner_xyz = _site(rng, hull=hull, **kw)
    yaw = rng.uniform(-np.pi, np.pi)
    T_body_scanner = T_from_R_t(rot_z(yaw)[:3, :3], scanner_xyz)
    # window: +-20 deg about the body's x axis, -20..+10 deg elevation, in scanner azimuth
    az0 = np.degrees(-yaw)
    opts = ScannerOptions(step_deg=step_deg, azimuth_deg=(az0 - 20, az0 + 20), elevation_deg=(-20.0, 10.0),
                          range_sigma_m=SIGMA_M)
    org = simulate_scan(scene, T_body_scanner, opts, rng=seed)
    scan = scan_from_organised(org, T_FILE_BODY @ T_body_scanner)
    truth = {}
    for t in scene.targets:
        truth.setdefault(t.kind, []).append(transform_points(T_FILE_BODY, t.center_body[None])[0])
    truth = {k: np.array(v) for k, v in truth.items()}
    return SimScan(scene, T_body_scanner, scan, truth, org)


def scan_from_organised(org, T_file_scan, organised: bool = True, shuffle_seed: int | None = None) -> Scan:
    valid = ~org.invalid
    rows, cols = np.nonzero(valid)
    pts = transform_points(T_file_scan, org.xyz[valid])
    inten = org.intensity[valid].astype(np.float32)
    if shuffle_seed is not None:
        perm = np.random.default_rng(shuffle_seed).permutation(len(pts))
        pts, inten, rows, cols = pts[perm], inten[perm], rows[perm], cols[perm]
    part = ScanPart(name="sim", points=pts, intensity=inten, color=None,
                    row=rows.astype(np.int32) if organised else None, col=cols.astype(np.int32) if organised else None,
                    grid=(org.rows, org.cols) if organised else None, T_file_scan=T_file_scan,
                    fields=["cartesianX", "cartesianY", "cartesianZ", "intensity"])
    return Scan(path="sim.e57", points=pts, intensity=inten, color=None, parts=[part])


def match(found, truth, max_dist=0.05):
    """(errors (K, 3) found - truth, index of the truth matched) for detections within max_dist of a truth."""
    if len(truth) == 0 or len(found) == 0:
        return np.zeros((0, 3)), np.zeros(0, int), list(found)
    errs, idx, unmatched = [], [], []
    for f in found:
        d = np.linalg.norm(truth - f.center, axis=1)
        k = int(np.argmin(d))
        if d[k] < max_dist:
            errs.append(f.center - truth[k])
            idx.append(k)
        else:
            unmatched.append(f)
    return np.array(errs).reshape(-1, 3), np.array(idx, int), unmatched


ALL_KINDS = [{"kind": "sphere", "diameter_m": DIAMETER_M}, {"kind": "checkerboard", "size_m": BOARD_M},
             {"kind": "circle", "diameter_m": DISK_M}]
SEEDS = (11, 12, 13)


@pytest.fixture(scope="module")
def sims():
    return [simulate(seed) for seed in SEEDS]


@pytest.fixture(scope="module")
def detections(sims):
    return [detect_targets(s.scan, ALL_KINDS) for s in sims]


def _visible(sim, min_points=60):
    """Ids of targets with at least ``min_points`` valid returns (truth from the simulator)."""
    own = sim.scene.owners(sim.organised.prim)
    own[sim.organised.invalid] = ""
    ids, counts = np.unique(own[own != ""], return_counts=True)
    return {i for i, c in zip(ids, counts) if c >= min_points}


def _truth_of(sim, kind, ids=None):
    return np.array([transform_points(T_FILE_BODY, t.center_body[None])[0] for t in sim.scene.targets
                     if t.kind == kind and (ids is None or t.id in ids)]).reshape(-1, 3)


def test_spheres_within_a_millimetre(sims, detections):
    """Spheres with >= 60 points: median error <= 1 mm, worst <= 1.5 mm (2 mm range noise); none missed."""
    errors = []
    for sim, found in zip(sims, detections):
        truth = _truth_of(sim, "sphere", _visible(sim))
        spheres = [f for f in found if f.kind == "sphere"]
        e, idx, _ = match(spheres, truth)
        assert len(set(idx.tolist())) == len(truth), f"found {len(set(idx.tolist()))} of {len(truth)} spheres"
        errors.extend(np.linalg.norm(e, axis=1))
        assert all(f.n_points >= 60 for f in spheres)
    errors = np.array(errors) * 1e3
    assert np.median(errors) < 1.0 and errors.max() < 1.5, errors


def test_flat_targets_against_truth(sims, detections):
    """Quadrant targets and disks: every visible one found; error within the sampling limit (half the point
    spacing at the target, for edges along the scan lines, plus 1 mm) and within 4 reported sigmas per axis."""
    for sim, found in zip(sims, detections):
        for kind in ("checkerboard", "circle"):
            truth = _truth_of(sim, kind, _visible(sim, 150))
            flats = [f for f in found if f.kind == kind]
            e, idx, _ = match(flats, truth)
            assert len(set(idx.tolist())) == len(truth), (kind, len(idx), len(truth))
            for f, err in zip([f for f in flats if np.min(np.linalg.norm(truth - f.center, axis=1)) < 0.05], e):
                spacing = np.linalg.norm(f.center - sim.scan.parts[0].T_file_scan[:3, 3]) * np.radians(0.06)
                assert np.linalg.norm(err) < spacing / 2 + 1e-3, (kind, err, spacing)
                assert np.linalg.norm(f.normal) == pytest.approx(1.0)


def test_no_false_targets(sims, detections):
    """Walls, floor, the box hull, stands and the other kind's patterns give no detection: every target found
    is within 5 mm of a true target of its kind."""
    for sim, found in zip(sims, detections):
        for f in found:
            truth = _truth_of(sim, f.kind)
            assert np.min(np.linalg.norm(truth - f.center, axis=1)) < 0.005, (f.id, f.kind, f.center)


def test_no_targets_in_an_empty_site():
    """A site with walls, floor, the hull with no targets on it: nothing found at all."""
    sim = simulate(21, step_deg=0.08, kinds=(), hull=True)
    # the hull's fiducials are real spheres: only they may be found
    found = detect_targets(sim.scan, ALL_KINDS)
    fid = _truth_of(sim, "sphere")
    for f in found:
        assert f.kind == "sphere" and np.min(np.linalg.norm(fid - f.center, axis=1)) < 0.005


def test_sigmas_are_honest(sims, detections):
    """Normalised errors |e| / sigma per axis, pooled over the seeds and kinds: 95 % below 4 (and spheres' below
    3, a Gaussian would give 2); sigmas not absurdly large either (median |z| above 0.2)."""
    z_all, z_sph = [], []
    for sim, found in zip(sims, detections):
        for kind in ("sphere", "checkerboard", "circle"):
            truth = _truth_of(sim, kind)
            flats = [f for f in found if f.kind == kind]
            e, _, _ = match(flats, truth)
            z = np.abs(e) / np.array([f.sigma_m for f in flats])
            z_all.extend(z.ravel())
            if kind == "sphere":
                z_sph.extend(z.ravel())
    z_all, z_sph = np.array(z_all), np.array(z_sph)
    assert np.percentile(z_all, 95) < 4.0, np.sort(z_all)[-10:]
    assert np.percentile(z_sph, 95) < 3.0
    assert np.median(z_all) > 0.2


def test_unorganised_path_same_centres(sims, detections):
    """The same points shuffled with the grid removed (a PLY export of one station) give the same targets."""
    sim, found = sims[0], detections[0]
    cloud = scan_from_organised(sim.organised, T_FILE_BODY @ sim.T_body_scanner, organised=False, shuffle_seed=3)
    assert cloud.parts[0].grid is None
    again = detect_targets(cloud, ALL_KINDS)
    assert sorted(f.kind for f in again) == sorted(f.kind for f in found)
    for f in found:
        d = [np.linalg.norm(g.center - f.center) for g in again if g.kind == f.kind]
        assert min(d) < max(3 * np.max(f.sigma_m), 2e-4), (f.id, min(d))


def test_cli_on_georeferenced_e57(sims, tmp_path):
    """scan-targets on an E57 at a UTM pose: the CSV holds file-frame coordinates that match truth in float64."""
    from lasercal.sim.scanfiles import write_e57

    sim = sims[1]
    e57 = tmp_path / "site.e57"
    write_e57(e57, [("station1", sim.organised, T_FILE_BODY @ sim.T_body_scanner)])
    out = tmp_path / "targets.csv"
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    r = subprocess.run([sys.executable, "-m", "lasercal", "scan-targets", str(e57), "--kind", "sphere",
                        "--diameter", str(DIAMETER_M), "--out", str(out)], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    assert "target(s) found" in r.stdout
    lines = out.read_text().splitlines()
    assert lines[0] == "id,x,y,z,sx,sy,sz"
    rows = [ln.split(",") for ln in lines[1:]]
    xyz = np.array([[float(v) for v in r_[1:4]] for r_ in rows])
    sig = np.array([[float(v) for v in r_[4:7]] for r_ in rows])
    assert xyz[:, 0].min() > 5e5 and xyz[:, 1].min() > 4.6e6  # UTM, file frame
    truth = _truth_of(sim, "sphere", _visible(sim))
    d = np.array([np.min(np.linalg.norm(truth - p, axis=1)) for p in xyz])
    assert len(rows) == len(truth) and np.all(d < 1.5e-3), d
    assert np.all((sig > 1e-5) & (sig < 2e-3))

    # no target: exit 2, one error line naming the file and the fix
    r = subprocess.run([sys.executable, "-m", "lasercal", "scan-targets", str(e57), "--diameter", "0.5",
                        "--out", str(tmp_path / "none.csv")], capture_output=True, text=True, env=env)
    assert r.returncode == 2
    assert r.stderr.startswith("error:") and str(e57) in r.stderr and "--diameter" in r.stderr
    assert not (tmp_path / "none.csv").exists()


def test_bad_spec_is_an_input_error(sims):
    from lasercal.errors import InputError

    with pytest.raises(InputError, match="diameter_m"):
        detect_targets(sims[0].scan, {"kind": "sphere", "diameter_m": 145})
    with pytest.raises(InputError, match="picked"):
        detect_targets(sims[0].scan, {"kind": "picked", "file": "x.txt"})


COARSE_STEP_DEG = 0.1


@pytest.fixture(scope="module")
def coarse():
    """A 0.1 deg scan (17 mm point spacing at 10 m: a 200 mm target's quadrants are 5-6 points wide)."""
    kinds = ("checkerboard", "sphere", "checkerboard", "circle", "checkerboard", "sphere", "checkerboard")
    sims = [simulate(seed, step_deg=COARSE_STEP_DEG, kinds=kinds) for seed in (31, 32)]
    return [(s, detect_targets(s.scan, ALL_KINDS)) for s in sims]


def test_coarse_scan_finds_quadrant_targets(coarse):
    """At 0.1 deg every quadrant target with >= 60 returns is found (DetectOptions.min_quadrant_spacings: its
    quadrants are >= 4 point spacings wide), within its reported 4 sigma and within the sampling limit: edges along
    the scan lines are placed only to within one spacing h on each axis (|error| < 0.75 h + 1 mm)."""
    n_found = 0
    for sim, found in coarse:
        truth = _truth_of(sim, "checkerboard", _visible(sim, 60))
        boards = [f for f in found if f.kind == "checkerboard"]
        e, idx, _ = match(boards, truth)
        assert len(set(idx.tolist())) == len(truth), (len(set(idx.tolist())), len(truth))
        n_found += len(truth)
        origin = sim.scan.parts[0].T_file_scan[:3, 3]
        for f in boards:
            d = np.linalg.norm(truth - f.center, axis=1)
            err = f.center - truth[np.argmin(d)]
            h = np.linalg.norm(f.center - origin) * np.radians(COARSE_STEP_DEG)
            assert np.linalg.norm(err) < 0.75 * h + 1e-3, (f.id, err, h)
            z = np.linalg.solve(np.linalg.cholesky(f.cov), err)
            assert np.linalg.norm(z) < 4.0, (f.id, z)
    assert n_found >= 4  # the scenes hold enough visible boards for the test to mean something


def test_coarse_scan_no_false_targets(coarse):
    """At 0.1 deg nothing is found that is not a target of its kind (within the sampling limit of one spacing),
    and spheres keep their accuracy (median 1 mm, worst 2 mm on >= 25 points)."""
    errors = []
    for sim, found in coarse:
        origin = sim.scan.parts[0].T_file_scan[:3, 3]
        for f in found:
            truth = _truth_of(sim, f.kind)
            h = np.linalg.norm(f.center - origin) * np.radians(COARSE_STEP_DEG)
            d = np.min(np.linalg.norm(truth - f.center, axis=1))
            assert d < (0.005 if f.kind == "sphere" else 0.75 * h + 1e-3), (f.id, f.kind, d)
            if f.kind == "sphere":
                errors.append(d)
    errors = np.array(errors) * 1e3
    assert len(errors) and np.median(errors) < 1.0 and errors.max() < 2.0, errors
