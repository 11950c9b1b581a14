"""Camera intrinsics from views of a planar board (Zhang's method through OpenCV), with honest diagnostics.

:func:`calibrate` takes the board points found in each image (pixels, OpenCV convention: the centre of the top-left
pixel is (0, 0)) and returns an :class:`IntrinsicsResult`: the camera model, the RMS and per-view reprojection errors,
the standard deviations of the intrinsics (analytic, and a bootstrap over the views), the views rejected and why,
and, for large sets, which views were chosen. Options are one record, :class:`IntrinsicsOptions`.

- Models: ``plumb_bob`` (k1 k2 p1 p2 k3) and ``rational_polynomial`` (k1 k2 p1 p2 k3 k4 k5 k6) by
  ``cv2.calibrateCameraExtended``, ``equidistant`` (fisheye, k1..k4) by ``cv2.fisheye.calibrate``; any coefficient
  can be held at zero (``fix``: "k1".."k6", "tangent" for p1 = p2 = 0), and ``fix`` "aspect" holds fx / fy = 1,
  "principal_point" holds cx, cy at the image centre (OpenCV's CALIB_FIX_* flags).
- Views are checked before they are used (:func:`view_problem`): the labelled points must form a planar board's
  image -- convex cells of one orientation, smooth spacing, no point off the board's smooth image -- so shuffled or
  folded correspondences are rejected with the reason instead of being fitted. A consistently mirrored labelling
  is a proper rotation of the board (the board turned over) and gives the same intrinsics.
- Outlier views: the worst view is dropped while its RMS error exceeds both ``outlier_factor`` times the median of
  the others AND an absolute floor set from the detection noise (``OUTLIER_FLOOR_NOISE_MULTIPLE`` times the median
  corner noise of the views, measured as the residual of each view's smooth board fit, and at least
  ``OUTLIER_FLOOR_MIN_PX``): on a clean set the views' errors spread by 2-3x around a small median, and none of them
  is an outlier. At most a third of the views are dropped.
- Standard deviations: the analytic ones, ``sqrt(diag(s^2 (J^T J)^-1))`` with ``s^2`` the residual variance per
  coordinate (OpenCV's ``stdDeviationsIntrinsics``; from OpenCV's projection Jacobians for ``equidistant``), assume
  independent pixel noise; board flatness, lens-model misfit and detection bias are shared by the points of a view,
  and real sets spread more. A bootstrap over the views (``bootstrap`` resamples of the views with replacement, each
  calibrated from the solution) measures that spread (robustly: the median absolute deviation, see
  :func:`robust_spread`); where it exceeds the analytic sigmas by more than its own
  sampling noise (the ratios of fx, fy, cx, cy pooled, against :func:`bootstrap_optimism_ratio`), the larger sigma
  of each parameter is reported and the result says so. A split-half
  check (even and odd views calibrated apart) gives the difference of the halves in units of their sigmas.
- Frame selection (``max_views``): from a first estimate on a spread-out subset, every view's Fisher information on
  the intrinsics (its Jacobian ``J_i^T J_i`` with the view's own pose marginalised out, a 6-parameter Schur
  complement) is computed, and views are added greedily to maximise ``log det`` of the summed information
  (D-optimal design); ``selection="convex"`` solves cvxpy's convex relaxation instead and keeps the largest weights.
- Circle grids whose circle diameter is known are corrected for the perspective bias of blob centres (the centroid
  of a projected disk is not the projection of its centre, see ``cv2.findCirclesGrid``): the bias is computed from
  the current estimate (projected boundary polygon's area centroid minus the projected centre), removed from the
  detections, and the calibration repeated.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Sequence

import cv2
import numpy as np

from ..errors import DegenerateError, InputError
from ..geometry.camera import CameraModel
from .boards import BoardSpec

MODELS = ("plumb_bob", "rational_polynomial", "equidistant")
MODEL_ALIASES = {"rational": "rational_polynomial", "fisheye": "equidistant", "radtan": "plumb_bob",
                 "pinhole": "plumb_bob"}
DIST_NAMES = {"plumb_bob": ("k1", "k2", "p1", "p2", "k3"),
              "rational_polynomial": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
              "equidistant": ("k1", "k2", "k3", "k4")}
FIXABLE = ("k1", "k2", "k3", "k4", "k5", "k6", "tangent", "aspect", "principal_point")
_PINHOLE_FIX_FLAGS = {"k1": cv2.CALIB_FIX_K1, "k2": cv2.CALIB_FIX_K2, "k3": cv2.CALIB_FIX_K3,
                      "k4": cv2.CALIB_FIX_K4, "k5": cv2.CALIB_FIX_K5, "k6": cv2.CALIB_FIX_K6,
                      "tangent": cv2.CALIB_ZERO_TANGENT_DIST, "aspect": cv2.CALIB_FIX_ASPECT_RATIO,
                      "principal_point": cv2.CALIB_FIX_PRINCIPAL_POINT}
_FISHEYE_FIX_FLAGS = {"k1": cv2.fisheye.CALIB_FIX_K1, "k2": cv2.fisheye.CALIB_FIX_K2, "k3": cv2.fisheye.CALIB_FIX_K3,
                      "k4": cv2.fisheye.CALIB_FIX_K4, "principal_point": cv2.fisheye.CALIB_FIX_PRINCIPAL_POINT}
MIN_POINTS = 6

OUTLIER_FLOOR_NOISE_MULTIPLE = 5.0
"""A view's RMS error below this multiple of the set's median corner noise is never an outlier: noise alone, board
flatness and lens-model misfit spread clean views by 2-3x (23 clean rendered views: 0.06-0.20 px)."""

OUTLIER_FLOOR_MIN_PX = 0.2
"""... nor below this, px: the corner noise measured from a view's own smooth fit can be near zero on rendered,
noise-free boards."""

BOOTSTRAP_NOISE_MULTIPLE = 2.0
"""The bootstrap sigma is reported instead of the analytic one when it is larger by more than this many of its own
relative sampling errors, ``sqrt(1 / (2 n_views) + 1 / (2 n_resamples))`` (the views are the independent units; on
exact projections with Gaussian noise the bootstrap / analytic ratio scattered 0.8-1.6 over 13 views): 1.4x for 13
views, 1.2x for 47, at 100 resamples. (That sampling error is the plain standard deviation's; the reported
bootstrap spread is now the median absolute deviation's, about 1.65x noisier, so the threshold errs on the cautious
side: it was not re-derived. Over 100 clean rendered 12-view sets the bootstrap was reported on 0-3 %.)"""


MAD_TO_SIGMA = 1.4826
"""The median absolute deviation times this is the standard deviation of a normal distribution."""


def robust_spread(samples: np.ndarray) -> np.ndarray:
    """(n,) standard deviation of (B, n) bootstrap estimates from their median absolute deviation.

    With few views one view can carry a parameter (the one steep view that fixes fx): about a third of the resamples
    (``(1 - 1/n)^n``) lack it and scatter far, which is not the spread of the estimate from the whole set. The plain
    standard deviation of 100 rendered 12-view sets then reported 2-5x the analytic sigma on 4-6 % of the clean sets
    (their errors were ordinary) and made the reported sigma 1.22-1.24x the spread over the seeds; the median
    absolute deviation equals the standard deviation on a normal distribution and ignores those resamples.
    """
    med = np.median(samples, axis=0)
    return MAD_TO_SIGMA * np.median(np.abs(samples - med), axis=0)


def pooled_ratio(ratio: dict) -> float:
    """Geometric mean of the bootstrap / analytic ratios of fx, fy, cx, cy (NaN when missing)."""
    r = np.array([ratio.get(k, np.nan) for k in ("fx", "fy", "cx", "cy")], float)
    r = r[np.isfinite(r) & (r > 0)]
    return float(np.exp(np.mean(np.log(r)))) if len(r) else float("nan")


def bootstrap_optimism_ratio(n_views: int, n_resamples: int) -> float:
    """Bootstrap / analytic ratio above which the analytic sigma is taken as optimistic (BOOTSTRAP_NOISE_MULTIPLE)."""
    return 1.0 + BOOTSTRAP_NOISE_MULTIPLE * float(np.sqrt(1.0 / (2 * n_views) + 1.0 / (2 * max(n_resamples, 1))))

MIN_BOOTSTRAP_SAMPLES = 20


@dataclass(frozen=True)
class IntrinsicsOptions:
    """How :func:`calibrate` solves.

    model : "plumb_bob" | "rational_polynomial" | "equidistant" (aliases "rational", "fisheye")
    fix : names among FIXABLE held fixed: "k1".."k6" at 0, "tangent" (p1 = p2 = 0), "aspect" (fx = fy),
        "principal_point" (at the image centre)
    max_views : keep at most this many views, chosen by D-optimal design (None: use all)
    selection : "greedy" (default) or "convex" (cvxpy relaxation)
    outlier_factor : a view is an outlier when its RMS error exceeds this multiple of the others' median ...
    outlier_floor_px : ... and this floor, px (None: from the detection noise, see the module docstring)
    max_outlier_fraction : never reject more than this fraction of the views as outliers
    min_views : fewer usable views is a :class:`DegenerateError`
    correct_circle_bias : for circle grids with ``board.diameter_m`` > 0, remove the perspective bias of blob centres
    bootstrap : resamples of the views for the bootstrap sigmas (0: analytic sigmas only)
    seed : random seed of the bootstrap
    jobs : threads for the bootstrap (0: one per CPU)
    """

    model: str = "plumb_bob"
    fix: tuple[str, ...] = ()
    max_views: int | None = None
    selection: str = "greedy"
    outlier_factor: float = 3.0
    outlier_floor_px: float | None = None
    max_outlier_fraction: float = 1 / 3
    min_views: int = 4
    correct_circle_bias: bool = True
    bootstrap: int = 100
    seed: int = 0
    jobs: int = 0

    def normalised(self) -> "IntrinsicsOptions":
        """The same options with the model's alias resolved and ``fix`` checked against the model."""
        model = MODEL_ALIASES.get(self.model, self.model)
        if model not in MODELS:
            raise InputError(f"unknown camera model {self.model!r}", key="--model",
                             fix=f"use one of {', '.join(MODELS + tuple(MODEL_ALIASES))}")
        fix = tuple(dict.fromkeys(self.fix))
        allowed = _FISHEYE_FIX_FLAGS if model == "equidistant" else _PINHOLE_FIX_FLAGS
        names = DIST_NAMES[model]
        for f in fix:
            if f not in FIXABLE:
                raise InputError(f"unknown parameter to fix {f!r}", key="--fix",
                                 fix=f"use some of {', '.join(FIXABLE)}")
            if f not in allowed or (f.startswith("k") and f not in names):
                fixable = ", ".join(k for k in allowed if not k.startswith("k") or k in names)
                raise InputError(f"{model} has no {f} to fix", key=f"--fix-{f}".replace("_", "-"),
                                 fix=f"{model} has {', '.join(names)}; fixable: {fixable}")
        if self.selection not in ("greedy", "convex"):
            raise ValueError(f"selection={self.selection!r} but expected 'greedy' or 'convex'")
        return replace(self, model=model, fix=fix)

    def flags(self) -> int:
        table = _FISHEYE_FIX_FLAGS if self.model == "equidistant" else _PINHOLE_FIX_FLAGS
        out = 0
        for f in self.fix:
            out |= table[f]
        return out


