"""JSON export: everything in the calibration, with 6x6 covariances ready for geometry_msgs/PoseWithCovariance.

Each ``covariance`` is 36 numbers, row-major, order x, y, z, rotX, rotY, rotZ (REP 103): translation in metres and
rotation in radians (the rotation vector of ``R @ R0^T``), both about the axes of the pose's parent frame (the body
frame), which is the convention of PoseWithCovariance. ``covariance_source`` says where it came from: the
calibration's own matrix (``extra.covariance``) or a diagonal built from the per-axis sigmas (correlations unknown).
A pan-tilt camera's ``T_body_cam``, ``sigma`` and ``covariance`` are given at ``at.pan_rad``, ``at.tilt_rad``
(what ``lasercal pose`` gives there), from its chain's covariance; the chain and that covariance (its parameters,
jointly with the registration's rigid error) are in ``pan_tilts``. Intrinsics (camera_info layout) are included when
a robot description is available.
"""

from __future__ import annotations

import json
import re

import numpy as np

from .. import __version__
from ..geometry.pose import AXES, deviation_dict, deviation_from_dict, pose_dict, xyz_rpy_from_T
from ..model.yamlio import to_plain
from ..provenance import command_line, utc_timestamp
from . import COVARIANCE_ORDER, camera_covariance, select_cameras

SCHEMA_VERSION = 1


def _pose(T) -> dict:
    d = pose_dict(T)
    d["rpy_rad"] = [float(v) for v in xyz_rpy_from_T(T)[1]]
    return d


def export_dict(cal, robot=None, *, cameras=None, pan_rad: float = 0.0, tilt_rad: float = 0.0,
                calibration_path=None, command: str | None = None) -> dict:
    """The JSON document as plain Python values (key order fixed); ``command`` None names this process
    (:func:`lasercal.provenance.command_line`)."""
    names = select_cameras(cal, cameras, calibration_path)
    doc = {
        "schema_version": SCHEMA_VERSION,
        "kind": "lasercal calibration export",
        "exported": {"time": utc_timestamp(), "lasercal_version": __version__,
                     "command": command if command is not None else command_line(),
                     "calibration": str(calibration_path) if calibration_path is not None else None,
                     "robot_description": str(robot.path) if robot is not None else None},
        "conventions": {
            "T_a_b": "maps points in frame b into frame a: p_a = T_a_b p_b",
            "quat_xyzw": "ROS order, unit, qw >= 0",
            "rpy_rad": "URDF fixed axes: R = Rz(yaw) Ry(pitch) Rx(roll)",
            "covariance_order": list(COVARIANCE_ORDER),
            "covariance": "6x6 row-major (36 values) as geometry_msgs/PoseWithCovariance: x, y, z in metres and "
                          "rotX, rotY, rotZ in radians (rotation vector of R R0^T), all about the parent (body) "
                          "frame's axes",
            "pan_tilt_chain": "T_body_cam(pan, tilt) = T_body_pan Rz(pan) T_pan_tilt Ry(tilt) T_tilt_cam, "
                              "angles as the unit reports them",
        },
        "robot": cal.robot,
        "body_frame": cal.body_frame,
        "generated": to_plain(cal.generated),
        "T_body_scan": {**_pose(cal.T_body_scan), "rms_m": float(cal.T_body_scan_rms_m)},
        "cameras": {},
        "pan_tilts": {},
        "captures": {},
    }
    for cam in names:
        res = cal.cameras[cam]
        cov, source = camera_covariance(cal, cam, calibration_path, pan_rad, tilt_rad)
        entry = {"frame": res.frame, "mount": res.mount, "parent_frame": cal.body_frame,
                 "T_body_cam": _pose(cal.T_body_cam(cam, pan_rad, tilt_rad))}
        if res.mount != "body":
            entry["at"] = {"pan_rad": float(pan_rad), "tilt_rad": float(tilt_rad)}
        if cov is not None and (res.mount != "body" or res.sigma is None):
            sigma = deviation_dict(np.sqrt(np.clip(np.diag(cov), 0.0, None)))
        else:
            sigma = res.sigma
        entry.update({
            "sigma": {k: float(sigma[k]) for k in AXES} if sigma is not None else None,
            "covariance": [float(v) for v in cov.ravel()] if cov is not None else None,
            "covariance_source": source,
            "rms_px": float(res.rms_px) if res.rms_px is not None else None,
            "intrinsics": robot.cameras[cam].intrinsics.to_camera_info() if robot is not None else None,
        })
        if robot is not None:
            entry["modality"] = robot.cameras[cam].modality
        doc["cameras"][cam] = entry
        if res.mount != "body":
            chain = cal.pan_tilts[res.mount]
            doc["pan_tilts"][res.mount] = {"camera": cam, **{k: _pose(getattr(chain, k))
                                                             for k in ("T_body_pan", "T_pan_tilt", "T_tilt_cam")}}
            cc = cal.pan_tilt_cov.get(res.mount)
            if cc is not None:
                doc["pan_tilts"][res.mount]["covariance"] = {
                    "parameters": list(cc.parameters),
                    "registration_pivot_body_m": (None if cc.registration_pivot_body is None
                                                  else [float(v) for v in cc.registration_pivot_body]),
                    "matrix": [float(v) for v in np.asarray(cc.matrix).ravel()]}
    for cid, per_cam in cal.captures.items():
        doc["captures"][cid] = {}
        for cam, r in per_cam.items():
            if cam not in names:
                continue
            d = {"T_body_cam": _pose(r.T_body_cam)}
            if r.sigma is not None:
                d["sigma"] = {k: float(r.sigma[k]) for k in AXES}
                d["covariance"] = [float(v) for v in np.diag(deviation_from_dict(r.sigma) ** 2).ravel()]
                d["covariance_source"] = "diagonal from per-axis sigma (correlations unknown)"
            d["rms_px"] = float(r.rms_px) if r.rms_px is not None else None
            d["n_points"] = int(r.n_points)
            doc["captures"][cid][cam] = d
    doc["extra"] = to_plain(cal.beyond_contract())  # robot_file, covariance and any other key, as in the YAML
    return doc


_NUMBER_LIST = re.compile(r"\[\s+([-+0-9.eE,\s]+?)\s+\]")


def dumps(doc) -> str:
    """Indented JSON with lists of numbers on one line (floats by repr: round-trip float64). NaN is refused."""
    text = json.dumps(doc, indent=2, allow_nan=False)
    return _NUMBER_LIST.sub(lambda m: "[" + ", ".join(v.strip() for v in m.group(1).split(",")) + "]", text) + "\n"
