"""`lasercal check`: the power-up check, from a few captures against an existing calibration.

No full calibration: the targets are taken from the calibration's own record (``calibration_details.json`` beside
``calibration.yaml``: the refined target positions in the body frame; the robot is assumed to stand where it was
calibrated, in front of the same targets), or, when that record is missing or ``use_session_scan`` is set, from
the session's scan (found and registered through the fiducials, as in a calibration). Each image is searched for
the targets only near where the calibration predicts them (tight gates: a drift of a few mrad moves them by
pixels), and the detections feed :func:`lasercal.solve.powerup.solve_powerup` with the calibrated chain held
fixed. Nothing here prints or parses arguments.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import DegenerateError, InputError, LasercalError
from ..geometry.pose import AXES, perturb, rot_y, rot_z

GATE_RAD = 0.035
"""How far (about 2 deg of pose change) a target may be from its predicted image position."""
DETAILS_NAME = "calibration_details.json"


@dataclass(frozen=True, eq=False)
class CheckTargets:
    """Targets in the body frame the check detects: ids, kinds, xyz_body (N, 3), cov (N, 3, 3), and where from."""

    ids: list
    kinds: list
    xyz_body: np.ndarray
    cov: np.ndarray
    source: str


@dataclass(frozen=True, eq=False)
class CheckResult:
    """status : "pass" | "drift"; result : PowerupResult; tolerance_m, tolerance_rad;
    beyond : list of "pan_tilts.ptu.pan_offset_rad"-style names beyond tolerance; unresolved : names whose
    sigma is above the tolerance (the check cannot tell); captures : capture -> camera -> status text;
    targets : CheckTargets; problem : the PowerupProblem; warnings; time_s : per stage."""

    status: str
    result: object
    tolerance_m: float
    tolerance_rad: float
    beyond: list
    unresolved: list
    captures: dict
    targets: CheckTargets
    problem: object
    warnings: list = field(default_factory=list)
    time_s: dict = field(default_factory=dict)


def calibration_targets(details: dict, path) -> CheckTargets:
    """The refined targets of a calibration's details record (``targets: {id: {kind, xyz_body, sigma_m}}``)."""
    t = details.get("targets")
    if not isinstance(t, dict) or not t:
        raise InputError("has no targets section", path=str(path), key="targets",
                         fix="re-run lasercal calibrate, or give --use-session-scan")
    ids = list(t)
    try:
        xyz = np.array([t[i]["xyz_body"] for i in ids], float).reshape(-1, 3)
        sig = np.array([t[i].get("sigma_m", [0.001] * 3) for i in ids], float).reshape(-1, 3)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"targets are malformed ({exc})", path=str(path), key="targets",
                         fix="re-run lasercal calibrate") from exc
    cov = np.array([np.diag(np.maximum(s, 1e-5) ** 2) for s in sig])
    return CheckTargets(ids, [t[i].get("kind") for i in ids], xyz, cov, f"calibration record {path}")


def session_targets(session, progress=None) -> CheckTargets:
    """Targets found in the session's own scan and registered to the body frame (slower: reads the scan)."""
    from .scan_side import register_session

    side = register_session(session, progress)
    targets = side.scene_targets
    return CheckTargets([t.id for t in targets], [t.kind for t in targets], np.asarray(side.scene_body, float),
                        np.asarray(side.scene_cov_body, float), f"session scan {session.scan_file}")


