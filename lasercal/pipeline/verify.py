"""`lasercal verify`: check a calibration without targets, each image against the scan's own edges.

Steps (:func:`verify` runs them; :func:`prepare_scene`, :func:`check_images`, :func:`camera_checks` and
:func:`overall` are the named steps, for a caller that checks several calibrations on one scan):

1. the scan in the body frame (:func:`lasercal.pipeline.scene.load_body_scan`) and its edges
   (:func:`lasercal.scan.edges.scan_edges`: depth discontinuities and intensity edges);
2. every image at the pose the calibration gives it (fixed cameras at their pose, pan-tilt cameras through the
   calibrated chain at the capture's reported angles: what the robot would use, so the unit's repeatability is
   part of what is checked);
3. per image: the scan's depth buffer in that camera, the edge points it sees (not hidden; a depth edge only where
   the camera too looks past the near object just beyond it: it sees the contour as the scanner did), the image's own
   edgels (thermal images as raw counts, visible as grey) and the rotation that aligns them
   (:func:`lasercal.solve.edge_align.align_edges`) with its cluster-robust covariance; a new registration's
   rotation uncertainty is added;
4. per camera: the captures' corrections combined in the camera's own frame (a random-effects weighted mean: the
   scatter between captures, e.g. a pan-tilt's per-move repeatability, widens the result), reported in body axes
   at the camera's reference pose (pan-tilt cameras at pan = tilt = 0);
5. the decision, per camera, on the rotation as a whole (:func:`decide`): *misaligned* when the correction is
   significant (Mahalanobis norm beyond :data:`SIGNIFICANT_CHI2`) and its angle may reach the tolerance
   (``|c| + REACH_SIGMAS * sigma >= tolerance``); *unverified* when the images cannot resolve the tolerance (a
   sigma above :data:`RESOLVE_FRACTION` of it in some direction, or too few edges); else *pass*. The session passes
   when every camera passes; it is misaligned when a camera is.

Nothing here parses arguments or prints.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..errors import InputError
from ..geometry.pose import AXES

TOLERANCE_RAD = 0.001
"""Default tolerance on the rotation's angle, whatever its axis (FORMATS.md: 1 mrad; see :func:`decide`)."""
SIGNIFICANT_CHI2 = 14.16
"""A rotation is significant when its Mahalanobis norm squared exceeds the 99.73 % point of chi-square with 3
degrees of freedom (the 3-sigma level of one axis: 0.27 % false alarms by noise alone)."""
REACH_SIGMAS = 2.0
"""... and counts as reaching the tolerance when ``|c| + 2 sigma >= tolerance`` (sigma along the rotation's own
axis): a 1 mrad error against a 1 mrad tolerance is flagged (the estimate falls 2 sigma short only 2 % of the
time)."""
RESOLVE_FRACTION = 0.5
"""An image or camera whose sigma on an axis exceeds half the tolerance cannot verify it (a correction at the
tolerance would not be significant)."""
SEARCH_RAD = 0.015
"""Largest correction searched for (15 mrad: about 11 px in the 320 x 240 thermal camera, 18 px in the visible)."""
SYSTEMATIC_SHIFT_PX = 0.15
"""The part of an image's error its own residual scatter cannot show: where the scan puts a scene's edges (its
sampling, the extrapolation of a surface to its contour, the parallax of what the scanner and the camera see)
is off by a fraction of a pixel that is common to the whole image. Measured by tools/bench_verify.py on the right
calibration: corrections of 0.1-0.2 px RMS in image shift against a reported 0.02-0.05 px; added in quadrature to
the image-shift axes (about the camera's x and y), not to the roll about its optical axis (whose reported sigma
matches its scatter)."""
SMOOTH_PX = {"thermal": 1.0, "visible": 1.0}
"""Gaussian smoothing (sigma, px) before the image gradients."""
ROT_AXES = AXES[3:]


