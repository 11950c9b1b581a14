"""The robot description ``robots/NAME.yaml`` (FORMATS.md): fiducials, cameras, pan-tilt units, nominal poses.

Frames: ``body_frame`` is REP 103 (x forward, y left, z up); camera frames are optical (z forward, x right, y down).
``T_body_cam`` maps optical-frame points into the body frame. Fiducial coordinates are body-frame metres.

Decisions: a camera on a pan-tilt takes its nominal pose from the pan-tilt's chain, so a ``nominal`` key on such a
camera is rejected (it would be ambiguous); each pan-tilt carries exactly one camera (the chain has one
``T_tilt_cam``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry.camera import CameraModel
from ..geometry.pantilt import PanTiltChain
from ..geometry.pose import AXES
from .targets import TargetSpec, parse_target_spec
from .yamlio import XYZ, Fields, check_schema_version, identifier, pose_field, read_yaml, resolve

MODALITIES = ("visible", "thermal")
COLLINEAR_RMS_M = 0.005
"""Fiducials whose RMS distance from their best-fit line is below this are collinear (the rotation about the
line would be unobservable)."""


@dataclass(frozen=True, eq=False)
class Fiducial:
    """A body-fixed control point: ``xyz_m`` (3,) in the body frame, metres."""

    id: str
    xyz_m: np.ndarray


@dataclass(frozen=True)
class Radiometry:
    """A thermal camera's count-to-temperature line (FORMATS.md): ``T_K = offset_k + kelvin_per_count * count``.

    kelvin_per_count : K per count (> 0; 0.01 for the common 16-bit centikelvin images)
    offset_k : K at count 0 (0 for centikelvin)
    """

    kelvin_per_count: float
    offset_k: float = 0.0

    def kelvin(self, counts):
        """Counts (any shape, integer or float) -> kelvin, float64."""
        return self.offset_k + self.kelvin_per_count * np.asarray(counts, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class CameraSpec:
    """One camera. ``nominal_T_body_cam`` (4, 4) for mount 'body'; None for a pan-tilt camera (use the chain).
    ``radiometry``: the thermal camera's count-to-kelvin line, None when the robot file gives none (images are then
    used as counts)."""

    name: str
    modality: str
    frame: str
    intrinsics_path: Path
    intrinsics: CameraModel
    mount: str
    nominal_T_body_cam: np.ndarray | None
    radiometry: Radiometry | None = None


@dataclass(frozen=True, eq=False)
class PanTiltSpec:
    """A pan-tilt unit. ``encoders`` False: capture angles are commanded only. ``nominal``: the drawings' chain."""

    name: str
    encoders: bool
    nominal: PanTiltChain


@dataclass(frozen=True, eq=False)
class Robot:
    """A validated robot description.

    ``repeatability_tolerance`` is None or ``{x_m, y_m, z_m, roll_rad, pitch_rad, yaw_rad}`` (metres, radians).
    """

    path: Path
    name: str
    body_frame: str
    fiducial_target: TargetSpec
    fiducials: tuple[Fiducial, ...]
    cameras: dict[str, CameraSpec]
    pan_tilts: dict[str, PanTiltSpec]
    repeatability_tolerance: dict | None = None
    description: str | None = None

    @property
    def fiducials_xyz_m(self) -> np.ndarray:
        """(N, 3) fiducial coordinates in the body frame, in file order."""
        return np.array([f.xyz_m for f in self.fiducials])

    def camera(self, name: str) -> CameraSpec:
        """The camera ``name``, or :class:`InputError` listing the robot's cameras."""
        if name not in self.cameras:
            raise InputError(f"robot '{self.name}' has no camera '{name}'", path=str(self.path),
                             fix=f"use one of: {', '.join(self.cameras)}")
        return self.cameras[name]

    def pan_tilt_of(self, camera: str) -> PanTiltSpec | None:
        """The pan-tilt carrying ``camera``, None if it is body-mounted."""
        return self.pan_tilts.get(self.camera(camera).mount)

    def nominal_T_body_cam(self, camera: str, pan_rad: float = 0.0, tilt_rad: float = 0.0) -> np.ndarray:
        """(4, 4) nominal T_body_cam; for a pan-tilt camera the chain at the given angles (radians)."""
        spec = self.camera(camera)
        if spec.mount == "body":
            return spec.nominal_T_body_cam.copy()
        return self.pan_tilts[spec.mount].nominal.T_body_cam(pan_rad, tilt_rad)


