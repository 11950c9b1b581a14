"""`lasercal calibrate`: one calibration, from a session folder to a Calibration and its details.

The flow (ARCHITECTURE.md), one named step each in :func:`calibrate`:

1. scan side: targets in the scan (detected, or picked points), fiducials by distance pattern, ``T_body_scan``;
2. observe the captures: every image through :func:`lasercal.pipeline.observe.observe_capture` from the drawings'
   nominal pose (predict, detect, associate, PnP match); an image is used when a PnP of its own verified its matches
   or at least :data:`MIN_PREDICTED` distinct predicted targets were found;
3. build the joint problem (fixed cameras, pan-tilt chains, per-capture angles, targets as parameters with their
   scan priors, thermal-visible pairs) and solve it in stages (PnP-verified images first);
4. second pass: pan-tilt images skipped on the drawings' predictions, observed again from the solved chain;
5. variance factors per camera (detection covariances scaled up when the residuals say they are optimistic);
6. diagnostics (degeneracy, leave-one-target-out) and the determination test of each pan-tilt chain
   (:func:`lasercal.solve.diagnostics.check_chains`): a chain the data do not determine refuses the calibration
   (:class:`lasercal.errors.UndeterminedError`) unless ``force``, which keeps it marked "undetermined";
7. the result: a :class:`lasercal.model.Calibration` with covariances (pixel noise, scan noise and the
   registration's own uncertainty), and a :class:`lasercal.model.details.CalibrationDetails` for the report.

Nothing here parses arguments or prints: progress goes to a callback.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import DegenerateError, LasercalError, UndeterminedError
from ..geometry.lie import pivot_motion_jacobian
from ..geometry.pantilt import CHAIN_COMPONENTS, PanTiltChain
from ..geometry.pose import deviation_dict, invert, mean_pose, rot_y, rot_z, transform_points
from ..model.calibration import REGISTRATION_COMPONENTS, Calibration, CameraResult, CaptureResult, ChainCovariance
from ..model.details import (CalibrationDetails, CameraDetails, CameraFit, CaptureDetails, Degeneracy,
                             DetectionDetails, Diagnostics, FiducialFit, FlaggedCapture, ImageDetails, JointDetails,
                             Outlier, ScanDetails, SkippedImage, TargetDetails)
from .observe import BodyTargets, CaptureObservation, ObserveOptions, detector_targets, observe, observe_capture

ANGLE_SIGMA_RAD = {True: 0.0005, False: 0.002}
"""Prior sigma of the reached pan/tilt angle around the session's value: with encoders the reading is good to about
0.5 mrad; without pose return the commanded angle is only good to the unit's repeatability (a loose 2 mrad: the
images decide)."""

NOMINAL_SEARCH_DEG = 7.0
"""How far (as an angle) a target may lie from its prediction from the drawings' nominal pose (the drawings are
good to about 5 deg, FORMATS.md; on a pan-tilt the chain's factors add)."""
SOLVED_SEARCH_DEG = 1.5
"""The same, once the chain is solved (its error at a capture is the unit's per-move repeatability, mrad)."""
MIN_MATCHES = 5
"""Fewest detections for a capture's own PnP matching."""
MIN_PREDICTED = 3
"""Fewest detections associated with predicted targets for a capture to enter the joint fit without its own PnP
(a pan-tilt capture with 3 targets still constrains the chain)."""
VARIANCE_FACTOR_MIN = 1.2
"""A camera's detection covariances are scaled up when its chi2 per degree of freedom exceeds this (below it the
residuals agree with the covariances within their own scatter)."""
VARIANCE_FACTOR_MIN_POINTS = 8
"""Fewest inlier detections of a camera for its variance factor (fewer: the factor is too uncertain to use)."""

FIRST_PASS = ObserveOptions(search_rad=float(np.radians(NOMINAL_SEARCH_DEG)), min_matches=MIN_MATCHES,
                            whole_image_fallback=True)
SECOND_PASS = ObserveOptions(search_rad=float(np.radians(SOLVED_SEARCH_DEG)))


