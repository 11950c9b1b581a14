"""Render thermal and visible camera images of a simulated :class:`~lasercal.sim.scene.Scene`.

Every pixel is a ray through the camera model (``camera.unproject``, so lens distortion is exact, not a warp of a
pinhole image), moved into the body frame by ``T_body_cam`` and cast with the scene's exact ray caster.

Anti-aliasing is adaptive and exact enough for sub-0.05 px geometric tests: one ray goes through each pixel centre
first; every pixel whose 3x3 neighbourhood sees more than one primitive or material (or, in the visible image, a
shadow boundary) is then re-rendered as the mean of S x S sub-pixel rays over the pixel's square
``[u - 1/2, u + 1/2] x [v - 1/2, v + 1/2]`` (multi-jittered: one ray in each of the S x S cells and in each of the
S^2 rows and columns, a pattern fixed per pixel, so renders are deterministic). For straight edges the 3x3 test is
exact: an edge that crosses a pixel's square separates its centre from one of the 8 neighbour centres. The pixel
value is thus the box-filtered scene radiance, the way a sensor pixel integrates light over its area. A feature
thinner than a pixel that falls between pixel centres everywhere is missed; targets are many pixels wide.

The split ``render_*_clean`` (deterministic, expensive) / ``thermal_counts`` and ``visible_gray`` (noise, cheap)
lets a caller render a fixed camera once and draw fresh noise for every capture.

Thermal model (THERMAL-EYE 5000XP-like): apparent temperature ``emissivity * T + (1 - emissivity) * ambient``
(the surface reflects the surroundings), rays that hit nothing see a cold sky, a Gaussian optical PSF, white
temporal noise of standard deviation NETD, a small smooth fixed-pattern term, 16-bit counts in centikelvin,
``counts = round(100 * (T_C + 273.15))`` (CONVENTIONS.md "Thermal images"). Sub-pixel samples are averaged in
temperature, not radiance: over the contrasts of calibration targets (< 50 K) the difference is a few percent of
an edge pixel's value and symmetric around a target, so it does not move centroids.

Visible model (Basler acA1300-30gc-like): Lambertian ``255 * albedo * (ambient + light_power * cos(i) / d^2)``
from one point light (optionally shadowed), a uniform sky, optional Gaussian blur, radial vignetting, Gaussian
noise in 8-bit units, rounding and clipping to uint8. A lit sphere is brighter on the side facing the light, so its
intensity centroid is not its geometric centre: detectors must fit edges, not threshold and average.

All frames follow FORMATS.md: scene in the body frame (metres), camera optical frame z forward, x right, y down,
pixel centres at integer coordinates (OpenCV).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Callable, Sequence

import cv2
import numpy as np

from lasercal.geometry.camera import CameraModel
from lasercal.geometry.pose import check_T
from lasercal.sim.scene import Hits, Scene

KELVIN_OFFSET_C = 273.15
COUNTS_PER_KELVIN = 100.0
"""16-bit thermal counts are centikelvin: ``counts = round(100 * (T_C + 273.15))``."""

_CHUNK_RAYS = 1 << 18
_TILE_PX = 48


# --- options ------------------------------------------------------------------------------------------------------

@dataclass
class ThermalOptions:
    """How the thermal camera sees the scene.

    netd_k : noise equivalent temperature difference, K (standard deviation of white per-pixel temporal noise)
    blur_sigma_px : standard deviation of the Gaussian optical PSF, pixels (0 disables)
    sky_c : apparent temperature of rays that hit nothing, C; None means ``scene.ambient_c - 25``
    vignetting_k : smooth radial fixed pattern added by :func:`thermal_counts`: apparent temperature change at the
        image corners relative to the centre, K (quadratic in the distance from the image centre; negative =
        corners read cooler). Deterministic, the same for every capture.
    supersample : S, the edge pixels are averaged over S x S sub-pixel rays (1 disables anti-aliasing)
    """

    netd_k: float = 0.05
    blur_sigma_px: float = 0.6
    sky_c: float | None = None
    vignetting_k: float = -0.1
    supersample: int = 8


@dataclass
class VisibleOptions:
    """How the visible camera sees the scene.

    light_body : (3,) position of the point light in the body frame, metres
    light_power : irradiance scale, m^2: a surface at distance d facing the light receives ``light_power / d^2``
        (1 = the full-scale irradiance that brings albedo 1 to grey 255 without ambient)
    ambient : uniform irradiance added everywhere (same unit), so shadows and the far side are not black
    shadows : cast shadow rays from each hit to the light
    sky : grey level (8-bit units) of rays that hit nothing
    blur_sigma_px : Gaussian optical blur, pixels (0 disables)
    vignetting : fraction of brightness lost at the image corners (quadratic radial falloff), applied by
        :func:`visible_gray`
    noise_sigma : standard deviation of the Gaussian pixel noise, 8-bit grey levels
    supersample : S, the edge pixels are averaged over S x S sub-pixel rays (1 disables anti-aliasing)
    """

    light_body: np.ndarray = field(default_factory=lambda: np.array([1.0, 2.0, 4.0]))
    light_power: float = 20.0
    ambient: float = 0.15
    shadows: bool = True
    sky: float = 180.0
    blur_sigma_px: float = 0.0
    vignetting: float = 0.15
    noise_sigma: float = 2.0
    supersample: int = 8


@dataclass
class RenderTruth:
    """Per-pixel ground truth of a render (all (H, W)).

    prim : primitive index hit by the ray through the pixel centre (-1: nothing)
    material : material index at the pixel centre (-1: nothing)
    range_m : distance from the camera centre to the hit along the ray, metres (inf: nothing)
    supersampled : the pixel was anti-aliased (its 3x3 neighbourhood sees more than one primitive or material)
    """

    prim: np.ndarray
    material: np.ndarray
    range_m: np.ndarray
    supersampled: np.ndarray


# A shader maps the hits of unit rays and their tile labels (N,) (see :meth:`Scene.raycast_from`) to
# (values (N,), edge keys (N,) int64).
Shader = Callable[[Hits, np.ndarray], tuple[np.ndarray, np.ndarray]]


# --- thermal ------------------------------------------------------------------------------------------------------

def apparent_temperature_c(scene: Scene) -> np.ndarray:
    """(n_materials,) apparent temperature of each material, C: ``e * T + (1 - e) * scene.ambient_c``."""
    return np.array([m.emissivity * m.temperature_c + (1.0 - m.emissivity) * scene.ambient_c
                     for m in scene.materials], dtype=np.float64)


def render_thermal_clean(scene: Scene, camera: CameraModel, T_body_cam, options: ThermalOptions | None = None, *,
                         return_truth: bool = False):
    """Noise-free thermal image: apparent temperature, C, anti-aliased and blurred by the PSF.

    Parameters
    ----------
    scene : the simulated world (body frame)
    camera : intrinsics and distortion of the thermal camera
    T_body_cam : (4, 4) float, maps optical-frame points of the camera into the body frame
    options : :class:`ThermalOptions` (defaults when None)
    return_truth : also return a :class:`RenderTruth`

    Returns
    -------
    (H, W) float64 apparent temperature, C; with ``return_truth``, ``(image, truth)``.
    """
    options = options or ThermalOptions()
    sky_c = scene.ambient_c - 25.0 if options.sky_c is None else float(options.sky_c)
    lut = np.append(apparent_temperature_c(scene), sky_c)       # index -1 -> sky

    def shade(hits: Hits, tiles: np.ndarray):
        return lut[hits.material], _material_key(scene, hits)

    image, truth = _render(scene, camera, T_body_cam, shade, options.supersample)
    image = _blur(image, options.blur_sigma_px)
    return (image, truth) if return_truth else image


def thermal_counts(clean_c: np.ndarray, rng: np.random.Generator, options: ThermalOptions | None = None) -> np.ndarray:
    """One thermal capture from a clean render: (H, W) uint16 counts in centikelvin.

    Adds the fixed radial pattern ``options.vignetting_k`` and white noise of standard deviation ``options.netd_k``
    (drawn from ``rng``) to ``clean_c`` (C), then ``counts = round(100 * (T_C + 273.15))``, clipped to 0..65535.
    """
    options = options or ThermalOptions()
    clean_c = np.asarray(clean_c, dtype=np.float64)
    if clean_c.ndim != 2:
        raise ValueError(f"{clean_c.shape=} but expected (H, W)")
    t_c = clean_c + options.vignetting_k * _radial2(clean_c.shape)
    t_c = t_c + rng.normal(0.0, options.netd_k, size=clean_c.shape)
    counts = np.rint(COUNTS_PER_KELVIN * (t_c + KELVIN_OFFSET_C))
    return np.clip(counts, 0, 65535).astype(np.uint16)


def celsius_from_counts(counts) -> np.ndarray:
    """Inverse of the count convention: uint16 centikelvin -> float64 C."""
    return np.asarray(counts, dtype=np.float64) / COUNTS_PER_KELVIN - KELVIN_OFFSET_C


# --- visible ------------------------------------------------------------------------------------------------------

def render_visible_clean(scene: Scene, camera: CameraModel, T_body_cam, options: VisibleOptions | None = None, *,
                         return_truth: bool = False):
    """Noise-free visible image in 8-bit grey units (float64, not clipped; values above 255 saturate later).

    Lambertian shading ``255 * albedo * (ambient + light_power * max(0, n . l) / d^2 * lit)`` from the point light
    at ``options.light_body``; ``lit`` is 0 where a shadow ray from the hit towards the light meets another surface
    (``options.shadows``). Rays that hit nothing see ``options.sky``. Parameters and return as
    :func:`render_thermal_clean`.
    """
    options = options or VisibleOptions()
    light = np.asarray(options.light_body, dtype=np.float64).reshape(3)
    albedo = np.append(np.array([m.albedo for m in scene.materials], dtype=np.float64), 0.0)

    def shade(hits: Hits, tiles: np.ndarray):
        hit = hits.prim >= 0
        value = np.full(len(hits.t), float(options.sky))
        to_light = light - hits.point[hit]
        d2 = np.einsum("ij,ij->i", to_light, to_light)
        d = np.sqrt(d2)
        cos = np.einsum("ij,ij->i", hits.normal[hit], to_light) / d
        # normals face the camera ray, so cos < 0 means the light is behind the surface as seen from the camera
        lit = cos > 0
        if options.shadows and np.any(lit):
            # Shadow rays are cast from the light towards the hits (one common origin, so primitives can be culled
            # per group of rays); the hit is lit when nothing lies before it (1 um margin for the hit surface).
            idx = np.flatnonzero(lit)
            lit[idx] = ~_blocked(scene, light, -to_light[idx], d[idx] * (1.0 - 1e-9) - 1e-6, tiles[hit][idx])
        irradiance = options.ambient + options.light_power * np.where(lit, cos, 0.0) / d2
        value[hit] = 255.0 * albedo[hits.material[hit]] * irradiance
        key = 2 * _material_key(scene, hits)
        key[hit] += (~lit).astype(np.int64)              # shadow boundaries are edges too
        return value, key

    image, truth = _render(scene, camera, T_body_cam, shade, options.supersample)
    image = _blur(image, options.blur_sigma_px)
    return (image, truth) if return_truth else image


def visible_gray(clean: np.ndarray, rng: np.random.Generator, options: VisibleOptions | None = None) -> np.ndarray:
    """One visible capture from a clean render: (H, W) uint8.

    Applies the radial vignetting ``options.vignetting``, adds Gaussian noise of ``options.noise_sigma`` grey levels
    (drawn from ``rng``), rounds and clips to 0..255.
    """
    options = options or VisibleOptions()
    clean = np.asarray(clean, dtype=np.float64)
    if clean.ndim != 2:
        raise ValueError(f"{clean.shape=} but expected (H, W)")
    g = clean * (1.0 - options.vignetting * _radial2(clean.shape))
    g = g + rng.normal(0.0, options.noise_sigma, size=clean.shape)
    return np.clip(np.rint(g), 0, 255).astype(np.uint8)


# --- coverage (ground truth for detectors) ------------------------------------------------------------------------

def render_coverage(scene: Scene, camera: CameraModel, T_body_cam, prims: Sequence[int], supersample: int = 8, *,
                    return_truth: bool = False):
    """(H, W) float64 fraction of each pixel's area in which the primitives ``prims`` are the visible surface.

    The same anti-aliasing as the renders (S x S sub-pixel rays where the 3x3 neighbourhood changes primitive), so
    the coverage-weighted centroid of a target is its silhouette's area centroid to a few thousandths of a pixel.
    """
    ids = np.asarray(list(prims), dtype=np.int64)

    def shade(hits: Hits, tiles: np.ndarray):
        return np.isin(hits.prim, ids).astype(np.float64), hits.prim.astype(np.int64)

    image, truth = _render(scene, camera, T_body_cam, shade, supersample)
    return (image, truth) if return_truth else image


# --- machinery ----------------------------------------------------------------------------------------------------

def _material_key(scene: Scene, hits: Hits) -> np.ndarray:
    """(N,) int64 label that changes whenever the primitive or the material changes (-1 hits map to 0)."""
    n_mat = len(scene.materials) + 1
    return (hits.prim.astype(np.int64) + 1) * n_mat + (hits.material.astype(np.int64) + 1)


def _render(scene: Scene, camera: CameraModel, T_body_cam, shade: Shader, supersample: int):
    T_body_cam = check_T(T_body_cam)
    S = int(supersample)
    if S < 1:
        raise ValueError(f"supersample={supersample} but expected an integer >= 1")
    R_body_cam = T_body_cam[:3, :3]
    origin = T_body_cam[:3, 3].copy()
    H, W = camera.height, camera.width
    n = H * W
    v_pix, u_pix = np.divmod(np.arange(n), W)
    tiles_x = -(-W // _TILE_PX)
    tile = (v_pix // _TILE_PX) * tiles_x + u_pix // _TILE_PX          # (n,) tile label of each pixel

    # pass 1: one ray per pixel centre, in blocks of whole tile rows (bounded memory)
    rays_cam = _pixel_center_rays(camera)
    value = np.empty(n)
    key = np.empty(n, dtype=np.int64)
    prim = np.empty(n, dtype=np.int32)
    material = np.empty(n, dtype=np.int32)
    range_m = np.empty(n)
    block = W * _TILE_PX * max(1, _CHUNK_RAYS // (W * _TILE_PX))
    for s in range(0, n, block):
        sl = slice(s, min(n, s + block))
        hits = scene.raycast_from(origin, rays_cam[sl] @ R_body_cam.T, tile[sl])
        value[sl], key[sl] = shade(hits, tile[sl])
        prim[sl], material[sl], range_m[sl] = hits.prim, hits.material, hits.t

    # pass 2: S x S sub-pixel rays where the 3x3 neighbourhood is not one surface
    key = key.reshape(H, W)
    edge = _mixed_3x3(key) if S > 1 else np.zeros((H, W), dtype=bool)
    idx = np.flatnonzero(edge)
    if idx.size:
        u_edge, v_edge = u_pix[idx], v_pix[idx]
        sub = _subpixel_offsets(u_edge, v_edge, S)                          # (n_edge, S^2, 2)
        per_chunk = max(1, _CHUNK_RAYS // (S * S))
        for s in range(0, idx.size, per_chunk):
            sl = slice(s, s + per_chunk)
            ids = idx[sl]
            uv = np.column_stack([u_edge[sl], v_edge[sl]]).astype(np.float64)
            uv_sub = (uv[:, None, :] + sub[sl]).reshape(-1, 2)
            dirs_sub = _unit_rows(camera.unproject(uv_sub) @ R_body_cam.T)
            tile_sub = np.repeat(tile[ids], S * S)
            v, _ = shade(scene.raycast_from(origin, dirs_sub, tile_sub), tile_sub)
            value[ids] = v.reshape(len(ids), S * S).mean(axis=1)

    truth = RenderTruth(prim=prim.reshape(H, W), material=material.reshape(H, W), range_m=range_m.reshape(H, W),
                        supersampled=edge)
    return value.reshape(H, W), truth


def _blocked(scene: Scene, origin: np.ndarray, dirs: np.ndarray, max_t: np.ndarray, tiles: np.ndarray) -> np.ndarray:
    """(N,) bool: the segment from ``origin`` along ``dirs`` (N, 3) meets a surface before ``max_t`` (N,).

    Shadow rays, cast from the light. Like :meth:`Scene.raycast_from`, rays are grouped by ``tiles`` and each group
    is cast only against primitives whose bounding sphere meets its cone of directions; segments also skip
    primitives beyond every segment end, and planes (rect, disk) with every segment end on the origin's side, which
    removes a lit plane itself from its own shadow test (the segments end 1 um before the surface).
    """
    origin = np.asarray(origin, dtype=np.float64).reshape(3)
    dirs = _unit_rows(np.asarray(dirs, dtype=np.float64).reshape(-1, 3))
    n = len(dirs)
    first_t = np.full(n, np.inf)
    if n == 0 or not scene.primitives:
        return np.zeros(n, dtype=bool)
    centers, radii = scene.bounding_spheres()
    w = centers - origin
    dist = np.linalg.norm(w, axis=1)
    inside = dist <= radii
    w_unit = w / np.where(dist > 0, dist, 1.0)[:, None]
    beta = np.arcsin(np.clip(radii / np.where(dist > 0, dist, 1.0), 0.0, 1.0))    # angular radius seen from origin
    planar = [k for k, p in enumerate(scene.primitives) if p.kind in ("rect", "disk")]
    plane_n = np.array([scene.primitives[k].normal for k in planar]).reshape(-1, 3)
    plane_side = np.einsum("ij,ij->i", -w[planar], plane_n)                      # signed height of the origin
    # work in tile order so that every group is a contiguous slice; undo the permutation at the end
    order = np.argsort(tiles, kind="stable")
    dirs_sorted = dirs[order]
    t_end_sorted = np.asarray(max_t, dtype=np.float64)[order]
    starts = np.concatenate([[0], np.flatnonzero(np.diff(tiles[order])) + 1, [n]])
    for a, b in zip(starts[:-1], starts[1:]):
        d = dirs_sorted[a:b]
        t_end = t_end_sorted[a:b]
        axis = d.sum(axis=0)
        axis /= np.linalg.norm(axis)
        half = np.arccos(np.clip((d @ axis).min(), -1.0, 1.0))
        angle = np.arccos(np.clip(w_unit @ axis, -1.0, 1.0))
        candidate = (inside | (angle <= half + beta + 1e-9)) & (dist - radii <= t_end.max() + 1e-6)
        if planar:
            # signed height of each segment end over each plane, relative to the origin's side
            h_end = plane_side[:, None] + ((d * t_end[:, None]) @ plane_n.T).T           # (n_planar, n_group)
            crosses = (np.abs(plane_side) < 1e-12) | np.any(h_end * np.sign(plane_side)[:, None] < -1e-9, axis=1)
            candidate[planar] &= crosses
        keep = np.flatnonzero(candidate)
        if keep.size:
            sub = Scene(materials=scene.materials, primitives=[scene.primitives[k] for k in keep],
                        ambient_c=scene.ambient_c)
            first_t[a:b] = sub.raycast(origin, d).t
    blocked = np.empty(n, dtype=bool)
    blocked[order] = first_t < t_end_sorted
    return blocked


_N_PATTERNS = 1024


@lru_cache(maxsize=4)
def _multijitter_patterns(S: int) -> np.ndarray:
    """(_N_PATTERNS, S^2, 2) sub-pixel offsets in [-1/2, 1/2)^2: correlated multi-jittered sampling (Chiu, Shirley and
    Wang 1994). Each pattern has one sample in each of the S x S cells *and* one in each of the S^2 columns and S^2
    rows of width 1/S^2 (n-rooks), so an edge along a pixel axis is located to 1/S^2 px, not 1/S px as with a regular
    grid (where every pixel along a straight image-aligned edge makes the same error and the errors add up).
    Fixed seed: renders are deterministic."""
    rng = np.random.default_rng(0x1A5E)
    i, j = np.meshgrid(np.arange(S), np.arange(S), indexing="ij")          # cell column i, cell row j
    perm_x = np.argsort(rng.random((_N_PATTERNS, S, S)), axis=2)           # per column: which x-substratum
    perm_y = np.argsort(rng.random((_N_PATTERNS, S, S)), axis=2)           # per row: which y-substratum
    jitter = rng.random((_N_PATTERNS, S, S, 2))
    x = (i + (perm_x[:, i, j] + jitter[..., 0]) / S) / S
    y = (j + (perm_y[:, j, i] + jitter[..., 1]) / S) / S
    out = np.stack([x, y], axis=-1).reshape(_N_PATTERNS, S * S, 2) - 0.5
    out.setflags(write=False)
    return out


def _subpixel_offsets(u: np.ndarray, v: np.ndarray, S: int) -> np.ndarray:
    """(n, S^2, 2) sample offsets for pixels (u, v): a pattern chosen by a hash of the pixel, so neighbouring pixels
    along an edge make independent errors and a pixel's samples do not depend on the rest of the scene."""
    h = (u.astype(np.int64) * 73856093) ^ (v.astype(np.int64) * 19349663)
    return _multijitter_patterns(S)[h % _N_PATTERNS]


