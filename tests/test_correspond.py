"""Matching detections to scan targets and per-capture PnP, against synthetic truth.

Scenes: a camera (intrinsics of robots/roaz2_*.yaml) at a random, non-identity pose on the robot looking at ~20
targets 5-10 m away, some outside the view; detections are the in-view projections plus Gaussian noise (0.1 px
thermal, 0.15 px visible), with a few missing and a few spurious. Nominal poses are 3-5 deg and 0.1-0.2 m off.
"""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lasercal.errors import DegenerateError
from lasercal.geometry import pose as P
from lasercal.model import load_camera_info
from lasercal.solve.correspond import MatchOptions, match_detections
from lasercal.solve.pnp import pixel_jacobian, solve_pnp

ROBOTS = Path(__file__).resolve().parents[1] / "robots"
NOISE_PX = {"thermal": 0.10, "visible": 0.15}


@pytest.fixture(scope="module")
def cameras():
    return {name: load_camera_info(ROBOTS / f"roaz2_{name}.yaml") for name in ("thermal", "visible")}


def random_T_body_cam(rng):
    """A camera on the robot looking roughly forward (optical z along body x), in a random direction."""
    R_body_optical = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=float)   # z fwd, x right, y down
    R_tilt = Rotation.from_euler("zyx", [rng.uniform(-1.0, 1.0), rng.uniform(-0.3, 0.3),
                                         rng.uniform(-0.2, 0.2)]).as_matrix()
    t = np.array([rng.uniform(0.2, 0.8), rng.uniform(-0.3, 0.3), rng.uniform(0.8, 1.6)])
    return P.T_from_R_t(R_tilt @ R_body_optical, t)


def random_deviation(rng, rot_deg=(3.0, 5.0), trans_m=(0.1, 0.2)):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    return np.concatenate([direction * rng.uniform(*trans_m), axis * np.radians(rng.uniform(*rot_deg))])


def make_scene(rng, camera, noise_px, n_targets=20, n_missing=2, n_spurious=2, out_of_view=0.3):
    """Truth pose, targets in the body frame, detections (shuffled) and the truth map detection -> target."""
    T_body_cam = random_T_body_cam(rng)
    w, h = camera.width, camera.height
    n_out = int(round(out_of_view * n_targets))
    # in view: pixels spread over the image (margin 4 px), at least 8 px apart (a 0.145 m sphere at 10 m is 11 px
    # wide on the thermal camera: closer ones merge into one blob), then unprojected to 5-10 m
    uv_in = np.empty((0, 2))
    while len(uv_in) < n_targets - n_out:
        c = [rng.uniform(4, w - 5), rng.uniform(4, h - 5)]
        if len(uv_in) == 0 or np.linalg.norm(uv_in - c, axis=1).min() > 8.0:
            uv_in = np.vstack([uv_in, c])
    rays = camera.unproject(uv_in)
    # out of view: 1.2-2 image half-widths from the centre in the undistorted plane (within the lens' valid range)
    ang = rng.uniform(0, 2 * np.pi, n_out)
    half = np.array([camera.cx / camera.fx, camera.cy / camera.fy])
    xy_out = np.column_stack([np.cos(ang), np.sin(ang)]) * half * rng.uniform(1.2, 2.0, (n_out, 1))
    rays = np.vstack([rays, np.column_stack([xy_out, np.ones(n_out)])])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    p_cam = rays * rng.uniform(5.0, 10.0, (n_targets, 1))
    points_body = P.transform_points(T_body_cam, p_cam)
    uv = camera.project(p_cam)
    in_view = camera.in_image(uv)
    seen = np.flatnonzero(in_view)
    seen = rng.permutation(seen)[n_missing:]
    uv_det = uv[seen] + rng.normal(scale=noise_px, size=(len(seen), 2))
    for _ in range(n_spurious):                        # spurious blobs, apart from the others (else they merge)
        while True:
            c = [rng.uniform(0, w - 1), rng.uniform(0, h - 1)]
            if np.linalg.norm(uv_det - c, axis=1).min() > 8.0:
                uv_det = np.vstack([uv_det, c])
                break
    truth = np.concatenate([seen, np.full(n_spurious, -1)])
    order = rng.permutation(len(uv_det))
    perm_targets = rng.permutation(n_targets)          # targets in arbitrary order too
    inverse = np.argsort(perm_targets)
    truth = np.where(truth[order] >= 0, inverse[np.maximum(truth[order], 0)], -1)
    return dict(T_body_cam=T_body_cam, points_body=points_body[perm_targets], uv=uv_det[order], truth=truth,
                uv_cov=np.broadcast_to(np.eye(2) * noise_px ** 2, (len(uv_det), 2, 2)).copy())