@dataclass
class CalibrationRun:
    """What a calibration produced: the result, its details (calibration_details.json, without the command line's
    provenance) and a log."""

    calibration: Calibration
    details: CalibrationDetails
    log: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    problem: object = None
    """the JointProblem that was solved (for benchmarks: the Cramer-Rao bound is evaluated on it)"""
    result: object = None
    """its JointResult"""
    side: object = None
    """the ScanSide (targets, registration)"""
    chains: list = field(default_factory=list)
    """:class:`lasercal.solve.diagnostics.ChainDetermination` of each pan-tilt chain"""

    def pose_sigma(self, camera: str, pan_rad: float = 0.0, tilt_rad: float = 0.0):
        """``(T_body_cam, sigma (6,))`` of a camera, a pan-tilt camera at the given angles, with the registration's
        uncertainty included (x y z in m, roll pitch yaw in rad): from the covariance calibration.yaml stores
        (:meth:`lasercal.model.Calibration.pose_cov`, what ``lasercal pose`` prints)."""
        T, cov = self.calibration.pose_cov(camera, pan_rad, tilt_rad)
        return T, np.sqrt(np.clip(np.diag(cov), 0.0, None))


def calibrate(session, progress: Callable[[str], None] | None = None, *, force: bool = False) -> CalibrationRun:
    """Calibrate every camera of ``session`` (a loaded :class:`lasercal.model.Session`).

    Raises InputError / DegenerateError when nothing can be solved; captures or cameras that fail are skipped and
    listed in the details. Raises UndeterminedError when a pan-tilt chain is not determined by the data, unless
    ``force``: the result then keeps the chain, marked "undetermined" in the details' degeneracy and the warnings.
    """
    from ..solve.diagnostics import DegeneracyWarning
    from .picks import read_session_picks

    log = _Log(progress)
    read_session_picks(session)
    side = _scan_side(session, log)
    targets = _scene_targets(side, session)
    images = _observe_captures(session, targets, log, tuple(side.fiducial_index))
    problem, verified = _joint_problem(session, images, targets, log)
    res = _solve_staged(problem, verified, log.note)
    res, problem = _second_pass(session, images, targets, problem, res, log)
    res, problem, factors = _variance_factors(problem, res, log.note)
    log.note(f"joint: chi2/dof {res.chi2_reduced:.2f}, {len(res.outliers)} outliers, {res.time_s:.2f} s")
    _report_flags(res, log)
    chains = _determination(session, problem, res, log, force)   # before the slow diagnostics: a refusal is quick
    degeneracy, loo = _diagnose(problem, res, log)
    degeneracy += [DegeneracyWarning("undetermined", c.pan_tilt, c.message()) for c in chains if not c.determined]
    calibration = calibration_from_solution(session.robot, side.registration, problem, res)
    diagnostics = _diagnostics(log, images, targets, problem, res, factors, degeneracy, loo)
    details = _details(session, side, targets, images, problem, res, diagnostics)
    return CalibrationRun(calibration, details, log.lines, log.warnings, problem, res, side, chains)


# --- bookkeeping -----------------------------------------------------------------------------------------------------

class _Log:
    """The run's log lines (each also sent to the progress callback) and its warnings, in order."""

    def __init__(self, progress: Callable[[str], None] | None):
        self.lines: list[str] = []
        self.warnings: list[str] = []
        self._say = progress or (lambda msg: None)

    def bar(self, label: str):
        """A ``(done, total)`` bar for a long step (:func:`lasercal.progress.bar_of`: silent for a plain callback)."""
        from ..progress import bar_of

        return bar_of(self._say, label)

    def note(self, msg: str) -> None:
        self.lines.append(msg)
        self._say(msg)


@dataclass
class _Image:
    """One image of the run while the passes run: its observation, the (point, target) pairs it contributes to the
    joint problem, or why it is skipped (``few_points``: too few points detected or associated, which a second
    look from the solved chain may fix)."""

    capture: str
    camera: str
    path: Path
    observation: CaptureObservation | None = None
    pairs: list = field(default_factory=list)
    reason: str | None = None
    few_points: bool = False

    @property
    def used(self) -> bool:
        return self.reason is None

    def skip(self, reason: str, log: _Log, few_points: bool = False) -> "_Image":
        self.reason, self.few_points = reason, few_points
        log.note(f"{self.capture}/{self.camera}: skipped: {reason}")
        return self

    def observations(self) -> list:
        """The joint problem's Observations of this image's pairs."""
        from ..solve.joint import Observation

        pts = self.observation.points
        return [Observation(self.capture, self.camera, t, pts[p].uv, pts[p].cov) for p, t in self.pairs]


def _sigma_dict(sig) -> dict:
    return deviation_dict(np.asarray(sig, float))


