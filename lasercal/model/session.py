"""A calibration session ``SESSION/session.yaml`` (FORMATS.md): the robot, the scan, and the image captures.

Paths in the file are relative to session.yaml. Pan-tilt angles are radians as reported (or commanded, for a unit
without encoders). Image files are not checked at load: a missing image is reported and skipped by the calibration
(see :meth:`Session.missing_images`).

Picked image points (FORMATS.md): per capture, optional ``picks: {camera: picks/c001_thermal.csv}``; each camera
with picks must also have an image in that capture. The files are read when used (``lasercal validate`` checks
them all and lists every problem, :mod:`lasercal.model.picks` reads them), not when the session is loaded.
``pick_sigma_px`` (optional, top level) is the picking sigma of picks without ``su,sv``.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import InputError
from .picks import DEFAULT_PICK_SIGMA_PX
from .robot import Robot, load_robot
from .targets import TargetSpec, parse_target_spec
from .yamlio import Fields, check_schema_version, identifier, iso_stamp, read_yaml, resolve, write_yaml_atomic

SCAN_EXTENSIONS = (".e57", ".ply", ".pcd", ".las", ".laz", ".xyz", ".txt", ".csv")
SESSION_FILE = "session.yaml"


@dataclass(frozen=True)
class Capture:
    """One capture. ``stamp``: UTC ISO 8601 ending in Z, or None. ``pan_tilt``: ``{ptu: (pan_rad, tilt_rad)}``.
    ``images``: ``{camera: absolute image path}`` (may not exist). ``picks``: ``{camera: absolute picks CSV path}``
    (FORMATS.md "Picked image points"; where a camera has picks, they are its observations in this capture)."""

    id: str
    stamp: str | None
    pan_tilt: dict[str, tuple[float, float]]
    images: dict[str, Path]
    picks: dict[str, Path] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class Session:
    """A validated session. ``path`` is session.yaml, ``root`` its folder; all paths are absolute."""

    path: Path
    root: Path
    robot_path: Path
    robot: Robot
    scan_file: Path
    scan_targets: TargetSpec
    captures: tuple[Capture, ...]
    description: str | None = None
    scan_target_specs: tuple[TargetSpec, ...] = ()
    """Every target kind in the scene: ``scan.targets`` may be one spec (FORMATS.md) or a list of specs (a site
    with spheres, quadrant targets and heated disks); ``scan_targets`` is the first."""
    pick_sigma_px: float = DEFAULT_PICK_SIGMA_PX
    """Standard deviation (px) of an image pick whose file gives no ``su,sv`` (session.yaml ``pick_sigma_px``)."""

    def capture(self, capture_id: str) -> Capture:
        """The capture with this id (KeyError if absent)."""
        for c in self.captures:
            if c.id == capture_id:
                return c
        raise KeyError(capture_id)

    def missing_images(self) -> list[tuple[str, str, Path]]:
        """``(capture_id, camera, path)`` of every image file that does not exist."""
        return [(c.id, cam, p) for c in self.captures for cam, p in c.images.items() if not p.is_file()]


def _stamp(f: Fields):
    value = f.opt("stamp", lambda v, p, k: v)
    if value is None:
        return None
    try:
        return iso_stamp(value)
    except (ValueError, TypeError):
        raise f.error("stamp", f"{value!r} is not an ISO 8601 date and time",
                      fix="write e.g. 2026-12-12T10:00:00.000Z") from None


def _capture(f: Fields, robot: Robot) -> Capture:
    cid = f.req("id", identifier)
    stamp = _stamp(f)
    pf = f.sub("pan_tilt", required=False)
    images_f = f.sub("images")
    picks_f = f.sub("picks", required=False)
    f.done()
    images = {}
    for cam in images_f.mapping:
        if cam not in robot.cameras:
            close = difflib.get_close_matches(str(cam), list(robot.cameras), n=1)
            hint = f" — did you mean '{close[0]}'?" if close else ""
            raise images_f.error(str(cam), f"capture '{cid}' has an image for '{cam}', which is not a camera of "
                                 f"robot '{robot.name}' (cameras: {', '.join(robot.cameras)}){hint}",
                                 fix="use the camera names of the robot file")
        images[str(cam)] = resolve(f.path, images_f.req(cam, str))
    images_f.done()
    if not images:
        raise images_f.error(None, f"capture '{cid}' has no images", fix="add 'CAMERA: path/to/image.png' entries")
    pan_tilt = {}
    if pf is not None:
        for name in pf.mapping:
            if name not in robot.pan_tilts:
                have = ", ".join(robot.pan_tilts) or "none"
                raise pf.error(str(name), f"pan-tilt '{name}' does not exist in robot '{robot.name}' "
                               f"(pan_tilts: {have})", fix="use the pan-tilt names of the robot file")
            a = pf.sub(name)
            pan_tilt[str(name)] = (a.req("pan_rad", float), a.req("tilt_rad", float))
            a.done()
        pf.done()
    for cam in images:
        mount = robot.cameras[cam].mount
        if mount != "body" and mount not in pan_tilt:
            raise f.error("pan_tilt", f"capture '{cid}' images camera '{cam}' on pan-tilt '{mount}' but gives no "
                          f"angles for it", fix=f"add pan_tilt: {{{mount}: {{pan_rad: P, tilt_rad: T}}}}")
    picks = {}
    if picks_f is not None:
        for cam in picks_f.mapping:
            if str(cam) not in images:
                raise picks_f.error(str(cam), f"capture '{cid}' has picks for '{cam}' but no image of it",
                                    fix=f"add images: {{{cam}: path/to/image.png}} to capture '{cid}' (picks are "
                                        f"points of that image), or remove the picks entry")
            picks[str(cam)] = resolve(f.path, picks_f.req(cam, str))
        picks_f.done()
    return Capture(cid, stamp, pan_tilt, images, picks)


def session_from_dict(data, path, robot_path=None, *, require_captures: bool = True) -> Session:
    """Validate a parsed session.yaml (read from ``path``); loads the robot it names, or ``robot_path`` instead
    (``--robot FILE``: a session copied away from its robot file). ``require_captures=False`` accepts
    ``captures: []`` (or none): a session planned before any image is taken (``lasercal plan``)."""
    path = Path(path).resolve()
    f = Fields(data, path)
    check_schema_version(f)
    description = f.opt("description", str)
    pick_sigma_px = f.opt("pick_sigma_px", float, DEFAULT_PICK_SIGMA_PX)
    if not 0.01 <= pick_sigma_px <= 50.0:
        raise f.error("pick_sigma_px", f"{pick_sigma_px} px is not a plausible picking sigma",
                      fix="give the standard deviation of a hand-picked image point in px, e.g. 1.0")
    named = resolve(path, f.req("robot", str))
    if robot_path is not None:
        robot_path = Path(robot_path).expanduser().resolve()
        if not robot_path.is_file():
            raise InputError(f"robot file {robot_path} not found", path=str(robot_path), key="--robot",
                             fix="give the robot description (robots/NAME.yaml)")
    else:
        robot_path = named
    if not robot_path.is_file():
        raise f.error("robot", f"robot file {robot_path} not found",
                      fix="the path is relative to session.yaml; for a session copied elsewhere give --robot FILE")
    robot = load_robot(robot_path)
    s = f.sub("scan")
    scan_file = resolve(path, s.req("file", str))
    raw_targets = s.req("targets", lambda v, p, k: v)
    if isinstance(raw_targets, dict):
        specs = (parse_target_spec(raw_targets, path, s.key("targets")),)
    elif isinstance(raw_targets, list) and raw_targets and all(isinstance(t, dict) for t in raw_targets):
        specs = tuple(parse_target_spec(t, path, f"{s.key('targets')}[{i}]") for i, t in enumerate(raw_targets))
    else:
        raise s.error("targets", f"must be a target spec or a list of them, not {raw_targets!r}",
                      fix="e.g. targets: {kind: sphere, diameter_m: 0.145}")
    kinds = [t.kind for t in specs]
    if "picked" in kinds and len(specs) > 1:
        raise s.error("targets", "a picked-points file cannot be combined with detected kinds",
                      fix="give either {kind: picked, file: ...} or the detected kinds")
    if len(set(kinds)) != len(kinds):
        raise s.error("targets", f"lists a kind twice ({', '.join(kinds)})", fix="give each kind once")
    targets = specs[0]
    s.done()
    if scan_file.suffix.lower() not in SCAN_EXTENSIONS:
        raise s.error("file", f"unknown scan format '{scan_file.suffix}' of {scan_file.name}",
                      fix=f"export the scan as one of: {' '.join(SCAN_EXTENSIONS)}")
    if not scan_file.is_file():
        raise s.error("file", f"scan file {scan_file} not found", fix="the path is relative to session.yaml")
    items = f.req("captures", list) if require_captures else (f.opt("captures", list) or [])
    f.done()
    if not items and require_captures:
        raise f.error("captures", "has no captures", fix="add at least one capture with images")
    captures, seen = [], {}
    for i, item in enumerate(items):
        c = _capture(Fields(item, path, f"captures[{i}]"), robot)
        if c.id in seen:
            raise f.error(f"captures[{i}].id", f"duplicate capture id '{c.id}' (also captures[{seen[c.id]}])",
                          fix="give every capture a unique id")
        seen[c.id] = i
        captures.append(c)
    return Session(path, path.parent, robot_path, robot, scan_file, targets, tuple(captures), description, specs,
                   pick_sigma_px)


def load_session(path_or_dir, robot_path=None, *, require_captures: bool = True) -> Session:
    """Read and validate a session: ``SESSION_DIR`` (its session.yaml) or the path of the YAML file itself;
    ``robot_path`` replaces the robot file the session names (``--robot FILE``). ``require_captures=False``: a
    session without captures yet is accepted (for planning)."""
    path = Path(path_or_dir)
    if path.is_dir():
        path = path / SESSION_FILE
    return session_from_dict(read_yaml(path), path, robot_path, require_captures=require_captures)


def write_session(path, session: dict, header_lines=("lasercal calibration session",)) -> Path:
    """Write a plain session dict in the FORMATS.md layout atomically (for the simulator).

    ``path`` is session.yaml or its folder. Paths in ``session`` should be relative to session.yaml (Path values are
    written as POSIX strings); datetime stamps become ISO strings ending in Z. No validation: call
    :func:`load_session` afterwards to check the result.
    """
    path = Path(path)
    if path.is_dir() or path.suffix == "":
        path = path / SESSION_FILE
    data = {"schema_version": 1, **session}
    captures = []
    for c in data.get("captures", []):
        c = dict(c)
        if c.get("stamp") is not None and not isinstance(c["stamp"], str):
            c["stamp"] = iso_stamp(c["stamp"])
        captures.append(c)
    if "captures" in data:
        data["captures"] = captures
    return write_yaml_atomic(path, data, header_lines=header_lines)