@dataclass(frozen=True)
class BoardView:
    """The board as seen in one image.

    name : label used in messages (usually the file name)
    image_points : (N, 2) float64 pixels, or None when the board was not found
    object_points : (N, 3) float64 board-frame points, metres (z = 0), same order; None when not found
    method : how the points were found (detector and refinement), for the per-view table
    noise_px : the view's corner noise if the detector measured it (residual of its smooth board fit), px; NaN:
        measured here
    reason : when ``image_points`` is None, why (e.g. "board not found", or a detection rejected by its checks)
    board_labels : True when ``object_points`` are the board's own positions (up to the board's symmetry: OpenCV's
        finders may start at any corner); False when consistent within this view only (a partial board without
        a marker). Intrinsics need neither; stereo pairs need board labels in both views.
    """

    name: str
    image_points: np.ndarray | None = None
    object_points: np.ndarray | None = None
    method: str = ""
    noise_px: float = float("nan")
    reason: str = ""
    board_labels: bool = True


@dataclass(frozen=True)
class Rejected:
    """A view left out of the solution: ``reason`` is "board not found", "too few points", "corners out of
    order" (failed :func:`view_problem`), "outlier", or the detector's own reason."""

    name: str
    reason: str
    detail: str = ""


@dataclass(frozen=True)
class FrameSelection:
    """Which views the D-optimal selection kept.

    n_candidates, n_selected : views offered and kept
    selected : names of the kept views, in the order they were picked
    method : "greedy" or "convex"
    seconds : wall time of the selection (first estimate, per-view information, choice)
    logdet_ratio : ``log det`` of the kept views' information minus that of all candidates (<= 0; 0 = all the
        information is kept; -1 means the determinant is e^-1 of the full set's)
    """

    n_candidates: int
    n_selected: int
    selected: tuple[str, ...]
    method: str
    seconds: float
    logdet_ratio: float


