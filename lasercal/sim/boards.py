"""Rendered views of a calibration chessboard, with the hard cases real sets have, and their exact corners.

:func:`render_board` draws one view of a chessboard seen by a :class:`~lasercal.geometry.camera.CameraModel` at
``T_cam_board`` and returns the image with the true image position of every inner corner and whether it can be
seen. It is a planar-texture renderer, much faster than the scene ray caster of :mod:`lasercal.sim.render`: every
sub-pixel sample ``(u, v)`` is unprojected through the exact lens model (``camera.unproject``, cached per camera),
intersected with the board plane through the inverse of the plane's homography ``[r1 r2 t]``, and the board's
texture is evaluated there; a pixel is the mean of its S x S samples (box filter: what a sensor pixel integrates).

What it models (each a real effect seen in the sets of ../shared/realdata or reported by users):

- a fiducial marker printed over the centre corners (an ArUco marker from OpenCV's dictionaries, in a white quiet
  zone; the corners under it cannot be seen) -- :class:`MarkerSpec`;
- boards cut by the image border, steep inclinations (70 deg and more) -- :func:`random_board_pose`;
- occluders in front of the board (a hand, a reflection): image-space ellipses of one level -- ``occluders``;
- thermal frames: heated squares a few kelvin above the others, low contrast, Gaussian PSF, NETD noise, written as
  16-bit centikelvin counts or as 8-bit AGC video (the frame's percentiles stretched to 0..255, as analog and many
  USB thermal cameras do; a hot object in view squeezes the board into a few dozen grey levels);
- low-resolution sensors upscaled by the camera's video output (``upscale``: rendered at 1/upscale resolution and
  resized with cubic interpolation, like the 160x120 -> 640x480 frames of thermal_board_czha626) and JPEG
  compression (``jpeg_quality``).

Frames: the board frame has its origin at the first inner corner (OpenCV's corner order), x along a row, y along a
column, z = 0 on the printed surface, metres (as :meth:`lasercal.image.boards.BoardSpec.object_points`). Pixels are
OpenCV's (the centre of the top-left pixel is (0, 0)). ``T_cam_board`` maps board points into the optical frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np
from scipy.ndimage import map_coordinates
from scipy.spatial.transform import Rotation

from ..geometry.camera import CameraModel
from ..image.boards import BoardSpec

KELVIN_OFFSET_C = 273.15
COUNTS_PER_KELVIN = 100.0
"""16-bit thermal counts are centikelvin (CONVENTIONS.md, "Thermal images")."""

CORNER_VISIBLE_MARGIN_PX = 3.0
"""A corner closer than this to the image border is not counted as visible: a detector needs pixels on all sides."""


@dataclass(frozen=True)
class MarkerSpec:
    """An ArUco marker printed over the board's centre.

    dictionary : OpenCV ArUco dictionary name, e.g. "DICT_4X4_50"
    marker_id : the marker's id in that dictionary
    side_squares : marker side in board squares (its black border included)
    quiet_squares : white margin around the marker, in squares (hides the corners under it)
    """

    dictionary: str = "DICT_4X4_50"
    marker_id: int = 7
    side_squares: float = 1.6
    quiet_squares: float = 0.25


@dataclass(frozen=True)
class Occluder:
    """An ellipse in the image drawn over the board: centre (u, v) px, half axes (a, b) px, angle_deg, level (the
    rendered level of the occluder, in the units of the light/dark levels: grey levels or kelvin)."""

    center_uv: tuple[float, float]
    half_axes_px: tuple[float, float]
    angle_deg: float
    level: float


@dataclass(frozen=True)
class BoardImaging:
    """How the camera renders the board.

    modality : "visible" (levels are grey levels 0..255) or "thermal" (levels are apparent temperatures, C)
    dark, light : level of the dark and the light squares (thermal: the heated squares are ``light``)
    border : level of the board's margin around the squares (None: ``light``)
    background : level around the board; ``background_texture`` : amplitude of a smooth random texture on it
    hot_spot : thermal: a hot object in view (level, C) that sets the top of the AGC range; None: none
    blur_sigma_px : Gaussian PSF, output pixels (applied at the render resolution)
    noise : per-pixel white noise, grey levels (visible) or kelvin (thermal NETD), before quantisation
    output : "u8" or "u16"; thermal "u8" is AGC video (the frame's ``agc_percentiles`` stretched to 0..255),
        thermal "u16" centikelvin counts; visible is always "u8"
    supersample : S x S samples per pixel (box filter)
    upscale : render at 1/upscale of the camera's resolution and resize back with cubic interpolation
    jpeg_quality : JPEG-compress the 8-bit output at this quality (None: no compression)
    vignetting : visible: relative darkening at the image corners
    occluders : :class:`Occluder` ellipses drawn in front of the board
    square_jitter : standard deviation of a per-square level offset (a sun-heated board is not heated evenly: in
        thermal_board_czha626 two dark squares at one corner read 103 and 125 grey levels); it moves the intensity
        saddle of a corner off the geometric corner while the edges stay in place
    """

    modality: str = "visible"
    dark: float = 30.0
    light: float = 220.0
    border: float | None = None
    background: float = 120.0
    background_texture: float = 20.0
    hot_spot: float | None = None
    blur_sigma_px: float = 0.7
    noise: float = 2.0
    output: str = "u8"
    agc_percentiles: tuple[float, float] = (0.5, 99.5)
    supersample: int = 4
    upscale: int = 1
    jpeg_quality: int | None = None
    vignetting: float = 0.0
    occluders: tuple = field(default_factory=tuple)
    square_jitter: float = 0.0


def thermal_imaging(contrast_k: float = 2.0, *, output: str = "u8", netd_k: float = 0.06, blur_sigma_px: float = 1.0,
                    hot_spot_c: float | None = 45.0, **kw) -> BoardImaging:
    """A heated board in a thermal camera: squares ``contrast_k`` apart near 20 C on a 15 C background, NETD noise,
    8-bit AGC (default) or 16-bit counts; a hot object in view (``hot_spot_c``) squeezes the board's AGC levels."""
    return BoardImaging(modality="thermal", dark=20.0, light=20.0 + contrast_k, border=20.0, background=15.0,
                        background_texture=0.6, hot_spot=hot_spot_c, blur_sigma_px=blur_sigma_px, noise=netd_k,
                        output=output, **kw)


@dataclass(frozen=True)
class BoardRender:
    """One rendered view.

    image : (H, W) uint8 or uint16
    corners_uv : (rows * cols, 2) float64 true pixels of the inner corners, OpenCV corner order (NaN behind)
    visible : (rows * cols,) bool: inside the image (with a margin), not under the marker or an occluder
    T_cam_board : (4, 4) maps board points into the optical frame
    marker_corners_uv : (4, 2) true pixels of the marker's corners (ArUco order) or None
    """

    image: np.ndarray
    corners_uv: np.ndarray
    visible: np.ndarray
    T_cam_board: np.ndarray
    marker_corners_uv: np.ndarray | None = None


def render_board(camera: CameraModel, T_cam_board, board: BoardSpec, imaging: BoardImaging | None = None,
                 rng: np.random.Generator | None = None, *, marker: MarkerSpec | None = None,
                 margin_squares: float = 0.7) -> BoardRender:
    """Render ``board`` (a chessboard spec, inner corners) at ``T_cam_board``; see the module docstring.

    margin_squares : width of the board's plain margin around the squares, in squares
    """
    if board.kind != "chessboard":
        raise ValueError(f"{board.kind=} but only chessboards are rendered here")
    imaging = imaging or BoardImaging()
    rng = rng if rng is not None else np.random.default_rng(0)
    T = np.asarray(T_cam_board, dtype=np.float64)
    up = int(imaging.upscale)
    low = _scaled_camera(camera, up) if up > 1 else camera
    S = int(imaging.supersample)
    rays = _sample_rays(low.width, low.height, low.K.tobytes(), low.dist.tobytes(), low.distortion_model, S)
    xy, front = _board_coordinates(rays, T)
    tex = _Texture(board, imaging, marker, margin_squares, rng)
    level = tex(xy)
    level[~front] = np.nan
    bg = _background(low.width, low.height, S, imaging, rng)
    level = np.where(np.isnan(level), bg, level).astype(np.float64)
    img = level.reshape(low.height, S, low.width, S).mean(axis=(1, 3))
    if imaging.hot_spot is not None:
        _draw_hot_spot(img, imaging.hot_spot, rng)
    for occ in imaging.occluders:
        _draw_occluder(img, occ, up)
    if imaging.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), imaging.blur_sigma_px / up, borderType=cv2.BORDER_REFLECT)
    if imaging.modality == "visible" and imaging.vignetting:
        img = img * (1.0 - imaging.vignetting * _radial2(img.shape))
    img = img + rng.normal(0.0, imaging.noise, img.shape)
    if up > 1:
        img = cv2.resize(img, (camera.width, camera.height), interpolation=cv2.INTER_CUBIC)
    out = _quantise(img, imaging)
    if imaging.jpeg_quality is not None:
        if out.dtype != np.uint8:
            raise ValueError("jpeg_quality needs 8-bit output")
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(imaging.jpeg_quality)])
        out = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    corners = _project_board(camera, T, board.object_points())
    visible = camera.in_image(corners, margin_px=CORNER_VISIBLE_MARGIN_PX)
    visible &= ~tex.hidden(board.object_points()[:, :2])
    for occ in imaging.occluders:
        visible &= ~_inside_ellipse(corners, occ, pad_px=2.0)
    marker_uv = None
    if marker is not None:
        marker_uv = _project_board(camera, T, np.column_stack([tex.marker_corners_xy(), np.zeros(4)]))
    return BoardRender(out, corners, visible, T, marker_uv)


