"""The picking workbench's logic: everything ``lasercal pick`` does, without HTTP (the web layer only routes).

A :class:`Workbench` holds one session: its scan as panoramas (:mod:`lasercal.scan.panorama`), the scan targets
the detector finds there (to snap to), each capture's images as 8-bit pictures with the targets the image detector
finds (to snap to, found in the background), the picks (scan and image) and, per image with at least
:data:`~lasercal.pipeline.picks.MIN_PICKS_FOR_POSE` pairs, a live pose (PnP in the scan frame) with the
reprojection of every scan target and the residual of every pick.

Every change is written at once to the journal ``SESSION/picks/.journal.json`` (atomic), so no pick is lost on a
reload or a crash; :meth:`Workbench.save` writes the session's picks files (``picks/scan_picks.txt`` in
CloudCompare's form, ``picks/<capture>_<camera>.csv``) and names them in session.yaml, each atomically, the previous
session.yaml kept once as ``picks/.session.yaml.orig``. Nothing is written outside ``SESSION/picks/`` but
session.yaml itself.
"""

from __future__ import annotations

import re
import threading
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import DegenerateError, InputError, LasercalError
from ..model.picks import (DEFAULT_PICK_SIGMA_PX, ImagePick, PickJournal, ScanPick, read_image_picks, read_journal,
                           valid_pick_id, write_image_picks, write_journal, write_scan_picks)
from .picks import MIN_PICKS_FOR_POSE
from .scan_side import PICK_SIGMA_M

PICKS_DIR = "picks"
JOURNAL_NAME = ".journal.json"
SCAN_PICKS_NAME = "scan_picks.txt"
SNAP_SCAN_PX = 8.0
"""A click within this many panorama pixels of a detected scan target takes its centre (the panorama shows a
sphere of 145 mm at 8 m with a 0.1 deg grid as ~10 px)."""
SNAP_IMAGE_PX = 6.0
"""A click within this many image pixels of a detected image target takes its sub-pixel centre."""
CLICK_SEARCH_PX = 3.0
"""A click on a panorama pixel without a return takes the nearest return within this many pixels."""
RESIDUAL_FLAG_SIGMA = 3.0
"""A pick whose residual exceeds this many of its sigmas is shown as suspect."""