def _registration_jacobian(T_body_cam: np.ndarray, centroid_body: np.ndarray) -> np.ndarray:
    """d(camera pose deviation) / d(registration deviation at the fiducials' centroid).

    An error of the registration moves every scan target rigidly, by a small rotation ``w`` about the centroid c
    and a shift ``v``; the best camera pose moves with them: translation ``v + w x (t_cam - c)``, rotation ``w``
    (:func:`lasercal.geometry.lie.pivot_motion_jacobian`).
    """
    return pivot_motion_jacobian(T_body_cam[:3, 3], centroid_body)


def _with_registration(T_body_cam, cov6, reg) -> np.ndarray:
    A = _registration_jacobian(T_body_cam, reg.centroid_body)
    return cov6 + A @ reg.cov_at_fiducials @ A.T


# --- 1. scan side ----------------------------------------------------------------------------------------------------

def _scan_side(session, log: _Log):
    """Targets in the scan and T_body_scan (:func:`lasercal.pipeline.scan_side.register_session`)."""
    from .scan_side import register_session

    log.note(f"scan {session.scan_file.name}: finding targets")
    side = register_session(session)
    reg = side.registration
    log.note(f"scan: {len(side.targets)} targets, fiducials {', '.join(sorted(reg.matches))} matched, "
             f"RMS {reg.rms_m * 1e3:.2f} mm" + (f", unmatched {', '.join(reg.unmatched_fiducials)}"
                                                if reg.unmatched_fiducials else ""))
    log.warnings += [f"registration: {w}" for w in reg.warnings]
    return side


def _scene_targets(side, session) -> BodyTargets:
    """The scene targets (fiducials removed) in the body frame, as the observations look for them."""
    scene = side.scene_targets
    if len(scene) < 4:
        raise DegenerateError(f"only {len(scene)} scene targets besides the fiducials in {session.scan_file}",
                              fix="place at least 6 targets 5-10 m in front of the cameras")
    return BodyTargets(tuple(t.id for t in scene), tuple(t.kind for t in scene), side.scene_body,
                       side.scene_cov_body, f"session scan {session.scan_file}")


# --- 2. observe the captures -------------------------------------------------------------------------------------

def _nominal_T_body_cam(robot, spec, capture) -> np.ndarray:
    """The drawings' T_body_cam (4, 4) of a camera at a capture (a pan-tilt camera at the capture's angles)."""
    if spec.mount == "body":
        return spec.nominal_T_body_cam
    pan, tilt = capture.pan_tilt[spec.mount]
    return robot.pan_tilts[spec.mount].nominal.T_body_cam(pan, tilt)


def _distinct_enough(pairs) -> bool:
    """Predicted pairs a capture may enter the joint fit with: at least MIN_PREDICTED, no target twice."""
    return len(pairs) >= MIN_PREDICTED and len({t for _, t in pairs}) == len(pairs)


def _first_look(session, capture, camera: str, path, targets: BodyTargets, detector, log: _Log,
                fiducial_ids=()) -> _Image:
    """One image observed from the nominal pose, and whether (and with which pairs) it enters the joint fit."""
    robot = session.robot
    image = _Image(capture.id, camera, path)
    spec = robot.cameras[camera]
    try:
        obs = observe(capture, spec, _nominal_T_body_cam(robot, spec, capture), targets, detector, FIRST_PASS,
                      pick_sigma_px=session.pick_sigma_px, fiducial_ids=fiducial_ids)
    except (LasercalError, OSError) as exc:
        return image.skip(str(exc), log)
    image.observation = obs
    log.warnings += list(obs.warnings)
    for n in obs.notes:
        log.note(f"{capture.id}/{camera}: {n}")
    if len(obs.points) < MIN_PREDICTED:
        too_few = DegenerateError(f"{len(obs.points)} targets detected",
                                  fix=f"fewer than {MIN_PREDICTED} cannot be matched; are the targets in view and "
                                      f"warm?")
        return image.skip(str(too_few), log, few_points=True)
    if obs.match is not None:
        log.warnings += [f"{capture.id}/{camera}: ambiguous: {m}" for m in obs.match.ambiguous]
        image.pairs = obs.pairs()
        how = f"{obs.match.method}, PnP RMS {obs.match.pnp.rms_px:.3f} px"
    else:
        # Too few for a PnP of its own: the detector's association with the predictions (after its consensus
        # correction of the nominal's error) is used; the joint fit verifies it (outliers are rejected).
        pairs = obs.predicted_pairs()
        if not _distinct_enough(pairs):
            return image.skip(f"{len(pairs)} detections associated with predicted targets", log, few_points=True)
        image.pairs = pairs
        how = "predicted (verified in the joint fit)"
    log.note(f"{capture.id}/{camera}: {len(obs.points)} detected, {len(image.pairs)} matched ({how})")
    return image