def load_details(calibration_path) -> dict | None:
    p = Path(calibration_path).parent / DETAILS_NAME
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def power_up_check(session, calibration, details: dict | None = None, *, tolerance_m: float = 0.002,
                   tolerance_rad: float = 0.001, use_session_scan: bool = False, estimate_fixed: bool = True,
                   details_path=None, progress: Callable[[str], None] | None = None) -> CheckResult:
    """Check ``session`` (a few captures after power-up) against ``calibration``.

    Raises InputError for a mismatched robot, DegenerateError when the captures cannot determine the offsets
    (the CLI's "could not check", exit 2).
    """
    from ..image.detect import detect_targets
    from ..image.load import read_image
    from ..solve.powerup import PowerupObservation, PowerupProblem, solve_powerup
    from .calibrate import expected_targets

    say = progress or (lambda msg: None)
    times = {}
    t0 = time.perf_counter()
    robot = session.robot
    if calibration.robot != robot.name:
        raise InputError(f"the calibration is of robot '{calibration.robot}' but the session's robot is "
                         f"'{robot.name}'", key="--calibration", fix="give the calibration of this robot")
    if details is not None and not use_session_scan:
        targets = calibration_targets(details, details_path or DETAILS_NAME)
    else:
        targets = session_targets(session, progress)
    times["targets"] = time.perf_counter() - t0
    say(f"targets: {len(targets.ids)} from the {targets.source}")
    sizes = {}
    for s in (session.scan_target_specs or (session.scan_targets,)):
        if s.kind != "picked":
            sizes[s.kind] = s.diameter_m or s.size_m
    det_kinds = list(sizes) or ["sphere", "circle", "checkerboard"]
    index = {tid: k for k, tid in enumerate(targets.ids)}

    t1 = time.perf_counter()
    observations, captures, warnings = [], {}, []
    mounts, angles = {}, {}
    for cap in session.captures:
        captures[cap.id] = {}
        for cam, path in cap.images.items():
            if cam not in calibration.cameras:
                captures[cap.id][cam] = "skipped: not in the calibration"
                continue
            spec = robot.cameras[cam]
            camera = spec.intrinsics
            mount = calibration.cameras[cam].mount
            if cam in cap.picks:  # --- picked image points (issue 15): the picks are the observations -------------
                from .picks import picked_observation

                picked = picked_observation(cap, cam, camera, targets.ids, session.pick_sigma_px)
                for ti, uv, cov in picked.rows:
                    observations.append(PowerupObservation(cap.id, cam, ti, uv, cov))
                warnings += [f"{cap.id}/{cam}: pick left out: {i.text()}" for i in picked.issues if i.line]
                captures[cap.id][cam] = f"{len(picked.ids)} picked targets of {picked.n_read} in {picked.path.name}"
                if picked.ids:
                    mounts[cam] = mount
                    if mount != "body":
                        angles.setdefault(cap.id, {})[mount] = tuple(cap.pan_tilt[mount])
                say(f"{cap.id}/{cam}: {captures[cap.id][cam]}")
                continue
            try:
                pan_tilt = cap.pan_tilt[mount] if mount != "body" else (0.0, 0.0)
                T_pred = calibration.T_body_cam(cam, *pan_tilt)
                img = read_image(path)
                if img.shape[:2] != (camera.height, camera.width):
                    raise InputError(f"image is {img.shape[1]}x{img.shape[0]} but the intrinsics say "
                                     f"{camera.width}x{camera.height}", path=str(path),
                                     fix=f"check the image belongs to camera '{cam}'")
                expected = expected_targets(camera, T_pred, targets.xyz_body, targets.kinds, sizes, targets.ids)
                gate = 0.5 * (camera.fx + camera.fy) * GATE_RAD
                dets = detect_targets(img, camera, spec.modality, det_kinds, sizes, expected=expected,
                                      search_radius_px=gate)
            except (LasercalError, OSError) as exc:
                captures[cap.id][cam] = f"skipped: {exc}"
                continue
            n = 0
            for d in dets:
                tid = d.extra.get("target_id")
                cov = np.asarray(d.cov, float)
                if tid not in index or not (np.all(np.isfinite(cov)) and np.all(np.linalg.eigvalsh(cov) > 0)):
                    continue
                observations.append(PowerupObservation(cap.id, cam, index[tid], np.asarray(d.uv, float), cov))
                n += 1
            captures[cap.id][cam] = f"{n} targets of {len(expected)} predicted"
            mounts[cam] = mount
            if mount != "body":
                angles.setdefault(cap.id, {})[mount] = tuple(pan_tilt)
            say(f"{cap.id}/{cam}: {n} targets found of {len(expected)} predicted")
    times["detect"] = time.perf_counter() - t1
    if not observations:
        raise DegenerateError("no target was found near its predicted place in any check image",
                              fix="are the targets in view and warm, and is the robot where it was calibrated? "
                                  "(--use-session-scan if it moved and the session has a new scan)")
    cams = {c: robot.cameras[c].intrinsics for c in mounts}
    problem = PowerupProblem(cameras=cams, mounts=mounts,
                             T_body_cam={c: calibration.cameras[c].T_body_cam for c, m in mounts.items()
                                         if m == "body"},
                             chains={m: calibration.pan_tilts[m] for m in mounts.values() if m != "body"},
                             angles=angles, targets_body=targets.xyz_body, targets_cov=targets.cov,
                             observations=observations, estimate_fixed=estimate_fixed)
    t2 = time.perf_counter()
    res = solve_powerup(problem)
    times["solve"] = time.perf_counter() - t2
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
    for c in mounts:
        if c not in res.deviations:
            warnings.append(f"camera '{c}': too few targets per capture (4 needed) for its deviation")
    if unresolved:
        warnings.append("the check cannot resolve " + ", ".join(unresolved) + " to the tolerance (sigma above it); "
                        "take captures that see more targets")
    times["total"] = time.perf_counter() - t0
    return CheckResult("drift" if beyond else "pass", res, tolerance_m, tolerance_rad, beyond, unresolved, captures,
                       targets, problem, warnings, times)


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
    from ..model.calibration import CameraResult

    res = check.result
    chains = dict(calibration.pan_tilts)
    for p, (a, b) in res.offsets.items():
        ch = chains[p]
        chains[p] = PanTiltChain(ch.T_body_pan @ rot_z(float(a)), ch.T_pan_tilt @ rot_y(float(b)), ch.T_tilt_cam)
    cameras = dict(calibration.cameras)
    folded = []
    if fold_cameras:
        for c, dev in res.deviations.items():
            cam = cameras[c]
            if cam.mount == "body" and any(k.startswith(f"cameras.{c}.") for k in check.beyond):
                cameras[c] = CameraResult(cam.frame, cam.mount, perturb(cam.T_body_cam, dev), cam.sigma, cam.rms_px)
                folded.append(c)
    extra = dict(calibration.extra)
    extra["power_up_correction"] = {
        "offsets_rad": {p: {"pan_offset_rad": float(o[0]), "tilt_offset_rad": float(o[1])}
                        for p, o in res.offsets.items()},
        "cameras_moved": folded,
        "note": "offsets folded into the chain: T_body_pan @ Rz(pan_offset), T_pan_tilt @ Ry(tilt_offset)"}
    return replace(calibration, pan_tilts=chains, cameras=cameras, extra=extra)
