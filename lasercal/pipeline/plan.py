"""`lasercal plan`: the pan-tilt positions to capture and the accuracy they will give, before any image is taken.

The flow: the session's scan side as calibrate does it (targets found in the scan or picked, fiducials, T_body_scan
and its uncertainty) -> the targets in the body frame with their prior covariances, and the scan's points as
occluders -> the robot's cameras at their nominal poses (or a previous calibration's) -> for every candidate pan-tilt
position on a grid: which targets the camera sees and the information of a capture there -> the A- or D-optimal
choice of N positions (:mod:`lasercal.solve.plan`) -> the predicted sigma of every camera, from the joint solver's
own bound on the planned problem, with the registration -> a sigma-against-captures curve, planned and random.

``evaluate=True`` keeps the session's own captures (their positions and which cameras they image) and only
predicts. Nothing here parses arguments or prints: progress goes to a callback.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from ..errors import DegenerateError, InputError

NOMINAL_POSE_SIGMA_RAD = np.radians(2.0)
"""How well the drawings' nominal poses are known when planning (FORMATS.md: within about 5 degrees, i.e. ~2 sigma):
a target that close to the image border at the nominal pose may be out of view in the field."""
CALIBRATED_POSE_SIGMA_RAD = 0.002
"""The same after a calibration (its sigmas are a milliradian or less; 2 mrad covers the unit's repeatability)."""
DEFAULT_CAPTURES = 8
"""Captures planned when --captures is not given (the bundled demo session's count)."""
DEFAULT_STEP_RAD = 0.05
"""Grid step of the candidate positions (about 3 degrees: a fifth of a 320 px thermal camera's 24 degree field)."""
DEFAULT_PAN_RANGE = (-np.pi, np.pi)
DEFAULT_TILT_RANGE = (-0.5, 0.5)
"""Candidate ranges when the user gives none: the whole pan circle, tilt +-29 degrees (a unit's usual span); only the
positions that see enough targets become candidates."""
RANDOM_DRAWS = 12
"""Random plans drawn per capture count for the comparison curve."""


@dataclass(frozen=True)
class PlanJob:
    """What to plan.

    n_captures : positions to choose (None: DEFAULT_CAPTURES); evaluate : keep the session's captures, only predict;
    criterion : "A" or "D"; pan_range, tilt_range : candidate ranges (radians, reported scale); step_rad : grid step;
    calibration : a previous calibration.yaml to plan from (its poses, and a tighter pose_sigma) instead of the
    drawings' nominal; pose_sigma_rad : override of how well the poses are known; netd_k, contrast_k : thermal
    noise and the targets' heating contrast; noise_grey : visible pixel noise; fixed_every : fixed cameras imaged
    in every N-th capture; occlusion : test lines of sight against the scan's points; curve : also predict
    sigma against the number of captures (planned and random) from ``curve_range``; seed : of the random plans.
    """

    n_captures: int | None = None
    evaluate: bool = False
    criterion: str = "A"
    pan_range: tuple | None = None
    tilt_range: tuple | None = None
    step_rad: float = DEFAULT_STEP_RAD
    calibration: object = None
    pose_sigma_rad: float | None = None
    netd_k: float | None = None
    contrast_k: float | None = None
    noise_grey: float | None = None
    fixed_every: int = 1
    occlusion: bool = True
    curve: bool = True
    curve_range: tuple | None = None
    seed: int = 0


@dataclass(frozen=True, eq=False)
class PlanRun:
    """What a plan produced.

    captures : the planned (or the session's) PlanCapture list; prediction : their Prediction; designs : pan-tilt ->
    Design (empty with evaluate); candidates : pan-tilt -> Candidates; targets : PlanTargets; rig : PlanRig;
    registration_sigma (6,) at the fiducials' centroid; curve : {"planned": {n: {camera: sigma (6,)}}, "random":
    {n: {camera: median sigma over the draws (6,)}}}; scan_points_body : (M, 3) a subsample for the picture;
    fiducials_body (F, 3); curve["registration"] : {camera: sigma (6,) of the registration alone};
    log : progress lines; warnings : messages for a person; occluders : the
    Occluders of the scan (None without), to predict further plans of the same scene.
    """

    session: object
    job: PlanJob
    captures: list
    prediction: object
    designs: dict
    candidates: dict
    targets: object
    rig: object
    registration_sigma: np.ndarray
    curve: dict = field(default_factory=dict)
    scan_points_body: np.ndarray | None = None
    fiducials_body: np.ndarray | None = None
    log: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    occluders: object = None


# --- inputs ----------------------------------------------------------------------------------------------------------

def plan_targets(session, side):
    """PlanTargets of the scene (not the fiducials) in the body frame, from the scan side."""
    from ..solve.visibility import PlanTargets

    sizes = {}
    for s in (session.scan_target_specs or (session.scan_targets,)):
        if s.kind != "picked":
            sizes[s.kind] = s.diameter_m or s.size_m
    targets = side.scene_targets
    R = side.registration.T_body_scan[:3, :3]
    normals = np.array([R @ np.asarray(t.normal, float) for t in targets]).reshape(-1, 3)
    return PlanTargets(ids=[t.id for t in targets], kinds=[t.kind for t in targets],
                       size_m=[float(sizes.get(t.kind, 0.0)) for t in targets], centres_body=side.scene_body,
                       cov_body=side.scene_cov_body, normals_body=normals)


def plan_rig(robot, registration=None, calibration=None):
    """PlanRig of ``robot`` at its nominal poses, or at those of a previous ``calibration`` (lasercal.model)."""
    from ..solve.plan import PlanRig, RegistrationPrior
    from .calibrate import ANGLE_SIGMA_RAD

    poses, chains = {}, {}
    for name, spec in robot.cameras.items():
        if spec.mount == "body":
            cal = calibration.cameras.get(name) if calibration is not None else None
            poses[name] = cal.T_body_cam if cal is not None and cal.T_body_cam is not None else spec.nominal_T_body_cam
    for name, ptu in robot.pan_tilts.items():
        chains[name] = (calibration.pan_tilts[name] if calibration is not None and name in calibration.pan_tilts
                        else ptu.nominal)
    reg = None if registration is None else RegistrationPrior(registration.cov_at_fiducials,
                                                              registration.centroid_body)
    return PlanRig(cameras={n: c.intrinsics for n, c in robot.cameras.items()},
                   modality={n: c.modality for n, c in robot.cameras.items()},
                   mounts={n: c.mount for n, c in robot.cameras.items()}, poses=poses, chains=chains,
                   angle_sigma_rad={p: ANGLE_SIGMA_RAD[s.encoders] for p, s in robot.pan_tilts.items()},
                   encoders={p: s.encoders for p, s in robot.pan_tilts.items()}, registration=reg)


def plan_options(job: PlanJob):
    """PlanOptions of a job (pose uncertainty from the nominal or the calibration; the noise conditions)."""
    from ..solve.plan import PlanOptions
    from ..solve.visibility import DetectionNoise, VisibilityOptions

    pose_sigma = job.pose_sigma_rad
    if pose_sigma is None:
        pose_sigma = CALIBRATED_POSE_SIGMA_RAD if job.calibration is not None else NOMINAL_POSE_SIGMA_RAD
    noise = DetectionNoise()
    noise = replace(noise, **{k: v for k, v in (("netd_k", job.netd_k), ("contrast_k", job.contrast_k),
                                                 ("noise_grey", job.noise_grey)) if v is not None})
    return PlanOptions(criterion=job.criterion, visibility=VisibilityOptions(pose_sigma_rad=float(pose_sigma)),
                       noise=noise, fixed_every=job.fixed_every)


def _scan_side(session, note, occlusion: bool):
    """(ScanSide, scan points in the body frame or None)."""
    from ..geometry.pose import transform_points
    from .scan_side import locate_targets, register_session

    note(f"scan {session.scan_file.name}: finding targets")
    scans: list = []
    targets = locate_targets(session, None, scans if occlusion else None)
    side = register_session(session, None, targets)
    reg = side.registration
    note(f"scan: {len(side.scene)} scene targets, fiducials {', '.join(sorted(reg.matches))} matched, RMS "
         f"{reg.rms_m * 1e3:.2f} mm")
    points = transform_points(reg.T_body_scan, scans[0].points) if scans else None
    return side, points


# --- the job ---------------------------------------------------------------------------------------------------------

def plan_session(session, job: PlanJob = PlanJob(), progress: Callable[[str], None] | None = None) -> PlanRun:
    """Plan (or, with ``job.evaluate``, evaluate) the captures of ``session`` (a loaded lasercal.model.Session)."""
    from ..solve.plan import PlanCapture, evaluation_angles, plan_captures, predict
    from ..solve.visibility import Occluders

    say = progress or (lambda msg: None)
    log: list[str] = []

    def note(msg):
        log.append(msg)
        say(msg)

    robot = session.robot
    if job.evaluate and not session.captures:
        raise InputError("has no captures to evaluate", path=str(session.path),
                         fix="drop --evaluate to plan the captures")
    side, points = _scan_side(session, note, job.occlusion)
    targets = plan_targets(session, side)
    if len(targets) < 4:
        raise DegenerateError(f"only {len(targets)} scene targets besides the fiducials in {session.scan_file}",
                              fix="place at least 6 targets 5-10 m in front of the cameras")
    rig = plan_rig(robot, side.registration, job.calibration)
    options = plan_options(job)
    occluders = Occluders(points) if points is not None else None
    warnings = [f"registration: {w}" for w in side.registration.warnings]

    designs, candidates, curve = {}, {}, {}
    if job.evaluate:
        captures = [PlanCapture(c.id, dict(c.pan_tilt), tuple(c.images)) for c in session.captures]
        span = np.array([a for c in captures for a in c.pan_tilt.values()]).reshape(-1, 2)
        at = evaluation_angles(span)[1:]
        note(f"evaluating the session's {len(captures)} captures")
    else:
        n = job.n_captures or DEFAULT_CAPTURES
        if not robot.pan_tilts:
            captures = plan_captures([{}] * n, rig, 1)
            at = []
        else:
            positions, designs, candidates = _choose(rig, targets, options, occluders, job, n, note)
            captures = plan_captures(positions, rig, job.fixed_every)
            cand = next(iter(candidates.values()))
            at = evaluation_angles(cand.positions)[1:]
    prediction = predict(rig, targets, captures, options, occluders, at=at)
    warnings += [w.message for w in prediction.warnings]
    for cam in robot.cameras:
        if cam not in prediction.cameras:
            warnings.append(f"camera {cam!r} sees no target at these captures: it cannot be calibrated")
        elif not prediction.cameras[cam].determined:
            warnings.append(f"camera {cam!r}: these captures do not determine its chain (vary pan and tilt)")
    for cid, cams in prediction.n_seen.items():
        for cam, k in cams.items():
            if rig.mounts[cam] != "body" and k < options.min_targets:
                warnings.append(f"capture {cid}: camera {cam!r} will see {k} targets (< {options.min_targets}): "
                                f"its own PnP may fail")
    if job.curve and candidates and not job.evaluate:
        curve = _curve(rig, targets, options, occluders, candidates, designs, job, note)
    fid = robot.fiducials_xyz_m
    return PlanRun(session, job, captures, prediction, designs, candidates, targets, rig,
                   np.asarray(side.registration.sigma_at_fiducials, float), curve,
                   _subsample(points), fid, log, warnings, occluders)


def _candidates_for(rig, targets, options, occluders, job, ptu, n, others, note):
    from ..solve.plan import candidate_grid, candidate_information

    pan_range = job.pan_range or DEFAULT_PAN_RANGE
    tilt_range = job.tilt_range or DEFAULT_TILT_RANGE
    grid = candidate_grid(pan_range, tilt_range, job.step_rad)
    note(f"pan-tilt {ptu}: {len(grid)} candidate positions ({job.step_rad:.3f} rad grid over pan "
         f"{pan_range[0]:.2f}..{pan_range[1]:.2f}, tilt {tilt_range[0]:.2f}..{tilt_range[1]:.2f} rad)")
    cand = candidate_information(rig, targets, ptu, grid, options, occluders, n_captures=n, others=others,
                                 progress=note)
    note(f"pan-tilt {ptu}: {len(cand.positions)} positions see {options.min_targets} or more targets")
    return cand


def _choose(rig, targets, options, occluders, job, n, note):
    """Design every pan-tilt in turn (the ones before it fixed at their choice)."""
    from ..solve.plan import PlanCapture, design

    positions = [dict() for _ in range(n)]
    designs, candidates = {}, {}
    done: list = []
    for ptu in rig.pan_tilts:
        others = [PlanCapture(f"o{k}", {p: positions[k][p]}, (rig.camera_on(p),)) for p in done for k in range(n)]
        cand = _candidates_for(rig, targets, options, occluders, job, ptu, n, others, note)
        d = design(cand, n, options.criterion, options.solver)
        note(f"pan-tilt {ptu}: {options.criterion}-optimal relaxation {d.solver_status}, bound {d.bound:.4g}; "
             f"rounded {d.rounded:.4g}, after {d.n_exchanges} exchanges {d.objective:.4g} "
             f"({100 * (d.objective / d.bound - 1) if options.criterion == 'A' else d.objective - d.bound:.1f}"
             f"{'%' if options.criterion == 'A' else ''} above the bound)")
        for k, i in enumerate(d.chosen):
            positions[k][ptu] = (float(cand.positions[i, 0]), float(cand.positions[i, 1]))
        designs[ptu], candidates[ptu] = d, cand
        done.append(ptu)
    return positions, designs, candidates


def _curve(rig, targets, options, occluders, candidates, designs, job, note):
    """Predicted sigma (with the registration) against the number of captures: planned by the same design and
    random (the median over RANDOM_DRAWS draws of distinct candidates; a few draws of few captures are nearly
    degenerate), for the picture. One pan-tilt only."""
    from ..solve.plan import design, plan_captures, predict

    ptu, cand = next(iter(candidates.items()))
    K = len(cand.positions)
    n_plan = len(designs[ptu].chosen)
    lo, hi = job.curve_range or (3, min(K, max(2 * n_plan, n_plan + 4)))
    ns = sorted({int(v) for v in np.unique(np.round(np.geomspace(max(lo, 1), max(hi, lo), 8)))} | {n_plan})
    ns = [v for v in ns if 1 <= v <= K]
    rng = np.random.default_rng(job.seed)
    planned, random = {}, {}
    note(f"curve: predicted sigma for {len(ns)} capture counts ({ns[0]}..{ns[-1]}), planned and random")

    def sigmas(positions):
        caps = plan_captures([{ptu: tuple(cand.positions[i])} for i in positions], rig, job.fixed_every)
        try:
            p = predict(rig, targets, caps, options, occluders)
        except DegenerateError:
            return None
        return {c: cp.sigma for c, cp in p.cameras.items()}

    for n in ns:
        chosen = designs[ptu].chosen if n == n_plan else design(cand, n, options.criterion, options.solver).chosen
        s = sigmas(chosen)
        if s is not None:
            planned[n] = s
        draws = [sigmas(rng.choice(K, size=n, replace=False)) for _ in range(RANDOM_DRAWS)]
        draws = [d for d in draws if d is not None]
        if draws:
            random[n] = {c: np.median([d[c] for d in draws if c in d], axis=0) for c in draws[0]}
    reg = {}
    if rig.registration is not None:
        from ..solve.plan import with_registration

        for c in rig.cameras:
            T = rig.T_body_cam(c, {ptu: (0.0, 0.0)})
            reg[c] = np.sqrt(np.diag(with_registration(T, np.zeros((6, 6)), rig.registration)))
    return {"planned": planned, "random": random, "registration": reg}


def _subsample(points, n: int = 20000):
    if points is None or len(points) <= n:
        return points
    idx = np.random.default_rng(0).choice(len(points), size=n, replace=False)
    return points[idx]


# --- the document ----------------------------------------------------------------------------------------------------

def plan_document(run: PlanRun, command: str | None = None) -> dict:
    """The plan as the JSON document of FORMATS.md (``captures``, ``predicted_sigma``) with its details."""
    import datetime as dt

    from .. import __version__
    from ..geometry.pose import deviation_dict

    pred = run.prediction
    robot = run.session.robot
    doc = {
        "generated": {"time": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
                      "lasercal_version": __version__, **({"command": command} if command else {})},
        "session": str(run.session.path), "robot": robot.name, "mode": "evaluate" if run.job.evaluate else "plan",
        "criterion": run.job.criterion,
        "captures": [{"id": c.id, "pan_tilt": {p: {"pan_rad": a[0], "tilt_rad": a[1]} for p, a in c.pan_tilt.items()},
                      "cameras": list(c.cameras), "targets_seen": dict(pred.n_seen.get(c.id, {}))}
                     for c in run.captures],
        "predicted_sigma": {c: deviation_dict(cp.sigma) if cp.determined else None
                            for c, cp in pred.cameras.items()},
        "predicted_sigma_without_registration": {c: deviation_dict(cp.sigma_pixels) if cp.determined else None
                                                 for c, cp in pred.cameras.items()},
        "predicted_sigma_at": {c: [{"pan_rad": a[0], "tilt_rad": a[1], "sigma": deviation_dict(a[2])}
                                   for a in cp.at] for c, cp in pred.cameras.items() if cp.at},
        "registration_sigma_at_fiducials": deviation_dict(run.registration_sigma),
        "design": {p: {"candidates": int(len(run.candidates[p].positions)), "relaxation_status": d.solver_status,
                       "bound": d.bound, "rounded": d.rounded, "objective": d.objective,
                       "exchanges": d.n_exchanges} for p, d in run.designs.items()},
        "assumptions": _assumptions(run),
        "warnings": list(run.warnings),
    }
    if run.curve:
        doc["sigma_against_captures"] = {
            kind: {str(n): {c: deviation_dict(s) for c, s in row.items()} for n, row in run.curve[kind].items()}
            for kind in ("planned", "random")}
        doc["sigma_of_the_registration_alone"] = {c: deviation_dict(s) for c, s in
                                                  run.curve.get("registration", {}).items()}
    return doc


def _assumptions(run: PlanRun) -> dict:
    o = plan_options(run.job)
    return {"poses": "calibration" if run.job.calibration is not None else "nominal",
            "pose_sigma_rad": o.visibility.pose_sigma_rad, "thermal_netd_k": o.noise.netd_k,
            "thermal_contrast_k": o.noise.contrast_k, "visible_noise_grey": o.noise.noise_grey,
            "fixed_camera_every": run.job.fixed_every, "occlusion_by_scan": run.job.occlusion,
            "angle_sigma_rad": dict(run.rig.angle_sigma_rad)}
