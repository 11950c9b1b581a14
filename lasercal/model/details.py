"""The calibration's details ``OUT/calibration_details.json``: typed record, strict reader, writer.

``lasercal calibrate`` writes it beside ``calibration.yaml`` (the file name is :data:`DETAILS_NAME`, spelled only
here); the report draws its detections, residuals and diagnostics from it, and ``lasercal check`` takes the refined
targets from it. Layout (schema_version 1, keys in this order)::

    schema_version: 1
    session, robot_file             paths of session.yaml and the robot description
    scan:        file, points (None for picked points), T_body_scan_sigma_at_fiducials {x_m .. yaw_rad},
                 fiducials {id: {residual_m, xyz_body}}, unmatched_fiducials [id], scanners_body [[x, y, z]]
    targets:     {id: {kind, xyz_body [m], sigma_m [m], n_points}}        refined scene targets, body frame
    cameras:     {name: {modality, mount, width, height, K (9, row-major), dist, distortion_model}}
    captures:    {id: {pan_tilt {unit: [pan_rad, tilt_rad]},
                       cameras {name: {image, status "ok" | "skipped" | "flagged", reason,
                                       detections [{uv, sigma_px, kind, target}], reprojected {target: uv},
                                       residuals_px {target: [du, dv]}, rms_px, T_body_cam {xyz_m, quat_xyzw}}}}}
    diagnostics: warnings, skipped [{capture, camera, reason}], outliers [{capture, camera, target, residual_px}],
                 chi2_reduced, variance_factors {camera: factor}, loo_px {target: px},
                 degeneracy [{code, subject, message}],
                 flagged_captures [{capture, camera, code, message, n_detections, chi2, dof, p_value,
                                    margin_chi2}]     (absent in files written before it: read as none)
    joint:       n_observations, n_params, time_s, per_camera {name: {rms_px, worst_px, n_points, n_outliers}}
    command, time, lasercal_version, inputs {label: "sha256:..."}     provenance (added by the command line)

Units: metres, radians, pixels (OpenCV convention, centre of the top-left pixel is (0, 0)); ``T_body_cam`` maps
optical-frame points into the body frame. :func:`load_details` is strict: a missing or mistyped key, an unknown key
or another schema_version is a :class:`~lasercal.errors.ValidationError` naming the file, the dotted key and the fix.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Mapping

import numpy as np

from ..errors import InputError, ValidationError
from ..geometry.pose import AXES, pose_dict
from .yamlio import XYZ, Fields, check_schema_version, identifier, number_list, pose_field, vector, write_bytes_atomic

DETAILS_NAME = "calibration_details.json"
"""File name of the details record, beside ``calibration.yaml`` in the output folder."""
DETAILS_SCHEMA_VERSION = 1
STATUSES = ("ok", "skipped", "flagged")
"""``status`` of an image: used in the joint solve, skipped, or flagged: matched but left out of the chain by the
joint solve's consensus or integrity test (``reason`` says why, :class:`FlaggedCapture`)."""
_FIX = "re-run lasercal calibrate (this file is written by it, not by hand)"
UV = vector(2)


def details_path(out_or_calibration) -> Path:
    """``calibration_details.json`` in an output folder, or beside the given ``calibration.yaml`` (links resolved:
    beside the published version's own file, so the pair read is one run's, :mod:`lasercal.model.history`)."""
    import os

    p = Path(out_or_calibration)
    return (p if p.is_dir() else Path(os.path.realpath(p)).parent) / DETAILS_NAME


# --- the record ------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class FiducialFit:
    """A hull fiducial matched in the scan: registration residual (m) and its body position (3,) (m)."""

    residual_m: float
    xyz_body: np.ndarray


