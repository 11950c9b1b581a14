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

Residuals (in this order in the residual vector)
------------------------------------------------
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
   each camera's residuals) and narrows 4x or more per stage down to 3 sigma, each mount (fixed camera, pan-tilt) fitted on its
   own detections, then each pan-tilt capture's angles alone; then one robust fit of everything;
2. outlier rejection (whitened residual norm of a detection > 4, repeated until the set is stable), each pan-tilt
   capture classified against its own best angles (re-estimated from all its detections before each round, so a
   capture left in a wrong basin is re-fitted rather than rejected whole);
3. an ordinary least-squares fit on the inliers with the targets free, whose ``(J^T J)^-1`` is the covariance;
   detections re-classified against it (good ones re-admitted) and re-solved until the set is stable.

The robust loss is a redescending Cauchy by default: a wrong match is thousands of thermal sigmas off, and a Huber
loss (linear tails) still lets 30% of them pull the chain by tens of millimetres. Per-capture poses are given twice:
the JOINT estimate (chain at that capture's estimated angles) and each capture's OWN estimate (that capture's
detections alone, targets fixed at their refined positions), which is what a repeatability test compares.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field, replace
from typing import Mapping, Sequence

import cv2
import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from ..errors import DegenerateError
from ..geometry.camera import CameraModel
from ..geometry.pose import T_from_R_t, invert
from .covariance import (CHAIN_FREE, E_Y, E_Z, ParameterCovariance, chain_components, chain_from_params,
                         chain_prefixes, covariance_from_jacobian, exp_so3, sigma6, skew, so3_left_jacobian)

try:  # optional: without it the solve is correct, but multi-threaded BLAS on a busy machine can be 10-50x slower
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover
    threadpool_limits = None

LOSSES = ("linear", "huber", "soft_l1", "cauchy")
OUTLIER_THRESHOLD = 4.0
"""Default: a detection is an outlier when its whitened residual norm exceeds this (p ~ 3e-4 for chi2 with 2 dof)."""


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
    loss : robust loss of the reprojection and epipolar terms in the robust stages, one of :data:`LOSSES`
        (default "cauchy", redescending: gross outliers stop pulling; "linear": no robust stage)
    loss_scale_px : where the loss leaves the quadratic, in pixels (None: 3 sigma of each detection, after a
        graduated start from pixels; a fixed value also switches the graduated start off)
    epipolar_weight : weight of an epipolar pair whose two detections are both of parameterised targets.
        Such a pair is already implied by the two reprojection terms (both rays must pass through the same estimated
        target), so counting it again would use the same pixel noise twice and make the covariance optimistic:
        the default 0.0 keeps it as a diagnostic residual only. A pair with a detection of target -1 (a feature
        seen by both cameras but not in the scan) has weight 1: there the epipolar term is the only link, and it
        constrains the relative pose of the two cameras directly, free of any scan or registration error.
    epipolar_sigma_px : sigma of the epipolar residual, pixels (None: from the two detections' covariances)
    outlier_threshold : whitened residual norm beyond which a detection is rejected
    scale_covariance_by_chi2 : multiply ``(J^T J)^-1`` by the reduced chi2. Off by default: the inputs' sigmas are
        the model, and a chi2 that is far from 1 is a finding to report, not to hide.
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
    loss: str = "cauchy"
    loss_scale_px: float | None = None
    epipolar_weight: float = 0.0
    epipolar_sigma_px: float | None = None
    outlier_threshold: float = OUTLIER_THRESHOLD
    scale_covariance_by_chi2: bool = False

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
        if self.loss not in LOSSES:
            raise ValueError(f"loss={self.loss!r} but expected one of {LOSSES}")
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

    def pose_cov(self, camera: str, pan_rad: float | None = None, tilt_rad: float | None = None,
                 include_angle_noise: bool = False):
        """``(T_body_cam, cov6)`` of a camera; for a pan-tilt camera at any (pan, tilt), captured or not."""
        return self.covariance.pose_cov(camera, pan_rad, tilt_rad, include_angle_noise)

    def T_body_cam(self, camera: str, pan_rad: float | None = None, tilt_rad: float | None = None) -> np.ndarray:
        return self.pose_cov(camera, pan_rad, tilt_rad)[0]


# ----------------------------------------------------------------------------------------------------------------
# Projection with the Jacobian of many points in one OpenCV call
# ----------------------------------------------------------------------------------------------------------------

def project_batch(camera: CameraModel, points_in_cam: np.ndarray):
    """(n, 3) -> uv (n, 2), d(uv)/d(point) (n, 2, 3).

    Same model and derivatives as ``CameraModel.project_with_jacobian`` but one ``cv2.projectPoints`` call for all
    points (its Jacobian with respect to the translation at a zero pose is d(uv)/d(point)); that method loops in
    Python, ~40x slower for the few hundred points a Jacobian evaluation needs. Points at or behind the camera are
    projected by the same formula (finite values) so that the optimiser can walk back; they are not NaN.
    """
    p = np.array(points_in_cam, dtype=np.float64).reshape(-1, 3)
    z = p[:, 2]
    tiny = np.abs(z) < 1e-6
    p[tiny, 2] = np.where(z[tiny] < 0, -1e-6, 1e-6)
    if len(p) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2, 3))
    zero = np.zeros(3)
    if camera.distortion_model == "equidistant":
        uv, jac = cv2.fisheye.projectPoints(p.reshape(-1, 1, 3), zero, zero, camera.K, camera.dist)
        cols = slice(11, 14)
    else:
        uv, jac = cv2.projectPoints(p.reshape(-1, 1, 3), zero, zero, camera.K, camera.dist)
        cols = slice(3, 6)
    return uv.reshape(-1, 2), jac[:, cols].reshape(-1, 2, 3)


