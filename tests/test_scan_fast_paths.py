"""The detection's fast inner steps against the plain numpy / scipy they replace (same values): the sphere fit's
ray model and noise weights, its 3x3 Gauss-Newton solve, and the range-minimum filter of the seed search."""

import numpy as np
import pytest
from scipy import ndimage

from lasercal.scan import sphere
from lasercal.scan.noise import TlsNoise, point_range_sigma


def _cap(rng, n, center, radius, noise_m=0.002):
    d = rng.normal(size=(n, 3))
    d[:, 0] = -np.abs(d[:, 0])  # the half facing a scanner at the origin
    d /= np.linalg.norm(d, axis=1)[:, None]
    return center + radius * d + rng.normal(scale=noise_m, size=(n, 3))


@pytest.mark.parametrize("noise", [TlsNoise(), TlsNoise(intensity_exponent=0.5, encoder_sigma_rad=1e-4)])
def test_ray_residuals_match_the_ray_model(noise):
    rng = np.random.default_rng(3)
    center, radius, origin = np.array([8.0, 1.0, -0.5]), 0.0725, np.zeros(3)
    pts = _cap(rng, 500, center, radius)
    inten = rng.uniform(0.05, 1.0, len(pts))
    rays = sphere._rays(pts, origin)
    c = center + np.array([0.004, -0.003, 0.002])  # off the truth: some rays graze or miss
    r, J, g, ok = sphere._residuals(pts, c, radius, origin, noise, rays, inten)
    r0, J0, cos_inc, hit = sphere._ray_model(pts, c, radius, origin, rays)
    ok0 = hit & (cos_inc >= sphere.MIN_COS_INCIDENCE)
    assert np.array_equal(ok, ok0) and 0 < np.count_nonzero(ok) < len(pts)
    np.testing.assert_allclose(r[ok], r0[ok], rtol=0, atol=1e-12)
    np.testing.assert_allclose(J[ok], J0[ok], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(g[ok], 1.0 / point_range_sigma(noise, rays[0], cos_inc, inten)[ok], rtol=1e-12)


def test_solve3_matches_numpy_and_refuses_a_singular_matrix():
    rng = np.random.default_rng(4)
    for _ in range(50):
        A = rng.normal(size=(3, 3))
        H = A @ A.T + 1e-3 * np.eye(3)
        b = rng.normal(size=3)
        np.testing.assert_allclose(sphere._solve3(H, b), np.linalg.solve(H, b), rtol=1e-9, atol=1e-12)
    v = rng.normal(size=3)
    assert sphere._solve3(np.outer(v, v) * 0.0, b) is None


def test_fit_sphere_unchanged_on_a_noisy_cap():
    rng = np.random.default_rng(5)
    center, radius = np.array([10.0, 0.0, 0.0]), 0.0725
    pts = _cap(rng, 800, center, radius)
    fit = sphere.fit_sphere(pts, radius, center + 0.01, np.zeros(3), noise=TlsNoise(),
                            intensity=rng.uniform(0.3, 0.9, len(pts)))
    assert fit is not None and fit.converged
    sigma = np.sqrt(np.diag(fit.cov))
    # 2 mm noise on ~600 usable points of a half sphere: a centre to a few tenths of a millimetre
    assert np.linalg.norm(fit.center - center) < 4 * np.linalg.norm(sigma)
    assert np.all((sigma > 5e-5) & (sigma < 5e-4))


@pytest.mark.parametrize("shape", [(1, 7), (3, 3), (4, 9), (37, 53)])
def test_minimum_filter5_is_scipys(shape):
    rng = np.random.default_rng(6)
    img = rng.random(shape).astype(np.float32)
    img[rng.random(shape) < 0.2] = np.inf
    np.testing.assert_array_equal(sphere._minimum_filter5(img),
                                  ndimage.minimum_filter(img, size=5, mode="nearest"))
