"""Per-capture integrity of a joint solve: is each capture's data explained by the calibration of the others?

For one capture of one camera, take its rows of the whitened residual vector ``r`` (its reprojection rows and, on a
pan-tilt, its two angle-prior rows) and of the whitened Jacobian ``J``. At a least-squares solution with
covariance ``C = (J^T J)^-1`` these residuals have the covariance ``I - P`` with ``P = J_k C J_k^T`` (the capture's
block of the hat matrix), and

    chi2 = r_k^T (I - P)^+ r_k

is the capture's residuals tested against their own covariance. It is also, exactly for a linear model and to first
order here, the leave-one-capture-out test: the increase of the total chi2 when the capture is added to the
solution of all the others, i.e. how far its detections (and reported angles) lie from what the chain and targets
solved WITHOUT it predict, whitened by the uncertainty of that prediction. The directions only the capture
determines (its own pan and tilt) have ``P``'s eigenvalue 1 and drop out of the pseudo-inverse: ``dof = rows - 2`` on a
pan-tilt, ``rows`` for a fixed camera. Linearised (the deleted residuals of regression diagnostics, Baarda's data
snooping per group): one small matrix per capture instead of a re-solve.

Two components, two noise sources
---------------------------------
On a pan-tilt the statistic splits exactly (linear model) into independent parts: ``chi2_angles``, the same
statistic of the two angle-prior rows alone (dof 2: the angles at which the chain of the others puts the capture's
detections, against the reported ones, in the unit's repeatability or encoder noise), and ``chi2_detections = chi2 -
chi2_angles`` (dof ``2 n - 2``: the detections against the chain of the others at the best angles, in the
detections' noise). A wrong angle in the session shows in the first, a kept wrong match or a knocked camera in the
second; a fixed camera has only the second.

Under the model each is chi2 with its dof. Real detections are not that model: their errors carry a few tenths of a
sigma of bias that varies with the viewing geometry (measured on the rendered sessions of tools/bench_accuracy.py:
thermal captures at chi2/dof 0.6-4, median 1.4, none of them wrong: the three highest had the SMALLEST errors against
the truth, their peers sharing a 2-3 sigma bias). So each component is tested against the capture's PEERS, as
variance component estimation does: divided by its variance factor over the camera's captures,
``s^2 = max(1, median_k chi2_k / m(dof_k))`` (``m`` the median of chi2(dof); robust to a minority of bad captures;
1 below :data:`MIN_PEERS` captures). The capture's p-value is the smaller of the two components' times 2
(Bonferroni); below the false-alarm rate it fails. What the test is for (a kept wrong match, a knocked camera, wrong
angles in the session) stands out from its peers by tens to hundreds of sigmas.

Pure functions on arrays; :func:`lasercal.solve.joint.solve_joint` calls them after its final fit and leaves a
capture that fails (the worst first, then re-solves and tests again) out of the chain, with a :class:`CaptureFlag`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2 as chi2_dist

MIN_PEERS = 3
"""Captures of one camera needed to take a variance factor from their median (fewer: the factor is 1)."""
DETERMINED_EIGENVALUE = 1e-6
"""An eigenvalue of ``I - P`` below this is a direction the capture alone determines (its angles): dropped."""

FLAG_CODES = ("ambiguous", "no_support", "integrity")
"""Why a capture was left out: two clearly different poses explain it about equally well; none of its detections
fits the chain near the reported angles; its data disagree with the calibration of the other captures."""


@dataclass(frozen=True)
class CaptureCheck:
    """The integrity test of one capture of one camera (module docstring).

    capture, camera; n_detections : its inlier detections
    chi2, dof : the whole leave-one-capture-out statistic ``r^T (I - P)^+ r`` and its degrees of freedom
    chi2_detections, dof_detections, detection_factor : the detections' component, its dof and the camera's variance
        factor of it (>= 1)
    chi2_angles, angle_factor : on a pan-tilt, the angles' component (dof 2) and its variance factor; None for a
        fixed camera
    p_detections, p_angles : ``P(chi2(dof) >= component / factor)`` of each component (p_angles None for a fixed
        camera)
    p_value : ``2 min(p_detections, p_angles)`` (at most 1; ``p_detections`` for a fixed camera)
    passed : ``p_value >= false_alarm``
    angle_offset_sigma : on a pan-tilt, how far the fitted angles are from the reported ones, in prior sigmas
    """

    capture: str
    camera: str
    n_detections: int
    chi2: float
    dof: int
    chi2_detections: float
    dof_detections: int
    detection_factor: float
    chi2_angles: float | None
    angle_factor: float | None
    p_detections: float
    p_angles: float | None
    p_value: float
    passed: bool
    angle_offset_sigma: float | None = None


@dataclass(frozen=True)
class CaptureFlag:
    """A capture of one camera left out of the joint solve, and why.

    code : one of :data:`FLAG_CODES`; message : what is wrong, the numbers, and what to do; n_detections : the
    detections it had; chi2, dof, p_value : of the integrity test (code "integrity"), or margin_chi2 of the
    ambiguity (code "ambiguous"); else None
    """

    capture: str
    camera: str
    code: str
    message: str
    n_detections: int
    chi2: float | None = None
    dof: int | None = None
    p_value: float | None = None
    margin_chi2: float | None = None


def deleted_residual_chi2(r_k: np.ndarray, J_k, cov: np.ndarray) -> tuple[float, int]:
    """``(r_k^T (I - P)^+ r_k, dof)`` with ``P = J_k cov J_k^T``: residual rows ``r_k`` (m,) and Jacobian rows
    ``J_k`` (m, n) (dense or sparse) of a least-squares problem at its solution, ``cov`` (n, n) its unscaled
    ``(J^T J)^-1``: the chi2 increase when the rows join the fit of all the others."""
    Jk = J_k.toarray() if hasattr(J_k, "toarray") else np.asarray(J_k, float)
    m = len(r_k)
    nz = np.flatnonzero(np.any(Jk != 0, axis=0))        # the columns the rows touch: a small dense product
    Jc = Jk[:, nz]
    P = Jc @ cov[np.ix_(nz, nz)] @ Jc.T
    lam, V = np.linalg.eigh(np.eye(m) - 0.5 * (P + P.T))
    keep = lam > DETERMINED_EIGENVALUE
    proj = V[:, keep].T @ r_k
    return float(np.sum(proj ** 2 / lam[keep])), int(keep.sum())


def _peer_factor(values: list) -> float:
    """max(1, median of chi2 / m(dof)) over (chi2, dof) pairs; 1 below MIN_PEERS of them."""
    ratios = [c / chi2_dist.median(d) for c, d in values if d > 0]
    return max(1.0, float(np.median(ratios))) if len(ratios) >= MIN_PEERS else 1.0


def check_captures(groups: dict, J, cov: np.ndarray, false_alarm: float) -> dict:
    """The :class:`CaptureCheck` of every capture of every camera.

    ``groups`` : (capture, camera) -> (residual rows r_k (m,), their row indices into ``J``, the positions in r_k of
    the two angle-prior rows (empty for a fixed camera), number of detections, angle offset in prior sigmas or None);
    ``J`` : (n_res, n) whitened Jacobian (csr) at the solution; ``cov`` : (n, n) its unscaled ``(J^T J)^-1``.
    Returns capture -> camera -> CaptureCheck, with the variance factors over each camera's captures."""
    raw = {}
    for key, (r_k, rows, prior_at, n_det, offset) in groups.items():
        total, dof = deleted_residual_chi2(r_k, J[rows], cov)
        angles = None
        if len(prior_at):
            angles, _ = deleted_residual_chi2(r_k[prior_at], J[rows[prior_at]], cov)
            angles = min(angles, total)
        det, dof_det = (total - angles, dof - 2) if angles is not None else (total, dof)
        raw[key] = (total, dof, det, dof_det, angles, n_det, offset)
    cameras = {c for _, c in raw}
    det_factor = {c: _peer_factor([(v[2], v[3]) for (_, cc), v in raw.items() if cc == c]) for c in cameras}
    ang_factor = {c: _peer_factor([(v[4], 2) for (_, cc), v in raw.items() if cc == c and v[4] is not None])
                  for c in cameras}
    out: dict = {}
    for (k, c), (total, dof, det, dof_det, angles, n_det, offset) in raw.items():
        p_det = float(chi2_dist.sf(det / det_factor[c], dof_det)) if dof_det > 0 else 1.0
        p_ang = float(chi2_dist.sf(angles / ang_factor[c], 2)) if angles is not None else None
        p = p_det if p_ang is None else min(1.0, 2.0 * min(p_det, p_ang))
        out.setdefault(k, {})[c] = CaptureCheck(
            k, c, int(n_det), total, dof, det, dof_det, det_factor[c], angles,
            ang_factor[c] if angles is not None else None, p_det, p_ang, p, bool(p >= false_alarm), offset)
    return out


