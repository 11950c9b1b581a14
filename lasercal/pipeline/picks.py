"""Picked image points as a capture's observations (FORMATS.md "Picked image points").

Where a capture's camera has picks (``picks: {camera: file.csv}`` in session.yaml), those points ARE the camera's
observations in that capture: no detection, no matching (the ids say which scan target each point is). This module
turns one picks file into observation rows ``(target index, uv (2,), cov (2, 2))`` with a report of what could not
be used, and checks a whole session's picks for ``lasercal validate``.

Entry points: :func:`picked_observation` (one capture and camera -> :class:`PickedObservation`, what calibrate,
check and repeatability consume), :func:`picked_pose` (its PnP, the capture's own pose from the picks),
:func:`session_pick_issues` (every problem of every picks file, for validate). Nothing here prints.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DegenerateError, InputError
from ..model.picks import ImagePicks, read_image_picks

MIN_PICKS_FOR_POSE = 4
"""Fewest usable picks in one image: a camera pose has 6 unknowns, each point gives 2 equations, and PnP needs a 4th
point to tell the P3P solutions apart (:func:`lasercal.solve.pnp.check_pnp_geometry`)."""

IMAGE_EDGE_PX = 0.5
"""In the OpenCV convention the image spans -0.5 .. width - 0.5 (pixel centres at integers)."""


@dataclass(frozen=True)
class PickIssue:
    """One problem of a picks file: ``path``, ``line`` (None: the file as a whole), ``message``, ``fix``."""

    path: Path
    line: int | None
    message: str
    fix: str

    def text(self) -> str:
        """``FILE: line N: message; fix`` (the form of an ``error:`` line)."""
        where = f"line {self.line}: " if self.line else ""
        return f"{self.path}: {where}{self.message}; {self.fix}"


@dataclass(frozen=True, eq=False)
class PickedObservation:
    """The usable picks of one camera in one capture.

    capture, camera : where; path : the picks file
    target_index : (N,) int, index into the target list the caller gave
    ids : N ids (the picks' ids, = the targets' ids)
    uv : (N, 2) px, OpenCV convention; cov : (N, 2, 2) px^2 (the file's su, sv or the session's default sigma)
    lines : N line numbers in the file
    issues : picks that could not be used (unknown id, outside the image) and, when fewer than
        :data:`MIN_PICKS_FOR_POSE` remain, that too
    n_read : picks in the file
    """

    capture: str
    camera: str
    path: Path
    target_index: np.ndarray
    ids: tuple[str, ...]
    uv: np.ndarray
    cov: np.ndarray
    lines: tuple[int, ...]
    issues: tuple[PickIssue, ...]
    n_read: int

    @property
    def rows(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """``(target index, uv (2,), cov (2, 2))`` per usable pick: the observation rows."""
        return [(int(t), self.uv[k], self.cov[k]) for k, t in enumerate(self.target_index)]

    @property
    def enough(self) -> bool:
        return len(self.ids) >= MIN_PICKS_FOR_POSE

    @property
    def reason(self) -> str | None:
        """Why the capture cannot be used from its picks (None when it can)."""
        if self.enough:
            return None
        return (f"{len(self.ids)} usable picks in {self.path.name} ({self.n_read} in the file), a pose needs "
                f"{MIN_PICKS_FOR_POSE}")

    def details(self) -> list[dict]:
        """Per usable pick, the calibration details' detection entry (``kind: picked``)."""
        return [{"uv": [float(v) for v in self.uv[k]], "sigma_px": [float(v) for v in np.sqrt(np.diag(self.cov[k]))],
                 "kind": "picked", "target": self.ids[k]} for k in range(len(self.ids))]


def _unknown_id_issue(path, line, pid, fiducial_ids, target_ids) -> PickIssue:
    if pid in fiducial_ids:
        return PickIssue(path, line, f"id {pid!r} is a fiducial (it registers the scan to the body frame), not a "
                                     f"scene target", "pick the scene targets in the images")
    import difflib

    close = difflib.get_close_matches(pid, list(target_ids), n=1)
    hint = f" — did you mean {close[0]!r}?" if close else ""
    some = ", ".join(list(target_ids)[:12]) + (" ..." if len(target_ids) > 12 else "")
    return PickIssue(path, line, f"id {pid!r} is not a scan target{hint}",
                     f"use the id of a scan target ({some})")