@dataclass(frozen=True)
class SigmaCheck:
    """How far the analytic standard deviations can be trusted.

    std_analytic, std_bootstrap : {parameter: sigma}; bootstrap empty when not run
    n_bootstrap : resamples that converged
    ratio : {parameter: bootstrap / analytic}
    split_half_z : {parameter: |half A - half B| / sqrt(sigma_A^2 + sigma_B^2)} for fx fy cx cy (empty when the
        set is too small to split)
    reported_from : {parameter: "analytic" | "bootstrap"}
    note : one sentence for the user, "" when the analytic sigmas hold
    std_bootstrap_all : {parameter: plain standard deviation of the resamples}: the resamples that lack a view the
        result rests on count in full here (``std_bootstrap`` is their robust spread); the plausibility check
        ``stability`` reads it
    """

    std_analytic: dict
    std_bootstrap: dict
    n_bootstrap: int
    ratio: dict
    split_half_z: dict
    reported_from: dict
    note: str = ""
    std_bootstrap_all: dict = field(default_factory=dict)


@dataclass(frozen=True)
class IntrinsicsResult:
    """Calibrated intrinsics with their diagnostics.

    camera : the estimated :class:`CameraModel`
    rms_px : RMS reprojection error over every point of the views used, pixels (sqrt of the mean squared distance)
    per_view_rms_px : {view name: RMS error of that view, pixels} for the views used, in input order
    rejected : views left out, with the reason
    std : {parameter: standard deviation} reported for fx, fy, cx, cy (pixels) and the distortion coefficients
        (unitless): the larger of the analytic and the bootstrap one where the bootstrap shows the analytic one
        optimistic (see ``sigma_check``); 0 for fixed parameters
    covariance : (n, n) analytic covariance of the intrinsics in ``param_names`` order (fixed parameters: 0)
    param_names : ("fx", "fy", "cx", "cy", "k1", ...)
    T_cam_board : {view name: (4, 4) float64, maps board points into the camera's optical frame}
    residuals_px : {view name: (N, 2) float64 observed minus projected pixels}
    image_points : {view name: (N, 2) float64 the points used (after bias correction for circle grids)}
    object_points : {view name: (N, 3) float64 the board points of ``image_points``}
    selection : :class:`FrameSelection` when ``max_views`` cut the set, else None
    seconds : wall time of :func:`calibrate`
    warnings : things the user should know (weak geometry, uncorrected circle bias)
    n_points : points used
    options : the :class:`IntrinsicsOptions` used
    sigma_check : :class:`SigmaCheck`
    view_noise_px : {view name: corner noise of the view, px (its smooth board fit residual)}
    outlier_floor_px : the absolute floor the outlier test used, px
    methods : {view name: how its points were found}
    """

    camera: CameraModel
    rms_px: float
    per_view_rms_px: dict
    rejected: tuple
    std: dict
    covariance: np.ndarray
    param_names: tuple
    T_cam_board: dict
    residuals_px: dict
    image_points: dict
    selection: FrameSelection | None = None
    seconds: float = 0.0
    warnings: tuple = ()
    n_points: int = 0
    object_points: dict = field(default_factory=dict)
    options: IntrinsicsOptions = field(default_factory=IntrinsicsOptions)
    sigma_check: SigmaCheck | None = None
    view_noise_px: dict = field(default_factory=dict)
    outlier_floor_px: float = float("nan")
    methods: dict = field(default_factory=dict)

    @property
    def used(self) -> tuple[str, ...]:
        return tuple(self.per_view_rms_px)

    @property
    def worst_view(self) -> tuple[str, float]:
        name = max(self.per_view_rms_px, key=self.per_view_rms_px.get)
        return name, float(self.per_view_rms_px[name])

    def rejected_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for r in self.rejected:
            counts[r.reason] = counts.get(r.reason, 0) + 1
        return counts


# --- public entry point ------------------------------------------------------------------------------------------


