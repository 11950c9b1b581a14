"""`lasercal calibrate`: one calibration, from a session folder to a Calibration and its details.

The flow (ARCHITECTURE.md): scan side (detect or picked targets, fiducials by distance pattern, T_body_scan) ->
for each capture and camera: read the image, predict the targets from the nominal pose, detect them, match and
solve the pose (PnP) -> the joint least squares over all captures (fixed cameras, pan-tilt chains, per-capture
angles, targets as parameters with their scan priors) -> covariances (pixel noise, scan noise and the
registration's own uncertainty) -> a :class:`lasercal.model.Calibration` plus a details record for the log and
the report. Nothing here parses arguments or prints: progress goes to a callback.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..errors import DegenerateError, InputError, LasercalError
from ..geometry.pose import invert, pose_dict, rot_y, rot_z, skew, transform_points
from ..geometry.pantilt import PanTiltChain
from ..model.calibration import Calibration, CameraResult, CaptureResult

ANGLE_SIGMA_RAD = {True: 0.0005, False: 0.002}
"""Prior sigma of the reached pan/tilt angle around the session's value: with encoders the reading is good to about
0.5 mrad; without pose return the commanded angle is only good to the unit's repeatability (a loose 2 mrad: the
images decide)."""

NOMINAL_SEARCH_DEG = 7.0
"""How far (as an angle) a target may lie from its prediction from the drawings' nominal pose."""
SOLVED_SEARCH_DEG = 1.5
"""The same, once the chain is solved (its error at a capture is the unit's per-move repeatability, mrad)."""
MIN_MATCHES = 5
"""Fewest detections for a capture's own PnP matching."""
MIN_PREDICTED = 3
"""Fewest detections associated with predicted targets for a capture to enter the joint fit without its own PnP
(a pan-tilt capture with 3 targets still constrains the chain)."""


@dataclass
class CalibrationRun:
    """What a calibration produced: the result, its details (calibration_details.json) and a log."""

    calibration: Calibration
    details: dict
    log: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    problem: object = None
    """the JointProblem that was solved (for benchmarks: the Cramer-Rao bound is evaluated on it)"""
    result: object = None
    """its JointResult"""
    side: object = None
    """the ScanSide (targets, registration)"""

    def pose_sigma(self, camera: str, pan_rad: float = 0.0, tilt_rad: float = 0.0):
        """``(T_body_cam, sigma (6,))`` of a camera, a pan-tilt camera at the given angles, with the registration's
        uncertainty included (x y z in m, roll pitch yaw in rad)."""
        T, cov = self.result.pose_cov(camera, pan_rad, tilt_rad)
        return T, np.sqrt(np.diag(_with_registration(T, cov, self.side.registration)))


def _sigma_dict(sig) -> dict:
    from ..geometry.pose import deviation_dict

    return deviation_dict(np.asarray(sig, float))


def _registration_jacobian(T_body_cam: np.ndarray, centroid_body: np.ndarray) -> np.ndarray:
    """d(camera pose deviation) / d(registration deviation at the fiducials' centroid).

    An error of the registration moves every scan target rigidly, by a small rotation ``w`` about the centroid c
    and a shift ``v``; the best camera pose moves with them: translation ``v + w x (t_cam - c)``, rotation ``w``.
    """
    A = np.eye(6)
    A[:3, 3:] = -skew(T_body_cam[:3, 3] - centroid_body)
    return A


def _with_registration(T_body_cam, cov6, reg) -> np.ndarray:
    A = _registration_jacobian(T_body_cam, reg.centroid_body)
    return cov6 + A @ reg.cov_at_fiducials @ A.T


def _initial_chain(nominal: PanTiltChain, poses: list[tuple[np.ndarray, float, float]]) -> PanTiltChain:
    """Start the chain from the nominal inner factors and a T_body_pan that best explains the per-capture PnP poses
    (the drawings' error mostly sits in where the unit is bolted on)."""
    if not poses:
        return nominal
    from ..geometry.pose import mean_pose

    cands = [T_body_cam @ invert(rot_z(pan) @ nominal.T_pan_tilt @ rot_y(tilt) @ nominal.T_tilt_cam)
             for T_body_cam, pan, tilt in poses]
    return PanTiltChain(mean_pose(cands), nominal.T_pan_tilt, nominal.T_tilt_cam)