def check_pairs(result, truth):
    """(all matched pairs correct, number of genuine detections left unmatched)."""
    correct = all(truth[i] == j for i, j in result.pairs)
    matched = {i for i, _ in result.pairs}
    missed = sum(1 for i, t in enumerate(truth) if t >= 0 and i not in matched)
    return correct, missed


# --- PnP -----------------------------------------------------------------------------------------------------------

def test_pixel_jacobian_matches_finite_differences(cameras):
    rng = np.random.default_rng(1)
    cam = cameras["visible"]
    for _ in range(20):
        sc = make_scene(rng, cam, 0.0)
        T, X = sc["T_body_cam"], sc["points_body"]
        uv, J, _ = pixel_jacobian(cam, T, X)
        front = np.isfinite(uv).all(axis=1)
        Jn = np.zeros_like(J)
        for k in range(6):
            e = np.zeros(6)
            e[k] = 1e-6
            Jn[:, :, k] = (cam.project(P.transform_points(P.invert(P.perturb(T, e)), X))
                           - cam.project(P.transform_points(P.invert(P.perturb(T, -e)), X))) / 2e-6
        assert np.abs(J[front] - Jn[front]).max() < 1e-3      # px per m or rad; |J| ~ 1e3


@pytest.mark.slow
def test_pnp_covariance_is_honest(cameras):
    """Over 200 noisy copies of one scene per camera, errors / sigma have unit spread on every axis."""
    rng = np.random.default_rng(7)
    for name, cam in cameras.items():
        sc = make_scene(rng, cam, 0.0, n_missing=0, n_spurious=0)
        ok = sc["truth"] >= 0
        X, uv = sc["points_body"][sc["truth"][ok]], sc["uv"][ok]
        s = NOISE_PX[name]
        z = []
        for _ in range(200):
            noisy = uv + rng.normal(scale=s, size=uv.shape)
            noisy[0] += 40.0                                   # one gross outlier: RANSAC must drop it
            r = solve_pnp(X, noisy, cam, uv_cov=np.broadcast_to(np.eye(2) * s ** 2, (len(X), 2, 2)))
            assert not r.inliers[0] and r.n_inliers == len(X) - 1
            z.append(P.deviation(r.T_body_cam, sc["T_body_cam"]) / r.sigma)
        ratio = np.std(z, axis=0)
        assert np.all(np.abs(np.mean(z, axis=0)) < 0.3), name
        assert np.all((ratio > 0.8) & (ratio < 1.2)), (name, ratio)


def test_pnp_without_covariance_estimates_the_noise(cameras):
    rng = np.random.default_rng(8)
    cam = cameras["thermal"]
    sc = make_scene(rng, cam, 0.0, n_missing=0, n_spurious=0)
    ok = sc["truth"] >= 0
    X, uv = sc["points_body"][sc["truth"][ok]], sc["uv"][ok] + rng.normal(scale=0.3, size=(ok.sum(), 2))
    r = solve_pnp(X, uv, cam)
    assert 0.15 < np.sqrt(r.variance_factor) < 0.5            # the a posteriori pixel sigma, ~0.3
    assert np.all(np.abs(P.deviation(r.T_body_cam, sc["T_body_cam"])) < 5 * r.sigma)
    assert r.cov.shape == (6, 6) and r.residuals_px.shape == (len(X), 2)


def test_pnp_refuses_degenerate_input(cameras):
    cam = cameras["thermal"]
    T = random_T_body_cam(np.random.default_rng(3))
    with pytest.raises(DegenerateError, match="at least 4"):
        X = P.transform_points(T, [[0, 0, 6], [1, 0, 7], [0, 1, 8.0]])
        solve_pnp(X, cam.project(P.transform_points(P.invert(T), X)), cam)
    with pytest.raises(DegenerateError, match="collinear"):
        X = P.transform_points(T, np.outer(np.linspace(0, 1, 6), [0.3, 0.2, 2.0]) + [0, 0, 6])
        solve_pnp(X, cam.project(P.transform_points(P.invert(T), X)), cam)
    with pytest.raises(DegenerateError, match="one pixel"):
        X = P.transform_points(T, [[0, 0, 8], [2e-3, 0, 8], [0, 2e-3, 8], [0, 0, 8.002]])  # 2 mm at 8 m: 0.2 px
        solve_pnp(X, cam.project(P.transform_points(P.invert(T), X)), cam)


