"""Plan a calibration before any image is taken: the accuracy a set of pan-tilt positions will give, and the
positions that give the best.

The prediction is the joint solver's own Cramer-Rao bound (:func:`lasercal.solve.joint.crb`): a
:class:`~lasercal.solve.joint.JointProblem` is built with one observation per target each camera will see
(:func:`lasercal.solve.visibility.visibility`) at every planned capture, each with the covariance the detectors
will report for it (:class:`~lasercal.solve.visibility.DetectionNoise`), the scan targets' prior covariances and
the pan-tilt angle priors the calibration uses; its ``(J^T J)^-1`` at the planning state (nominal or a previous
calibration) propagated to the camera poses is the sigma ``calibrate`` will report, and the registration's
uncertainty is added as calibrate adds it (:func:`with_registration`).

The design (:func:`design`): every candidate pan-tilt position k contributes an information matrix ``M_k`` over the
parameters shared between captures (fixed cameras, chains, targets; its own two angles are marginalised, exactly,
with their prior), again from the solver's Jacobian (one ``crb`` per candidate, the priors subtracted). With
weights ``w_k`` in [0, 1] summing to N the information ``M(w) = M_0 + sum w_k M_k`` is affine, so

- A-optimal: minimise ``tr(G M(w)^-1 G^T)``, G the Jacobian of the reported poses (each fixed camera; each pan-tilt
  camera at pan = tilt = 0 and at the corners of its working range) scaled per axis (1 mm, 1 mrad by default):
  the sum of the squared normalised sigmas, a semidefinite program;
- D-optimal: maximise ``log det`` of the information of the cameras and chains with the targets marginalised
  (a Schur complement, concave in M),

are convex (cvxpy). The relaxed optimum is a lower bound on any N-capture plan; its N largest weights are rounded
to a plan, improved by exchanges of one position at a time (Fedorov), and the plan is then checked as a whole:
predicted with the full problem, its objective compared with the bound, and the solver's degeneracy warnings
(:func:`lasercal.solve.diagnostics.check_degeneracy`) run on it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from ..errors import DegenerateError, InputError
from ..geometry.pose import skew
from .visibility import DetectionNoise, Occluders, PlanTargets, Visibility, VisibilityOptions, visibility

CRITERIA = ("A", "D")
AXIS_SCALE = np.array([1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3])
"""Per-axis scale of the A-optimal objective (m, m, m, rad, rad, rad): a millimetre weighs as much as a milliradian
(at the 5-10 m of the targets a milliradian moves a point 5-10 mm; the robot's repeatability tolerance, when given,
is used instead)."""
MIN_CAPTURE_TARGETS = 5
"""Fewest targets a pan-tilt capture should see: calibrate's own PnP of a capture needs 5 (``MIN_MATCHES``)."""
EXCHANGE_ROUNDS = 30
"""Most rounds of single exchanges after rounding the relaxation (each takes the best improving swap)."""
SCS_SETTINGS = {"A": {"eps_abs": 1e-5, "eps_rel": 1e-5, "max_iters": 20000},
                "D": {"eps_abs": 1e-3, "eps_rel": 1e-3, "max_iters": 5000}}
"""The first-order conic solver's tolerances per criterion: the relaxation is a bound and a ranking of positions,
and the exact objective of the rounded plan is evaluated afterwards. A: 1e-5, seconds. D: its log-det cone makes
SCS slow (measured on the demo, 8 of 98 candidates: 370 s at 1e-5, 120 s at 1e-3 with the same choice and a
bound 0.004 apart), so 1e-3. (An interior-point solver such as Clarabel forms a dense system of size s(s+1)/2 for
a PSD cone of side s ~ 110: minutes per iteration.)"""


# ----------------------------------------------------------------------------------------------------------------
# Records
# ----------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class RegistrationPrior:
    """The uncertainty of ``T_body_scan`` that every scan target shares: ``cov_at_fiducials`` (6, 6), per-axis
    deviation with the translation at the fiducials' centroid ``centroid_body`` (3,) (lasercal.scan.register)."""

    cov_at_fiducials: np.ndarray
    centroid_body: np.ndarray


