"""Epipolar residuals: a pair of detections of the same target (or feature) by two cameras in one capture.

For rays ``x_a``, ``x_b`` (normalised, z = 1) and ``E = [t_a_b]x R_a_b`` of the relative pose ``T_a_b`` of the two
cameras at that capture: ``e = x_a^T E x_b``, divided by its first-order sigma ``sqrt(g_a^T C_a g_a + g_b^T C_b
g_b)``, ``g_a = (E x_b)[:2]``, ``g_b = (E^T x_a)[:2]`` and ``C`` the detections' covariances (or ``epipolar_sigma_px``)
carried into normalised coordinates. The Jacobian is by central differences over the few columns a pair depends on
(the two cameras' pose or chain, the capture's angles).

The weight of a pair whose two detections are of parameterised targets is ``JointProblem.epipolar_weight`` (0 by
default: the two reprojection terms already imply it); a pair with a feature that is not a scan target has weight 1.
Pairs of weight 0 are diagnostics only (:meth:`Epipolar.residuals` over ``all_pairs``) and have no rows.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from ...geometry.lie import skew
from .jacobian import JacobianTriplets, ParameterLayout
from .reprojection import project_batch

FD_STEP = 1e-6
"""Central-difference step of the epipolar Jacobian, in parameter units (m, rad): the residual is smooth, and 1e-6
keeps the truncation (h^2) and the rounding (eps / h) errors both near 1e-10 relative."""


class Epipolar:
    """The epipolar pairs of a problem: the weighted ones get rows ``row_start ..`` (one per pair).

    Attributes
    ----------
    all_pairs : every pair of the problem, (observation a, observation b)
    pairs, weight : the pairs with a positive weight among the active ones, and those weights
    sigma_px : the problem's ``epipolar_sigma_px`` (1.0 when None: the detections' covariances are used)
    rows : slice of the residual vector
    """

    def __init__(self, problem, active: np.ndarray, layout: ParameterLayout, obs_angle: np.ndarray,
                 state_of: Callable, row_start: int):
        pb, obs = problem, problem.observations
        self.pb, self.layout, self.obs_angle, self.state_of = problem, layout, obs_angle, state_of
        pairs, weights = [], []
        for a, b in pb.epipolar:
            surveyed = obs[a].target >= 0 and obs[b].target >= 0
            w = pb.epipolar_weight if surveyed else 1.0
            if not surveyed or (active[a] and active[b]):
                pairs.append((a, b))
                weights.append(w)
        self.all_pairs = list(pb.epipolar)
        self.pairs = [p for p, w in zip(pairs, weights) if w > 0]
        self.weight = np.array([w for w in weights if w > 0])
        self.sigma_px = 1.0
        if pb.epipolar_sigma_px is not None:
            self.sigma_px = float(pb.epipolar_sigma_px)
        self.rows = slice(row_start, row_start + len(self.pairs))
        # normalised rays and their covariances, every observation that is in any pair
        self.ray = {}
        self._ray_arrays = {}
        for a, b in self.all_pairs:
            for i in (a, b):
                if i in self.ray:
                    continue
                cam = pb.cameras[obs[i].camera]
                xn = cam.unproject(obs[i].uv[None])[0]
                _, D = project_batch(cam, xn[None])
                D = D[0][:, :2]
                if pb.epipolar_sigma_px is None:
                    C = obs[i].cov
                else:
                    C = self.sigma_px ** 2 * np.eye(2)
                Di = np.linalg.inv(D)
                self.ray[i] = (xn, Di @ C @ Di.T, np.array([cam.fx, cam.fy]))

    def residuals(self, state, pairs) -> tuple[np.ndarray, np.ndarray]:
        """Whitened generalised Sampson residual and the Sampson distance in undistorted pixels of each pair, at a
        JointState (see the module docstring)."""
        if not pairs:
            return np.zeros(0), np.zeros(0)
        obs, mounts = self.pb.observations, self.pb.mounts
        poses = {}
        Ta, Tb = [], []
        for a, b in pairs:
            k = obs[a].capture
            for i, dst in ((a, Ta), (b, Tb)):
                key = (obs[i].camera, k)
                if key not in poses:
                    poses[key] = state.T_body_cam(obs[i].camera, k, mounts)
                dst.append(poses[key])
        Ta, Tb = np.array(Ta), np.array(Tb)
        R_ab = np.einsum("nji,njk->nik", Ta[:, :3, :3], Tb[:, :3, :3])
        t_ab = np.einsum("nji,nj->ni", Ta[:, :3, :3], Tb[:, :3, 3] - Ta[:, :3, 3])
        E = skew(t_ab) @ R_ab
        key = tuple(pairs)
        if key not in self._ray_arrays:
            self._ray_arrays[key] = ([np.array([self.ray[a][j] for a, _ in pairs]) for j in range(3)],
                                     [np.array([self.ray[b][j] for _, b in pairs]) for j in range(3)])
        (x1, C1, f1), (x2, C2, f2) = self._ray_arrays[key]
        Ex2 = np.einsum("nij,nj->ni", E, x2)
        ETx1 = np.einsum("nji,nj->ni", E, x1)
        alg = np.einsum("ni,ni->n", x1, Ex2)
        g1, g2 = Ex2[:, :2], ETx1[:, :2]
        var = np.einsum("ni,nij,nj->n", g1, C1, g1) + np.einsum("ni,nij,nj->n", g2, C2, g2)
        r = alg / np.sqrt(var)
        d_px = alg / np.sqrt(np.sum((g1 / f1) ** 2, axis=1) + np.sum((g2 / f2) ** 2, axis=1))
        return r, d_px

    def columns(self) -> list[int]:
        """Parameter columns the weighted pairs depend on."""
        cols = set()
        obs, mounts, blocks = self.pb.observations, self.pb.mounts, self.layout.blocks
        for a, b in self.pairs:
            for i in (a, b):
                m = mounts[obs[i].camera]
                s = blocks[f"camera/{obs[i].camera}"] if m == "body" else blocks[f"chain/{m}"]
                cols.update(range(s.start, s.stop))
                if m != "body":
                    s = blocks[f"angles/{obs[i].capture}/{m}"]
                    cols.update(range(s.start, s.stop))
        return sorted(cols)

    def evaluate(self, x: np.ndarray, targets_body: np.ndarray, res: np.ndarray, jac: JacobianTriplets) -> None:
        sw = np.sqrt(self.weight)
        e0, _ = self.residuals(self.state_of(x), self.pairs)
        res[self.rows] = sw * e0
        er = np.arange(self.rows.start, self.rows.stop)
        # central differences; the angles of all captures are perturbed together (pan, then tilt): a pair
        # depends on the angles of its own capture only, so each pair's column is recovered from one pair of
        # evaluations instead of two per capture
        angle_start, target_start = self.layout.angle_start, self.layout.target_start
        cols_all = self.columns() if jac.wanted else []
        angle_cols = [c for c in cols_all if angle_start <= c < target_start]
        groups = [[c] for c in cols_all if c not in angle_cols]
        groups += [[c for c in angle_cols if (c - angle_start) % 2 == j] for j in (0, 1)]
        pair_angle = np.array([self.obs_angle[a] if self.obs_angle[a] >= 0 else self.obs_angle[b]
                               for a, b in self.pairs])
        for group in groups:
            if not group:
                continue
            h = FD_STEP
            xp, xm = x.copy(), x.copy()
            xp[group] += h
            xm[group] -= h
            d = (self.residuals(self.state_of(xp), self.pairs)[0]
                 - self.residuals(self.state_of(xm), self.pairs)[0]) / (2 * h) * sw
            if len(group) == 1 and group[0] not in angle_cols:
                col = np.full(len(d), group[0])
            else:
                col = angle_start + 2 * pair_angle + (group[0] - angle_start) % 2
            nz = (d != 0) & (pair_angle >= 0 if len(group) > 1 or group[0] in angle_cols else True)
            jac.put(er[nz], col[nz], d[nz])
