"""Joint refinement of every camera in the body frame, with errors in variables, and its uncertainty.

One nonlinear least-squares problem over all captures (``scipy.optimize.least_squares``, method "trf", analytic
sparse Jacobian). Every residual is whitened by the sigma of what it compares, so the cost is a chi2 and the
parameter covariance is ``(J^T J)^-1`` (:mod:`lasercal.solve.covariance`).

Parameters
----------
- each fixed camera (mount "body"): 6, the per-axis deviation of ``T_body_cam`` (FORMATS.md) from its start;
- each pan-tilt chain: 14 of the 18 components of its three factors (4 gauge freedoms fixed, see
  :mod:`lasercal.solve.covariance`);
- per capture and pan-tilt: the joint angles (pan, tilt) actually reached, in the unit's reported scale;
- each target: its position in the body frame (3).

Residuals (in this order in the residual vector; each kind is one unit of :mod:`lasercal.solve.residuals`)
--------------------------------------------------------------------------------------------------------
- reprojection: ``L^-1 (uv_pred - uv)`` for every detection, ``L L^T`` its 2x2 covariance (robust loss);
- epipolar: the Sampson distance of a (camera a, camera b) pair of detections of the same target in the same
  capture under the relative pose ``T_a_b`` of the two cameras at that capture, whitened by the detections'
  covariances (or ``epipolar_sigma_px``). See :class:`JointProblem` for why its default weight is zero for targets
  that are parameters;
- target priors: ``L_t^-1 (p_body - p_scan_in_body)``, ``L_t L_t^T`` the target's prior covariance (scan noise and
  registration);
- angle priors: ``(angle - reported) / sigma``: with encoders the reading and the encoder noise, without pose return
  the commanded angle and the per-move repeatability. The same structure; only the sigma differs.

Procedure (targets held at the scan in stages 1-2, each detection whitened there by its covariance plus its
target's prior projected into the image):

1. a graduated robust start: the loss scale starts in pixels at what the start is off by (3x the 30th percentile of
   each camera's residuals) and narrows 4x or more per stage down to 3 sigma, each pan-tilt capture's angles fitted
   alone first, then each mount (fixed camera, pan-tilt) on its own detections; then one robust fit of everything;
2. outlier rejection (whitened residual norm of a detection > 4, repeated until the set is stable), each pan-tilt
   capture classified against its own best angles: before each round, an exhaustive consensus over its detections
   with the chain held and the angle prior (:mod:`lasercal.solve.consensus`: every detection is a minimal sample of
   the two angles), so a capture left with a few good detections among wrong ones keeps the good ones, and a capture
   that two clearly different poses explain about equally well, or that no detection supports, is left out and
   flagged rather than solved silently;
3. an ordinary least-squares fit on the inliers with the targets free, whose ``(J^T J)^-1`` is the covariance;
   detections re-classified against it (good ones re-admitted) and re-solved until the set is stable;
4. per-capture integrity (:mod:`lasercal.solve.integrity`): each capture of each camera, its residuals tested
   against their own covariance, which is the leave-one-capture-out test against the calibration of the others
   (linearised); the worst capture that fails is left out and flagged with the reason, and 3-4 run again.

The flags (``JointResult.flags``, one :class:`~lasercal.solve.integrity.CaptureFlag` per capture and camera left
out: "ambiguous", "no_support", "integrity") say which per-capture poses are not measurements; the caller reports
them.

The numbers of the procedure (loss, scales, thresholds, rounds, iteration limits) are the fields of
:class:`JointOptions`, with their defaults above. The robust loss is a redescending Cauchy by default: a wrong match
is thousands of thermal sigmas off, and a Huber loss (linear tails) still lets 30% of them pull the chain by tens of
millimetres. Per-capture poses are given twice:
the JOINT estimate (chain at that capture's estimated angles) and each capture's OWN estimate (that capture's
detections alone, targets fixed at their refined positions), which is what a repeatability test compares.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field, replace
from typing import Mapping, Sequence

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares

from ..errors import DegenerateError
from ..geometry.camera import CameraModel
from ..geometry.lie import deviation, perturb_rodrigues, right_deviation, whitener
from ..geometry.pose import invert, inverse_transform_points
from .consensus import capture_consensus, consensus_flag, outlier_cost
from .covariance import CHAIN_FREE, ParameterCovariance, chain_from_params, covariance_from_jacobian, sigma6
from .integrity import CaptureCheck, CaptureFlag, check_captures, integrity_flag
from .residuals import (AnglePrior, Epipolar, FixedCameraReprojection, JacobianTriplets, PanTiltReprojection,
                        ParameterLayout, TargetPrior, fixed_camera_terms)
from .residuals.reprojection import project_batch  # noqa: F401  (part of this module's API: tests, diagnostics)

try:  # optional: without it the solve is correct, but multi-threaded BLAS on a busy machine can be 10-50x slower
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover
    threadpool_limits = None

LOSSES = ("linear", "huber", "soft_l1", "cauchy")
OUTLIER_THRESHOLD = 4.0
"""Default: a detection is an outlier when its whitened residual norm exceeds this (p ~ 3e-4 for chi2 with 2 dof)."""
JACOBIANS = ("analytic", "2-point")

GRADUATED_PERCENTILE = 30.0
"""The graduated start reads what the start is off by from this percentile of a camera's residual norms (the good
detections even with 30-50% outliers: with the median, 30% outliers of a few hundred pixels made the first stage
30 px wide and the chain walked a metre away)."""
GRADUATED_SPREAD = 3.0
"""A graduated stage's loss scale is this multiple of that percentile (wide enough that the good detections sit in
the quadratic part)."""
AMBIGUITY_CHI2 = 9.21
"""Default: a capture is ambiguous when a clearly different pose of it costs less than this chi2 more than the best
(2 ln 100: a likelihood ratio below 100)."""
INTEGRITY_FALSE_ALARM = 1e-4
"""Default: a capture fails its integrity test at a p-value below this: one good capture in 10^4 is left out (the
p-values are uniform on clean synthetic data: 0.67 % below 0.01 over 600 tests), so a session of 24 captures loses a
good one in about 1 of 400 calibrations; 1e-3 flagged a good capture of the bundled demo (p 8.9e-4), while what the
test is for is hundreds of sigmas off (a kept wrong match, a knocked camera, wrong angles in the session)."""
GRADUATED_SHRINK = 4.0
"""Each graduated stage is at least this much narrower than the previous one (8 stages reach 3 sigma from 3 px at
0.008 px detections)."""


@dataclass(frozen=True)
class JointOptions:
    """Tuning of :func:`solve_joint`, in the style of pycolmap's estimation options (the data and its noise model are
    the :class:`JointProblem`).

    Attributes
    ----------
    loss : robust loss of the reprojection and epipolar rows in the robust stages, one of :data:`LOSSES`: "cauchy"
        (default, redescending: a wrong match is thousands of thermal sigmas off, and a Huber loss's linear tails still
        let 30% of them pull the chain by tens of millimetres); "linear": no robust stage
    loss_scale_px : where the loss leaves the quadratic, pixels (None: ``loss_scale_sigma`` detection sigmas, after
        a graduated start from pixels; a fixed value also switches the graduated start off)
    loss_scale_sigma : where the loss leaves the quadratic once graduated, in detection sigmas (3: a good detection
        is within it 99% of the time), also the floor of every graduated stage and of the per-capture angle refits
    outlier_threshold : whitened residual norm beyond which a detection is rejected (4: p ~ 3e-4 for chi2 with 2 dof,
        one good detection in ~3000)
    reject_outliers : reject detections beyond ``outlier_threshold`` after the robust fit and re-solve without them,
        until the inlier set is stable (False: every usable detection stays in)
    max_outlier_rounds : rounds of classification and robust re-fit with the targets held, at most (bounds a set
        that keeps changing)
    max_final_rounds : ordinary least-squares fits with the targets free, each followed by a re-classification
        (rejected detections that fit the final solution are re-admitted)
    max_graduated_stages : stages of the graduated start at most (each at least :data:`GRADUATED_SHRINK` times
        narrower: 8 reach 3 sigma from 3 px at 0.008 px detections)
    stage_max_nfev : function evaluations of each mount's fit in a graduated stage (a stage only has to reach the
        next basin, not converge)
    max_nfev : function evaluations of every other fit
    tolerance : ``ftol``, ``xtol`` and ``gtol`` of scipy's least_squares in every fit (relative; the covariance is
        taken at the solution, so the fit must converge well below the sigmas)
    angle_refit_max_nfev : function evaluations of each stage of one capture's angle refit (2 parameters)
    own_estimates : also estimate each capture's own pose per camera (its detections alone; what a repeatability test
        compares)
    scale_covariance_by_chi2 : multiply ``(J^T J)^-1`` by the reduced chi2. Off by default: the inputs' sigmas are
        the model, and a chi2 that is far from 1 is a finding to report, not to hide
    jacobian : "analytic" (default) or "2-point" (finite differences with ``jac_sparsity``: a check, slower)
    consensus : in the outlier rounds, each pan-tilt capture's angles and inliers from an exhaustive consensus over
        its detections, the chain held, with the angle prior (:mod:`lasercal.solve.consensus`): a capture left with
        few good detections among wrong ones keeps the good ones, and a capture that two poses explain is left out
        and flagged ("ambiguous"), as is one that no detection supports ("no_support"). False: a robust refit of
        each capture's angles from where the joint fit left them (before issue 18)
    ambiguity_chi2 : cost margin (chi2) below which a clearly different pose makes a capture ambiguous
        (:data:`AMBIGUITY_CHI2`, a likelihood ratio of 100)
    integrity : after the final fit, test each capture of each camera against the calibration of the others
        (:mod:`lasercal.solve.integrity`, leave-one-capture-out); the worst failing one is left out and flagged
        ("integrity"), the rest re-solved and tested again
    integrity_false_alarm : p-value below which a capture fails (:data:`INTEGRITY_FALSE_ALARM`)
    max_integrity_rounds : captures left out by the integrity test at most (one per round; failures beyond are
        reported in ``JointResult.capture_checks`` but kept: that many failing captures point at the noise model,
        e.g. an angle sigma or detection covariances that are too small, not at the captures)
    """

    loss: str = "cauchy"
    loss_scale_px: float | None = None
    loss_scale_sigma: float = 3.0
    outlier_threshold: float = OUTLIER_THRESHOLD
    reject_outliers: bool = True
    max_outlier_rounds: int = 6
    max_final_rounds: int = 4
    max_graduated_stages: int = 8
    stage_max_nfev: int = 50
    max_nfev: int = 200
    tolerance: float = 1e-10
    angle_refit_max_nfev: int = 30
    own_estimates: bool = True
    scale_covariance_by_chi2: bool = False
    jacobian: str = "analytic"
    consensus: bool = True
    ambiguity_chi2: float = AMBIGUITY_CHI2
    integrity: bool = True
    integrity_false_alarm: float = INTEGRITY_FALSE_ALARM
    max_integrity_rounds: int = 4

    def __post_init__(self):
        if self.loss not in LOSSES:
            raise ValueError(f"JointOptions.loss={self.loss!r} but expected one of {LOSSES}")
        if self.jacobian not in JACOBIANS:
            raise ValueError(f"JointOptions.jacobian={self.jacobian!r} but expected one of {JACOBIANS}")
        if self.loss_scale_px is not None and not self.loss_scale_px > 0:
            raise ValueError(f"JointOptions.loss_scale_px={self.loss_scale_px!r} but expected > 0 or None")
        if not 0 < self.integrity_false_alarm < 1:
            raise ValueError(f"JointOptions.integrity_false_alarm={self.integrity_false_alarm!r} but expected in "
                             f"(0, 1)")
        for name in ("loss_scale_sigma", "outlier_threshold", "tolerance", "ambiguity_chi2"):
            if not getattr(self, name) > 0:
                raise ValueError(f"JointOptions.{name}={getattr(self, name)!r} but expected > 0")
        for name in ("max_outlier_rounds", "max_graduated_stages", "max_integrity_rounds"):
            if getattr(self, name) < 0:
                raise ValueError(f"JointOptions.{name}={getattr(self, name)!r} but expected >= 0")
        for name in ("max_final_rounds", "stage_max_nfev", "max_nfev", "angle_refit_max_nfev"):
            if getattr(self, name) < 1:
                raise ValueError(f"JointOptions.{name}={getattr(self, name)!r} but expected >= 1")


# ----------------------------------------------------------------------------------------------------------------
# Problem, state and result records
# ----------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Observation:
    """One matched detection.

    capture : capture id; camera : camera name; target : index into ``JointProblem.targets_body`` (-1: a feature
    that is not a scan target, usable only in an epipolar pair); uv : (2,) pixel (OpenCV convention);
    cov : (2, 2) its covariance, px^2.
    """

    capture: str
    camera: str
    target: int
    uv: np.ndarray
    cov: np.ndarray

    def __post_init__(self):
        uv = np.asarray(self.uv, dtype=np.float64).reshape(-1)
        cov = np.asarray(self.cov, dtype=np.float64)
        if uv.shape != (2,):
            raise ValueError(f"{uv.shape=} but expected (2,)")
        if cov.shape != (2, 2):
            raise ValueError(f"{cov.shape=} but expected (2, 2)")
        object.__setattr__(self, "uv", uv)
        object.__setattr__(self, "cov", cov)
        object.__setattr__(self, "target", int(self.target))


@dataclass(frozen=True, eq=False)
class JointProblem:
    """Everything the joint solve needs, as arrays (the lead builds it from a session).

    Attributes
    ----------
    cameras : camera name -> CameraModel (intrinsics are held fixed)
    mounts : camera name -> "body" or a pan-tilt name (one camera per pan-tilt)
    targets_body : (N, 3) target positions from the scan, mapped into the body frame (prior means), metres
    targets_cov : (N, 3, 3) their prior covariances (scan noise + registration), m^2
    captures : capture ids
    angles : capture -> pan-tilt -> (pan, tilt) as reported (encoders) or commanded (no pose return), radians
    encoders : pan-tilt -> the unit reports measured angles
    angle_sigma_rad : pan-tilt -> sigma of the true reached angle around ``angles`` (encoder noise with encoders,
        else the per-move repeatability)
    observations : matched detections
    epipolar : (index of an observation in camera a, index of one in camera b) pairs, same target, same capture
    initial : fixed camera name -> T_body_cam (4, 4); pan-tilt name -> PanTiltChain (in the reported-angle scale)
    epipolar_weight : weight of an epipolar pair whose two detections are both of parameterised targets.
        Such a pair is already implied by the two reprojection terms (both rays must pass through the same estimated
        target), so counting it again would use the same pixel noise twice and make the covariance optimistic:
        the default 0.0 keeps it as a diagnostic residual only. A pair with a detection of target -1 (a feature
        seen by both cameras but not in the scan) has weight 1: there the epipolar term is the only link, and it
        constrains the relative pose of the two cameras directly, free of any scan or registration error.
    epipolar_sigma_px : sigma of the epipolar residual, pixels (None: from the two detections' covariances)

    The epipolar weight and sigma are part of the noise model (they change the Cramer-Rao bound, :func:`crb`), so they
    are here; how the solve gets there (robust loss, rejection, iteration limits) is in :class:`JointOptions`.
    """

    cameras: Mapping[str, CameraModel]
    mounts: Mapping[str, str]
    targets_body: np.ndarray
    targets_cov: np.ndarray
    captures: Sequence[str]
    angles: Mapping[str, Mapping[str, tuple]]
    encoders: Mapping[str, bool]
    angle_sigma_rad: Mapping[str, float]
    observations: Sequence[Observation]
    epipolar: Sequence[tuple] = ()
    initial: Mapping[str, object] = field(default_factory=dict)
    epipolar_weight: float = 0.0
    epipolar_sigma_px: float | None = None

    def __post_init__(self):
        tb = np.asarray(self.targets_body, dtype=np.float64)
        tc = np.asarray(self.targets_cov, dtype=np.float64)
        if tb.ndim != 2 or tb.shape[1] != 3:
            raise ValueError(f"targets_body.shape={tb.shape} but expected (N, 3)")
        if tc.shape != (len(tb), 3, 3):
            raise ValueError(f"targets_cov.shape={tc.shape} but expected ({len(tb)}, 3, 3)")
        object.__setattr__(self, "targets_body", tb)
        object.__setattr__(self, "targets_cov", tc)
        object.__setattr__(self, "captures", list(self.captures))
        object.__setattr__(self, "observations", list(self.observations))
        object.__setattr__(self, "epipolar", [(int(a), int(b)) for a, b in self.epipolar])
        for cam, mount in self.mounts.items():
            if cam not in self.cameras:
                raise ValueError(f"mounts[{cam!r}] but no camera {cam!r} in cameras")
            key = cam if mount == "body" else mount
            if key not in self.initial and not (mount != "body" and cam in self.initial):
                raise ValueError(f"initial[{key!r}] missing: give T_body_cam (4, 4) of a fixed camera or the "
                                 f"PanTiltChain of a pan-tilt")
        ptus = [m for m in self.mounts.values() if m != "body"]
        if len(set(ptus)) != len(ptus):
            raise ValueError(f"mounts={dict(self.mounts)}: one camera per pan-tilt is supported")
        caps = set(self.captures)
        for i, o in enumerate(self.observations):
            if o.camera not in self.mounts:
                raise ValueError(f"observations[{i}].camera={o.camera!r} has no mount")
            if o.capture not in caps:
                raise ValueError(f"observations[{i}].capture={o.capture!r} is not in captures")
            if not -1 <= o.target < len(tb):
                raise ValueError(f"observations[{i}].target={o.target} but expected -1 .. {len(tb) - 1}")
            mount = self.mounts[o.camera]
            if mount != "body" and mount not in self.angles.get(o.capture, {}):
                raise ValueError(f"observations[{i}]: angles[{o.capture!r}][{mount!r}] missing for camera "
                                 f"{o.camera!r} on pan-tilt {mount!r}")
        for a, b in self.epipolar:
            oa, ob = self.observations[a], self.observations[b]
            if oa.capture != ob.capture or oa.camera == ob.camera:
                raise ValueError(f"epipolar pair ({a}, {b}) must be two cameras in one capture, got "
                                 f"{oa.camera}@{oa.capture} and {ob.camera}@{ob.capture}")

    @property
    def pan_tilts(self) -> list[str]:
        return [m for m in dict.fromkeys(self.mounts.values()) if m != "body"]

    def camera_on(self, ptu: str) -> str:
        return next(c for c, m in self.mounts.items() if m == ptu)

    def initial_state(self) -> "JointState":
        """The start: initial poses and chains, the reported/commanded angles, the scanned targets."""
        poses = {c: np.asarray(self.initial[c], dtype=np.float64) for c, m in self.mounts.items() if m == "body"}
        chains = {p: self.initial[p] if p in self.initial else self.initial[self.camera_on(p)]
                  for p in self.pan_tilts}
        angles = {k: {p: tuple(float(a) for a in v) for p, v in self.angles.get(k, {}).items() if p in chains}
                  for k in self.captures}
        return JointState(poses, chains, angles, self.targets_body.copy())


@dataclass(frozen=True, eq=False)
class JointState:
    """A value of every joint parameter (the solution, a start, or a simulator's truth for :func:`crb`).

    poses : fixed camera -> T_body_cam (4, 4); chains : pan-tilt -> PanTiltChain (reported-angle scale);
    angles : capture -> pan-tilt -> (pan, tilt) reached, radians, reported scale; targets_body : (N, 3) metres.
    """

    poses: dict
    chains: dict
    angles: dict
    targets_body: np.ndarray

    def T_body_cam(self, camera: str, capture: str, mounts: Mapping[str, str]) -> np.ndarray:
        """(4, 4) pose of a camera at a capture."""
        mount = mounts[camera]
        if mount == "body":
            return self.poses[camera]
        pan, tilt = self.angles[capture][mount]
        return self.chains[mount].T_body_cam(pan, tilt)


@dataclass(frozen=True, eq=False)
class PoseEstimate:
    """T_body_cam (4, 4) with its 6x6 covariance and sigmas (per-axis deviation order x y z roll pitch yaw)."""

    T_body_cam: np.ndarray
    cov: np.ndarray
    sigma: np.ndarray


@dataclass(frozen=True, eq=False)
class CapturePose:
    """One camera at one capture.

    joint : the joint estimate at this capture (chain at this capture's estimated angles)
    own : this capture's own estimate (its inlier detections alone, targets fixed at their refined values), None
        with fewer than 4 inliers. ``own.cov`` includes the refined targets' uncertainty (the error against the
        truth); ``own_cov_pixels`` only the detections' noise (the spread expected between repeated captures).
    angles : (pan, tilt) estimated for this capture, None for a fixed camera
    rms_px, worst_px : over this capture's inlier detections of this camera; n_points : their number
    flag : why the capture was left out of the solve (:class:`~lasercal.solve.integrity.CaptureFlag`), None when it
        is in. A flagged capture's joint pose is the chain at the prior angles (its covariance says so): do not use
        it as a measurement
    check : its integrity test (:class:`~lasercal.solve.integrity.CaptureCheck`) at the final fit, None when not
        run or left out
    """

    joint: PoseEstimate
    own: PoseEstimate | None
    own_cov_pixels: np.ndarray | None
    own_rms_px: float | None
    angles: tuple | None
    rms_px: float
    worst_px: float
    n_points: int
    n_outliers: int
    flag: CaptureFlag | None = None
    check: CaptureCheck | None = None


@dataclass(frozen=True)
class ResidualStats:
    """RMS (of the per-detection residual norm) and worst residual, pixels, over inliers."""

    rms_px: float
    worst_px: float
    n_points: int
    n_outliers: int


@dataclass(frozen=True, eq=False)
class JointResult:
    """The joint solution and its diagnostics.

    Attributes
    ----------
    state : JointState of the solution
    poses : fixed camera -> PoseEstimate (joint estimate over all captures)
    chains : pan-tilt -> PanTiltChain (reported-angle scale; factors in the gauge of the initial chain)
    captures : capture -> camera -> CapturePose
    targets_body : (N, 3) refined targets; targets_cov : (N, 3, 3) their covariance
    covariance : ParameterCovariance of the whole parameter vector (use ``pose_cov`` for derived poses)
    residuals_px : (n_obs, 2) ``uv_pred - uv`` of every observation at the solution (NaN for target -1)
    normalised : (n_obs,) whitened residual norm of every observation
    inliers : (n_obs,) bool; outliers : indices of the rejected observations
    epipolar_px : (n_pairs,) Sampson distance of each epipolar pair, undistorted pixels (diagnostic for weight 0)
    per_camera : camera -> ResidualStats; per_capture : capture -> camera -> ResidualStats
    cost : 0.5 * chi2 of the final fit; chi2_reduced : chi2 / (n_residuals - n_params)
    n_iterations : Jacobian evaluations over all stages; n_residuals, n_params
    success, message : of the final least-squares run; time_s : wall time of the solve
    options : the JointOptions of the solve (a re-solve, e.g. leave-one-target-out, starts from them)
    flags : the captures left out of the solve, each a :class:`~lasercal.solve.integrity.CaptureFlag` with the
        reason (consensus order, then integrity order); their detections are not in ``inliers``
    capture_checks : capture -> camera -> :class:`~lasercal.solve.integrity.CaptureCheck` of the captures in the
        final fit (empty with ``options.integrity`` False)
    """

    state: JointState
    poses: dict
    chains: dict
    captures: dict
    targets_body: np.ndarray
    targets_cov: np.ndarray
    covariance: ParameterCovariance
    residuals_px: np.ndarray
    normalised: np.ndarray
    inliers: np.ndarray
    outliers: tuple
    epipolar_px: np.ndarray
    per_camera: dict
    per_capture: dict
    cost: float
    chi2_reduced: float
    n_iterations: int
    n_residuals: int
    n_params: int
    success: bool
    message: str
    time_s: float
    options: JointOptions = JointOptions()
    flags: tuple = ()
    capture_checks: dict = field(default_factory=dict)

    @property
    def flagged(self) -> set:
        """The (capture, camera) pairs left out of the solve."""
        return {(f.capture, f.camera) for f in self.flags}

    def pose_cov(self, camera: str, pan_rad: float | None = None, tilt_rad: float | None = None,
                 include_angle_noise: bool = False):
        """``(T_body_cam, cov6)`` of a camera; for a pan-tilt camera at any (pan, tilt), captured or not."""
        return self.covariance.pose_cov(camera, pan_rad, tilt_rad, include_angle_noise)

    def T_body_cam(self, camera: str, pan_rad: float | None = None, tilt_rad: float | None = None) -> np.ndarray:
        return self.pose_cov(camera, pan_rad, tilt_rad)[0]


# ----------------------------------------------------------------------------------------------------------------
# The model: parameter layout, residuals, analytic sparse Jacobian
# ----------------------------------------------------------------------------------------------------------------

class _Model:
    """Residuals and Jacobian of a JointProblem around a centre state; ``x = 0`` is the centre (angles: absolute).

    The parameter layout (:class:`lasercal.solve.residuals.ParameterLayout`) and the residual rows, in this order:
    reprojection of the active detections (2 rows each, in observation order), the weighted epipolar pairs (1 each),
    the target priors (3 per target), the angle priors (2 per capture and pan-tilt). Each kind of row is one unit of
    :mod:`lasercal.solve.residuals`; :meth:`_evaluate` calls them in turn.
    """

    def __init__(self, problem: JointProblem, centre: JointState, active: np.ndarray,
                 loss_scale_px: float | None = None, loss_scale_sigma: float = 3.0):
        self.pb = problem
        self.centre = centre
        obs = problem.observations
        self.n_obs = len(obs)
        self.active = np.asarray(active, bool) & np.array([o.target >= 0 for o in obs], bool)
        # --- layout
        self.blocks: dict[str, slice] = {}
        n = 0

        def add(name, size):
            nonlocal n
            self.blocks[name] = slice(n, n + size)
            n += size

        self.fixed = [c for c, m in problem.mounts.items() if m == "body"]
        self.ptus = problem.pan_tilts
        for c in self.fixed:
            add(f"camera/{c}", 6)
        for p in self.ptus:
            add(f"chain/{p}", 14)
        self.angle_keys = [(k, p) for k in problem.captures for p in self.ptus if p in centre.angles.get(k, {})]
        self.angle_index = {key: i for i, key in enumerate(self.angle_keys)}
        self.angle_start = n
        for k, p in self.angle_keys:
            add(f"angles/{k}/{p}", 2)
        self.n_targets = len(problem.targets_body)
        add("targets", 3 * self.n_targets)
        self.target_start = self.blocks["targets"].start
        self.n_params = n
        self.layout = ParameterLayout(self.blocks, self.angle_start, self.target_start, n)
        # --- observation arrays
        self.uv = np.array([o.uv for o in obs]).reshape(-1, 2)
        covs = np.array([o.cov for o in obs]).reshape(-1, 2, 2)
        self.W = whitener(covs) if len(obs) else np.zeros((0, 2, 2))
        self.sigma_px = np.sqrt(np.trace(covs, axis1=1, axis2=2) / 2) if len(obs) else np.zeros(0)
        self.target = np.array([o.target for o in obs], int)
        self.per_camera = {}
        for c in problem.mounts:
            idx = np.array([i for i, o in enumerate(obs) if o.camera == c and self.active[i]], int)
            self.per_camera[c] = idx
        self.obs_angle = np.array([self.angle_index.get((o.capture, problem.mounts[o.camera]), -1) for o in obs],
                                  int)
        # --- residual rows: reprojection of active obs, epipolar pairs, target priors, angle priors
        self.rep_obs = np.concatenate([self.per_camera[c] for c in problem.mounts]) if obs else np.zeros(0, int)
        self.rep_obs = np.sort(self.rep_obs)
        self.rep_row = np.full(self.n_obs, -1)
        self.rep_row[self.rep_obs] = 2 * np.arange(len(self.rep_obs))
        n_rep = 2 * len(self.rep_obs)
        self.epipolar = Epipolar(problem, self.active, self.layout, self.obs_angle, self.state, n_rep)
        self.all_pairs = self.epipolar.all_pairs
        self.epi_start = n_rep
        self.tprior_start = n_rep + len(self.epipolar.pairs)
        self.aprior_start = self.tprior_start + 3 * self.n_targets
        self.n_res = self.aprior_start + 2 * len(self.angle_keys)
        self._units = None   # built on the first evaluation: a model built for its layout alone does not pay for them
        # robust loss scale per residual (whitened units); inf: linear (priors)
        scale = np.full(self.n_res, np.inf)
        if loss_scale_px is None:
            scale[:n_rep] = loss_scale_sigma
        else:
            scale[:n_rep] = np.repeat(loss_scale_px / self.sigma_px[self.rep_obs], 2)
        scale[self.epi_start:self.tprior_start] = loss_scale_sigma if loss_scale_px is None else \
            loss_scale_px / self.epipolar.sigma_px
        self.loss_scale = scale
        self._cache_x = None

    def _residual_units(self) -> list:
        """One unit per camera's reprojections (mount order), then the epipolar pairs, target and angle priors."""
        pb, units = self.pb, []
        for c, mount in pb.mounts.items():
            idx = self.per_camera[c]
            if len(idx) == 0:
                continue
            args = (self.rep_row[idx], self.W[idx], self.uv[idx], self.target[idx], self.layout)
            if mount == "body":
                units.append(FixedCameraReprojection(pb.cameras[c], self.centre.poses[c], self.blocks[f"camera/{c}"],
                                                     *args))
            else:
                units.append(PanTiltReprojection(pb.cameras[c], self.centre.chains[mount],
                                                 self.blocks[f"chain/{mount}"], self.obs_angle[idx], *args))
        if self.epipolar.pairs:
            units.append(self.epipolar)
        if self.n_targets:
            units.append(TargetPrior(pb.targets_body, pb.targets_cov, self.layout, self.tprior_start))
        if self.angle_keys:
            reported = np.array([pb.angles[k][p] for k, p in self.angle_keys], float).reshape(-1, 2)
            sigma = np.array([float(pb.angle_sigma_rad[p]) for _, p in self.angle_keys]).reshape(-1)
            units.append(AnglePrior(reported, sigma, self.layout, self.aprior_start))
        return units

    def epipolar_residuals(self, state: JointState, pairs) -> tuple[np.ndarray, np.ndarray]:
        """Whitened Sampson residual and Sampson distance (undistorted pixels) of each pair at ``state``."""
        return self.epipolar.residuals(state, pairs)

    # --- parameters ------------------------------------------------------------------------------------------------
    def x0(self) -> np.ndarray:
        x = np.zeros(self.n_params)
        x[self.angle_start:self.angle_start + 2 * len(self.angle_keys)] = np.array(
            [self.centre.angles[k][p] for k, p in self.angle_keys], float).reshape(-1)
        return x

    def x_from_state(self, state: JointState) -> np.ndarray:
        """Parameter vector of a state whose chains lie in this model's gauge slice (true for solve outputs): the
        inverse of :meth:`state`."""
        x = self.x0()
        for c in self.fixed:
            x[self.blocks[f"camera/{c}"]] = deviation(state.poses[c], self.centre.poses[c])
        for p in self.ptus:
            c0, c1 = self.centre.chains[p], state.chains[p]
            full = []
            for a, b in ((c0.T_body_pan, c1.T_body_pan), (c0.T_pan_tilt, c1.T_pan_tilt),
                         (c0.T_tilt_cam, c1.T_tilt_cam)):
                full += list(right_deviation(b, a))
            x[self.blocks[f"chain/{p}"]] = np.concatenate(full)[CHAIN_FREE]
        for k, p in self.angle_keys:
            x[self.blocks[f"angles/{k}/{p}"]] = state.angles[k][p]
        x[self.blocks["targets"]] = (state.targets_body - self.centre.targets_body).reshape(-1)
        return x

    def state(self, x: np.ndarray) -> JointState:
        poses = {c: perturb_rodrigues(self.centre.poses[c], x[self.blocks[f"camera/{c}"]]) for c in self.fixed}
        chains = {p: chain_from_params(self.centre.chains[p], x[self.blocks[f"chain/{p}"]]) for p in self.ptus}
        angles = {k: dict(v) for k, v in self.centre.angles.items()}
        for k, p in self.angle_keys:
            angles[k][p] = tuple(float(a) for a in x[self.blocks[f"angles/{k}/{p}"]])
        targets = self.centre.targets_body + x[self.blocks["targets"]].reshape(-1, 3)
        return JointState(poses, chains, angles, targets)

    # --- evaluation -----------------------------------------------------------------------------------------------
    def _evaluate(self, x: np.ndarray, want_jac: bool = True):
        """(residuals (n_res,), Jacobian csr (n_res, n_params) or None): every residual unit in turn."""
        if self._cache_x is not None and np.array_equal(x, self._cache_x) and (self._cache[1] is not None
                                                                              or not want_jac):
            return self._cache
        targets = self.centre.targets_body + x[self.blocks["targets"]].reshape(-1, 3)
        res = np.zeros(self.n_res)
        jac = JacobianTriplets(want_jac)
        if self._units is None:
            self._units = self._residual_units()
        for unit in self._units:
            unit.evaluate(x, targets, res, jac)
        J = jac.csr((self.n_res, self.n_params)) if want_jac else None
        self._cache_x = x.copy()
        self._cache = (res, J)
        return self._cache

    def fun(self, x):
        return self._evaluate(x, want_jac=False)[0]

    def jac(self, x):
        J = self._evaluate(x)[1]
        return J.toarray() if self.dense else J

    dense = True

    def sparsity(self) -> sp.csr_matrix:
        """(n_res, n_params) 0/1 pattern of the Jacobian (for ``jac_sparsity`` with finite differences)."""
        J = self._evaluate(self.x0())[1]
        P = J.copy()
        P.data[:] = 1.0
        # structural zeros that happen to be numerically zero at x0 stay covered: the pattern is by construction
        return P

    def loss(self, kind: str):
        """A per-residual robust loss for least_squares: ``kind`` on reprojection/epipolar rows, linear on priors."""
        c2 = self.loss_scale ** 2
        robust = np.isfinite(c2)

        def rho(z):
            out = np.empty((3, z.size))
            out[0], out[1], out[2] = z, 1.0, 0.0
            s = z[robust] / c2[robust]
            if kind == "huber":
                big = s > 1
                r0 = np.where(big, 2 * np.sqrt(s) - 1, s)
                r1 = np.where(big, 1 / np.sqrt(np.maximum(s, 1e-300)), 1.0)
                r2 = np.where(big, -0.5 / np.maximum(s, 1e-300) ** 1.5, 0.0)
            elif kind == "soft_l1":
                t = 1 + s
                r0, r1, r2 = 2 * (np.sqrt(t) - 1), 1 / np.sqrt(t), -0.5 / t ** 1.5
            elif kind == "cauchy":
                r0, r1, r2 = np.log1p(s), 1 / (1 + s), -1 / (1 + s) ** 2
            else:
                raise ValueError(f"loss={kind!r}")
            out[0, robust] = c2[robust] * r0
            out[1, robust] = r1
            out[2, robust] = r2 / c2[robust]
            return out

        return rho

    def observation_residuals(self, state: JointState):
        """(n_obs, 2) ``uv_pred - uv`` and (n_obs,) whitened norms of EVERY observation (NaN for target -1)."""
        pb = self.pb
        out = np.full((self.n_obs, 2), np.nan)
        for c in pb.mounts:
            idx = np.array([i for i, o in enumerate(pb.observations) if o.camera == c and o.target >= 0], int)
            if len(idx) == 0:
                continue
            cam = pb.cameras[c]
            for k in np.unique([pb.observations[i].capture for i in idx]):
                sel = idx[[pb.observations[i].capture == k for i in idx]]
                T = state.T_body_cam(c, k, pb.mounts)
                uv, _ = project_batch(cam, inverse_transform_points(T, state.targets_body[self.target[sel]]))
                out[sel] = uv - self.uv[sel]
        norm = np.linalg.norm(np.einsum("nij,nj->ni", self.W, np.nan_to_num(out)), axis=1)
        norm[np.isnan(out[:, 0])] = np.nan
        return out, norm


# ----------------------------------------------------------------------------------------------------------------
# Solve
# ----------------------------------------------------------------------------------------------------------------

def _run(model: _Model, x0: np.ndarray, loss, options: JointOptions, fix_targets: bool = False,
         max_nfev: int | None = None, free: np.ndarray | None = None):
    """least_squares on the model from x0. ``fix_targets``: hold the targets at x0 (a cheap first stage: the
    targets' 3 N columns are most of the problem but their priors keep them within millimetres of the scan).
    ``free`` : (n_params,) bool, the parameters that move (default: all; the targets' columns are removed from it
    with ``fix_targets``). Both only apply to the analytic Jacobian. ``max_nfev`` default ``options.max_nfev``."""
    tol = options.tolerance
    kw = dict(method="trf", loss=loss, x_scale="jac", ftol=tol, xtol=tol, gtol=tol,
              max_nfev=options.max_nfev if max_nfev is None else max_nfev)
    if options.jacobian == "2-point":
        return least_squares(model.fun, x0, jac="2-point", jac_sparsity=model.sparsity(), tr_solver="lsmr", **kw)
    # Dense "exact" trust-region steps: a few hundred parameters, and lsmr's inexact steps stall on the strongly
    # correlated chain parameters (measured: no convergence in 200 evaluations).
    model.dense = True
    free = np.ones(model.n_params, bool) if free is None else np.asarray(free, bool).copy()
    if fix_targets:
        free[model.blocks["targets"]] = False
    if free.all():
        return least_squares(model.fun, x0, jac=model.jac, tr_solver="exact", **kw)

    def embed(z):
        x = x0.copy()
        x[free] = z
        return x

    r = least_squares(lambda z: model.fun(embed(z)), x0[free], jac=lambda z: model.jac(embed(z))[:, free],
                      tr_solver="exact", **kw)
    r.x = embed(r.x)
    return r


def _stats(res_px, inliers, sel) -> ResidualStats:
    ok = sel & inliers & np.isfinite(res_px[:, 0])
    norms = np.linalg.norm(res_px[ok], axis=1)
    n_out = int((sel & ~inliers & np.isfinite(res_px[:, 0])).sum())
    if norms.size == 0:
        return ResidualStats(float("nan"), float("nan"), 0, n_out)
    return ResidualStats(float(np.sqrt(np.mean(norms ** 2))), float(norms.max()), int(norms.size), n_out)


def _fit(problem: JointProblem, start: JointState, active: np.ndarray, robust: bool, options: JointOptions,
         fix_targets: bool = False, scale_px: Mapping[str, float] | None = None, max_nfev: int | None = None,
         mount: str | None = None):
    """One least-squares run from ``start`` on the active observations. Returns (model, x, scipy result).

    ``scale_px`` : camera -> where the robust loss of its reprojection rows leaves the quadratic, pixels (a stage of
    the graduated start; never below ``options.loss_scale_sigma`` of a detection). None: the options' own scale.
    ``mount`` : a fixed camera's name or a pan-tilt's: fit only its parameters on its detections (the rest held).
    """
    free = None
    if mount is not None:
        active = active & np.array([problem.mounts[o.camera] == mount or o.camera == mount
                                    for o in problem.observations])
    model = _Model(problem, start, active, options.loss_scale_px, options.loss_scale_sigma)
    if mount is not None:
        free = np.zeros(model.n_params, bool)
        for name, sl in model.blocks.items():
            if name in (f"camera/{mount}", f"chain/{mount}") or (name.startswith("angles/") and
                                                                 name.endswith(f"/{mount}")):
                free[sl] = True
    if scale_px is not None:
        cam = np.array([o.camera for o in problem.observations])[model.rep_obs]
        px = np.array([scale_px[c] for c in cam], float)
        model.loss_scale[:model.epi_start] = np.repeat(
            np.maximum(px / model.sigma_px[model.rep_obs], options.loss_scale_sigma), 2)
    loss = model.loss(options.loss) if robust and options.loss != "linear" else "linear"
    r = _run(model, model.x0(), loss, options, fix_targets, max_nfev, free)
    return model, r.x, r


def _graduated_scales_px(problem: JointProblem, model: _Model, state: JointState, active: np.ndarray,
                         previous: Mapping[str, float] | None, options: JointOptions):
    """camera -> loss scale of the next stage of the graduated start, pixels: :data:`GRADUATED_SPREAD` times the
    :data:`GRADUATED_PERCENTILE` th percentile of the residual norms of the camera's active detections at ``state``
    (what the start is off by), at most the previous stage's over :data:`GRADUATED_SHRINK`, never below
    ``options.loss_scale_sigma`` times the camera's median detection sigma. Also returns whether every camera is at
    that floor."""
    res_px, _ = model.observation_residuals(state)
    norm = np.linalg.norm(res_px, axis=1)
    cam_of = np.array([o.camera for o in problem.observations])
    out, at_floor = {}, True
    for c in problem.mounts:
        sel = active & (cam_of == c) & np.isfinite(norm)
        if not sel.any():
            out[c] = np.inf
            continue
        floor = options.loss_scale_sigma * float(np.median(model.sigma_px[sel]))
        s = GRADUATED_SPREAD * float(np.percentile(norm[sel], GRADUATED_PERCENTILE))
        if previous is not None and np.isfinite(previous.get(c, np.inf)):
            s = min(s, previous[c] / GRADUATED_SHRINK)
        out[c] = max(s, floor)
        at_floor &= out[c] <= floor
    return out, at_floor


def _refit_capture_angles(problem: JointProblem, state: JointState, active: np.ndarray,
                          scale_px: Mapping[str, float] | None, options: JointOptions) -> JointState:
    """Each pan-tilt capture's own best (pan, tilt): its ``active`` detections of the pan-tilt's camera alone, the
    chain and the targets held, with the angle prior; a Cauchy loss graduated from pixels (``scale_px`` of the
    camera, or :data:`GRADUATED_SPREAD` times the median residual) down to ``options.loss_scale_sigma`` sigma. Two
    parameters and a handful of points: cheap, and the cure for a capture that the joint fit left in a wrong basin
    (the joint fit moves every capture's angles together with the chain; one capture's 2 angles alone can walk out of
    it). A capture keeps its angles when the refit is not better on a robust (Cauchy, ``options.loss_scale_sigma``)
    cost of its detections."""
    floor = options.loss_scale_sigma
    obs = problem.observations
    angles = {k: dict(v) for k, v in state.angles.items()}
    changed = False
    for ptu in problem.pan_tilts:
        cam_name = problem.camera_on(ptu)
        cam = problem.cameras[cam_name]
        chain = state.chains[ptu]
        sigma_a = float(problem.angle_sigma_rad[ptu])
        for k in problem.captures:
            if ptu not in angles.get(k, {}):
                continue
            idx = [i for i, o in enumerate(obs) if o.capture == k and o.camera == cam_name and active[i]
                   and o.target >= 0]
            if len(idx) < 2:
                continue
            W = whitener(np.array([obs[i].cov for i in idx]))
            uv = np.array([obs[i].uv for i in idx])
            p_body = state.targets_body[[obs[i].target for i in idx]]
            prior = np.asarray(problem.angles[k][ptu], float)

            def whitened(a):
                T = chain.T_body_cam(a[0], a[1])
                uv_pred, _ = project_batch(cam, inverse_transform_points(T, p_body))
                return np.einsum("nij,nj->ni", W, uv_pred - uv).ravel()

            def robust_cost(a):
                return float(np.sum(np.log1p((whitened(a) / floor) ** 2)) + np.sum(((a - prior) / sigma_a) ** 2))

            a0 = np.asarray(angles[k][ptu], float)
            a = a0.copy()
            r0 = np.linalg.norm(whitened(a).reshape(-1, 2), axis=1)
            sig = 1.0 / np.sqrt(np.abs(np.linalg.det(W)))  # per detection, px (geometric mean of the two axes)
            f = (scale_px or {}).get(cam_name, GRADUATED_SPREAD * float(np.median(r0 * sig)))
            f = max(float(f) / float(np.median(sig)), floor) if np.isfinite(f) else floor
            while True:
                a = least_squares(lambda z: np.concatenate([whitened(z), (z - prior) / sigma_a]), a,
                                  method="trf", loss="cauchy", f_scale=f, x_scale=sigma_a,
                                  max_nfev=options.angle_refit_max_nfev).x
                if f <= floor:
                    break
                f = max(f / GRADUATED_SHRINK, floor)
            if robust_cost(a) < robust_cost(a0):
                angles[k][ptu] = (float(a[0]), float(a[1]))
                changed = True
    return JointState(state.poses, state.chains, angles, state.targets_body) if changed else state


def _single_thread_blas():
    """Run the solve on one BLAS thread: its dense steps are a few hundred columns, where threads only add
    synchronisation, and on a loaded machine spinning BLAS threads made each trust-region step up to 0.4 s instead
    of 10 ms (measured, 2 cores)."""
    return threadpool_limits(1, user_api="blas") if threadpool_limits else contextlib.nullcontext()


def solve_joint(problem: JointProblem, *, start: JointState | None = None, exclude: Sequence[int] = (),
                options: JointOptions | None = None) -> JointResult:
    """Solve the joint problem (see the module docstring for the model and the procedure).

    Parameters
    ----------
    problem : JointProblem (the data and its noise model)
    start : start state (default ``problem.initial_state()``; e.g. a previous solution for a warm start)
    exclude : observation indices left out from the start (they are reported, as outliers)
    options : JointOptions (default ``JointOptions()``): robust loss, outlier rejection, iteration limits, own
        estimates, covariance scaling, Jacobian

    Raises
    ------
    DegenerateError : no observation of a parameterised target
    """
    with _single_thread_blas():
        return _solve_joint(problem, start, exclude, options if options is not None else JointOptions())


def _solve_joint(problem: JointProblem, start: JointState | None, exclude: Sequence[int], opt: JointOptions):
    t_start = time.perf_counter()
    obs = problem.observations
    n_obs = len(obs)
    usable = np.array([o.target >= 0 for o in obs], bool)
    if not usable.any():
        raise DegenerateError("no detection of a scan target; match detections to targets before solving")
    start = start or problem.initial_state()
    active = usable.copy()
    active[list(exclude)] = False
    n_iter = 0
    excluded = np.isin(np.arange(n_obs), list(exclude))
    # 1. robust fit from the start, targets held at the scan (a small dense problem: cheap and well conditioned),
    #    graduated: the loss scale starts in pixels at what the start is off by (3x the 30th percentile of each
    #    camera's residuals) and shrinks by 4x or more per stage to 3 detection sigmas. A start that is a few pixels
    #    off is thousands of thermal sigmas off: a 3-sigma loss from there is an L1 (Huber) or a flat (Cauchy) cost
    #    whose basin is the wrong one for whole captures (measured: 7 of 100 clean seeds from 0.5 deg / 2 cm, 35 of
    #    50 from the pipeline's start). Graduated non-convexity: a wide loss to the right basin, then narrower ones.
    #    In the graduated stages each mount (fixed camera, pan-tilt) is fitted alone on its own detections (with the
    #    targets held and no epipolar term the problem separates by mount: smaller dense fits, and one mount's
    #    steps cannot move another), and the epipolar pairs wait for the last fit of stage 1: a pair ties two
    #    mounts' relative pose, so it would drag a well-started mount towards one that is still pixels off.
    #    While the targets are held at the scan, each detection is whitened by its covariance plus its target's
    #    prior projected into the image (:func:`_with_target_prior_covs`).
    state = start
    held = _with_target_prior_covs(problem, state)
    model = _Model(held, state, active)
    scale_px = None
    robust = opt.loss != "linear" and opt.loss_scale_px is None
    held_start = replace(held, epipolar=()) if held.epipolar and robust else held
    mounts = [c for c, m in problem.mounts.items() if m == "body"] + problem.pan_tilts
    for _ in range(opt.max_graduated_stages if robust else 0):
        # each capture's angles first (2 parameters, robust): they absorb most of a pan-tilt start's error at that
        # capture, so the chain's stage starts from pixels closer and at a narrower scale (measured: with 30%
        # outliers, a chain fitted first at a 30 px scale walked a metre away)
        state = _refit_capture_angles(held, state, active, scale_px, opt)
        scale_px, at_floor = _graduated_scales_px(held, model, state, active, scale_px, opt)
        if at_floor:
            break
        for mount in (mounts if opt.jacobian == "analytic" else [None]):
            model, x, r = _fit(held_start, state, active, robust=True, options=opt, fix_targets=True,
                               scale_px=scale_px, max_nfev=opt.stage_max_nfev, mount=mount)
            n_iter += int(r.njev or 0)
            state = model.state(x)
    held = _with_target_prior_covs(problem, state)
    model, x, r = _fit(held, state, active, robust=True, options=opt, fix_targets=True)
    n_iter += int(r.njev or 0)
    state = model.state(x)

    def classify(model, state):
        _, norm = model.observation_residuals(state)
        return usable & ~excluded & (norm <= opt.outlier_threshold)

    # 2. outlier rejection: re-classify every detection against the current robust fit until the set is stable.
    #    The targets are still held, so the test whitens as above (else good detections would be rejected). Each
    #    pan-tilt capture is first given its own best angles by a consensus over its detections (the chain held,
    #    with the angle prior; :mod:`lasercal.solve.consensus`): its angles are free parameters, so a capture that the
    #    joint fit left in a wrong basin is re-estimated rather than rejected whole, and one that two poses explain
    #    (or none) is left out and flagged.
    cam_of = np.array([o.camera for o in obs])
    cap_of = np.array([o.capture for o in obs])
    flags: dict = {}                      # (capture, camera) -> CaptureFlag: left out of the solve
    left_out = np.zeros(n_obs, bool)      # their detections
    if opt.reject_outliers:
        for _ in range(opt.max_outlier_rounds):
            if opt.consensus:
                state, flags = _consensus_angles(held, state, usable & ~excluded, opt)
                left_out = _detections_of(flags, cam_of, cap_of)
            else:
                state = _refit_capture_angles(held, state, usable & ~excluded, None, opt)
            new = classify(model, state) & ~left_out
            if np.array_equal(new, active):
                break
            active = new
            model, x, r = _fit(held, state, active, robust=True, options=opt, fix_targets=True)
            n_iter += int(r.njev or 0)
            state = model.state(x)
    # 3. ordinary least squares over everything on the inliers, whose (J^T J)^-1 is the covariance; one more
    #    classification against it (targets now free), re-solved if that changes the inlier set
    #    (rejected detections that fit the final solution are re-admitted; the last fit is always on ``active``);
    # 4. relinearised at the solution (local coordinates, so the covariance blocks are per-axis deviations), each
    #    capture tested against the calibration of the others (:mod:`lasercal.solve.integrity`): the worst failing
    #    one is left out and flagged, and 3-4 run again.
    checks: dict = {}
    for integrity_round in range(opt.max_integrity_rounds + 1):
        for round_ in range(opt.max_final_rounds):
            model, x, r = _fit(problem, state, active, robust=False, options=opt)
            n_iter += int(r.njev or 0)
            state = model.state(x)
            if not opt.reject_outliers or round_ == opt.max_final_rounds - 1:
                break
            new = classify(model, state) & ~left_out
            if np.array_equal(new, active):
                break
            active = new
        model = _Model(problem, state, active)
        res, J = model._evaluate(model.x0())
        cov, info, rank, _ = covariance_from_jacobian(J)
        if not opt.integrity:
            break
        checks = _capture_checks(model, res, J, cov, cam_of, cap_of, opt)
        failed = [ch for cams in checks.values() for ch in cams.values() if not ch.passed]
        if not failed or integrity_round == opt.max_integrity_rounds:
            break
        worst = min(failed, key=lambda ch: (ch.p_value, -ch.chi2))
        mount = problem.mounts[worst.camera]
        flags[(worst.capture, worst.camera)] = integrity_flag(
            worst, opt.integrity_false_alarm, None if mount == "body" else float(problem.angle_sigma_rad[mount]))
        left_out = _detections_of(flags, cam_of, cap_of)
        active = active & ~left_out
    dof = max(model.n_res - model.n_params, 1)
    chi2 = float(res @ res)
    scale = chi2 / dof if opt.scale_covariance_by_chi2 else 1.0
    pcov = ParameterCovariance(cov * scale, info, dict(model.blocks), dict(problem.mounts), dict(state.poses),
                               dict(state.chains), {k: dict(v) for k, v in state.angles.items()}, rank, scale,
                               dict(problem.angle_sigma_rad))
    res_px, norm = model.observation_residuals(state)
    inliers = active.copy()
    _, epi_px = model.epipolar_residuals(state, model.all_pairs) if model.all_pairs else (None, np.zeros(0))

    per_camera = {c: _stats(res_px, inliers, cam_of == c) for c in problem.mounts}
    per_capture = {k: {c: _stats(res_px, inliers, (cam_of == c) & (cap_of == k)) for c in problem.mounts
                       if np.any((cam_of == c) & (cap_of == k))} for k in problem.captures}
    poses = {}
    for c in model.fixed:
        T, C = pcov.pose_cov(c)
        poses[c] = PoseEstimate(T, C, sigma6(C))
    targets_cov = pcov.target_cov()
    captures = {}
    for k in problem.captures:
        captures[k] = {}
        for c, mount in problem.mounts.items():
            sel = (cam_of == c) & (cap_of == k)
            if not sel.any():
                continue
            T, C = pcov.capture_pose_cov(c, k)
            own = own_cov_px = own_rms = None
            idx = np.flatnonzero(sel & inliers)
            if opt.own_estimates and len(idx) >= 4:
                own, own_cov_px, own_rms = _own_pose(problem, model, state, pcov, c, T, idx)
            st = per_capture[k][c]
            captures[k][c] = CapturePose(PoseEstimate(T, C, sigma6(C)), own, own_cov_px, own_rms,
                                         None if mount == "body" else state.angles[k][mount],
                                         st.rms_px, st.worst_px, st.n_points, st.n_outliers, flags.get((k, c)),
                                         checks.get(k, {}).get(c))
    return JointResult(state=state, poses=poses, chains=dict(state.chains), captures=captures,
                       targets_body=state.targets_body, targets_cov=targets_cov, covariance=pcov,
                       residuals_px=res_px, normalised=norm, inliers=inliers,
                       outliers=tuple(int(i) for i in np.flatnonzero(usable & ~inliers)), epipolar_px=epi_px,
                       per_camera=per_camera, per_capture=per_capture, cost=0.5 * chi2, chi2_reduced=chi2 / dof,
                       n_iterations=n_iter, n_residuals=model.n_res, n_params=model.n_params,
                       success=bool(r.success), message=str(r.message), time_s=time.perf_counter() - t_start,
                       options=opt, flags=tuple(flags.values()), capture_checks=checks)


def _detections_of(flags, cam_of: np.ndarray, cap_of: np.ndarray) -> np.ndarray:
    """(n_obs,) bool: the detections of the flagged (capture, camera) pairs."""
    out = np.zeros(len(cam_of), bool)
    for k, c in flags:
        out |= (cap_of == k) & (cam_of == c)
    return out


def _consensus_angles(problem: JointProblem, state: JointState, usable: np.ndarray, opt: JointOptions):
    """Each pan-tilt capture's angles from the consensus of its ``usable`` detections (the chain and targets held at
    ``state``, whitening of ``problem``: the held one), :func:`lasercal.solve.consensus.capture_consensus`.

    Returns (the state with those angles, {(capture, camera): CaptureFlag} of the captures that are ambiguous or
    that no detection supports)."""
    obs = problem.observations
    angles = {k: dict(v) for k, v in state.angles.items()}
    flags = {}
    for ptu in problem.pan_tilts:
        cam_name = problem.camera_on(ptu)
        cam = problem.cameras[cam_name]
        sigma_a = float(problem.angle_sigma_rad[ptu])
        area = float(cam.width * cam.height)
        for k in problem.captures:
            if ptu not in angles.get(k, {}):
                continue
            idx = [i for i, o in enumerate(obs) if o.capture == k and o.camera == cam_name and usable[i]]
            if not idx:
                continue
            covs = np.array([obs[i].cov for i in idx])
            result = capture_consensus(cam, state.chains[ptu], state.targets_body[[obs[i].target for i in idx]],
                                       np.array([obs[i].uv for i in idx]), whitener(covs),
                                       outlier_cost(covs, area, opt.outlier_threshold ** 2),
                                       problem.angles[k][ptu], sigma_a, angles[k][ptu], gate=opt.outlier_threshold,
                                       ambiguity_chi2=opt.ambiguity_chi2)
            angles[k][ptu] = tuple(float(a) for a in result.best.angles_rad)
            flag = consensus_flag(k, cam_name, result, len(idx), sigma_a, opt.ambiguity_chi2)
            if flag is not None:
                flags[(k, cam_name)] = flag
    return JointState(state.poses, state.chains, angles, state.targets_body), flags


def _capture_checks(model: "_Model", res: np.ndarray, J, cov: np.ndarray, cam_of: np.ndarray, cap_of: np.ndarray,
                    opt: JointOptions) -> dict:
    """capture -> camera -> CaptureCheck of every capture with active detections in the final model: its
    reprojection rows and, on a pan-tilt, its angle-prior rows (:func:`lasercal.solve.integrity.check_captures`)."""
    groups = {}
    for k in model.pb.captures:
        for c, mount in model.pb.mounts.items():
            idx = np.flatnonzero(model.active & (cap_of == k) & (cam_of == c))
            if idx.size == 0:
                continue
            rows = np.concatenate([model.rep_row[idx], model.rep_row[idx] + 1])
            prior_at, offset = np.zeros(0, int), None
            if mount != "body":
                prior_rows = model.aprior_start + 2 * model.angle_index[(k, mount)] + np.arange(2)
                prior_at = len(rows) + np.arange(2)
                rows = np.concatenate([rows, prior_rows])
                offset = float(np.linalg.norm(res[prior_rows]))
            groups[(k, c)] = (res[rows], rows, prior_at, idx.size, offset)
    return check_captures(groups, J.tocsr(), cov, opt.integrity_false_alarm)


def _covs_with_target_prior(problem: JointProblem, state: JointState) -> np.ndarray:
    """(n_obs, 2, 2) each detection's covariance plus its target's prior covariance projected into the image at
    ``state`` (``J C_t J^T``, J = d(uv)/d(target in body)), px^2: the spread of a detection around the projection
    of the target's PRIOR position (target -1: the detection's own covariance)."""
    out = np.array([o.cov for o in problem.observations]).reshape(-1, 2, 2)
    for i, o in enumerate(problem.observations):
        if o.target < 0:
            continue
        T_cam_body = invert(state.T_body_cam(o.camera, o.capture, problem.mounts))
        p_cam = T_cam_body[:3, :3] @ state.targets_body[o.target] + T_cam_body[:3, 3]
        _, J = problem.cameras[o.camera].project_with_jacobian(p_cam[None])
        Jb = J[0] @ T_cam_body[:3, :3]
        out[i] = o.cov + Jb @ problem.targets_cov[o.target] @ Jb.T
    return out


def _with_target_prior_covs(problem: JointProblem, state: JointState) -> JointProblem:
    """``problem`` with each detection's covariance replaced by :func:`_covs_with_target_prior`: the whitening of the
    stages that hold the targets at the scan. There a detection's residual also carries its target's position error
    (0.2 mm at 8 m is 0.03 px on the visible camera, against detection sigmas down to 0.004 px): whitened by the
    detection alone, the few detections of the worst-surveyed targets are tens to hundreds of sigma off at the truth
    and pull the pose millimetres away (measured: the visible camera 0.5 mm off at the pipeline's start walked to
    9 mm)."""
    covs = _covs_with_target_prior(problem, state)
    obs = [o if o.target < 0 else Observation(o.capture, o.camera, o.target, o.uv, C)
           for o, C in zip(problem.observations, covs)]
    return replace(problem, observations=obs)


def _own_pose(problem, model, state, pcov, camera, T_start, idx):
    """One capture's own pose of one camera: its detections ``idx`` alone, targets fixed at the refined values.

    Returns (PoseEstimate with the covariance including the refined targets' uncertainty, covariance from the
    detections alone, RMS px).
    """
    cam = problem.cameras[camera]
    tgt = model.target[idx]
    p_body = state.targets_body[tgt]
    W, uv_obs = model.W[idx], model.uv[idx]

    def evaluate(d, T0):
        e, J_dev, J_point, uv = fixed_camera_terms(cam, T0, d, p_body, W, uv_obs)
        return e.ravel(), J_dev.reshape(-1, 6), J_point, uv

    r = least_squares(lambda d: evaluate(d, T_start)[0], np.zeros(6), jac=lambda d: evaluate(d, T_start)[1],
                      method="trf", x_scale="jac", ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=50)
    T = perturb_rodrigues(T_start, r.x)
    res, J, WJR, uv = evaluate(np.zeros(6), T)
    A = J.T @ J
    cov_px = np.linalg.pinv(A)
    # targets: d(pose)/d(targets) = -A^-1 J^T J_t; their covariance from the joint solve (joint over the targets)
    uniq, inv = np.unique(tgt, return_inverse=True)
    Jt = np.zeros((2 * len(idx), 3 * len(uniq)))
    for n, u in enumerate(inv):
        Jt[2 * n:2 * n + 2, 3 * u:3 * u + 3] = WJR[n]
    tcols = np.concatenate([np.arange(3 * u, 3 * u + 3) for u in uniq])
    s = pcov.blocks["targets"]
    Ct = pcov.matrix[s, s][np.ix_(tcols, tcols)]
    K = cov_px @ J.T @ Jt
    cov = cov_px + K @ Ct @ K.T
    cov = 0.5 * (cov + cov.T)
    rms = float(np.sqrt(np.mean(np.sum((uv - uv_obs) ** 2, axis=1))))
    return PoseEstimate(T, cov, sigma6(cov)), cov_px, rms


# ----------------------------------------------------------------------------------------------------------------
# Cramer-Rao bound
# ----------------------------------------------------------------------------------------------------------------

def crb(problem: JointProblem, true_params: JointState, inliers: np.ndarray | None = None) -> ParameterCovariance:
    """The Cramer-Rao bound of the joint problem: ``(J^T J)^-1`` of the whitened problem at ``true_params``.

    ``true_params`` is a JointState, e.g. a simulator's truth: fixed cameras' T_body_cam, chains in the
    reported-angle scale (``true = reported + offset`` folded into the chain), the angles actually reached (reported
    scale) and the true targets. ``inliers`` (n_obs,) bool restricts the detections (default: all of scan targets).
    The bound is gauge-invariant for derived poses: use ``.pose_cov`` / ``.capture_pose_cov`` to compare it with a
    result's sigmas.
    """
    active = np.ones(len(problem.observations), bool) if inliers is None else np.asarray(inliers, bool)
    model = _Model(problem, true_params, active)
    _, J = model._evaluate(model.x0())
    with _single_thread_blas():
        cov, info, rank, _ = covariance_from_jacobian(J)
    return ParameterCovariance(cov, info, dict(model.blocks), dict(problem.mounts), dict(true_params.poses),
                               dict(true_params.chains), {k: dict(v) for k, v in true_params.angles.items()}, rank,
                               1.0, dict(problem.angle_sigma_rad))


def jacobian_at(problem: JointProblem, state: JointState, inliers: np.ndarray | None = None):
    """(residuals (m,), whitened Jacobian (m, n) csr, blocks) at ``state`` in local coordinates (tests, rank)."""
    active = np.ones(len(problem.observations), bool) if inliers is None else np.asarray(inliers, bool)
    model = _Model(problem, state, active)
    res, J = model._evaluate(model.x0())
    return res, J, dict(model.blocks)