def _observe_captures(session, targets: BodyTargets, log: _Log, fiducial_ids=()) -> list[_Image]:
    """Every image of every capture, in the session's order (the first pass; a camera's picks where a capture has
    them, ``fiducial_ids`` only naming picks that name a fiducial)."""
    detector = detector_targets(session)
    todo = [(cap, camera, path) for cap in session.captures for camera, path in cap.images.items()]
    images = []
    with log.bar("observing images") as bar:
        for k, (cap, camera, path) in enumerate(todo):
            images.append(_first_look(session, cap, camera, path, targets, detector, log, fiducial_ids))
            bar(k + 1, len(todo))
    return images


# --- 3. the joint problem, solved in stages ------------------------------------------------------------------------

def _initial_chain(nominal: PanTiltChain, poses: list[tuple[np.ndarray, float, float]]) -> PanTiltChain:
    """Start the chain from the nominal inner factors and a T_body_pan that best explains the per-capture PnP poses
    (the drawings' error mostly sits in where the unit is bolted on)."""
    if not poses:
        return nominal
    cands = [T_body_cam @ invert(rot_z(pan) @ nominal.T_pan_tilt @ rot_y(tilt) @ nominal.T_tilt_cam)
             for T_body_cam, pan, tilt in poses]
    return PanTiltChain(mean_pose(cands), nominal.T_pan_tilt, nominal.T_tilt_cam)


def _initial_poses(robot, session, images: list[_Image], mounts: dict) -> dict:
    """Start of the joint fit: a fixed camera at the mean of its PnP poses, a chain from its captures' PnP poses."""
    pnp_poses = {c: [] for c in mounts}
    for im in images:
        if im.used and im.camera in mounts and im.observation.verified:
            mount = mounts[im.camera]
            angles = session.capture(im.capture).pan_tilt.get(mount) if mount != "body" else None
            pnp_poses[im.camera].append((im.observation.match.T_body_cam, *(angles or (0.0, 0.0))))
    initial = {}
    for c, mount in mounts.items():
        if mount == "body":
            initial[c] = mean_pose([p[0] for p in pnp_poses[c]])  # one fixed camera: its PnP poses agree
        else:
            initial[mount] = _initial_chain(robot.pan_tilts[mount].nominal, pnp_poses[c])
    return initial


def _captures_used(session, observations, mounts: dict) -> tuple[list, dict]:
    """Capture ids with observations, in the session's order, and their reported angles of the units in use."""
    seen = {o.capture for o in observations}
    used = [c.id for c in session.captures if c.id in seen]
    angles = {c.id: {p: tuple(a) for p, a in c.pan_tilt.items() if p in mounts.values()} for c in session.captures
              if c.id in seen}
    return used, angles


def _thermal_visible_pairs(robot, observations) -> list[tuple[int, int]]:
    """(thermal observation, visible observation) index pairs of one target in one capture (epipolar terms)."""
    by_key = {}
    for i, o in enumerate(observations):
        by_key.setdefault((o.capture, o.target), []).append(i)
    pairs = []
    for idx in by_key.values():
        cams = {observations[i].camera: i for i in idx}
        th = [i for c, i in cams.items() if robot.cameras[c].modality == "thermal"]
        vi = [i for c, i in cams.items() if robot.cameras[c].modality == "visible"]
        if th and vi:
            pairs.append((th[0], vi[0]))
    return pairs


