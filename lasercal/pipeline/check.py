"""`lasercal check`: the power-up check, from a few captures against an existing calibration.

No full calibration: the targets are taken from the calibration's own record (the refined target positions in the
body frame of its :class:`lasercal.model.details.CalibrationDetails`, ``calibration_details.json`` beside
``calibration.yaml``: the robot is assumed to stand where it was calibrated, in front of the same targets), or, only
when ``use_session_scan`` is asked for, from the session's scan (found and registered through the fiducials, as in
a calibration: seconds more). Each image is observed (:func:`lasercal.pipeline.observe.observe_capture`) only near
where the calibration predicts the targets (tight gates: a drift of a few mrad moves them by pixels), and the
associated points feed :func:`lasercal.solve.powerup.solve_powerup` with the calibrated chain held fixed. Nothing
here prints or parses arguments.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from ..errors import DegenerateError, InputError, LasercalError
from ..geometry.pose import AXES, perturb, rot_y, rot_z
from ..model.details import DETAILS_NAME
from .observe import BodyTargets, ObserveOptions, detector_targets, observe

GATE_RAD = 0.035
"""How far (about 2 deg of pose change) a target may be from its predicted image position."""
TARGET_SIGMA_FLOOR_M = 1e-5
"""Smallest per-axis sigma of a target taken from the calibration record (a zero would make its prior singular)."""
OBSERVE = ObserveOptions(search_rad=GATE_RAD)


@dataclass(frozen=True, eq=False)
class CheckResult:
    """status : "pass" | "drift"; result : PowerupResult; tolerance_m, tolerance_rad;
    beyond : list of "pan_tilts.ptu.pan_offset_rad"-style names beyond tolerance; unresolved : names whose
    sigma is above the tolerance (the check cannot tell); captures : capture -> camera -> status text;
    targets : the BodyTargets detected; problem : the PowerupProblem; warnings; time_s : per stage."""

    status: str
    result: object
    tolerance_m: float
    tolerance_rad: float
    beyond: list
    unresolved: list
    captures: dict
    targets: BodyTargets
    problem: object
    warnings: list = field(default_factory=list)
    time_s: dict = field(default_factory=dict)


def load_check_details(calibration_path):
    """The :class:`~lasercal.model.details.CalibrationDetails` beside ``calibration.yaml`` the check takes its targets
    from. Raises InputError naming the file when it is missing (the fix names --use-session-scan) or invalid."""
    from ..model.details import details_path, load_details

    path = details_path(calibration_path)
    if not path.is_file():
        raise InputError("not found: the check takes the targets from the calibration's details", path=str(path),
                         fix="check against the --out folder of lasercal calibrate (it writes this file beside "
                             "calibration.yaml), or give --use-session-scan (reads and registers the session's "
                             "scan: seconds slower)")
    return load_details(path)


def calibration_targets(details, path=DETAILS_NAME) -> BodyTargets:
    """The refined targets of a calibration's details record (:class:`CalibrationDetails`, read from ``path``)."""
    if not details.targets:
        raise InputError("has no targets", path=str(path), key="targets",
                         fix="re-run lasercal calibrate, or give --use-session-scan")
    ids = tuple(details.targets)
    xyz = np.array([details.targets[i].xyz_body for i in ids], float).reshape(-1, 3)
    cov = np.array([np.diag(np.maximum(details.targets[i].sigma_m, TARGET_SIGMA_FLOOR_M) ** 2) for i in ids])
    return BodyTargets(ids, tuple(details.targets[i].kind for i in ids), xyz, cov, f"calibration record {path}")


def session_targets(session, progress=None) -> BodyTargets:
    """Targets found in the session's own scan and registered to the body frame (slower: reads the scan).
    ``progress(done, total)`` as :func:`lasercal.scan.read.read_scan` calls it (not a message callback)."""
    from .scan_side import register_session

    side = register_session(session, progress)
    targets = side.scene_targets
    return BodyTargets(tuple(t.id for t in targets), tuple(t.kind for t in targets),
                       np.asarray(side.scene_body, float), np.asarray(side.scene_cov_body, float),
                       f"session scan {session.scan_file}")


