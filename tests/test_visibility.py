"""Occlusion from the scan itself, against the exact ray caster of the simulator.

A wall with a box and a post in front of it is scanned from 4 m to the side of the camera (so the camera sees
parts of the wall the box hides from it, and a face of the box the scanner never saw). Every scan point in the
camera's view is then checked against the truth (the first surface on the ray from the camera): a point hidden by
more than the occlusion tolerance (lasercal.scan.visibility.occlusion_tolerance_m: 2 cm plus the surface's slope over
a few pixels) must not be visible, except within 2 px of an occluding contour (where a pixel
holds both surfaces); a visible point must be found visible.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lasercal.geometry.camera import CameraModel
from lasercal.geometry.pose import T_from_R_t, look_at, rot_z, transform_points
from lasercal.scan.free_space import station_image
from lasercal.scan.visibility import (PointBlocks, ScanSampling, depth_slope, estimate_step_rad, occlusion_tolerance_m,
                                     points_visible, view_of_scan)
from lasercal.sim.render import render_thermal_clean
from lasercal.sim.scanner import ScannerOptions, simulate_scan
from lasercal.sim.scene import Scene

STEP_DEG = 0.1


@pytest.fixture(scope="module")
def world():
    scene = Scene()
    grey = scene.material("grey", reflectance=0.5, albedo=0.5, temperature_c=15.0)
    warm = scene.material("warm", reflectance=0.7, albedo=0.7, temperature_c=30.0)
    scene.add_rect([6.0, 0.0, 0.0], [1, 0, 0], [0, 1, 0], 9.0, 8.0, grey, owner="ground")
    scene.add_rect([12.0, 0.0, 2.0], [0, 1, 0], [0, 0, 1], 8.0, 2.0, grey, owner="wall")
    R = np.eye(3)
    scene.add_box([6.0, 2.0, 0.6], R, [0.5, 0.5, 0.6], warm, owner="box")  # between the camera and the scanner
    scene.add_cylinder([7.5, -1.0, 0.0], [0, 0, 1], 0.15, 2.2, warm, owner="post")
    T_body_scanner = T_from_R_t(rot_z(-0.4)[:3, :3], [0.0, 4.0, 1.5])
    opts = ScannerOptions(step_deg=STEP_DEG, azimuth_deg=(-40.0, 20.0), elevation_deg=(-25.0, 15.0))
    scan = simulate_scan(scene, T_body_scanner, opts, rng=1)
    valid = ~scan.invalid
    rows, cols = np.nonzero(valid)
    points = transform_points(T_body_scanner, scan.xyz[valid])
    origin = T_body_scanner[:3, 3]
    step = estimate_step_rad(points, origin)
    station = station_image(points, T_body_scanner, rows, cols, (scan.rows, scan.cols))
    camera = CameraModel(320, 240, [[500, 0, 159.5], [0, 500, 119.5], [0, 0, 1]], np.zeros(5))
    T_body_cam = look_at([0.0, 0.0, 1.5], [9.0, 1.0, 0.8])
    return dict(scene=scene, points=points, step=step, station=station, camera=camera, T_body_cam=T_body_cam,
                sampling=ScanSampling((slice(0, len(points)),), origin[None], np.array([step])),
                blocks=PointBlocks.from_points(points), rows=rows, cols=cols, grid=(scan.rows, scan.cols))


def _truth(world, view):
    """(hidden_by_m (M,), near_contour (M,)) for the points of a View: how far behind the first surface on the
    camera ray each point lies, and whether it is within 2 px of a depth discontinuity of the true image."""
    scene, cam, T = world["scene"], world["camera"], world["T_body_cam"]
    p = world["points"][view.index]
    eye = T[:3, 3]
    d = np.linalg.norm(p - eye, axis=1)
    hits = scene.raycast(eye, p - eye)
    _, rt = render_thermal_clean(scene, cam, T, return_truth=True)
    R = np.where(np.isfinite(rt.range_m), rt.range_m, 1e3).astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    edge = ((cv2.dilate(R, k) - cv2.erode(R, k)) > 0.05 * cv2.erode(R, k) + 0.05).astype(np.uint8)
    dist = cv2.distanceTransform(1 - edge, cv2.DIST_L2, 3)
    uv = np.rint(view.uv).astype(int)
    near = dist[np.clip(uv[:, 1], 0, cam.height - 1), np.clip(uv[:, 0], 0, cam.width - 1)] <= 2.0
    return d - hits.t, near


def test_step_estimate(world):
    assert world["step"] == pytest.approx(np.radians(STEP_DEG), rel=0.15)


def test_occluded_points_get_nothing(world):
    v = view_of_scan(world["camera"], world["T_body_cam"], world["points"], world["blocks"], world["sampling"],
                     [world["station"]])
    hidden_by, near = _truth(world, v)
    # behind a nearer surface by more than the occlusion tolerance (2 cm and 3 px of slope per splat pixel)
    slope = depth_slope(v.depth_buffer)[np.rint(v.uv[:, 1]).astype(int), np.rint(v.uv[:, 0]).astype(int)]
    hidden = hidden_by > occlusion_tolerance_m(v.depth_m, v.splat_px, 1 / world["camera"].fx, slope) + 0.01
    assert hidden.sum() > 500              # the box and the post hide part of the wall the scanner saw
    leaked = v.visible & hidden & ~near
    assert leaked.sum() == 0, f"{leaked.sum()} hidden points given to the camera"
    truly_visible = hidden_by < 0.01
    lost = truly_visible & ~v.visible & ~near
    assert lost.sum() <= 0.05 * truly_visible.sum()


def test_unscanned_face_hides_what_is_behind_it(world):
    """Without the scanner's unknown space, the wall shows through the box face the scanner never saw."""
    v0 = view_of_scan(world["camera"], world["T_body_cam"], world["points"], world["blocks"], world["sampling"])
    hidden_by, near = _truth(world, v0)
    assert (v0.visible & (hidden_by > 0.10) & ~near).sum() > 50      # the effect the station image removes


