"""Honest target sigmas: on repeated simulated scans of the same targets (independent noise and sampling phase, the
realistic scanner of lasercal.sim.scanner.ScannerOptions.realistic, the detector's noise model set from the same
data sheet), the spread of the fitted centres over the repeats matches the reported sigma within 20 % per kind.

The spread is measured in the frame of the mean reported covariance (whitened deviations from the mean centre,
N / (N - 1) corrected), pooled over each kind's placements (near and far, square and oblique): 16 repeats x 3
placements x 3 axes = 144 degrees of freedom a kind, a relative uncertainty of the ratio of about 6 %.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.special import erf

from lasercal.scan.planar import BLUR_MIN_SPACINGS, EDGE_PHASE_Q, EDGE_PHASE_SIGMA
from lasercal.sim.repeat import sigma_honesty


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["sphere", "checkerboard", "circle"])
def test_sigma_matches_spread_of_repeated_scans(kind):
    result = sigma_honesty(kind, n=16)
    for row in result["rows"]:
        assert row["found"] == row["n"], row
    ratio = 1.0 / result["pooled"]  # reported sigma over the spread
    assert 0.8 <= ratio <= 1.2, (kind, ratio, [(r["placement"], r["whitened"], r["axes"]) for r in result["rows"]])


def _edge_phase_std(q: float, n_phase: int = 16) -> float:
    errs = []
    for phi in (np.arange(n_phase) + 0.5) / n_phase:
        x = np.arange(-6, 7) + phi - 0.5
        y = 0.5 * (1 + erf(x / (np.sqrt(2) * q))) if q > 0 else (x > 0).astype(float)
        fit = least_squares(lambda p: p[0] + p[1] * np.tanh((x - p[2]) / np.exp(p[3])) - y,
                            [0.5, 0.5, 0.0, np.log(max(q, BLUR_MIN_SPACINGS) + 0.3)],
                            bounds=([-1, 0, -1, np.log(BLUR_MIN_SPACINGS)], [2, 2, 1, np.log(5)]))
        errs.append(fit.x[2])
    return float(np.std(errs))


def test_edge_phase_table_is_what_it_says():
    """planar.EDGE_PHASE_SIGMA is the non-increasing envelope of the tanh fit's phase error on erf edges."""
    raw = np.array([_edge_phase_std(q) for q in EDGE_PHASE_Q])
    envelope = np.maximum.accumulate(raw[::-1])[::-1]
    np.testing.assert_allclose(EDGE_PHASE_SIGMA, envelope, atol=6e-4)
    assert abs(EDGE_PHASE_SIGMA[0] - 1 / np.sqrt(12)) < 1e-3  # a sharp edge: anywhere in the gap
