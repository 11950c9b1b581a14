"""lasercal pose: T_body_cam of a calibrated camera and its uncertainty; a pan-tilt camera at the given angles.

Angles are as the unit reports them (radians), any angles, captured or not. With --json prints one object
{"xyz_m": [...], "quat_xyzw": [...], "sigma": {x_m, y_m, z_m, roll_rad, pitch_rad, yaw_rad}, "cov": 6x6}:
T_body_cam, one standard deviation per axis and the 6x6 covariance (row-major nested lists, order x y z roll pitch
yaw, metres and radians about the body axes, the scan registration's uncertainty included). A pan-tilt camera's
covariance comes from its chain's covariance in calibration.yaml; a calibration written without it (an older
lasercal) gives "sigma" and "cov" null and says so on stderr.
"""

from __future__ import annotations

import argparse


def register(sub) -> None:
    p = sub.add_parser("pose", help="T_body_cam of a calibrated camera (pan-tilt cameras at any angles)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("calibration", help="OUT_DIR/calibration.yaml")
    p.add_argument("--camera", required=True, help="camera name in the calibration")
    p.add_argument("--pan-rad", type=float, default=None, help="pan angle as reported by the unit (radians)")
    p.add_argument("--tilt-rad", type=float, default=None, help="tilt angle as reported by the unit (radians)")
    p.add_argument("--json", action="store_true", help="print {xyz_m, quat_xyzw, sigma, cov} as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    import json
    import math
    import sys

    import numpy as np

    from ..errors import InputError
    from ..geometry.pose import AXES, deviation_dict, pose_dict, xyz_rpy_from_T
    from ..model import load_calibration

    cal = load_calibration(args.calibration)
    if args.camera not in cal.cameras:
        raise InputError(f"has no camera '{args.camera}'", path=args.calibration, key="--camera",
                         fix=f"use one of: {', '.join(cal.cameras)}")
    mount = cal.cameras[args.camera].mount
    for name in ("pan_rad", "tilt_rad"):
        v = getattr(args, name)
        if v is not None and not math.isfinite(v):
            raise InputError(f"--{name.replace('_', '-')} {v} is not a finite angle", fix="give radians")
    if mount == "body":
        if args.pan_rad is not None or args.tilt_rad is not None:
            raise InputError(f"camera '{args.camera}' is fixed to the body; it has no pan or tilt",
                             path=args.calibration, key="--pan-rad/--tilt-rad", fix="leave them out")
        pan = tilt = 0.0
    else:
        if args.pan_rad is None or args.tilt_rad is None:
            raise InputError(f"camera '{args.camera}' is on pan-tilt '{mount}'", key="--pan-rad/--tilt-rad",
                             fix="give both angles, as the unit reports them, in radians")
        pan, tilt = args.pan_rad, args.tilt_rad
    T, cov = cal.pose_cov(args.camera, pan, tilt)
    d = pose_dict(T)
    sigma = deviation_dict(np.sqrt(np.clip(np.diag(cov), 0.0, None))) if cov is not None else None
    if mount != "body" and _undetermined(args.calibration, mount):
        print(f"warning: pan-tilt '{mount}' was written undetermined (calibrate --force; see "
              f"calibration_details.json): this pose and its sigma are not trustworthy away from the captured angles",
              file=sys.stderr)
    if cov is None:
        print(f"warning: {args.calibration} has no covariance for camera '{args.camera}' (written by an older "
              f"lasercal): no sigma; re-run lasercal calibrate to get it", file=sys.stderr)
    if args.json:
        d["sigma"] = sigma
        d["cov"] = np.asarray(cov, dtype=float).tolist() if cov is not None else None
        print(json.dumps(d))
    else:
        xyz, rpy = xyz_rpy_from_T(T)
        where = "" if mount == "body" else f" at pan {pan:.6f} rad, tilt {tilt:.6f} rad"
        print(f"T_{cal.body_frame}_{cal.cameras[args.camera].frame}{where}:")
        print("  xyz_m:     [" + ", ".join(f"{v:.6f}" for v in d["xyz_m"]) + "]")
        print("  quat_xyzw: [" + ", ".join(f"{v:.9f}" for v in d["quat_xyzw"]) + "]")
        print("  rpy_rad:   [" + ", ".join(f"{v:.9f}" for v in rpy) + "]  (URDF fixed axes x, y, z)")
        if sigma is not None:
            print("  sigma:     x y z " + " ".join(f"{sigma[k] * 1e3:.3f}" for k in AXES[:3]) + " mm, roll pitch yaw "
                  + " ".join(f"{sigma[k] * 1e3:.3f}" for k in AXES[3:]) + " mrad (body axes, registration included)")
    return 0


def _undetermined(calibration_path, pan_tilt: str) -> bool:
    """Whether the calibration_details.json beside ``calibration_path`` marks ``pan_tilt`` undetermined (written by
    ``calibrate --force``); False when there are no readable details."""
    import json
    from pathlib import Path

    from ..model.details import DETAILS_NAME

    try:
        details = json.loads((Path(calibration_path).parent / DETAILS_NAME).read_text())
        marks = details["diagnostics"]["degeneracy"]
        return any(d.get("code") == "undetermined" and d.get("subject") == pan_tilt for d in marks)
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False
