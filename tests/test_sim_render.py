"""Tests of the thermal and visible renderer against analytic ground truth.

Tolerance budget of the geometric tests (noise-free, blur-free renders, S = 8, i.e. 64 sub-pixel rays per edge
pixel in a multi-jittered pattern):
- Each sample stands for 1/64 of the pixel, so coverage is quantised to 1/64 px^2. An outline crosses ~S to 2S of a
  pixel's S x S cells; each crossed cell holds one jittered sample, a Bernoulli error of variance p (1 - p) / 64^2
  (mean p (1 - p) = 1/6), so the coverage error of one edge pixel has a standard deviation of
  sqrt(11 / 6) / 64 = 0.02 px^2 (measured: 0.016 px^2 on a 20 px sphere), independent from pixel to pixel.
- A ~20 px sphere has N ~ 80 edge pixels at r ~ 10 px from the centroid and an area A ~ 320 px^2, so the centroid
  error is sqrt(N / 2) * 0.016 * r / A = 0.003 px per axis (measured over 14 placements: RMS 0.003, worst 0.0066 px;
  with S = 32 it drops to 0.0005 px, so it is sampling error, not bias). Assigning each pixel's coverage to its
  centre instead of the centroid of its covered part cancels around a closed outline (the integral of the outline
  normal is zero).
- The analytic references (ellipse centre, polygon centroid of 4096 projected rim points) are exact to < 1e-5 px.
So 0.02 px is ~6 standard deviations per axis (the renders are deterministic, so the tests cannot flake), and
still below the 0.03 px perspective offset in a corner of the thermal camera, which the tests also resolve.
"""

from __future__ import annotations


import numpy as np
import pytest

from lasercal.geometry.camera import CameraModel
from lasercal.geometry.pose import invert, look_at, transform_points
from lasercal.sim import render
from lasercal.sim.render import (RenderTruth, ThermalOptions, VisibleOptions, celsius_from_counts,
                                 render_coverage, render_thermal_clean, render_visible_clean, thermal_counts,
                                 visible_gray)
from lasercal.sim.scene import Scene

CENTROID_TOL_PX = 0.02

# THERMAL-EYE 5000XP: 320 x 240, 24 x 18 deg -> fx = 160 / tan(12 deg), fy = 120 / tan(9 deg); the principal point
# is off the image centre so that nothing is symmetric by accident.
FX, FY = 160 / np.tan(np.radians(12)), 120 / np.tan(np.radians(9))
K_THERMAL = [[FX, 0, 161.3], [0, FY, 118.2], [0, 0, 1]]
PINHOLE = CameraModel(320, 240, K_THERMAL, np.zeros(5))
DISTORTED = CameraModel(320, 240, K_THERMAL, [-0.28, 0.12, 0.0009, -0.0006, 0.0])

# camera 1 m above the floor looking along the body x axis, slightly yawed and tilted (a non-trivial pose)
T_BODY_CAM = look_at([0.1, -0.05, 1.0], [7.0, 0.6, 1.3])
NO_BLUR = ThermalOptions(blur_sigma_px=0.0, vignetting_k=0.0)
SPHERE_RADIUS_M = 0.0725          # a 145 mm sphere
SPHERE_RANGE_M = 5.4              # ~20 px diameter in the thermal camera


def _scene() -> tuple[Scene, int, int]:
    """A 15 C wall 8 m ahead of the camera; returns the scene and the wall's and a heated material's indices."""
    scene = Scene(ambient_c=15.0)
    wall = scene.material("wall", reflectance=0.5, albedo=0.45, temperature_c=15.0, emissivity=0.95)
    hot = scene.material("hot", reflectance=0.8, albedo=0.85, temperature_c=27.0, emissivity=0.97)
    scene.add_rect([8.0, 0.0, 1.5], [0, 1, 0], [0, 0, 1], 6.0, 4.0, wall, owner="wall")
    return scene, wall, hot


def _point_at_pixel(camera: CameraModel, uv, range_m: float) -> np.ndarray:
    """Body point on the ray through pixel ``uv`` at ``range_m`` from the camera."""
    ray = camera.unproject(np.asarray(uv, float))[0]
    return transform_points(T_BODY_CAM, (ray / np.linalg.norm(ray) * range_m)[None])[0]


def _coverage_centroid(image: np.ndarray, background: float, foreground: float) -> tuple[np.ndarray, float]:
    """Area centroid (u, v) of the background-subtracted coverage and the covered area, px^2."""
    cov = (image - background) / (foreground - background)
    v, u = np.mgrid[0:image.shape[0], 0:image.shape[1]]
    area = cov.sum()
    return np.array([(cov * u).sum(), (cov * v).sum()]) / area, float(area)