# --- matching ------------------------------------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("name", ["thermal", "visible"])
def test_nominal_matching_is_correct_and_honest(cameras, name):
    """~100 random scenes: all pairs right, pose errors within the stated sigma, covariance honest."""
    cam, s = cameras[name], NOISE_PX[name]
    rng = np.random.default_rng({"thermal": 11, "visible": 12}[name])
    n_trials = 100
    z, wrong, missed, worst_norm = [], 0, 0, 0.0
    for _ in range(n_trials):
        sc = make_scene(rng, cam, s)
        T_nominal = P.perturb(sc["T_body_cam"], random_deviation(rng))
        r = match_detections(sc["uv"], sc["points_body"], cam, T_nominal, uv_cov=sc["uv_cov"])
        correct, n_missed = check_pairs(r, sc["truth"])
        wrong += not correct
        missed += n_missed
        assert r.method == "nominal" and not r.ambiguous
        e = P.deviation(r.T_body_cam, sc["T_body_cam"]) / r.pnp.sigma
        worst_norm = max(worst_norm, np.abs(e).max())
        z.append(e)
    ratio = np.std(z, axis=0)
    assert wrong == 0 and missed == 0
    assert worst_norm < 4.0
    assert np.all((ratio > 0.8) & (ratio < 1.2)), ratio


@pytest.mark.slow
@pytest.mark.parametrize("name", ["thermal", "visible"])
def test_p3p_search_without_nominal(cameras, name):
    cam, s = cameras[name], NOISE_PX[name]
    rng = np.random.default_rng({"thermal": 21, "visible": 22}[name])
    for _ in range(8):
        sc = make_scene(rng, cam, s)
        r = match_detections(sc["uv"], sc["points_body"], cam, None, uv_cov=sc["uv_cov"])
        correct, n_missed = check_pairs(r, sc["truth"])
        assert r.method == "p3p" and not r.ambiguous
        assert correct and n_missed == 0
        assert np.all(np.abs(P.deviation(r.T_body_cam, sc["T_body_cam"])) < 4 * r.pnp.sigma)


def test_unusable_nominal_falls_back_to_p3p(cameras):
    cam = cameras["thermal"]
    rng = np.random.default_rng(31)
    sc = make_scene(rng, cam, NOISE_PX["thermal"])
    T_bad = P.perturb(sc["T_body_cam"], [0.0, 0.0, 0.0, 0.0, 0.0, np.radians(40.0)])
    r = match_detections(sc["uv"], sc["points_body"], cam, T_bad, uv_cov=sc["uv_cov"])
    assert r.method == "p3p" and check_pairs(r, sc["truth"]) == (True, 0)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["nominal", "p3p"])
def test_thirty_percent_spurious(cameras, method):
    cam = cameras["thermal"]
    rng = np.random.default_rng(41)
    for _ in range(6 if method == "p3p" else 20):
        sc = make_scene(rng, cam, NOISE_PX["thermal"], n_targets=20, out_of_view=0.2, n_missing=1, n_spurious=7)
        assert (sc["truth"] < 0).mean() >= 0.3
        T_nominal = P.perturb(sc["T_body_cam"], random_deviation(rng)) if method == "nominal" else None
        r = match_detections(sc["uv"], sc["points_body"], cam, T_nominal, uv_cov=sc["uv_cov"])
        assert r.method == method
        assert check_pairs(r, sc["truth"]) == (True, 0)
        assert set(r.unmatched_detections) == set(np.flatnonzero(sc["truth"] < 0))


def test_kinds_keep_spheres_and_disks_apart(cameras):
    cam = cameras["thermal"]
    rng = np.random.default_rng(51)
    sc = make_scene(rng, cam, NOISE_PX["thermal"], n_spurious=0)
    kinds = np.where(np.arange(len(sc["points_body"])) % 2 == 0, "sphere", "circle")
    det_kinds = kinds[sc["truth"]]
    T_nominal = P.perturb(sc["T_body_cam"], random_deviation(rng))
    r = match_detections(sc["uv"], sc["points_body"], cam, T_nominal, uv_cov=sc["uv_cov"],
                         detection_kinds=list(det_kinds), target_kinds=list(kinds))
    assert check_pairs(r, sc["truth"]) == (True, 0)
    assert all(det_kinds[i] == kinds[j] for i, j in r.pairs)


