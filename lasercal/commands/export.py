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


def run(args) -> int:
    import shlex
    from pathlib import Path

    import numpy as np

    from ..errors import InputError
    from ..export import (NEEDS_INTRINSICS, check_angles, header_lines, load_intrinsics_robot, select_cameras)
    from ..geometry.pose import deviation
    from ..model import load_calibration
    from ..model.yamlio import write_bytes_atomic

    fmt = "urdf" if args.format == "xacro" else args.format
    xacro = args.xacro or args.format == "xacro"
    command = shlex.join(["lasercal", *sys.argv[1:]]) if sys.argv[1:2] == ["export"] else None
    cal_path = args.calibration
    cal = load_calibration(cal_path)
    cameras = select_cameras(cal, args.camera, cal_path)

    # options that do not apply are an error, not silently ignored
    def refuse(flag, allowed):
        raise InputError(f"{flag} does not apply to --format {args.format}", key=flag,
                         fix=f"use it with --format {allowed}, or leave it out")

    if fmt != "urdf":
        for flag, v in (("--xacro", args.xacro), ("--into", args.into), ("--joint", args.joint),
                        ("--pan-limits", args.pan_limits), ("--tilt-limits", args.tilt_limits)):
            if v:
                refuse(flag, "urdf")
    if fmt != "tf2" and args.part:
        refuse("--part", "tf2")
    if fmt != "kalibr" and (args.drop_k3 or args.rostopic):
        refuse("--drop-k3" if args.drop_k3 else "--rostopic", "kalibr")
    if fmt in ("urdf", "tf2", "camera_info") and (args.pan_rad is not None or args.tilt_rad is not None):
        refuse("--pan-rad/--tilt-rad", "kalibr, opencv or json (URDF and tf2 keep the joints)")
    if xacro and args.into:
        raise InputError("--into merges into a plain URDF; it cannot write xacro", key="--into",
                         fix="leave out --xacro, or export a new xacro without --into")
    pan, tilt = check_angles(args.pan_rad or 0.0, args.tilt_rad or 0.0)
    if args.out and _same_file(args.out, cal_path):
        raise InputError("--out is the calibration file itself; refusing to overwrite the result", path=args.out,
                         key="--out", fix="give another file name")

    robot = None
    if fmt in NEEDS_INTRINSICS:
        robot = load_intrinsics_robot(cal, cal_path, args.robot, cameras, required=True)
    elif fmt == "json":
        robot = load_intrinsics_robot(cal, cal_path, args.robot, cameras, required=False)
        if robot is None:
            print("warning: no robot description (--robot or robot_file): the JSON has no intrinsics",
                  file=sys.stderr)
    header = header_lines(f"lasercal export --format {args.format}", cal_path, command)

    outputs: dict[str, str | bytes] = {}  # file name (relative to a folder --out, or "" for one file) -> content
    folder = False

    def per_camera(texts: dict[str, str], joiner):
        nonlocal folder
        if args.out and len(texts) > 1:
            if Path(args.out).suffix.lower() in (".yaml", ".yml"):
                raise InputError(f"--out {args.out} is one file but {len(texts)} cameras are exported",
                                 key="--out", fix="give a folder (one <camera>.yaml each) or one --camera NAME")
            folder = True
            outputs.update({f"{cam}.yaml": t for cam, t in texts.items()})
        else:
            outputs[""] = joiner(texts.values())

    if fmt == "urdf":
        from ..export import urdf

        if args.into:
            try:
                data = Path(args.into).read_bytes()
            except OSError as e:
                raise InputError(f"cannot read: {e.strerror}", path=args.into, key="--into",
                                 fix="give the robot's URDF") from None
            merged, report = urdf.merge_into_urdf(data, cal, cameras=args.camera, joint_names=dict(args.joint or []),
                                                  path=args.into)
            for name, T_old, T_new in report.changes:
                if T_old is None:
                    print(f"joint {name}: origin set", file=sys.stderr)
                else:
                    d = deviation(T_new, T_old)
                    print(f"joint {name}: origin moved {np.linalg.norm(d[:3]) * 1e3:.2f} mm, "
                          f"{np.linalg.norm(d[3:]) * 1e3:.2f} mrad", file=sys.stderr)
            for note in report.notes:
                print(f"warning: {note}", file=sys.stderr)
            outputs[""] = merged
        else:
            def limits(v, default):
                lo, hi = v if v is not None else default
                if not (np.isfinite([lo, hi]).all() and lo < hi):
                    raise InputError(f"joint limits {lo} {hi} are not LOWER < UPPER", key="--pan-limits/--tilt-limits",
                                     fix="give radians, lower first")
                return urdf.JointLimits(lo, hi, args.joint_effort, args.joint_velocity)

            outputs[""] = urdf.urdf_from_calibration(
                cal, cameras=args.camera, camera_links=not args.no_camera_links, xacro=xacro,
                pan_limits=limits(args.pan_limits, urdf.DEFAULT_PAN_LIMITS),
                tilt_limits=limits(args.tilt_limits, urdf.DEFAULT_TILT_LIMITS), header_lines=header)
    elif fmt == "tf2":
        from ..export import tf2

        kw = dict(cameras=args.camera, camera_links=not args.no_camera_links, rotation=args.rotation,
                  header_lines=header)
        if args.out and args.part is None:
            folder = True
            outputs.update({tf2.FILE_NAMES[part]: tf2.render(cal, part, **kw) for part in tf2.PARTS})
        else:
            outputs[""] = tf2.render(cal, args.part or "cmd", **kw)
    elif fmt == "camera_info":
        from ..export import camera_info

        per_camera(camera_info.camera_info_documents(cal, robot, cameras, header), camera_info.multi_document)
    elif fmt == "opencv":
        from ..export import camera_info, opencv

        per_camera({cam: opencv.opencv_yaml(cal, cam, robot.cameras[cam].intrinsics, pan_rad=pan, tilt_rad=tilt,
                                            header_lines=header) for cam in cameras},
                   lambda texts: "...\n".join(texts))  # YAML document end before the next %YAML:1.0
    elif fmt == "kalibr":
        from ..export import kalibr

        text, notes = kalibr.camchain_yaml(cal, robot, args.camera, pan_rad=pan, tilt_rad=tilt,
                                           drop_k3=args.drop_k3, rostopics=dict(args.rostopic or []),
                                           header_lines=header)
        for note in notes:
            print(f"warning: {note}", file=sys.stderr)
        outputs[""] = text
    elif fmt == "json":
        from ..export import json_export
        from ..model.yamlio import require_finite

        doc = json_export.export_dict(cal, robot, cameras=args.camera, pan_rad=pan, tilt_rad=tilt,
                                      calibration_path=cal_path, command=command)
        require_finite(doc, args.out or "<stdout>")
        outputs[""] = json_export.dumps(doc)

    if not args.out:
        for content in outputs.values():
            if isinstance(content, bytes):
                buffer = getattr(sys.stdout, "buffer", None)
                if buffer is not None:
                    sys.stdout.flush()
                    buffer.write(content)
                    buffer.flush()
                else:
                    sys.stdout.write(content.decode("utf-8"))
            else:
                sys.stdout.write(content)
        return 0
    targets = {(Path(args.out) / name if folder else Path(args.out)): content for name, content in outputs.items()}
    for path in targets:
        if _same_file(path, cal_path):
            raise InputError("would overwrite the calibration file itself", path=str(path), key="--out",
                             fix="give another folder")
    for path, content in targets.items():
        write_bytes_atomic(path, content if isinstance(content, bytes) else content.encode("utf-8"))
        print(f"wrote {path}", file=sys.stderr)
    return 0