def _safe_name(text: str) -> str:
    """A file-name-safe form of a capture id or camera name (other characters become '_')."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", text).lstrip(".") or "_"


@dataclass(frozen=True)
class Target:
    """A scan target a pick can be labelled with: ``source`` "picked" (a scan pick) or "detected"."""

    id: str
    xyz: np.ndarray
    sigma_m: float
    source: str
    kind: str


class Workbench:
    """One session opened for picking. Thread-safe (one lock around every change)."""

    def __init__(self, session, progress=None):
        from ..scan.panorama import panorama
        from .scan_side import locate_targets

        say = progress or (lambda msg: None)
        self.session = session
        self.root = Path(session.root).resolve()
        self.picks_dir = self.root / PICKS_DIR
        self.lock = threading.RLock()
        self.message = ""
        spec0 = (session.scan_target_specs or (session.scan_targets,))[0]
        self.scan_is_picked = spec0.kind == "picked"
        say(f"reading {session.scan_file.name}")
        scans: list = []
        if self.scan_is_picked:
            from ..scan.read import read_scan

            self.scan = read_scan(session.scan_file)
            self.detected: list = []
        else:
            self.detected = locate_targets(session, scan_out=scans)
            self.scan = scans[0]
        say(f"{len(self.detected)} targets detected in the scan; building the panoramas")
        self.panoramas = [panorama(self.scan, i) for i in range(len(self.scan.parts))]
        self._pano_px = {}
        self.images = {(c.id, cam): path for c in session.captures for cam, path in c.images.items()}
        self._display: dict = {}
        self._detections: dict = {}
        self._detect_jobs: dict = {}
        from concurrent.futures import ThreadPoolExecutor

        # one image at a time: detection is CPU-bound and the page must stay responsive
        self._detector = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lasercal-detect")
        self.journal_path = self.picks_dir / JOURNAL_NAME
        self.scan_picks, self.image_picks, restored = self._load_picks()
        if restored:
            self.message = f"restored unsaved picks from {self.journal_path.relative_to(self.root)}"
        self.saved = not restored
        self._scan_version = 0
        self._poses: dict = {}

    # --- loading --------------------------------------------------------------------------------------------------
    def _load_picks(self):
        """(scan picks, image picks, restored from the journal?)."""
        if self.journal_path.is_file():
            try:
                j = read_journal(self.journal_path)
            except LasercalError as exc:
                self.message = f"journal ignored: {exc}"
            else:
                if not j.saved:
                    images = {k: list(v) for k, v in j.images.items() if k in self.images}
                    return list(j.scan), images, True
        scan = []
        if self.scan_is_picked:
            from ..scan.picks import read_picks

            spec = (self.session.scan_target_specs or (self.session.scan_targets,))[0]
            scan = [ScanPick(pid, tuple(float(c) for c in xyz)) for pid, xyz in read_picks(spec.file)]
        images = {}
        for cap in self.session.captures:
            for cam, path in cap.picks.items():
                # a malformed file stops here (InputError with file and line): opening without it and saving
                # would overwrite the picks it holds
                images[(cap.id, cam)] = [replace(p, line=0) for p in read_image_picks(path).picks]
        return scan, images, False

    # --- targets --------------------------------------------------------------------------------------------------
    def targets(self) -> list[Target]:
        """Every label: the scan picks, then the detected targets no scan pick overrides."""
        out = [Target(p.id, np.asarray(p.xyz, float), p.sigma_m or PICK_SIGMA_M, "picked", "picked")
               for p in self.scan_picks]
        have = {p.id for p in self.scan_picks}
        for t in self.detected:
            if t.id not in have:
                out.append(Target(t.id, np.asarray(t.center, float), float(np.sqrt(np.trace(t.cov) / 3)),
                                  "detected", t.kind))
        return out

    def _target_pixels(self, part: int, xyz) -> np.ndarray:
        return self.panoramas[part].pixels_of(xyz, self.scan.points)

    def _next_scan_id(self) -> str:
        used = {t.id for t in self.targets()}
        k = 1
        while f"P{k}" in used:
            k += 1
        return f"P{k}"

    # --- images ---------------------------------------------------------------------------------------------------
    def _camera(self, capture: str, camera: str):
        if (capture, camera) not in self.images:
            raise KeyError((capture, camera))
        return self.session.robot.cameras[camera]

    def image_png(self, capture: str, camera: str) -> bytes:
        """The image as an 8-bit PNG for display (16-bit thermal: percentile stretch; geometry untouched)."""
        import cv2

        from ..image.load import read_image, to_detection_u8

        key = (capture, camera)
        self._camera(capture, camera)
        with self.lock:
            if key not in self._display:
                img = read_image(self.images[key])
                u8 = img if img.dtype == np.uint8 else to_detection_u8(img)
                ok, buf = cv2.imencode(".png", u8)
                if not ok:
                    raise InputError("cannot encode the image for display", path=str(self.images[key]))
                self._display[key] = buf.tobytes()
                self._start_detection(key, img)
            return self._display[key]

    def panorama_png(self, part: int) -> bytes:
        import cv2

        ok, buf = cv2.imencode(".png", self.panoramas[part].image)
        return buf.tobytes()

    def _start_detection(self, key, img) -> None:
        """Detect the image's targets in the background (for snapping); :meth:`detections` is None until done."""
        if key in self._detect_jobs:
            return
        spec = self.session.robot.cameras[key[1]]
        sizes = {s.kind: s.diameter_m or s.size_m for s in (self.session.scan_target_specs or
                                                             (self.session.scan_targets,)) if s.kind != "picked"}
        kinds = list(sizes) or ["sphere", "circle", "checkerboard"]

        def run():
            from ..image.detect import detect_targets

            try:
                found = [d for d in detect_targets(img, spec.intrinsics, spec.modality, kinds, sizes) if d.usable]
                dets = [(np.asarray(d.uv, float), np.asarray(d.sigma_px, float), d.kind) for d in found]
            except (LasercalError, ValueError) as exc:
                dets = []
                self.message = f"{key[0]}/{key[1]}: detection failed ({exc})"
            with self.lock:
                self._detections[key] = dets

        self._detect_jobs[key] = self._detector.submit(run)

    def wait_for_detections(self, timeout_s: float = 300.0) -> None:
        """Block until every detection started so far has finished (tests, scripts)."""
        from concurrent.futures import wait

        wait(list(self._detect_jobs.values()), timeout=timeout_s)

    def detections(self, capture: str, camera: str):
        with self.lock:
            return self._detections.get((capture, camera))

    # --- changes --------------------------------------------------------------------------------------------------
    def _picks_folder(self) -> Path:
        """SESSION/picks, created if needed; refused when it is a link that leaves the session."""
        self.picks_dir.mkdir(exist_ok=True)
        if not self.picks_dir.resolve().is_relative_to(self.root):
            raise InputError(f"{self.picks_dir} leads outside the session ({self.picks_dir.resolve()})",
                             path=str(self.picks_dir), fix="make picks/ a plain folder of the session")
        return self.picks_dir

    def _changed(self) -> None:
        self.saved = False
        self._picks_folder()
        write_journal(self.journal_path, self._journal(saved=False))

    def _journal(self, saved: bool) -> PickJournal:
        return PickJournal(tuple(self.scan_picks), {k: tuple(v) for k, v in self.image_picks.items() if v}, saved)

    def place_scan(self, part: int, x: float, y: float, pick_id: str | None = None, snap: bool = True) -> ScanPick:
        """Place (or move, when ``pick_id`` exists) a scan pick at panorama pixel (x, y) of station ``part``."""
        with self.lock:
            if not 0 <= part < len(self.panoramas):
                raise InputError(f"no scan station {part}", fix=f"use 0..{len(self.panoramas) - 1}")
            if pick_id is not None and not valid_pick_id(pick_id):
                raise InputError(f"{pick_id!r} cannot be a pick id", fix="use letters, digits, '-', '_' or '#'")
            pick = None
            if snap and self.detected:
                xyz = np.array([t.center for t in self.detected])
                px = self._target_pixels(part, xyz)
                d = np.hypot(px[:, 0] - x, px[:, 1] - y)
                d[~np.isfinite(d)] = np.inf
                k = int(np.argmin(d))
                if d[k] <= SNAP_SCAN_PX:
                    t = self.detected[k]
                    pick = ScanPick(pick_id or t.id, tuple(float(c) for c in t.center),
                                    float(np.sqrt(np.trace(t.cov) / 3)), "snap")
            if pick is None:
                i = self.panoramas[part].point_near(x, y, CLICK_SEARCH_PX)
                if i is None:
                    raise InputError(f"no scan point at ({x:.1f}, {y:.1f}) of the panorama",
                                     fix="click on a surface (black is no return)")
                pick = ScanPick(pick_id or self._next_scan_id(), tuple(float(c) for c in self.scan.points[i]))
            self.scan_picks = [p for p in self.scan_picks if p.id != pick.id] + [pick]
            self._scan_version += 1
            self._changed()
            return pick

    def delete_scan(self, pick_id: str) -> None:
        with self.lock:
            if not any(p.id == pick_id for p in self.scan_picks):
                raise InputError(f"no scan pick {pick_id!r}", fix="reload the page")
            self.scan_picks = [p for p in self.scan_picks if p.id != pick_id]
            self._scan_version += 1
            self._changed()

    def place_image(self, capture: str, camera: str, pick_id: str, u: float, v: float, snap: bool = True
                    ) -> ImagePick:
        """Place (or move) the pick ``pick_id`` at pixel (u, v) of a capture's image."""
        with self.lock:
            spec = self._camera(capture, camera)
            if not valid_pick_id(pick_id):
                raise InputError(f"{pick_id!r} cannot be a pick id", fix="choose a scan target's label")
            w, h = spec.intrinsics.width, spec.intrinsics.height
            if not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5):
                raise InputError(f"({u:.1f}, {v:.1f}) is outside the {w}x{h} image", fix="click inside the image")
            pick = ImagePick(pick_id, (float(u), float(v)))
            dets = self._detections.get((capture, camera)) if snap else None
            if dets:
                d = [float(np.hypot(*(uv - (u, v)))) for uv, _, _ in dets]
                k = int(np.argmin(d))
                if d[k] <= SNAP_IMAGE_PX:
                    uv, sig, _ = dets[k]
                    pick = ImagePick(pick_id, (float(uv[0]), float(uv[1])), (float(sig[0]), float(sig[1])))
            picks = [p for p in self.image_picks.get((capture, camera), []) if p.id != pick_id]
            self.image_picks[(capture, camera)] = picks + [pick]
            self._changed()
            return pick

    def delete_image(self, capture: str, camera: str, pick_id: str) -> None:
        with self.lock:
            self._camera(capture, camera)
            picks = self.image_picks.get((capture, camera), [])
            if not any(p.id == pick_id for p in picks):
                raise InputError(f"no pick {pick_id!r} in {capture}/{camera}", fix="reload the page")
            self.image_picks[(capture, camera)] = [p for p in picks if p.id != pick_id]
            self._changed()

    # --- live pose ------------------------------------------------------------------------------------------------
    def live_pose(self, capture: str, camera: str) -> dict:
        """With at least MIN_PICKS_FOR_POSE picks of known targets: the PnP pose in the scan frame, the reprojection
        of every target into the image and each pick's residual (cached until the picks change)."""
        key = (self._scan_version, tuple(self.image_picks.get((capture, camera), [])))
        hit = self._poses.get((capture, camera))
        if hit is not None and hit[0] == key:
            return hit[1]
        out = self._live_pose(capture, camera)
        self._poses[(capture, camera)] = (key, out)
        return out

    def _live_pose(self, capture: str, camera: str) -> dict:
        from ..geometry.pose import invert, transform_points
        from ..solve.pnp import solve_pnp

        spec = self._camera(capture, camera)
        cam = spec.intrinsics
        targets = {t.id: t for t in self.targets()}
        picks = [p for p in self.image_picks.get((capture, camera), []) if p.id in targets]
        if len(picks) < MIN_PICKS_FOR_POSE:
            return {"status": f"{len(picks)} of {MIN_PICKS_FOR_POSE} picks of scan targets for a pose"}
        sigma = self.session.pick_sigma_px or DEFAULT_PICK_SIGMA_PX
        origin = np.mean([targets[p.id].xyz for p in picks], axis=0)   # a local frame: georeferenced scans
        pts = np.array([targets[p.id].xyz for p in picks]) - origin
        uv = np.array([p.uv for p in picks])
        cov = np.array([p.cov(sigma) for p in picks])
        pcov = np.array([np.eye(3) * targets[p.id].sigma_m ** 2 for p in picks])
        try:
            res = solve_pnp(pts, uv, cam, uv_cov=cov, points_cov=pcov)
        except DegenerateError as exc:
            return {"status": f"no pose: {exc}"}
        T_cam_local = invert(res.T_body_cam)
        all_ids = list(targets)
        p_cam = transform_points(T_cam_local, np.array([targets[i].xyz for i in all_ids]) - origin)
        proj = cam.project(p_cam)
        inside = (p_cam[:, 2] > 0) & cam.in_image(proj)
        reproj = {i: [float(proj[k, 0]), float(proj[k, 1])] for k, i in enumerate(all_ids) if inside[k]}
        residuals = {}
        for k, p in enumerate(picks):
            r = res.residuals_px[k]
            s = float(np.sqrt(np.trace(cov[k]) / 2))
            residuals[p.id] = {"du": float(r[0]), "dv": float(r[1]), "px": float(np.hypot(*r)),
                               "inlier": bool(res.inliers[k]),
                               "suspect": bool(np.hypot(*r) > RESIDUAL_FLAG_SIGMA * max(s, 1e-9))}
        return {"status": f"pose from {res.n_inliers} of {len(picks)} picks, RMS {res.rms_px:.2f} px, worst "
                          f"{res.worst_px:.2f} px", "rms_px": res.rms_px, "worst_px": res.worst_px,
                "reprojected": reproj, "residuals": residuals,
                "T_scan_cam_xyz_m": [float(v) for v in res.T_body_cam[:3, 3] + origin]}

    # --- state for the browser ------------------------------------------------------------------------------------
    def state(self) -> dict:
        """Everything the page shows (JSON-ready)."""
        with self.lock:
            targets = self.targets()
            xyz = np.array([t.xyz for t in targets]).reshape(-1, 3)
            pano = [self._target_pixels(k, xyz) for k in range(len(self.panoramas))]
            tlist = []
            for i, t in enumerate(targets):
                tlist.append({"id": t.id, "source": t.source, "kind": t.kind, "xyz": [float(c) for c in t.xyz],
                              "sigma_m": t.sigma_m,
                              "pano": [None if not np.all(np.isfinite(p[i])) else [float(p[i, 0]), float(p[i, 1])]
                                       for p in pano]})
            snapped = {p.id: p.source for p in self.scan_picks}
            for t in tlist:
                t["snapped"] = snapped.get(t["id"]) == "snap"
            captures = []
            for cap in self.session.captures:
                cams = []
                for cam in cap.images:
                    spec = self.session.robot.cameras[cam]
                    dets = self._detections.get((cap.id, cam))
                    cams.append({
                        "camera": cam, "modality": spec.modality, "width": spec.intrinsics.width,
                        "height": spec.intrinsics.height,
                        "picks": [{"id": p.id, "uv": list(p.uv), "sigma_px": None if p.sigma_px is None
                                   else list(p.sigma_px)} for p in self.image_picks.get((cap.id, cam), [])],
                        "detections": None if dets is None else [
                            {"uv": [float(v) for v in uv], "sigma_px": [float(v) for v in s], "kind": k}
                            for uv, s, k in dets],
                        "pose": self.live_pose(cap.id, cam)})
                captures.append({"id": cap.id, "cameras": cams})
            return {"session": str(self.session.path), "saved": self.saved, "message": self.message,
                    "scan_is_picked": self.scan_is_picked,
                    "sigma": {"scan_m": PICK_SIGMA_M, "image_px": self.session.pick_sigma_px},
                    "parts": [{"index": k, "name": p.name, "kind": p.kind, "width": p.size[0], "height": p.size[1]}
                              for k, p in enumerate(self.panoramas)],
                    "targets": tlist, "captures": captures}

    # --- save -----------------------------------------------------------------------------------------------------
    def _inside(self, path: Path) -> bool:
        try:
            p = Path(path).resolve()
        except OSError:
            return False
        return p.is_relative_to(self.picks_dir.resolve())

    def save(self) -> dict:
        """Write the picks files and session.yaml (each atomically); returns ``{"written": [relative paths]}``.

        The scan picks are written when there are any: with detected scan targets, the detected ones join the list
        (session.yaml's ``scan.targets`` becomes ``{kind: picked}``, the picking sigma then applies to all)."""
        from ..model.session import session_from_dict
        from ..model.yamlio import read_yaml, write_yaml_atomic

        with self.lock:
            self._picks_folder()
            data = read_yaml(self.session.path)
            written = []
            planned: list[tuple[Path, object]] = []
            if self.scan_picks:
                spec = (self.session.scan_target_specs or (self.session.scan_targets,))[0]
                path = spec.file if (self.scan_is_picked and self._inside(spec.file)) else \
                    self.picks_dir / SCAN_PICKS_NAME
                rows = [(p.id, p.xyz) for p in self.scan_picks]
                if not self.scan_is_picked:
                    have = {p.id for p in self.scan_picks}
                    rows = [(t.id, t.center) for t in self.detected if t.id not in have] + rows
                planned.append((path, ("scan", rows)))
                data["scan"]["targets"] = {"kind": "picked", "file": path.relative_to(self.root).as_posix()}
            by_id = {c["id"]: c for c in data["captures"]}
            for cap in self.session.captures:
                raw = by_id[cap.id]
                for cam in cap.images:
                    picks = self.image_picks.get((cap.id, cam), [])
                    old = cap.picks.get(cam)
                    if not picks:
                        if old is not None:
                            raw.get("picks", {}).pop(cam, None)
                            if not raw.get("picks"):
                                raw.pop("picks", None)
                        continue
                    path = old if (old is not None and self._inside(old)) else \
                        self.picks_dir / f"{_safe_name(cap.id)}_{_safe_name(cam)}.csv"
                    planned.append((path, ("image", picks)))
                    raw.setdefault("picks", {})[cam] = path.relative_to(self.root).as_posix()
            new_session = session_from_dict(data, self.session.path)   # never write a session that does not load
            for path, (kind, rows) in planned:
                (write_scan_picks if kind == "scan" else write_image_picks)(path, rows)
                written.append(path.relative_to(self.root).as_posix())
            backup = self.picks_dir / ".session.yaml.orig"
            if not backup.exists():
                backup.write_bytes(self.session.path.read_bytes())
            write_yaml_atomic(self.session.path, data, header_lines=["lasercal calibration session (picks saved by "
                                                                     "lasercal pick)"])
            written.append(self.session.path.relative_to(self.root).as_posix())
            self.session = new_session
            if self.scan_picks and not self.scan_is_picked:
                self.scan_is_picked = True
                have = {p.id for p in self.scan_picks}
                self.scan_picks = [ScanPick(t.id, tuple(float(c) for c in t.center)) for t in self.detected
                                   if t.id not in have] + self.scan_picks
                self._scan_version += 1
            self.saved = True
            write_journal(self.journal_path, self._journal(saved=True))
            self.message = f"saved {len(written)} file(s)"
            return {"written": written}