@dataclass(frozen=True, eq=False)
class PlanRig:
    """The robot as the planner needs it.

    cameras : name -> CameraModel; modality : name -> "thermal" | "visible"; mounts : name -> "body" or a pan-tilt;
    poses : fixed camera -> T_body_cam (4, 4) at which to plan (nominal, or a previous calibration);
    chains : pan-tilt -> PanTiltChain; angle_sigma_rad : pan-tilt -> prior sigma of a capture's reached angles (the
    calibration's, ``pipeline.calibrate.ANGLE_SIGMA_RAD``); encoders : pan-tilt -> bool;
    registration : RegistrationPrior or None (then the registration is taken as exact).
    """

    cameras: Mapping
    modality: Mapping[str, str]
    mounts: Mapping[str, str]
    poses: Mapping[str, np.ndarray]
    chains: Mapping
    angle_sigma_rad: Mapping[str, float]
    encoders: Mapping[str, bool]
    registration: RegistrationPrior | None = None

    @property
    def pan_tilts(self) -> list[str]:
        return [m for m in dict.fromkeys(self.mounts.values()) if m != "body"]

    @property
    def fixed(self) -> list[str]:
        return [c for c, m in self.mounts.items() if m == "body"]

    def camera_on(self, ptu: str) -> str:
        return next(c for c, m in self.mounts.items() if m == ptu)

    def T_body_cam(self, camera: str, pan_tilt: Mapping[str, tuple] | None = None) -> np.ndarray:
        mount = self.mounts[camera]
        if mount == "body":
            return np.asarray(self.poses[camera], float)
        pan, tilt = (pan_tilt or {}).get(mount, (0.0, 0.0))
        return self.chains[mount].T_body_cam(pan, tilt)


@dataclass(frozen=True)
class PlanCapture:
    """One capture of a plan: ``pan_tilt`` {pan-tilt: (pan_rad, tilt_rad)}; ``cameras`` the cameras imaged."""

    id: str
    pan_tilt: dict
    cameras: tuple


@dataclass(frozen=True)
class PlanOptions:
    """criterion : "A" or "D" (see the module docstring); visibility; noise : the detection noise model;
    min_targets : fewest targets a candidate pan-tilt position must see; fixed_every : fixed cameras are imaged in
    every N-th capture (the first, then every N-th), as ``lasercal simulate --fixed-every``; axis_scale (6,) of the
    A-optimal objective; evaluate_at : pan-tilt angles (pan, tilt) at which the chain enters the objective and is
    reported besides (0, 0) (None: the corners of the candidates' range); solver : cvxpy solver name."""

    criterion: str = "A"
    visibility: VisibilityOptions = field(default_factory=VisibilityOptions)
    noise: DetectionNoise = field(default_factory=DetectionNoise)
    min_targets: int = MIN_CAPTURE_TARGETS
    fixed_every: int = 1
    axis_scale: tuple = tuple(AXIS_SCALE)
    evaluate_at: tuple | None = None
    solver: str = "SCS"

    def __post_init__(self):
        if self.criterion not in CRITERIA:
            raise ValueError(f"criterion={self.criterion!r} but expected one of {CRITERIA}")


@dataclass(frozen=True, eq=False)
class CameraPrediction:
    """Predicted uncertainty of one camera (per-axis deviation order x y z roll pitch yaw, m and rad).

    sigma (6,) with the registration (what calibrate reports); sigma_pixels (6,) without it (the detections and
    the target priors alone); cov (6, 6) with it; for a pan-tilt camera these are at pan = tilt = 0 and ``at`` lists
    ``(pan, tilt, sigma (6,))`` at further angles; determined : False when the data cannot fix the pose (its sigma
    is then infinite).
    """

    sigma: np.ndarray
    sigma_pixels: np.ndarray
    cov: np.ndarray
    at: tuple = ()
    determined: bool = True


