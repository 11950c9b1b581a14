"""The calibration result ``OUT/calibration.yaml`` (FORMATS.md "Result"): typed records, strict reader, writer.

Frames: ``T_body_scan`` maps scan-frame points into the body frame; ``T_body_cam`` maps optical-frame points into
the body frame; pan-tilt chains as in :mod:`lasercal.geometry.pantilt`. ``sigma`` holds standard deviations
``{x_m, y_m, z_m, roll_rad, pitch_rad, yaw_rad}`` (metres, radians about the body axes); ``rms_px`` is the RMS
reprojection error in pixels. A camera on a pan-tilt has no fixed ``T_body_cam`` (None): evaluate its chain.

Beyond the contract, lasercal writes three top-level keys after ``captures``, read into typed fields:
``robot_file`` (the robot description the calibration was made with: :attr:`Calibration.robot_file`),
``covariance`` (``{order: COVARIANCE_ORDER_TEXT, <fixed camera>: 6x6}``: :attr:`CameraResult.cov`) and
``pan_tilt_covariance`` (per pan-tilt, the covariance of its chain's parameters jointly with the registration's
rigid error: :class:`ChainCovariance`, :attr:`Calibration.pan_tilt_cov`), from which :meth:`Calibration.pose_cov`
gives a pan-tilt camera's 6x6 covariance at any angles. Any other top-level key is kept as it is in
``Calibration.extra`` and written after those; so are further keys of ``generated``; all other sections are
strict. The writer refuses NaN / inf anywhere, and checks that what it writes
loads back.
"""

from __future__ import annotations

import datetime as _dt
import shlex
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from .. import __version__
from ..errors import InputError
from ..geometry.lie import pivot_motion_jacobian
from ..geometry.pantilt import CHAIN_COMPONENTS, PanTiltChain, chain_pose_jacobian_full
from ..geometry.pose import AXES, pose_dict
from ..provenance import command_line
from .yamlio import (Fields, check_schema_version, identifier, number_list, pose_field, read_pose, read_yaml,
                     require_finite, vector, write_bytes_atomic, yaml_bytes)

CONTRACT_KEYS = ("schema_version", "robot", "body_frame", "generated", "T_body_scan", "cameras", "pan_tilts",
                 "captures")
CHAIN_KEYS = ("T_body_pan", "T_pan_tilt", "T_tilt_cam")
TYPED_EXTRA_KEYS = ("robot_file", "covariance", "pan_tilt_covariance")
"""Top-level keys beyond the contract that have typed fields (never in ``Calibration.extra``)."""
COVARIANCE_ORDER_TEXT = "x y z rotX rotY rotZ (REP 103), body axes"
"""``covariance.order``: rows and columns of every 6x6 block, metres and radians (a small rotation about the body
axes, FORMATS.md deviation), as geometry_msgs/PoseWithCovariance orders them."""


REGISTRATION_COMPONENTS = tuple(f"registration.{a}" for a in ("x", "y", "z", "roll", "pitch", "yaw"))
"""The registration's rigid error as parameters of a :class:`ChainCovariance`: every scan target moved by
``p -> c + exp(w) (p - c) + v`` about the pivot ``c`` (the fiducials' centroid), ``v`` (x y z, m) then ``w`` (roll
pitch yaw, rad, body axes): the deviation of T_body_scan at the fiducials (scan/register.py ``cov_at_fiducials``)."""
CHAIN_COVARIANCE_CONVENTION = ("right perturbation of each chain factor, T = T0 @ [exp(w), v] (rx ry rz: w, rad; "
                               "tx ty tz: v, m; the factor's child frame); registration.*: rigid error of the scan "
                               "targets about registration_pivot_body_m (x y z m, roll pitch yaw rad, body axes)")
"""``pan_tilt_covariance.<ptu>.convention``: what the parameters of :class:`ChainCovariance` mean."""