@dataclass(frozen=True)
class ScanDetails:
    """The scan side: the file, its point count (None for picked points), the registration's per-axis sigma at the
    fiducials (``{x_m .. yaw_rad}``), matched and unmatched fiducials, scanner origins in the body frame (K, 3)."""

    file: str
    points: int | None
    T_body_scan_sigma_at_fiducials: dict
    fiducials: dict[str, FiducialFit]
    unmatched_fiducials: tuple[str, ...]
    scanners_body: np.ndarray


@dataclass(frozen=True)
class TargetDetails:
    """A refined scene target: kind, centre (3,) and per-axis sigma (3,) in the body frame (m), scan points."""

    kind: str
    xyz_body: np.ndarray
    sigma_m: np.ndarray
    n_points: int


@dataclass(frozen=True)
class CameraDetails:
    """The intrinsics a camera was calibrated with: ``K`` (3, 3), ``dist`` (n,), image size in px."""

    modality: str
    mount: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray
    distortion_model: str


@dataclass(frozen=True)
class DetectionDetails:
    """One detection in an image: ``uv`` (2,) px, ``sigma_px`` (2,), kind, and the target id it was matched to
    (None: matched to no target)."""

    uv: np.ndarray
    sigma_px: np.ndarray
    kind: str
    target: str | None = None


@dataclass(frozen=True)
class ImageDetails:
    """One camera's image of one capture.

    status : "ok" (used in the joint solve), "skipped" or "flagged" (left out by the joint solve; ``reason`` says why)
    detections : every detection kept; reprojected : {target: uv (2,)} of the refined targets inside the image
    residuals_px : {target: (du, dv)} detection minus reprojection; rms_px : RMS over the inliers;
    T_body_cam : (4, 4) the joint estimate at this capture, or None when skipped
    """

    image: str
    status: str
    reason: str | None = None
    detections: tuple[DetectionDetails, ...] = ()
    reprojected: dict[str, np.ndarray] = field(default_factory=dict)
    residuals_px: dict[str, np.ndarray] = field(default_factory=dict)
    rms_px: float | None = None
    T_body_cam: np.ndarray | None = None

    @property
    def used(self) -> bool:
        return self.status == "ok"


@dataclass(frozen=True)
class CaptureDetails:
    """One capture: the reported ``pan_tilt`` angles ``{unit: (pan_rad, tilt_rad)}`` and its images by camera."""

    pan_tilt: dict[str, tuple[float, float]]
    cameras: dict[str, ImageDetails]


@dataclass(frozen=True)
class SkippedImage:
    capture: str
    camera: str
    reason: str


@dataclass(frozen=True)
class Outlier:
    """A detection the joint solve rejected, with its residual's length (px)."""

    capture: str
    camera: str
    target: str
    residual_px: float


@dataclass(frozen=True)
class Degeneracy:
    """A poorly determined quantity (:mod:`lasercal.solve.diagnostics`): code, what it concerns, the message."""

    code: str
    subject: str
    message: str


@dataclass(frozen=True)
class FlaggedCapture:
    """A capture of one camera the joint solve left out (:class:`lasercal.solve.integrity.CaptureFlag`): code
    ("ambiguous", "unsupported", "integrity"), message, its detections, and the test's chi2 / dof / p-value or the
    ambiguity's margin chi2 (None when not applicable)."""

    capture: str
    camera: str
    code: str
    message: str
    n_detections: int
    chi2: float | None = None
    dof: int | None = None
    p_value: float | None = None
    margin_chi2: float | None = None


@dataclass(frozen=True)
class Diagnostics:
    """warnings; skipped images; outliers; the joint fit's reduced chi-square; per-camera variance factors applied
    to the detection covariances; leave-one-target-out reprojection error per target (px); degeneracy warnings;
    the captures the joint solve left out."""

    warnings: tuple[str, ...] = ()
    skipped: tuple[SkippedImage, ...] = ()
    outliers: tuple[Outlier, ...] = ()
    chi2_reduced: float | None = None
    variance_factors: dict[str, float] = field(default_factory=dict)
    loo_px: dict[str, float] = field(default_factory=dict)
    degeneracy: tuple[Degeneracy, ...] = ()
    flagged_captures: tuple[FlaggedCapture, ...] = ()