def _valid_detection(d) -> bool:
    """A finite centre with a symmetric positive definite covariance (a fit that did not converge cleanly can
    return a degenerate one: such a detection is dropped, not trusted)."""
    cov = np.asarray(d.cov, float)
    if not (np.all(np.isfinite(d.uv)) and np.all(np.isfinite(cov)) and np.allclose(cov, cov.T, atol=1e-12)):
        return False
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        return False
    return True


def expected_targets(camera, T_body_cam, targets_body, kinds, sizes, ids):
    """Predicted image positions and radii of the targets in front of the camera (for the detector)."""
    from ..image.detect import ExpectedTarget

    T_cam_body = invert(T_body_cam)
    p = transform_points(T_cam_body, targets_body)
    uv = camera.project(p)
    margin = -0.1 * max(camera.width, camera.height)  # predictions a little outside may still be inside
    inside = camera.in_image(uv, margin)
    out = []
    for i in np.flatnonzero(inside & (p[:, 2] > 0.5)):
        kind = kinds[i] if kinds[i] in sizes else None
        size = sizes.get(kinds[i], 0.145)
        radius = camera.fx * (size / 2) / p[i, 2]
        out.append(ExpectedTarget(uv=uv[i], radius_px=float(radius), kind=kind, target_id=ids[i]))
    return out


def _solve_staged(problem, verified, note):
    """Solve in two stages when some images entered on the predictions alone: first the images whose matches a
    PnP of their own verified (a reliable set), then everything, started from that solution, so the outlier test
    of the predicted associations runs against a good model instead of the drawings' nominal."""
    from dataclasses import replace as dc_replace

    from ..solve.joint import JointOptions, JointState, solve_joint

    obs = list(problem.observations)
    keep = [i for i, v in enumerate(verified) if v]
    if len(keep) == len(obs) or not keep:
        return solve_joint(problem)
    cams_a = {obs[i].camera for i in keep}
    caps_a = [c for c in problem.captures if any(obs[i].capture == c for i in keep)]
    if cams_a != set(problem.mounts):
        return solve_joint(problem)
    sub = dc_replace(problem, observations=[obs[i] for i in keep], captures=caps_a,
                     angles={c: problem.angles[c] for c in caps_a if c in problem.angles},
                     epipolar=[(keep.index(a), keep.index(b)) for a, b in problem.epipolar
                               if a in keep and b in keep])
    try:
        first = solve_joint(sub, options=JointOptions(own_estimates=False))
    except LasercalError:
        return solve_joint(problem)
    angles = {c: dict(problem.angles.get(c, {})) for c in problem.captures}
    for c, a in first.state.angles.items():
        angles[c].update(a)
    start = JointState(poses=dict(first.state.poses), chains=dict(first.state.chains), angles=angles,
                       targets_body=first.state.targets_body)
    note(f"joint, stage 1: {len(keep)} detections of PnP-verified images, chi2/dof {first.chi2_reduced:.2f}; "
         f"stage 2 adds {len(obs) - len(keep)} predicted associations")
    return solve_joint(problem, start=start)


def _variance_factors(problem, res, note):
    """A posteriori variance factor per camera (variance component estimation): when a camera's whitened residuals
    show its detection covariances are optimistic (chi2 per degree of freedom > 1.2), they are scaled up by that
    factor and the problem is solved again; they are never scaled down. Returns (result, problem, factors)."""
    from dataclasses import replace as dc_replace

    from ..solve.joint import Observation, solve_joint

    obs = list(problem.observations)
    redundancy = max(1.0 - res.n_params / max(res.n_residuals, 1), 0.1)
    factors = {}
    for cam in problem.mounts:
        sel = [i for i, o in enumerate(obs) if o.camera == cam and res.inliers[i]]
        if len(sel) < 8:
            continue
        f = float(np.sum(res.normalised[sel] ** 2) / (2 * len(sel) * redundancy))
        if f > 1.2:
            factors[cam] = f
    if not factors:
        return res, problem, {}
    note("detection covariances scaled by the residuals (variance factor): "
         + ", ".join(f"{c} x{f:.2f}" for c, f in factors.items()))
    scaled = [Observation(o.capture, o.camera, o.target, o.uv, o.cov * factors.get(o.camera, 1.0)) for o in obs]
    problem = dc_replace(problem, observations=scaled)
    return solve_joint(problem, start=res.state), problem, factors