def random_board_pose(camera: CameraModel, board: BoardSpec, rng: np.random.Generator, *, fill=(0.45, 0.8),
                      tilt_deg: float = 40.0, min_tilt_deg: float = 0.0, cut: bool = False,
                      margin_squares: float = 0.7, attempts: int = 2000) -> np.ndarray:
    """A random ``T_cam_board`` (4, 4).

    fill : the board's width as a fraction of the image width (sets the distance)
    tilt_deg, min_tilt_deg : the angle between the board normal and the optical axis lies in [min, max] degrees
    cut : False -- the whole board (margin included) is in view; True -- the board's centre is in view but 10-45 %
        of its inner corners are outside the image (a board cut by the border)
    """
    n_sq = np.array([board.cols + 1, board.rows + 1], float)
    half = (n_sq / 2 + margin_squares) * board.pitch_m
    centre_in_board = np.array([(board.cols - 1) / 2 * board.pitch_m, (board.rows - 1) / 2 * board.pitch_m, 0.0])
    outline = np.array([[sx * half[0], sy * half[1], 0.0] for sx in (-1, 1) for sy in (-1, 1)]) + centre_in_board
    obj = board.object_points()
    for _ in range(attempts):
        tilt = np.radians(rng.uniform(min_tilt_deg, tilt_deg))
        axis_angle = rng.uniform(0, 2 * np.pi)
        R_tilt = Rotation.from_rotvec(tilt * np.array([np.cos(axis_angle), np.sin(axis_angle), 0.0]))
        R = (R_tilt * Rotation.from_euler("z", rng.uniform(-np.pi, np.pi))).as_matrix()
        d = camera.fx * 2 * half[0] / (rng.uniform(*fill) * camera.width)
        lo, hi = (0.25, 0.75) if not cut else (0.1, 0.9)
        ray = camera.unproject([[rng.uniform(lo, hi) * camera.width, rng.uniform(lo, hi) * camera.height]])[0]
        t = ray * d - R @ centre_in_board
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        if R[:, 2] @ ray <= 0:     # the printed side faces the camera: the board's z axis points away from it
            R = R @ np.diag([1.0, -1.0, -1.0])          # turn the board over (a half turn about its x axis)
            T[:3, :3], T[:3, 3] = R, ray * d - R @ centre_in_board
        box = _project_board(camera, T, outline)
        inside = camera.in_image(_project_board(camera, T, obj), margin_px=CORNER_VISIBLE_MARGIN_PX)
        if not cut:
            if camera.in_image(box, margin_px=2.0).all():
                return T
        elif 0.55 <= inside.mean() <= 0.9 and camera.in_image(_project_board(camera, T, centre_in_board[None]))[0]:
            return T
    raise RuntimeError("no board pose found for these constraints")