def _fiducials(f: Fields) -> tuple[TargetSpec, tuple[Fiducial, ...]]:
    target = parse_target_spec(f.req("target", dict), f.path, f.key("target"))
    points = f.req("points", list)
    f.done()
    fiducials, seen = [], {}
    for i, item in enumerate(points):
        p = Fields(item, f.path, f"{f.key('points')}[{i}]")
        fid, xyz = p.req("id", identifier), p.req("xyz_m", XYZ)
        p.done()
        if fid in seen:
            raise p.error("id", f"duplicate fiducial id '{fid}' (also points[{seen[fid]}])",
                          fix="give each fiducial a unique id")
        seen[fid] = i
        fiducials.append(Fiducial(fid, xyz))
    if len(fiducials) < 3:
        raise f.error("points", f"has {len(fiducials)} fiducials; at least 3 non-collinear are needed",
                      fix="add fiducials (body-frame xyz_m from CAD or a total station) until there are 3 or more")
    xyz = np.array([p.xyz_m for p in fiducials])
    dist = np.linalg.norm(xyz[:, None] - xyz[None], axis=2) + np.eye(len(xyz))
    i, j = np.unravel_index(np.argmin(dist), dist.shape)
    if dist[i, j] < 1e-3:
        raise f.error("points", f"fiducials '{fiducials[i].id}' and '{fiducials[j].id}' are at the same place",
                      fix="check their coordinates")
    s = np.linalg.svd(xyz - xyz.mean(axis=0), compute_uv=False)
    off_line_rms = s[1] / np.sqrt(len(xyz))
    if off_line_rms < COLLINEAR_RMS_M or s[1] < 1e-3 * s[0]:
        ids = ", ".join(p.id for p in fiducials)
        raise f.error("points", f"fiducials are collinear (RMS {off_line_rms * 1000:.2f} mm off one line)",
                      fix=f"add a fiducial off the line through {ids}")
    return target, tuple(fiducials)


def _pan_tilt(name: str, f: Fields) -> PanTiltSpec:
    if name == "body":
        raise f.error(None, "a pan-tilt cannot be named 'body' (reserved for body-mounted cameras)",
                      fix="rename it, e.g. 'ptu'")
    encoders = f.req("encoders", bool)
    n = f.sub("nominal")
    Ts = {k: pose_field(n.req(k, dict), f.path, n.key(k)) for k in ("T_body_pan", "T_pan_tilt", "T_tilt_cam")}
    n.done()
    f.done()
    return PanTiltSpec(name, encoders, PanTiltChain(**Ts))


def _camera(name: str, f: Fields, pan_tilts: dict[str, PanTiltSpec]) -> CameraSpec:
    modality = f.req("modality", str)
    if modality not in MODALITIES:
        raise f.error("modality", f"unknown modality {modality!r}", fix=f"use one of: {', '.join(MODALITIES)}")
    frame = f.req("frame", str)
    intrinsics_spec = f.req("intrinsics", str)
    mount = f.req("mount", str)
    nominal = f.opt("nominal", dict)
    radiometry = _radiometry(f.sub("radiometry", required=False), name, modality)
    f.done()
    if mount != "body" and mount not in pan_tilts:
        have = ", ".join(pan_tilts) if pan_tilts else "no entries"
        raise f.error("mount", f"camera '{name}' is mounted on pan-tilt '{mount}' which does not exist; "
                      f"pan_tilts has: {have}", fix="set mount to 'body' or to the name of a pan-tilt")
    if mount == "body" and nominal is None:
        raise f.error("nominal", f"body-mounted camera '{name}' needs a nominal pose",
                      fix="add nominal: {xyz_m: [x, y, z], rpy_rad: [roll, pitch, yaw]} (T_body_cam from drawings)")
    if mount != "body" and nominal is not None:
        raise f.error("nominal", f"camera '{name}' is on pan-tilt '{mount}', whose chain gives its nominal pose",
                      fix=f"remove it and put the camera's pose on the tilt in pan_tilts.{mount}.nominal.T_tilt_cam")
    intrinsics_path, intrinsics = _intrinsics(f, intrinsics_spec)
    T = pose_field(nominal, f.path, f.key("nominal")) if nominal is not None else None
    return CameraSpec(name, modality, frame, intrinsics_path, intrinsics, mount, T, radiometry)


