"""`lasercal colorize`: the thermal 3D model, every scan point with the temperature and colour the cameras saw.

Steps (each a named function below):

1. the scan in the body frame (:func:`lasercal.pipeline.scene.load_body_scan`);
2. the images and their camera poses (:func:`lasercal.pipeline.scene.capture_views`): fixed cameras at their
   calibrated pose, pan-tilt captures at their solved angles where the calibration has them;
3. per image (two at a time, on both cores): the points in view, projected through the lens model, the ones
   hidden behind a nearer surface removed with a depth buffer of the scan itself
   (:func:`lasercal.scan.visibility.view_of_scan`), the image sampled bilinearly at the rest
   (:func:`lasercal.image.sample.sample_bilinear`), thermal counts turned into kelvin by the robot file's
   radiometry; a fixed camera's captures (one pose) are one view: their mean image sampled once, their variance
   kept for the spread;
4. fusion over the views (:class:`lasercal.scan.fusion.FusionAccumulator`), each sample weighted by
   ``1 / range^2`` (nearer views resolve more) and by :data:`MIXED_PIXEL_WEIGHT` where the camera sees a depth
   edge within :data:`MIXED_RADIUS_PX` pixels (the pixel mixes the two surfaces through the lens's blur);
5. a :class:`lasercal.model.thermal_model.ThermalModel` (the command writes it as PLY).

Nothing here parses arguments or prints; progress goes to a callback.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np

from ..errors import InputError
from ..model.thermal_model import ThermalModel
from ..scan.fusion import METHODS, FusionAccumulator, ViewSamples
from .scene import CameraView, capture_views, load_body_scan

MIXED_PIXEL_WEIGHT = 0.01
"""Weight of a sample whose pixel lies within MIXED_RADIUS_PX of a depth edge the camera sees: used only when no
clean view of the point exists (a mixed pixel blends foreground and background temperatures)."""
MIXED_RADIUS_PX = 2
"""A thermal lens blurs over about 1-2 px (PSF sigma 0.6 px plus the 2 x 2 pixels of bilinear sampling)."""
DEPTH_EDGE_REL = 0.05
"""Neighbouring depths differing by more than 5 % (plus DEPTH_EDGE_ABS_M) are a depth edge in the camera's view."""
DEPTH_EDGE_ABS_M = 0.05


@dataclass(frozen=True)
class ColorizeOptions:
    """cameras : names to use (empty: all); method : "mean" (weighted mean with spread) or "best" (the most
    heavily weighted view: nearest, cleanest); registration : see lasercal.pipeline.scene; workers : images
    processed at once (threads)."""

    cameras: tuple[str, ...] = ()
    method: str = "mean"
    registration: str = "auto"
    workers: int = 2


@dataclass(frozen=True)
class ViewStats:
    """One image: how many scan points fell in it and how many it saw (not occluded), and its pose's source."""

    capture: str
    camera: str
    modality: str
    in_view: int
    visible: int
    pose_source: str


@dataclass(frozen=True, eq=False)
class ColorizeResult:
    model: ThermalModel
    views: list
    registration: str
    warnings: list = field(default_factory=list)
    time_s: dict = field(default_factory=dict)
    cpu_s: dict = field(default_factory=dict)
    """Per stage (scan, views, fusion, total): wall seconds (``time_s``) and CPU seconds of the process, all
    threads (``cpu_s``)."""

    @property
    def n_thermal(self) -> int:
        return int(np.count_nonzero(np.isfinite(self.model.temperature_k)))


def mixed_pixels(depth_buffer: np.ndarray, radius_px: int = MIXED_RADIUS_PX) -> np.ndarray:
    """(H, W) bool: within ``radius_px`` of a depth edge (or of pixels where the scan has no surface)."""
    k = np.ones((2 * radius_px + 1, 2 * radius_px + 1), np.uint8)
    d = np.where(np.isfinite(depth_buffer), depth_buffer, np.float32(1e6)).astype(np.float32)
    hi = cv2.dilate(d, k)
    lo = cv2.erode(d, k)
    return (hi - lo) > DEPTH_EDGE_REL * lo + DEPTH_EDGE_ABS_M