@dataclass(frozen=True)
class VerifyOptions:
    """tolerance_rad : tolerance on the correction's angle (rad; the rotation as a whole, see :func:`decide`);
    cameras : names to verify (empty: all); registration : see lasercal.pipeline.scene; search_rad : largest
    correction searched for; workers : images at once; capture_poses : verify the calibration's own per-capture
    estimates where it has them (the captures it was made from) instead of the chain at the reported angles."""

    tolerance_rad: float = TOLERANCE_RAD
    cameras: tuple[str, ...] = ()
    registration: str = "auto"
    search_rad: float = SEARCH_RAD
    workers: int = 2
    capture_poses: bool = False


@dataclass(frozen=True, eq=False)
class ImageCheck:
    """One image: ``alignment`` (lasercal.solve.edge_align.EdgeAlignment), ``correction`` (3,) and ``cov`` (3, 3)
    in body axes with the registration's uncertainty, its own ``status`` and ``reason``, the pose's source, the
    scan edges it sees, and the image's edgels (for the report's overlay)."""

    capture: str
    camera: str
    modality: str
    alignment: object
    correction: np.ndarray
    cov: np.ndarray
    status: str
    reason: str
    pose_source: str
    T_body_cam: np.ndarray
    n_scan_edges: int
    n_edgels: int
    image: str = ""
    systematic: np.ndarray | None = None
    """(3, 3) the part of ``cov`` that is SYSTEMATIC_SHIFT_PX (common to images of one scene: combined once)"""

    @property
    def sigma(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.cov), 0.0))


@dataclass(frozen=True, eq=False)
class CameraCheck:
    """One camera: the combined ``correction`` (3,) and ``cov`` (3, 3), body axes at ``T_body_cam_ref``;
    ``status``, ``reason``; ``n_images`` used; ``between_rad`` (3,) the scatter between captures beyond their own
    noise (random-effects tau, camera axes)."""

    camera: str
    correction: np.ndarray
    cov: np.ndarray
    status: str
    reason: str
    n_images: int
    T_body_cam_ref: np.ndarray
    between_rad: np.ndarray

    @property
    def sigma(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.cov), 0.0))


@dataclass(frozen=True, eq=False)
class VerifyResult:
    """status : "pass" | "misaligned" | "unverified"; cameras {name: CameraCheck}; images [ImageCheck];
    reason : why unverified; registration : "calibration" | "fiducials"; n_scan_edges : (depth, intensity)."""

    status: str
    cameras: dict
    images: list
    tolerance_rad: float
    registration: str
    reason: str = ""
    n_scan_edges: tuple = (0, 0)
    warnings: list = field(default_factory=list)
    time_s: dict = field(default_factory=dict)


def decide(correction, cov, tolerance_rad: float) -> tuple[str, str]:
    """(status, reason) of one rotation correction (3,) with its covariance (3, 3) against the tolerance.

    The rotation is judged as a whole, whatever its axis (a 1 mrad error split between pitch and yaw is a 1 mrad
    error): *misaligned* when it is significant (Mahalanobis norm squared beyond :data:`SIGNIFICANT_CHI2`) and its
    angle may reach the tolerance (``|c| + REACH_SIGMAS * sigma_along_c >= tolerance``); *unverified* when some
    direction's sigma exceeds :data:`RESOLVE_FRACTION` of the tolerance; else *pass*.
    """
    c = np.asarray(correction, dtype=np.float64)
    cov = np.asarray(cov, dtype=np.float64)
    if cov.shape == (3,):                      # per-axis sigmas given
        cov = np.diag(cov ** 2)
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(cov))):
        return "unverified", "no correction could be estimated"
    angle = float(np.linalg.norm(c))
    sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
    axes = " ".join(f"{k.split('_')[0]} {v * 1e3:+.2f}" for k, v in zip(ROT_AXES, c))
    if angle > 0:
        d2 = float(c @ np.linalg.pinv(cov) @ c)
        sigma_along = float(np.sqrt(max((c / angle) @ cov @ (c / angle), 0.0)))
        if d2 > SIGNIFICANT_CHI2 and angle + REACH_SIGMAS * sigma_along >= tolerance_rad:
            return "misaligned", (f"rotation {angle * 1e3:.2f} ± {sigma_along * 1e3:.2f} mrad ({axes} mrad; "
                                  f"tolerance {tolerance_rad * 1e3:g} mrad)")
    worst = float(np.sqrt(max(np.linalg.eigvalsh(cov).max(), 0.0)))
    if worst > RESOLVE_FRACTION * tolerance_rad:
        k = int(np.argmax(sig))
        return "unverified", (f"sigma up to {worst * 1e3:.2f} mrad ({ROT_AXES[k]} {sig[k] * 1e3:.2f}) is above half "
                              f"the tolerance ({tolerance_rad * 1e3:g} mrad): the edges cannot resolve it")
    return "pass", ""