def _joint_problem(session, images: list[_Image], targets: BodyTargets, log: _Log):
    """The JointProblem of the used images, and per observation whether a PnP of its image verified it."""
    from ..solve.joint import JointProblem

    robot = session.robot
    observations, verified = [], []
    for im in images:
        if im.used:
            obs = im.observations()
            observations += obs
            verified += [im.observation.verified] * len(obs)
    seen = {o.camera for o in observations}
    for name in robot.cameras:
        if name not in seen:
            log.warnings.append(f"camera '{name}': no capture could be matched; it is left out of the result")
    if not seen:
        raise DegenerateError("no capture of any camera could be matched to the scan targets",
                              fix="check the images, the intrinsics and the nominal poses in the robot file "
                                  "(lasercal validate SESSION)")
    mounts = {c: robot.cameras[c].mount for c in robot.cameras if c in seen}
    caps_used, angles = _captures_used(session, observations, mounts)
    ptus = sorted({m for m in mounts.values() if m != "body"})
    encoders = {p: robot.pan_tilts[p].encoders for p in ptus}
    epipolar = _thermal_visible_pairs(robot, observations)
    problem = JointProblem(cameras={c: robot.cameras[c].intrinsics for c in mounts}, mounts=mounts,
                           targets_body=targets.xyz_body, targets_cov=targets.cov_body, captures=caps_used,
                           angles=angles, encoders=encoders,
                           angle_sigma_rad={p: ANGLE_SIGMA_RAD[encoders[p]] for p in ptus},
                           observations=observations, epipolar=epipolar,
                           initial=_initial_poses(robot, session, images, mounts))
    log.note(f"joint refinement: {len(observations)} detections in {len(caps_used)} captures, "
             f"{len(epipolar)} thermal-visible pairs")
    return problem, verified


def _solve(problem, start=None, own_estimates: bool = True):
    """The joint solve (:func:`lasercal.solve.joint.solve_joint`); every solve of a calibration goes through here."""
    from ..solve.joint import JointOptions, solve_joint

    return solve_joint(problem, start=start, options=JointOptions(own_estimates=own_estimates))


def _warm_start(problem, state):
    """A JointState starting from ``state`` for ``problem`` (whose captures may be more than the state's)."""
    from ..solve.joint import JointState

    angles = {c: dict(problem.angles.get(c, {})) for c in problem.captures}
    for c, a in state.angles.items():
        angles.setdefault(c, {}).update(a)
    return JointState(poses=dict(state.poses), chains=dict(state.chains), angles=angles,
                      targets_body=state.targets_body)


def _solve_staged(problem, verified, note):
    """Solve in two stages when some images entered on the predictions alone: first the images whose matches a
    PnP of their own verified (a reliable set), then everything, started from that solution, so the outlier test
    of the predicted associations runs against a good model instead of the drawings' nominal."""
    obs = list(problem.observations)
    keep = [i for i, v in enumerate(verified) if v]
    if len(keep) == len(obs) or not keep:
        return _solve(problem)
    cams_a = {obs[i].camera for i in keep}
    caps_a = [c for c in problem.captures if any(obs[i].capture == c for i in keep)]
    if cams_a != set(problem.mounts):
        return _solve(problem)
    sub = replace(problem, observations=[obs[i] for i in keep], captures=caps_a,
                  angles={c: problem.angles[c] for c in caps_a if c in problem.angles},
                  epipolar=[(keep.index(a), keep.index(b)) for a, b in problem.epipolar if a in keep and b in keep])
    try:
        first = _solve(sub, own_estimates=False)
    except LasercalError:
        return _solve(problem)
    note(f"joint, stage 1: {len(keep)} detections of PnP-verified images, chi2/dof {first.chi2_reduced:.2f}; "
         f"stage 2 adds {len(obs) - len(keep)} predicted associations")
    return _solve(problem, start=_warm_start(problem, first.state))


# --- 4. second pass --------------------------------------------------------------------------------------------------

def _second_pass(session, images: list[_Image], targets: BodyTargets, problem, res, log: _Log):
    """Pan-tilt images skipped for too few points on the drawings' predictions, observed again from the solved
    chain and the refined targets (a tight gate); the problem is solved again when any of them is now used.
    Returns (result, problem)."""
    robot = session.robot
    detector = detector_targets(session)
    refined = replace(targets, xyz_body=res.targets_body)
    added = []
    for im in images:
        spec = robot.cameras[im.camera]
        if im.used or not im.few_points or spec.mount == "body":
            continue
        pan, tilt = session.capture(im.capture).pan_tilt[spec.mount]
        obs = observe_capture(im.capture, spec, im.path, res.T_body_cam(im.camera, pan, tilt), refined, detector,
                              SECOND_PASS)
        pairs = obs.predicted_pairs()
        if not _distinct_enough(pairs):
            continue
        for d in obs.dropped:
            log.note(f"{im.capture}/{im.camera}: second pass: {d}")
        im.observation, im.pairs, im.reason, im.few_points = obs, pairs, None, False
        added += im.observations()
        log.note(f"{im.capture}/{im.camera}: second pass from the solved chain: {len(pairs)} matched")
    if not added:
        return res, problem
    observations = list(problem.observations) + added
    caps_used, angles = _captures_used(session, observations, problem.mounts)
    problem = replace(problem, observations=observations, captures=caps_used, angles=angles)
    return _solve(problem, start=_warm_start(problem, res.state)), problem