def _whitener(cov) -> np.ndarray:
    """(..., k, k) covariance -> W with W^T W = cov^-1 (W = L^-1, L the lower Cholesky factor)."""
    L = np.linalg.cholesky(cov)
    return np.linalg.inv(L)


# ----------------------------------------------------------------------------------------------------------------
# The model: parameter layout, residuals, analytic sparse Jacobian
# ----------------------------------------------------------------------------------------------------------------

class _Model:
    """Residuals and Jacobian of a JointProblem around a centre state; ``x = 0`` is the centre (angles: absolute)."""

    def __init__(self, problem: JointProblem, centre: JointState, active: np.ndarray):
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
        # --- observation arrays
        self.uv = np.array([o.uv for o in obs]).reshape(-1, 2)
        covs = np.array([o.cov for o in obs]).reshape(-1, 2, 2)
        self.W = _whitener(covs) if len(obs) else np.zeros((0, 2, 2))
        self.sigma_px = np.sqrt(np.trace(covs, axis1=1, axis2=2) / 2) if len(obs) else np.zeros(0)
        self.target = np.array([o.target for o in obs], int)
        self.per_camera = {}
        for c in problem.mounts:
            idx = np.array([i for i, o in enumerate(obs) if o.camera == c and self.active[i]], int)
            self.per_camera[c] = idx
        self.obs_angle = np.array([self.angle_index.get((o.capture, problem.mounts[o.camera]), -1) for o in obs],
                                  int)
        # residual rows: reprojection of active obs, epipolar pairs, target priors, angle priors
        self.rep_obs = np.concatenate([self.per_camera[c] for c in problem.mounts]) if obs else np.zeros(0, int)
        self.rep_obs = np.sort(self.rep_obs)
        self.rep_row = np.full(self.n_obs, -1)
        self.rep_row[self.rep_obs] = 2 * np.arange(len(self.rep_obs))
        n_rep = 2 * len(self.rep_obs)
        self._setup_epipolar()
        self.epi_start = n_rep
        self.tprior_start = n_rep + len(self.epi_pairs)
        self.aprior_start = self.tprior_start + 3 * self.n_targets
        self.n_res = self.aprior_start + 2 * len(self.angle_keys)
        self.Wt = _whitener(problem.targets_cov) if self.n_targets else np.zeros((0, 3, 3))
        self.angle_prior = np.array([problem.angles[k][p] for k, p in self.angle_keys], float).reshape(-1, 2)
        self.angle_sigma = np.array([float(problem.angle_sigma_rad[p]) for _, p in self.angle_keys]).reshape(-1)
        # robust loss scale per residual (whitened units); inf: linear (priors)
        scale = np.full(self.n_res, np.inf)
        if problem.loss_scale_px is None:
            scale[:n_rep] = 3.0
        else:
            scale[:n_rep] = np.repeat(problem.loss_scale_px / self.sigma_px[self.rep_obs], 2)
        scale[self.epi_start:self.tprior_start] = 3.0 if problem.loss_scale_px is None else \
            problem.loss_scale_px / self.epi_sigma_px
        self.loss_scale = scale
        self._cache_x = None

    # --- epipolar ------------------------------------------------------------------------------------------------
    def _setup_epipolar(self):
        pb, obs = self.pb, self.pb.observations
        pairs, weights = [], []
        for a, b in pb.epipolar:
            surveyed = obs[a].target >= 0 and obs[b].target >= 0
            w = pb.epipolar_weight if surveyed else 1.0
            if not surveyed or (self.active[a] and self.active[b]):
                pairs.append((a, b))
                weights.append(w)
        self.all_pairs = list(pb.epipolar)
        self.epi_pairs = [p for p, w in zip(pairs, weights) if w > 0]
        self.epi_weight = np.array([w for w in weights if w > 0])
        self.epi_sigma_px = 1.0
        if pb.epipolar_sigma_px is not None:
            self.epi_sigma_px = float(pb.epipolar_sigma_px)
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
                    C = self.epi_sigma_px ** 2 * np.eye(2)
                Di = np.linalg.inv(D)
                self.ray[i] = (xn, Di @ C @ Di.T, np.array([cam.fx, cam.fy]))

    def epipolar_residuals(self, state: JointState, pairs) -> tuple[np.ndarray, np.ndarray]:
        """Whitened generalised Sampson residual and the Sampson distance in undistorted pixels of each pair.

        For rays ``x_a``, ``x_b`` (normalised, z = 1) and ``E = [t_a_b]x R_a_b``: ``e = x_a^T E x_b`` divided by
        its first-order sigma ``sqrt(g_a^T C_a g_a + g_b^T C_b g_b)``, ``g_a = (E x_b)[:2]``, ``g_b = (E^T x_a)[:2]``
        and ``C`` the detections' covariances carried into normalised coordinates.
        """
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

    def _epipolar_columns(self):
        """Parameter columns the active epipolar residuals depend on."""
        cols = set()
        obs, mounts = self.pb.observations, self.pb.mounts
        for a, b in self.epi_pairs:
            for i in (a, b):
                m = mounts[obs[i].camera]
                s = self.blocks[f"camera/{obs[i].camera}"] if m == "body" else self.blocks[f"chain/{m}"]
                cols.update(range(s.start, s.stop))
                if m != "body":
                    s = self.blocks[f"angles/{obs[i].capture}/{m}"]
                    cols.update(range(s.start, s.stop))
        return sorted(cols)

    # --- parameters ------------------------------------------------------------------------------------------------
    def x0(self) -> np.ndarray:
        x = np.zeros(self.n_params)
        x[self.angle_start:self.angle_start + 2 * len(self.angle_keys)] = np.array(
            [self.centre.angles[k][p] for k, p in self.angle_keys], float).reshape(-1)
        return x

    def x_from_state(self, state: JointState) -> np.ndarray:
        """Parameter vector of a state whose chains lie in this model's gauge slice (true for solve outputs)."""
        x = self.x0()
        for c in self.fixed:
            T, T0 = state.poses[c], self.centre.poses[c]
            x[self.blocks[f"camera/{c}"]] = np.concatenate(
                [T[:3, 3] - T0[:3, 3], Rotation.from_matrix(T[:3, :3] @ T0[:3, :3].T).as_rotvec()])
        for p in self.ptus:
            c0, c1 = self.centre.chains[p], state.chains[p]
            full = []
            for a, b in ((c0.T_body_pan, c1.T_body_pan), (c0.T_pan_tilt, c1.T_pan_tilt),
                         (c0.T_tilt_cam, c1.T_tilt_cam)):
                D = invert(a) @ b
                full += [Rotation.from_matrix(D[:3, :3]).as_rotvec(), D[:3, 3]]
            x[self.blocks[f"chain/{p}"]] = np.concatenate(full)[CHAIN_FREE]
        for k, p in self.angle_keys:
            x[self.blocks[f"angles/{k}/{p}"]] = state.angles[k][p]
        x[self.blocks["targets"]] = (state.targets_body - self.centre.targets_body).reshape(-1)
        return x

    def state(self, x: np.ndarray) -> JointState:
        poses = {}
        for c in self.fixed:
            d = x[self.blocks[f"camera/{c}"]]
            T0 = self.centre.poses[c]
            poses[c] = T_from_R_t(exp_so3(d[3:]) @ T0[:3, :3], T0[:3, 3] + d[:3])
        chains = {p: chain_from_params(self.centre.chains[p], x[self.blocks[f"chain/{p}"]]) for p in self.ptus}
        angles = {k: dict(v) for k, v in self.centre.angles.items()}
        for k, p in self.angle_keys:
            angles[k][p] = tuple(float(a) for a in x[self.blocks[f"angles/{k}/{p}"]])
        targets = self.centre.targets_body + x[self.blocks["targets"]].reshape(-1, 3)
        return JointState(poses, chains, angles, targets)

    # --- evaluation -----------------------------------------------------------------------------------------------
    def _evaluate(self, x: np.ndarray, want_jac: bool = True):
        """(residuals (n_res,), Jacobian csr (n_res, n_params) or None)."""
        if self._cache_x is not None and np.array_equal(x, self._cache_x) and (self._cache[1] is not None
                                                                              or not want_jac):
            return self._cache
        pb = self.pb
        targets = self.centre.targets_body + x[self.blocks["targets"]].reshape(-1, 3)
        res = np.zeros(self.n_res)
        rows, cols, vals = [], [], []

        def put(r0, c0, block):
            """Scatter (n, 2, k) blocks at residual rows r0 (n,) and parameter columns c0 (n, k) or (k,)."""
            if not want_jac:
                return
            n_, nr, k = block.shape
            rr = (r0[:, None] + np.arange(nr)[None, :])[:, :, None]
            cc = np.broadcast_to(c0, (n_, k)) if np.ndim(c0) == 1 else c0
            rows.append(np.broadcast_to(rr, (n_, nr, k)).ravel())
            cols.append(np.broadcast_to(cc[:, None, :], (n_, nr, k)).ravel())
            vals.append(block.ravel())

        for c, mount in pb.mounts.items():
            idx = self.per_camera[c]
            if len(idx) == 0:
                continue
            cam = pb.cameras[c]
            p_body = targets[self.target[idx]]
            W = self.W[idx]
            r0 = self.rep_row[idx]
            tcols = self.target_start + 3 * self.target[idx][:, None] + np.arange(3)[None, :]
            if mount == "body":
                s = self.blocks[f"camera/{c}"]
                d = x[s]
                T0 = self.centre.poses[c]
                R = exp_so3(d[3:]) @ T0[:3, :3]
                t = T0[:3, 3] + d[:3]
                q = p_body - t
                p_cam = q @ R
                uv, Juv = project_batch(cam, p_cam)
                WJ = W @ Juv                                  # (n, 2, 3) d r / d p_cam
                WJR = WJ @ R.T                                # d r / d p_body (p_cam = R^T (p - t))
                d_dt = -WJR
                d_dw = WJR @ skew(q) @ so3_left_jacobian(d[3:])
                put(r0, np.arange(s.start, s.stop), np.concatenate([d_dt, d_dw], axis=2))
                put(r0, tcols, WJR)
            else:
                s = self.blocks[f"chain/{mount}"]
                comps = chain_components(x[s])               # (6, 3) w/v of the three factors
                chain = chain_from_params(self.centre.chains[mount], x[s])
                ka = self.obs_angle[idx]
                uniq, inv = np.unique(ka, return_inverse=True)
                pre = np.array([chain_prefixes(chain, *x[self.angle_start + 2 * u:self.angle_start + 2 * u + 2])
                                for u in uniq])              # (K, 5, 4, 4)
                P = pre[inv]                                  # (n, 5, 4, 4)
                Rj, tj = P[:, :, :3, :3], P[:, :, :3, 3]
                Rc = Rj[:, 4]
                q = np.einsum("nkji,nkj->nki", Rj, p_body[:, None, :] - tj)   # (n, 5, 3) point in each prefix frame
                p_cam = q[:, 4]
                uv, Juv = project_batch(cam, p_cam)
                WJ = W @ Juv
                WJRc = WJ @ np.transpose(Rc, (0, 2, 1))      # d r / d p_body
                full = np.zeros((len(idx), 2, 18))
                for f, j in enumerate((0, 2, 4)):
                    w = comps[2 * f]
                    A = WJRc @ Rj[:, j]                       # d r / d(point in body) rotated into frame j
                    Jr = so3_left_jacobian(w).T
                    Rw = exp_so3(w)
                    full[:, :, 6 * f:6 * f + 3] = A @ skew(q[:, j]) @ Jr
                    full[:, :, 6 * f + 3:6 * f + 6] = -A @ Rw.T
                put(r0, np.arange(s.start, s.stop), full[:, :, CHAIN_FREE])
                d_pan = (WJRc @ Rj[:, 1]) @ skew(q[:, 1]) @ E_Z
                d_tilt = (WJRc @ Rj[:, 3]) @ skew(q[:, 3]) @ E_Y
                acols = self.angle_start + 2 * ka[:, None] + np.arange(2)[None, :]
                put(r0, acols, np.stack([d_pan, d_tilt], axis=2))
                put(r0, tcols, WJRc)
            e = np.einsum("nij,nj->ni", W, uv - self.uv[idx])
            res[r0] = e[:, 0]
            res[r0 + 1] = e[:, 1]

        # epipolar (finite differences over the few columns it depends on)
        if self.epi_pairs:
            sw = np.sqrt(self.epi_weight)
            e0, _ = self.epipolar_residuals(self.state(x), self.epi_pairs)
            res[self.epi_start:self.tprior_start] = sw * e0
            er = np.arange(self.epi_start, self.tprior_start)
            # central differences; the angles of all captures are perturbed together (pan, then tilt): a pair
            # depends on the angles of its own capture only, so each pair's column is recovered from one pair of
            # evaluations instead of two per capture
            cols_all = self._epipolar_columns() if want_jac else []
            angle_cols = [c for c in cols_all if self.angle_start <= c < self.target_start]
            groups = [[c] for c in cols_all if c not in angle_cols]
            groups += [[c for c in angle_cols if (c - self.angle_start) % 2 == j] for j in (0, 1)]
            pair_angle = np.array([self.obs_angle[a] if self.obs_angle[a] >= 0 else self.obs_angle[b]
                                   for a, b in self.epi_pairs])
            for group in groups:
                if not group:
                    continue
                h = 1e-6
                xp, xm = x.copy(), x.copy()
                xp[group] += h
                xm[group] -= h
                d = (self.epipolar_residuals(self.state(xp), self.epi_pairs)[0]
                     - self.epipolar_residuals(self.state(xm), self.epi_pairs)[0]) / (2 * h) * sw
                if len(group) == 1 and group[0] not in angle_cols:
                    col = np.full(len(d), group[0])
                else:
                    col = self.angle_start + 2 * pair_angle + (group[0] - self.angle_start) % 2
                nz = (d != 0) & (pair_angle >= 0 if len(group) > 1 or group[0] in angle_cols else True)
                rows.append(er[nz]), cols.append(col[nz]), vals.append(d[nz])

        # target priors
        if self.n_targets:
            dt = targets - self.pb.targets_body
            res[self.tprior_start:self.aprior_start] = np.einsum("nij,nj->ni", self.Wt, dt).ravel()
            r0 = self.tprior_start + 3 * np.arange(self.n_targets)
            c0 = self.target_start + 3 * np.arange(self.n_targets)[:, None] + np.arange(3)[None, :]
            put(r0, c0, self.Wt)
        # angle priors
        na = len(self.angle_keys)
        if na:
            a = x[self.angle_start:self.angle_start + 2 * na]
            sig = np.repeat(self.angle_sigma, 2)
            res[self.aprior_start:] = (a - self.angle_prior.ravel()) / sig
            if want_jac:
                rows.append(np.arange(self.aprior_start, self.n_res))
                cols.append(np.arange(self.angle_start, self.angle_start + 2 * na))
                vals.append(1.0 / sig)

        J = None
        if want_jac:
            J = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                              shape=(self.n_res, self.n_params))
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
                p_cam = (state.targets_body[self.target[sel]] - T[:3, 3]) @ T[:3, :3]
                uv, _ = project_batch(cam, p_cam)
                out[sel] = uv - self.uv[sel]
        norm = np.linalg.norm(np.einsum("nij,nj->ni", self.W, np.nan_to_num(out)), axis=1)
        norm[np.isnan(out[:, 0])] = np.nan
        return out, norm


