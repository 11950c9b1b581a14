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
pan-tilt, ``rows`` for a fixed camera (minus what the capture alone determines of the pose, ~0). Under the model
``chi2 ~ chi2(dof)``; a capture whose p-value is below the false-alarm rate fails. Linearised (Cook's distance and
the deleted residuals of regression diagnostics, Baarda's data snooping per group), so it costs one small matrix per
capture instead of a re-solve.

Pure functions on arrays; :func:`lasercal.solve.joint.solve_joint` calls them after its final fit and leaves a
capture that fails (the worst first, then re-solves and tests again) out of the chain, with a :class:`CaptureFlag`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2 as chi2_dist

DETERMINED_EIGENVALUE = 1e-6
"""An eigenvalue of ``I - P`` below this is a direction the capture alone determines (its angles): dropped."""

FLAG_CODES = ("ambiguous", "no_support", "integrity")
"""Why a capture was left out: two clearly different poses explain it about equally well; none of its detections
fits the chain near the reported angles; its data disagree with the calibration of the other captures."""


@dataclass(frozen=True)
class CaptureCheck:
    """The integrity test of one capture of one camera.

    capture, camera; n_detections : its inlier detections; chi2 : ``r^T (I - P)^+ r`` (module docstring); dof ;
    p_value : ``P(chi2(dof) >= chi2)``; passed : ``p_value >= false_alarm``; angle_prior_chi2 : on a pan-tilt, the
    chi2 of the estimated angles against the reported ones (None for a fixed camera)
    """

    capture: str
    camera: str
    n_detections: int
    chi2: float
    dof: int
    p_value: float
    passed: bool
    angle_prior_chi2: float | None = None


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
    ``(J^T J)^-1``."""
    Jk = J_k.toarray() if hasattr(J_k, "toarray") else np.asarray(J_k, float)
    m = len(r_k)
    nz = np.flatnonzero(np.any(Jk != 0, axis=0))        # the columns the capture touches: a small dense product
    Jc = Jk[:, nz]
    P = Jc @ cov[np.ix_(nz, nz)] @ Jc.T
    lam, V = np.linalg.eigh(np.eye(m) - 0.5 * (P + P.T))
    keep = lam > DETERMINED_EIGENVALUE
    proj = V[:, keep].T @ r_k
    return float(np.sum(proj ** 2 / lam[keep])), int(keep.sum())


def check_capture(capture: str, camera: str, r_k: np.ndarray, J_k, cov: np.ndarray, n_detections: int,
                  false_alarm: float, angle_prior_chi2: float | None = None) -> CaptureCheck:
    """The :class:`CaptureCheck` of one capture's rows (see :func:`deleted_residual_chi2`)."""
    stat, dof = deleted_residual_chi2(r_k, J_k, cov)
    p = float(chi2_dist.sf(stat, dof)) if dof > 0 else 1.0
    return CaptureCheck(capture, camera, int(n_detections), stat, dof, p, bool(p >= false_alarm), angle_prior_chi2)


def integrity_flag(check: CaptureCheck, false_alarm: float, angle_sigma_rad: float | None = None) -> CaptureFlag:
    """The flag of a capture that failed its integrity test, with a message that says what the numbers mean."""
    where = f"capture {check.capture!r}, camera {check.camera!r}"
    msg = (f"{where}: its {check.n_detections} detections disagree with the calibration of the other captures "
           f"(leave-one-capture-out chi2 {check.chi2:.1f} for {check.dof} dof, p = {check.p_value:.1e} < "
           f"{false_alarm:g})")
    if check.angle_prior_chi2 is not None and angle_sigma_rad:
        msg += (f"; its fitted pan/tilt lie {np.sqrt(check.angle_prior_chi2):.1f} sigma "
                f"({angle_sigma_rad * 1e3:.2g} mrad each) from the reported ones")
    msg += ("; left out of the chain: check for a wrong detection (reflection, another target), a camera or target "
            "that moved, or wrong angles in the session, and re-take the capture")
    return CaptureFlag(check.capture, check.camera, "integrity", msg, check.n_detections, check.chi2, check.dof,
                       check.p_value)