@dataclass(frozen=True, eq=False)
class ChainCovariance:
    """The covariance of one pan-tilt chain's parameters, jointly with the registration's rigid error.

    parameters : names, each one of :data:`lasercal.geometry.pantilt.CHAIN_COMPONENTS` (a right perturbation of
        that factor of the chain as stored in calibration.yaml) or of :data:`REGISTRATION_COMPONENTS`. Components
        not listed are held fixed: the four gauge freedoms of a two-axis unit (a turn about / slide along each joint
        axis), which no pose of the camera depends on.
    matrix : (n, n) covariance of those parameters (m, rad), n = len(parameters)
    registration_pivot_body : (3,) pivot of the registration components (body frame, m); None without them

    The camera's pose covariance at angles (pan, tilt) is ``J C J^T`` with ``J`` (6, n) the derivative of its
    per-axis deviation (x y z roll pitch yaw, body axes) with respect to the parameters: that of the chain
    (:func:`lasercal.geometry.pantilt.chain_pose_jacobian_full`) and of the rigid motion about the pivot
    (:func:`lasercal.geometry.lie.pivot_motion_jacobian`).
    """

    parameters: tuple[str, ...]
    matrix: np.ndarray
    registration_pivot_body: np.ndarray | None = None

    def __post_init__(self):
        M = np.asarray(self.matrix, dtype=np.float64)
        n = len(self.parameters)
        if M.shape != (n, n):
            raise ValueError(f"matrix.shape={M.shape} but expected ({n}, {n}) for {n} parameters")
        unknown = [p for p in self.parameters if p not in CHAIN_COMPONENTS and p not in REGISTRATION_COMPONENTS]
        if unknown or len(set(self.parameters)) != n:
            raise ValueError(f"parameters {list(self.parameters)} has unknown or repeated names {unknown}")
        if self.has_registration and self.registration_pivot_body is None:
            raise ValueError("registration components need registration_pivot_body")
        object.__setattr__(self, "parameters", tuple(self.parameters))
        object.__setattr__(self, "matrix", 0.5 * (M + M.T))
        if self.registration_pivot_body is not None:
            object.__setattr__(self, "registration_pivot_body",
                               np.asarray(self.registration_pivot_body, dtype=np.float64).reshape(3))

    @property
    def has_registration(self) -> bool:
        return any(p in REGISTRATION_COMPONENTS for p in self.parameters)

    def jacobian(self, chain: PanTiltChain, pan_rad: float, tilt_rad: float) -> tuple[np.ndarray, np.ndarray]:
        """``(T_body_cam (4, 4), J (6, n))``: the camera pose at the angles and d(its deviation) / d(parameters)."""
        T, G, _ = chain_pose_jacobian_full(chain, float(pan_rad), float(tilt_rad))
        A = (pivot_motion_jacobian(T[:3, 3], self.registration_pivot_body) if self.has_registration else None)
        cols = [G[:, CHAIN_COMPONENTS.index(p)] if p in CHAIN_COMPONENTS else A[:, REGISTRATION_COMPONENTS.index(p)]
                for p in self.parameters]
        return T, np.column_stack(cols)

    def pose_cov(self, chain: PanTiltChain, pan_rad: float, tilt_rad: float) -> tuple[np.ndarray, np.ndarray]:
        """``(T_body_cam (4, 4), cov (6, 6))`` of the camera at the angles (as the unit reports them, rad)."""
        T, J = self.jacobian(chain, pan_rad, tilt_rad)
        cov = J @ self.matrix @ J.T
        return T, 0.5 * (cov + cov.T)

    def with_zero_offsets(self, pan_offset_rad: float, tilt_offset_rad: float) -> "ChainCovariance":
        """The same covariance for the chain with zero offsets folded in (``T_body_pan' = T_body_pan Rz(a)``,
        ``T_pan_tilt' = T_pan_tilt Ry(b)``, :func:`lasercal.pipeline.check.corrected_calibration`): a right
        perturbation ``[exp(w), v]`` of a factor is ``[exp(R^T w), R^T v]`` of the factor times ``R``. ``Rz`` keeps
        the pan gauge (rz, tz) and ``Ry`` the tilt gauge (ry, ty) apart from the free components, exactly."""
        from ..geometry.pose import rot_y, rot_z

        turn = {"T_body_pan": rot_z(float(pan_offset_rad))[:3, :3].T,
                "T_pan_tilt": rot_y(float(tilt_offset_rad))[:3, :3].T}
        n = len(self.parameters)
        L = np.eye(n)
        index = {p: i for i, p in enumerate(self.parameters)}
        for factor, M in turn.items():
            for kind in ("r", "t"):
                names = [f"{factor}.{kind}{a}" for a in "xyz"]
                for a, na in enumerate(names):
                    for b, nb in enumerate(names):
                        if na in index and nb in index:
                            L[index[na], index[nb]] = M[a, b]
                        elif (na in index) != (nb in index) and abs(M[a, b]) > 1e-15:
                            raise ValueError(f"{nb} is held fixed but {factor} turned by the offset mixes it with "
                                             f"{na}")
        return ChainCovariance(self.parameters, L @ self.matrix @ L.T, self.registration_pivot_body)