@dataclass(frozen=True, eq=False)
class Prediction:
    """The predicted accuracy of a set of captures.

    cameras : camera -> CameraPrediction; n_seen : capture id -> camera -> number of targets it will see;
    warnings : the solver's degeneracy warnings on the planned data (DegeneracyWarning records);
    n_observations; problem : the JointProblem that was bounded; state : the JointState it was bounded at.
    """

    cameras: dict
    n_seen: dict
    warnings: list
    n_observations: int
    problem: object = field(repr=False, default=None)
    state: object = field(repr=False, default=None)


@dataclass(frozen=True, eq=False)
class Candidates:
    """Candidate positions of one pan-tilt and their information.

    ptu; positions (K, 2) (pan, tilt) radians; n_seen (K,) targets the camera sees at each; information (K, n, n)
    each capture's information on the shared parameters (its angles marginalised); base (n, n) the information that
    does not depend on the choice (target priors, fixed cameras, other pan-tilts); layout : parameter name -> slice
    of the shared vector; objective_G (q, n) the scaled Jacobian of the reported poses (A-optimal);
    interest (m,) indices of the camera and chain parameters (D-optimal).
    """

    ptu: str
    positions: np.ndarray
    n_seen: np.ndarray
    information: np.ndarray
    base: np.ndarray
    layout: dict
    objective_G: np.ndarray
    interest: np.ndarray


@dataclass(frozen=True, eq=False)
class Design:
    """A chosen set of positions for one pan-tilt.

    chosen (N,) indices into the candidates; weights (K,) of the convex relaxation; bound : the relaxed optimum
    (A: sum of squared normalised sigmas, a lower bound; D: -log det, a lower bound); rounded : the objective of
    the N largest weights; objective : after the exchanges; n_exchanges; solver_status.
    """

    chosen: np.ndarray
    weights: np.ndarray
    bound: float
    rounded: float
    objective: float
    n_exchanges: int
    solver_status: str


# ----------------------------------------------------------------------------------------------------------------
# Registration, as calibrate adds it
# ----------------------------------------------------------------------------------------------------------------

def registration_jacobian(T_body_cam: np.ndarray, centroid_body: np.ndarray) -> np.ndarray:
    """(6, 6) d(camera pose deviation) / d(registration deviation at the fiducials' centroid).

    An error of the registration moves every scan target rigidly, by a small rotation ``w`` about the centroid c and
    a shift ``v``; the best camera pose moves with them: translation ``v + w x (t_cam - c)``, rotation ``w``.
    """
    A = np.eye(6)
    A[:3, 3:] = -skew(np.asarray(T_body_cam, float)[:3, 3] - np.asarray(centroid_body, float))
    return A


def with_registration(T_body_cam: np.ndarray, cov6: np.ndarray, registration: RegistrationPrior | None) -> np.ndarray:
    """``cov6 + A C_reg A^T``: a camera pose's covariance with the registration's uncertainty added (what
    ``calibrate`` reports)."""
    if registration is None:
        return np.asarray(cov6, float)
    A = registration_jacobian(T_body_cam, registration.centroid_body)
    return np.asarray(cov6, float) + A @ registration.cov_at_fiducials @ A.T


# ----------------------------------------------------------------------------------------------------------------
# The planned problem and its bound
# ----------------------------------------------------------------------------------------------------------------

def plan_captures(positions: Sequence[Mapping[str, tuple]], rig: PlanRig, fixed_every: int = 1) -> list[PlanCapture]:
    """Captures ``p001``, ... at ``positions`` ({pan-tilt: (pan, tilt)} each), every pan-tilt camera imaged at every
    capture and the fixed cameras at the first and every ``fixed_every``-th (as the simulator's ``--fixed-every``)."""
    out = []
    for k, pt in enumerate(positions):
        cams = [c for c in rig.cameras if rig.mounts[c] != "body" and rig.mounts[c] in pt]
        if k % max(int(fixed_every), 1) == 0:
            cams = [c for c in rig.fixed] + cams
        out.append(PlanCapture(f"p{k + 1:03d}", {p: (float(a[0]), float(a[1])) for p, a in pt.items()},
                               tuple(cams)))
    return out


