"""lasercal export: write a calibration for the robot stack.

Formats:
  urdf         URDF of the body frame with the calibrated cameras (fixed joints) and pan-tilts (revolute pan about
               0 0 1, tilt about 0 1 0; joint positions = the angles the unit reports). Each camera has a
               body-aligned <camera>_link and its optical frame below it (rpy -pi/2 0 -pi/2); --no-camera-links
               attaches the optical frame directly. --xacro (or --format xacro) writes xacro:property values.
               --into ROBOT.urdf writes the calibrated origins into an existing URDF instead, changing only the
               xyz/rpy of those joints' <origin> and keeping every other byte.
  tf2          ROS 2 static transforms, frames as in the URDF: --part cmd (static_transform_publisher command
               lines, the default on stdout), params (parameters of the composable
               tf2_ros::StaticTransformBroadcasterNode), launch (Python launch file loading them into a component
               container: ros2 launch ./static_transforms.launch.py). --out DIR without --part writes all three:
               DIR/static_transforms.sh, .yaml, .launch.py. Pan-tilt joints come from robot_state_publisher (ros2),
               or with --pan-rad/--tilt-rad are published static at those angles.
  ros2         ROS 2 bring-up, --out DIR: DIR/<robot>.urdf and DIR/bringup.launch.py (robot_state_publisher with the
               URDF; joint_state_publisher holds the pan-tilt joints at --pan-rad/--tilt-rad, launch arguments
               <ptu>_pan_rad:=.. <ptu>_tilt_rad:=..; use_ptu_driver:=true leaves /joint_states to the PTU driver).
  camera_info  ROS camera_info YAML of each camera (stdout: one multi-document YAML; --out DIR: DIR/<camera>.yaml;
               --camera NAME --out FILE: one file).
  kalibr       Kalibr camchain (cam0 thermal, cam1 visible unless --camera gives the order); a pan-tilt camera at
               --pan-rad/--tilt-rad (default 0). plumb_bob k3 != 0 is refused unless --drop-k3.
  opencv       OpenCV FileStorage YAML per camera (K, D, T_body_cam), laid out like camera_info.
  mrcal        mrcal .cameramodel of one camera (--camera NAME --out FILE.cameramodel): intrinsics, and as mrcal's
               extrinsics rt_cam_ref the camera in the body frame (a pan-tilt camera at --pan-rad/--tilt-rad).
  json         Everything, with 6x6 covariances in REP 103 order (x, y, z, rotX, rotY, rotZ); a pan-tilt camera's
               pose, sigma and covariance at --pan-rad/--tilt-rad.
  autoware     Autoware sensor_kit_calibration.yaml layout: BODY_FRAME: {<camera>_link: {x, y, z, roll, pitch,
               yaw}} (URDF convention; pan-tilt cameras at --pan-rad/--tilt-rad).
  cloudcompare --out DIR: T_body_scan.txt (4x4, as CloudCompare's Apply transformation loads it), and the
               targets, fiducials and camera frustums as PLY in the body frame (needs calibration_details.json).

Intrinsics (camera_info, kalibr, opencv, mrcal, json) come from the robot description: --robot robots/NAME.yaml, or the
calibration's robot_file key. --out never overwrites the calibration itself.
"""

from __future__ import annotations

import argparse
import sys

FORMATS = ("urdf", "xacro", "tf2", "ros2", "camera_info", "kalibr", "opencv", "mrcal", "json", "autoware",
           "cloudcompare")
"""lasercal.export.FORMATS (repeated here: the parser imports only argparse)."""


def _pair(text: str) -> tuple[str, str]:
    name, sep, value = text.partition("=")
    if not sep or not name or not value:
        raise argparse.ArgumentTypeError(f"expected CAMERA=VALUE, got {text!r}")
    return name, value


def register(sub) -> None:
    p = sub.add_parser("export", help="export a calibration (URDF, ROS 2, camera_info, Kalibr, OpenCV, mrcal, "
                       "JSON, Autoware, CloudCompare)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("calibration", help="OUT_DIR/calibration.yaml")
    p.add_argument("--format", required=True, choices=FORMATS, help="what to write")
    p.add_argument("--out", help="file (or folder, see above) to write; default: stdout")
    p.add_argument("--camera", action="append", metavar="NAME",
                   help="export only this camera (repeat for several; for kalibr the order is cam0, cam1, ...)")
    p.add_argument("--robot", metavar="R.yaml", help="robot description with the intrinsics (default: the "
                   "calibration's robot_file)")
    p.add_argument("--pan-rad", type=float, default=None, help="pan angle of a pan-tilt camera's pose, as the unit "
                   "reports it (default 0; tf2: publish the joints static at these angles; not for urdf)")
    p.add_argument("--tilt-rad", type=float, default=None, help="tilt angle (as --pan-rad)")
    g = p.add_argument_group("urdf (and ros2)")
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