@dataclass(frozen=True, eq=False)
class CameraResult:
    """The joint estimate of one camera. ``T_body_cam`` (4, 4) for mount 'body', None on a pan-tilt.

    cov : (6, 6) float or None, covariance of ``T_body_cam`` in :data:`COVARIANCE_ORDER_TEXT` order (m, rad; the
        registration's uncertainty included); fixed cameras only (a pan-tilt camera's depends on the angles).
    """

    frame: str
    mount: str
    T_body_cam: np.ndarray | None
    sigma: dict | None = None
    rms_px: float | None = None
    cov: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class CaptureResult:
    """One capture's own estimate of one camera (what a repeatability test compares)."""

    T_body_cam: np.ndarray
    sigma: dict | None
    rms_px: float | None
    n_points: int


@dataclass(frozen=True, eq=False)
class Calibration:
    """A calibration result. ``captures``: ``{capture_id: {camera: CaptureResult}}``; ``robot_file``: path of the
    robot description it was made with (absolute, or relative to the calibration file's folder), or None;
    ``pan_tilt_cov``: ``{pan-tilt: ChainCovariance}`` (the uncertainty of its cameras at any angles)."""

    robot: str
    body_frame: str
    generated: dict
    T_body_scan: np.ndarray
    T_body_scan_rms_m: float
    cameras: dict[str, CameraResult]
    pan_tilts: dict[str, PanTiltChain] = field(default_factory=dict)
    captures: dict[str, dict[str, CaptureResult]] = field(default_factory=dict)
    extra: dict = field(default_factory=dict)
    robot_file: str | None = None
    pan_tilt_cov: dict[str, ChainCovariance] = field(default_factory=dict)

    def T_body_cam(self, camera: str, pan_rad: float = 0.0, tilt_rad: float = 0.0) -> np.ndarray:
        """(4, 4) calibrated T_body_cam; for a pan-tilt camera the chain at the given angles (radians)."""
        if camera not in self.cameras:
            raise InputError(f"calibration of '{self.robot}' has no camera '{camera}'",
                             fix=f"use one of: {', '.join(self.cameras)}")
        cam = self.cameras[camera]
        if cam.mount == "body":
            return np.array(cam.T_body_cam, dtype=np.float64)
        return self.pan_tilts[cam.mount].T_body_cam(pan_rad, tilt_rad)

    def pose_cov(self, camera: str, pan_rad: float = 0.0, tilt_rad: float = 0.0
                 ) -> tuple[np.ndarray, np.ndarray | None]:
        """``(T_body_cam (4, 4), cov (6, 6) or None)``: a camera's pose and its covariance (x y z m, roll pitch yaw
        rad, body axes; the registration's uncertainty included), a pan-tilt camera at the given angles (as the unit
        reports them, rad). None when the calibration has no covariance for it (written by an older lasercal)."""
        T = self.T_body_cam(camera, pan_rad, tilt_rad)
        cam = self.cameras[camera]
        if cam.mount == "body":
            return T, None if cam.cov is None else np.array(cam.cov, dtype=np.float64)
        cc = self.pan_tilt_cov.get(cam.mount)
        if cc is None:
            return T, None
        return cc.pose_cov(self.pan_tilts[cam.mount], pan_rad, tilt_rad)

    def to_dict(self) -> dict:
        """The FORMATS.md layout, in its key order (schema_version first), as plain Python values."""
        out = {"schema_version": 1, "robot": self.robot, "body_frame": self.body_frame,
               "generated": dict(self.generated),
               "T_body_scan": _pose(self.T_body_scan, rms_m=float(self.T_body_scan_rms_m)), "cameras": {}}
        for name, cam in self.cameras.items():
            d = {"frame": cam.frame, "mount": cam.mount}
            if cam.T_body_cam is not None:
                d["T_body_cam"] = _pose(cam.T_body_cam)
            if cam.sigma is not None:
                d["sigma"] = _sigma(cam.sigma)
            if cam.rms_px is not None:
                d["rms_px"] = float(cam.rms_px)
            out["cameras"][name] = d
        out["pan_tilts"] = {name: {k: _pose(getattr(chain, k)) for k in CHAIN_KEYS}
                            for name, chain in self.pan_tilts.items()}
        out["captures"] = {cid: {cam: _capture_dict(r) for cam, r in per_cam.items()}
                           for cid, per_cam in self.captures.items()}
        out.update(self.beyond_contract())
        return out

    def beyond_contract(self) -> dict:
        """The top-level keys written after the FORMATS.md ones: ``robot_file``, ``covariance``, then ``extra``."""
        out = {}
        if self.robot_file is not None:
            out["robot_file"] = str(self.robot_file)
        covs = {name: np.asarray(cam.cov, dtype=np.float64).tolist() for name, cam in self.cameras.items()
                if cam.cov is not None}
        if covs:
            out["covariance"] = {"order": COVARIANCE_ORDER_TEXT, **covs}
        if self.pan_tilt_cov:
            out["pan_tilt_covariance"] = {name: _chain_cov_dict(cc) for name, cc in self.pan_tilt_cov.items()}
        for k, v in self.extra.items():
            if k in CONTRACT_KEYS or k in TYPED_EXTRA_KEYS:
                raise ValueError(f"Calibration.extra key {k!r} collides with a FORMATS.md key or a typed field")
            out[k] = v
        return out


