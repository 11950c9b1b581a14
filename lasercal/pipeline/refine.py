"""`lasercal verify --refine`: re-estimate a camera's rotation from a scene without targets.

For each camera to refine (thermal cameras by default), its images are aligned again, against the scan's edges
and, where a visible camera of the same session passed verification, against that camera's own edges put into 3D
on the scan (each visible edgel at the depth of the scan surface its pixel sees, lasercal.scan.visibility): the
visible camera sits much nearer the thermal camera than the scanner does, so it sees the same contours (the limbs
of people, tanks and posts, which the scanner sees elsewhere) and the same painted boundaries. The captures'
corrections are combined as in verify (random-effects mean in the camera's frame) and applied to the camera's
rotation about its own centre: a fixed camera's ``T_body_cam``, a pan-tilt camera's ``T_tilt_cam`` (a rotation of
the camera on its head). Translations, chains' other factors and per-capture estimates are kept as they were; the
refined camera's rotation sigma (fixed cameras) becomes the refinement's.

The result is a new :class:`lasercal.model.Calibration`; the command keeps it as a new version (never over the
old one). Nothing here prints or parses arguments.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

from ..geometry.pantilt import PanTiltChain

MIN_CHANGE_SIGMAS = 2.0
"""A camera is changed only when its correction is beyond 2 sigma on some axis (else the refinement would only
add noise to a calibration the scene cannot improve)."""
VISIBLE_EDGE_OFFSET_PX = 1.5
"""The far side of a visible edgel is taken this far along its gradient (for the edge's direction in the thermal
image)."""


@dataclass(frozen=True, eq=False)
class CameraRefinement:
    camera: str
    correction_cam_rad: np.ndarray
    cov_cam: np.ndarray
    changed: bool
    reason: str
    n_images: int
    n_visible_edges: int


@dataclass(frozen=True, eq=False)
class RefineResult:
    calibration: object
    cameras: dict = field(default_factory=dict)
    reason: str = ""

    @property
    def changed(self) -> bool:
        return any(c.changed for c in self.cameras.values())

    def summary(self) -> dict:
        return {name: {"changed": c.changed,
                       "correction_optical_rad": [float(v) for v in c.correction_cam_rad],
                       "sigma_optical_rad": [float(v) for v in np.sqrt(np.diag(c.cov_cam))],
                       "n_images": c.n_images, "n_visible_edges": c.n_visible_edges, "reason": c.reason}
                for name, c in self.cameras.items()}

    def lines(self) -> list[str]:
        out = ["refine:"]
        for name, c in self.cameras.items():
            s = np.sqrt(np.diag(c.cov_cam))
            out.append(f"  {name}: rotation about its optical x y z " + " ".join(f"{v * 1e3:+.3f}" for v in
                                                                               c.correction_cam_rad)
                       + " ± " + " ".join(f"{v * 1e3:.3f}" for v in s) + f" mrad from {c.n_images} images"
                       + (f" and {c.n_visible_edges:,} visible edges" if c.n_visible_edges else "")
                       + (": applied" if c.changed else f": not applied ({c.reason})"))
        if self.reason:
            out.append(f"  {self.reason}")
        return out


def visible_edges_3d(view, body, smooth_px: float = 1.0):
    """Edgels of a visible image put on the scan surface its pixels see: (points (K, 3), across (K, 3)) body
    frame. Edgels whose pixel sees no scan surface are dropped."""
    import cv2

    from ..image.edges import image_edgels
    from ..image.load import read_image
    from ..scan.visibility import view_of_scan

    cam = view.spec.intrinsics
    img = read_image(view.image).astype(np.float32)
    edg = image_edgels(img, smooth_px)
    geo = view_of_scan(cam, view.T_body_cam, body.points_body, body.blocks, body.sampling, body.stations)
    nearest = cv2.erode(geo.depth_buffer, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT,
                        borderValue=float(np.inf))
    H, W = nearest.shape
    col = np.clip(np.rint(edg.uv[:, 0]), 0, W - 1).astype(int)
    row = np.clip(np.rint(edg.uv[:, 1]), 0, H - 1).astype(int)
    z = nearest[row, col].astype(np.float64)
    ok = np.isfinite(z)
    uv, n, z = edg.uv[ok], edg.normal[ok], z[ok]
    R, t = view.T_body_cam[:3, :3], view.T_body_cam[:3, 3]
    p = cam.unproject(uv) * z[:, None] @ R.T + t
    x = cam.unproject(uv + VISIBLE_EDGE_OFFSET_PX * n) * z[:, None] @ R.T + t
    return p, x


def _apply(cal, name: str, correction_cam: np.ndarray, cov_cam: np.ndarray):
    R = Rotation.from_rotvec(correction_cam).as_matrix()
    cam = cal.cameras[name]
    if cam.mount == "body":
        T = np.array(cam.T_body_cam)
        T[:3, :3] = T[:3, :3] @ R
        sigma = dict(cam.sigma) if cam.sigma else None
        if sigma is not None:
            cov_body = T[:3, :3] @ cov_cam @ T[:3, :3].T
            for k, v in zip(("roll_rad", "pitch_rad", "yaw_rad"), np.sqrt(np.diag(cov_body))):
                sigma[k] = float(v)
        return replace(cal, cameras={**cal.cameras, name: replace(cam, T_body_cam=T, sigma=sigma)})
    ch = cal.pan_tilts[cam.mount]
    T = np.array(ch.T_tilt_cam)
    T[:3, :3] = T[:3, :3] @ R
    return replace(cal, pan_tilts={**cal.pan_tilts, cam.mount: PanTiltChain(ch.T_body_pan, ch.T_pan_tilt, T)})


def refine_rotations(session, calibration, result, thermal_only: bool = True, scene=None, progress=None
                     ) -> RefineResult:
    """Refine the rotations of ``calibration``'s cameras on ``session`` (``result``: its verify result)."""
    from ..scan.edges import INTENSITY, ScanEdges
    from .scene import capture_views
    from .verify import VerifyOptions, _systematic_like, check_images, combine, prepare_scene

    options = VerifyOptions(tolerance_rad=result.tolerance_rad, registration=result.registration)
    if scene is None:
        scene = prepare_scene(session, calibration, None, result.registration, progress)
    robot = session.robot
    views, _ = capture_views(session, calibration, (), prefer_capture_estimates=False)
    targets = [n for n in result.cameras if not thermal_only or robot.cameras[n].modality == "thermal"]
    trusted_visible = [n for n, c in result.cameras.items() if robot.cameras[n].modality == "visible"
                       and c.status == "pass"]
    cal = calibration
    out = {}
    for name in targets:
        extra_p, extra_x = [], []
        if robot.cameras[name].modality == "thermal":
            seen_poses = set()
            for v in views:
                if v.camera in trusted_visible and v.T_body_cam.tobytes() not in seen_poses:
                    seen_poses.add(v.T_body_cam.tobytes())   # a fixed camera: its first image stands for all
                    p, x = visible_edges_3d(v, scene.body)
                    extra_p.append(p)
                    extra_x.append(x)
        n_vis = int(sum(len(p) for p in extra_p))
        edges = scene.edges
        if n_vis:
            edges = ScanEdges(np.concatenate([edges.points_body] + extra_p),
                              np.concatenate([edges.kind, np.full(n_vis, INTENSITY, np.int8)]),
                              np.concatenate([edges.across_body] + extra_x))
        sub = replace(scene, edges=edges)
        ims = [im for im in check_images([v for v in views if v.camera == name], sub, options, progress)
               if im.alignment.ok]
        if not ims:
            out[name] = CameraRefinement(name, np.zeros(3), np.full((3, 3), np.nan), False,
                                         "no image could be aligned", 0, n_vis)
            continue
        T_ref = calibration.T_body_cam(name) if calibration.cameras[name].mount == "body" else \
            calibration.T_body_cam(name, 0.0, 0.0)
        c_body, cov_body, _ = combine(ims, T_ref)
        cov_body = cov_body + _systematic_like(ims, T_ref)
        R_ref = T_ref[:3, :3]
        c_cam = R_ref.T @ c_body
        cov_cam = R_ref.T @ cov_body @ R_ref
        s = np.sqrt(np.diag(cov_cam))
        significant = bool(np.any(np.abs(c_cam) > MIN_CHANGE_SIGMAS * s))
        reason = "" if significant else f"the correction is within {MIN_CHANGE_SIGMAS:g} sigma of zero"
        out[name] = CameraRefinement(name, c_cam, cov_cam, significant, reason, len(ims), n_vis)
        if significant:
            cal = _apply(cal, name, c_cam, cov_cam)
    if any(c.changed for c in out.values()):
        record = {n: {"correction_optical_rad": [float(v) for v in c.correction_cam_rad],
                      "sigma_optical_rad": [float(v) for v in np.sqrt(np.diag(c.cov_cam))]}
                  for n, c in out.items() if c.changed}
        cal = replace(cal, extra={**cal.extra, "refined_by_verify": {"session": str(session.path),
                                                                    "cameras": record}})
    return RefineResult(cal, out, "" if out else "no camera to refine")
