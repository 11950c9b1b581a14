"""Which detections of one pan-tilt capture the chain explains: a consensus over the chain's prediction and the
capture's own evidence, with the angle prior, and whether another pose explains them as well.

At one capture the chain is held (it is fitted from every capture) and the camera's pose has two free parameters,
the (pan, tilt) actually reached, with the prior ``N(reported, sigma^2)`` of the unit (encoder noise, or the per-move
repeatability without pose return). One detection of a claimed target fixes both angles, so every detection is a
minimal sample: the search is exhaustive (a capture has a handful of detections), an MSAC/MLESAC over

- the hypothesis of each detection: the angles that put its target on it, then refitted on the detections within
  the gate of those angles (and the prior) until that set is stable (a detection already in the set of a hypothesis
  found before is not tried again: it would end in that set);
- the prior alone (no detection is right) and the current angles of the joint fit.

Cost of a hypothesis (a chi2): ``sum_j min(z_j^2, c_j) + |(a - reported) / sigma|^2``, ``z_j`` the whitened
residual of detection j at the angles ``a`` and ``c_j`` the cost of calling it an outlier, ``2 ln(A / (2 pi
sqrt(det C_j)))``: minus twice the log of the ratio of a uniform outlier density over the image (area ``A`` px^2) to
the peak of the detection's Gaussian (Torr and Zisserman's MLESAC). For a 0.01 px thermal detection on a 320x240
image that is 37: one detection that agrees with the prior outweighs the prior-only hypothesis by odds of about
10^7, while a wrong match tens of milliradians from the reported angles pays the prior instead.

The best hypothesis gives the capture's angles and its consensus set. The capture is AMBIGUOUS when the best
hypothesis whose pose is clearly different (its angles more than ``gate`` sigmas from the best's, in the best's
angle covariance) costs less than ``ambiguity_chi2`` more (a likelihood ratio below ``exp(ambiguity_chi2 / 2)``): two
poses explain the capture, and the caller must not pick one silently.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.camera import CameraModel
from ..geometry.pantilt import PanTiltChain
from .covariance import E_Y, E_Z, chain_prefixes
from .residuals.reprojection import project_batch

FIT_ITERATIONS = 20
"""Gauss-Newton steps of one angle fit at most (two parameters, a mildly nonlinear map: 3-5 steps converge from tens
of milliradians)."""
FIT_TOLERANCE_RAD = 1e-10
"""An angle fit stops when its step is below this (a thermal pixel is ~1.3 mrad; detections are ~0.01 px)."""
CONSENSUS_ROUNDS = 6
"""Refits of one hypothesis on its consensus set at most (the set is stable after 1-2 in practice)."""


@dataclass(frozen=True, eq=False)
class AngleHypothesis:
    """One explanation of a capture's detections.

    angles_rad : (2,) (pan, tilt) in the unit's reported scale; cov_rad : (2, 2) their covariance (consensus set and
    prior); inliers : (n,) bool, the detections within the gate; cost : the MSAC chi2 of the module docstring;
    prior_chi2 : its angle-prior part; seed : the detection index it started from (-1: the prior, -2: the joint
    fit's current angles)
    """

    angles_rad: np.ndarray
    cov_rad: np.ndarray
    inliers: np.ndarray
    cost: float
    prior_chi2: float
    seed: int


@dataclass(frozen=True, eq=False)
class CaptureConsensus:
    """The consensus of one capture.

    best : the hypothesis of least cost; alternative : the least-cost hypothesis whose angles differ from the best's
    by more than the gate (None: every hypothesis agrees with the best); ambiguous : the alternative costs less than
    ``ambiguity_chi2`` more than the best; margin_chi2 : that cost difference (inf without an alternative);
    n_hypotheses : distinct consensus sets tried
    """

    best: AngleHypothesis
    alternative: AngleHypothesis | None
    ambiguous: bool
    margin_chi2: float
    n_hypotheses: int


def outlier_cost(covs: np.ndarray, image_area_px2: float, floor: float) -> np.ndarray:
    """(n,) chi2 cost of calling each detection an outlier: ``2 ln(A / (2 pi sqrt(det C)))`` for covariances ``covs``
    (n, 2, 2) px^2 and an image of ``A`` px^2 (a uniform outlier density over it, MLESAC), at least ``floor`` (a
    detection inside the gate never costs more than one outside it)."""
    det = np.linalg.det(np.asarray(covs, float).reshape(-1, 2, 2))
    return np.maximum(2.0 * np.log(image_area_px2 / (2.0 * np.pi * np.sqrt(np.maximum(det, 1e-300)))), floor)


def whitened_terms(camera: CameraModel, chain: PanTiltChain, angles_rad, points_body: np.ndarray, W: np.ndarray,
                   uv: np.ndarray):
    """Whitened residuals ``W (uv_pred - uv)`` (n, 2) of targets ``points_body`` (n, 3) seen by the camera on
    ``chain`` at ``angles_rad`` (pan, tilt), and their derivative with respect to the two angles (n, 2, 2)."""
    P = chain_prefixes(chain, float(angles_rad[0]), float(angles_rad[1]))
    R, t = P[:, :3, :3], P[:, :3, 3]
    q = np.einsum("kji,nkj->nki", R, points_body[:, None, :] - t[None])   # (n, 5, 3) point in each prefix frame
    uv_pred, Juv = project_batch(camera, q[:, 4])
    WJR = (W @ Juv) @ R[4].T                                             # d e / d p_body
    d_pan = (WJR @ R[1]) @ np.cross(q[:, 1], E_Z)[..., None]     # skew(q) e = q x e
    d_tilt = (WJR @ R[3]) @ np.cross(q[:, 3], E_Y)[..., None]
    e = np.einsum("nij,nj->ni", W, uv_pred - uv)
    return e, np.concatenate([d_pan, d_tilt], axis=2)


def fit_angles(camera, chain, points_body, W, uv, selected, prior_rad, sigma_rad, start_rad):
    """Least-squares angles of the ``selected`` (n,) bool detections with the prior (Gauss-Newton on two parameters:
    written out because it runs hundreds of times per solve and scipy's per-call overhead would dominate).

    Returns (angles (2,), covariance (2, 2), whitened residuals of ALL n detections at them (n, 2))."""
    a = np.asarray(start_rad, float).copy()
    prior = np.asarray(prior_rad, float)
    Pinv = np.eye(2) / sigma_rad ** 2
    for _ in range(FIT_ITERATIONS):
        e, J = whitened_terms(camera, chain, a, points_body, W, uv)
        Js, es = J[selected].reshape(-1, 2), e[selected].reshape(-1)
        H = Js.T @ Js + Pinv
        g = Js.T @ es + Pinv @ (a - prior)
        step = -np.linalg.solve(H, g)
        a = a + step
        if np.max(np.abs(step)) < FIT_TOLERANCE_RAD:
            break
    e, J = whitened_terms(camera, chain, a, points_body, W, uv)
    Js = J[selected].reshape(-1, 2)
    return a, np.linalg.inv(Js.T @ Js + Pinv), e


def capture_consensus(camera: CameraModel, chain: PanTiltChain, points_body: np.ndarray, uv: np.ndarray,
                      W: np.ndarray, costs: np.ndarray, prior_rad, sigma_rad: float, current_rad, *, gate: float,
                      ambiguity_chi2: float) -> CaptureConsensus:
    """The consensus of one capture's detections (see the module docstring).

    Parameters
    ----------
    camera, chain : the camera and its pan-tilt chain (held)
    points_body : (n, 3) the claimed target of each detection, body frame, metres
    uv : (n, 2) the detections, pixels; W : (n, 2, 2) their whiteners (``W^T W = C^-1``)
    costs : (n,) the chi2 cost of calling each an outlier (:func:`outlier_cost`)
    prior_rad : (2,) reported (pan, tilt); sigma_rad : the prior's sigma per angle
    current_rad : (2,) the joint fit's current angles of the capture (one more hypothesis)
    gate : whitened residual norm within which a detection supports a hypothesis
    ambiguity_chi2 : cost margin below which a clearly different pose makes the capture ambiguous
    """
    n = len(uv)
    prior = np.asarray(prior_rad, float)
    seeds = [(-1, prior, np.zeros(n, bool)), (-2, np.asarray(current_rad, float), None)]
    seeds += [(i, prior, np.arange(n) == i) for i in range(n)]
    found: dict[bytes, AngleHypothesis] = {}
    covered = np.zeros(n, bool)     # detections in the consensus set of a hypothesis already found
    for seed, a0, sel in seeds:
        if seed >= 0 and covered[seed]:
            continue                # its own hypothesis starts inside that set's gate and ends in the same set
        if sel is None:   # the current angles: start from the detections within the gate there
            e, _ = whitened_terms(camera, chain, a0, points_body, W, uv)
            sel = np.linalg.norm(e, axis=1) <= gate
        a, cov, e = fit_angles(camera, chain, points_body, W, uv, sel, prior, sigma_rad, a0)
        for _ in range(CONSENSUS_ROUNDS):
            inl = np.linalg.norm(e, axis=1) <= gate
            if np.array_equal(inl, sel):
                break
            sel = inl
            a, cov, e = fit_angles(camera, chain, points_body, W, uv, sel, prior, sigma_rad, a)
        z2 = np.sum(e ** 2, axis=1)
        inl = np.sqrt(z2) <= gate
        prior_chi2 = float(np.sum(((a - prior) / sigma_rad) ** 2))
        cost = float(np.sum(np.minimum(z2, costs)) + prior_chi2)
        key = inl.tobytes()
        covered |= inl
        if key not in found or cost < found[key].cost:
            found[key] = AngleHypothesis(a, cov, inl, cost, prior_chi2, seed)
    hyps = sorted(found.values(), key=lambda h: h.cost)
    best = hyps[0]
    info = np.linalg.inv(best.cov_rad)
    different = [h for h in hyps[1:] if float((h.angles_rad - best.angles_rad) @ info @
                                              (h.angles_rad - best.angles_rad)) > gate ** 2]
    alt = different[0] if different else None
    margin = alt.cost - best.cost if alt is not None else float("inf")
    return CaptureConsensus(best, alt, bool(margin < ambiguity_chi2), float(margin), len(hyps))


def consensus_flag(capture: str, camera: str, result: CaptureConsensus, n_detections: int, sigma_rad: float,
                   ambiguity_chi2: float):
    """The :class:`~lasercal.solve.integrity.CaptureFlag` of a capture whose consensus cannot be trusted (ambiguous,
    or no detection supports any pose near the reported angles), else None."""
    from .integrity import CaptureFlag

    where = f"capture {capture!r}, camera {camera!r}"
    if not result.best.inliers.any():
        return CaptureFlag(capture, camera, "no_support",
                           f"{where}: none of its {n_detections} detections fits the chain near the reported pan/tilt "
                           f"(prior sigma {sigma_rad * 1e3:.2g} mrad); left out of the chain: check the association "
                           f"of its detections and the angles in the session, or re-take the capture", n_detections)
    if not result.ambiguous:
        return None
    b, a = result.best, result.alternative
    d_mrad = (a.angles_rad - b.angles_rad) * 1e3

    def which(h):
        idx = np.flatnonzero(h.inliers)
        return f"detections {idx.tolist()}" if idx.size else "none of its detections"

    return CaptureFlag(capture, camera, "ambiguous",
                       f"{where}: two poses explain its {n_detections} detections about equally well ({which(b)} "
                       f"vs {which(a)}, pan/tilt {d_mrad[0]:+.2f}/{d_mrad[1]:+.2f} mrad apart; cost margin chi2 "
                       f"{result.margin_chi2:.1f} < {ambiguity_chi2:.1f}); left out of the chain: add targets in view "
                       f"at this position or remove the wrong detections, and re-take the capture", n_detections,
                       margin_chi2=float(result.margin_chi2))