def picked_observation(capture, camera: str, camera_model, target_ids, default_sigma_px: float,
                       fiducial_ids=(), picks: ImagePicks | None = None) -> PickedObservation:
    """The observations of ``camera`` in ``capture`` (a :class:`lasercal.model.Capture` with ``picks[camera]``).

    Parameters
    ----------
    capture : Capture; its ``picks[camera]`` file is read (strict: a malformed file raises InputError naming
        the file and line)
    camera_model : the camera's :class:`lasercal.geometry.camera.CameraModel` (its size bounds the picks)
    target_ids : sequence of str, the ids of the targets the caller solves for (its index is ``target_index``)
    default_sigma_px : picking sigma of picks without ``su, sv`` (the session's ``pick_sigma_px``)
    fiducial_ids : ids that are scan targets but not in ``target_ids`` (named so in the issue)
    picks : the file's content when already read

    Picks with an id outside ``target_ids`` or a pixel outside the image are left out and reported in ``issues``.
    """
    path = Path(capture.picks[camera])
    picks = picks if picks is not None else read_image_picks(path)
    index = {tid: k for k, tid in enumerate(target_ids)}
    w, h = camera_model.width, camera_model.height
    rows, issues = [], []
    for p in picks.picks:
        u, v = p.uv
        if p.id not in index:
            issues.append(_unknown_id_issue(path, p.line, p.id, set(fiducial_ids), target_ids))
            continue
        if not (-IMAGE_EDGE_PX <= u <= w - IMAGE_EDGE_PX and -IMAGE_EDGE_PX <= v <= h - IMAGE_EDGE_PX):
            issues.append(PickIssue(path, p.line, f"point {p.id} at ({u:g}, {v:g}) px is outside the {w}x{h} image "
                                                  f"of camera '{camera}'",
                                    "pixels are in the OpenCV convention (u right, v down, 0-based); check the "
                                    "picks belong to this camera"))
            continue
        rows.append((index[p.id], p))
    n = len(rows)
    out_issues = list(issues)
    if n < MIN_PICKS_FOR_POSE:
        out_issues.append(PickIssue(path, None, f"{n} usable picked point(s) for camera '{camera}' in capture "
                                                f"'{capture.id}', a pose needs at least {MIN_PICKS_FOR_POSE}",
                                    f"pick at least {MIN_PICKS_FOR_POSE} targets spread over the image"))
    return PickedObservation(
        capture=capture.id, camera=camera, path=path,
        target_index=np.array([t for t, _ in rows], dtype=int),
        ids=tuple(p.id for _, p in rows),
        uv=np.array([p.uv for _, p in rows], dtype=np.float64).reshape(n, 2),
        cov=np.array([p.cov(default_sigma_px) for _, p in rows], dtype=np.float64).reshape(n, 2, 2),
        lines=tuple(p.line for _, p in rows), issues=tuple(out_issues), n_read=len(picks.picks))


def picked_pose(observation: PickedObservation, camera_model, targets_body, targets_cov=None):
    """PnP of the picks (:func:`lasercal.solve.pnp.solve_pnp`, LO-RANSAC start, weighted refit with the picks' and
    the targets' covariances): the capture's own pose ``PnPResult`` (T_body_cam when ``targets_body`` is in the
    body frame), or None when the picks cannot determine one (the DegenerateError's message is the second item).
    """
    from ..solve.pnp import solve_pnp

    if not observation.enough:
        return None, observation.reason
    idx = observation.target_index
    pts = np.asarray(targets_body, float)[idx]
    pc = None if targets_cov is None else np.asarray(targets_cov, float)[idx]
    try:
        return solve_pnp(pts, observation.uv, camera_model, uv_cov=observation.cov, points_cov=pc), None
    except DegenerateError as exc:
        return None, str(exc)


def picks_as_observations(capture, camera: str, camera_model, target_ids, targets_body, targets_cov,
                          default_sigma_px: float, fiducial_ids=()):
    """What a calibration takes from a camera's picks in one capture: ``(PickedObservation, PnPResult or None,
    reason or None)``. The reason says why the capture cannot be used (too few usable picks, no pose from them);
    picks left out one by one are in ``PickedObservation.issues`` (with their line numbers)."""
    picked = picked_observation(capture, camera, camera_model, target_ids, default_sigma_px, fiducial_ids)
    if not picked.enough:
        return picked, None, picked.reason
    pnp, why = picked_pose(picked, camera_model, targets_body, targets_cov)
    return picked, pnp, (None if pnp is not None else f"no pose from the picks in {picked.path.name}: {why}")


def read_session_picks(session) -> None:
    """Read every image picks file of ``session`` strictly, before any work: a malformed file is an InputError
    naming the file and line (it stops the job: picks are what the user typed and must not be dropped silently),
    while a single pick that cannot be used later costs only that pick."""
    for cap in session.captures:
        for path in cap.picks.values():
            read_image_picks(path)


def scan_target_ids(session, read_scan: bool = True):
    """``(scene ids, fiducial ids)`` of the session's scan targets, or None when they cannot be known without the
    scan (detected targets and ``read_scan`` False). Picked scan targets are read from their file; detected ones
    are found in the scan; fiducials are found by the registration's distance pattern, as calibrate does."""
    from .scan_side import locate_targets, register_session

    picked = (session.scan_target_specs or (session.scan_targets,))[0].kind == "picked"
    if not picked and not read_scan:
        return None
    targets = locate_targets(session)
    try:
        side = register_session(session, targets=targets)
    except InputError:
        return [t.id for t in targets], []
    except DegenerateError:
        return [t.id for t in targets], []
    scene = [t.id for t in side.scene_targets]
    return scene, [t.id for i, t in enumerate(side.targets) if i not in side.scene]


def _reader_issue(path: Path, exc: InputError) -> PickIssue:
    """The reader's error as an issue (its text already names the line: 'line N: ...')."""
    msg = str(exc)
    if exc.path and msg.startswith(f"{exc.path}: "):
        msg = msg[len(f"{exc.path}: "):]
    if exc.fix and msg.endswith(f"; {exc.fix}"):
        msg = msg[: -len(f"; {exc.fix}")]
    return PickIssue(path, None, msg, exc.fix or "fix the file (lasercal pick SESSION edits it)")


def session_pick_issues(session, ids=None) -> list[PickIssue]:
    """Every problem of the session's picks files: unreadable or malformed file (duplicate id, bad number, bad
    header), unknown id, a point outside the image, fewer points than a pose needs. ``ids``: ``(scene ids, fiducial
    ids)`` from :func:`scan_target_ids`, or None to skip the id check (the scan was not read)."""
    issues: list[PickIssue] = []
    for cap in session.captures:
        for cam, path in cap.picks.items():
            try:
                picks = read_image_picks(path)
            except InputError as exc:
                issues.append(_reader_issue(Path(path), exc))
                continue
            model = session.robot.cameras[cam].intrinsics
            if ids is None:
                all_ids = picks.ids
                fid = ()
            else:
                all_ids, fid = ids
            obs = picked_observation(cap, cam, model, all_ids, session.pick_sigma_px, fid, picks=picks)
            issues.extend(obs.issues)
    return issues
