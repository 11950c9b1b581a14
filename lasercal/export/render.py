"""One export, rendered to its files: ``render_export(calibration.yaml, ExportOptions) -> {file name: bytes}``.

The format dispatch of ``lasercal export`` lives here, so a script or a test gets exactly what the command would
write, without writing it: :func:`render_export` loads the calibration (and, for the formats that need intrinsics,
the robot description), checks that every option applies to the format, and returns a :class:`RenderedExport`:
the files' content, whether they form a folder, and the messages the command prints on stderr (URDF merge changes,
Kalibr and JSON warnings). :mod:`lasercal.commands.export` only prints them or writes them atomically.

Layout (as the command documents it): one output (``files[""]``) for stdout or one file; a folder of named files
(``folder`` True) for ``tf2`` with ``--out`` and no part, for ``ros2`` and ``cloudcompare`` (``--out DIR``
required), and for several cameras of ``camera_info`` / ``opencv`` with ``--out`` that is not a ``.yaml`` file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import InputError
from . import (FOLDER_FORMATS, FORMATS, NEEDS_INTRINSICS, check_angles, header_lines, load_intrinsics_robot,
               select_cameras)


@dataclass(frozen=True)
class ExportOptions:
    """What to export and how; the fields are the options of ``lasercal export`` (see its --help).

    format : one of :data:`lasercal.export.FORMATS` ("xacro" is "urdf" with ``xacro``)
    cameras : camera names to export (None: all; for kalibr the order is cam0, cam1, ...)
    robot_path : robot description with the intrinsics (None: the calibration's robot_file)
    pan_rad, tilt_rad : the pan-tilt angles of a pan-tilt camera's pose, rad (kalibr, opencv, mrcal, json,
        autoware, cloudcompare: None is 0; tf2: None leaves the joints to robot_state_publisher, given publishes them
        static at those angles; ros2: the joint state source's fixed angles, None is 0)
    xacro, into, joints, camera_links, pan_limits, tilt_limits, joint_effort, joint_velocity : URDF (``into``: an
        existing URDF to merge the calibrated origins into; ``joints``: camera -> the fixed joint carrying its pose;
        limits (lower, upper) rad; effort N m; velocity rad/s); ``camera_links`` also applies to tf2
    part, rotation : tf2 (part "cmd" | "params" | "launch", None: all three into a folder or cmd on one output;
        rotation "quat" | "rpy")
    drop_k3, rostopics : kalibr (export plumb_bob with k3 != 0 as radtan; camera -> image topic)
    """

    format: str
    cameras: tuple[str, ...] | None = None
    robot_path: str | Path | None = None
    pan_rad: float | None = None
    tilt_rad: float | None = None
    xacro: bool = False
    into: str | Path | None = None
    joints: dict[str, str] = field(default_factory=dict)
    camera_links: bool = True
    pan_limits: tuple[float, float] | None = None
    tilt_limits: tuple[float, float] | None = None
    joint_effort: float = 10.0
    joint_velocity: float = 1.0
    part: str | None = None
    rotation: str = "quat"
    drop_k3: bool = False
    rostopics: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class RenderedExport:
    """files : file name -> content (UTF-8 text, or the merged URDF's own bytes); ``""`` is the single output
    (stdout or the one file). folder : the names are files inside the --out folder. messages : lines for stderr,
    in order (``warning: ...`` and the URDF merge's per-joint changes)."""

    files: dict[str, bytes]
    folder: bool = False
    messages: tuple[str, ...] = ()


def render_export(calibration_path, options: ExportOptions, out=None, command: str | None = None) -> RenderedExport:
    """Render one export of the calibration at ``calibration_path``.

    out : where the command will put the result (None: stdout); only decides between one output and a folder, and
        refuses ``out`` that is the calibration file itself. command : the command line for the headers (None:
        this process, :func:`lasercal.provenance.command_line`).
    Raises :class:`InputError` for an option that does not apply to the format, a missing robot description or
    camera, bad joint limits, an ``out`` that cannot hold several cameras.
    """
    from ..model import load_calibration

    o = options
    if o.format not in FORMATS:
        raise InputError(f"unknown format {o.format!r}", key="--format", fix=f"use one of {', '.join(FORMATS)}")
    fmt = "urdf" if o.format == "xacro" else o.format
    xacro = o.xacro or o.format == "xacro"
    cal = load_calibration(calibration_path)
    cameras = select_cameras(cal, o.cameras, calibration_path)
    _refuse_options(o, fmt, xacro)
    pan, tilt = check_angles(o.pan_rad or 0.0, o.tilt_rad or 0.0)
    if out is not None and _same_file(out, calibration_path):
        raise InputError("--out is the calibration file itself; refusing to overwrite the result", path=str(out),
                         key="--out", fix="give another file name")

    messages: list[str] = []
    robot = None
    if fmt in NEEDS_INTRINSICS:
        robot = load_intrinsics_robot(cal, calibration_path, o.robot_path, cameras, required=True)
    elif fmt == "json":
        robot = load_intrinsics_robot(cal, calibration_path, o.robot_path, cameras, required=False)
        if robot is None:
            messages.append("warning: no robot description (--robot or robot_file): the JSON has no intrinsics")
    header = header_lines(f"lasercal export --format {o.format}", calibration_path, command)
    camera_filter = list(o.cameras) if o.cameras else None

    files: dict[str, str | bytes] = {}
    folder = False
    if fmt in FOLDER_FORMATS:
        if out is None or Path(out).suffix:
            raise InputError(f"--format {fmt} writes a folder of files", key="--out",
                             fix=f"give --out DIR (a folder name without an extension), e.g. --out {fmt}")
        folder = True

    def per_camera(texts: dict[str, str], joiner):
        nonlocal folder
        if out is not None and len(texts) > 1:
            if Path(out).suffix.lower() in (".yaml", ".yml"):
                raise InputError(f"--out {out} is one file but {len(texts)} cameras are exported",
                                 key="--out", fix="give a folder (one <camera>.yaml each) or one --camera NAME")
            folder = True
            files.update({f"{cam}.yaml": t for cam, t in texts.items()})
        else:
            files[""] = joiner(texts.values())

    if fmt == "urdf":
        files[""] = _urdf(cal, o, camera_filter, xacro, header, messages)
    elif fmt == "tf2":
        from . import tf2

        kw = dict(cameras=camera_filter, camera_links=o.camera_links, rotation=o.rotation, header_lines=header,
                  pan_rad=o.pan_rad if o.pan_rad is not None and o.tilt_rad is not None else None,
                  tilt_rad=o.tilt_rad if o.pan_rad is not None and o.tilt_rad is not None else None)
        if (o.pan_rad is None) != (o.tilt_rad is None):
            raise InputError("tf2 publishes the pan-tilt joints at fixed angles only with both angles",
                             key="--pan-rad/--tilt-rad",
                             fix="give both, or neither (joints from robot_state_publisher)")
        if out is not None and o.part is None:
            folder = True
            files.update({tf2.FILE_NAMES[part]: tf2.render(cal, part, **kw) for part in tf2.PARTS})
        else:
            files[""] = tf2.render(cal, o.part or "cmd", **kw)
    elif fmt == "ros2":
        from . import ros2

        files[ros2.urdf_name(cal)] = _urdf(cal, o, camera_filter, False, header, messages)
        files[ros2.LAUNCH_NAME] = ros2.launch_py(cal, camera_filter, pan, tilt, header)
    elif fmt == "mrcal":
        from . import mrcal

        if len(cameras) != 1:
            raise InputError(f"a .cameramodel holds one camera; the calibration has {len(cameras)}",
                             key="--camera", fix=f"give --camera NAME (one of: {', '.join(cameras)})")
        cam = cameras[0]
        files[""] = mrcal.cameramodel_text(cal, cam, robot.cameras[cam].intrinsics, pan_rad=pan, tilt_rad=tilt,
                                           header_lines=header)
    elif fmt == "autoware":
        from . import autoware

        files[""] = autoware.calibration_yaml(cal, camera_filter, pan, tilt, header)
    elif fmt == "cloudcompare":
        from ..model.details import details_path, load_details
        from . import cloudcompare

        dpath = details_path(calibration_path)
        details = load_details(dpath) if dpath.is_file() else None
        files.update(cloudcompare.export_files(cal, details, camera_filter, pan, tilt, header, dpath))
    elif fmt == "camera_info":
        from . import camera_info

        per_camera(camera_info.camera_info_documents(cal, robot, cameras, header), camera_info.multi_document)
    elif fmt == "opencv":
        from . import opencv

        per_camera({cam: opencv.opencv_yaml(cal, cam, robot.cameras[cam].intrinsics, pan_rad=pan, tilt_rad=tilt,
                                            header_lines=header) for cam in cameras},
                   lambda texts: "...\n".join(texts))  # YAML document end before the next %YAML:1.0
    elif fmt == "kalibr":
        from . import kalibr

        text, notes = kalibr.camchain_yaml(cal, robot, camera_filter, pan_rad=pan, tilt_rad=tilt,
                                           drop_k3=o.drop_k3, rostopics=dict(o.rostopics), header_lines=header)
        messages += [f"warning: {note}" for note in notes]
        files[""] = text
    elif fmt == "json":
        from ..model.yamlio import require_finite
        from . import json_export

        doc = json_export.export_dict(cal, robot, cameras=camera_filter, pan_rad=pan, tilt_rad=tilt,
                                      calibration_path=calibration_path, command=command)
        require_finite(doc, str(out) if out is not None else "<stdout>")
        files[""] = json_export.dumps(doc)
    return RenderedExport({name: c if isinstance(c, bytes) else c.encode("utf-8") for name, c in files.items()},
                          folder, tuple(messages))


def _refuse_options(o: ExportOptions, fmt: str, xacro: bool) -> None:
    """Options that do not apply to the format are an error, not silently ignored."""
    def refuse(flag, allowed):
        raise InputError(f"{flag} does not apply to --format {o.format}", key=flag,
                         fix=f"use it with --format {allowed}, or leave it out")

    if fmt != "urdf":
        for flag, v in (("--xacro", o.xacro), ("--into", o.into), ("--joint", o.joints)):
            if v:
                refuse(flag, "urdf")
    if fmt not in ("urdf", "ros2"):
        for flag, v in (("--pan-limits", o.pan_limits), ("--tilt-limits", o.tilt_limits)):
            if v:
                refuse(flag, "urdf or ros2")
    if fmt != "tf2" and o.part:
        refuse("--part", "tf2")
    if fmt != "kalibr" and (o.drop_k3 or o.rostopics):
        refuse("--drop-k3" if o.drop_k3 else "--rostopic", "kalibr")
    if fmt in ("urdf", "camera_info") and (o.pan_rad is not None or o.tilt_rad is not None):
        refuse("--pan-rad/--tilt-rad", "tf2, ros2, kalibr, opencv, mrcal, json, autoware or cloudcompare (the URDF "
               "keeps the joints)")
    if xacro and o.into:
        raise InputError("--into merges into a plain URDF; it cannot write xacro", key="--into",
                         fix="leave out --xacro, or export a new xacro without --into")


def _urdf(cal, o: ExportOptions, camera_filter, xacro: bool, header, messages: list[str]) -> str | bytes:
    """A new URDF / xacro of the calibration, or (``o.into``) the calibrated origins merged into an existing URDF
    (its own bytes elsewhere; the per-joint changes are appended to ``messages``)."""
    import numpy as np

    from ..geometry.pose import deviation
    from . import urdf

    if o.into:
        try:
            data = Path(o.into).read_bytes()
        except OSError as e:
            raise InputError(f"cannot read: {e.strerror}", path=str(o.into), key="--into",
                             fix="give the robot's URDF") from None
        merged, report = urdf.merge_into_urdf(data, cal, cameras=camera_filter, joint_names=dict(o.joints),
                                              path=o.into)
        for name, T_old, T_new in report.changes:
            if T_old is None:
                messages.append(f"joint {name}: origin set")
            else:
                d = deviation(T_new, T_old)
                messages.append(f"joint {name}: origin moved {np.linalg.norm(d[:3]) * 1e3:.2f} mm, "
                                f"{np.linalg.norm(d[3:]) * 1e3:.2f} mrad")
        messages += [f"warning: {note}" for note in report.notes]
        return merged

    def limits(v, default):
        lo, hi = v if v is not None else default
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise InputError(f"joint limits {lo} {hi} are not LOWER < UPPER", key="--pan-limits/--tilt-limits",
                             fix="give radians, lower first")
        return urdf.JointLimits(lo, hi, o.joint_effort, o.joint_velocity)

    return urdf.urdf_from_calibration(
        cal, cameras=camera_filter, camera_links=o.camera_links, xacro=xacro,
        pan_limits=limits(o.pan_limits, urdf.DEFAULT_PAN_LIMITS),
        tilt_limits=limits(o.tilt_limits, urdf.DEFAULT_TILT_LIMITS), header_lines=header)


def _same_file(a, b) -> bool:
    try:
        return Path(a).resolve() == Path(b).resolve()
    except OSError:
        return False
