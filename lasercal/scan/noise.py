"""The measurement model of a terrestrial laser scanner, as the target fits use it.

Every target fit in :mod:`lasercal.scan` weights its points and states its covariance with this model, in three
layers (Soudarissanane et al. 2011, "Scanning geometry: influencing factor on the quality of terrestrial laser
scanning points"; Lichti 2007, "Error modelling, calibration and analysis of an AM-CW terrestrial laser scanner"):

1. per point, the range noise (:func:`point_range_sigma`): the phase noise of a return falls with its strength,
   ``sigma = range_sigma_m * (reference_intensity / I) ** intensity_exponent / cos(inc) ** grazing_exponent``
   (``I`` the normalised intensity standing for the return strength, which already holds cos(inc) when it is a
   raw return strength; without intensity the incidence alone stands in for it), plus the angular encoder noise
   seen along the beam on an inclined surface, ``range * encoder_sigma_rad * tan(inc)``, in quadrature;
2. per fit, the a-posteriori variance factor: the fit's chi-square per degree of freedom under that model. The
   covariance is the model's, scaled UP by it when the residuals say the model is optimistic (never down:
   a lucky fit does not make a target better than the scanner), :func:`scale_up`;
3. per target, a floor (:func:`floor_cov`) for what no number of points averages out: the slow angular wobble of
   the instrument shared by every point of a small target (``angular_floor_rad``, across the ray) and the drift of
   the range zero between scans (``range_floor_m``, along it).

The beam footprint (:func:`footprint_m`) sets how wide an edge of intensity or range looks (mixed pixels): flat
target fits start their edge blur from it, and sphere fits leave out the grazing rim where spots straddle the limb.

The simulator (:mod:`lasercal.sim.scanner`) has the same effects, written separately from the world's side.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_COS_FOR_SIGMA = 0.1
"""Incidence cosines below this (84 deg) are taken as this one in the noise model: the model's 1 / cos grows without
bound, a real grazing return does not (such points are trimmed or left out by the fits anyway)."""
MIN_INTENSITY_FOR_SIGMA = 0.01
"""Intensities below this are taken as this one in the noise model (a return that weak is at the noise floor)."""
RANGE_FOR_FLOOR_WITHOUT_ORIGIN_M = 10.0
"""Range at which the angular floor is taken when the scanner position is unknown: the usual target range of a
calibration scan (5-15 m)."""


@dataclass(frozen=True)
class TlsNoise:
    """Noise of a terrestrial laser scanner (defaults: FARO Focus3D class).

    range_sigma_m : range noise at normal incidence on a return of ``reference_intensity``, metres (1 sigma)
    grazing_exponent : noise grows as 1 / cos(incidence) ** this (used when no intensity is given, or on top of it)
    intensity_exponent : noise grows as (reference_intensity / intensity) ** this (0: intensity not used)
    reference_intensity : normalised intensity at which the noise is ``range_sigma_m``
    encoder_sigma_rad : angular noise of each point (both axes), radians
    beam_diameter_m, beam_divergence_rad : 1/e^2 beam diameter at the exit, full-angle divergence
    angular_floor_rad : angular error common to the points of one target (wobble), radians
    range_floor_m : range error common to the points of one target (range-zero drift), metres
    dark_range_bias_m : range bias of a return of zero intensity, none at or above ``reference_intensity``
        (weak returns read long); when known (> 0) the fits correct each point's range by it
    """

    range_sigma_m: float = 0.002
    grazing_exponent: float = 0.5
    intensity_exponent: float = 0.0
    reference_intensity: float = 0.8
    encoder_sigma_rad: float = 0.0
    beam_diameter_m: float = 0.0038
    beam_divergence_rad: float = 0.00019
    angular_floor_rad: float = 5e-6
    range_floor_m: float = 1e-4
    dark_range_bias_m: float = 0.0


def correct_range_bias(noise: TlsNoise, points, origin, intensity):
    """(N, 3) points moved along their rays from ``origin`` by minus the dark range bias of their intensity
    (``dark_range_bias_m * (1 - min(I / reference_intensity, 1))``); the points themselves when the bias is not
    known, the origin is unknown or there is no intensity."""
    if not noise.dark_range_bias_m or origin is None or intensity is None:
        return points
    rel = np.asarray(points, dtype=np.float64) - origin
    rng = np.linalg.norm(rel, axis=1)
    bias = noise.dark_range_bias_m * (1.0 - np.minimum(np.asarray(intensity, dtype=np.float64)
                                                        / noise.reference_intensity, 1.0))
    return origin + rel * ((rng - bias) / np.maximum(rng, 1e-9))[:, None]


def point_range_sigma(noise: TlsNoise, range_m, cos_inc, intensity=None) -> np.ndarray:
    """(N,) range noise (1 sigma, metres) of points at ``range_m`` (N,) meeting their surface at ``cos_inc`` (N,)
    with normalised ``intensity`` (N,) or None; see the module docstring."""
    cos_eff = np.clip(np.abs(np.asarray(cos_inc, dtype=np.float64)), MIN_COS_FOR_SIGMA, 1.0)
    sigma = noise.range_sigma_m / cos_eff ** noise.grazing_exponent
    if intensity is not None and noise.intensity_exponent:
        inten = np.maximum(np.asarray(intensity, dtype=np.float64), MIN_INTENSITY_FOR_SIGMA)
        sigma = sigma * (noise.reference_intensity / inten) ** noise.intensity_exponent
    if noise.encoder_sigma_rad:
        tan_inc = np.sqrt(1.0 - cos_eff ** 2) / cos_eff
        sigma = np.hypot(sigma, np.asarray(range_m, dtype=np.float64) * noise.encoder_sigma_rad * tan_inc)
    return sigma


def footprint_m(noise: TlsNoise, range_m) -> np.ndarray:
    """1/e^2 diameter of the beam spot at ``range_m``, metres."""
    return noise.beam_diameter_m + np.asarray(range_m, dtype=np.float64) * noise.beam_divergence_rad


def scale_up(cov_model: np.ndarray, variance_factor: float) -> np.ndarray:
    """``cov_model * max(variance_factor, 1)``: the a-posteriori scaling, never down."""
    vf = float(variance_factor) if np.isfinite(variance_factor) else 1.0
    return np.asarray(cov_model) * max(vf, 1.0)


def floor_cov(noise: TlsNoise, center, origin) -> np.ndarray:
    """(3, 3) covariance (m^2) of the per-target floor at ``center`` seen from ``origin`` (None: unknown, then
    isotropic, the angular part taken at ``RANGE_FOR_FLOOR_WITHOUT_ORIGIN_M``)."""
    if origin is None:
        s2 = noise.range_floor_m ** 2 + (noise.angular_floor_rad * RANGE_FOR_FLOOR_WITHOUT_ORIGIN_M) ** 2
        return s2 * np.eye(3)
    ray = np.asarray(center, dtype=np.float64) - np.asarray(origin, dtype=np.float64)
    dist = float(np.linalg.norm(ray))
    if not dist > 0:
        return noise.range_floor_m ** 2 * np.eye(3)
    u = ray / dist
    along = np.outer(u, u)
    return noise.range_floor_m ** 2 * along + (noise.angular_floor_rad * dist) ** 2 * (np.eye(3) - along)


def sandwich_cov(jac: np.ndarray, resid: np.ndarray, n_params: int, huber_c: float | None = None) -> np.ndarray | None:
    """(P, P) heteroscedasticity-consistent covariance of a least-squares fit, or None when it is singular.

    Without ``huber_c``: HC1, ``(J^T J)^-1 J^T diag(r^2) J (J^T J)^-1 n / (n - P)``. With it, the same for a Huber
    M-estimate of threshold ``huber_c`` (``least_squares(loss="huber", f_scale=huber_c)``): the bread counts only
    the points inside the threshold, the meat their clipped residuals ``psi(r) = clip(r, -c, c)``, so that a few
    mixed pixels far off the model neither pull the centre nor blow its covariance up.

    For intensity-edge fits, whose residuals are large at the edges (mixed pixels, encoder jitter, blur shape) and
    small inside the quadrants, where ``sigma^2 (J^T J)^-1`` with one sigma for all would be optimistic exactly for
    the points that place the edge."""
    J = np.asarray(jac, dtype=np.float64)
    r = np.asarray(resid, dtype=np.float64)
    n = len(r)
    if huber_c is None:
        inside, psi = np.ones(n, dtype=bool), r
    else:
        inside, psi = np.abs(r) <= huber_c, np.clip(r, -huber_c, huber_c)
    try:
        H_inv = np.linalg.inv(J[inside].T @ J[inside])
    except np.linalg.LinAlgError:
        return None
    meat = (J * (psi * psi)[:, None]).T @ J
    return H_inv @ meat @ H_inv * (n / max(n - n_params, 1))


__all__ = ["TlsNoise", "correct_range_bias", "floor_cov", "footprint_m", "point_range_sigma", "sandwich_cov",
           "scale_up"]
