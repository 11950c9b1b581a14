"""Angle priors: ``(angle - reported) / sigma`` of every capture's pan and tilt (radians), 2 rows per (capture,
pan-tilt). With encoders ``reported`` is the reading and sigma the encoder noise; without pose return it is the
commanded angle and sigma the per-move repeatability: the same structure, only the sigma differs."""

from __future__ import annotations

import numpy as np

from .jacobian import JacobianTriplets, ParameterLayout


class AnglePrior:
    """Rows ``row_start .. row_start + 2 K`` for the K (capture, pan-tilt) angle pairs in the layout's order."""

    def __init__(self, reported_rad: np.ndarray, sigma_rad: np.ndarray, layout: ParameterLayout, row_start: int):
        k = len(reported_rad)
        self.reported = np.asarray(reported_rad, float).ravel()          # (2 K,) pan, tilt of each
        self.sigma = np.repeat(sigma_rad, 2)                            # (2 K,)
        self.rows = slice(row_start, row_start + 2 * k)
        self.angle_cols = slice(layout.angle_start, layout.angle_start + 2 * k)
        self.row_index = np.arange(row_start, row_start + 2 * k)
        self.col_index = np.arange(layout.angle_start, layout.angle_start + 2 * k)

    def evaluate(self, x: np.ndarray, targets_body: np.ndarray, res: np.ndarray, jac: JacobianTriplets) -> None:
        res[self.rows] = (x[self.angle_cols] - self.reported) / self.sigma
        jac.put(self.row_index, self.col_index, 1.0 / self.sigma)