def test_points_visible_matches_view(world):
    v = view_of_scan(world["camera"], world["T_body_cam"], world["points"], world["blocks"], world["sampling"],
                     [world["station"]])
    again = points_visible(world["camera"], world["T_body_cam"], v, world["points"][v.index])
    assert np.mean(again == v.visible) > 0.97


@pytest.mark.parametrize("col_sign,row_sign", [(1, -1), (-1, -1), (1, 1), (-1, 1)])
def test_station_image_any_grid_direction(col_sign, row_sign):
    """A station's range image finds each return's own cell whichever way its columns and rows run (scanners
    differ: clockwise or counter-clockwise, top row first or last)."""
    from lasercal.scan.free_space import station_image

    rows, cols, step = 40, 90, np.radians(0.2)
    r_idx, c_idx = np.mgrid[0:rows, 0:cols]
    az = col_sign * (c_idx - cols / 2) * step
    el = row_sign * (r_idx - rows / 2) * step
    rng_m = 5.0 + 0.01 * c_idx + 0.02 * r_idx
    local = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1) * rng_m[..., None]
    T = T_from_R_t(rot_z(0.7)[:3, :3], [1.0, -2.0, 0.5])
    pts = transform_points(T, local.reshape(-1, 3))
    st = station_image(pts, T, r_idx.ravel(), c_idx.ravel(), (rows, cols))
    r, surface, _, inside = st.lookup(pts)
    assert inside.all() and np.abs(r - surface).max() < 1e-3
    # the reader's range image (NaN where no return) gives the same station image as the points do
    keep = np.ones(rows * cols, bool)
    keep[::7] = False
    image = np.where(keep.reshape(rows, cols), rng_m, np.nan).astype(np.float32)
    a = station_image(pts[keep], T, r_idx.ravel()[keep], c_idx.ravel()[keep], (rows, cols))
    b = station_image(pts[keep], T, r_idx.ravel()[keep], c_idx.ravel()[keep], (rows, cols), range_image=image)
    assert np.array_equal(np.isinf(a.range_min), np.isinf(b.range_min))
    assert np.allclose(a.range_min, b.range_min, rtol=1e-6)
    assert np.allclose(a.zone_m, b.zone_m, rtol=1e-5)


def test_grid_tile_blocks_cull_exactly(world):
    """Blocks made of tiles of the scanner's grid (what colorize and verify use for organised scans) give the same
    view as blocks of consecutive points, keep every point inside the camera's cone, and keep fewer points: the
    scan here is stored column-major (the E57 order), so a consecutive block spans a whole column."""
    from lasercal.geometry.projection import view_cone

    pts, cam, T = world["points"], world["camera"], world["T_body_cam"]
    order = np.lexsort((world["rows"], world["cols"]))              # column-major, as a scanner's export
    p = pts[order]
    rows, cols = world["rows"][order], world["cols"][order]
    tiles = PointBlocks.from_parts(p, [(slice(0, len(p)), rows, cols, world["grid"])], tile=16)
    consecutive = PointBlocks.from_points(p)
    half = view_cone(cam).half_angle_rad
    rel = p - T[:3, 3]
    in_cone = np.flatnonzero(rel @ T[:3, 2] >= np.cos(half) * np.linalg.norm(rel, axis=1))
    got = tiles.in_cone(T, half)
    assert np.all(np.diff(got) > 0) and np.isin(in_cone, got).all()
    assert len(got) < 0.8 * len(consecutive.in_cone(T, half))
    sampling = ScanSampling((slice(0, len(p)),), world["sampling"].origin_body, world["sampling"].step_rad)
    a = view_of_scan(cam, T, p, tiles, sampling, [world["station"]])
    b = view_of_scan(cam, T, p, consecutive, sampling, [world["station"]])
    assert np.array_equal(a.index, b.index) and np.array_equal(a.visible, b.visible)
    assert np.array_equal(a.depth_buffer, b.depth_buffer)
