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

from lasercal.geometry.pose import T_from_R_t, invert, rot_z, transform_points
from lasercal.scan.read import Scan, ScanPart
from lasercal.scan.targets import detect_targets
from lasercal.sim.layout import (add_checkerboard_target, add_disk_target, add_ground_and_walls, add_sphere_target,
                                 materials)
from lasercal.sim.scanner import ScannerOptions, simulate_scan
from lasercal.sim.scene import Scene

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