def _read_view_image(view: CameraView) -> np.ndarray:
    from ..image.load import read_image

    img = read_image(view.image, gray=view.spec.modality == "thermal")
    cam = view.spec.intrinsics
    if img.shape[:2] != (cam.height, cam.width):
        raise InputError(f"image is {img.shape[1]}x{img.shape[0]} but the intrinsics of '{view.camera}' say "
                         f"{cam.width}x{cam.height}", path=str(view.image), fix="check the image belongs to the camera")
    if view.spec.modality == "visible":
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB) if img.ndim == 2 else cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)
    return img


def _view_geometry(view: CameraView, body, cache: dict, lock):
    """The scan's View in this image (cached by camera and pose: a fixed camera's captures share it)."""
    from ..scan.visibility import view_of_scan

    key = (view.camera, view.T_body_cam.tobytes())
    with lock:
        entry = cache.setdefault(key, {"lock": threading.Lock(), "done": None})
    with entry["lock"]:  # the first thread computes it, the others wait for it
        if entry["done"] is None:
            geo = view_of_scan(view.spec.intrinsics, view.T_body_cam, body.points_body, body.blocks, body.sampling,
                               body.stations)
            vis = geo.visible
            uv = geo.uv[vis]
            mixed = mixed_pixels(geo.depth_buffer)
            col = np.clip(np.rint(uv[:, 0]), 0, mixed.shape[1] - 1).astype(np.intp)
            row = np.clip(np.rint(uv[:, 1]), 0, mixed.shape[0] - 1).astype(np.intp)
            rng = geo.range_m[vis]
            weight = (1.0 / np.maximum(rng, 0.1) ** 2).astype(np.float32)
            weight[mixed[row, col]] *= MIXED_PIXEL_WEIGHT
            entry["done"] = (geo.index[vis], uv, weight, len(geo.index))
    return entry["done"]


def _sample_group(views: list[CameraView], body, cache, lock):
    """(ViewSamples, [ViewStats]) of the images of one camera at one pose: their mean image sampled once (a
    bilinear sample of the mean is the mean of the samples), with the images' variance for the spread."""
    from ..image.sample import sample_bilinear

    first = views[0]
    index, uv, weight, n_in_view = _view_geometry(first, body, cache, lock)
    total = None
    total2 = None
    for v in views:
        img = _read_view_image(v).astype(np.float64)
        total = img if total is None else total + img
        if first.spec.modality == "thermal" and len(views) > 1:
            total2 = img * img if total2 is None else total2 + img * img
    k = len(views)
    mean = (total / k).astype(np.float32)
    values = sample_bilinear(mean, uv)
    variance = None
    if total2 is not None:
        var_img = np.maximum(total2 / k - (total / k) ** 2, 0.0).astype(np.float32)
        variance = sample_bilinear(var_img, uv)[:, None]
    if first.spec.modality == "thermal":
        rad = first.spec.radiometry
        values = (rad.kelvin(values).astype(np.float32) if rad is not None else values)[:, None]
        if variance is not None and rad is not None:
            variance = variance * np.float32(rad.kelvin_per_count ** 2)
    stats = [ViewStats(v.capture, v.camera, v.spec.modality, n_in_view, len(index), v.pose_source) for v in views]
    return ViewSamples(index, values, weight, count=k, variance=variance), stats


class _Done:
    """A finished result with the interface of a Future."""

    def __init__(self, value):
        self.value = value

    def result(self):
        return self.value