def _mixed_3x3(key: np.ndarray) -> np.ndarray:
    """(H, W) bool: some pixel of the 3x3 neighbourhood (clipped at the border) has a different key."""
    H, W = key.shape
    pad = np.pad(key, 1, mode="edge")
    mixed = np.zeros((H, W), dtype=bool)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            if dy == 1 and dx == 1:
                continue
            mixed |= pad[dy:dy + H, dx:dx + W] != key
    return mixed


@lru_cache(maxsize=4)
def _center_rays_cached(width: int, height: int, K_bytes: bytes, dist_bytes: bytes, model: str) -> np.ndarray:
    camera = CameraModel(width, height, np.frombuffer(K_bytes).reshape(3, 3), np.frombuffer(dist_bytes), model)
    v, u = np.mgrid[0:height, 0:width]
    rays = _unit_rows(camera.unproject(np.column_stack([u.ravel(), v.ravel()]).astype(np.float64)))
    rays.setflags(write=False)
    return rays


def _pixel_center_rays(camera: CameraModel) -> np.ndarray:
    """(H*W, 3) optical-frame unit rays through the pixel centres, row-major; cached per camera model."""
    return _center_rays_cached(camera.width, camera.height, camera.K.tobytes(), camera.dist.tobytes(),
                               camera.distortion_model)


def _unit_rows(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _blur(image: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian PSF of standard deviation ``sigma_px`` (mirror border; symmetric, so centroids do not move)."""
    if sigma_px <= 0:
        return image
    return cv2.GaussianBlur(image, (0, 0), sigmaX=float(sigma_px), sigmaY=float(sigma_px),
                            borderType=cv2.BORDER_REFLECT)


def _radial2(shape: tuple[int, int]) -> np.ndarray:
    """(H, W) squared distance from the image centre, normalised to 1 at the corners."""
    H, W = shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    cu, cv = (W - 1) / 2.0, (H - 1) / 2.0
    return ((u - cu) ** 2 + (v - cv) ** 2) / (cu ** 2 + cv ** 2 or 1.0)