def _radiometry(f: Fields | None, camera: str, modality: str) -> Radiometry | None:
    """``radiometry: {kelvin_per_count, offset_k}`` of a thermal camera (strict: both keys, finite, slope > 0)."""
    if f is None:
        return None
    if modality != "thermal":
        raise f.error(None, f"camera '{camera}' is a {modality} camera; radiometry applies to thermal cameras only",
                      fix="remove the radiometry key, or set modality: thermal")
    slope = f.req("kelvin_per_count", float)
    offset = f.req("offset_k", float)
    f.done()
    if not slope > 0:
        raise f.error("kelvin_per_count", f"must be positive, got {slope}",
                      fix="give kelvin per count (0.01 for centikelvin images: T = 0.01 * count)")
    return Radiometry(slope, offset)


def _intrinsics(f: Fields, spec: str):
    """``(file, CameraModel)`` of a camera's ``intrinsics:`` entry, relative to the robot file: camera_info, OpenCV
    FileStorage YAML/XML, Kalibr camchain ``file.yaml#cam0`` or mrcal ``.cameramodel``
    (:func:`lasercal.model.intrinsics_files.read_intrinsics`)."""
    from .intrinsics_files import read_intrinsics, split_spec

    path = resolve(f.path, split_spec(spec)[0])
    if not path.is_file():
        raise f.error("intrinsics", f"intrinsics file {path} not found",
                      fix="the path is relative to the robot file; a camera_info YAML (make one with 'lasercal "
                          "intrinsics'), an OpenCV FileStorage YAML/XML, a Kalibr camchain.yaml#cam0 or an mrcal "
                          ".cameramodel")
    return path, read_intrinsics(spec, Path(f.path).parent)[1]


def _tolerance(f: Fields) -> dict:
    tol = {k: f.req(k, float) for k in AXES}
    f.done()
    for k, v in tol.items():
        if v <= 0:
            raise f.error(k, f"must be positive, got {v}", fix="give the allowed standard deviation (m or rad)")
    return tol


def robot_from_dict(data, path) -> Robot:
    """Validate a parsed robot description (read from ``path``; relative paths resolve against its folder)."""
    path = Path(path).resolve()
    f = Fields(data, path)
    check_schema_version(f)
    name = f.req("name", str)
    description = f.opt("description", str)
    body_frame = f.opt("body_frame", str, "base_link")
    target, fiducials = _fiducials(f.sub("fiducials"))
    pt = f.sub("pan_tilts", required=False)
    pan_tilts = {}
    if pt is not None:
        for k in pt.mapping:
            pan_tilts[str(k)] = _pan_tilt(str(k), pt.sub(k))
        pt.done()
    cf = f.sub("cameras")
    if not cf.mapping:
        raise cf.error(None, "has no cameras", fix="describe at least one camera")
    cameras = {str(k): _camera(str(k), cf.sub(k), pan_tilts) for k in cf.mapping}
    cf.done()
    rt = f.sub("repeatability_tolerance", required=False)
    tolerance = _tolerance(rt) if rt is not None else None
    f.done()

    frames = {body_frame: "body_frame"}
    for cam in cameras.values():
        if cam.frame in frames:
            raise f.error(f"cameras.{cam.name}.frame", f"frame '{cam.frame}' is also used by {frames[cam.frame]}",
                          fix="give every camera its own frame name (e.g. thermal_optical)")
        frames[cam.frame] = f"cameras.{cam.name}"
    for ptu in pan_tilts.values():
        carried = [c.name for c in cameras.values() if c.mount == ptu.name]
        if len(carried) != 1:
            what = "no camera" if not carried else f"{len(carried)} cameras ({', '.join(carried)})"
            raise f.error(f"pan_tilts.{ptu.name}", f"pan-tilt '{ptu.name}' carries {what}; the chain models one",
                          fix="mount exactly one camera on it (cameras.NAME.mount) or remove it")
    return Robot(path, name, body_frame, target, fiducials, cameras, pan_tilts, tolerance, description)


def load_robot(path) -> Robot:
    """Read and validate ``robots/NAME.yaml`` (and the camera_info files it names)."""
    return robot_from_dict(read_yaml(path), path)