def colorize(session, calibration, calibration_path=None, options: ColorizeOptions = ColorizeOptions(),
             progress: Callable[[str], None] | None = None) -> ColorizeResult:
    """Build the thermal model of ``session``'s scan under ``calibration`` (see the module docstring)."""
    say = progress or (lambda msg: None)
    if options.method not in METHODS:
        raise InputError(f"fusion method {options.method!r}", key="--fusion", fix=f"use one of {', '.join(METHODS)}")
    times, cpu = {}, {}
    t0, c0 = time.perf_counter(), time.process_time()
    body = load_body_scan(session, calibration, calibration_path, options.registration, say)
    times["scan"], cpu["scan"] = time.perf_counter() - t0, time.process_time() - c0
    views, warnings = capture_views(session, calibration, options.cameras, prefer_capture_estimates=True)
    views = [v for v in views if v.image.is_file() or warnings.append(f"{v.capture}/{v.camera}: image {v.image} "
                                                                      "not found; left out")]
    if not views:
        raise InputError("no image of the session can be used", path=str(session.path),
                         fix="check the captures' images and that the calibration has their cameras")
    thermal_units = {v.camera: ("kelvin" if v.spec.radiometry is not None else "counts") for v in views
                     if v.spec.modality == "thermal"}
    if len(set(thermal_units.values())) > 1:
        warnings.append("thermal cameras with and without radiometry are mixed: "
                        + ", ".join(f"{c} in {u}" for c, u in thermal_units.items()))
    unit = "kelvin" if all(u == "kelvin" for u in thermal_units.values()) else "counts"
    n = body.n_points
    thermal = FusionAccumulator(n, 1, options.method, keep_spread=True)
    visible = FusionAccumulator(n, 3, options.method, keep_spread=False)
    stats = []
    cache, lock = {}, threading.Lock()
    groups: dict = {}
    for v in views:                      # images of one camera at one pose are sampled as one (their mean)
        groups.setdefault((v.camera, v.T_body_cam.tobytes()), []).append(v)
    t1, c1 = time.perf_counter(), time.process_time()
    with ThreadPoolExecutor(max_workers=max(1, options.workers)) as pool:
        if options.workers > 1:
            results = [pool.submit(_sample_group, g, body, cache, lock) for g in groups.values()]
        else:   # in this thread, one image at a time (a profiler sees the work)
            results = (_Done(_sample_group(g, body, cache, lock)) for g in groups.values())
        done = 0
        for g, fut in zip(groups.values(), results):
            samples, sts = fut.result()
            (thermal if g[0].spec.modality == "thermal" else visible).add(samples)
            stats += sts
            done += len(g)
            say(f"{g[0].camera} ({', '.join(v.capture for v in g)}): {sts[0].visible:,} of {sts[0].in_view:,} "
                f"points in view seen ({done}/{len(views)} images)")
    times["views"], cpu["views"] = time.perf_counter() - t1, time.process_time() - c1
    t2, c2 = time.perf_counter(), time.process_time()
    ft, fv = thermal.result(), visible.result()
    rgb = np.zeros((n, 3), dtype=np.uint8)
    seen_rgb = np.isfinite(fv.value[:, 0])
    rgb[seen_rgb] = np.clip(np.rint(fv.value[seen_rgb]), 0, 255).astype(np.uint8)
    n_views = np.minimum(ft.n_views + fv.n_views, 255).astype(np.uint8)
    model = ThermalModel(points_body=body.points_body, temperature_k=ft.value[:, 0], rgb=rgb, n_views=n_views,
                         temperature_std_k=ft.spread[:, 0], unit=unit, body_frame=session.robot.body_frame)
    times["fusion"], cpu["fusion"] = time.perf_counter() - t2, time.process_time() - c2
    times["total"], cpu["total"] = time.perf_counter() - t0, time.process_time() - c0
    if not thermal_units:
        warnings.append("no thermal image was used: temperature_k is NaN everywhere")
    return ColorizeResult(model, stats, body.registration, warnings, times, cpu)