@dataclass(frozen=True)
class CameraFit:
    """A camera's residuals in the joint solve: RMS and worst (px) over the inliers, points, outliers."""

    rms_px: float
    worst_px: float
    n_points: int
    n_outliers: int


@dataclass(frozen=True)
class JointDetails:
    """Size and time of the joint solve, and its fit per camera."""

    n_observations: int
    n_params: int
    time_s: float
    per_camera: dict[str, CameraFit] = field(default_factory=dict)


@dataclass(frozen=True)
class Provenance:
    """The exact command, the time (UTC ISO), the lasercal version and the SHA-256 of every input."""

    command: str
    time: str
    lasercal_version: str
    inputs: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class CalibrationDetails:
    """Everything about one calibration run beyond calibration.yaml (module docstring: the layout).

    ``provenance`` is None for a record made by the library alone; the command line adds it before writing.
    """

    session: str
    robot_file: str
    scan: ScanDetails
    targets: dict[str, TargetDetails]
    cameras: dict[str, CameraDetails]
    captures: dict[str, CaptureDetails]
    diagnostics: Diagnostics
    joint: JointDetails
    provenance: Provenance | None = None

    def image(self, capture: str, camera: str) -> ImageDetails | None:
        """The details of one image, or None when the capture has no image of ``camera``."""
        cap = self.captures.get(capture)
        return None if cap is None else cap.cameras.get(camera)


# --- writing -------------------------------------------------------------------------------------------------------

def _floats(v) -> list:
    return [float(x) for x in np.asarray(v, dtype=np.float64).ravel()]


def _opt_float(v):
    return None if v is None else float(v)


def _image_dict(im: ImageDetails) -> dict:
    return {"image": im.image, "status": im.status, "reason": im.reason,
            "detections": [{"uv": _floats(d.uv), "sigma_px": _floats(d.sigma_px), "kind": d.kind, "target": d.target}
                           for d in im.detections],
            "reprojected": {t: _floats(uv) for t, uv in im.reprojected.items()},
            "residuals_px": {t: _floats(r) for t, r in im.residuals_px.items()},
            "rms_px": _opt_float(im.rms_px),
            "T_body_cam": None if im.T_body_cam is None else pose_dict(im.T_body_cam)}


def _flag_dict(f: FlaggedCapture) -> dict:
    return {"capture": f.capture, "camera": f.camera, "code": f.code, "message": f.message,
            "n_detections": int(f.n_detections), "chi2": _opt_float(f.chi2),
            "dof": None if f.dof is None else int(f.dof), "p_value": _opt_float(f.p_value),
            "margin_chi2": _opt_float(f.margin_chi2)}


