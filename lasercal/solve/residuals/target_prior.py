"""Target priors: ``L_t^-1 (p_body - p_scan_in_body)`` of every target, ``L_t L_t^T`` its prior covariance (the scan's
noise and the registration), 3 rows per target. Linear in the parameters: the Jacobian is ``L_t^-1`` itself."""

from __future__ import annotations

import numpy as np

from ...geometry.lie import whitener
from .jacobian import JacobianTriplets, ParameterLayout


class TargetPrior:
    """Rows ``row_start .. row_start + 3 N``: target k's at ``row_start + 3 k``."""

    def __init__(self, targets_body_prior: np.ndarray, targets_cov: np.ndarray, layout: ParameterLayout,
                 row_start: int):
        n = len(targets_body_prior)
        self.prior = targets_body_prior
        self.W = whitener(targets_cov)
        self.rows = slice(row_start, row_start + 3 * n)
        self.row_starts = row_start + 3 * np.arange(n)
        self.columns = layout.target_columns(np.arange(n))

    def evaluate(self, x: np.ndarray, targets_body: np.ndarray, res: np.ndarray, jac: JacobianTriplets) -> None:
        res[self.rows] = np.einsum("nij,nj->ni", self.W, targets_body - self.prior).ravel()
        jac.put_blocks(self.row_starts, self.columns, self.W)