def _polygon_centroid(uv: np.ndarray) -> np.ndarray:
    """Area centroid of a closed polygon (N, 2) (shoelace)."""
    x, y = uv[:, 0], uv[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    a = cross.sum() / 2
    return np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6 * a)


def _sphere_ellipse_center(camera: CameraModel, center_cam: np.ndarray, radius: float) -> np.ndarray:
    """Centre (u, v) of the exact pinhole silhouette of a sphere: the cone of rays d tangent to the sphere,
    (d . C)^2 = |d|^2 (|C|^2 - R^2), is the conic d^T M d = 0 with M = C C^T - (|C|^2 - R^2) I in normalised
    homogeneous coordinates; in pixels Q = K^-T M K^-1, whose centre solves Q[:2, :2] x = -Q[:2, 2]."""
    C = np.asarray(center_cam, float)
    M = np.outer(C, C) - (C @ C - radius ** 2) * np.eye(3)
    Kinv = np.linalg.inv(camera.K)
    Q = Kinv.T @ M @ Kinv
    return np.linalg.solve(Q[:2, :2], -Q[:2, 2])


def _tangent_circle(center_cam: np.ndarray, radius: float, n: int = 4096) -> np.ndarray:
    """(n, 3) points where rays from the camera centre touch the sphere (the silhouette's preimage)."""
    C = np.asarray(center_cam, float)
    D = np.linalg.norm(C)
    axis = C / D
    e1 = np.cross(axis, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rho = radius * np.sqrt(D ** 2 - radius ** 2) / D
    c = C * (1 - radius ** 2 / D ** 2)
    return c + rho * (np.cos(a)[:, None] * e1 + np.sin(a)[:, None] * e2)


def _heated_sphere_image(camera: CameraModel, uv, options=NO_BLUR):
    scene, wall, hot = _scene()
    center_body = _point_at_pixel(camera, uv, SPHERE_RANGE_M)
    scene.add_sphere(center_body, SPHERE_RADIUS_M, hot, owner="S1")
    image = render_thermal_clean(scene, camera, T_BODY_CAM, options)
    t_app = render.apparent_temperature_c(scene)
    center_cam = transform_points(invert(T_BODY_CAM), center_body[None])[0]
    return image, t_app[wall], t_app[hot], center_cam


# --- geometry -----------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("uv", [(161.0, 118.0), (24.3, 21.7), (296.6, 219.4)], ids=["centre", "corner", "corner2"])
def test_sphere_silhouette_centroid_is_the_ellipse_centre(uv):
    image, t_bg, t_hot, center_cam = _heated_sphere_image(PINHOLE, uv)
    measured, area = _coverage_centroid(image, t_bg, t_hot)
    ellipse = _sphere_ellipse_center(PINHOLE, center_cam, SPHERE_RADIUS_M)
    projected = PINHOLE.project(center_cam[None])[0]
    assert 250 < area < 400, area                                   # ~20 px across
    err = np.linalg.norm(measured - ellipse)
    assert err < CENTROID_TOL_PX, (measured, ellipse, err)
    # the silhouette centre is not the projected sphere centre: the perspective offset points away from the
    # principal point and grows towards the corners (about 0.03 px in the thermal corners for a 20 px sphere)
    offset = ellipse - projected
    measured_offset = measured - projected
    assert np.linalg.norm(measured_offset - offset) < CENTROID_TOL_PX
    radial = projected - PINHOLE.K[:2, 2]
    if np.linalg.norm(radial) > 100:
        assert np.linalg.norm(offset) > 0.025
        assert offset @ radial > 0
    else:
        assert np.linalg.norm(offset) < 0.005


def test_perspective_offset_grows_towards_the_corner():
    offsets = []
    for uv in [(161.3, 118.2), (90.0, 70.0), (24.3, 21.7)]:
        image, t_bg, t_hot, center_cam = _heated_sphere_image(PINHOLE, uv)
        measured, _ = _coverage_centroid(image, t_bg, t_hot)
        offsets.append(np.linalg.norm(measured - PINHOLE.project(center_cam[None])[0]))
    assert offsets[0] < 0.005 < offsets[1] < offsets[2], offsets


@pytest.mark.parametrize("uv", [(160.0, 120.0), (30.4, 25.8), (290.2, 30.9)], ids=["centre", "corner", "corner2"])
def test_sphere_silhouette_centroid_with_distortion(uv):
    image, t_bg, t_hot, center_cam = _heated_sphere_image(DISTORTED, uv)
    measured, _ = _coverage_centroid(image, t_bg, t_hot)
    truth = _polygon_centroid(DISTORTED.project(_tangent_circle(center_cam, SPHERE_RADIUS_M)))
    assert np.linalg.norm(measured - truth) < CENTROID_TOL_PX, (measured, truth)
    # sanity: off-centre, distortion really moves the sphere by pixels, so the test would see a pinhole render
    if np.linalg.norm(truth - DISTORTED.K[:2, 2]) > 100:
        assert np.linalg.norm(truth - _sphere_ellipse_center(DISTORTED, center_cam, SPHERE_RADIUS_M)) > 1.0


def test_blur_keeps_the_centroid():
    """A symmetric PSF conserves the first moment: the centroid moves by less than the tolerance."""
    uv = (40.2, 200.7)
    sharp, t_bg, t_hot, _ = _heated_sphere_image(DISTORTED, uv)
    blurred, _, _, _ = _heated_sphere_image(DISTORTED, uv, ThermalOptions(blur_sigma_px=0.6, vignetting_k=0.0))
    c_sharp, a_sharp = _coverage_centroid(sharp, t_bg, t_hot)
    c_blur, a_blur = _coverage_centroid(blurred, t_bg, t_hot)
    assert np.linalg.norm(c_sharp - c_blur) < 1e-3
    assert abs(a_sharp - a_blur) < 1e-6 * a_sharp
    assert np.abs(blurred - sharp).max() > 1.0                       # it is blurred


@pytest.mark.parametrize("camera", [PINHOLE, DISTORTED], ids=["pinhole", "distorted"])
def test_heated_disk_centroid_is_the_rim_polygon_centroid(camera):
    scene, wall, hot = _scene()
    center = _point_at_pixel(camera, (60.7, 185.3), 4.0)
    normal = np.array([-1.0, 0.6, 0.3])                              # ~35 deg off the viewing direction
    normal /= np.linalg.norm(normal)
    radius = 0.05                                                    # 100 mm heated plate, ~19 px
    scene.add_disk(center, normal, radius, hot, owner="D1")
    image = render_thermal_clean(scene, camera, T_BODY_CAM, NO_BLUR)
    t_app = render.apparent_temperature_c(scene)
    measured, _ = _coverage_centroid(image, t_app[wall], t_app[hot])
    e1 = np.cross(normal, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    a = np.linspace(0, 2 * np.pi, 4096, endpoint=False)
    rim_body = center + radius * (np.cos(a)[:, None] * e1 + np.sin(a)[:, None] * e2)
    rim_cam = transform_points(invert(T_BODY_CAM), rim_body)
    truth = _polygon_centroid(camera.project(rim_cam))
    assert np.linalg.norm(measured - truth) < CENTROID_TOL_PX, (measured, truth)


def test_quadrant_target_centroid_is_its_projected_centre():
    """A fronto-parallel quadrant target maps to the image by a similarity (pinhole), and its two hot quadrants
    are point-symmetric about the centre, so their coverage centroid is exactly the projected target centre."""
    scene, wall, hot = _scene()
    cold = scene.material("cold", reflectance=0.1, albedo=0.1, temperature_c=15.0, emissivity=0.95)
    center = _point_at_pixel(PINHOLE, (210.37, 65.81), 3.0)
    R = T_BODY_CAM[:3, :3]                                           # camera axes in the body frame
    scene.add_rect(center, R[:, 0], R[:, 1], 0.1, 0.1, hot, owner="Q1", pattern="quadrant", material2=cold)
    image, truth = render_thermal_clean(scene, PINHOLE, T_BODY_CAM, NO_BLUR, return_truth=True)
    t_app = render.apparent_temperature_c(scene)
    measured, area = _coverage_centroid(image, t_app[wall], t_app[hot])
    projected = PINHOLE.project(transform_points(invert(T_BODY_CAM), center[None]))[0]
    assert np.linalg.norm(measured - projected) < CENTROID_TOL_PX, (measured, projected)
    # the internal quadrant edges are anti-aliased too (a material change inside one primitive)
    assert truth.supersampled[int(round(projected[1])), int(round(projected[0]))]
    side_px = 0.2 * FX / 3.0
    assert abs(area - side_px ** 2 / 2) < 0.01 * side_px ** 2


def test_coverage_matches_the_thermal_silhouette():
    scene, wall, hot = _scene()
    center_body = _point_at_pixel(DISTORTED, (250.5, 60.2), SPHERE_RANGE_M)
    scene.add_sphere(center_body, SPHERE_RADIUS_M, hot, owner="S1")
    cov = render_coverage(scene, DISTORTED, T_BODY_CAM, [1])
    image = render_thermal_clean(scene, DISTORTED, T_BODY_CAM, NO_BLUR)
    t_app = render.apparent_temperature_c(scene)
    np.testing.assert_allclose((image - t_app[wall]) / (t_app[hot] - t_app[wall]), cov, atol=1e-9)


def test_shadow_segments_match_plain_raycast():
    """The culled shadow test answers "blocked before max_t?" exactly as a plain cast over all primitives."""
    rng = np.random.default_rng(3)
    scene, wall, hot = _scene()
    scene.add_rect([4.0, 0.0, 0.0], [1, 0, 0], [0, 1, 0], 5.0, 5.0, wall, owner="floor")
    for _ in range(12):
        scene.add_sphere(rng.uniform([2, -1.5, 0.2], [7, 1.5, 2.0]), rng.uniform(0.03, 0.3), hot)
        scene.add_disk(rng.uniform([2, -1.5, 0.2], [7, 1.5, 2.0]), rng.normal(size=3), rng.uniform(0.03, 0.3), hot)
    scene.add_cylinder([3.0, 0.5, 0.0], [0, 0, 1], 0.2, 1.5, hot)
    scene.add_box([3.5, -0.8, 0.4], np.eye(3), [0.3, 0.2, 0.4], wall)
    light = np.array([0.5, 1.0, 3.0])
    dirs = rng.normal([1, 0, -0.3], 0.3, size=(20000, 3))
    tiles = rng.integers(0, 50, size=len(dirs))
    plain = scene.raycast(light, dirs)
    max_t = np.where(np.isfinite(plain.t), plain.t, 10.0) * rng.uniform(0.5, 1.5, size=len(dirs))
    blocked = render._blocked(scene, light, dirs, max_t, tiles)
    np.testing.assert_array_equal(blocked, plain.t < max_t)
    assert 0.2 < blocked.mean() < 0.8                                # both answers occur


# --- thermal radiometry -------------------------------------------------------------------------------------------

def test_thermal_counts_noise_level_and_convention():
    scene, wall, hot = _scene()
    center_body = _point_at_pixel(PINHOLE, (60.0, 60.0), SPHERE_RANGE_M)
    scene.add_sphere(center_body, SPHERE_RADIUS_M, hot, owner="S1")
    options = ThermalOptions()
    clean, truth = render_thermal_clean(scene, PINHOLE, T_BODY_CAM, options, return_truth=True)
    counts = thermal_counts(clean, np.random.default_rng(1), options)
    assert counts.dtype == np.uint16 and counts.shape == (240, 320)
    # NETD 50 mK = 5 centikelvin counts. Over the central 60 x 60 pixels the fixed radial pattern (0.1 K at the
    # corners) changes by < 5 mK (r^2 < 0.045), i.e. < 0.15 count rms; rounding adds 1/12 count^2; the std of 3600
    # samples is known to 1.2%, so 15% is a loose bound.
    flat = counts[90:150, 130:190].astype(float)
    assert truth.prim[90:150, 130:190].max() == 0                    # only the wall there
    assert abs(flat.std() - 5.0) < 0.15 * 5.0, flat.std()
    # differences of two captures cancel the scene and the fixed pattern: std / sqrt(2) = NETD
    counts2 = thermal_counts(clean, np.random.default_rng(2), options)
    diff = counts.astype(float) - counts2
    assert abs(diff.std() / np.sqrt(2) - 5.0) < 0.15 * 5.0
    # centikelvin: value = 100 * T[C] + 27315
    t_app = render.apparent_temperature_c(scene)
    pattern_k = options.vignetting_k * render._radial2(counts.shape)[90:150, 130:190].mean()
    assert abs(celsius_from_counts(flat).mean() - (t_app[wall] + pattern_k)) < 0.005   # 5 counts / sqrt(3600) = 1 mK
    assert abs(flat.mean() - round(100 * (t_app[wall] + pattern_k + 273.15))) < 0.5
    # the heated sphere is warmer than the wall by its apparent contrast (~11.6 K)
    hot_px = counts[truth.prim == 1].astype(float)
    assert celsius_from_counts(np.median(hot_px)) - t_app[wall] > 10.0


def test_thermal_sky_and_fixed_pattern():
    scene = Scene(ambient_c=10.0)                                    # nothing to hit: all sky
    clean = render_thermal_clean(scene, PINHOLE, T_BODY_CAM)
    np.testing.assert_allclose(clean, -15.0)
    options = ThermalOptions(netd_k=0.0, vignetting_k=-0.3)
    counts = thermal_counts(clean, np.random.default_rng(0), options)
    corner, centre = celsius_from_counts(counts[0, 0]), celsius_from_counts(counts[120, 160])
    assert corner - centre == pytest.approx(-0.3, abs=0.011)


# --- visible ------------------------------------------------------------------------------------------------------

def _visible_scene(light_from_sphere=(-1.0, 2.0, 0.5)):
    """A 0.3 m sphere 3 m ahead; by default the light is up and to the left (body +y), so the left of the sphere
    (small u) is lit."""
    scene, wall, hot = _scene()
    center_body = _point_at_pixel(PINHOLE, (160.0, 120.0), 3.0)
    scene.add_sphere(center_body, 0.15, hot, owner="S1")
    options = VisibleOptions(light_body=center_body + light_from_sphere, light_power=6.0, vignetting=0.0)
    return scene, options


def test_visible_shading_and_noise():
    scene, options = _visible_scene()
    clean, truth = render_visible_clean(scene, PINHOLE, T_BODY_CAM, options, return_truth=True)
    gray = visible_gray(clean, np.random.default_rng(5), options)
    assert gray.dtype == np.uint8 and gray.shape == (240, 320)
    sphere = truth.prim == 1
    v, u = np.nonzero(sphere)
    u0 = u.mean()
    left = clean[v[u < u0 - 5], u[u < u0 - 5]].mean()
    right = clean[v[u > u0 + 5], u[u > u0 + 5]].mean()
    assert left > right + 30, (left, right)
    # noise: std of (capture - clean) on unclipped pixels; rounding adds 1/12 level^2
    ok = (clean > 10) & (clean < 245)
    resid = gray[ok] - clean[ok]
    assert abs(resid.std() - options.noise_sigma) < 0.1 * options.noise_sigma, resid.std()
    assert abs(resid.mean()) < 0.1


def test_visible_shadow_on_the_wall():
    scene, options = _visible_scene(light_from_sphere=(-3.0, 0.8, 0.5))     # behind the camera, a little left
    clean, truth = render_visible_clean(scene, PINHOLE, T_BODY_CAM, options, return_truth=True)
    no_shadow = render_visible_clean(scene, PINHOLE, T_BODY_CAM, VisibleOptions(
        light_body=options.light_body, light_power=options.light_power, shadows=False, vignetting=0.0))
    wall = truth.prim == 0
    darker = wall & (clean < no_shadow - 1.0)
    assert darker.sum() > 50                                         # the sphere's shadow falls on the wall
    # the shadow lies opposite the light: right of the sphere in the image
    assert np.nonzero(darker)[1].mean() > np.nonzero(truth.prim == 1)[1].mean()
    # elsewhere equal, up to pixels anti-aliased in one render only (shadow edges): 1e-5 grey levels
    assert np.all(clean <= no_shadow + 1e-3)


# --- determinism and speed ----------------------------------------------------------------------------------------

def test_determinism_for_a_seed():
    scene, options = _visible_scene()
    a = render_visible_clean(scene, DISTORTED, T_BODY_CAM, options)
    b = render_visible_clean(scene, DISTORTED, T_BODY_CAM, options)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(visible_gray(a, np.random.default_rng(7), options),
                                  visible_gray(b, np.random.default_rng(7), options))
    assert np.any(visible_gray(a, np.random.default_rng(7), options)
                  != visible_gray(a, np.random.default_rng(8), options))
    t = render_thermal_clean(scene, DISTORTED, T_BODY_CAM)
    np.testing.assert_array_equal(thermal_counts(t, np.random.default_rng(7)),
                                  thermal_counts(t, np.random.default_rng(7)))


def test_full_thermal_render_with_truth():
    """The case tools/bench_speed.py times: a second render (warm ray cache) returns the same image."""
    scene, wall, hot = _scene()
    for i in range(6):
        scene.add_sphere(_point_at_pixel(DISTORTED, (40 + 45 * i, 60 + 20 * i), 5.0), SPHERE_RADIUS_M, hot)
    first = render_thermal_clean(scene, DISTORTED, T_BODY_CAM)        # builds the per-camera ray cache
    image, truth = render_thermal_clean(scene, DISTORTED, T_BODY_CAM, return_truth=True)
    assert isinstance(truth, RenderTruth) and image.shape == (240, 320)
    np.testing.assert_array_equal(image, first)