def _chain_cov_dict(cc: ChainCovariance) -> dict:
    d = {"convention": CHAIN_COVARIANCE_CONVENTION, "parameters": list(cc.parameters)}
    if cc.registration_pivot_body is not None:
        d["registration_pivot_body_m"] = [float(v) for v in cc.registration_pivot_body]
    d["matrix"] = np.asarray(cc.matrix, dtype=np.float64).tolist()
    return d


def _pose(T, **extra) -> dict:
    T = np.asarray(T, dtype=np.float64)
    if not np.isfinite(T).all():  # keep the NaNs visible so require_finite names the key
        return {"xyz_m": [float(v) for v in T[:3, 3]], "quat_xyzw": [float("nan")] * 4, **extra}
    return pose_dict(T, **extra)


def _sigma(sigma) -> dict:
    return {k: float(sigma[k]) for k in AXES} if sigma is not None else None


def _capture_dict(r: CaptureResult) -> dict:
    d = {"T_body_cam": _pose(r.T_body_cam)}
    if r.sigma is not None:
        d["sigma"] = _sigma(r.sigma)
    if r.rms_px is not None:
        d["rms_px"] = float(r.rms_px)
    d["n_points"] = int(r.n_points)
    return d


# --- reading ---------------------------------------------------------------------------------------------------------

def _read_sigma(f: Fields, name: str) -> dict | None:
    s = f.sub(name, required=False)
    if s is None:
        return None
    sigma = {k: s.req(k, float) for k in AXES}
    s.done()
    for k, v in sigma.items():
        if v < 0:
            raise s.error(k, f"a standard deviation cannot be negative, got {v}", fix="check the writer")
    return sigma


def _nonneg(f: Fields, name: str, kind=float, required=False):
    v = f.req(name, kind) if required else f.opt(name, kind)
    if v is not None and v < 0:
        raise f.error(name, f"cannot be negative, got {v}", fix="check the writer")
    return v