def capture_views(rig: PlanRig, targets: PlanTargets, capture: PlanCapture, options: PlanOptions,
                  occluders: Occluders | None = None) -> dict[str, Visibility]:
    """{camera: Visibility} of the cameras imaged in ``capture``."""
    return {c: visibility(rig.cameras[c], rig.T_body_cam(c, capture.pan_tilt), targets, options.visibility,
                          occluders) for c in capture.cameras}


def _observations(rig, targets, capture, views, options):
    from .joint import Observation

    obs = []
    for cam, v in views.items():
        idx = np.flatnonzero(v.seen)
        if not idx.size:
            continue
        sig = options.noise.sigma_px(cam, rig.modality[cam], [targets.kinds[i] for i in idx], v.radius_px[idx])
        for i, s in zip(idx, sig):
            # the expected information of a target that is in view with probability p is p times its information
            obs.append(Observation(capture.id, cam, int(i), v.uv[i], np.eye(2) * s ** 2 / v.p_in_view[i]))
    return obs


def planned_problem(rig: PlanRig, targets: PlanTargets, captures: Sequence[PlanCapture], options: PlanOptions,
                    occluders: Occluders | None = None):
    """The JointProblem the calibration of ``captures`` will solve, as far as it can be known before: one
    observation per target each camera will see, with the predicted detection covariance. Returns
    ``(problem, state, n_seen {capture: {camera: count}})``; ``state`` the JointState at which to bound it."""
    from .joint import JointProblem, JointState

    observations, n_seen = [], {}
    for cap in captures:
        views = capture_views(rig, targets, cap, options, occluders)
        n_seen[cap.id] = {c: v.n_seen for c, v in views.items()}
        observations += _observations(rig, targets, cap, views, options)
    cams = sorted({o.camera for o in observations}, key=list(rig.cameras).index)
    if not cams:
        raise DegenerateError("no camera sees any target at the planned positions",
                              fix="place targets 5-10 m in front of the cameras, or plan other pan-tilt positions")
    mounts = {c: rig.mounts[c] for c in cams}
    ptus = [m for m in dict.fromkeys(mounts.values()) if m != "body"]
    caps = [c.id for c in captures if any(o.capture == c.id for o in observations)]
    angles = {c.id: {p: c.pan_tilt[p] for p in ptus if p in c.pan_tilt} for c in captures if c.id in caps}
    initial = {c: rig.poses[c] for c in cams if mounts[c] == "body"}
    initial.update({p: rig.chains[p] for p in ptus})
    problem = JointProblem(cameras={c: rig.cameras[c] for c in cams}, mounts=mounts,
                           targets_body=targets.centres_body, targets_cov=targets.cov_body, captures=caps,
                           angles=angles, encoders={p: bool(rig.encoders[p]) for p in ptus},
                           angle_sigma_rad={p: float(rig.angle_sigma_rad[p]) for p in ptus},
                           observations=observations, initial=initial)
    state = JointState({c: np.asarray(rig.poses[c], float) for c in cams if mounts[c] == "body"},
                       {p: rig.chains[p] for p in ptus}, {k: dict(v) for k, v in angles.items()},
                       targets.centres_body.copy())
    return problem, state, n_seen


def evaluation_angles(positions: np.ndarray | None) -> list[tuple[float, float]]:
    """(0, 0) and the four corners of the range of ``positions`` (K, 2) (pan, tilt), without duplicates."""
    out = [(0.0, 0.0)]
    if positions is not None and len(positions):
        p = np.asarray(positions, float)
        lo, hi = p.min(axis=0), p.max(axis=0)
        for pan in (lo[0], hi[0]):
            for tilt in (lo[1], hi[1]):
                if all(abs(pan - a) + abs(tilt - b) > 1e-9 for a, b in out):
                    out.append((float(pan), float(tilt)))
    return out