# --- 5. variance factors, 6. diagnostics -------------------------------------------------------------------------

def _report_flags(res, log: _Log) -> None:
    """Captures the joint solve left out (ambiguous, no supporting detection, or failing the leave-one-capture-out
    test; issue 18): a log line and a warning each (the details mark their images "flagged", the result omits
    them)."""
    for f in res.flags:
        log.note(f"{f.capture}/{f.camera}: left out ({f.code})")
        log.warnings.append(f.message)


def _variance_factors(problem, res, note):
    """A posteriori variance factor per camera (variance component estimation): when a camera's whitened residuals
    show its detection covariances are optimistic (chi2 per degree of freedom > VARIANCE_FACTOR_MIN), they are
    scaled up by that factor and the problem is solved again; they are never scaled down. Returns (result, problem,
    factors)."""
    from ..solve.joint import Observation

    obs = list(problem.observations)
    redundancy = max(1.0 - res.n_params / max(res.n_residuals, 1), 0.1)
    factors = {}
    for cam in problem.mounts:
        sel = [i for i, o in enumerate(obs) if o.camera == cam and res.inliers[i]]
        if len(sel) < VARIANCE_FACTOR_MIN_POINTS:
            continue
        f = float(np.sum(res.normalised[sel] ** 2) / (2 * len(sel) * redundancy))
        if f > VARIANCE_FACTOR_MIN:
            factors[cam] = f
    if not factors:
        return res, problem, {}
    note("detection covariances scaled by the residuals (variance factor): "
         + ", ".join(f"{c} x{f:.2f}" for c, f in factors.items()))
    scaled = [Observation(o.capture, o.camera, o.target, o.uv, o.cov * factors.get(o.camera, 1.0)) for o in obs]
    problem = replace(problem, observations=scaled)
    return _solve(problem, start=res.state), problem, factors


def _diagnose(problem, res, log: _Log):
    """Degeneracy warnings and the leave-one-target-out cross-validation (empty when not possible)."""
    from ..solve.diagnostics import check_degeneracy, leave_one_target_out

    degeneracy = check_degeneracy(problem, res.state, res.inliers)
    log.warnings += [w.message for w in degeneracy]
    try:
        loo = leave_one_target_out(problem, res)
    except LasercalError as exc:
        loo = []
        log.warnings.append(f"leave-one-target-out cross-validation not possible: {exc}")
    return degeneracy, loo


def _determination(session, problem, res, log: _Log, force: bool) -> list:
    """The determination test of each pan-tilt chain against the session's commanded range; an undetermined one
    raises UndeterminedError (nothing is written), or with ``force`` becomes a warning and a degeneracy record."""
    from ..solve.diagnostics import EDGE_SIGMA_MAX_M, EDGE_SIGMA_MAX_RAD, check_chains

    commanded = {p: [c.pan_tilt[p] for c in session.captures if p in c.pan_tilt] for p in problem.pan_tilts}
    chains = check_chains(problem, res, commanded)
    for c in chains:
        log.note(f"pan-tilt {c.pan_tilt}: {len(c.positions)} positions, pan span {c.pan_span_rad:.3f} rad, tilt span "
                 f"{c.tilt_span_rad:.3f} rad, 1-sigma at the corners of the range {1e3 * c.edge_sigma_m:.2f} mm "
                 f"{1e3 * c.edge_sigma_rad:.2f} mrad: " + ("determined" if c.determined else "NOT determined"))
    bad = [c for c in chains if not c.determined]
    if bad and not force:
        raise UndeterminedError("; ".join(c.message() for c in bad), path=str(session.path), key="captures",
                                fix=bad[0].what_to_add() + "; or --force (written, marked undetermined)",
                                subjects=tuple(c.pan_tilt for c in bad))
    for c in chains:
        if c.determined and c.imprecise:
            log.warnings.append(f"pan-tilt '{c.pan_tilt}': 1-sigma at the corners of the commanded range "
                                f"{1e3 * c.edge_sigma_m:.1f} mm, {1e3 * c.edge_sigma_rad:.1f} mrad (above "
                                f"{1e3 * EDGE_SIGMA_MAX_M:.0f} mm / {1e3 * EDGE_SIGMA_MAX_RAD:.0f} mrad): captures "
                                f"at wider pan/tilt angles would tighten it")
    for c in bad:
        log.warnings.append(f"UNDETERMINED (written because of --force, do not use its poses away from the captured "
                            f"angles): {c.message()}")
    return chains