def calibrate(views: Sequence[BoardView], board: BoardSpec | None, image_size,
              options: IntrinsicsOptions | None = None, *, name: str = "camera") -> IntrinsicsResult:
    """Calibrate a camera from board views.

    Parameters
    ----------
    views : the board in each image (:class:`BoardView`; ``image_points`` None for images where it was not found)
    board : the board (circle-bias correction of circle grids; None is fine)
    image_size : (width, height) pixels
    options : :class:`IntrinsicsOptions` (default: plumb_bob, nothing fixed, bootstrap of 100)
    name : camera_name of the result

    Returns
    -------
    IntrinsicsResult

    Raises
    ------
    DegenerateError when fewer than ``options.min_views`` views are usable (the message counts the reasons).
    """
    t0 = time.perf_counter()
    opt = (options or IntrinsicsOptions()).normalised()
    width, height = int(image_size[0]), int(image_size[1])
    usable, rejected = _usable_views(views)
    if len(usable) < opt.min_views:
        raise DegenerateError(f"only {len(usable)} usable board views (need at least {opt.min_views}); "
                              f"{_counts_text(rejected)}",
                              fix="take more images with the board in view, tilted in different directions"
                              + _fix_hint(rejected))
    noise = {v.name: v.noise_px for v in usable}
    floor = opt.outlier_floor_px
    if floor is None:
        floor = max(OUTLIER_FLOOR_MIN_PX, OUTLIER_FLOOR_NOISE_MULTIPLE * float(np.median(list(noise.values()))))

    sel = None
    if opt.max_views is not None and len(usable) > opt.max_views:
        if opt.max_views < opt.min_views:
            raise InputError(f"max_views={opt.max_views} is below the minimum of {opt.min_views} views",
                             key="--max-views", fix=f"give at least {opt.min_views}")
        usable, sel, pre_rejected = _select_views(usable, (width, height), opt, floor)
        rejected.extend(pre_rejected)

    sol = _solve_with_outliers(usable, (width, height), opt, floor, rejected)
    warnings = []
    if board is not None and board.is_circles:
        if opt.correct_circle_bias and board.diameter_m > 0:
            blob_points = [v.image_points for v in sol.views]
            for _ in range(3):   # the bias depends on the estimate; it converges in 2-3 rounds
                corrected = _circle_bias_corrected(sol, board, blob_points, opt.model)
                sol = _solve(corrected, (width, height), opt, sol.K, sol.dist)
        else:
            warnings.append("circle centres are not corrected for perspective bias (give the circle diameter: "
                            f"{board.kind}:{board.cols}x{board.rows}:{board.pitch_m:g}:DIAMETER_M)")
    if len(sol.views) < 8:
        warnings.append(f"only {len(sol.views)} views: the distortion may be poorly determined; 15-40 tilted views "
                        "covering the whole image are better")
    check = sigma_check(sol, (width, height), opt)
    return _result(sol, (width, height), opt, rejected, sel, time.perf_counter() - t0, warnings, name, check,
                   noise, floor, {v.name: v.method for v in views})


def view_problem(image_points: np.ndarray, object_points: np.ndarray) -> str:
    """Why a view's correspondences cannot be a planar board's image ("" when they can).

    For points on a regular grid (chessboards, ChArUco, symmetric circle grids) the grid checks of
    :func:`lasercal.image.chessboard.grid_problem`; for any board, no point may be off the board's smooth image
    (:func:`lasercal.image.chessboard.misplaced_corners`).
    """
    from .chessboard import grid_problem, misplaced_corners

    xy = np.asarray(object_points, float)[:, :2]
    ij = _grid_indices(xy)
    coords = ij if ij is not None else xy / max(float(np.ptp(xy)), 1e-12) * 10.0
    if len(xy) >= 8:
        bad = misplaced_corners(np.asarray(image_points, float), coords)
        if bad.any():
            return f"{int(bad.sum())} of {len(xy)} points are off the board's image (points out of order)"
    if ij is not None:
        return grid_problem(np.asarray(image_points, float), ij)
    return ""


def _grid_indices(xy: np.ndarray) -> np.ndarray | None:
    """Integer grid positions of points on a square grid (pitch = the smallest spacing), or None."""
    d = np.abs(xy[:, None, :] - xy[None, :, :]).reshape(-1, 2).ravel()
    d = d[d > 1e-9]
    if d.size == 0:
        return None
    pitch = float(d.min())
    ij = (xy - xy.min(axis=0)) / pitch
    if np.abs(ij - np.round(ij)).max() > 1e-6:
        return None
    return np.round(ij).astype(int)


def _usable_views(views) -> tuple[list[BoardView], list[Rejected]]:
    """Views with enough points whose correspondences pass :func:`view_problem`; the others with the reason."""
    from .corner_refine import smooth_fit_rms

    rejected: list[Rejected] = []
    usable: list[BoardView] = []
    for v in views:
        if v.image_points is None or v.object_points is None:
            rejected.append(Rejected(v.name, v.reason or "board not found"))
            continue
        uv = np.asarray(v.image_points, dtype=np.float64).reshape(-1, 2)
        xyz = np.asarray(v.object_points, dtype=np.float64).reshape(-1, 3)
        if len(uv) != len(xyz):
            raise ValueError(f"view {v.name}: {uv.shape=} but {xyz.shape=}")
        if len(uv) < MIN_POINTS or np.linalg.matrix_rank(xyz[:, :2] - xyz[:, :2].mean(axis=0), tol=1e-9) < 2:
            rejected.append(Rejected(v.name, "too few points", f"{len(uv)} points"))
            continue
        if np.any(np.abs(xyz[:, 2]) > 1e-9):
            raise ValueError(f"view {v.name}: object points must lie on the board plane z = 0")
        problem = view_problem(uv, xyz)
        if problem:
            rejected.append(Rejected(v.name, "corners out of order", problem))
            continue
        noise = v.noise_px
        if not np.isfinite(noise):
            ij = _grid_indices(xyz[:, :2])
            noise = smooth_fit_rms(uv, ij if ij is not None else xyz[:, :2] / max(float(np.ptp(xyz[:, :2])), 1e-12))
        usable.append(replace(v, image_points=uv, object_points=xyz, noise_px=float(noise)))
    names = [v.name for v in usable]
    if len(set(names)) != len(names):
        raise ValueError("view names must be unique")
    return usable, rejected