def power_up_check(session, calibration, details=None, *, tolerance_m: float = 0.002,
                   tolerance_rad: float = 0.001, use_session_scan: bool = False, estimate_fixed: bool = True,
                   details_path=DETAILS_NAME, progress: Callable[[str], None] | None = None
                   ) -> CheckResult:
    """Check ``session`` (a few captures after power-up) against ``calibration``.

    ``details`` : the calibration's :class:`lasercal.model.details.CalibrationDetails` (read from ``details_path``),
    whose refined targets are detected; required unless ``use_session_scan``, which reads and registers the
    session's scan instead (slower). Raises InputError for a mismatched robot or missing details, DegenerateError
    when the captures cannot determine the offsets (the CLI's "could not check", exit 2).
    """
    from ..solve.powerup import PowerupProblem, solve_powerup
    from .picks import read_session_picks

    say = progress or (lambda msg: None)
    read_session_picks(session)
    times = {}
    t0 = time.perf_counter()
    robot = session.robot
    if calibration.robot != robot.name:
        raise InputError(f"the calibration is of robot '{calibration.robot}' but the session's robot is "
                         f"'{robot.name}'", key="--calibration", fix="give the calibration of this robot")
    if use_session_scan:
        say("targets: reading and registering the session's scan (--use-session-scan; slower than the "
            "calibration record)")
        targets = session_targets(session)
    elif details is None:
        raise InputError("no calibration details to take the targets from", path=str(details_path),
                         fix="check against the output folder of lasercal calibrate (it writes the details beside "
                             "calibration.yaml), or give --use-session-scan (reads the session's scan: slower)")
    else:
        targets = calibration_targets(details, details_path)
    times["targets"] = time.perf_counter() - t0
    say(f"targets: {len(targets.ids)} from the {targets.source}")

    t1 = time.perf_counter()
    observations, mounts, angles, captures = _observe(session, calibration, targets, say)
    times["detect"] = time.perf_counter() - t1
    if not observations:
        raise DegenerateError("no target was found near its predicted place in any check image",
                              fix="are the targets in view and warm, and is the robot where it was calibrated? "
                                  "(--use-session-scan if it moved and the session has a new scan)")
    problem = PowerupProblem(cameras={c: robot.cameras[c].intrinsics for c in mounts}, mounts=mounts,
                             T_body_cam={c: calibration.cameras[c].T_body_cam for c, m in mounts.items()
                                         if m == "body"},
                             chains={m: calibration.pan_tilts[m] for m in mounts.values() if m != "body"},
                             angles=angles, targets_body=targets.xyz_body, targets_cov=targets.cov_body,
                             observations=observations, estimate_fixed=estimate_fixed)
    t2 = time.perf_counter()
    res = solve_powerup(problem)
    times["solve"] = time.perf_counter() - t2
    beyond, unresolved = _judge(res, tolerance_m, tolerance_rad)
    warnings = [f"camera '{c}': too few targets per capture (4 needed) for its deviation" for c in mounts
                if c not in res.deviations]
    if unresolved:
        warnings.append("the check cannot resolve " + ", ".join(unresolved) + " to the tolerance (sigma above it); "
                        "take captures that see more targets")
    times["total"] = time.perf_counter() - t0
    return CheckResult("drift" if beyond else "pass", res, tolerance_m, tolerance_rad, beyond, unresolved, captures,
                       targets, problem, warnings, times)


def _observe(session, calibration, targets: BodyTargets, say):
    """Every check image observed from the calibration's prediction: the power-up observations of the points
    associated with targets, the cameras' mounts, the captures' angles, and a status text per image."""
    from ..solve.powerup import PowerupObservation

    robot = session.robot
    detector = detector_targets(session)
    observations, mounts, angles, captures = [], {}, {}, {}
    for cap in session.captures:
        captures[cap.id] = {}
        for cam in cap.images:
            if cam not in calibration.cameras:
                captures[cap.id][cam] = "skipped: not in the calibration"
                continue
            mount = calibration.cameras[cam].mount
            try:
                pan_tilt = cap.pan_tilt[mount] if mount != "body" else (0.0, 0.0)
                obs = observe(cap, robot.cameras[cam], calibration.T_body_cam(cam, *pan_tilt), targets, detector,
                              OBSERVE, pick_sigma_px=session.pick_sigma_px, require_pose=False)
            except (LasercalError, OSError) as exc:
                captures[cap.id][cam] = f"skipped: {exc}"
                continue
            pairs = obs.predicted_pairs()
            observations += [PowerupObservation(cap.id, cam, t, obs.points[p].uv, obs.points[p].cov)
                             for p, t in pairs]
            captures[cap.id][cam] = (f"{len(pairs)} picked targets" if cam in cap.picks
                                     else f"{len(pairs)} targets of {obs.n_predicted} predicted")
            if obs.dropped:
                captures[cap.id][cam] += "; " + "; ".join(obs.dropped)
            for w in obs.warnings:
                say(w)
            for d in obs.dropped:
                say(f"{cap.id}/{cam}: {d}")
            mounts[cam] = mount
            if mount != "body":
                angles.setdefault(cap.id, {})[mount] = tuple(pan_tilt)
            say(f"{cap.id}/{cam}: {len(pairs)} targets found of {obs.n_predicted} predicted")
    return observations, mounts, angles, captures


