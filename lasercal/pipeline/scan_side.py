"""The scan side of a calibration: find the targets in the session's scan (or take the picked points) and register
the scan to the body frame through the robot's fiducials.

``locate_targets(session)`` -> scan targets in the scan (file) frame with covariances;
``register_session(session)`` -> those targets, the Registration (T_body_scan), and the scene targets in the body
frame (fiducials removed) with their covariances propagated through the registration.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..errors import InputError
from ..geometry.pose import transform_points
from ..model.targets import TargetSpec
from ..scan.targets import ScanTarget, detect_targets

PICK_SIGMA_M = 0.003
"""Standard deviation of a point picked by hand in CloudCompare (about the scan's point spacing at 5-10 m)."""


@dataclass(frozen=True)
class ScanSide:
    """Result of the scan side.

    targets : every target found in the scan (file frame)
    registration : lasercal.scan.register.Registration (T_body_scan, its covariance, residuals per fiducial)
    fiducial_index : {fiducial id: index into ``targets``}
    scene : indices into ``targets`` of the targets that are not fiducials
    scene_body : (K, 3) their centres in the body frame
    scene_cov_body : (K, 3, 3) their covariances in the body frame (scan noise rotated; the registration's own
        uncertainty is common to all targets and is kept separately in ``registration.cov_at_fiducials``)
    """

    targets: tuple[ScanTarget, ...]
    registration: object
    fiducial_index: dict
    scene: tuple[int, ...]
    scene_body: np.ndarray
    scene_cov_body: np.ndarray
    scan_poses: tuple = ()
    """T_file_scan (4, 4) of every scan station in the file (empty for picked points)"""
    n_points: int | None = None

    @property
    def scene_targets(self) -> list[ScanTarget]:
        return [self.targets[i] for i in self.scene]


def picked_targets(spec: TargetSpec, sigma_m: float = PICK_SIGMA_M) -> list[ScanTarget]:
    """Targets from a CloudCompare point list (or ``id,x,y,z`` CSV), with an isotropic picking sigma."""
    from ..scan.picks import read_picks

    picks = read_picks(spec.file)
    if len(picks) < 3:
        raise InputError(f"has {len(picks)} picked points", path=str(spec.file),
                         fix="pick at least the 3 visible fiducials and the targets the cameras see")
    cov = np.eye(3) * sigma_m ** 2
    return [ScanTarget(id=str(pid), kind="picked", center=np.asarray(xyz, float), cov=cov.copy(), n_points=0,
                       rms_m=0.0, normal=np.zeros(3), part=0) for pid, xyz in picks]


def locate_targets(session, progress: Callable | None = None, scan_out: list | None = None) -> list[ScanTarget]:
    """Every target of the session's scan, in the scan (file) frame: the scene's kinds plus the fiducials' kind,
    or the picked points when ``scan.targets`` is ``{kind: picked}``. ``scan_out``, when given, receives the Scan
    that was read."""
    specs = list(session.scan_target_specs or (session.scan_targets,))
    if specs[0].kind == "picked":
        return picked_targets(specs[0])
    fid = session.robot.fiducial_target
    if fid.kind != "picked" and not any(s.kind == fid.kind and s.diameter_m == fid.diameter_m and
                                        s.size_m == fid.size_m for s in specs):
        specs.append(fid)
    from ..scan.read import read_scan

    scan = read_scan(session.scan_file, progress=progress)
    if scan_out is not None:
        scan_out.append(scan)
    kinds = [{"kind": s.kind, **({"diameter_m": s.diameter_m} if s.diameter_m else {}),
              **({"size_m": s.size_m} if s.size_m else {})} for s in specs]
    found = detect_targets(scan, kinds, progress=progress)
    if not found:
        raise InputError("no target found in the scan", path=str(session.scan_file),
                         fix="check scan.targets (kind and size) in session.yaml, or pick the targets in "
                             "CloudCompare and use {kind: picked, file: picks.txt}")
    return found


def register_session(session, progress: Callable | None = None, targets: list[ScanTarget] | None = None
                     ) -> ScanSide:
    """Locate the targets (unless given) and register the scan to the body frame through the fiducials."""
    from ..scan.register import register_scan

    read = []
    targets = list(targets if targets is not None else locate_targets(session, progress, read))
    centers = np.array([t.center for t in targets])
    covs = np.array([t.cov for t in targets])
    reg = register_scan(centers, covs, session.robot.fiducials)   # weighted by the fiducials' survey sigma_m
    fid_index = {fid: int(i) for fid, i in reg.matches.items()}
    used = set(fid_index.values())
    scene = tuple(i for i in range(len(targets)) if i not in used)
    R = reg.T_body_scan[:3, :3]
    scene_body = transform_points(reg.T_body_scan, centers[list(scene)]) if scene else np.zeros((0, 3))
    scene_cov = np.array([R @ covs[i] @ R.T for i in scene]).reshape(-1, 3, 3)
    poses = tuple(p.T_file_scan for p in read[0].parts) if read else ()
    n_points = int(len(read[0].points)) if read else None
    return ScanSide(tuple(targets), reg, fid_index, scene, scene_body, scene_cov, poses, n_points)
