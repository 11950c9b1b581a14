"""The power-up check's estimate: pan-tilt zero offsets and camera deviations with the calibration held fixed.

A small least-squares problem (``scipy.optimize.least_squares``) over:

- per pan-tilt unit, the zero offsets ``(pan_offset, tilt_offset)`` of FORMATS.md (``true = reported + offset``),
  in the calibration's angle scale: the camera is at ``chain(pan + pan_offset, tilt + tilt_offset)``;
- optionally per fixed camera, its 6-dof per-axis deviation from the calibrated ``T_body_cam`` (FORMATS.md
  deviation coordinates: ``t - t0``, ``rotvec(R R0^T)``).

The calibrated chain, the fixed poses' reference and the targets (refined positions in the body frame) are held
fixed. Every detection's residual is whitened by its covariance plus its target's covariance projected into the
image, so the cost is a chi2 and ``(J^T J)^-1`` the covariance (scaled by the reduced chi2 when that is above 1: a
unit without pose return also scatters by its per-move repeatability, which the offsets' common model does not
hold). Robust (Huber) first, detections with a whitened residual norm above the threshold rejected, then an
ordinary fit on the inliers.

After the offsets, a pan-tilt camera's own residual deviation (the camera moved on its bracket, or the chain
changed) is estimated per capture as a 6-dof deviation from ``chain(corrected angles)``, and combined over the
captures (information-weighted mean): it is not a parameter of the joint fit, since a body-frame rotation of the
camera is nearly the same as a zero offset.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
from scipy.optimize import least_squares

from ..errors import DegenerateError
from ..geometry.camera import CameraModel
from ..geometry.lie import perturb_rodrigues, rotation_about_axis, whitener
from ..geometry.pose import invert, transform_points

OUTLIER_THRESHOLD = 4.0
"""A detection whose whitened residual norm exceeds this is rejected (p ~ 3e-4 for chi2 with 2 dof)."""


@dataclass(frozen=True, eq=False)
class PowerupObservation:
    """One detection associated with a target: capture id, camera name, target index into ``targets_body``,
    uv (2,) px, cov (2, 2) px^2."""

    capture: str
    camera: str
    target: int
    uv: np.ndarray
    cov: np.ndarray


@dataclass(frozen=True, eq=False)
class PowerupProblem:
    """Inputs of :func:`solve_powerup`.

    cameras : camera -> CameraModel; mounts : camera -> "body" or pan-tilt name
    T_body_cam : fixed camera -> (4, 4) calibrated pose; chains : pan-tilt -> PanTiltChain (calibrated)
    angles : capture -> pan-tilt -> (pan, tilt) reported (or commanded) radians
    targets_body : (N, 3) m; targets_cov : (N, 3, 3) m^2
    observations : the detections; estimate_fixed : also estimate the fixed cameras' 6-dof deviations
    """

    cameras: Mapping[str, CameraModel]
    mounts: Mapping[str, str]
    T_body_cam: Mapping[str, np.ndarray]
    chains: Mapping[str, object]
    angles: Mapping[str, Mapping[str, tuple]]
    targets_body: np.ndarray
    targets_cov: np.ndarray
    observations: Sequence[PowerupObservation]
    estimate_fixed: bool = True
    outlier_threshold: float = OUTLIER_THRESHOLD


@dataclass(frozen=True, eq=False)
class PowerupResult:
    """offsets : pan-tilt -> (2,) (pan, tilt) rad; offsets_cov : pan-tilt -> (2, 2)
    deviations : camera -> (6,) per-axis deviation from the calibration (fixed cameras: joint parameter; pan-tilt
    cameras: residual after the offsets); deviations_cov : camera -> (6, 6)
    residuals_px : (n_obs, 2) uv_pred - uv at the solution; inliers : (n_obs,) bool
    rms_px : camera -> RMS over inliers; n_points : camera -> inliers; chi2_reduced; n_params; time_s
    """

    offsets: dict
    offsets_cov: dict
    deviations: dict
    deviations_cov: dict
    residuals_px: np.ndarray
    inliers: np.ndarray
    rms_px: dict
    n_points: dict
    chi2_reduced: float
    n_params: int
    time_s: float
    per_capture: dict = field(default_factory=dict)
    """capture -> camera -> (6,) residual deviation of a pan-tilt camera at that capture"""
    capture_offsets: dict = field(default_factory=dict)
    """capture -> pan-tilt -> (2,) offsets from that capture alone (the unit's per-move scatter)"""


class _Model:
    def __init__(self, pb: PowerupProblem):
        self.pb = pb
        obs = list(pb.observations)
        self.uv = np.array([o.uv for o in obs], float).reshape(-1, 2)
        self.tgt = np.array([o.target for o in obs], int)
        self.ptus = sorted({pb.mounts[o.camera] for o in obs} - {"body"})
        self.fixed = sorted({o.camera for o in obs if pb.mounts[o.camera] == "body"}) if pb.estimate_fixed else []
        self.slices = {}
        k = 0
        for p in self.ptus:
            self.slices[p] = slice(k, k + 2)
            k += 2
        for c in self.fixed:
            self.slices[c] = slice(k, k + 6)
            k += 6
        self.n_params = k
        self.groups = {}
        for i, o in enumerate(obs):
            self.groups.setdefault((o.capture, o.camera), []).append(i)
        self.groups = {key: np.array(v) for key, v in self.groups.items()}
        self.W = self._whiteners(np.zeros(k), obs)

    def T(self, x, capture, camera):
        """(4, 4) T_body_cam of ``camera`` at ``capture`` for parameters ``x`` (closed-form rotations: this is the
        inner loop, where scipy's Rotation per call was most of the solve time)."""
        pb = self.pb
        mount = pb.mounts[camera]
        if mount == "body":
            T0 = pb.T_body_cam[camera]
            return perturb_rodrigues(T0, x[self.slices[camera]]) if camera in self.slices else T0
        pan, tilt = pb.angles[capture][mount]
        d = x[self.slices[mount]]
        ch = pb.chains[mount]
        return (ch.T_body_pan @ rotation_about_axis(2, pan + d[0]) @ ch.T_pan_tilt @ rotation_about_axis(1, tilt + d[1])
                @ ch.T_tilt_cam)

    def _whiteners(self, x, obs):
        """(n, 2, 2) L^-1 of detection covariance + target covariance projected (at x)."""
        W = np.zeros((len(obs), 2, 2))
        for (cap, cam), idx in self.groups.items():
            T_cam_body = invert(self.T(x, cap, cam))
            p = transform_points(T_cam_body, self.pb.targets_body[self.tgt[idx]])
            _, J = self.pb.cameras[cam].project_with_jacobian(p)
            Jb = J @ T_cam_body[:3, :3]
            for n, i in enumerate(idx):
                C = obs[i].cov + Jb[n] @ self.pb.targets_cov[self.tgt[i]] @ Jb[n].T
                W[i] = whitener(C)
        return W

    def residuals_px(self, x):
        out = np.zeros_like(self.uv)
        for (cap, cam), idx in self.groups.items():
            T_cam_body = invert(self.T(x, cap, cam))
            p = transform_points(T_cam_body, self.pb.targets_body[self.tgt[idx]])
            out[idx] = self.pb.cameras[cam].project(p) - self.uv[idx]
        return out

    def fun(self, x, active):
        r = np.einsum("nij,nj->ni", self.W, np.nan_to_num(self.residuals_px(x), nan=1e3))
        return r[active].ravel()


MOVE_SIGMA_RAD = 0.0003
"""Per-move scatter of a pan-tilt's reached angle assumed when a single capture cannot measure it (radians)."""


def _fit_subset(model, x, sel_idx, sl, threshold):
    """Robust fit of the parameters ``x[sl]`` on the observations ``sel_idx`` (others held at ``x``), then the
    rejection of detections beyond ``threshold`` and an ordinary refit. Returns (x, cov of x[sl] (k, k), inliers
    (indices), chi2, dof)."""
    n_obs = len(model.uv)
    k = sl.stop - sl.start

    def solve(idx, robust):
        sel = np.zeros(n_obs, bool)
        sel[idx] = True

        def fun(z):
            xx = x.copy()
            xx[sl] = z
            return model.fun(xx, sel)

        kw = dict(loss="huber", f_scale=3.0, method="trf") if robust else dict(method="lm")
        r = least_squares(fun, x[sl], x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12, **kw)
        xx = x.copy()
        xx[sl] = r.x
        return xx, r

    idx = np.asarray(sel_idx)
    xx, r = solve(idx, robust=True)
    for _ in range(3):
        norm = np.linalg.norm(np.einsum("nij,nj->ni", model.W[idx], np.nan_to_num(
            model.residuals_px(xx)[idx], nan=1e3)), axis=1)
        keep = idx[norm <= threshold] if (norm <= threshold).sum() * 2 >= k else idx
        xx, r = solve(keep, robust=False)
        if len(keep) == len(idx):
            break
        idx = keep
    chi2 = float(r.fun @ r.fun)
    return xx, np.linalg.pinv(r.jac.T @ r.jac), idx, chi2, max(len(r.fun) - k, 0)


def _combine(estimates, covs, floor=None):
    """Information-weighted mean of per-capture estimates whose scatter may exceed their own covariances (an
    unmodelled per-capture error: the unit's per-move repeatability, the calibration's error at that position).
    That excess (per component, from the scatter; ``floor`` for a single capture) is added to each covariance
    before weighting. Returns (mean (k,), cov (k, k), excess_sigma (k,))."""
    E = np.asarray(estimates, float)
    C = np.asarray(covs, float)
    n, k = E.shape
    if n >= 2:
        excess = np.maximum(E.var(axis=0, ddof=1) - np.mean(np.diagonal(C, axis1=1, axis2=2), axis=0), 0.0)
        if floor is not None:
            excess = np.maximum(excess, np.asarray(floor, float) ** 2 / n)
    else:
        excess = np.zeros(k) if floor is None else np.asarray(floor, float) ** 2
    infos = [np.linalg.pinv(Ci + np.diag(excess)) for Ci in C]
    cov = np.linalg.pinv(np.sum(infos, axis=0))
    mean = cov @ np.sum([I @ e for I, e in zip(infos, E)], axis=0)
    return mean, cov, np.sqrt(excess)


def solve_powerup(problem: PowerupProblem) -> PowerupResult:
    """Estimate the zero offsets (and fixed cameras' deviations); see the module docstring.

    Offsets are estimated capture by capture (each capture's detections alone, robust, outliers rejected) and
    combined: a capture's error common to all its detections (per-move scatter, the calibration's own error at that
    position) shows as scatter between captures, which sets the sigma. Fixed cameras see the same pose at every
    capture: their deviation is one fit over all their detections.

    Raises DegenerateError when a pan-tilt has no capture with 2 detections, or a fixed camera fewer than 3.
    """
    t0 = time.perf_counter()
    pb = problem
    if not pb.observations:
        raise DegenerateError("no detection matched a predicted target", fix="are the targets in view and warm?")
    model = _Model(pb)
    n_obs = len(pb.observations)
    cams = np.array([o.camera for o in pb.observations])
    x = np.zeros(model.n_params)
    active = np.zeros(n_obs, bool)
    offsets, offsets_cov, capture_offsets, chi2, dof = {}, {}, {}, 0.0, 0
    for p in model.ptus:
        ests, covs, caps = [], [], []
        for (cap, cam), idx in model.groups.items():
            if pb.mounts[cam] != p or len(idx) < 2:
                continue
            xx, C, inl, c2, d = _fit_subset(model, np.zeros(model.n_params), idx, model.slices[p],
                                            pb.outlier_threshold)
            ests.append(xx[model.slices[p]])
            covs.append(C)
            caps.append(cap)
            active[inl] = True
            chi2, dof = chi2 + c2, dof + d
        if not ests:
            raise DegenerateError(f"pan-tilt '{p}': no check capture with 2 or more detections",
                                  fix="take the check captures where the camera sees 3 or more targets")
        offsets[p], offsets_cov[p], _ = _combine(ests, covs, floor=[MOVE_SIGMA_RAD] * 2 if len(ests) < 3 else None)
        capture_offsets.update({cap: {**capture_offsets.get(cap, {}), p: e} for cap, e in zip(caps, ests)})
        x[model.slices[p]] = offsets[p]
    deviations, deviations_cov = {}, {}
    for c in model.fixed:
        idx = np.flatnonzero(cams == c)
        if len(idx) < 3:
            raise DegenerateError(f"camera '{c}': {len(idx)} detections; its 6-dof deviation needs at least 3",
                                  fix="check that the fixed camera sees the targets")
        xx, C, inl, c2, d = _fit_subset(model, x, idx, model.slices[c], pb.outlier_threshold)
        active[inl] = True
        chi2, dof = chi2 + c2, dof + d
        x = xx
        deviations[c], deviations_cov[c] = x[model.slices[c]].copy(), C
    res_px = model.residuals_px(x)
    rms, npts = {}, {}
    for c in sorted(set(cams)):
        sel = (cams == c) & active
        npts[c] = int(sel.sum())
        rms[c] = float(np.sqrt(np.mean(np.sum(res_px[sel] ** 2, axis=1)))) if sel.any() else float("nan")
    # residual deviation of pan-tilt cameras, capture by capture, combined like the offsets
    per_capture = {}
    for c, mount in pb.mounts.items():
        if mount == "body":
            continue
        ests, covs = [], []
        for (cap, cam), idx in model.groups.items():
            idx = idx[active[idx]]
            if cam != c or len(idx) < 4:
                continue
            d, A = _residual_deviation(model, model.T(x, cap, cam), cam, idx)
            if np.linalg.matrix_rank(A) < 6:
                continue
            per_capture.setdefault(cap, {})[cam] = d
            ests.append(d)
            covs.append(np.linalg.inv(A))
        if ests:
            deviations[c], deviations_cov[c], _ = _combine(ests, covs)
    return PowerupResult(offsets, offsets_cov, deviations, deviations_cov, res_px, active, rms, npts,
                         chi2 / max(dof, 1), model.n_params, time.perf_counter() - t0, per_capture, capture_offsets)


def _residual_deviation(model, T0, camera, idx):
    """6-dof deviation of a camera at one capture from ``T0`` (its detections ``idx`` alone) and its information
    matrix ``J^T J`` (whitened)."""
    pb = model.pb
    cam = pb.cameras[camera]
    p_body = pb.targets_body[model.tgt[idx]]
    W, uv = model.W[idx], model.uv[idx]

    def fun(d):
        T_cam_body = invert(perturb_rodrigues(T0, d))
        p = transform_points(T_cam_body, p_body)
        return np.einsum("nij,nj->ni", W, cam.project(p) - uv).ravel()

    r = least_squares(fun, np.zeros(6), method="lm", x_scale="jac", xtol=1e-12, ftol=1e-12)
    return r.x, r.jac.T @ r.jac