def _fix_hint(rejected) -> str:
    reasons = {r.reason for r in rejected}
    hints = []
    if "corners out of order" in reasons:
        hints.append("some views' corners are out of order (a detector that scrambled the grid, or shuffled input)")
    if any("more than the board" in r.reason or "spec counts fewer" in r.reason for r in rejected):
        hints.append("the board has more inner corners than COLSxROWS says")
    return ("; " + "; ".join(hints)) if hints else ""


# --- solving -------------------------------------------------------------------------------------------------------


@dataclass
class _Solution:
    views: list                      # BoardView used (image points possibly bias-corrected)
    K: np.ndarray
    dist: np.ndarray
    rvecs: list
    tvecs: list
    per_view_rms: np.ndarray
    rms: float
    std: np.ndarray | None           # OpenCV's intrinsics std devs (pinhole), None for fisheye


_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
_BOOT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 60, 1e-10)


def _solve(views: list[BoardView], image_size, opt: IntrinsicsOptions, K0=None, dist0=None,
           criteria=_CRITERIA, with_std: bool = True) -> _Solution:
    obj = [v.object_points.astype(np.float32).reshape(-1, 1, 3) for v in views]
    img = [v.image_points.astype(np.float32).reshape(-1, 1, 2) for v in views]
    model = opt.model
    if model == "equidistant":
        flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW | opt.flags()
        K = np.eye(3) if K0 is None else K0.copy()
        D = np.zeros((4, 1)) if dist0 is None else dist0.reshape(4, 1).copy()
        if K0 is not None:
            flags |= cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
        elif "principal_point" in opt.fix:
            K = _centred_guess(image_size)
            flags |= cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
        try:
            _, K, D, rvecs, tvecs = cv2.fisheye.calibrate(obj, img, tuple(image_size), K, D, flags=flags,
                                                          criteria=criteria)
        except cv2.error as e:
            raise DegenerateError(f"cv2.fisheye.calibrate failed: {str(e).strip().splitlines()[-1]}",
                                  fix="give more views with the board tilted, or use --model plumb_bob") from None
        std = None
        dist = D.ravel()
    else:
        flags = (cv2.CALIB_RATIONAL_MODEL if model == "rational_polynomial" else 0) | opt.flags()
        n_dist = len(DIST_NAMES[model])
        K = np.eye(3) if K0 is None else K0.copy()
        D = np.zeros(n_dist) if dist0 is None else dist0.copy()
        if K0 is not None:
            flags |= cv2.CALIB_USE_INTRINSIC_GUESS
        try:
            if with_std:
                _, K, D, rvecs, tvecs, std_intr, _, _ = cv2.calibrateCameraExtended(
                    obj, img, tuple(image_size), K, D, flags=flags, criteria=criteria)
                std = np.asarray(std_intr, dtype=np.float64).ravel()[:4 + n_dist]
            else:
                _, K, D, rvecs, tvecs = cv2.calibrateCamera(obj, img, tuple(image_size), K, D, flags=flags,
                                                            criteria=criteria)
                std = None
        except cv2.error as e:
            raise DegenerateError(f"cv2.calibrateCamera failed: {str(e).strip().splitlines()[-1]}",
                                  fix="give more views with the board tilted in different directions") from None
        dist = D.ravel()[:n_dist]
    rvecs = [np.asarray(r, dtype=np.float64).reshape(3) for r in rvecs]
    tvecs = [np.asarray(t, dtype=np.float64).reshape(3) for t in tvecs]
    sq = []
    for v, r, t in zip(views, rvecs, tvecs):
        res = v.image_points - _project(v.object_points, r, t, K, dist, model)
        sq.append((res ** 2).sum(axis=1))
    per_view = np.array([np.sqrt(s.mean()) for s in sq])
    rms = float(np.sqrt(np.concatenate(sq).mean()))
    return _Solution(list(views), np.asarray(K, dtype=np.float64), np.asarray(dist, dtype=np.float64), rvecs, tvecs,
                     per_view, rms, std)


def _centred_guess(image_size) -> np.ndarray:
    w, h = image_size
    f = float(max(w, h))
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]], float)


def _solve_with_outliers(views, image_size, opt: IntrinsicsOptions, floor_px: float, rejected) -> _Solution:
    views = list(views)
    max_drop = int(np.floor(opt.max_outlier_fraction * len(views)))
    dropped = 0
    while True:
        sol = _solve(views, image_size, opt)
        if dropped >= max_drop or len(views) <= opt.min_views:
            return sol
        worst = int(np.argmax(sol.per_view_rms))
        others = np.delete(sol.per_view_rms, worst)
        by_median = opt.outlier_factor * float(np.median(others))
        limit = max(by_median, floor_px)
        if sol.per_view_rms[worst] <= limit:
            return sol
        rejected.append(Rejected(views[worst].name, "outlier",
                                 f"{sol.per_view_rms[worst]:.3f} px RMS > {opt.outlier_factor:g} x the others' median "
                                 f"({by_median:.3f} px) and > the noise floor ({floor_px:.3f} px)"))
        del views[worst]
        dropped += 1


def _project(object_points, rvec, tvec, K, dist, model) -> np.ndarray:
    xyz = np.asarray(object_points, dtype=np.float64).reshape(-1, 1, 3)
    if model == "equidistant":
        uv, _ = cv2.fisheye.projectPoints(xyz, rvec.reshape(3, 1), tvec.reshape(3, 1), K, dist)
    else:
        uv, _ = cv2.projectPoints(xyz, rvec, tvec, K, dist)
    return uv.reshape(-1, 2)