# --- internals -----------------------------------------------------------------------------------------------------


class _Texture:
    """The board's level at board-plane points (x, y) metres (board frame of the module docstring)."""

    def __init__(self, board: BoardSpec, imaging: BoardImaging, marker: MarkerSpec | None, margin_squares: float,
                 rng: np.random.Generator):
        self.p = board.pitch_m
        self.cols, self.rows = board.cols, board.rows
        self.dark, self.light = imaging.dark, imaging.light
        self.border = imaging.light if imaging.border is None else imaging.border
        self.margin = margin_squares * self.p
        self.marker = marker
        self.jitter = None
        if imaging.square_jitter > 0:
            self.jitter = rng.normal(0.0, imaging.square_jitter, (board.rows + 1, board.cols + 1)).astype(np.float32)
        if marker is not None:
            aruco = cv2.aruco
            dictionary = aruco.getPredefinedDictionary(getattr(aruco, marker.dictionary))
            bits = dictionary.markerSize + 2                   # data bits and the black border
            self.marker_bits = aruco.generateImageMarker(dictionary, marker.marker_id, bits, borderBits=1) > 127
            self.marker_side = marker.side_squares * self.p
            self.marker_centre = np.array([(self.cols - 1) / 2 * self.p, (self.rows - 1) / 2 * self.p])
            self.quiet = marker.quiet_squares * self.p

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        far = -1e6                                                  # rays parallel to the board: off it
        x = np.clip(np.nan_to_num(xy[:, 0] / self.p, nan=far, posinf=far, neginf=far), far, -far).astype(np.float32)
        y = np.clip(np.nan_to_num(xy[:, 1] / self.p, nan=far, posinf=far, neginf=far), far, -far).astype(np.float32)
        i, j = np.floor(x).astype(np.int32), np.floor(y).astype(np.int32)
        # square (i, j) for i = -1..cols-1, j = -1..rows-1; the top-left square (-1, -1) is dark (OpenCV's boards)
        level = np.where(((i + j) & 1) == 0, np.float32(self.dark), np.float32(self.light))
        m = self.margin / self.p
        in_squares = (i >= -1) & (i < self.cols) & (j >= -1) & (j < self.rows)
        in_board = (x >= -1 - m) & (x < self.cols + m) & (y >= -1 - m) & (y < self.rows + m)
        if self.jitter is not None:
            jj = np.clip(j + 1, 0, self.rows).astype(np.intp)
            ii = np.clip(i + 1, 0, self.cols).astype(np.intp)
            level += self.jitter[jj, ii]
        level[~in_squares] = self.border
        if self.marker is not None:
            self._draw_marker(xy, level)
        level[~in_board] = np.nan
        return level

    def _draw_marker(self, xy: np.ndarray, level: np.ndarray) -> None:
        d = xy - self.marker_centre
        half = self.marker_side / 2
        quiet = (np.abs(d[:, 0]) < half + self.quiet) & (np.abs(d[:, 1]) < half + self.quiet)
        level[quiet] = max(self.light, self.dark)
        inside = (np.abs(d[:, 0]) < half) & (np.abs(d[:, 1]) < half)
        n = self.marker_bits.shape[0]
        di = d[inside]
        ci = np.clip(((di[:, 0] + half) / self.marker_side * n).astype(int), 0, n - 1)
        cj = np.clip(((di[:, 1] + half) / self.marker_side * n).astype(int), 0, n - 1)
        level[inside] = np.where(self.marker_bits[cj, ci], max(self.light, self.dark), min(self.light, self.dark))

    def hidden(self, xy: np.ndarray) -> np.ndarray:
        """(N,) bool: the point lies under the marker or its quiet zone (plus a third of a square: a corner needs
        its four squares around it)."""
        if self.marker is None:
            return np.zeros(len(xy), bool)
        d = np.abs(xy - self.marker_centre)
        r = self.marker_side / 2 + self.quiet + self.p / 3
        return (d[:, 0] < r) & (d[:, 1] < r)

    def marker_corners_xy(self) -> np.ndarray:
        """(4, 2) the marker's corners in ArUco order (top-left, top-right, bottom-right, bottom-left of the marker
        image, i.e. -x-y, +x-y, +x+y, -x+y on the board)."""
        h = self.marker_side / 2
        return self.marker_centre + np.array([[-h, -h], [h, -h], [h, h], [-h, h]])