def _judge(res, tolerance_m: float, tolerance_rad: float) -> tuple[list, list]:
    """Names of the offsets and deviations beyond tolerance, and of those the check cannot resolve."""
    beyond, unresolved = [], []
    for p, off in res.offsets.items():
        sig = np.sqrt(np.diag(res.offsets_cov[p]))
        for k, name in enumerate(("pan_offset_rad", "tilt_offset_rad")):
            key = f"pan_tilts.{p}.{name}"
            if abs(off[k]) > tolerance_rad:
                beyond.append(key)
            if sig[k] > tolerance_rad:
                unresolved.append(key)
    for c, dev in res.deviations.items():
        sig = np.sqrt(np.diag(res.deviations_cov[c]))
        for k, axis in enumerate(AXES):
            tol = tolerance_m if k < 3 else tolerance_rad
            key = f"cameras.{c}.deviation.{axis}"
            # a deviation counts when it is beyond tolerance and resolved (3 sigma): noise alone must not fail a unit
            if abs(dev[k]) > tol and abs(dev[k]) > 3 * sig[k]:
                beyond.append(key)
            if sig[k] > tol:
                unresolved.append(key)
    return beyond, unresolved


def check_dict(check: CheckResult) -> dict:
    """The JSON of FORMATS.md ``lasercal check --json`` plus sigmas and diagnostics."""
    res = check.result

    def axes(v):
        return {k: float(x) for k, x in zip(AXES, v)}

    pts = {}
    for p, off in res.offsets.items():
        s = np.sqrt(np.diag(res.offsets_cov[p]))
        pts[p] = {"pan_offset_rad": float(off[0]), "tilt_offset_rad": float(off[1]),
                  "sigma": {"pan_offset_rad": float(s[0]), "tilt_offset_rad": float(s[1])},
                  "per_capture": {cap: {"pan_offset_rad": float(v[p][0]), "tilt_offset_rad": float(v[p][1])}
                                  for cap, v in res.capture_offsets.items() if p in v}}
    cams = {}
    for c in check.problem.mounts:
        entry = {"mount": check.problem.mounts[c]}
        if c in res.deviations:
            entry["deviation"] = axes(res.deviations[c])
            entry["sigma"] = axes(np.sqrt(np.diag(res.deviations_cov[c])))
        else:
            entry["deviation"] = None
        entry["rms_px"] = res.rms_px.get(c)
        entry["n_points"] = res.n_points.get(c, 0)
        cams[c] = entry
    return {"status": check.status, "pan_tilts": pts, "cameras": cams, "schema_version": 1,
            "tolerance": {"m": check.tolerance_m, "rad": check.tolerance_rad}, "beyond_tolerance": check.beyond,
            "unresolved": check.unresolved, "chi2_reduced": float(res.chi2_reduced),
            "targets_from": check.targets.source, "captures": check.captures, "warnings": check.warnings,
            "time_s": {k: float(v) for k, v in check.time_s.items()},
            "offset_convention": "true = reported + offset, in the calibration's angle scale"}


def corrected_calibration(calibration, check: CheckResult, fold_cameras: bool = False):
    """The calibration with the check folded in.

    Zero offsets: ``T_body_pan @ Rz(pan) @ T_pan_tilt @ Ry(tilt) @ T_tilt_cam`` at ``pan + a``, ``tilt + b`` equals
    the chain with ``T_body_pan' = T_body_pan @ Rz(a)`` and ``T_pan_tilt' = T_pan_tilt @ Ry(b)`` at ``pan``,
    ``tilt``, exactly (rotations about one axis commute), so the corrected chain takes the angles as the unit now
    reports them. ``fold_cameras``: also move the fixed cameras whose deviation is beyond tolerance by that
    deviation. Per-capture poses of the calibration session are kept (they are of that session).
    """
    from ..geometry.pantilt import PanTiltChain

    res = check.result
    chains = dict(calibration.pan_tilts)
    chain_covs = dict(calibration.pan_tilt_cov)
    for p, (a, b) in res.offsets.items():
        ch = chains[p]
        chains[p] = PanTiltChain(ch.T_body_pan @ rot_z(float(a)), ch.T_pan_tilt @ rot_y(float(b)), ch.T_tilt_cam)
        if p in chain_covs:  # the chain's covariance follows its factors (exact: the offsets turn about the axes)
            chain_covs[p] = chain_covs[p].with_zero_offsets(float(a), float(b))
    cameras = dict(calibration.cameras)
    folded = []
    if fold_cameras:
        for c, dev in res.deviations.items():
            cam = cameras[c]
            if cam.mount == "body" and any(k.startswith(f"cameras.{c}.") for k in check.beyond):
                cameras[c] = replace(cam, T_body_cam=perturb(cam.T_body_cam, dev))
                folded.append(c)
    extra = dict(calibration.extra)
    extra["power_up_correction"] = {
        "offsets_rad": {p: {"pan_offset_rad": float(o[0]), "tilt_offset_rad": float(o[1])}
                        for p, o in res.offsets.items()},
        "cameras_moved": folded,
        "note": "offsets folded into the chain: T_body_pan @ Rz(pan_offset), T_pan_tilt @ Ry(tilt_offset)"}
    return replace(calibration, pan_tilts=chains, cameras=cameras, extra=extra, pan_tilt_cov=chain_covs)