def details_to_dict(details: CalibrationDetails) -> dict:
    """The JSON layout of the module docstring, in its key order, as plain Python values."""
    s, g, j = details.scan, details.diagnostics, details.joint
    out = {
        "schema_version": DETAILS_SCHEMA_VERSION, "session": details.session, "robot_file": details.robot_file,
        "scan": {"file": s.file, "points": s.points,
                 "T_body_scan_sigma_at_fiducials": {k: float(s.T_body_scan_sigma_at_fiducials[k]) for k in AXES},
                 "fiducials": {fid: {"residual_m": float(f.residual_m), "xyz_body": _floats(f.xyz_body)}
                               for fid, f in s.fiducials.items()},
                 "unmatched_fiducials": list(s.unmatched_fiducials),
                 "scanners_body": [_floats(p) for p in np.asarray(s.scanners_body, float).reshape(-1, 3)]},
        "targets": {tid: {"kind": t.kind, "xyz_body": _floats(t.xyz_body), "sigma_m": _floats(t.sigma_m),
                          "n_points": int(t.n_points)} for tid, t in details.targets.items()},
        "cameras": {n: {"modality": c.modality, "mount": c.mount, "width": int(c.width), "height": int(c.height),
                        "K": _floats(c.K), "dist": _floats(c.dist), "distortion_model": c.distortion_model}
                    for n, c in details.cameras.items()},
        "captures": {cid: {"pan_tilt": {p: [float(a[0]), float(a[1])] for p, a in c.pan_tilt.items()},
                           "cameras": {cam: _image_dict(im) for cam, im in c.cameras.items()}}
                     for cid, c in details.captures.items()},
        "diagnostics": {"warnings": list(g.warnings),
                        "skipped": [{"capture": k.capture, "camera": k.camera, "reason": k.reason} for k in g.skipped],
                        "outliers": [{"capture": o.capture, "camera": o.camera, "target": o.target,
                                      "residual_px": float(o.residual_px)} for o in g.outliers],
                        "chi2_reduced": _opt_float(g.chi2_reduced),
                        "variance_factors": {c: float(f) for c, f in g.variance_factors.items()},
                        "loo_px": {t: float(v) for t, v in g.loo_px.items()},
                        "degeneracy": [{"code": d.code, "subject": d.subject, "message": d.message}
                                       for d in g.degeneracy],
                        "flagged_captures": [_flag_dict(f) for f in g.flagged_captures]},
        "joint": {"n_observations": int(j.n_observations), "n_params": int(j.n_params), "time_s": float(j.time_s),
                  "per_camera": {c: {"rms_px": float(s.rms_px), "worst_px": float(s.worst_px),
                                     "n_points": int(s.n_points), "n_outliers": int(s.n_outliers)}
                                 for c, s in j.per_camera.items()}},
    }
    if details.provenance is not None:
        p = details.provenance
        out.update({"command": p.command, "time": p.time, "lasercal_version": p.lasercal_version,
                    "inputs": dict(p.inputs)})
    return out


def details_bytes(details: CalibrationDetails, path=DETAILS_NAME) -> bytes:
    """The file's content (indented JSON). Raises ValidationError naming the key of a NaN / inf, and checks that
    what it would write reads back."""
    from .yamlio import require_finite

    data = details_to_dict(details)
    require_finite(data, path)
    details_from_dict(data, path)
    return json.dumps(data, indent=1).encode()


def write_details(path, details: CalibrationDetails) -> Path:
    """Write ``details`` atomically to ``path`` (normally ``OUT/calibration_details.json``)."""
    return write_bytes_atomic(path, details_bytes(details, path))


# --- reading ---------------------------------------------------------------------------------------------------------

def _sub_items(f: Fields, name: str):
    """(key, Fields) of every entry of the mapping ``name`` (each entry a mapping)."""
    m = f.sub(name)
    return m, [(identifier(k, m.path, m.key(str(k))), m.sub(k)) for k in list(m.mapping)]


def _read_list(f: Fields, name: str) -> list:
    return f.req(name, list)


def _text(value, path: str, key: str) -> str:
    if not isinstance(value, str):
        raise ValidationError(f"expected a string, got {value!r}", path=path, key=key, fix=_FIX)
    return value


def _mapping_of(f: Fields, name: str, checker) -> dict:
    m = f.sub(name)
    out = {identifier(k, m.path, m.key(str(k))): m.req(k, checker) for k in list(m.mapping)}
    m.done()
    return out


def _entry(items: list, i: int, f: Fields, name: str) -> Fields:
    return Fields(items[i], f.path, f"{f.key(name)}[{i}]")


def _read_sigma(f: Fields, name: str) -> dict:
    s = f.sub(name)
    out = {k: s.req(k, float) for k in AXES}
    s.done()
    return out


