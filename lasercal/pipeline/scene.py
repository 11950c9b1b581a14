"""The scan and the camera views of a session under an existing calibration, shared by ``colorize`` and ``verify``.

- :func:`load_body_scan`: read the session's scan and bring it into the body frame. The scan-to-body transform is
  the calibration's own ``T_body_scan`` when the session's scan is the scan that was calibrated (same file, or same
  content by the SHA-256 the calibration recorded), else the session's scan is registered anew through the hull
  fiducials (``registration="auto"``); ``"calibration"`` or ``"fiducials"`` force one of the two.
- :func:`capture_views`: every (capture, camera) image with the camera pose to use: a fixed camera's calibrated
  pose; a pan-tilt camera's chain at the capture's reported angles, or (``prefer_capture_estimates``) the
  calibration's own estimate of that capture when it has one and it agrees with the chain (the capture was part of
  the calibration: its solved angles are better than the reported ones).

Nothing here prints or parses arguments; progress goes to a callback.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import InputError, LasercalError
from ..geometry.pose import transform_points

REGISTRATIONS = ("auto", "calibration", "fiducials")
DETAILS_NAME = "calibration_details.json"
CAPTURE_POSE_AGREEMENT_RAD = 0.01
"""A calibration's per-capture estimate is used for a capture of the same id only if it is within 10 mrad (and
:data:`CAPTURE_POSE_AGREEMENT_M`) of the chain at the session's angles: a same-named capture of another session
at other angles is not taken for this one (a unit's repeatability is a fraction of a mrad)."""
CAPTURE_POSE_AGREEMENT_M = 0.02


@dataclass(frozen=True, eq=False)
class BodyScan:
    """A session's scan in the body frame.

    points_body : (N, 3) float64, metres (the scan's valid points, in the file's order)
    intensity : (N,) float32 or None
    parts : the scan's parts (lasercal.scan.read.ScanPart: grid indices), their points are rows ``slices[k]``
    slices : where each part's points lie in ``points_body``
    origins_body : (K, 3) each scan station in the body frame
    T_body_scan : (4, 4)
    registration : "calibration" (the calibration's T_body_scan) or "fiducials" (registered anew)
    registration_cov : (6, 6) covariance of the new registration at the fiducials' centroid (body axes, x y z
        roll pitch yaw), None for the calibration's own
    blocks, sampling, stations : for :func:`lasercal.scan.visibility.view_of_scan` (no stations when some part
        has neither a grid nor a pose)
    """

    points_body: np.ndarray
    intensity: np.ndarray | None
    parts: list
    slices: list
    origins_body: np.ndarray
    T_body_scan: np.ndarray
    registration: str
    registration_cov: np.ndarray | None
    blocks: object
    sampling: object
    stations: list = field(default_factory=list)
    path: str = ""
    located: np.ndarray | None = None
    """(K,) bool: the part's scanner position is known (an organised grid or a scan pose)"""

    @property
    def n_points(self) -> int:
        return len(self.points_body)


@dataclass(frozen=True, eq=False)
class CameraView:
    """One image to use: ``capture``, ``camera`` (name), ``spec`` (lasercal.model.CameraSpec), ``image`` (path),
    ``T_body_cam`` (4, 4), ``pose_source`` ("fixed camera", "chain at the reported angles", "capture estimate")."""

    capture: str
    camera: str
    spec: object
    image: Path
    T_body_cam: np.ndarray
    pose_source: str


def _same_scan_as_calibrated(session, calibration_path) -> tuple[bool, str]:
    """Is the session's scan the one the calibration was made from? (answer, why) from the details record."""
    if calibration_path is None:
        return False, "no calibration path"
    details_path = Path(calibration_path).parent / DETAILS_NAME
    if not details_path.is_file():
        return False, f"no {DETAILS_NAME} beside the calibration"
    try:
        details = json.loads(details_path.read_text())
        scan_file = (details.get("scan") or {}).get("file")
        digest = (details.get("inputs") or {}).get("scan")
    except (OSError, ValueError, AttributeError) as exc:
        return False, f"{details_path} unreadable ({exc})"
    if scan_file and Path(scan_file).resolve() == Path(session.scan_file).resolve():
        return True, f"same scan file as the calibration ({details_path.name})"
    if isinstance(digest, str) and digest.startswith("sha256:") and scan_file and \
            Path(session.scan_file).stat().st_size > 0:
        from ..model.history import sha256_file

        if digest == f"sha256:{sha256_file(session.scan_file)}":
            return True, "same scan content as the calibration (SHA-256)"
    return False, "the calibration was made from another scan"


def _register_anew(session, scan, progress):
    """T_body_scan of ``scan`` through the robot's fiducials (and the session's target kinds)."""
    from ..scan.targets import detect_targets
    from .scan_side import register_session

    specs = [s for s in (session.scan_target_specs or (session.scan_targets,)) if s.kind != "picked"]
    fid = session.robot.fiducial_target
    if fid.kind != "picked" and not any(s.kind == fid.kind and s.diameter_m == fid.diameter_m and
                                        s.size_m == fid.size_m for s in specs):
        specs.append(fid)
    kinds = [{"kind": s.kind, **({"diameter_m": s.diameter_m} if s.diameter_m else {}),
              **({"size_m": s.size_m} if s.size_m else {})} for s in specs]
    found = detect_targets(scan, kinds)
    if len(found) < 3:
        raise InputError(f"the scan shows {len(found)} targets, too few to register it through the hull fiducials",
                         path=str(session.scan_file),
                         fix="scan the robot's fiducials with the scene, or give --registration calibration if "
                             "this is the scan the calibration was made from")
    side = register_session(session, targets=found)
    return side.registration


def load_body_scan(session, calibration, calibration_path=None, registration: str = "auto",
                   progress: Callable[[str], None] | None = None) -> BodyScan:
    """Read ``session``'s scan and put it in the body frame (see the module docstring for ``registration``)."""
    from ..scan.read import read_scan
    from ..scan.free_space import station_image
    from ..scan.visibility import PointBlocks, ScanSampling, estimate_step_rad

    say = progress or (lambda msg: None)
    if registration not in REGISTRATIONS:
        raise InputError(f"registration {registration!r}", key="--registration",
                         fix=f"use one of {', '.join(REGISTRATIONS)}")
    if calibration.robot != session.robot.name:
        raise InputError(f"the calibration is of robot '{calibration.robot}' but the session's robot is "
                         f"'{session.robot.name}'", key="--calibration", fix="give the calibration of this robot")
    say(f"reading {session.scan_file.name}")
    scan = read_scan(session.scan_file)
    say(f"scan: {scan.n_points:,} points in {len(scan.parts)} part(s)")
    use = registration
    if registration == "auto":
        same, why = _same_scan_as_calibrated(session, calibration_path)
        use = "calibration" if same else "fiducials"
        say(f"registration: {'the calibration' if same else 'the hull fiducials'} ({why})")
    cov = None
    if use == "calibration":
        T_body_scan = np.asarray(calibration.T_body_scan, dtype=np.float64)
    else:
        try:
            reg = _register_anew(session, scan, progress)
        except LasercalError as exc:
            if registration == "auto":
                raise InputError(f"cannot register the scan through the hull fiducials ({exc})",
                                 path=str(session.scan_file),
                                 fix="give --registration calibration if this is the scan the calibration was "
                                     "made from") from None
            raise
        T_body_scan = reg.T_body_scan
        cov = np.asarray(reg.cov_at_fiducials, dtype=np.float64)
        say(f"registered through {len(reg.matches)} fiducials, RMS {reg.rms_m * 1e3:.2f} mm")
    # in place, part by part: the parts are views of scan.points, which now holds body coordinates
    p = scan.points
    R, t = T_body_scan[:3, :3], T_body_scan[:3, 3]
    step = 1 << 20
    buf = np.empty((3, min(step, len(p))))
    for s in range(0, len(p), step):
        q = p[s:s + step]
        b = buf[:, :len(q)]
        np.matmul(R, q.T, out=b)          # (3, 3) x (3, m): about 10 x faster than q @ R.T, same values
        b += t[:, None]
        q[...] = b.T
    slices = scan.part_slices()
    origins = np.array([transform_points(T_body_scan, part.T_file_scan[:3, 3][None])[0] for part in scan.parts])
    steps = np.array([estimate_step_rad(p[sl], origins[k]) for k, sl in enumerate(slices)])
    located = np.array([part.is_organised or not np.allclose(part.T_file_scan, np.eye(4)) for part in scan.parts])
    blocks = PointBlocks.from_parts(p, [(sl, part.row, part.col, part.grid if part.is_organised else None)
                                        for part, sl in zip(scan.parts, slices)])
    stations, unplaced = [], []
    for k, (part, sl) in enumerate(zip(scan.parts, slices)):
        T_body_station = T_body_scan @ part.T_file_scan
        if part.is_organised:
            stations.append(station_image(p[sl], T_body_station, part.row, part.col, part.grid,
                                          range_image=part.images.range_m if part.images is not None else None))
        elif not np.allclose(part.T_file_scan, np.eye(4)):
            stations.append(station_image(p[sl], T_body_station, step_rad=steps[k]))
        else:
            unplaced.append(part.name)
    if unplaced:
        # an unorganised part without a pose: the scanner's position is unknown, so neither its free space nor its
        # grid can be rebuilt; its sample spacing is taken as constant (the median neighbour distance)
        stations = []
        say(f"warning: scan part(s) {', '.join(unplaced)} have no grid and no pose (the scanner's position is "
            "unknown): faces the scanner did not see cannot hide anything, and its edges are not found")
    return BodyScan(points_body=p, intensity=scan.intensity, parts=scan.parts, slices=slices, origins_body=origins,
                    located=located,
                    T_body_scan=T_body_scan, registration=use, registration_cov=cov, blocks=blocks,
                    sampling=ScanSampling(tuple(slices), origins, steps), stations=stations,
                    path=str(session.scan_file))


def capture_views(session, calibration, cameras=(), prefer_capture_estimates: bool = True
                  ) -> tuple[list[CameraView], list[str]]:
    """The (capture, camera) images of ``session`` with their poses; and warnings for images left out.

    cameras : names to keep (empty: every camera of the calibration)
    """
    from ..geometry.pose import deviation

    robot = session.robot
    for name in cameras:
        robot.camera(name)
    out, warnings = [], []
    for cap in session.captures:
        for cam, path in cap.images.items():
            if cameras and cam not in cameras:
                continue
            if cam not in calibration.cameras:
                warnings.append(f"{cap.id}/{cam}: the calibration has no camera '{cam}'; left out")
                continue
            spec = robot.cameras[cam]
            mount = calibration.cameras[cam].mount
            if mount == "body":
                out.append(CameraView(cap.id, cam, spec, path, calibration.T_body_cam(cam), "fixed camera"))
                continue
            if mount not in cap.pan_tilt:
                warnings.append(f"{cap.id}/{cam}: no angles for pan-tilt '{mount}'; left out")
                continue
            pan, tilt = cap.pan_tilt[mount]
            T_chain = calibration.T_body_cam(cam, pan, tilt)
            T, source = T_chain, "chain at the reported angles"
            est = calibration.captures.get(cap.id, {}).get(cam)
            if prefer_capture_estimates and est is not None:
                dev = deviation(est.T_body_cam, T_chain)
                if np.linalg.norm(dev[3:]) < CAPTURE_POSE_AGREEMENT_RAD and \
                        np.linalg.norm(dev[:3]) < CAPTURE_POSE_AGREEMENT_M:
                    T, source = est.T_body_cam, "capture estimate"
                else:
                    warnings.append(f"{cap.id}/{cam}: the calibration's capture '{cap.id}' is "
                                    f"{np.linalg.norm(dev[3:]) * 1e3:.1f} mrad from the chain at this session's "
                                    "angles (another session?); using the chain")
            out.append(CameraView(cap.id, cam, spec, path, np.asarray(T, dtype=np.float64), source))
    return out, warnings