def predict(rig: PlanRig, targets: PlanTargets, captures: Sequence[PlanCapture], options: PlanOptions = PlanOptions(),
            occluders: Occluders | None = None, at: Sequence[tuple] = ()) -> Prediction:
    """The accuracy ``calibrate`` will report for ``captures``: the solver's Cramer-Rao bound of the planned problem
    at the planning state, propagated to each camera (pan-tilt cameras at pan = tilt = 0 and at ``at``), with the
    registration added."""
    from .diagnostics import check_degeneracy
    from .joint import crb

    problem, state, n_seen = planned_problem(rig, targets, captures, options, occluders)
    bound = crb(problem, state)
    cameras = {}
    full_rank = bound.rank == bound.n_params
    for cam, mount in problem.mounts.items():
        # a rank deficit is a direction no observation fixes: a chain axis never varied, as a rule (the targets
        # have their priors; a fixed camera with 3 or more targets in view its 6 parameters)
        determined = full_rank or mount == "body"
        if mount == "body":
            T, C = bound.pose_cov(cam)
            extra = ()
        else:
            T, C = bound.pose_cov(cam, 0.0, 0.0)
            rows = []
            for pan, tilt in at:
                Ta, Ca = bound.pose_cov(cam, pan, tilt)
                rows.append((float(pan), float(tilt), _sigma(with_registration(Ta, Ca, rig.registration))))
            extra = tuple(rows)
        Cr = with_registration(T, C, rig.registration)
        sig = _sigma(Cr) if determined else np.full(6, np.inf)
        cameras[cam] = CameraPrediction(sig, _sigma(C) if determined else np.full(6, np.inf), Cr, extra, determined)
    warnings = check_degeneracy(problem, state)
    return Prediction(cameras, n_seen, warnings, len(problem.observations), problem, state)


def _sigma(cov) -> np.ndarray:
    return np.sqrt(np.clip(np.diag(np.asarray(cov)), 0.0, None))


# ----------------------------------------------------------------------------------------------------------------
# Information of candidate positions
# ----------------------------------------------------------------------------------------------------------------

def _layout(rig: PlanRig, n_targets: int) -> dict:
    layout, n = {}, 0
    for c in rig.fixed:
        layout[f"camera/{c}"] = slice(n, n + 6)
        n += 6
    for p in rig.pan_tilts:
        layout[f"chain/{p}"] = slice(n, n + 14)
        n += 14
    layout["targets"] = slice(n, n + 3 * n_targets)
    return layout


def _n_shared(layout: dict) -> int:
    return max(s.stop for s in layout.values())


def _target_prior_information(targets: PlanTargets) -> np.ndarray:
    """(3N, 3N) block diagonal ``C_t^-1``: the information of the scan priors."""
    n = len(targets)
    out = np.zeros((3 * n, 3 * n))
    for i in range(n):
        out[3 * i:3 * i + 3, 3 * i:3 * i + 3] = np.linalg.inv(targets.cov_body[i])
    return out


def _shared_information(bound, layout: dict, targets_prior: np.ndarray) -> np.ndarray:
    """The information of one bounded problem on the shared parameters, the target priors taken out and the
    per-capture angles (with their priors, which are per capture) marginalised: a Schur complement."""
    info = 0.5 * (bound.information + bound.information.T)
    n = info.shape[0]
    idx = np.arange(n)
    s = bound.blocks["targets"]
    info = info.copy()
    info[s, s] -= targets_prior
    ang = np.concatenate([idx[v] for k, v in bound.blocks.items() if k.startswith("angles/")] or [np.zeros(0, int)])
    keep_names = [k for k in bound.blocks if not k.startswith("angles/")]
    keep = np.concatenate([idx[bound.blocks[k]] for k in keep_names])
    M = info[np.ix_(keep, keep)]
    if ang.size:
        B = info[np.ix_(keep, ang)]
        D = info[np.ix_(ang, ang)]
        M = M - B @ np.linalg.solve(D, B.T)
    out = np.zeros((_n_shared(layout), _n_shared(layout)))
    gidx = np.concatenate([np.arange(_n_shared(layout))[layout[k]] for k in keep_names])
    out[np.ix_(gidx, gidx)] = 0.5 * (M + M.T)
    return out