RAY_GRID_STEP_PX = 4
"""Rays are unprojected exactly on a grid of this pitch and interpolated (cubic spline) to the sub-pixel samples: the
ray field of a lens is smooth (errors below 1e-4 px for the distortions used here), and the exact unprojection of
every sample (4.9 M for a VGA frame at S = 4) would take tens of seconds."""


@lru_cache(maxsize=8)
def _sample_rays(width: int, height: int, K_bytes: bytes, dist_bytes: bytes, model: str, S: int) -> np.ndarray:
    """(H * S * W * S, 2) rays (x, y at z = 1) through the S x S sub-pixel sample centres, in (row, sub-row, col,
    sub-col) order."""
    K = np.frombuffer(K_bytes).reshape(3, 3)
    dist = np.frombuffer(dist_bytes)
    camera = CameraModel(width, height, K, dist, model)
    step = RAY_GRID_STEP_PX
    gu = np.arange(-2 * step, width + 3 * step, step, dtype=np.float64)
    gv = np.arange(-2 * step, height + 3 * step, step, dtype=np.float64)
    guu, gvv = np.meshgrid(gu, gv)
    grid = camera.unproject(np.column_stack([guu.ravel(), gvv.ravel()]))[:, :2].reshape(len(gv), len(gu), 2)
    offs = (np.arange(S) + 0.5) / S - 0.5
    v = (np.arange(height)[:, None] + offs[None, :]).ravel()
    u = (np.arange(width)[:, None] + offs[None, :]).ravel()
    coords_v = np.repeat((v - gv[0]) / step, len(u))
    coords_u = np.tile((u - gu[0]) / step, len(v))
    xy = [map_coordinates(grid[..., k], [coords_v, coords_u], order=3, mode="nearest") for k in range(2)]
    return np.column_stack(xy)


