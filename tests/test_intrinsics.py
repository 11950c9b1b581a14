"""lasercal intrinsics: boards rendered by the simulator (thermal 16-bit low-contrast blurred, visible 8-bit) with
known cameras; the recovered intrinsics must agree with the truth within ~3 reported standard deviations.

Rendered sets are small and cached at module scope; frame selection and outlier tests use exact projections of the
board with Gaussian pixel noise (no rendering), so the whole file runs in well under 90 s.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lasercal.cli import main
from lasercal.geometry.camera import CameraModel
from lasercal.geometry.pose import T_from_R_t, look_at
from lasercal.image.boards import find_board, parse_board
from lasercal.image.intrinsics import BoardView, IntrinsicsOptions, calibrate
from lasercal.image.load import to_detection_u8
from lasercal.sim.render import (ThermalOptions, VisibleOptions, render_thermal_clean, render_visible_clean,
                                 thermal_counts, visible_gray)
from lasercal.sim.scene import Scene

cv2 = pytest.importorskip("cv2")

# THERMAL-EYE-like 320 x 240, 24 x 18 deg, strong barrel distortion; Basler-like 1278 x 958 visible camera
FX_T, FY_T = 160 / np.tan(np.radians(12)), 120 / np.tan(np.radians(9))
THERMAL = CameraModel(320, 240, [[FX_T, 0, 161.3], [0, FY_T, 118.2], [0, 0, 1]], [-0.28, 0.12, 0.0009, -0.0006, 0.0])
VISIBLE = CameraModel(1278, 958, [[1105.0, 0, 641.7], [0, 1103.2, 476.4], [0, 0, 1]],
                      [-0.21, 0.09, 0.0004, -0.0007, 0.0])
T_BODY_CAM = look_at([0.1, -0.05, 1.0], [7.0, 0.6, 1.3])
BOARD = parse_board("chessboard:9x6:0.05")
SIGMA_LIMIT = 3.5      # |error| / reported sigma allowed (a 3-sigma test with a little room for render bias)


def _T_cam_board(rng, camera, half_w, half_h, fill=(0.55, 0.85), tilt_deg=35.0) -> np.ndarray:
    """A random board-centre pose in the camera frame with the whole board (half sizes, m) in view."""
    for _ in range(500):
        d = camera.fx * 2 * half_w / (rng.uniform(*fill) * camera.width)
        R = Rotation.from_euler("xyz", [rng.uniform(-tilt_deg, tilt_deg), rng.uniform(-tilt_deg, tilt_deg),
                                        rng.uniform(-30, 30)], degrees=True).as_matrix()
        c = camera.unproject([[rng.uniform(0.2, 0.8) * camera.width, rng.uniform(0.2, 0.8) * camera.height]])[0] * d
        corners = np.array([[sx * half_w, sy * half_h, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
        if camera.in_image(camera.project(corners @ R.T + c), margin_px=0.02 * camera.width).all():
            return T_from_R_t(R, c)
    raise RuntimeError("no board pose found")


def _render_chessboard(camera, modality, T_cam_center, rng, *, contrast_k=2.0, blur_px=1.0, noise=0.05, S=4):
    """One rendered view of BOARD; returns (image, truth (54, 2) pixels in OpenCV corner order of BOARD)."""
    scene = Scene(ambient_c=15.0)
    a = scene.ambient_c
    if modality == "thermal":   # heated board (e 0.95) with low-emissivity foil squares and border
        t_board = a + contrast_k / 0.7
        m1 = scene.material("heated", reflectance=0.5, albedo=0.1, temperature_c=t_board, emissivity=0.95)
        m2 = scene.material("foil", reflectance=0.9, albedo=0.9, temperature_c=t_board, emissivity=0.25)
    else:
        m1 = scene.material("black", reflectance=0.1, albedo=0.06, temperature_c=a, emissivity=0.95)
        m2 = scene.material("white", reflectance=0.9, albedo=0.9, temperature_c=a, emissivity=0.95)
    wall = scene.material("wall", reflectance=0.5, albedo=0.35, temperature_c=a + 0.5, emissivity=0.93)
    sq, nu, nv = BOARD.pitch_m, BOARD.cols + 1, BOARD.rows + 1
    T_body_center = T_BODY_CAM @ T_cam_center
    R, c = T_body_center[:3, :3], T_body_center[:3, 3]
    scene.add_rect(c, R[:, 0], R[:, 1], (nu / 2 + 0.8) * sq, (nv / 2 + 0.8) * sq, m1, owner="board",
                   pattern="checker", material2=m2, pattern_params=(nu, nv, sq))
    back = T_BODY_CAM[:3, :3] @ [0, 0, 3 * T_cam_center[2, 3] + 2] + T_BODY_CAM[:3, 3]
    scene.add_rect(back, T_BODY_CAM[:3, 0], T_BODY_CAM[:3, 1], 60, 60, wall, owner="wall")
    origin = np.array([-(nu / 2 - 1) * sq, -(nv / 2 - 1) * sq, 0.0])     # first inner corner, centre coordinates
    truth = camera.project((BOARD.object_points() + origin) @ T_cam_center[:3, :3].T + T_cam_center[:3, 3])
    if modality == "thermal":
        opt = ThermalOptions(blur_sigma_px=blur_px, netd_k=noise, supersample=S)
        img = thermal_counts(render_thermal_clean(scene, camera, T_BODY_CAM, opt), rng, opt)
    else:
        opt = VisibleOptions(light_power=0.0, ambient=0.85, shadows=False, blur_sigma_px=blur_px, noise_sigma=noise,
                             supersample=S, vignetting=0.1)
        img = visible_gray(render_visible_clean(scene, camera, T_BODY_CAM, opt), rng, opt)
    return img, truth


_CACHE: dict = {}


def _views(modality: str):
    """Cached rendered views: thermal 12 (16-bit, 2 K contrast, PSF 1 px, NETD 50 mK), visible 6 (8-bit)."""
    if modality not in _CACHE:
        rng = np.random.default_rng({"thermal": 21, "visible": 22}[modality])
        camera = THERMAL if modality == "thermal" else VISIBLE
        n = 12 if modality == "thermal" else 6
        half = ((BOARD.cols + 1) / 2 + 0.8) * BOARD.pitch_m, ((BOARD.rows + 1) / 2 + 0.8) * BOARD.pitch_m
        out = []
        for _ in range(n):
            T = _T_cam_board(rng, camera, *half)
            if modality == "thermal":
                out.append(_render_chessboard(camera, modality, T, rng))
            else:
                out.append(_render_chessboard(camera, modality, T, rng, blur_px=0.7, noise=2.0, S=3))
        _CACHE[modality] = out
    return _CACHE[modality]


def _check_within_sigma(result, camera, label):
    for key, true in (("fx", camera.fx), ("fy", camera.fy), ("cx", camera.cx), ("cy", camera.cy)):
        est = getattr(result.camera, key)
        err, sigma = est - true, result.std[key]
        print(f"{label} {key}: error {err:+.3f} px, sigma {sigma:.3f} px ({abs(err) / sigma:.1f} sigma)")
        assert abs(err) <= SIGMA_LIMIT * sigma, f"{label} {key}: error {err:+.3f} px > {SIGMA_LIMIT} x {sigma:.3f}"


# --- preprocessing -------------------------------------------------------------------------------------------------

def test_integer_stretch_matches_the_float_percentile_formula():
    """The histogram stretch of 8- and 16-bit frames (issue 11: 10x faster) gives the same pixels as np.percentile
    and the float formula."""
    from lasercal.image.load import to_detection_u8

    rng = np.random.default_rng(3)
    for k in range(40):
        dtype, top = (np.uint8, 255) if k % 2 else (np.uint16, int(rng.integers(2, 65535)))
        a = rng.integers(0, top, (int(rng.integers(1, 90)), int(rng.integers(1, 120)))).astype(dtype)
        if k % 7 == 0:
            a[:] = a.flat[0]                                     # a flat frame
        lo_p, hi_p = ((1.0, 99.0), (0.0, 100.0), (2.5, 97.5))[k % 3]
        f = a.astype(np.float32)
        lo, hi = np.percentile(f, [lo_p, hi_p])
        hi = hi if hi > lo else lo + 1.0
        expected = np.clip((f - lo) * (255.0 / (hi - lo)) + 0.5, 0, 255).astype(np.uint8)
        assert np.array_equal(to_detection_u8(a, percentiles=(lo_p, hi_p)), expected), (k, dtype)


@pytest.mark.parametrize("tilt_deg, range_m", [(30, 0.6), (45, 0.6), (60, 0.6), (60, 0.8)])
def test_large_tilted_distorted_board_images_pass_the_smooth_fit_limit(tilt_deg, range_m):
    """A 9x6 board filling a 4000x3000 image (f 2200 px, k1 -0.2), tilted: exact projections fit the cubic board
    surface only to 6-24 px RMS, above the 3 px that suits VGA images, and are still a board (the limit grows with
    the squares: a tenth of one)."""
    from lasercal.image.chessboard import MAX_SMOOTH_FIT_RMS_PX, smooth_fit_limit_px
    from lasercal.image.corner_refine import smooth_fit_residuals

    ij = np.array([(i, j) for j in range(6) for i in range(9)], float)
    obj = np.column_stack([(ij - [4, 2.5]) * 0.1, np.zeros(len(ij))])
    K = np.array([[2200.0, 0, 2000], [0, 2200, 1500], [0, 0, 1]])
    rvec = np.radians([tilt_deg, tilt_deg / 2, 0.0])
    uv, _ = cv2.projectPoints(obj, rvec, np.array([0, 0, range_m]), K, np.array([-0.2, 0, 0, 0, 0.0]))
    uv = uv.reshape(-1, 2)
    assert np.all((uv > 0) & (uv < [4000, 3000]))
    res, dof = smooth_fit_residuals(uv, ij)
    rms = float(np.sqrt((res ** 2).sum() / dof))
    assert MAX_SMOOTH_FIT_RMS_PX < rms <= smooth_fit_limit_px(uv, ij)


def test_scrambled_whole_board_grid_is_rejected_by_its_fit():
    """findChessboardCornersSB on a sub-board spec (4x3 on this 9x6 board) returns grids that change from call to
    call; this one (seen in the thermal view below) is convex and evenly spaced enough for the relative checks, and
    fits no smooth board image: 8.7 px RMS."""
    from lasercal.image.chessboard import _refined_and_checked, grid_positions
    from lasercal.image.load import to_detection_u8

    img, _ = _views("thermal")[0]
    gray = to_detection_u8(img, percentiles=(1.0, 99.0))
    uv = np.array([[230.6, 155.6], [208.4, 155.4], [186.5, 155.2], [164.9, 155.0], [254.3, 134.2], [210.1, 134.1],
                   [167.0, 134.0], [125.3, 133.9], [258.8, 52.4], [214.9, 73.0], [130.2, 93.9], [64.4, 132.1]])
    small = parse_board("chessboard:4x3:0.05")
    found = _refined_and_checked(gray, uv, grid_positions(small), True, "findChessboardCornersSB", small, prune=False)
    print(found.reason)
    assert not found.found and "scrambled grid" in found.reason


def test_to_detection_u8_stretches_low_contrast_without_moving_pixels():
    rng = np.random.default_rng(0)
    raw = (29000 + rng.normal(0, 5, (60, 80))).astype(np.uint16)
    raw[20:40, 30:50] += 200                                  # a 2 K warm square
    out = to_detection_u8(raw)
    assert out.dtype == np.uint8 and out.shape == raw.shape
    assert out[25:35, 35:45].mean() > 200 and out[:10, :10].mean() < 60
    inv = to_detection_u8(raw, invert=True)
    assert np.array_equal(inv, 255 - out)
    naive = (raw >> 8).astype(np.uint8)                       # what a plain 16 -> 8 bit conversion shows
    assert np.ptp(naive[15:45, 25:55]) <= 1
    assert to_detection_u8(raw, clahe=True).shape == raw.shape


def test_board_spec_errors():
    from lasercal.errors import InputError

    assert parse_board("acircles:4x11:0.02").object_points()[4].tolist() == [0.02, 0.02, 0.0]
    for bad in ("chess:9x6:0.05", "chessboard:9x6", "chessboard:9*6:0.05", "chessboard:9x6:50"):
        with pytest.raises(InputError):
            parse_board(bad)


# --- rendered boards -----------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_thermal_corners_detected_and_accurate():
    found, errs = 0, []
    for img, truth in _views("thermal"):
        assert img.dtype == np.uint16 and np.ptp(img) < 600     # low contrast: a few hundred counts
        det = find_board(img, BOARD)
        if det is None:
            continue
        found += 1
        d = np.linalg.norm(det.image_points[:, None] - truth[None], axis=2)
        errs.append(d.min(axis=1))
    all_err = np.concatenate(errs)
    print(f"thermal: {found}/{len(_views('thermal'))} boards found, corner RMS {np.sqrt((all_err ** 2).mean()):.3f} px,"
          f" max {all_err.max():.3f} px")
    assert found >= 10
    assert np.sqrt((all_err ** 2).mean()) < 0.15 and all_err.max() < 0.5


@pytest.mark.slow
@pytest.mark.parametrize("modality", ["thermal", "visible"])
def test_intrinsics_recovered_within_sigma(modality):
    camera = THERMAL if modality == "thermal" else VISIBLE
    views = []
    for k, (img, _) in enumerate(_views(modality)):
        det = find_board(img, BOARD, percentiles=(1, 99) if modality == "thermal" else None)
        views.append(BoardView(f"{modality}_{k:02d}", *(det.image_points, det.object_points) if det else (None, None)))
    result = calibrate(views, BOARD, (camera.width, camera.height))
    print(f"{modality}: RMS {result.rms_px:.3f} px, {len(result.used)} views, rejected {result.rejected_counts()}")
    assert result.rms_px < 0.2
    _check_within_sigma(result, camera, modality)


@pytest.mark.slow
def test_cli_thermal(tmp_path, capsys):
    from lasercal.model.intrinsics import load_camera_info

    paths = []
    for k, (img, _) in enumerate(_views("thermal")):
        p = tmp_path / f"th_{k:02d}.png"
        assert cv2.imwrite(str(p), img)
        paths.append(str(p))
    out, ocv, cov = tmp_path / "thermal.yaml", tmp_path / "thermal_cv.yaml", tmp_path / "coverage.png"
    rc = main(["intrinsics", *paths, "--board", "chessboard:9x6:0.05", "--out", str(out), "--opencv", str(ocv),
               "--coverage", str(cov), "--thermal", "--invert", "--clahe"])
    text = capsys.readouterr().out
    print(text)
    assert rc == 0
    assert text.startswith("RMS reprojection error") and "views used" in text and "fx " in text and " ± " in text
    cam = load_camera_info(out)
    assert cam.width == 320 and abs(cam.fx - FX_T) < 10
    fs = cv2.FileStorage(str(ocv), cv2.FILE_STORAGE_READ)
    assert np.allclose(fs.getNode("camera_matrix").mat(), cam.K)
    assert fs.getNode("distortion_coefficients").mat().size == 5
    assert fs.getNode("image_width").real() == 320
    fs.release()
    assert cov.stat().st_size > 10_000 and cov.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# --- bad input -----------------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_cli_board_never_found(tmp_path, capsys):
    img, _ = _views("thermal")[0]
    paths = []
    for k in range(3):
        p = tmp_path / f"t{k}.png"
        cv2.imwrite(str(p), img)
        paths.append(str(p))
    # a spec with fewer corners than the board: every view holds a larger grid, none is taken
    rc = main(["intrinsics", *paths, "--board", "chessboard:4x3:0.05", "--out", str(tmp_path / "c.yaml"),
               "--thermal", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("error: ") and len(err.strip().splitlines()) == 1, err
    assert "t0.png" in err and "COLSxROWS" in err and "--invert" in err and "fewer inner corners" in err, err
    assert not (tmp_path / "c.yaml").exists()


@pytest.mark.slow
def test_cli_bad_files(tmp_path, capsys):
    good = tmp_path / "a.png"
    cv2.imwrite(str(good), np.full((240, 320), 29000, np.uint16))
    odd = tmp_path / "odd.png"
    cv2.imwrite(str(odd), np.full((480, 640), 29000, np.uint16))
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"\x89PNG\r\n\x1a\n not really")
    base = ["--board", "chessboard:9x6:0.05", "--out", str(tmp_path / "c.yaml")]
    cases = [([good, good.with_name("b.png"), odd], "odd.png", "640x480"),
             ([good, broken], "broken.png", "not a readable image"),
             ([good, tmp_path / "missing.png"], "missing.png", "not found")]
    cv2.imwrite(str(good.with_name("b.png")), np.full((240, 320), 29000, np.uint16))
    for files, name, words in cases:
        rc = main(["intrinsics", *map(str, files), *base, "--thermal"])
        err = capsys.readouterr().err
        assert rc == 2, err
        assert err.startswith("error: ") and name in err and words in err, err


# --- solver on exact projections -------------------------------------------------------------------------------------

def _synthetic_views(n, rng, sigma_px=0.1, camera=THERMAL):
    obj = BOARD.object_points()
    half = (np.ptp(obj[:, 0]) / 2, np.ptp(obj[:, 1]) / 2)
    views = []
    for k in range(n):
        T = _T_cam_board(rng, camera, *half, fill=(0.4, 0.9), tilt_deg=45)
        p = (obj - obj.mean(axis=0)) @ T[:3, :3].T + T[:3, 3]
        uv = camera.project(p) + rng.normal(0, sigma_px, (len(obj), 2))
        views.append(BoardView(f"f{k:03d}", uv, obj))
    return views


def test_outlier_view_rejected():
    rng = np.random.default_rng(3)
    views = _synthetic_views(15, rng)
    bad = views[4]
    views[4] = BoardView(bad.name, bad.image_points + rng.normal(0, 1.5, bad.image_points.shape), bad.object_points)
    views.append(BoardView("blank"))
    result = calibrate(views, BOARD, (320, 240), IntrinsicsOptions(bootstrap=0))
    assert {r.name: r.reason for r in result.rejected} == {"f004": "outlier", "blank": "board not found"}
    _check_within_sigma(result, THERMAL, "outlier test")


@pytest.mark.slow
def test_frame_selection_within_noise_of_all():
    rng = np.random.default_rng(4)
    views = _synthetic_views(120, rng)        # 300 views: selection 0.6 s, calibrating all 300 ~27 s
    full = calibrate(views, BOARD, (320, 240), IntrinsicsOptions(bootstrap=0))
    sel = calibrate(views, BOARD, (320, 240), IntrinsicsOptions(max_views=24, bootstrap=0))
    s = sel.selection
    print(f"selection: {s.n_selected} of {s.n_candidates} in {s.seconds:.2f} s (calibrate total {sel.seconds:.2f} s, "
          f"all {s.n_candidates}: {full.seconds:.2f} s), log det ratio {s.logdet_ratio:.2f}")
    assert s.n_selected == 24 and len(sel.used) <= 24    # its speed: tools/bench_speed.py
    for key in ("fx", "fy", "cx", "cy"):
        diff = getattr(sel.camera, key) - getattr(full.camera, key)
        print(f"  {key}: selected - all = {diff:+.3f} px, sigma(selected) {sel.std[key]:.3f}, "
              f"sigma(all) {full.std[key]:.3f}")
        assert abs(diff) < 3 * sel.std[key]
    # D-optimal beats the same number of evenly spaced views on the determinant of the covariance
    even = calibrate(views[::5], BOARD, (320, 240), IntrinsicsOptions(bootstrap=0))
    assert np.linalg.slogdet(sel.covariance)[1] < np.linalg.slogdet(even.covariance)[1]
    _check_within_sigma(sel, THERMAL, "selected")


@pytest.mark.slow
def test_std_matches_own_jacobian_and_equidistant_runs():
    rng = np.random.default_rng(5)
    views = _synthetic_views(20, rng)
    r = calibrate(views, BOARD, (320, 240), IntrinsicsOptions(bootstrap=0))
    own = np.sqrt(np.diag(r.covariance))
    opencv = np.array([r.std[k] for k in r.param_names])
    assert np.allclose(own, opencv, rtol=0.05), (own, opencv)
    fish = CameraModel(320, 240, THERMAL.K, [0.02, -0.01, 0.003, 0.0], "equidistant")
    rf = calibrate(_synthetic_views(20, rng, camera=fish), BOARD, (320, 240),
                   IntrinsicsOptions(model="equidistant", bootstrap=0))
    _check_within_sigma(rf, fish, "equidistant")


@pytest.mark.slow
def test_rendered_tutorial_like_views_corners_against_truth(tmp_path):
    """13 rendered views like OpenCV's samples (640x480, 9x6 board of 25 mm, f 533 px, the samples' strong barrel
    distortion, blur, noise, JPEG): lasercal's corners are within a few hundredths of a pixel of the truth and its
    calibration within 0.3 px of the true fx, fy, cx, cy; the tutorial's cornerSubPix (11, 11) window misplaces
    corners by pixels on the same images (why tests/test_intrinsics_real.py does not hold lasercal to the
    tutorial's published numbers)."""
    import cv2

    from lasercal.image.board_views import DetectionAids, find_views
    from lasercal.sim.boards import BoardImaging, random_board_pose, render_board

    cam = CameraModel(640, 480, np.array([[533.0, 0, 342.0], [0, 533.0, 234.0], [0, 0, 1]]),
                      np.array([-0.28, 0.03, 0.001, 0.0, 0.16]))
    board = parse_board("chessboard:9x6:0.025")
    obj = np.zeros((54, 3), np.float32)
    obj[:, :2] = np.mgrid[0:9, 0:6].T.reshape(-1, 2) * 0.025
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
    rng = np.random.default_rng(100)
    paths, truth, tutorial = [], [], []
    while len(paths) < 13:
        T = random_board_pose(cam, board, rng, tilt_deg=45)
        r = render_board(cam, T, board, BoardImaging(blur_sigma_px=0.9, noise=2.0, jpeg_quality=90), rng)
        ok, c = cv2.findChessboardCorners(r.image, (9, 6))
        if not (r.visible.all() and ok):
            continue
        t = cv2.cornerSubPix(r.image, c, (11, 11), (-1, -1), criteria).reshape(-1, 2).astype(float)
        true_uv = r.corners_uv.reshape(-1, 2)
        truth.append(min((true_uv, true_uv[::-1]), key=lambda a: np.abs(a - t).mean()))
        tutorial.append(t)
        paths.append(tmp_path / f"v{len(paths):02d}.png")
        cv2.imwrite(str(paths[-1]), r.image)
    ours = []
    for fd, true_uv in zip(find_views(paths, board, DetectionAids(), jobs=1), truth):
        uv, ob = fd.view.image_points.reshape(-1, 2), fd.view.object_points.reshape(-1, 3)
        order = np.lexsort((np.round(ob[:, 0] / 0.025), np.round(ob[:, 1] / 0.025)))
        ours.append(min((uv[order], uv[order][::-1]), key=lambda a: np.abs(a - true_uv).mean()))

    def calibrated(corners):
        _, K, *_ = cv2.calibrateCamera([obj] * 13, [c.astype(np.float32).reshape(-1, 1, 2) for c in corners],
                                       (640, 480), None, None)
        return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]]) - [533.0, 533.0, 342.0, 234.0]

    err_ours = np.linalg.norm(np.array(ours) - np.array(truth), axis=2)
    err_tut = np.linalg.norm(np.array(tutorial) - np.array(truth), axis=2)
    d_ours, d_tut = calibrated(ours), calibrated(tutorial)
    print(f"corner error mean / max: lasercal {err_ours.mean():.3f} / {err_ours.max():.2f} px, 11 px window "
          f"{err_tut.mean():.3f} / {err_tut.max():.2f} px; fx fy cx cy - truth: lasercal {np.round(d_ours, 2)}, "
          f"11 px window {np.round(d_tut, 2)}")
    assert err_ours.mean() < 0.05 and err_ours.max() < 0.3
    assert np.abs(d_ours).max() < 0.3
    assert err_tut.max() > 1.0 and np.abs(d_tut).max() > np.abs(d_ours).max()
