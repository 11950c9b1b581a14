"""Target detection on a small rendered thermal scene (spheres, disks, quadrant targets at 5-10 m, corners included,
with ground, walls and stands): errors against the projected 3D centres, and no false detections.

Work in progress (see the module docs of lasercal.image.detect): the visible-image tests and the border/merged
rejection scenes are not written yet.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lasercal.geometry.pose import T_from_xyz_rpy, invert, transform_points
from lasercal.image.detect import detect_targets
from lasercal.model import load_camera_info
from lasercal.sim import layout
from lasercal.sim.render import ThermalOptions, render_thermal_clean, thermal_counts
from lasercal.sim.scene import Scene

ROBOTS = Path(__file__).resolve().parents[1] / "robots"
SPEC = [("sphere", 20, 15, 6), ("sphere", 300, 20, 7), ("circle", 160, 120, 5.5), ("checkerboard", 60, 200, 6),
        ("sphere", 295, 220, 8), ("circle", 40, 110, 6.5), ("checkerboard", 250, 110, 9), ("sphere", 120, 60, 9.5)]


@pytest.fixture(scope="module")
def thermal_capture():
    cam = load_camera_info(ROBOTS / "roaz2_thermal.yaml")
    T_body_cam = T_from_xyz_rpy([1.36, 0.0, 1.71], [-np.pi / 2, 0, -np.pi / 2])
    scene = Scene()
    mats = layout.materials(scene)
    gz = -1.25
    layout.add_ground_and_walls(scene, mats, gz)
    for k, (kind, u, v, d) in enumerate(SPEC):
        p = transform_points(T_body_cam, cam.unproject([[u, v]])[0] * d)
        n = T_body_cam[:3, 3] - p
        n[1] += 3
        n[2] *= 0.3
        tid = f"S{k + 1:02d}"
        if kind == "sphere":
            layout.add_sphere_target(scene, mats, tid, p, 0.145, gz, "sphere", True, False)
        elif kind == "circle":
            layout.add_disk_target(scene, mats, tid, p, n, 0.1, gz)
        else:
            layout.add_checkerboard_target(scene, mats, tid, p, n, 0.2, gz)
    clean = render_thermal_clean(scene, cam, T_body_cam, ThermalOptions())
    img = thermal_counts(clean, np.random.default_rng(0), ThermalOptions())
    truth = {t.id: (cam.project(transform_points(invert(T_body_cam), t.center_body[None]))[0], t.kind)
             for t in scene.targets}
    return cam, img, truth


def test_thermal_detections_are_true_and_sub_pixel(thermal_capture):
    cam, img, truth = thermal_capture
    dets = detect_targets(img, cam, "thermal")
    errs = []
    for d in dets:
        tid = min(truth, key=lambda k: np.hypot(*(truth[k][0] - d.uv)))
        e = float(np.hypot(*(d.uv - truth[tid][0])))
        assert e < 1.0, f"false detection at {d.uv} ({d.kind})"
        errs.append(e)
    print(f"thermal: {len(dets)} of {len(truth)} targets, median {np.median(errs):.3f} px, max {np.max(errs):.3f} px")
    assert len(dets) >= 3
    assert np.median(errs) < 0.1