def _board_coordinates(rays: np.ndarray, T_cam_board: np.ndarray):
    """Board-plane (x, y) where each ray (N, 2 or 3; x, y of z = 1) meets the plane z_board = 0, through the inverse
    of the plane's homography ``[r1 r2 t]``, and whether it meets the plane in front of the camera."""
    R, t = T_cam_board[:3, :3], T_cam_board[:3, 3]
    H_inv = np.linalg.inv(np.column_stack([R[:, 0], R[:, 1], t]))
    xn, yn = rays[:, 0], rays[:, 1]
    w = H_inv[2, 0] * xn + H_inv[2, 1] * yn + H_inv[2, 2]
    x = (H_inv[0, 0] * xn + H_inv[0, 1] * yn + H_inv[0, 2]) / w
    y = (H_inv[1, 0] * xn + H_inv[1, 1] * yn + H_inv[1, 2]) / w
    n = R[:, 2]
    front = (t @ n) * (n[0] * xn + n[1] * yn + n[2]) > 0      # the ray's parameter at the plane is positive
    return np.column_stack([x, y]), front


def _project_board(camera: CameraModel, T: np.ndarray, points_in_board: np.ndarray) -> np.ndarray:
    return camera.project(np.asarray(points_in_board, float) @ T[:3, :3].T + T[:3, 3])