# ----------------------------------------------------------------------------------------------------------------
# Solve
# ----------------------------------------------------------------------------------------------------------------

def _run(model: _Model, x0: np.ndarray, loss, jacobian: str = "analytic", fix_targets: bool = False,
         max_nfev: int = 200, free: np.ndarray | None = None):
    """least_squares on the model from x0. ``fix_targets``: hold the targets at x0 (a cheap first stage: the
    targets' 3 N columns are most of the problem but their priors keep them within millimetres of the scan).
    ``free`` : (n_params,) bool, the parameters that move (default: all; the targets' columns are removed from it
    with ``fix_targets``). Both only apply to the analytic Jacobian."""
    kw = dict(method="trf", loss=loss, x_scale="jac", ftol=1e-10, xtol=1e-10, gtol=1e-10, max_nfev=max_nfev)
    if jacobian == "2-point":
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


def _fit(problem: JointProblem, start: JointState, active: np.ndarray, robust: bool, jacobian: str,
         fix_targets: bool = False, scale_px: Mapping[str, float] | None = None, max_nfev: int = 200,
         mount: str | None = None):
    """One least-squares run from ``start`` on the active observations. Returns (model, x, scipy result).

    ``scale_px`` : camera -> where the robust loss of its reprojection rows leaves the quadratic, pixels (a stage of
    the graduated start; never below 3 sigma of a detection). None: the problem's own scale.
    ``mount`` : a fixed camera's name or a pan-tilt's: fit only its parameters on its detections (the rest held).
    """
    free = None
    if mount is not None:
        active = active & np.array([problem.mounts[o.camera] == mount or o.camera == mount
                                    for o in problem.observations])
    model = _Model(problem, start, active)
    if mount is not None:
        free = np.zeros(model.n_params, bool)
        for name, sl in model.blocks.items():
            if name in (f"camera/{mount}", f"chain/{mount}") or (name.startswith("angles/") and
                                                                 name.endswith(f"/{mount}")):
                free[sl] = True
    if scale_px is not None:
        cam = np.array([o.camera for o in problem.observations])[model.rep_obs]
        px = np.array([scale_px[c] for c in cam], float)
        model.loss_scale[:model.epi_start] = np.repeat(np.maximum(px / model.sigma_px[model.rep_obs], 3.0), 2)
    loss = model.loss(problem.loss) if robust and problem.loss != "linear" else "linear"
    r = _run(model, model.x0(), loss, jacobian, fix_targets, max_nfev, free)
    return model, r.x, r