def _read_scan(f: Fields) -> ScanDetails:
    s = f.sub("scan")
    file = s.req("file", str)
    points = s.opt("points", int)
    sigma = _read_sigma(s, "T_body_scan_sigma_at_fiducials")
    fm, entries = _sub_items(s, "fiducials")
    fiducials = {}
    for fid, e in entries:
        fiducials[fid] = FiducialFit(e.req("residual_m", float), e.req("xyz_body", XYZ))
        e.done()
    fm.done()
    unmatched = tuple(identifier(v, s.path, f"{s.key('unmatched_fiducials')}[{i}]")
                      for i, v in enumerate(_read_list(s, "unmatched_fiducials")))
    origins = _read_list(s, "scanners_body")
    scanners = np.array([XYZ(v, s.path, f"{s.key('scanners_body')}[{i}]") for i, v in enumerate(origins)],
                        dtype=np.float64).reshape(-1, 3)
    s.done()
    return ScanDetails(file, points, sigma, fiducials, unmatched, scanners)


def _read_targets(f: Fields) -> dict[str, TargetDetails]:
    tm, entries = _sub_items(f, "targets")
    out = {}
    for tid, e in entries:
        out[tid] = TargetDetails(e.req("kind", str), e.req("xyz_body", XYZ), e.req("sigma_m", XYZ),
                                 e.req("n_points", int))
        e.done()
    tm.done()
    return out


def _read_cameras(f: Fields) -> dict[str, CameraDetails]:
    cm, entries = _sub_items(f, "cameras")
    out = {}
    for name, e in entries:
        out[name] = CameraDetails(e.req("modality", str), e.req("mount", str), e.req("width", int),
                                  e.req("height", int), e.req("K", vector(9)).reshape(3, 3), e.req("dist", number_list),
                                  e.req("distortion_model", str))
        e.done()
    cm.done()
    return out


def _read_image(e: Fields) -> ImageDetails:
    image, status = e.req("image", str), e.req("status", str)
    if status not in STATUSES:
        raise e.error("status", f"is {status!r}; expected one of {', '.join(STATUSES)}", fix=_FIX)
    reason = e.opt("reason", str)
    items = _read_list(e, "detections")
    dets = []
    for i in range(len(items)):
        d = _entry(items, i, e, "detections")
        target = d.opt("target", identifier)
        dets.append(DetectionDetails(d.req("uv", UV), d.req("sigma_px", UV), d.req("kind", str), target))
        d.done()
    reprojected = _mapping_of(e, "reprojected", UV)
    residuals = _mapping_of(e, "residuals_px", UV)
    rms = e.opt("rms_px", float)
    T = e.opt("T_body_cam", dict)
    T = None if T is None else pose_field(T, e.path, e.key("T_body_cam"), allow_rpy=False)
    e.done()
    return ImageDetails(image, status, reason, tuple(dets), reprojected, residuals, rms, T)


def _read_captures(f: Fields) -> dict[str, CaptureDetails]:
    cm, entries = _sub_items(f, "captures")
    out = {}
    for cid, e in entries:
        angles = {p: (float(a[0]), float(a[1])) for p, a in _mapping_of(e, "pan_tilt", UV).items()}
        im, images = _sub_items(e, "cameras")
        cameras = {cam: _read_image(i) for cam, i in images}
        im.done()
        e.done()
        out[cid] = CaptureDetails(angles, cameras)
    cm.done()
    return out


def _read_records(f: Fields, name: str, cls, kinds: Mapping[str, object]) -> tuple:
    items = _read_list(f, name)
    out = []
    for i in range(len(items)):
        e = _entry(items, i, f, name)
        out.append(cls(**{k: e.req(k, kind) for k, kind in kinds.items()}))
        e.done()
    return tuple(out)