def integrity_flag(check: CaptureCheck, false_alarm: float, angle_sigma_rad: float | None = None) -> CaptureFlag:
    """The flag of a capture that failed its integrity test, with a message that says what the numbers mean."""
    where = f"capture {check.capture!r}, camera {check.camera!r}"
    parts = [f"detections {check.chi2_detections:.1f} for {check.dof_detections} dof"
             + (f" (variance factor of its peers {check.detection_factor:.2f})" if check.detection_factor > 1 else "")]
    if check.chi2_angles is not None:
        parts.append(f"angles {check.chi2_angles:.1f} for 2 dof"
                     + (f" (factor {check.angle_factor:.2f})" if check.angle_factor > 1 else ""))
    angles_fail = check.p_angles is not None and check.p_angles < check.p_detections
    if angles_fail:
        what = (f"its {check.n_detections} detections put the unit at a pan/tilt that disagrees with the reported one"
                + (f" ({check.angle_offset_sigma:.1f} sigma of {angle_sigma_rad * 1e3:.2g} mrad from it at the fit)"
                   if check.angle_offset_sigma is not None and angle_sigma_rad else ""))
        fix = "check the angles of this capture in the session (or the unit's repeatability) and re-take it"
    else:
        what = f"its {check.n_detections} detections disagree with the calibration of the other captures"
        fix = ("check for a wrong detection (reflection, another target) or a camera or target that moved, and "
               "re-take the capture")
    msg = (f"{where}: {what} (leave-one-capture-out chi2 {check.chi2:.1f} for {check.dof} dof: {', '.join(parts)}; "
           f"p = {check.p_value:.1e} < {false_alarm:g}); left out of the chain: {fix}")
    return CaptureFlag(check.capture, check.camera, "integrity", msg, check.n_detections, check.chi2, check.dof,
                       check.p_value)