def _graduated_scales_px(problem: JointProblem, model: _Model, state: JointState, active: np.ndarray,
                         previous: Mapping[str, float] | None):
    """camera -> loss scale of the next stage of the graduated start, pixels: 3x the 30th percentile of the
    residual norms of the camera's active detections at ``state`` (what the start is off by, read from the good
    detections even with 30-50% outliers: with the median, 30% outliers of a few hundred pixels made the first
    stage 30 px wide and the chain walked a metre away), at most a quarter of the previous stage's, never below 3x
    the camera's median detection sigma. Also returns whether every camera is at that floor."""
    res_px, _ = model.observation_residuals(state)
    norm = np.linalg.norm(res_px, axis=1)
    cam_of = np.array([o.camera for o in problem.observations])
    out, at_floor = {}, True
    for c in problem.mounts:
        sel = active & (cam_of == c) & np.isfinite(norm)
        if not sel.any():
            out[c] = np.inf
            continue
        floor = 3.0 * float(np.median(model.sigma_px[sel]))
        s = 3.0 * float(np.percentile(norm[sel], 30))
        if previous is not None and np.isfinite(previous.get(c, np.inf)):
            s = min(s, previous[c] / 4.0)
        out[c] = max(s, floor)
        at_floor &= out[c] <= floor
    return out, at_floor