def calibration_from_dict(data, path) -> Calibration:
    """Validate a parsed calibration.yaml (``path`` is used in messages)."""
    path = str(path)
    f = Fields(data, path)
    check_schema_version(f)
    robot, body_frame = f.req("robot", str), f.req("body_frame", str)
    g = f.sub("generated", required=False)
    generated = {}
    if g is not None:
        for k in ("time", "lasercal_version", "command"):
            g.opt(k, str)
        generated = dict(g.mapping)  # provenance: further keys are kept as they are
    s = f.sub("T_body_scan")
    T_body_scan = read_pose(s, allow_rpy=False)
    rms_m = _nonneg(s, "rms_m", required=True)
    s.done()

    pan_tilts = {}
    pf = f.sub("pan_tilts", required=False)
    if pf is not None:
        for name in pf.mapping:
            c = pf.sub(name)
            pan_tilts[str(name)] = PanTiltChain(**{k: pose_field(c.req(k, dict), path, c.key(k), allow_rpy=False)
                                                   for k in CHAIN_KEYS})
            c.done()
        pf.done()

    cameras = {}
    cf = f.sub("cameras")
    for name in cf.mapping:
        c = cf.sub(name)
        frame, mount = c.req("frame", str), c.req("mount", str)
        T = c.opt("T_body_cam", dict)
        sigma, rms_px = _read_sigma(c, "sigma"), _nonneg(c, "rms_px")
        c.done()
        if mount == "body" and T is None:
            raise c.error("T_body_cam", f"body-mounted camera '{name}' has no pose", fix="re-run lasercal calibrate")
        if mount != "body" and mount not in pan_tilts:
            raise c.error("mount", f"camera '{name}' is on pan-tilt '{mount}' which is not in pan_tilts "
                          f"(has: {', '.join(pan_tilts) or 'none'})", fix="re-run lasercal calibrate")
        T = pose_field(T, path, c.key("T_body_cam"), allow_rpy=False) if T is not None else None
        cameras[str(name)] = CameraResult(frame, mount, T, sigma, rms_px)
    cf.done()

    captures = {}
    pc = f.sub("captures", required=False)
    if pc is not None:
        for cid in pc.mapping:
            per_cam = pc.sub(cid)
            cid_s = identifier(cid, path, pc.key(str(cid)))
            captures[cid_s] = {}
            for cam in per_cam.mapping:
                if cam not in cameras:
                    raise per_cam.error(str(cam), f"'{cam}' is not one of the cameras ({', '.join(cameras)})",
                                        fix="re-run lasercal calibrate")
                r = per_cam.sub(cam)
                T = pose_field(r.req("T_body_cam", dict), path, r.key("T_body_cam"), allow_rpy=False)
                sigma, rms_px = _read_sigma(r, "sigma"), _nonneg(r, "rms_px")
                n_points = _nonneg(r, "n_points", int, required=True)
                r.done()
                captures[cid_s][str(cam)] = CaptureResult(T, sigma, rms_px, n_points)
            per_cam.done()
        pc.done()
    robot_file = f.opt("robot_file", str)
    cameras = _read_covariances(f, cameras, path)
    pan_tilt_cov = _read_pan_tilt_covariances(f, pan_tilts, path)
    extra = {k: v for k, v in data.items() if k not in CONTRACT_KEYS and k not in TYPED_EXTRA_KEYS}
    return Calibration(robot, body_frame, generated, T_body_scan, rms_m, cameras, pan_tilts, captures, extra,
                       robot_file, pan_tilt_cov)


def _square_matrix(f: Fields, name: str, n: int, path: str) -> np.ndarray:
    """A list of ``n`` rows of ``n`` finite numbers, symmetric (to rounding) with a non-negative diagonal."""
    key = f.key(name)
    rows = [number_list(row, path, f"{key}[{i}]") for i, row in enumerate(f.req(name, list))]
    if len(rows) != n or any(len(row) != n for row in rows):
        raise f.error(name, f"is not a {n}x{n} matrix ({n} rows of {n} numbers)", fix="re-run lasercal calibrate")
    M = np.array(rows, dtype=np.float64)
    scale = max(float(np.abs(M).max(initial=0.0)), 1e-300)
    if np.abs(M - M.T).max(initial=0.0) > 1e-9 * scale or (np.diag(M) < 0).any():
        raise f.error(name, "is not a covariance matrix (not symmetric, or a negative variance)",
                      fix="re-run lasercal calibrate")
    return M


