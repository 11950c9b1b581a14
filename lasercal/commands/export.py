"""lasercal export: write a calibration for the robot stack.

Formats:
  urdf         URDF of the body frame with the calibrated cameras (fixed joints) and pan-tilts (revolute pan about
               0 0 1, tilt about 0 1 0; joint positions = the angles the unit reports). Each camera has a
               body-aligned <camera>_link and its optical frame below it (rpy -pi/2 0 -pi/2); --no-camera-links
               attaches the optical frame directly. --xacro (or --format xacro) writes xacro:property values.
               --into ROBOT.urdf writes the calibrated origins into an existing URDF instead, changing only the
               xyz/rpy of those joints' <origin> and keeping every other byte.
  tf2          ROS 2 static transforms: --part cmd (static_transform_publisher command lines, the default on stdout),
               params (parameters YAML), launch (Python launch file). --out DIR without --part writes all three:
               DIR/static_transforms.sh, .yaml, .launch.py. Pan-tilt joints are not static: see the notes in them.
  camera_info  ROS camera_info YAML of each camera (stdout: one multi-document YAML; --out DIR: DIR/<camera>.yaml;
               --camera NAME --out FILE: one file).
  kalibr       Kalibr camchain (cam0 thermal, cam1 visible unless --camera gives the order); a pan-tilt camera at
               --pan-rad/--tilt-rad (default 0). plumb_bob k3 != 0 is refused unless --drop-k3.
  opencv       OpenCV FileStorage YAML per camera (K, D, T_body_cam), laid out like camera_info.
  json         Everything, with 6x6 covariances in REP 103 order (x, y, z, rotX, rotY, rotZ).

Intrinsics (camera_info, kalibr, opencv, json) come from the robot description: --robot robots/NAME.yaml, or the
calibration's robot_file key. --out never overwrites the calibration itself.
"""

from __future__ import annotations

import argparse
import sys

FORMATS = ("urdf", "xacro", "tf2", "camera_info", "kalibr", "opencv", "json")


def _pair(text: str) -> tuple[str, str]:
    name, sep, value = text.partition("=")
    if not sep or not name or not value:
        raise argparse.ArgumentTypeError(f"expected CAMERA=VALUE, got {text!r}")
    return name, value


def register(sub) -> None:
    p = sub.add_parser("export", help="export a calibration (URDF, tf2, camera_info, Kalibr, OpenCV, JSON)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("calibration", help="OUT_DIR/calibration.yaml")
    p.add_argument("--format", required=True, choices=FORMATS, help="what to write")
    p.add_argument("--out", help="file (or folder, see above) to write; default: stdout")
    p.add_argument("--camera", action="append", metavar="NAME",
                   help="export only this camera (repeat for several; for kalibr the order is cam0, cam1, ...)")
    p.add_argument("--robot", metavar="R.yaml", help="robot description with the intrinsics (default: the "
                   "calibration's robot_file)")
    p.add_argument("--pan-rad", type=float, default=None, help="kalibr/opencv/json: pan angle for a pan-tilt "
                   "camera's pose, as the unit reports it (default 0)")
    p.add_argument("--tilt-rad", type=float, default=None, help="kalibr/opencv/json: tilt angle (default 0)")
    g = p.add_argument_group("urdf")
    g.add_argument("--xacro", action="store_true", help="write xacro with xacro:property values")
    g.add_argument("--into", metavar="ROBOT.urdf", help="write the calibrated origins into this URDF")
    g.add_argument("--joint", action="append", type=_pair, metavar="CAMERA=JOINT",
                   help="with --into: the fixed joint that carries CAMERA's calibrated pose")
    g.add_argument("--no-camera-links", action="store_true",
                   help="attach optical frames directly (no body-aligned <camera>_link); also for tf2")
    g.add_argument("--pan-limits", type=float, nargs=2, metavar=("LOWER", "UPPER"), help="pan limits, rad "
                   "(default -pi pi)")
    g.add_argument("--tilt-limits", type=float, nargs=2, metavar=("LOWER", "UPPER"),
                   help="tilt limits, rad (default -pi/2 pi/2)")
    g.add_argument("--joint-effort", type=float, default=10.0, help="revolute joint effort limit, N m (10)")
    g.add_argument("--joint-velocity", type=float, default=1.0, help="revolute joint velocity limit, rad/s (1)")
    g = p.add_argument_group("tf2")
    g.add_argument("--part", choices=("cmd", "params", "launch"), help="which artefact (default on stdout: cmd)")
    g.add_argument("--rotation", choices=("quat", "rpy"), default="quat",
                   help="cmd/launch: --qx.. --qw (default) or --roll --pitch --yaw")
    g = p.add_argument_group("kalibr")
    g.add_argument("--drop-k3", action="store_true", help="export plumb_bob as radtan even when k3 != 0")
    g.add_argument("--rostopic", action="append", type=_pair, metavar="CAMERA=TOPIC",
                   help="image topic of a camera (default /CAMERA/image_raw)")
    p.set_defaults(func=run)


def _same_file(a, b) -> bool:
    from pathlib import Path

    try:
        return Path(a).resolve() == Path(b).resolve()
    except OSError:
        return False


def options_from_args(args):
    """The :class:`lasercal.export.render.ExportOptions` of the parsed arguments."""
    from ..export.render import ExportOptions

    return ExportOptions(
        format=args.format, cameras=tuple(args.camera) if args.camera else None, robot_path=args.robot,
        pan_rad=args.pan_rad, tilt_rad=args.tilt_rad, xacro=args.xacro, into=args.into, joints=dict(args.joint or []),
        camera_links=not args.no_camera_links, pan_limits=tuple(args.pan_limits) if args.pan_limits else None,
        tilt_limits=tuple(args.tilt_limits) if args.tilt_limits else None, joint_effort=args.joint_effort,
        joint_velocity=args.joint_velocity, part=args.part, rotation=args.rotation, drop_k3=args.drop_k3,
        rostopics=dict(args.rostopic or []))


def run(args) -> int:
    from pathlib import Path

    from ..errors import InputError
    from ..export.render import render_export
    from ..model.yamlio import write_bytes_atomic

    rendered = render_export(args.calibration, options_from_args(args), out=args.out or None,
                             command=args.command_line)
    for line in rendered.messages:
        print(line, file=sys.stderr)
    if not args.out:
        buffer = getattr(sys.stdout, "buffer", None)
        for content in rendered.files.values():
            if buffer is not None:
                sys.stdout.flush()
                buffer.write(content)
                buffer.flush()
            else:
                sys.stdout.write(content.decode("utf-8"))
        return 0
    out = Path(args.out)
    targets = {(out / name if rendered.folder else out): content for name, content in rendered.files.items()}
    for path in targets:
        if _same_file(path, args.calibration):
            raise InputError("would overwrite the calibration file itself", path=str(path), key="--out",
                             fix="give another folder")
    for path, content in targets.items():
        write_bytes_atomic(path, content)
        print(f"wrote {path}", file=sys.stderr)
    return 0
