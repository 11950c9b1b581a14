"""Check a session before calibrating it: every file there, readable, and consistent with the robot.

Returns a report instead of printing; problems that make the session unusable raise InputError, problems that only
cost a capture (a missing image, a wrong size) are listed so the calibration can skip them with a count. Picked
image points are checked file by file (:func:`lasercal.pipeline.picks.session_pick_issues`): each problem is an
issue naming the file and line, which the command prints as an ``error:`` line.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass
class SessionReport:
    """What validation found. ``skipped`` lists (capture id, camera, reason)."""

    session: str
    robot: str
    scan_file: str
    scan_points: int | None
    cameras: dict
    captures: int
    images_ok: int
    skipped: list = field(default_factory=list)
    pick_issues: list = field(default_factory=list)
    """``FILE: line N: message; fix`` of every problem of the picks files (empty: all usable)"""
    picks_files: int = 0
    picks_ids_checked: bool = False

    def lines(self) -> list[str]:
        out = [f"session {self.session}: robot {self.robot}, {self.captures} captures, "
               f"{self.images_ok} images ok, {len(self.skipped)} skipped",
               f"scan {self.scan_file}: " + (f"{self.scan_points:,} valid points" if self.scan_points is not None
                                             else "not read")]
        for name, c in self.cameras.items():
            out.append(f"camera {name}: {c['modality']}, {c['width']}x{c['height']}, mount {c['mount']}")
        for cid, cam, why in self.skipped:
            out.append(f"skipped {cid}/{cam}: {why}")
        if self.picks_files:
            out.append(f"picks: {self.picks_files} file(s), {len(self.pick_issues)} problem(s)"
                       + ("" if self.picks_ids_checked else " (ids not checked against the scan: --no-scan)"))
        return out


def check_image(path, camera_spec) -> str | None:
    """None when the image can be used for ``camera_spec``, else the reason it cannot."""
    if not path.exists():
        return f"missing image {path}"
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        return f"unreadable image {path}"
    h, w = img.shape[:2]
    K = camera_spec.intrinsics
    if (w, h) != (K.width, K.height):
        return f"image {path} is {w}x{h} but {camera_spec.intrinsics_path.name} says {K.width}x{K.height}"
    if camera_spec.modality == "visible" and img.dtype != np.uint8:
        return f"visible image {path} is {img.dtype}, expected 8-bit"
    if img.dtype not in (np.uint8, np.uint16):
        return f"image {path} is {img.dtype}, expected 8- or 16-bit"
    return None


def validate_session(session, read_scan_points: bool = True) -> SessionReport:
    """Validate a loaded :class:`lasercal.model.Session` (images, sizes, scan readable)."""
    n_points = None
    if read_scan_points:
        from ..scan.read import read_scan

        n_points = int(len(read_scan(session.scan_file).points))
    robot = session.robot
    skipped, ok = [], 0
    for cap in session.captures:
        for cam_name, path in cap.images.items():
            why = check_image(path, robot.cameras[cam_name])
            if why:
                skipped.append((cap.id, cam_name, why))
            else:
                ok += 1
    pick_issues, n_picks, ids_checked = _pick_issues(session, read_scan_points)
    cams = {n: {"modality": c.modality, "width": c.intrinsics.width, "height": c.intrinsics.height,
                "mount": c.mount} for n, c in robot.cameras.items()}
    return SessionReport(session=str(session.path), robot=robot.name, scan_file=str(session.scan_file),
                         scan_points=n_points, cameras=cams, captures=len(session.captures), images_ok=ok,
                         skipped=skipped, pick_issues=pick_issues, picks_files=n_picks,
                         picks_ids_checked=ids_checked)


def _pick_issues(session, read_scan: bool) -> tuple[list[str], int, bool]:
    """(issue texts, number of picks files, whether ids were checked against the scan targets)."""
    from .picks import scan_target_ids, session_pick_issues

    n = sum(len(c.picks) for c in session.captures)
    if not n:
        return [], 0, False
    ids = scan_target_ids(session, read_scan=read_scan)
    return [i.text() for i in session_pick_issues(session, ids)], n, ids is not None