def _jacobians(object_points, rvec, tvec, K, dist, model) -> tuple[np.ndarray, np.ndarray]:
    """(2N, 4 + n_dist) d(pixels)/d(fx, fy, cx, cy, dist...) and (2N, 6) d(pixels)/d(rvec, tvec)."""
    xyz = np.asarray(object_points, dtype=np.float64).reshape(-1, 1, 3)
    if model == "equidistant":
        # fisheye jacobian columns: f (2), c (2), k (4), rvec (3), tvec (3), alpha (1)
        _, jac = cv2.fisheye.projectPoints(xyz, rvec.reshape(3, 1), tvec.reshape(3, 1), K, dist)
        return jac[:, :8], jac[:, 8:14]
    # projectPoints jacobian columns: rvec (3), tvec (3), f (2), c (2), dist (n)
    _, jac = cv2.projectPoints(xyz, rvec, tvec, K, dist)
    n = len(dist)
    return jac[:, 6:10 + n], jac[:, :6]


def _free_map(K: np.ndarray, opt: IntrinsicsOptions) -> np.ndarray:
    """(n_all, n_free) M with d/d(free) = d/d(all) @ M: fixed parameters dropped, fx tied to fy under "aspect"."""
    names = ("fx", "fy", "cx", "cy") + DIST_NAMES[opt.model]
    fixed = set()
    for f in opt.fix:
        if f == "principal_point":
            fixed |= {"cx", "cy"}
        elif f == "tangent":
            fixed |= {"p1", "p2"}
        elif f != "aspect":
            fixed.add(f)
    cols = []
    for k, n in enumerate(names):
        if n in fixed or (n == "fx" and "aspect" in opt.fix):
            continue
        col = np.zeros(len(names))
        col[k] = 1.0
        if n == "fy" and "aspect" in opt.fix:
            col[0] = K[0, 0] / K[1, 1]
        cols.append(col)
    return np.column_stack(cols)


def _view_information(J_intr: np.ndarray, J_pose: np.ndarray) -> np.ndarray:
    """Information of one view on the intrinsics with its pose marginalised (Schur complement), unit noise."""
    A = J_intr.T @ J_intr
    B = J_intr.T @ J_pose
    C = J_pose.T @ J_pose
    return A - B @ np.linalg.solve(C, B.T)


def _covariance(sol: _Solution, opt: IntrinsicsOptions) -> tuple[np.ndarray, float]:
    """Analytic covariance of all intrinsics (fx, fy, cx, cy, dist...; fixed ones 0) from the views' Jacobians, and
    s^2, the residual variance per coordinate."""
    M = _free_map(sol.K, opt)
    info = 0.0
    n_res = 0
    for v, r, t in zip(sol.views, sol.rvecs, sol.tvecs):
        Ji, Je = _jacobians(v.object_points, r, t, sol.K, sol.dist, opt.model)
        info = info + _view_information(Ji @ M, Je)
        n_res += 2 * len(v.object_points)
    n_par = info.shape[0] + 6 * len(sol.views)
    ssr = sum(float((s ** 2).sum()) for s in _residuals(sol, opt.model))
    s2 = ssr / max(1, n_res - n_par)
    return M @ (s2 * np.linalg.pinv(info)) @ M.T, s2


def _residuals(sol: _Solution, model: str) -> list[np.ndarray]:
    return [v.image_points - _project(v.object_points, r, t, sol.K, sol.dist, model)
            for v, r, t in zip(sol.views, sol.rvecs, sol.tvecs)]


def _params(K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    return np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], np.ravel(dist)])


# --- honest sigmas ---------------------------------------------------------------------------------------------


def sigma_check(sol: _Solution, image_size, opt: IntrinsicsOptions) -> SigmaCheck:
    """Analytic sigmas beside a bootstrap over the views and a split-half check (see the module docstring)."""
    names = ("fx", "fy", "cx", "cy") + DIST_NAMES[opt.model]
    cov, _ = _covariance(sol, opt)
    own = np.sqrt(np.maximum(np.diag(cov), 0.0))
    analytic = sol.std if (sol.std is not None and "aspect" not in opt.fix) else own
    std_a = {k: float(s) for k, s in zip(names, analytic)}
    boot = _bootstrap(sol, image_size, opt)
    std_b, std_all, ratio, reported_from = {}, {}, {}, {}
    reported_from = {k: "analytic" for k in names}
    if len(boot) >= MIN_BOOTSTRAP_SAMPLES:
        sb = robust_spread(boot)
        std_all = {k: float(v) for k, v in zip(names, boot.std(axis=0, ddof=1))}
        for k, a, b in zip(names, analytic, sb):
            std_b[k] = float(b)
            ratio[k] = float(b / a) if a > 0 else float("nan")
        # shared per-view errors make every sigma optimistic together: the verdict pools fx, fy, cx, cy (geometric
        # mean of their ratios, half the noise of one ratio), then each parameter reports the larger of the two
        pooled = pooled_ratio(ratio)
        if pooled > bootstrap_optimism_ratio(len(sol.views), len(boot)):
            for k, a in zip(names, analytic):
                if a > 0 and std_b[k] > a:
                    reported_from[k] = "bootstrap"
    z = _split_half(sol, image_size, opt)
    note = ""
    worse = [k for k in ("fx", "fy", "cx", "cy") if reported_from.get(k) == "bootstrap"]
    if worse:
        note = (f"the analytic sigmas are optimistic: a bootstrap over the {len(sol.views)} views spreads "
                + ", ".join(f"{k} {ratio[k]:.1f}x" for k in worse) + " more; the larger (bootstrap) sigmas are "
                "reported")
    if z and max(z.values()) > 3.0:
        k = max(z, key=z.get)
        note = (note + "; " if note else "") + (f"the two halves of the set (even and odd views) differ in {k} by "
                                                 f"{z[k]:.1f} sigma: the sigmas are optimistic, or the camera changed "
                                                 "(focus, zoom, a knock) during the set")
    return SigmaCheck(std_a, std_b, int(len(boot)), ratio, z, reported_from, note, std_all)