# --- 7. result and details -----------------------------------------------------------------------------------------

def chain_covariance(res, ptu: str, reg) -> ChainCovariance:
    """The covariance calibration.yaml keeps for pan-tilt ``ptu``: its chain's 14 free parameters (the joint solve's
    block, right perturbations of the solved factors) and the registration's rigid error about the fiducials'
    centroid (``reg.cov_at_fiducials``). The two are independent here: the joint solve takes the scan targets as
    registered and the registration's error moves them all rigidly afterwards, as for the fixed cameras."""
    from scipy.linalg import block_diag

    from ..solve.covariance import CHAIN_FREE

    names = tuple(CHAIN_COMPONENTS[i] for i in CHAIN_FREE) + REGISTRATION_COMPONENTS
    matrix = block_diag(res.covariance.block(f"chain/{ptu}"), reg.cov_at_fiducials)
    return ChainCovariance(names, matrix, reg.centroid_body)


def calibration_from_solution(robot, reg, problem, res) -> Calibration:
    """The Calibration of a joint solution: fixed cameras and chains of the cameras seen, per-capture poses,
    covariances with the registration's (``reg``, a :class:`lasercal.scan.register.Registration`) uncertainty."""
    cameras = {}
    for name, spec in robot.cameras.items():
        if name not in problem.mounts:
            continue
        stats = res.per_camera.get(name)
        rms = float(stats.rms_px) if stats else None
        if spec.mount == "body":
            est = res.poses[name]
            cov = _with_registration(est.T_body_cam, est.cov, reg)
            cameras[name] = CameraResult(spec.frame, "body", est.T_body_cam, _sigma_dict(np.sqrt(np.diag(cov))), rms,
                                         cov)
        else:
            cameras[name] = CameraResult(spec.frame, spec.mount, None, None, rms)
    chains = {p: res.chains[p] for p in sorted({m for m in problem.mounts.values() if m != "body"})}
    chain_covs = {p: chain_covariance(res, p, reg) for p in chains}
    captures = {}
    for cid, cams in res.captures.items():
        out = {}
        for cam, cp in cams.items():
            if cp.flag is not None:
                continue
            est = cp.own or cp.joint
            cov = _with_registration(est.T_body_cam, est.cov, reg)
            out[cam] = CaptureResult(est.T_body_cam, _sigma_dict(np.sqrt(np.diag(cov))),
                                     float(cp.own_rms_px if cp.own is not None and cp.own_rms_px is not None
                                           else cp.rms_px), int(cp.n_points))
        captures[cid] = out
    return Calibration(robot=robot.name, body_frame=robot.body_frame, generated={}, T_body_scan=reg.T_body_scan,
                       T_body_scan_rms_m=float(reg.rms_m), cameras=cameras, pan_tilts=chains, captures=captures,
                       robot_file=str(robot.path), pan_tilt_cov=chain_covs)


def _scan_details(session, side) -> ScanDetails:
    reg = side.registration
    xyz = {f.id: np.asarray(f.xyz_m, float) for f in session.robot.fiducials}
    return ScanDetails(
        file=str(session.scan_file), points=side.n_points,
        T_body_scan_sigma_at_fiducials=_sigma_dict(reg.sigma_at_fiducials),
        fiducials={fid: FiducialFit(float(reg.residuals_m[fid]), xyz[fid]) for fid in reg.matches},
        unmatched_fiducials=tuple(reg.unmatched_fiducials),
        scanners_body=np.array([transform_points(reg.T_body_scan, T[:3, 3][None])[0] for T in side.scan_poses],
                               float).reshape(-1, 3))


def _camera_details(robot) -> dict[str, CameraDetails]:
    return {n: CameraDetails(c.modality, c.mount, c.intrinsics.width, c.intrinsics.height, c.intrinsics.K,
                             np.asarray(c.intrinsics.dist, float), c.intrinsics.distortion_model)
            for n, c in robot.cameras.items()}


