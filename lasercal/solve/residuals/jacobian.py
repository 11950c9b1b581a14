"""What every residual unit shares: the layout of the parameter vector and the collector of Jacobian triplets."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp


@dataclass(frozen=True)
class ParameterLayout:
    """Where each parameter block of the joint solve sits in the parameter vector.

    blocks : name -> slice (``camera/NAME`` 6, ``chain/PTU`` 14, ``angles/CAPTURE/PTU`` 2, ``targets`` 3 N; see
        :class:`lasercal.solve.covariance.ParameterCovariance`)
    angle_start : first column of the angles, 2 per (capture, pan-tilt) in the model's ``angle_keys`` order
    target_start : first column of the targets, 3 per target (x y z in the body frame, metres)
    n_params : length of the parameter vector
    """

    blocks: dict
    angle_start: int
    target_start: int
    n_params: int

    def target_columns(self, targets: np.ndarray) -> np.ndarray:
        """(n,) target indices -> (n, 3) their columns."""
        return self.target_start + 3 * targets[:, None] + np.arange(3)[None, :]

    def angle_columns(self, angle_index: np.ndarray) -> np.ndarray:
        """(n,) indices into the model's ``angle_keys`` -> (n, 2) their (pan, tilt) columns."""
        return self.angle_start + 2 * angle_index[:, None] + np.arange(2)[None, :]


class JacobianTriplets:
    """The (row, column, value) triplets of a sparse Jacobian, collected unit by unit (a no-op when not wanted)."""

    def __init__(self, wanted: bool = True):
        self.wanted = bool(wanted)
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.vals: list[np.ndarray] = []

    def put_blocks(self, r0: np.ndarray, c0: np.ndarray, block: np.ndarray) -> None:
        """Scatter (n, nr, k) blocks at residual rows ``r0 + 0 .. nr - 1`` (r0 (n,)) and parameter columns c0, (k,)
        shared by all n or (n, k)."""
        if not self.wanted:
            return
        n_, nr, k = block.shape
        rr = (r0[:, None] + np.arange(nr)[None, :])[:, :, None]
        cc = np.broadcast_to(c0, (n_, k)) if np.ndim(c0) == 1 else c0
        self.rows.append(np.broadcast_to(rr, (n_, nr, k)).ravel())
        self.cols.append(np.broadcast_to(cc[:, None, :], (n_, nr, k)).ravel())
        self.vals.append(block.ravel())

    def put(self, rows: np.ndarray, cols: np.ndarray, vals: np.ndarray) -> None:
        """Add flat triplets (the same length each)."""
        if not self.wanted:
            return
        self.rows.append(rows)
        self.cols.append(cols)
        self.vals.append(vals)

    def csr(self, shape: tuple[int, int]) -> sp.csr_matrix:
        """The Jacobian, (n_res, n_params) csr."""
        return sp.csr_matrix((np.concatenate(self.vals), (np.concatenate(self.rows), np.concatenate(self.cols))),
                             shape=shape)