def _captures_information(rig, targets, captures, options, occluders, layout, prior):
    from .joint import crb

    try:
        problem, state, _ = planned_problem(rig, targets, captures, options, occluders)
    except DegenerateError:
        return np.zeros((_n_shared(layout), _n_shared(layout)))
    return _shared_information(crb(problem, state), layout, prior)


def candidate_grid(pan_range: tuple, tilt_range: tuple, step_rad: float) -> np.ndarray:
    """(K, 2) (pan, tilt) on a grid over the ranges (radians, inclusive) with the given step."""
    def axis(lo, hi):
        n = max(int(np.floor((hi - lo) / step_rad + 1e-9)) + 1, 1)
        return lo + (hi - lo - (n - 1) * step_rad) / 2 + step_rad * np.arange(n)

    pans, tilts = axis(*pan_range), axis(*tilt_range)
    return np.round(np.array([(p, t) for p in pans for t in tilts], float).reshape(-1, 2), 9)


def candidate_information(rig: PlanRig, targets: PlanTargets, ptu: str, positions: np.ndarray,
                          options: PlanOptions = PlanOptions(), occluders: Occluders | None = None,
                          n_captures: int = 1, others: Sequence[PlanCapture] = (),
                          progress=None) -> Candidates:
    """The information of each candidate position of ``ptu`` that sees at least ``options.min_targets`` targets.

    ``base`` holds the target priors, the fixed cameras' images (as many as ``n_captures`` captures with
    ``options.fixed_every`` give) and the captures ``others`` (e.g. the plan of another pan-tilt)."""
    say = progress or (lambda msg: None)
    cam = rig.camera_on(ptu)
    layout = _layout(rig, len(targets))
    prior = _target_prior_information(targets)
    n = _n_shared(layout)
    keep, n_seen, infos = [], [], []
    positions = np.asarray(positions, float).reshape(-1, 2)
    for k, (pan, tilt) in enumerate(positions):
        cap = PlanCapture("c", {ptu: (float(pan), float(tilt))}, (cam,))
        v = capture_views(rig, targets, cap, options, occluders)[cam]
        if v.n_seen < options.min_targets:
            continue
        keep.append(k)
        n_seen.append(v.n_seen)
        infos.append(_captures_information(rig, targets, [cap], options, occluders, layout, prior))
        if len(keep) % 25 == 0:
            say(f"information of {len(keep)} candidate positions ({k + 1} of {len(positions)} looked at)")
    if not keep:
        raise DegenerateError(f"no candidate position of pan-tilt {ptu!r} lets camera {cam!r} see "
                              f"{options.min_targets} or more targets",
                              fix="widen the pan/tilt ranges, or place targets 5-10 m in front of the camera")
    base = np.zeros((n, n))
    base[layout["targets"], layout["targets"]] += prior
    n_fixed = len(range(0, max(n_captures, 1), max(options.fixed_every, 1)))
    fixed = [c for c in rig.fixed]
    if fixed:
        cap = PlanCapture("f", {}, tuple(fixed))
        base += n_fixed * _captures_information(rig, targets, [cap], options, occluders, layout, prior)
    if others:
        base += _captures_information(rig, targets, list(others), options, occluders, layout, prior)
    G, interest = _objective(rig, layout, ptu, positions[keep], options)
    return Candidates(ptu, positions[keep], np.array(n_seen), np.array(infos), base, layout, G, interest)