_MAX_GRADUATED_STAGES = 8
"""At most this many stages of the graduated start (4x narrower each: 8 reach 3 sigma from 3 px / 0.008 px)."""


def _refit_capture_angles(problem: JointProblem, state: JointState, active: np.ndarray,
                          scale_px: Mapping[str, float] | None) -> JointState:
    """Each pan-tilt capture's own best (pan, tilt): its ``active`` detections of the pan-tilt's camera alone, the
    chain and the targets held, with the angle prior; a Cauchy loss graduated from pixels (``scale_px`` of the
    camera, or 3x the median residual) down to 3 sigma. Two parameters and a handful of points: cheap, and the
    cure for a capture that the joint fit left in a wrong basin (the joint fit moves every capture's angles
    together with the chain; one capture's 2 angles alone can walk out of it). A capture keeps its angles when the
    refit is not better on a robust (Cauchy, 3 sigma) cost of its detections."""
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
            W = _whitener(np.array([obs[i].cov for i in idx]))
            uv = np.array([obs[i].uv for i in idx])
            p_body = state.targets_body[[obs[i].target for i in idx]]
            prior = np.asarray(problem.angles[k][ptu], float)

            def whitened(a):
                T = chain.T_body_cam(a[0], a[1])
                uv_pred, _ = project_batch(cam, (p_body - T[:3, 3]) @ T[:3, :3])
                return np.einsum("nij,nj->ni", W, uv_pred - uv).ravel()

            def robust_cost(a):
                return float(np.sum(np.log1p((whitened(a) / 3.0) ** 2)) + np.sum(((a - prior) / sigma_a) ** 2))

            a0 = np.asarray(angles[k][ptu], float)
            a = a0.copy()
            r0 = np.linalg.norm(whitened(a).reshape(-1, 2), axis=1)
            sig = 1.0 / np.sqrt(np.abs(np.linalg.det(W)))  # per detection, px (geometric mean of the two axes)
            f = (scale_px or {}).get(cam_name, 3.0 * float(np.median(r0 * sig)))
            f = max(float(f) / float(np.median(sig)), 3.0) if np.isfinite(f) else 3.0
            while True:
                a = least_squares(lambda z: np.concatenate([whitened(z), (z - prior) / sigma_a]), a,
                                  method="trf", loss="cauchy", f_scale=f, x_scale=sigma_a, max_nfev=30).x
                if f <= 3.0:
                    break
                f = max(f / 4.0, 3.0)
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
                reject_outliers: bool = True, own_estimates: bool = True, max_outlier_rounds: int = 6,
                jacobian: str = "analytic") -> JointResult:
    """Solve the joint problem (see the module docstring for the model and the procedure).

    Parameters
    ----------
    problem : JointProblem
    start : start state (default ``problem.initial_state()``; e.g. a previous solution for a warm start)
    exclude : observation indices left out from the start (they are reported, as outliers)
    reject_outliers : reject detections whose whitened residual norm exceeds ``problem.outlier_threshold`` after
        the robust fit, and re-solve without them (repeated until the inlier set is stable)
    own_estimates : also estimate each capture's own pose per camera
    jacobian : "analytic" (default) or "2-point" (finite differences with ``jac_sparsity``; a check, slower)

    Raises
    ------
    DegenerateError : no observation of a parameterised target
    """
    with _single_thread_blas():
        return _solve_joint(problem, start, exclude, reject_outliers, own_estimates, max_outlier_rounds, jacobian)