def calibrate(session, progress: Callable[[str], None] | None = None) -> CalibrationRun:
    """Calibrate every camera of ``session`` (a loaded :class:`lasercal.model.Session`).

    Raises InputError / DegenerateError when nothing can be solved; captures or cameras that fail are skipped and
    listed in the details.
    """
    from ..image.detect import detect_targets
    from ..image.load import read_image
    from ..solve.correspond import MatchOptions, match_detections
    from ..solve.joint import JointProblem, Observation, solve_joint
    from .scan_side import register_session

    say = progress or (lambda msg: None)
    robot = session.robot
    log: list[str] = []
    warnings: list[str] = []

    def note(msg):
        log.append(msg)
        say(msg)

    # --- scan side -----------------------------------------------------------------------------------------------
    note(f"scan {session.scan_file.name}: finding targets")
    side = register_session(session)
    reg = side.registration
    note(f"scan: {len(side.targets)} targets, fiducials {', '.join(sorted(reg.matches))} matched, "
         f"RMS {reg.rms_m * 1e3:.2f} mm" + (f", unmatched {', '.join(reg.unmatched_fiducials)}"
                                            if reg.unmatched_fiducials else ""))
    warnings += [f"registration: {w}" for w in reg.warnings]
    targets = side.scene_targets
    if len(targets) < 4:
        raise DegenerateError(f"only {len(targets)} scene targets besides the fiducials in {session.scan_file}",
                              fix="place at least 6 targets 5-10 m in front of the cameras")
    tb = side.scene_body
    tcov = side.scene_cov_body
    ids = [t.id for t in targets]
    kinds = [t.kind for t in targets]
    spec_sizes = {}
    for s in (session.scan_target_specs or (session.scan_targets,)):
        if s.kind != "picked":
            spec_sizes[s.kind] = s.diameter_m or s.size_m
    det_kinds = list(spec_sizes) or ["sphere", "circle", "checkerboard"]
    target_kinds = None if any(k == "picked" for k in kinds) else kinds

    # --- per capture: detect, match, PnP ------------------------------------------------------------------------
    observations: list = []
    verified: list = []  # per observation: from an image whose matches a PnP of its own verified
    per_capture_details: dict = {}
    pnp_poses: dict = {name: [] for name in robot.cameras}
    skipped = []
    for cap in session.captures:
        cd = {"pan_tilt": {p: list(a) for p, a in cap.pan_tilt.items()}, "cameras": {}}
        per_capture_details[cap.id] = cd
        for cam_name, path in cap.images.items():
            spec = robot.cameras[cam_name]
            camera = spec.intrinsics
            entry = {"image": str(path), "status": "skipped", "reason": None, "detections": [], "reprojected": {},
                     "residuals_px": {}, "rms_px": None, "T_body_cam": None}
            cd["cameras"][cam_name] = entry
            try:
                if spec.mount == "body":
                    T_nom = spec.nominal_T_body_cam
                else:
                    pan, tilt = cap.pan_tilt[spec.mount]
                    T_nom = robot.pan_tilts[spec.mount].nominal.T_body_cam(pan, tilt)
                img = read_image(path)
                if img.shape[:2] != (camera.height, camera.width):
                    raise InputError(f"image is {img.shape[1]}x{img.shape[0]} but the intrinsics say "
                                     f"{camera.width}x{camera.height}", path=str(path),
                                     fix=f"check the image belongs to camera '{cam_name}'")
                expected = expected_targets(camera, T_nom, tb, kinds, spec_sizes, ids)
                # the drawings' nominal is good to about 5 deg (FORMATS.md); on a pan-tilt the chain's factors add
                gate = 0.5 * (camera.fx + camera.fy) * np.radians(NOMINAL_SEARCH_DEG)
                dets = [d for d in detect_targets(img, camera, spec.modality, det_kinds, spec_sizes,
                                                  expected=expected, search_radius_px=gate)
                        if d.usable and _valid_detection(d)]
                if len(dets) < MIN_MATCHES:
                    # the predictions may be further off than the gate: look at the whole image
                    blind = [d for d in detect_targets(img, camera, spec.modality, det_kinds, spec_sizes)
                             if d.usable and _valid_detection(d)]
                    if len(blind) > len(dets):
                        note(f"{cap.id}/{cam_name}: {len(dets)} found near the predictions, {len(blind)} in the "
                             f"whole image: matching those")
                        dets = blind
                entry["detections"] = [{"uv": [float(v) for v in d.uv], "sigma_px": [float(v) for v in d.sigma_px],
                                        "kind": d.kind, "target": None} for d in dets]
                if len(dets) < MIN_PREDICTED:
                    raise DegenerateError(f"{len(dets)} targets detected",
                                          fix=f"fewer than {MIN_PREDICTED} cannot be matched; are the targets in "
                                              f"view and warm?")
                match = None
                if len(dets) >= MIN_MATCHES:
                    try:
                        match = match_detections(np.array([d.uv for d in dets]), tb, camera, T_nom,
                                                 uv_cov=np.array([d.cov for d in dets]),
                                                 detection_kinds=[d.kind for d in dets], target_kinds=target_kinds,
                                                 target_ids=ids, points_cov=tcov,
                                                 options=MatchOptions(min_matches=MIN_MATCHES))
                    except DegenerateError as exc:
                        note(f"{cap.id}/{cam_name}: PnP matching failed ({exc}); using the predictions")
            except (LasercalError, OSError) as exc:
                entry["reason"] = str(exc)
                skipped.append((cap.id, cam_name, str(exc)))
                note(f"{cap.id}/{cam_name}: skipped: {exc}")
                continue
            if match is not None:
                if match.ambiguous:
                    warnings += [f"{cap.id}/{cam_name}: ambiguous: {m}" for m in match.ambiguous]
                pairs_found = list(match.pairs)
                how = f"{match.method}, PnP RMS {match.pnp.rms_px:.3f} px"
                pan_tilt = cap.pan_tilt.get(spec.mount) if spec.mount != "body" else None
                pnp_poses[cam_name].append((match.T_body_cam, *(pan_tilt or (0.0, 0.0))))
            else:
                # Too few for a PnP of its own: the detector's association with the predictions (after its consensus
                # correction of the nominal's error) is used; the joint fit verifies it (outliers are rejected).
                index = {tid: k for k, tid in enumerate(ids)}
                pairs_found = [(di, index[d.extra["target_id"]]) for di, d in enumerate(dets)
                               if d.extra.get("target_id") in index]
                if len({t for _, t in pairs_found}) != len(pairs_found) or len(pairs_found) < MIN_PREDICTED:
                    reason = f"{len(pairs_found)} detections associated with predicted targets"
                    entry["reason"] = reason
                    skipped.append((cap.id, cam_name, reason))
                    note(f"{cap.id}/{cam_name}: skipped: {reason}")
                    continue
                how = "predicted (verified in the joint fit)"
            for di, ti in pairs_found:
                entry["detections"][di]["target"] = ids[ti]
                observations.append(Observation(cap.id, cam_name, ti, dets[di].uv, dets[di].cov))
                verified.append(match is not None)
            entry["status"] = "ok"
            note(f"{cap.id}/{cam_name}: {len(dets)} detected, {len(pairs_found)} matched ({how})")

    cams_seen = {o.camera for o in observations}
    for name in robot.cameras:
        if name not in cams_seen:
            warnings.append(f"camera '{name}': no capture could be matched; it is left out of the result")
    if not cams_seen:
        raise DegenerateError("no capture of any camera could be matched to the scan targets",
                              fix="check the images, the intrinsics and the nominal poses in the robot file "
                                  "(lasercal validate SESSION)")

    # --- joint refinement ----------------------------------------------------------------------------------------
    mounts = {c: robot.cameras[c].mount for c in cams_seen}
    initial = {}
    for c in cams_seen:
        if mounts[c] == "body":
            from ..geometry.pose import mean_pose

            initial[c] = mean_pose([p[0] for p in pnp_poses[c]])  # one fixed camera: its PnP poses agree
        else:
            initial[mounts[c]] = _initial_chain(robot.pan_tilts[mounts[c]].nominal, pnp_poses[c])
    caps_used = [c.id for c in session.captures if any(o.capture == c.id for o in observations)]
    angles = {c.id: {p: tuple(a) for p, a in c.pan_tilt.items() if p in mounts.values()} for c in session.captures
              if c.id in caps_used}
    ptus = sorted({m for m in mounts.values() if m != "body"})
    encoders = {p: robot.pan_tilts[p].encoders for p in ptus}
    pairs = []
    by_key = {}
    for i, o in enumerate(observations):
        by_key.setdefault((o.capture, o.target), []).append(i)
    for idx in by_key.values():
        cams = {observations[i].camera: i for i in idx}
        th = [i for c, i in cams.items() if robot.cameras[c].modality == "thermal"]
        vi = [i for c, i in cams.items() if robot.cameras[c].modality == "visible"]
        if th and vi:
            pairs.append((th[0], vi[0]))
    problem = JointProblem(cameras={c: robot.cameras[c].intrinsics for c in cams_seen}, mounts=mounts,
                           targets_body=tb, targets_cov=tcov, captures=caps_used, angles=angles, encoders=encoders,
                           angle_sigma_rad={p: ANGLE_SIGMA_RAD[encoders[p]] for p in ptus},
                           observations=observations, epipolar=pairs, initial=initial)
    note(f"joint refinement: {len(observations)} detections in {len(caps_used)} captures, "
         f"{len(pairs)} thermal-visible pairs")
    res = _solve_staged(problem, verified, note)
    # second pass: pan-tilt images skipped on the drawings' predictions, predicted again from the solved chain
    retry = [(c, cam) for c, cam, why in skipped if robot.cameras[cam].mount != "body"
             and ("detected" in why or "associated" in why)]
    added = []
    for cid, cam in retry:
        cap = session.capture(cid)
        spec = robot.cameras[cam]
        camera = spec.intrinsics
        pan, tilt = cap.pan_tilt[spec.mount]
        T_pred = res.T_body_cam(cam, pan, tilt)
        img = read_image(cap.images[cam])
        expected = expected_targets(camera, T_pred, res.targets_body, kinds, spec_sizes, ids)
        gate = 0.5 * (camera.fx + camera.fy) * np.radians(SOLVED_SEARCH_DEG)
        dets = [d for d in detect_targets(img, camera, spec.modality, det_kinds, spec_sizes, expected=expected,
                                          search_radius_px=gate) if d.usable and _valid_detection(d)]
        index = {tid: k for k, tid in enumerate(ids)}
        pairs_found = [(di, index[d.extra["target_id"]]) for di, d in enumerate(dets)
                       if d.extra.get("target_id") in index]
        if len(pairs_found) < MIN_PREDICTED or len({t for _, t in pairs_found}) != len(pairs_found):
            continue
        entry = per_capture_details[cid]["cameras"][cam]
        entry.update(status="ok", reason=None, detections=[
            {"uv": [float(v) for v in d.uv], "sigma_px": [float(v) for v in d.sigma_px], "kind": d.kind,
             "target": None} for d in dets])
        for di, ti in pairs_found:
            entry["detections"][di]["target"] = ids[ti]
            added.append(Observation(cid, cam, ti, dets[di].uv, dets[di].cov))
        skipped[:] = [s for s in skipped if (s[0], s[1]) != (cid, cam)]
        note(f"{cid}/{cam}: second pass from the solved chain: {len(pairs_found)} matched")
    if added:
        from dataclasses import replace as dc_replace

        from ..solve.joint import JointState

        observations = observations + added
        caps_used = [c.id for c in session.captures if any(o.capture == c.id for o in observations)]
        angles = {c.id: {p: tuple(a) for p, a in c.pan_tilt.items() if p in mounts.values()}
                  for c in session.captures if c.id in caps_used}
        problem = dc_replace(problem, observations=observations, captures=caps_used, angles=angles)
        start_angles = {c: dict(angles.get(c, {})) for c in caps_used}
        for c, a in res.state.angles.items():
            start_angles.setdefault(c, {}).update(a)
        start = JointState(poses=dict(res.state.poses), chains=dict(res.state.chains), angles=start_angles,
                           targets_body=res.state.targets_body)
        res = solve_joint(problem, start=start)
    res, problem, factors = _variance_factors(problem, res, note)
    note(f"joint: chi2/dof {res.chi2_reduced:.2f}, {len(res.outliers)} outliers, {res.time_s:.2f} s")
    # captures the joint solve left out (ambiguous, no supporting detection, or failing the leave-one-capture-out
    # test; issue 18): reported with the reason, kept out of the result's captures
    for f in res.flags:
        note(f"{f.capture}/{f.camera}: left out ({f.code})")
        per_capture_details[f.capture]["cameras"][f.camera].update(status="flagged", reason=f.message)
    warnings += [f.message for f in res.flags]
    from ..solve.diagnostics import check_degeneracy, leave_one_target_out

    degeneracy = check_degeneracy(problem, res.state, res.inliers)
    warnings += [w.message for w in degeneracy]
    try:
        loo = leave_one_target_out(problem, res)
    except LasercalError as exc:
        loo = []
        warnings.append(f"leave-one-target-out cross-validation not possible: {exc}")

    # --- result ---------------------------------------------------------------------------------------------------
    cameras = {}
    cov_extra = {}
    for name, spec in robot.cameras.items():
        stats = res.per_camera.get(name)
        rms = float(stats.rms_px) if stats else None
        if name not in cams_seen:
            continue
        if spec.mount == "body":
            est = res.poses[name]
            cov = _with_registration(est.T_body_cam, est.cov, reg)
            cameras[name] = CameraResult(spec.frame, "body", est.T_body_cam, _sigma_dict(np.sqrt(np.diag(cov))), rms)
            cov_extra[name] = cov.tolist()
        else:
            cameras[name] = CameraResult(spec.frame, spec.mount, None, None, rms)
    chains = {p: res.chains[p] for p in ptus}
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
    extra = {"robot_file": str(robot.path), "covariance": {"order": "x y z rotX rotY rotZ (REP 103), body axes",
                                                           **cov_extra}}
    cal = Calibration(robot=robot.name, body_frame=robot.body_frame, generated={}, T_body_scan=reg.T_body_scan,
                      T_body_scan_rms_m=float(reg.rms_m), cameras=cameras, pan_tilts=chains, captures=captures,
                      extra=extra)

    # --- details for the log and the report -------------------------------------------------------------------
    for k, o in enumerate(observations):
        entry = per_capture_details[o.capture]["cameras"][o.camera]
        du = res.residuals_px[k]
        entry["residuals_px"][ids[o.target]] = [float(du[0]), float(du[1])]
    for cid, cams in res.captures.items():
        for cam, cp in cams.items():
            entry = per_capture_details[cid]["cameras"][cam]
            T = cp.joint.T_body_cam
            uv = robot.cameras[cam].intrinsics.project(transform_points(invert(T), res.targets_body))
            inside = robot.cameras[cam].intrinsics.in_image(uv)
            entry["reprojected"] = {ids[i]: [float(uv[i, 0]), float(uv[i, 1])] for i in np.flatnonzero(inside)}
            entry["rms_px"] = float(cp.rms_px)
            entry["T_body_cam"] = pose_dict(T)
    scanners = [transform_points(reg.T_body_scan, T[:3, 3][None])[0].tolist() for T in side.scan_poses]
    details = {
        "schema_version": 1, "session": str(session.path), "robot_file": str(robot.path),
        "scan": {"file": str(session.scan_file), "points": side.n_points,
                 "T_body_scan_sigma_at_fiducials": _sigma_dict(reg.sigma_at_fiducials),
                 "fiducials": {fid: {"residual_m": float(reg.residuals_m[fid]),
                                     "xyz_body": [float(v) for v in robot.fiducials[[f.id for f in
                                                                                      robot.fiducials].index(fid)]
                                                  .xyz_m]}
                               for fid in reg.matches},
                 "unmatched_fiducials": list(reg.unmatched_fiducials), "scanners_body": scanners},
        "targets": {ids[i]: {"kind": kinds[i], "xyz_body": [float(v) for v in res.targets_body[i]],
                             "sigma_m": [float(v) for v in np.sqrt(np.diag(res.targets_cov[i]))],
                             "n_points": int(targets[i].n_points)} for i in range(len(targets))},
        "cameras": {n: {"modality": c.modality, "mount": c.mount, "width": c.intrinsics.width,
                        "height": c.intrinsics.height, "K": [float(v) for v in c.intrinsics.K.ravel()],
                        "dist": [float(v) for v in c.intrinsics.dist],
                        "distortion_model": c.intrinsics.distortion_model} for n, c in robot.cameras.items()},
        "captures": per_capture_details,
        "diagnostics": {"warnings": warnings, "skipped": [{"capture": a, "camera": b, "reason": c}
                                                          for a, b, c in skipped],
                        "outliers": [{"capture": observations[i].capture, "camera": observations[i].camera,
                                      "target": ids[observations[i].target],
                                      "residual_px": float(np.hypot(*res.residuals_px[i]))} for i in res.outliers],
                        "chi2_reduced": float(res.chi2_reduced),
                        "variance_factors": {c: float(f) for c, f in factors.items()},
                        "flagged_captures": [dataclasses.asdict(f) for f in res.flags],
                        "loo_px": {ids[p.target]: float(p.rms_px) for p in loo},
                        "degeneracy": [{"code": w.code, "subject": w.subject, "message": w.message}
                                       for w in degeneracy]},
        "joint": {"n_observations": len(observations), "n_params": int(res.n_params), "time_s": float(res.time_s),
                  "per_camera": {c: {"rms_px": float(s.rms_px), "worst_px": float(s.worst_px),
                                     "n_points": int(s.n_points), "n_outliers": int(s.n_outliers)}
                                 for c, s in res.per_camera.items()}},
    }
    return CalibrationRun(cal, details, log, warnings, problem, res, side)