def systematic_cov(camera, R_body_cam: np.ndarray) -> np.ndarray:
    """(3, 3) body-axes covariance of :data:`SYSTEMATIC_SHIFT_PX` for a camera model at orientation R_body_cam."""
    f = 0.5 * (camera.fx + camera.fy)
    s = SYSTEMATIC_SHIFT_PX / f
    R = np.asarray(R_body_cam, dtype=np.float64)
    return R @ np.diag([s * s, s * s, 0.0]) @ R.T


def _systematic_like(images, T_ref) -> np.ndarray:
    """The images' systematic covariance, moved to the reference orientation (the same camera: the same term)."""
    im = next((i for i in images if i.systematic is not None), None)
    if im is None:
        return np.zeros((3, 3))
    R = im.T_body_cam[:3, :3]
    local = R.T @ im.systematic @ R
    R_ref = np.asarray(T_ref, dtype=np.float64)[:3, :3]
    return R_ref @ local @ R_ref.T


def combine(images: list[ImageCheck], T_body_cam_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random-effects (DerSimonian-Laird) mean of per-image corrections, per axis of the camera's own frame.

    Returns (correction (3,), cov (3, 3)) in body axes at ``T_body_cam_ref`` and the between-image scatter tau (3,)
    (camera axes, rad). Images of one pose (a fixed camera) share their scene and its systematic errors: their
    combination keeps the median single-image sigma as a floor.
    """
    R_ref = np.asarray(T_body_cam_ref, dtype=np.float64)[:3, :3]
    c_cam = np.array([im.T_body_cam[:3, :3].T @ im.correction for im in images])
    own = [im.cov - (im.systematic if im.systematic is not None else 0.0) for im in images]
    v_cam = np.array([np.diag(im.T_body_cam[:3, :3].T @ c @ im.T_body_cam[:3, :3]) for im, c in zip(images, own)])
    v_cam = np.maximum(v_cam, 1e-18)
    n = len(images)
    w0 = 1.0 / v_cam
    mean0 = (w0 * c_cam).sum(0) / w0.sum(0)
    tau2 = np.zeros(3)
    if n > 1:
        Q = (w0 * (c_cam - mean0) ** 2).sum(0)
        denom = w0.sum(0) - (w0 ** 2).sum(0) / w0.sum(0)
        tau2 = np.maximum(0.0, (Q - (n - 1)) / np.maximum(denom, 1e-30))
    w = 1.0 / (v_cam + tau2)
    mean = (w * c_cam).sum(0) / w.sum(0)
    var = 1.0 / w.sum(0)
    poses = {im.T_body_cam.round(6).tobytes() for im in images}
    floor = np.median(v_cam, axis=0) / len(poses)
    var = np.maximum(var, floor)
    return R_ref @ mean, R_ref @ np.diag(var) @ R_ref.T, np.sqrt(tau2)


def _image_array(path) -> np.ndarray:
    """The image as read, in float32 (thermal: raw counts, 8- or 16-bit; visible: grey)."""
    from ..image.load import read_image

    return read_image(path).astype(np.float32)


def _check_image(view, body, edges, options, reg_cov, cache, lock, search_px_of) -> ImageCheck:
    from ..image.edges import image_edgels
    from ..scan.edges import DEPTH
    from ..scan.visibility import contour_seen, points_visible, view_of_scan
    from ..solve.edge_align import AlignOptions, align_edges

    cam = view.spec.intrinsics
    key = (view.camera, view.T_body_cam.tobytes())
    with lock:
        entry = cache.setdefault(key, {"lock": threading.Lock(), "done": None})
    with entry["lock"]:
        if entry["done"] is None:
            geo = view_of_scan(cam, view.T_body_cam, body.points_body, body.blocks, body.sampling, body.stations)
            # an edge counts when the camera sees both sides of it: a depth edge only where the camera, too, looks
            # past the near object just beyond it (else it sees a face the scanner did not, the side of a post or
            # the top of a crate, and its own contour is elsewhere); an intensity edge with both returns seen
            seen = points_visible(cam, view.T_body_cam, geo, edges.points_body)
            depth = np.flatnonzero(seen & (edges.kind == DEPTH))
            seen[depth] &= contour_seen(cam, view.T_body_cam, geo, edges.points_body[depth],
                                        edges.across_body[depth], body.stations)
            flat = np.flatnonzero(seen & (edges.kind != DEPTH))
            seen[flat] &= points_visible(cam, view.T_body_cam, geo, edges.across_body[flat])
            entry["done"] = np.flatnonzero(seen)
    seen = entry["done"]
    img = _image_array(view.image)
    if img.shape[:2] != (cam.height, cam.width):
        raise InputError(f"image is {img.shape[1]}x{img.shape[0]} but the intrinsics of '{view.camera}' say "
                         f"{cam.width}x{cam.height}", path=str(view.image), fix="check the image belongs to the camera")
    edgels = image_edgels(img, SMOOTH_PX.get(view.spec.modality, 1.0))
    al = align_edges(cam, view.T_body_cam, edges.points_body[seen], edges.across_body[seen], edgels,
                     AlignOptions(search_px=search_px_of(cam)))
    cov = al.cov + (reg_cov if reg_cov is not None and al.ok else 0.0)
    sys_cov = systematic_cov(cam, view.T_body_cam[:3, :3])
    if al.ok:
        cov = cov + sys_cov
    status, reason = decide(al.correction_rad, cov, options.tolerance_rad) if al.ok else ("unverified", al.reason)
    return ImageCheck(view.capture, view.camera, view.spec.modality, al, al.correction_rad, cov, status, reason,
                      view.pose_source, view.T_body_cam, int(seen.size), edgels.n, str(view.image), sys_cov)


@dataclass(frozen=True, eq=False)
class VerifyScene:
    """What verify needs of the scan, computed once: ``body`` (lasercal.pipeline.scene.BodyScan), ``edges``
    (lasercal.scan.edges.ScanEdges) and the time it took."""

    body: object
    edges: object
    time_s: dict = field(default_factory=dict)


def prepare_scene(session, calibration, calibration_path=None, registration: str = "auto",
                  progress: Callable[[str], None] | None = None) -> VerifyScene:
    """Steps 1 of the module docstring: the scan in the body frame and its edges."""
    from ..scan.edges import DEPTH, INTENSITY, scan_edges
    from .scene import load_body_scan

    say = progress or (lambda msg: None)
    t0 = time.perf_counter()
    body = load_body_scan(session, calibration, calibration_path, registration, say)
    if body.located is not None and not body.located.all():
        raise InputError("the scan has neither an organised grid (rowIndex/columnIndex) nor a scan pose, so the "
                         "scanner's position and its depth edges cannot be found", path=str(session.scan_file),
                         fix="give the scanner's own export (E57 with its grid, or with each scan's pose)")
    t1 = time.perf_counter()
    edges = scan_edges(body.points_body, body.intensity, body.parts, body.slices, body.origins_body,
                       body.sampling.step_rad)
    say(f"scan edges: {edges.count(DEPTH):,} depth, {edges.count(INTENSITY):,} intensity")
    return VerifyScene(body, edges, {"scan": t1 - t0, "scan_edges": time.perf_counter() - t1})


def check_images(views, scene: VerifyScene, options: VerifyOptions = VerifyOptions(),
                 progress: Callable[[str], None] | None = None) -> list[ImageCheck]:
    """Step 3: every view (lasercal.pipeline.scene.CameraView) against the scan's edges, two at a time."""
    say = progress or (lambda msg: None)
    body = scene.body
    reg_cov = np.asarray(body.registration_cov)[3:, 3:] if body.registration_cov is not None else None

    def search_px_of(cam):
        return float(np.clip(options.search_rad * 0.5 * (cam.fx + cam.fy), 3.0, 40.0))

    cache, lock = {}, threading.Lock()
    images = []
    with ThreadPoolExecutor(max_workers=max(1, options.workers)) as pool:
        futures = [pool.submit(_check_image, v, body, scene.edges, options, reg_cov, cache, lock, search_px_of)
                   for v in views]
        for v, fut in zip(views, futures):
            im = fut.result()
            images.append(im)
            al = im.alignment
            if al.ok:
                say(f"{v.capture}/{v.camera}: {al.n_inliers} of {al.n_points} edge points matched, edge RMS "
                    f"{al.edge_rms_px:.2f} px, correction " + " ".join(f"{x * 1e3:+.2f}" for x in im.correction)
                    + " ± " + " ".join(f"{x * 1e3:.2f}" for x in im.sigma) + f" mrad: {im.status}")
            else:
                say(f"{v.capture}/{v.camera}: {im.reason}")
    return images


def camera_checks(images: list[ImageCheck], calibration, tolerance_rad: float, registration_cov=None) -> dict:
    """Steps 4 and 5: per camera, the combined correction and the decision. ``registration_cov``: (3, 3) rotation
    covariance of a new registration (body axes), to say when it is what limits the check."""
    cameras = {}
    for name in dict.fromkeys(im.camera for im in images):
        ims = [im for im in images if im.camera == name and im.alignment.ok]
        mount = calibration.cameras[name].mount
        T_ref = calibration.T_body_cam(name) if mount == "body" else calibration.T_body_cam(name, 0.0, 0.0)
        if not ims:
            reasons = sorted({im.reason for im in images if im.camera == name})
            cameras[name] = CameraCheck(name, np.full(3, np.nan), np.full((3, 3), np.nan), "unverified",
                                        "no image could be aligned: " + "; ".join(reasons), 0, T_ref,
                                        np.full(3, np.nan))
            continue
        c, cov, tau = combine(ims, T_ref)
        cov = cov + _systematic_like(ims, T_ref)      # common to the images of one scene: once, not averaged
        status, reason = decide(c, cov, tolerance_rad)
        if status == "unverified" and registration_cov is not None:
            reg = np.sqrt(np.diag(registration_cov))
            if np.any(reg > RESOLVE_FRACTION * tolerance_rad):
                reason += (" (the scan's new registration through the hull fiducials alone is ± "
                           + " ".join(f"{v * 1e3:.2f}" for v in reg) + " mrad: verify on the calibration's own "
                           "scan, --registration calibration, or scan the fiducials from closer)")
        cameras[name] = CameraCheck(name, c, cov, status, reason, len(ims), T_ref, tau)
    return cameras


def overall(cameras: dict) -> tuple[str, str]:
    """The session's status and, when unverified, why."""
    statuses = [c.status for c in cameras.values()]
    if "misaligned" in statuses:
        return "misaligned", ""
    if "unverified" in statuses:
        return "unverified", "; ".join(f"camera '{c.camera}': {c.reason}" for c in cameras.values()
                                       if c.status == "unverified")
    return "pass", ""


def verify(session, calibration, calibration_path=None, options: VerifyOptions = VerifyOptions(),
           progress: Callable[[str], None] | None = None, scene: VerifyScene | None = None) -> VerifyResult:
    """Verify ``calibration`` on ``session`` (see the module docstring). ``scene``: a :func:`prepare_scene` result
    to reuse (the same session and registration)."""
    from ..scan.edges import DEPTH, INTENSITY
    from .scene import capture_views

    say = progress or (lambda msg: None)
    if not options.tolerance_rad > 0:
        raise InputError(f"tolerance {options.tolerance_rad}", key="--tolerance-rad", fix="give a positive angle")
    t0 = time.perf_counter()
    if scene is None:
        scene = prepare_scene(session, calibration, calibration_path, options.registration, say)
    times = dict(scene.time_s)
    views, warnings = capture_views(session, calibration, options.cameras,
                                    prefer_capture_estimates=options.capture_poses)
    views = [v for v in views if v.image.is_file() or warnings.append(f"{v.capture}/{v.camera}: image {v.image} "
                                                                      "not found; left out")]
    if not views:
        raise InputError("no image of the session can be used", path=str(session.path),
                         fix="check the captures' images and that the calibration has their cameras")
    t2 = time.perf_counter()
    images = check_images(views, scene, options, say)
    times["images"] = time.perf_counter() - t2
    reg = scene.body.registration_cov
    cameras = camera_checks(images, calibration, options.tolerance_rad,
                            np.asarray(reg)[3:, 3:] if reg is not None else None)
    status, reason = overall(cameras)
    times["total"] = time.perf_counter() - t0 + sum(scene.time_s.values())
    n_edges = (scene.edges.count(DEPTH), scene.edges.count(INTENSITY))
    return VerifyResult(status, cameras, images, options.tolerance_rad, scene.body.registration, reason, n_edges,
                        warnings, times)


def _rot(v) -> dict:
    return {k: float(x) for k, x in zip(ROT_AXES, v)}


def verify_dict(result: VerifyResult) -> dict:
    """The FORMATS.md JSON (``status``, per camera and capture ``edge_rms_px``, ``correction``, ``sigma``), with
    extra keys: per camera its combined ``correction``/``sigma``/``status``; per capture ``status``,
    ``n_points``, ``n_inliers``, ``edge_rms_corrected_px``; the tolerance and the registration used."""
    cams = {}
    for name, cc in result.cameras.items():
        caps = {}
        for im in result.images:
            if im.camera != name:
                continue
            al = im.alignment
            entry = {"edge_rms_px": float(al.edge_rms_px) if al.ok else None,
                     "correction": _rot(im.correction) if al.ok else None,
                     "sigma": _rot(im.sigma) if al.ok else None,
                     "status": im.status, "n_points": int(al.n_points), "n_inliers": int(al.n_inliers),
                     "edge_rms_corrected_px": float(al.edge_rms_corrected_px) if al.ok else None,
                     "pose": im.pose_source}
            if im.reason:
                entry["reason"] = im.reason
            caps[im.capture] = entry
        d = {"status": cc.status, "correction": _rot(cc.correction) if cc.n_images else None,
             "sigma": _rot(cc.sigma) if cc.n_images else None, "n_images": cc.n_images, "captures": caps}
        if cc.reason:
            d["reason"] = cc.reason
        cams[name] = d
    out = {"status": result.status if result.status != "unverified" else "unverified", "cameras": cams,
           "tolerance_rad": float(result.tolerance_rad), "registration": result.registration,
           "scan_edges": {"depth": int(result.n_scan_edges[0]), "intensity": int(result.n_scan_edges[1])}}
    if result.reason:
        out["reason"] = result.reason
    return out