def _solve_joint(problem, start, exclude, reject_outliers, own_estimates, max_outlier_rounds, jacobian):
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
    robust = problem.loss != "linear" and problem.loss_scale_px is None
    held_start = replace(held, epipolar=()) if held.epipolar and robust else held
    mounts = [c for c, m in problem.mounts.items() if m == "body"] + problem.pan_tilts
    for _ in range(_MAX_GRADUATED_STAGES if robust else 0):
        # each capture's angles first (2 parameters, robust): they absorb most of a pan-tilt start's error at that
        # capture, so the chain's stage starts from pixels closer and at a narrower scale (measured: with 30%
        # outliers, a chain fitted first at a 30 px scale walked a metre away)
        state = _refit_capture_angles(held, state, active, scale_px)
        scale_px, at_floor = _graduated_scales_px(held, model, state, active, scale_px)
        if at_floor:
            break
        for mount in (mounts if jacobian == "analytic" else [None]):
            model, x, r = _fit(held_start, state, active, robust=True, jacobian=jacobian, fix_targets=True,
                               scale_px=scale_px, max_nfev=50, mount=mount)
            n_iter += int(r.njev or 0)
            state = model.state(x)
    held = _with_target_prior_covs(problem, state)
    model, x, r = _fit(held, state, active, robust=True, jacobian=jacobian, fix_targets=True)
    n_iter += int(r.njev or 0)
    state = model.state(x)

    def classify(model, state):
        _, norm = model.observation_residuals(state)
        return usable & ~excluded & (norm <= problem.outlier_threshold)

    # 2. outlier rejection: re-classify every detection against the current robust fit until the set is stable.
    #    The targets are still held, so the test whitens as above (else good detections would be rejected). Each
    #    pan-tilt capture is first given its own best angles (the chain held, that capture's detections alone,
    #    robust): its angles are free parameters, so a capture that the joint fit left in a wrong basin is
    #    re-estimated rather than rejected whole.
    if reject_outliers:
        for _ in range(max_outlier_rounds):
            state = _refit_capture_angles(held, state, usable & ~excluded, None)
            new = classify(model, state)
            if np.array_equal(new, active):
                break
            active = new
            model, x, r = _fit(held, state, active, robust=True, jacobian=jacobian, fix_targets=True)
            n_iter += int(r.njev or 0)
            state = model.state(x)
    # 3. ordinary least squares over everything on the inliers, whose (J^T J)^-1 is the covariance; one more
    #    classification against it (targets now free), re-solved if that changes the inlier set
    #    (rejected detections that fit the final solution are re-admitted; the last fit is always on ``active``)
    for round_ in range(4):
        model, x, r = _fit(problem, state, active, robust=False, jacobian=jacobian)
        n_iter += int(r.njev or 0)
        state = model.state(x)
        if not reject_outliers or round_ == 3:
            break
        new = classify(model, state)
        if np.array_equal(new, active):
            break
        active = new
    # 4. relinearise at the solution: local coordinates, so the covariance blocks are per-axis deviations
    model = _Model(problem, state, active)
    res, J = model._evaluate(model.x0())
    cov, info, rank, _ = covariance_from_jacobian(J)
    dof = max(model.n_res - model.n_params, 1)
    chi2 = float(res @ res)
    scale = chi2 / dof if problem.scale_covariance_by_chi2 else 1.0
    pcov = ParameterCovariance(cov * scale, info, dict(model.blocks), dict(problem.mounts), dict(state.poses),
                               dict(state.chains), {k: dict(v) for k, v in state.angles.items()}, rank, scale,
                               dict(problem.angle_sigma_rad))
    res_px, norm = model.observation_residuals(state)
    inliers = active.copy()
    _, epi_px = model.epipolar_residuals(state, model.all_pairs) if model.all_pairs else (None, np.zeros(0))

    cam_of = np.array([o.camera for o in obs])
    cap_of = np.array([o.capture for o in obs])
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
            if own_estimates and len(idx) >= 4:
                own, own_cov_px, own_rms = _own_pose(problem, model, state, pcov, c, T, idx)
            st = per_capture[k][c]
            captures[k][c] = CapturePose(PoseEstimate(T, C, sigma6(C)), own, own_cov_px, own_rms,
                                         None if mount == "body" else state.angles[k][mount],
                                         st.rms_px, st.worst_px, st.n_points, st.n_outliers)
    return JointResult(state=state, poses=poses, chains=dict(state.chains), captures=captures,
                       targets_body=state.targets_body, targets_cov=targets_cov, covariance=pcov,
                       residuals_px=res_px, normalised=norm, inliers=inliers,
                       outliers=tuple(int(i) for i in np.flatnonzero(usable & ~inliers)), epipolar_px=epi_px,
                       per_camera=per_camera, per_capture=per_capture, cost=0.5 * chi2, chi2_reduced=chi2 / dof,
                       n_iterations=n_iter, n_residuals=model.n_res, n_params=model.n_params,
                       success=bool(r.success), message=str(r.message), time_s=time.perf_counter() - t_start)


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
        R = exp_so3(d[3:]) @ T0[:3, :3]
        t = T0[:3, 3] + d[:3]
        q = p_body - t
        uv, Juv = project_batch(cam, q @ R)
        WJR = (W @ Juv) @ R.T
        J = np.concatenate([-WJR, WJR @ skew(q) @ so3_left_jacobian(d[3:])], axis=2).reshape(-1, 6)
        r = np.einsum("nij,nj->ni", W, uv - uv_obs).ravel()
        return r, J, WJR, uv

    r = least_squares(lambda d: evaluate(d, T_start)[0], np.zeros(6), jac=lambda d: evaluate(d, T_start)[1],
                      method="trf", x_scale="jac", ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=50)
    d = r.x
    T = T_from_R_t(exp_so3(d[3:]) @ T_start[:3, :3], T_start[:3, 3] + d[:3])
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