def _scaled_camera(camera: CameraModel, up: int) -> CameraModel:
    """The camera at 1/up resolution whose pixels, resized by ``up`` with pixel centres mapped as
    ``u_big = up * (u + 1/2) - 1/2``, land on ``camera``'s pixels."""
    if camera.width % up or camera.height % up:
        raise ValueError(f"{camera.width}x{camera.height} is not divisible by upscale={up}")
    K = camera.K.copy()
    K[0, 0] /= up
    K[1, 1] /= up
    K[0, 2] = (K[0, 2] + 0.5) / up - 0.5
    K[1, 2] = (K[1, 2] + 0.5) / up - 0.5
    return CameraModel(camera.width // up, camera.height // up, K, camera.dist, camera.distortion_model)


def _background(width: int, height: int, S: int, imaging: BoardImaging, rng) -> np.ndarray:
    """(H * S * W * S,) smooth random background levels (grass, a wall), at sample resolution."""
    coarse = rng.normal(0.0, 1.0, (max(2, height // 16), max(2, width // 16)))
    smooth = cv2.resize(coarse, (width * S, height * S), interpolation=cv2.INTER_CUBIC)
    return (imaging.background + imaging.background_texture * smooth).ravel()


def _draw_hot_spot(img: np.ndarray, level: float, rng) -> None:
    """A hot object (a lamp, a sunlit patch) in one image corner, in place."""
    h, w = img.shape
    cu, cv_ = rng.choice([0.08, 0.92]) * w, rng.choice([0.08, 0.92]) * h
    r = 0.05 * w
    Y, X = np.mgrid[0:h, 0:w]
    img[(X - cu) ** 2 + (Y - cv_) ** 2 < r * r] = level


def _draw_occluder(img: np.ndarray, occ: Occluder, up: int) -> None:
    h, w = img.shape
    Y, X = np.mgrid[0:h, 0:w].astype(float)
    uv = np.column_stack([(X.ravel() + 0.5) * up - 0.5, (Y.ravel() + 0.5) * up - 0.5])
    inside = _inside_ellipse(uv, occ).reshape(h, w)
    img[inside] = occ.level


def _inside_ellipse(uv: np.ndarray, occ: Occluder, pad_px: float = 0.0) -> np.ndarray:
    a, b = occ.half_axes_px[0] + pad_px, occ.half_axes_px[1] + pad_px
    c, s = np.cos(np.radians(occ.angle_deg)), np.sin(np.radians(occ.angle_deg))
    d = np.asarray(uv, float) - np.asarray(occ.center_uv, float)
    x, y = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
    with np.errstate(invalid="ignore"):
        return (x / a) ** 2 + (y / b) ** 2 <= 1.0


def _radial2(shape) -> np.ndarray:
    h, w = shape
    Y, X = np.mgrid[0:h, 0:w].astype(float)
    return ((X - (w - 1) / 2) ** 2 + (Y - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)


def _quantise(img: np.ndarray, imaging: BoardImaging) -> np.ndarray:
    if imaging.modality == "thermal":
        if imaging.output == "u16":
            return np.clip(np.round((img + KELVIN_OFFSET_C) * COUNTS_PER_KELVIN), 0, 65535).astype(np.uint16)
        lo, hi = np.percentile(img, imaging.agc_percentiles)      # AGC: the frame's range mapped to 0..255
        return np.clip(np.round((img - lo) * (255.0 / max(hi - lo, 1e-6))), 0, 255).astype(np.uint8)
    if imaging.output != "u8":
        raise ValueError(f"visible output={imaging.output!r} but only 'u8' is rendered")
    return np.clip(np.round(img), 0, 255).astype(np.uint8)