def grid_scene(camera, T_body_cam, rows, cols, spacing_m, depth_m, noise_px, rng):
    """A fronto-parallel grid of targets centred on the optical axis."""
    gx, gy = np.meshgrid((np.arange(cols) - (cols - 1) / 2) * spacing_m, (np.arange(rows) - (rows - 1) / 2) * spacing_m)
    p_cam = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, depth_m)])
    uv = camera.project(p_cam)
    seen = np.flatnonzero(camera.in_image(uv, margin_px=2))
    uv_det = uv[seen] + rng.normal(scale=noise_px, size=(len(seen), 2))
    return P.transform_points(T_body_cam, p_cam), uv_det, seen


@pytest.mark.slow
def test_repeated_grid_is_flagged_with_nominal(cameras):
    """A grid wider than the view, spaced finer than the nominal gate: shifted poses explain the image equally."""
    cam = cameras["thermal"]
    rng = np.random.default_rng(61)
    T = random_T_body_cam(rng)
    X, uv, _ = grid_scene(cam, T, rows=9, cols=11, spacing_m=0.35, depth_m=7.0, noise_px=0.1, rng=rng)
    T_nominal = P.perturb(T, random_deviation(rng))
    r = match_detections(uv, X, cam, T_nominal, uv_cov=np.broadcast_to(np.eye(2) * 0.01, (len(uv), 2, 2)))
    assert r.ambiguous and "repeated or symmetric" in r.ambiguous[0]


def test_symmetric_layout_is_flagged_without_nominal(cameras):
    """A 3 x 3 grid fully in view: the pose rotated by 180 deg about the grid normal gives the same image."""
    cam = cameras["thermal"]
    rng = np.random.default_rng(62)
    T = random_T_body_cam(rng)
    X, uv, seen = grid_scene(cam, T, rows=3, cols=3, spacing_m=0.5, depth_m=7.0, noise_px=0.1, rng=rng)
    assert len(seen) == 9
    r = match_detections(uv, X, cam, None, uv_cov=np.broadcast_to(np.eye(2) * 0.01, (len(uv), 2, 2)),
                         target_ids=[f"T{k}" for k in range(9)])
    assert r.ambiguous and "T" in r.ambiguous[0]


def test_two_targets_in_one_gate_are_flagged(cameras):
    cam = cameras["thermal"]
    rng = np.random.default_rng(71)
    sc = make_scene(rng, cam, NOISE_PX["thermal"], n_spurious=0)
    T = sc["T_body_cam"]
    i = 0
    j = sc["truth"][i]
    # a second target on (almost) the same ray, 1 m further away
    p_cam = P.transform_points(P.invert(T), sc["points_body"][j:j + 1])[0]
    extra = P.transform_points(T, (p_cam * (1 + 1.0 / np.linalg.norm(p_cam)) + [1e-4, 0, 0])[None])
    X = np.vstack([sc["points_body"], extra])
    T_nominal = P.perturb(T, random_deviation(rng))
    r = match_detections(sc["uv"], X, cam, T_nominal, uv_cov=sc["uv_cov"])
    assert any(f"detection {i} " in m for m in r.ambiguous)
    assert all(d != i for d, _ in r.pairs)
    assert all(sc["truth"][d] == t for d, t in r.pairs)


def test_matching_refuses_too_few(cameras):
    cam = cameras["thermal"]
    sc = make_scene(np.random.default_rng(81), cam, 0.1)
    with pytest.raises(DegenerateError, match="4 or more"):
        match_detections(sc["uv"][:3], sc["points_body"], cam, None)
    with pytest.raises(DegenerateError, match="nominal"):
        # a nonsense nominal and no search allowed
        T_bad = P.perturb(sc["T_body_cam"], [0, 0, 0, 0, np.radians(60), 0])
        match_detections(sc["uv"], sc["points_body"], cam, T_bad, options=MatchOptions(use_p3p=False))


def test_match_options_are_checked():
    with pytest.raises(ValueError, match="min_matches"):
        MatchOptions(min_matches=3)
    with pytest.raises(ValueError, match="accept_fraction"):
        MatchOptions(accept_fraction=1.5)
    with pytest.raises(ValueError, match="threshold_px"):
        MatchOptions(threshold_px=-1.0)
    assert MatchOptions(threshold_px=None, camera_within_m=None).camera_within_m is None