def _bootstrap(sol: _Solution, image_size, opt: IntrinsicsOptions) -> np.ndarray:
    """(B', n) intrinsics of the resamples that converged (views drawn with replacement, started at ``sol``)."""
    n = len(sol.views)
    if opt.bootstrap <= 0 or n < opt.min_views:
        return np.zeros((0, 4 + len(DIST_NAMES[opt.model])))
    rng = np.random.default_rng(opt.seed)
    draws = []
    for _ in range(opt.bootstrap):
        idx = rng.integers(0, n, n)
        if len(np.unique(idx)) >= max(3, opt.min_views - 1):
            draws.append(idx)

    def one(idx):
        try:
            s = _solve([sol.views[i] for i in idx], image_size, opt, sol.K, sol.dist, _BOOT_CRITERIA,
                       with_std=False)
        except DegenerateError:
            return None
        p = _params(s.K, s.dist)
        return p if np.all(np.isfinite(p)) else None

    jobs = opt.jobs or _cpu_count()
    if jobs > 1:
        with ThreadPoolExecutor(max_workers=jobs) as pool:      # OpenCV's solver releases the GIL
            out = list(pool.map(one, draws))
    else:
        out = [one(d) for d in draws]
    out = [p for p in out if p is not None]
    return np.array(out) if out else np.zeros((0, 4 + len(DIST_NAMES[opt.model])))


def _split_half(sol: _Solution, image_size, opt: IntrinsicsOptions) -> dict:
    """{fx, fy, cx, cy: |A - B| / sqrt(sigma_A^2 + sigma_B^2)} of the even and odd views calibrated apart; {} when
    a half has fewer than ``opt.min_views`` + 1 views or does not converge."""
    n = len(sol.views)
    if n < 2 * (opt.min_views + 1):
        return {}
    halves = []
    for part in (sol.views[0::2], sol.views[1::2]):
        try:
            s = _solve(part, image_size, opt, sol.K, sol.dist)
        except DegenerateError:
            return {}
        cov, _ = _covariance(s, opt)
        halves.append((_params(s.K, s.dist)[:4], np.sqrt(np.maximum(np.diag(cov)[:4], 0.0))))
    (pa, sa), (pb, sb) = halves
    den = np.sqrt(sa ** 2 + sb ** 2)
    return {k: float(abs(a - b) / d) for k, a, b, d in zip(("fx", "fy", "cx", "cy"), pa, pb, den) if d > 0}


def _cpu_count() -> int:
    import os

    return max(1, min(8, os.cpu_count() or 1))


# --- circle-grid bias ------------------------------------------------------------------------------------------


def _circle_bias_corrected(sol: _Solution, board: BoardSpec, blob_points, model: str,
                           n_boundary: int = 96) -> list[BoardView]:
    """Views whose image points are the detected blob centres ``blob_points`` moved to the projected circle centres,
    using the current estimate: bias = area centroid of the projected boundary polygon - projected centre."""
    phi = np.linspace(0.0, 2.0 * np.pi, n_boundary, endpoint=False)
    ring = 0.5 * board.diameter_m * np.column_stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)])
    out = []
    for v, r, t, uv_blob in zip(sol.views, sol.rvecs, sol.tvecs, blob_points):
        pts = (v.object_points[:, None, :] + ring[None, :, :]).reshape(-1, 3)
        poly = _project(pts, r, t, sol.K, sol.dist, model).reshape(len(v.object_points), -1, 2)
        centre = _project(v.object_points, r, t, sol.K, sol.dist, model)
        out.append(replace(v, image_points=uv_blob - (_polygon_centroids(poly) - centre)))
    return out


def _polygon_centroids(poly: np.ndarray) -> np.ndarray:
    """(M, K, 2) closed polygons -> (M, 2) area centroids (shoelace formula)."""
    x, y = poly[..., 0], poly[..., 1]
    x1, y1 = np.roll(x, -1, axis=1), np.roll(y, -1, axis=1)
    cross = x * y1 - x1 * y
    area = cross.sum(axis=1) / 2.0
    cx = ((x + x1) * cross).sum(axis=1) / (6.0 * area)
    cy = ((y + y1) * cross).sum(axis=1) / (6.0 * area)
    return np.column_stack([cx, cy])


# --- frame selection -------------------------------------------------------------------------------------------