def _objective(rig, layout, ptu, positions, options):
    """Scaled Jacobian of the reported poses (A) and the indices of the camera and chain parameters (D)."""
    from .covariance import chain_pose_jacobian

    n = _n_shared(layout)
    scale = np.asarray(options.axis_scale, float)
    rows = []
    for c in rig.fixed:
        G = np.zeros((6, n))
        G[:, layout[f"camera/{c}"]] = np.eye(6)
        rows.append(G / scale[:, None])
    at = options.evaluate_at if options.evaluate_at is not None else evaluation_angles(positions)
    for p in rig.pan_tilts:
        for pan, tilt in ([(0.0, 0.0)] + [a for a in at if a != (0.0, 0.0)] if p == ptu else [(0.0, 0.0)]):
            _, Gc, _ = chain_pose_jacobian(rig.chains[p], float(pan), float(tilt))
            G = np.zeros((6, n))
            G[:, layout[f"chain/{p}"]] = Gc
            rows.append(G / scale[:, None])
    interest = np.concatenate([np.arange(n)[s] for k, s in layout.items() if k != "targets"])
    return np.vstack(rows), interest


# ----------------------------------------------------------------------------------------------------------------
# The design
# ----------------------------------------------------------------------------------------------------------------

def _value(M: np.ndarray, cand: Candidates, criterion: str) -> float:
    """The exact objective of an information matrix (A: sum of squared normalised sigmas; D: -log det of the
    cameras' and chains' information with the targets marginalised); inf when singular."""
    try:
        if criterion == "A":
            X = np.linalg.solve(M, cand.objective_G.T)
            v = float(np.sum(cand.objective_G.T * X))
            return v if v > 0 and np.isfinite(v) else float("inf")
        i = cand.interest
        o = np.setdiff1d(np.arange(M.shape[0]), i)
        S = M[np.ix_(i, i)] - M[np.ix_(i, o)] @ np.linalg.solve(M[np.ix_(o, o)], M[np.ix_(o, i)])
        sign, logdet = np.linalg.slogdet(S)
        return float(-logdet) if sign > 0 else float("inf")
    except np.linalg.LinAlgError:
        return float("inf")


_RELAXATIONS: dict = {}
"""(id of a Candidates, criterion) -> (candidates, cvxpy problem, weights variable, n parameter): a problem is
canonicalised once and re-solved, warm-started, for each number of captures (the sigma-against-captures curve)."""


def _relaxation(cand: Candidates, n: int, criterion: str, solver: str):
    """The convex relaxation: weights in [0, 1] summing to ``n``. Returns (weights (K,), status).

    The matrices are whitened by the information of all candidates together (a congruence ``L^-1 M L^-T``, L its
    Cholesky factor; for D block-wise, cameras and chains apart from the targets, so the Schur complement keeps its
    form): the whitened information of any plan then has eigenvalues between 0 and 1, whatever the units, which
    keeps the conic solver's iterations few (measured on the demo: the diagonally scaled problem did not converge
    in 10 minutes; whitened, SCS solves it in about 3 s).
    """
    import cvxpy as cp

    key = (id(cand), criterion)
    if key not in _RELAXATIONS or _RELAXATIONS[key][0] is not cand:
        _RELAXATIONS.clear()
        _RELAXATIONS[key] = (cand, *_relaxation_problem(cand, criterion))
    _, prob, w, n_param = _RELAXATIONS[key]
    n_param.value = float(n)
    try:
        prob.solve(solver=solver, warm_start=True, **(SCS_SETTINGS[criterion] if solver == "SCS" else {}))
    except cp.error.SolverError:
        prob.solve(solver="SCS", **SCS_SETTINGS[criterion])
    if w.value is None:
        raise DegenerateError(f"the convex relaxation of the {criterion}-optimal design failed ({prob.status})",
                              fix="give more candidate positions (wider ranges, a finer step) or more captures")
    return np.clip(np.asarray(w.value, float), 0.0, 1.0), str(prob.status)


