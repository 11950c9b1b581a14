"""`lasercal repeatability`: how well one camera returns to the same pose (ROAZ II Tests 1 and 2).

The session's captures are calibrated as usual (:func:`lasercal.pipeline.calibrate.calibrate`); each capture's OWN
pose estimate of the camera (its detections alone, targets fixed at their refined positions) is compared with the
other captures at the same commanded pan-tilt position (a fixed camera: all captures), and with the given
calibration's pose at that capture's angles. The covariance of each own estimate from the detection noise alone
(``CapturePose.own_cov_pixels``) says how much of the spread the estimation explains; the rest is the mechanism.
Nothing here prints or parses arguments.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..errors import DegenerateError, InputError
from ..geometry.pose import AXES
from ..solve.repeatability import GroupStats, group_by_angles, group_stats


@dataclass(frozen=True, eq=False)
class RepeatabilityResult:
    """camera, mount : what was measured; groups : one GroupStats per commanded position;
    skipped : (capture, reason) of captures without an own estimate; tolerance_source : "command line",
    "robot file" or None; run : the CalibrationRun of the session (its log and warnings)."""

    camera: str
    mount: str
    groups: list[GroupStats]
    skipped: list = field(default_factory=list)
    tolerance_source: str | None = None
    run: object = None

    @property
    def passed(self) -> bool | None:
        """All axes of all groups within tolerance (None without a tolerance)."""
        if any(g.passed is None for g in self.groups):
            return None
        return bool(all(g.passed.all() for g in self.groups))


def resolve_tolerance(robot, tolerance_m: float | None, tolerance_rad: float | None):
    """(6,) per-axis tolerance and where it came from: the command line wins axis by axis over the robot file's
    ``repeatability_tolerance``; (None, None) when neither gives one."""
    rt = robot.repeatability_tolerance
    if rt is None and tolerance_m is None and tolerance_rad is None:
        return None, None
    tol = np.array([rt[k] if rt else np.nan for k in AXES])
    if tolerance_m is not None:
        tol[:3] = tolerance_m
    if tolerance_rad is not None:
        tol[3:] = tolerance_rad
    if np.isnan(tol).any():
        raise InputError("a tolerance is given for only some axes and the robot file has no repeatability_tolerance",
                         path=str(robot.path), key="repeatability_tolerance",
                         fix="give both --tolerance-m and --tolerance-rad, or add repeatability_tolerance to the "
                             "robot file")
    src = "command line" if rt is None else ("robot file" if tolerance_m is None and tolerance_rad is None
                                             else "command line and robot file")
    return tol, src


def repeatability(session, calibration, camera: str, tolerance=None, tolerance_source: str | None = None,
                  progress: Callable[[str], None] | None = None, run=None) -> RepeatabilityResult:
    """Repeatability of ``camera`` over the captures of ``session`` (a loaded Session) against ``calibration``.

    ``tolerance`` : (6,) per-axis allowed standard deviation or None. ``run`` : an existing CalibrationRun of the
    session (else :func:`calibrate` is run). Raises InputError for a camera the session or calibration lacks,
    DegenerateError when no group has two captures with an own estimate.
    """
    from .calibrate import calibrate

    robot = session.robot
    if camera not in robot.cameras:
        raise InputError(f"robot '{robot.name}' has no camera '{camera}'", path=str(robot.path), key="--camera",
                         fix=f"use one of: {', '.join(robot.cameras)}")
    if camera not in calibration.cameras:
        raise InputError(f"the calibration has no camera '{camera}'", key="--camera",
                         fix=f"use one of: {', '.join(calibration.cameras)}")
    if calibration.robot != robot.name:
        raise InputError(f"the calibration is of robot '{calibration.robot}' but the session's robot is "
                         f"'{robot.name}'", key="--calibration", fix="give the calibration of this robot")
    mount = robot.cameras[camera].mount
    if mount != "body" and mount not in calibration.pan_tilts:
        raise InputError(f"the calibration has no pan-tilt '{mount}' for camera '{camera}'", key="--calibration",
                         fix="re-run lasercal calibrate with captures of this camera")
    caps = [c for c in session.captures if camera in c.images]
    if not caps:
        raise InputError(f"no capture of the session images camera '{camera}'", path=str(session.path),
                         fix="choose a camera the session has images of")
    _require_a_repeated_position(session, caps, camera, mount)
    if run is None:
        # only each capture's own pose is used, never the chain: a session repeated at one or two positions does
        # not determine the chain and must not be refused for it
        run = calibrate(session, progress, force=True)
    skipped, own = [], {}
    for cap in caps:
        cp = (run.result.captures.get(cap.id) or {}).get(camera)
        if cp is None:
            skipped.append((cap.id, "not matched (see the calibration log)"))
        elif cp.flag is not None:
            skipped.append((cap.id, f"left out of the calibration ({cp.flag.code}): {cp.flag.message}"))
        elif cp.own is None or cp.own_cov_pixels is None:
            skipped.append((cap.id, f"{cp.n_points} inlier detections; an own pose needs 4"))
        else:
            own[cap.id] = cp
    angles = {cid: (None if mount == "body" else session.capture(cid).pan_tilt[mount]) for cid in own}
    groups = []
    for members in group_by_angles(angles):
        if len(members) < 2:
            skipped += [(cid, "alone at its pan-tilt position") for cid in members]
            continue
        Ts = [own[cid].own.T_body_cam for cid in members]
        covs = [own[cid].own_cov_pixels for cid in members]
        Tc = [calibration.T_body_cam(camera, *(angles[cid] or (0.0, 0.0))) for cid in members]
        pan = tilt = None
        if mount != "body":
            a = np.array([angles[cid] for cid in members])
            pan, tilt = (float(v) for v in a.mean(axis=0))
        groups.append(group_stats(members, Ts, covs, Tc, tolerance, pan, tilt))
    if not groups:
        raise DegenerateError(f"no pan-tilt position has two captures of '{camera}' with a pose of their own "
                              f"({len(skipped)} skipped: " + "; ".join(f"{c}: {r}" for c, r in skipped) + ")",
                              fix="repeat captures at the same commanded position with at least 4 targets in view")
    return RepeatabilityResult(camera, mount, groups, skipped, tolerance_source, run)


def _require_a_repeated_position(session, caps, camera: str, mount: str) -> None:
    """Refuse at once (before calibrating) a session in which no pan-tilt position of ``camera`` is captured twice
    (a fixed camera: fewer than two captures): a repeatability test needs repeated captures."""
    planned = group_by_angles({c.id: (None if mount == "body" else tuple(c.pan_tilt[mount])) for c in caps})
    if max(len(g) for g in planned) >= 2:
        return
    where = (f"{len(caps)} capture" if mount == "body" else
             f"{len(caps)} captures, each at its own pan-tilt position (none within 5 mrad of another)")
    raise DegenerateError(f"the session has no repeated position of camera '{camera}': {where}",
                          path=str(session.path),
                          fix="capture the camera several times at the same commanded pan-tilt position (a fixed "
                              "camera: at least two captures), or use lasercal calibrate for this session")


def result_dict(result: RepeatabilityResult, session_path: str, calibration_path: str) -> dict:
    """The JSON of FORMATS.md ``lasercal repeatability --json`` (``groups`` first), plus provenance."""
    from ..solve.repeatability import stats_dict

    return {"groups": [stats_dict(g) for g in result.groups], "schema_version": 1, "camera": result.camera,
            "mount": result.mount, "session": session_path, "calibration": calibration_path,
            "tolerance_source": result.tolerance_source, "pass": result.passed,
            "skipped": [{"capture": c, "reason": r} for c, r in result.skipped],
            "axes": {"order": list(AXES), "deviation": "translation t - t0 (m), rotation rotvec(R R0^T) (rad), "
                                                       "body axes"}}