def _image_details(im: _Image, ids, residuals: dict, fit: dict | None, flag=None) -> ImageDetails:
    """One image's entry: its detections (with the targets they were matched to), residuals and joint fit;
    ``flag`` : the joint solve's CaptureFlag when it left the image out (status "flagged", its message the reason)."""
    target_of = {p: ids[t] for p, t in im.pairs} if im.used else {}
    points = im.observation.points if im.observation is not None else ()
    dets = tuple(DetectionDetails(p.uv, p.sigma_px, p.kind, target_of.get(k)) for k, p in enumerate(points))
    fit = fit or {}
    status, reason = ("ok", None) if im.used else ("skipped", im.reason)
    if im.used and flag is not None:
        status, reason = "flagged", flag.message
    return ImageDetails(str(im.path), status, reason, dets, fit.get("reprojected", {}), residuals,
                        fit.get("rms_px"), fit.get("T_body_cam"))


def _joint_fit(robot, res, ids) -> dict:
    """{(capture, camera): reprojected targets inside the image, RMS and pose} at the joint solution."""
    out = {}
    for cid, cams in res.captures.items():
        for cam, cp in cams.items():
            T = cp.joint.T_body_cam
            camera = robot.cameras[cam].intrinsics
            uv = camera.project(transform_points(invert(T), res.targets_body))
            out[(cid, cam)] = {"reprojected": {ids[i]: uv[i].copy() for i in np.flatnonzero(camera.in_image(uv))},
                               "rms_px": float(cp.rms_px) if np.isfinite(cp.rms_px) else None,  # None: flagged
                               "T_body_cam": T}
    return out


def _capture_details(session, images: list[_Image], problem, res, ids) -> dict[str, CaptureDetails]:
    residuals = {}
    for k, o in enumerate(problem.observations):
        residuals.setdefault((o.capture, o.camera), {})[ids[o.target]] = res.residuals_px[k].copy()
    fits = _joint_fit(session.robot, res, ids)
    by_key = {(im.capture, im.camera): im for im in images}
    flags = {(f.capture, f.camera): f for f in res.flags}
    return {cap.id: CaptureDetails(
        pan_tilt={p: (float(a[0]), float(a[1])) for p, a in cap.pan_tilt.items()},
        cameras={cam: _image_details(by_key[(cap.id, cam)], ids, residuals.get((cap.id, cam), {}),
                                     fits.get((cap.id, cam)), flags.get((cap.id, cam))) for cam in cap.images})
        for cap in session.captures}


def _diagnostics(log: _Log, images: list[_Image], targets: BodyTargets, problem, res, factors, degeneracy, loo
                 ) -> Diagnostics:
    """Warnings, skipped images, outliers, the fit's chi2, variance factors, leave-one-out errors, degeneracy, the
    captures the joint solve left out."""
    obs = problem.observations
    return Diagnostics(
        warnings=tuple(log.warnings),
        skipped=tuple(SkippedImage(i.capture, i.camera, i.reason) for i in images if not i.used),
        outliers=tuple(Outlier(obs[i].capture, obs[i].camera, targets.ids[obs[i].target],
                               float(np.hypot(*res.residuals_px[i]))) for i in res.outliers),
        chi2_reduced=float(res.chi2_reduced), variance_factors={c: float(f) for c, f in factors.items()},
        loo_px={targets.ids[p.target]: float(p.rms_px) for p in loo},
        degeneracy=tuple(Degeneracy(w.code, w.subject, w.message) for w in degeneracy),
        flagged_captures=tuple(FlaggedCapture(f.capture, f.camera, f.code, f.message, int(f.n_detections), f.chi2,
                                              f.dof, f.p_value, f.margin_chi2) for f in res.flags))


def _details(session, side, targets: BodyTargets, images, problem, res, diagnostics: Diagnostics
             ) -> CalibrationDetails:
    """The details record: scan side, refined targets, intrinsics, every image, diagnostics, the joint fit."""
    scene = side.scene_targets
    target_details = {targets.ids[i]: TargetDetails(targets.kinds[i], res.targets_body[i].copy(),
                                                    np.sqrt(np.diag(res.targets_cov[i])), int(scene[i].n_points))
                      for i in range(len(targets.ids))}
    joint = JointDetails(len(problem.observations), int(res.n_params), float(res.time_s),
                         {c: CameraFit(float(s.rms_px), float(s.worst_px), int(s.n_points), int(s.n_outliers))
                          for c, s in res.per_camera.items()})
    return CalibrationDetails(str(session.path), str(session.robot.path), _scan_details(session, side),
                              target_details, _camera_details(session.robot),
                              _capture_details(session, images, problem, res, targets.ids), diagnostics, joint)