def _select_views(views, image_size, opt: IntrinsicsOptions, floor_px: float):
    """D-optimal choice of ``opt.max_views`` views. Returns (kept views in input order, FrameSelection,
    pre-rejected)."""
    model, n_keep, method, factor = opt.model, opt.max_views, opt.selection, opt.outlier_factor
    t0 = time.perf_counter()
    # first estimate from up to 20 views spread over the sequence (a video's neighbours are near duplicates)
    n_seed = min(len(views), max(20, n_keep // 2))
    seed_idx = np.unique(np.linspace(0, len(views) - 1, n_seed).round().astype(int))
    seed = _solve_with_outliers([views[i] for i in seed_idx], image_size,
                                replace(opt, max_outlier_fraction=1 / 3, min_views=4), floor_px, [])
    K, dist = seed.K, seed.dist
    M = _free_map(K, opt)
    infos, ok, pnp_rms = [], [], []
    for v in views:
        r, t, rms = _pose_from_view(v, K, dist, model)
        if r is None:
            ok.append(False)
            infos.append(None)
            pnp_rms.append(np.inf)
            continue
        Ji, Je = _jacobians(v.object_points, r, t, K, dist, model)
        infos.append(_view_information(Ji @ M, Je))
        ok.append(True)
        pnp_rms.append(rms)
    pnp_rms = np.asarray(pnp_rms)
    finite = np.isfinite(pnp_rms)
    median = float(np.median(pnp_rms[finite])) if finite.any() else 0.0
    limit = max(factor * median, floor_px)
    pre_rejected = []
    cand = []
    for i, v in enumerate(views):
        if not ok[i] or pnp_rms[i] > limit:
            detail = "no pose" if not ok[i] else f"{pnp_rms[i]:.3f} px RMS > {limit:.3f} px at the first estimate"
            pre_rejected.append(Rejected(v.name, "outlier", detail))
        else:
            cand.append(i)
    I_all = np.stack([infos[i] for i in cand])
    # scale parameters to comparable units so the prior and the determinants are well conditioned
    scale = 1.0 / np.sqrt(np.maximum(np.diag(I_all.sum(axis=0)), 1e-300))
    I_all = I_all * scale[None, :, None] * scale[None, None, :]
    n_keep = min(n_keep, len(cand))
    if method == "convex":
        chosen = _convex_choice(I_all, n_keep)
    elif method == "greedy":
        chosen = _greedy_choice(I_all, n_keep)
    else:
        raise ValueError(f"selection={method!r} but expected 'greedy' or 'convex'")
    logdet_kept = np.linalg.slogdet(I_all[chosen].sum(axis=0))[1]
    logdet_all = np.linalg.slogdet(I_all.sum(axis=0))[1]
    kept_idx = [cand[c] for c in chosen]
    sel = FrameSelection(n_candidates=len(views), n_selected=len(kept_idx),
                         selected=tuple(views[i].name for i in kept_idx), method=method,
                         seconds=time.perf_counter() - t0, logdet_ratio=float(logdet_kept - logdet_all))
    return [views[i] for i in sorted(kept_idx)], sel, pre_rejected


def _greedy_choice(I_all: np.ndarray, n_keep: int) -> list[int]:
    """Greedy D-optimal: repeatedly add the view that most increases log det of the summed information."""
    p = I_all.shape[1]
    A = 1e-6 * np.eye(p) * np.trace(I_all.sum(axis=0)) / p
    remaining = np.ones(len(I_all), dtype=bool)
    chosen: list[int] = []
    for _ in range(n_keep):
        idx = np.flatnonzero(remaining)
        _, logdet = np.linalg.slogdet(A[None] + I_all[idx])
        best = int(idx[int(np.argmax(logdet))])
        chosen.append(best)
        remaining[best] = False
        A = A + I_all[best]
    return chosen


def _convex_choice(I_all: np.ndarray, n_keep: int) -> list[int]:
    """cvxpy relaxation: maximise log det(sum w_i I_i), 0 <= w_i <= 1, sum w = n_keep; keep the largest weights."""
    import cvxpy as cp

    m, p = I_all.shape[:2]
    w = cp.Variable(m)
    # a symmetric PSD square root of each view's information makes sum w_i I_i an affine expression
    M = sum(w[i] * I_all[i] for i in range(m))
    problem = cp.Problem(cp.Maximize(cp.log_det((M + M.T) / 2)), [w >= 0, w <= 1, cp.sum(w) == n_keep])
    problem.solve()
    weights = np.asarray(w.value, dtype=np.float64).ravel()
    order = np.argsort(-weights)
    return [int(i) for i in order[:n_keep]]


def _pose_from_view(v: BoardView, K, dist, model):
    """rvec, tvec (board into camera) and RMS error of one view under fixed intrinsics; (None, None, inf) on failure."""
    obj = v.object_points.reshape(-1, 1, 3)
    img = v.image_points.reshape(-1, 1, 2)
    try:
        if model == "equidistant":
            und = cv2.fisheye.undistortPoints(img, K, dist)
            ok, r, t = cv2.solvePnP(obj, und, np.eye(3), None)
        else:
            ok, r, t = cv2.solvePnP(obj, img, K, dist)
    except cv2.error:
        return None, None, np.inf
    if not ok:
        return None, None, np.inf
    r, t = r.reshape(3), t.reshape(3)
    res = v.image_points - _project(v.object_points, r, t, K, dist, model)
    return r, t, float(np.sqrt((res ** 2).sum(axis=1).mean()))


# --- result --------------------------------------------------------------------------------------------------------


def _result(sol: _Solution, image_size, opt, rejected, sel, seconds, warnings, name, check: SigmaCheck, noise,
            floor, methods) -> IntrinsicsResult:
    cov, _ = _covariance(sol, opt)
    names = ("fx", "fy", "cx", "cy") + DIST_NAMES[opt.model]
    std = {k: (check.std_bootstrap[k] if check.reported_from.get(k) == "bootstrap" else check.std_analytic[k])
           for k in names}
    camera = CameraModel(image_size[0], image_size[1], sol.K, sol.dist, opt.model, name=name)
    T = {}
    for v, r, t in zip(sol.views, sol.rvecs, sol.tvecs):
        M = np.eye(4)
        M[:3, :3] = cv2.Rodrigues(r)[0]
        M[:3, 3] = t
        T[v.name] = M
    res = _residuals(sol, opt.model)
    return IntrinsicsResult(
        camera=camera, rms_px=sol.rms,
        per_view_rms_px={v.name: float(e) for v, e in zip(sol.views, sol.per_view_rms)},
        rejected=tuple(rejected), std=std, covariance=cov,
        param_names=names, T_cam_board=T, residuals_px={v.name: r for v, r in zip(sol.views, res)},
        image_points={v.name: v.image_points for v in sol.views}, selection=sel, seconds=seconds,
        warnings=tuple(warnings), n_points=int(sum(len(v.image_points) for v in sol.views)),
        object_points={v.name: v.object_points for v in sol.views}, options=opt, sigma_check=check,
        view_noise_px={k: float(noise[k]) for k in (v.name for v in sol.views)}, outlier_floor_px=float(floor),
        methods=dict(methods))


def _counts_text(rejected) -> str:
    counts: dict[str, int] = {}
    for r in rejected:
        counts[r.reason] = counts.get(r.reason, 0) + 1
    return ", ".join(f"{k}: {n}" for k, n in counts.items()) or "no view was rejected"
