"""Never a wrong calibration with exit 0: correspondence checks, the outlier floor, plausibility, the fix flags and
the honesty of the reported sigmas.

Views here are exact projections of the board through a known camera with Gaussian pixel noise (no rendering,
fast), except the CLI cases, which render a few boards with lasercal/sim/boards.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from lasercal.cli import main
from lasercal.errors import DegenerateError
from lasercal.geometry.camera import CameraModel
from lasercal.image.boards import parse_board
from lasercal.image.intrinsics import BoardView, IntrinsicsOptions, calibrate, view_problem
from lasercal.image.plausibility import check_plausibility
from lasercal.sim.boards import BoardImaging, random_board_pose, render_board

cv2 = pytest.importorskip("cv2")

CAMERA = CameraModel(320, 240, [[300.0, 0, 161.2], [0, 301.0, 119.4], [0, 0, 1]], [-0.3, 0.12, 0.001, -0.0005, 0])
BOARD = parse_board("chessboard:9x6:0.05")
NO_BOOT = IntrinsicsOptions(bootstrap=0)


def _views(n, rng, sigma_px=0.05, camera=CAMERA, tilt_deg=45.0):
    obj = BOARD.object_points()
    out = []
    for k in range(n):
        T = random_board_pose(camera, BOARD, rng, tilt_deg=tilt_deg, fill=(0.45, 0.85))
        uv = camera.project(obj @ T[:3, :3].T + T[:3, 3]) + rng.normal(0, sigma_px, (len(obj), 2))
        out.append(BoardView(f"v{k:03d}", uv, obj))
    return out


# --- correspondences fed to the calibration step ----------------------------------------------------------------

def test_shuffled_corners_are_rejected_with_the_reason():
    rng = np.random.default_rng(1)
    views = _views(12, rng)
    bad = views[3]
    perm = rng.permutation(len(bad.image_points))
    views[3] = BoardView(bad.name, bad.image_points[perm], bad.object_points)
    swapped = views[5].image_points.copy()
    swapped[[10, 11]] = swapped[[11, 10]]                   # two neighbouring corners exchanged
    views[5] = BoardView(views[5].name, swapped, views[5].object_points)
    assert "out of order" in view_problem(views[3].image_points, views[3].object_points)
    result = calibrate(views, BOARD, (320, 240), NO_BOOT)
    reasons = {r.name: r.reason for r in result.rejected}
    print(reasons, [r.detail for r in result.rejected])
    assert reasons == {"v003": "corners out of order", "v005": "corners out of order"}
    assert check_plausibility(result).passed


def test_all_views_shuffled_is_an_error_not_a_calibration():
    rng = np.random.default_rng(2)
    views = [BoardView(v.name, v.image_points[rng.permutation(len(v.image_points))], v.object_points)
             for v in _views(8, rng)]
    with pytest.raises(DegenerateError) as exc:
        calibrate(views, BOARD, (320, 240), NO_BOOT)
    assert exc.value.exit_code == 2 and "corners out of order: 8" in str(exc.value)


def test_mirrored_labels_give_the_same_intrinsics():
    """A consistently mirrored labelling is the board turned over (a proper rotation of its points): a plausible,
    identical result."""
    rng = np.random.default_rng(3)
    views = _views(12, rng)
    width = BOARD.object_points()[:, 0].max()
    mirrored = [BoardView(v.name, v.image_points, v.object_points * [-1, 1, 1] + [width, 0, 0]) for v in views]
    a = calibrate(views, BOARD, (320, 240), NO_BOOT)
    b = calibrate(mirrored, BOARD, (320, 240), NO_BOOT)
    assert not b.rejected
    for k in ("fx", "fy", "cx", "cy"):
        assert abs(getattr(a.camera, k) - getattr(b.camera, k)) < 1e-3 * a.std[k], k


def test_clean_set_loses_no_view():
    """23 clean views: their errors spread 2-3x around a small median, and none is an outlier (the floor)."""
    rng = np.random.default_rng(4)
    views = _views(23, rng, sigma_px=0.04)
    # make the spread realistic: a few views with 3x the noise of the others (still clean)
    for k in (2, 7, 13, 19):
        v = views[k]
        views[k] = BoardView(v.name, v.image_points + rng.normal(0, 0.1, v.image_points.shape), v.object_points)
    result = calibrate(views, BOARD, (320, 240), NO_BOOT)
    errs = np.array(list(result.per_view_rms_px.values()))
    print(f"per-view RMS {errs.min():.3f}-{errs.max():.3f} px, median {np.median(errs):.3f}, floor "
          f"{result.outlier_floor_px:.3f} px")
    assert errs.max() > 2.5 * np.median(errs)        # the old rule (3x median, no floor) was near
    assert not result.rejected


def test_outlier_far_above_median_and_floor_is_dropped():
    rng = np.random.default_rng(5)
    views = _views(15, rng)
    v = views[6]
    views[6] = BoardView(v.name, v.image_points + rng.normal(0, 1.0, v.image_points.shape), v.object_points)
    result = calibrate(views, BOARD, (320, 240), NO_BOOT)
    assert [(r.name, r.reason) for r in result.rejected] == [("v006", "outlier")]
    assert "noise floor" in result.rejected[0].detail


# --- plausibility ------------------------------------------------------------------------------------------------

def test_plausibility_fails_a_wrong_calibration_with_numbers():
    rng = np.random.default_rng(6)
    result = calibrate(_views(10, rng), BOARD, (320, 240), NO_BOOT)
    assert check_plausibility(result).passed
    # the numbers issue 11 saw from scrambled grids: fx/fy 1.73, cx at 12 % of the width, RMS 15.95 px
    from dataclasses import replace

    K = result.camera.K.copy()
    K[0, 0] = 1.73 * K[1, 1]
    K[0, 2] = 0.12 * 320
    wrong = replace(result, camera=replace(result.camera, K=K), rms_px=15.95)
    p = check_plausibility(wrong)
    failed = {c.name for c in p.failed}
    print(p.summary())
    assert failed == {"aspect", "principal_point", "rms"}
    assert "fx/fy 1.730" in p.summary() and "12 % of the width" in p.summary() and "15.950 px" in p.summary()
    assert check_plausibility(result, nominal_hfov_deg=2 * np.degrees(np.arctan(160 / 300))).passed
    assert "field_of_view" in {c.name for c in check_plausibility(result, nominal_hfov_deg=40.0).failed}


def _rendered_paths(tmp_path, n=8, seed=7):
    rng = np.random.default_rng(seed)
    paths = []
    for k in range(n):
        T = random_board_pose(CAMERA, BOARD, rng, tilt_deg=45)
        img = render_board(CAMERA, T, BOARD, BoardImaging(blur_sigma_px=0.7, noise=2.0), rng).image
        p = tmp_path / f"b{k:02d}.png"
        cv2.imwrite(str(p), img)
        paths.append(str(p))
    return paths


def test_cli_implausible_is_exit_2_unless_forced(tmp_path, capsys):
    paths = _rendered_paths(tmp_path)
    out = tmp_path / "cam.yaml"
    base = ["intrinsics", *paths, "--board", str(BOARD), "--out", str(out), "--bootstrap", "0", "--quiet"]
    rc = main(base + ["--nominal-fov-deg", "30"])          # the camera's is 56 deg
    cap = capsys.readouterr()
    assert rc == 2 and cap.err.startswith("error: ") and len(cap.err.strip().splitlines()) == 1
    assert "field_of_view" in cap.err and "30.0 deg" in cap.err and "--force" in cap.err
    assert "plausibility: FAILED" in cap.out
    assert not out.exists()
    rc = main(base + ["--nominal-fov-deg", "30", "--force"])
    cap = capsys.readouterr()
    assert rc == 0 and out.exists() and "written with --force" in cap.err
    text = out.read_text()
    assert "plausibility: FAILED (written with --force)" in text and "field_of_view" in text


@pytest.mark.parametrize("flags, check", [
    (["--fix-k3"], lambda c: c.dist[4] == 0.0),
    (["--zero-tangent", "--fix-k3"], lambda c: c.dist[2] == 0.0 and c.dist[3] == 0.0 and c.dist[4] == 0.0),
    (["--fix-aspect"], lambda c: abs(c.fx / c.fy - 1.0) < 1e-9),
    (["--fix-principal-point"], lambda c: abs(c.cx - 159.5) < 0.51 and abs(c.cy - 119.5) < 0.51),
    (["--model", "rational", "--fix-k4", "--fix-k5", "--fix-k6"],
     lambda c: c.distortion_model == "rational_polynomial" and len(c.dist) == 8 and not c.dist[5:].any()),
    (["--model", "fisheye"], lambda c: c.distortion_model == "equidistant" and len(c.dist) == 4),
])
def test_cli_fix_flags_and_models(tmp_path, flags, check):
    from lasercal.model.intrinsics import load_camera_info

    paths = _rendered_paths(tmp_path, n=8)
    out = tmp_path / "cam.yaml"
    rc = main(["intrinsics", *paths, "--board", str(BOARD), "--out", str(out), "--bootstrap", "0", "--quiet",
               *flags])
    assert rc == 0
    cam = load_camera_info(out)
    print(flags, cam.fx, cam.fy, cam.cx, cam.cy, cam.dist)
    assert check(cam)
    assert abs(cam.fx - CAMERA.fx) < 0.03 * CAMERA.fx


def test_unknown_fix_for_the_model_is_an_error(tmp_path, capsys):
    paths = _rendered_paths(tmp_path, n=4)
    rc = main(["intrinsics", *paths, "--board", str(BOARD), "--out", str(tmp_path / "c.yaml"), "--fix-k5"])
    err = capsys.readouterr().err
    assert rc == 2 and "plumb_bob has no k5" in err


# --- honest sigmas -------------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_reported_sigma_matches_the_spread_over_100_seeds():
    """With honest noise (independent Gaussian pixel noise) the reported sigma -- the analytic one unless the
    bootstrap shows it optimistic -- matches the spread of the estimates over 100 seeds within 20 %."""
    from lasercal.image.plausibility import check_plausibility

    estimates, reported, boot_used = [], [], 0
    for seed in range(100):
        rng = np.random.default_rng(1000 + seed)
        r = calibrate(_views(12, rng, sigma_px=0.1), BOARD, (320, 240), IntrinsicsOptions(bootstrap=20, seed=seed))
        stability = [c for c in check_plausibility(r).checks if c.name == "stability"]
        assert len(stability) == 1 and stability[0].passed, (seed, stability)      # no clean set refused
        estimates.append([getattr(r.camera, k) for k in ("fx", "fy", "cx", "cy")])
        reported.append([r.std[k] for k in ("fx", "fy", "cx", "cy")])
        boot_used += any(r.sigma_check.reported_from[k] == "bootstrap" for k in ("fx", "fy", "cx", "cy"))
    spread = np.std(estimates, axis=0, ddof=1)
    mean_reported = np.sqrt(np.mean(np.square(reported), axis=0))
    print("spread", np.round(spread, 3), "reported", np.round(mean_reported, 3), f"bootstrap reported in "
          f"{boot_used} of 100")
    assert np.all(np.abs(mean_reported / spread - 1.0) <= 0.2)


def test_bootstrap_flags_optimistic_analytic_sigmas():
    """Views sharing a per-view error (a board pose error common to all its corners: what board flatness, focus or
    a lens-model misfit do on real sets) make the analytic sigma optimistic; the bootstrap says so."""
    rng = np.random.default_rng(8)
    views = []
    for v in _views(20, rng, sigma_px=0.03):
        # a smooth per-view distortion of the board's image: 0.3 px, the same for every corner of the view
        shift = rng.normal(0, 0.3, 2) + rng.normal(0, 0.3) * (v.image_points - v.image_points.mean(axis=0)) / 100
        views.append(BoardView(v.name, v.image_points + shift, v.object_points))
    r = calibrate(views, BOARD, (320, 240), IntrinsicsOptions(bootstrap=100))
    sc = r.sigma_check
    print(sc.ratio, sc.note)
    assert any(sc.reported_from[k] == "bootstrap" for k in ("fx", "fy", "cx", "cy"))
    assert "optimistic" in sc.note
    assert all(r.std[k] >= sc.std_analytic[k] for k in ("fx", "fy", "cx", "cy"))


@pytest.mark.parametrize("fix, model, hint", [
    ((), "plumb_bob", "--fix-k3"),
    (("k3",), "plumb_bob", "--zero-tangent"),
    (("k3", "tangent"), "plumb_bob", None),
    (("k6",), "rational", "--fix-k5"),
])
def test_sigma_hint_suggests_only_flags_not_given(fix, model, hint):
    """Issue 11: the sigmas check told users to add --fix-k3 when they had given it."""
    from dataclasses import replace

    rng = np.random.default_rng(11)
    result = calibrate(_views(10, rng), BOARD, (320, 240), IntrinsicsOptions(bootstrap=0, fix=fix, model=model))
    vague = replace(result, std={**result.std, "fx": 0.2 * result.camera.fx})      # sigmas too large to trust
    check = next(c for c in check_plausibility(vague).failed if c.name == "sigmas")
    print(fix, model, check.cause)
    flags = [w for w in check.cause.replace("(", " ").replace(")", " ").split() if w.startswith("--")]
    assert flags == ([hint] if hint else [])


def test_bootstrap_spread_ignores_resamples_without_the_view_the_result_rests_on():
    """The reported bootstrap sigma is the robust spread of the resamples: the normal standard deviation on a normal
    sample, unmoved by the third of resamples that lack one decisive view (which the plain one, kept for the
    ``stability`` check, counts in full)."""
    from lasercal.image.intrinsics import robust_spread

    rng = np.random.default_rng(3)
    core = rng.normal(0.0, 1.0, (3000, 2))
    np.testing.assert_allclose(robust_spread(core), core.std(axis=0, ddof=1), rtol=0.06)
    far = core.copy()
    far[: len(far) // 5] += rng.normal(0.0, 20.0, (len(far) // 5, 2))   # a fifth of the resamples scatter far
    assert np.all(robust_spread(far) < 1.5) and np.all(far.std(axis=0) > 5.0)