def _relaxation_problem(cand: Candidates, criterion: str):
    """The cvxpy problem of :func:`_relaxation` with the number of captures a parameter."""
    import cvxpy as cp

    K, m = len(cand.positions), cand.base.shape[0]
    full = cand.base + cand.information.sum(axis=0)
    full = 0.5 * (full + full.T) + 1e-12 * np.trace(full) / m * np.eye(m)
    interest = cand.interest
    nuisance = np.setdiff1d(np.arange(m), interest)
    order = np.concatenate([interest, nuisance])
    if criterion == "A":
        Li = np.linalg.inv(np.linalg.cholesky(full))
    else:
        Li = np.zeros((m, m))
        for block in (interest, nuisance):
            if block.size:
                Li[np.ix_(block, block)] = np.linalg.inv(np.linalg.cholesky(full[np.ix_(block, block)]))
    P = Li[order]                                   # rows in [interest, nuisance] order
    Ms = P @ cand.information @ P.T                 # (K, m, m): one batched matrix product
    Ms = 0.5 * (Ms + Ms.transpose(0, 2, 1))
    M0 = P @ cand.base @ P.T
    M0 = 0.5 * (M0 + M0.T)
    w = cp.Variable(K)
    n_param = cp.Parameter(nonneg=True)
    R = cp.reshape(Ms.reshape(K, -1).T @ w, (m, m), order="C") + M0
    M = 0.5 * (R + R.T)
    cons = [w >= 0, w <= 1, cp.sum(w) == n_param]
    if criterion == "A":
        Gs = cand.objective_G @ P.T                 # G M^-1 G^T = (G P^T) (P M P^T)^-1 (G P^T)^T
        q = Gs.shape[0]
        Y = cp.Variable((q, q), symmetric=True)
        cons.append(cp.bmat([[M, Gs.T], [Gs, Y]]) >> 0)
        objective = cp.Minimize(cp.trace(Y))
    else:
        a = len(interest)
        S = cp.Variable((a, a), symmetric=True)
        cons.append(cp.bmat([[M[:a, :a] - S, M[:a, a:]], [M[a:, :a], M[a:, a:]]]) >> 0)
        objective = cp.Maximize(cp.log_det(S))
    return cp.Problem(objective, cons), w, n_param


def design(cand: Candidates, n_captures: int, criterion: str = "A", solver: str = "SCS") -> Design:
    """The ``n_captures`` positions among ``cand`` that minimise the criterion (see the module docstring)."""
    K = len(cand.positions)
    if n_captures > K:
        raise InputError(f"{n_captures} captures asked for but only {K} candidate positions see enough targets",
                         key="--captures", fix=f"plan at most {K}, or widen the pan/tilt ranges or refine the step")
    if n_captures < 1:
        raise InputError(f"--captures {n_captures}", fix="plan at least one capture")
    w, status = _relaxation(cand, n_captures, criterion, solver)
    M_relaxed = cand.base + np.einsum("k,kij->ij", w, cand.information)
    bound = _value(M_relaxed, cand, criterion)
    chosen = list(np.argsort(-w, kind="stable")[:n_captures])

    def value(sel):
        return _value(cand.base + cand.information[list(sel)].sum(axis=0), cand, criterion)

    rounded = best = value(chosen)
    n_swaps = 0
    for _ in range(EXCHANGE_ROUNDS):
        improvement = None
        for a_pos in range(len(chosen)):
            for b in range(K):
                if b in chosen:
                    continue
                trial = chosen[:a_pos] + [b] + chosen[a_pos + 1:]
                v = value(trial)
                if v < best * (1 - 1e-9) and (improvement is None or v < improvement[0]):
                    improvement = (v, trial)
        if improvement is None:
            break
        best, chosen = improvement
        n_swaps += 1
    order = np.lexsort((cand.positions[chosen, 1], cand.positions[chosen, 0]))
    return Design(np.array(chosen)[order], w, bound, rounded, best, n_swaps, status)


def design_value(cand: Candidates, chosen: Sequence[int], criterion: str = "A") -> float:
    """The criterion of a given choice of candidates (e.g. a random plan, for comparison)."""
    return _value(cand.base + cand.information[list(chosen)].sum(axis=0), cand, criterion)