def _read_pan_tilt_covariances(f: Fields, pan_tilts: dict, path: str) -> dict[str, ChainCovariance]:
    """``pan_tilt_covariance: {<ptu>: {convention, parameters, registration_pivot_body_m, matrix}}`` (strict)."""
    pf = f.sub("pan_tilt_covariance", required=False)
    if pf is None:
        return {}
    out = {}
    for name in pf.mapping:
        if name not in pan_tilts:
            raise pf.error(str(name), f"'{name}' is not a pan-tilt of the calibration (pan_tilts: "
                           f"{', '.join(pan_tilts) or 'none'})", fix="re-run lasercal calibrate")
        c = pf.sub(name)
        convention = c.req("convention", str)
        if convention != CHAIN_COVARIANCE_CONVENTION:
            raise c.error("convention", f"is {convention!r}; this lasercal reads {CHAIN_COVARIANCE_CONVENTION!r}",
                          fix="re-run lasercal calibrate")
        params = c.req("parameters", list)
        known = CHAIN_COMPONENTS + REGISTRATION_COMPONENTS
        bad = [p for p in params if p not in known]
        if bad or len(set(map(str, params))) != len(params):
            raise c.error("parameters", f"has unknown or repeated names {bad or params}",
                          fix=f"names are among: {', '.join(known)}")
        pivot = c.opt("registration_pivot_body_m", vector(3))
        if pivot is None and any(p in REGISTRATION_COMPONENTS for p in params):
            raise c.error("registration_pivot_body_m", "is missing but parameters name registration components",
                          fix="re-run lasercal calibrate")
        matrix = _square_matrix(c, "matrix", len(params), path)
        c.done()
        out[str(name)] = ChainCovariance(tuple(map(str, params)), matrix, pivot)
    pf.done()
    return out


def _read_covariances(f: Fields, cameras: dict, path: str) -> dict:
    """``covariance: {order, <fixed camera>: 6x6}`` into the cameras' ``cov`` (strict: order, names, shape)."""
    cf = f.sub("covariance", required=False)
    if cf is None:
        return cameras
    order = cf.req("order", str)
    if order != COVARIANCE_ORDER_TEXT:
        raise cf.error("order", f"is {order!r}; this lasercal reads {COVARIANCE_ORDER_TEXT!r}",
                       fix="re-run lasercal calibrate")
    out = dict(cameras)
    for name in cf.mapping:
        if name == "order":
            continue
        if name not in cameras or cameras[name].mount != "body":
            raise cf.error(str(name), f"'{name}' is not a fixed camera of the calibration (fixed: "
                           f"{', '.join(n for n, c in cameras.items() if c.mount == 'body') or 'none'})",
                           fix="re-run lasercal calibrate")
        key = cf.key(str(name))
        cov = [number_list(row, path, f"{key}[{i}]") for i, row in enumerate(cf.req(name, list))]
        if len(cov) != 6 or any(len(row) != 6 for row in cov):
            raise cf.error(str(name), "is not a 6x6 matrix (6 rows of 6 numbers)", fix="re-run lasercal calibrate")
        out[name] = replace(cameras[name], cov=np.array(cov, dtype=np.float64))
    cf.done()
    return out


def load_calibration(path) -> Calibration:
    """Read and validate ``calibration.yaml``."""
    return calibration_from_dict(read_yaml(path), path)


def calibration_yaml_bytes(calibration: Calibration, command: str | Sequence[str] | None = None,
                           path="calibration.yaml") -> tuple[bytes, dict]:
    """The calibration.yaml content (header of time, version and command) and its ``generated`` block.

    ``command``: the exact command line (a string or argv list); None keeps ``generated.command`` or names this
    process (:func:`lasercal.provenance.command_line`).
    Raises :class:`ValidationError` naming the key if any value is NaN / inf or the result would not load back.
    """
    if command is None:
        command = calibration.generated.get("command") or command_line()
    elif not isinstance(command, str):
        command = shlex.join([str(a) for a in command])
    now = _dt.datetime.now(_dt.timezone.utc).replace(tzinfo=None).isoformat(timespec="seconds") + "Z"
    generated = {**calibration.generated, "time": now, "lasercal_version": __version__, "command": command}
    data = replace(calibration, generated=generated).to_dict()
    require_finite(data, path)
    calibration_from_dict(data, path)
    header = [f"lasercal calibration of robot '{calibration.robot}'", f"generated {now} by lasercal {__version__}",
              f"command: {command}"]
    return yaml_bytes(data, header), generated


def write_calibration(path, calibration: Calibration, command: str | Sequence[str] | None = None) -> Path:
    """Write ``calibration`` atomically with a header of time, lasercal version and command.

    ``generated`` is refreshed with the time (UTC) and version. Raises :class:`ValidationError` naming the key if
    any value is NaN / inf, or if the result would not load back; the previous file is then left untouched.
    """
    content, _ = calibration_yaml_bytes(calibration, command, path)
    return write_bytes_atomic(path, content)