def _read_diagnostics(f: Fields) -> Diagnostics:
    g = f.sub("diagnostics")
    warnings = tuple(_text(w, g.path, f"{g.key('warnings')}[{i}]") for i, w in enumerate(_read_list(g, "warnings")))
    skipped = _read_records(g, "skipped", SkippedImage, {"capture": identifier, "camera": str, "reason": str})
    outliers = _read_records(g, "outliers", Outlier, {"capture": identifier, "camera": str, "target": identifier,
                                                      "residual_px": float})
    chi2 = g.opt("chi2_reduced", float)
    factors = _mapping_of(g, "variance_factors", float)
    loo = _mapping_of(g, "loo_px", float)
    degeneracy = _read_records(g, "degeneracy", Degeneracy, {"code": str, "subject": str, "message": str})
    flagged = _read_flags(g) if g.has("flagged_captures") else ()
    g.done()
    return Diagnostics(warnings, skipped, outliers, chi2, factors, loo, degeneracy, flagged)


def _read_flags(g: Fields) -> tuple[FlaggedCapture, ...]:
    items = _read_list(g, "flagged_captures")
    out = []
    for i in range(len(items)):
        e = _entry(items, i, g, "flagged_captures")
        out.append(FlaggedCapture(e.req("capture", identifier), e.req("camera", str), e.req("code", str),
                                  e.req("message", str), e.req("n_detections", int), e.opt("chi2", float),
                                  e.opt("dof", int), e.opt("p_value", float), e.opt("margin_chi2", float)))
        e.done()
    return tuple(out)


def _read_joint(f: Fields) -> JointDetails:
    j = f.sub("joint")
    n_obs, n_params, time_s = j.req("n_observations", int), j.req("n_params", int), j.req("time_s", float)
    pm, entries = _sub_items(j, "per_camera")
    per_camera = {}
    for cam, e in entries:
        per_camera[cam] = CameraFit(e.req("rms_px", float), e.req("worst_px", float), e.req("n_points", int),
                                    e.req("n_outliers", int))
        e.done()
    pm.done()
    j.done()
    return JointDetails(n_obs, n_params, time_s, per_camera)


def _read_provenance(f: Fields) -> Provenance | None:
    keys = [fl.name for fl in fields(Provenance)]
    present = [k for k in keys if f.has(k)]
    if not present:
        for k in keys:
            f.opt(k)
        return None
    command, time, version = f.req("command", str), f.req("time", str), f.req("lasercal_version", str)
    return Provenance(command, time, version, _mapping_of(f, "inputs", str))


def details_from_dict(data, path) -> CalibrationDetails:
    """Validate a parsed calibration_details.json (``path`` is used in messages)."""
    path = str(path)
    f = Fields(data, path)
    if f.has("schema_version") and f.mapping["schema_version"] != DETAILS_SCHEMA_VERSION:
        v = f.mapping["schema_version"]
        raise f.error("schema_version", f"schema_version {v!r} is not supported (this lasercal reads "
                      f"{DETAILS_SCHEMA_VERSION})", fix="use the lasercal version that made the calibration, or "
                      "re-run lasercal calibrate")
    check_schema_version(f, DETAILS_SCHEMA_VERSION)
    session, robot_file = f.req("session", str), f.req("robot_file", str)
    out = CalibrationDetails(session, robot_file, _read_scan(f), _read_targets(f), _read_cameras(f),
                             _read_captures(f), _read_diagnostics(f), _read_joint(f), _read_provenance(f))
    f.done()
    return out


def load_details(path) -> CalibrationDetails:
    """Read and validate ``calibration_details.json``.

    Raises :class:`InputError` for a missing or unreadable file or invalid JSON, :class:`ValidationError` (naming
    the dotted key) for content that does not follow the layout.
    """
    path = Path(path)
    from .files import read_text

    if not path.exists():
        raise InputError("file not found", path=str(path),
                         fix=f"give the output folder of lasercal calibrate (it writes {DETAILS_NAME} beside "
                             "calibration.yaml), or re-run lasercal calibrate")
    text = read_text(path, "calibration details")   # regular files only, bounded size, UTF-8
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"is not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})", path=str(path),
                         fix=_FIX) from None
    if not isinstance(data, dict):
        raise ValidationError("top level is not a JSON object", path=str(path), fix=_FIX)
    return details_from_dict(data, path)
