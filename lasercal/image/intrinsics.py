"""Camera intrinsics from views of a planar board (Zhang's method through OpenCV), with diagnostics.

:func:`calibrate` takes the board points found in each image (pixels, OpenCV convention: the centre of the top-left
pixel is (0, 0)) and returns an :class:`IntrinsicsResult`: the camera model, the RMS and per-view reprojection errors,
the standard deviations of the intrinsics, the views rejected and why, and, for large sets, which views were chosen.

- Pinhole models (``plumb_bob``: k1 k2 p1 p2 k3; ``rational_polynomial``: k1 k2 p1 p2 k3 k4 k5 k6) are solved by
  ``cv2.calibrateCameraExtended``, ``equidistant`` (k1..k4) by ``cv2.fisheye.calibrate``.
- Standard deviations are ``sqrt(diag(s^2 (J^T J)^-1))`` with ``s^2`` the residual variance per coordinate: OpenCV's
  ``stdDeviationsIntrinsics`` for the pinhole models, the same formula from OpenCV's projection Jacobians for
  ``equidistant`` (``cv2.fisheye.calibrate`` does not return them).
- Outlier views: the worst view is dropped while its RMS error exceeds ``outlier_factor`` times the median of the
  others (and ``outlier_floor_px``), then the calibration is re-run; at most a third of the views are dropped.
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
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from ..errors import DegenerateError, InputError
from ..geometry.camera import CameraModel
from .boards import BoardSpec

MODELS = ("plumb_bob", "rational_polynomial", "equidistant")
DIST_NAMES = {"plumb_bob": ("k1", "k2", "p1", "p2", "k3"),
              "rational_polynomial": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
              "equidistant": ("k1", "k2", "k3", "k4")}
MIN_POINTS = 6


@dataclass(frozen=True)
class BoardView:
    """The board as seen in one image.

    name : label used in messages (usually the file name)
    image_points : (N, 2) float64 pixels, or None when the board was not found
    object_points : (N, 3) float64 board-frame points, metres (z = 0), same order; None when not found
    """

    name: str
    image_points: np.ndarray | None = None
    object_points: np.ndarray | None = None


@dataclass(frozen=True)
class Rejected:
    """A view left out of the solution: ``reason`` is "board not found", "too few points" or "outlier"."""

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
class IntrinsicsResult:
    """Calibrated intrinsics with their diagnostics.

    camera : the estimated :class:`CameraModel`
    rms_px : RMS reprojection error over every point of the views used, pixels (sqrt of the mean squared distance)
    per_view_rms_px : {view name: RMS error of that view, pixels} for the views used, in input order
    rejected : views left out, with the reason
    std : {parameter: standard deviation} for fx, fy, cx, cy (pixels) and the distortion coefficients (unitless)
    covariance : (n, n) covariance of the intrinsics in ``param_names`` order
    param_names : ("fx", "fy", "cx", "cy", "k1", ...)
    T_cam_board : {view name: (4, 4) float64, maps board points into the camera's optical frame}
    residuals_px : {view name: (N, 2) float64 observed minus projected pixels}
    image_points : {view name: (N, 2) float64 the points used (after bias correction for circle grids)}
    selection : :class:`FrameSelection` when ``max_views`` cut the set, else None
    seconds : wall time of :func:`calibrate`
    warnings : things the user should know (weak geometry, uncorrected circle bias)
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


def calibrate(views: Sequence[BoardView], board: BoardSpec | None, image_size, model: str = "plumb_bob", *,
              max_views: int | None = None, selection: str = "greedy", outlier_factor: float = 3.0,
              outlier_floor_px: float = 0.05, max_outlier_fraction: float = 1 / 3, min_views: int = 4,
              correct_circle_bias: bool = True, name: str = "camera") -> IntrinsicsResult:
    """Calibrate a camera from board views.

    Parameters
    ----------
    views : the board in each image (:class:`BoardView`; ``image_points`` None for images where it was not found)
    board : the board (only used for circle-bias correction of circle grids; None is fine)
    image_size : (width, height) pixels
    model : "plumb_bob" | "rational_polynomial" | "equidistant"
    max_views : keep at most this many views, chosen by D-optimal design (None: use all)
    selection : "greedy" (default) or "convex" (cvxpy relaxation)
    outlier_factor, outlier_floor_px : a view is an outlier when its RMS error exceeds both ``outlier_factor``
        times the median view RMS of the others and ``outlier_floor_px``
    max_outlier_fraction : never reject more than this fraction of the views as outliers
    min_views : fewer usable views is a :class:`DegenerateError`
    correct_circle_bias : for circle grids with ``board.diameter_m`` > 0, remove the perspective bias of blob centres
    name : camera_name of the result

    Returns
    -------
    IntrinsicsResult
    """
    t0 = time.perf_counter()
    if model not in MODELS:
        raise InputError(f"unknown camera model {model!r}", key="--model", fix=f"use one of {', '.join(MODELS)}")
    width, height = int(image_size[0]), int(image_size[1])
    rejected: list[Rejected] = []
    usable: list[BoardView] = []
    for v in views:
        if v.image_points is None or v.object_points is None:
            rejected.append(Rejected(v.name, "board not found"))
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
        usable.append(BoardView(v.name, uv, xyz))
    names = [v.name for v in usable]
    if len(set(names)) != len(names):
        raise ValueError("view names must be unique")
    if len(usable) < min_views:
        raise DegenerateError(f"only {len(usable)} usable board views (need at least {min_views}); "
                              f"{_counts_text(rejected)}",
                              fix="take more images with the whole board in view, tilted in different directions")

    sel = None
    if max_views is not None and len(usable) > max_views:
        if max_views < min_views:
            raise InputError(f"max_views={max_views} is below the minimum of {min_views} views", key="--max-views",
                             fix=f"give at least {min_views}")
        usable, sel, pre_rejected = _select_views(usable, (width, height), model, max_views, selection,
                                                  outlier_factor, outlier_floor_px)
        rejected.extend(pre_rejected)

    sol = _solve_with_outliers(usable, (width, height), model, outlier_factor, outlier_floor_px,
                               max_outlier_fraction, min_views, rejected)
    warnings = []
    if board is not None and board.is_circles:
        if correct_circle_bias and board.diameter_m > 0:
            blob_points = [v.image_points for v in sol.views]
            for _ in range(3):   # the bias depends on the estimate; it converges in 2-3 rounds
                corrected = _circle_bias_corrected(sol, board, blob_points, model)
                sol = _solve(corrected, (width, height), model, sol.K, sol.dist)
        else:
            warnings.append("circle centres are not corrected for perspective bias (give the circle diameter: "
                            f"{board.kind}:{board.cols}x{board.rows}:{board.pitch_m:g}:DIAMETER_M)")
    if len(sol.views) < 8:
        warnings.append(f"only {len(sol.views)} views: the distortion may be poorly determined; 15-40 tilted views "
                        "covering the whole image are better")
    return _result(sol, (width, height), model, rejected, sel, time.perf_counter() - t0, warnings, name)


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


def _solve(views: list[BoardView], image_size, model: str, K0=None, dist0=None) -> _Solution:
    obj = [v.object_points.astype(np.float32).reshape(-1, 1, 3) for v in views]
    img = [v.image_points.astype(np.float32).reshape(-1, 1, 2) for v in views]
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    if model == "equidistant":
        flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
        K = np.eye(3) if K0 is None else K0.copy()
        D = np.zeros((4, 1)) if dist0 is None else dist0.reshape(4, 1).copy()
        if K0 is not None:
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
        flags = cv2.CALIB_RATIONAL_MODEL if model == "rational_polynomial" else 0
        n_dist = len(DIST_NAMES[model])
        K = np.eye(3) if K0 is None else K0.copy()
        D = np.zeros(n_dist) if dist0 is None else dist0.copy()
        if K0 is not None:
            flags |= cv2.CALIB_USE_INTRINSIC_GUESS
        try:
            _, K, D, rvecs, tvecs, std_intr, _, _ = cv2.calibrateCameraExtended(
                obj, img, tuple(image_size), K, D, flags=flags, criteria=criteria)
        except cv2.error as e:
            raise DegenerateError(f"cv2.calibrateCamera failed: {str(e).strip().splitlines()[-1]}",
                                  fix="give more views with the board tilted in different directions") from None
        dist = D.ravel()[:n_dist]
        std = np.asarray(std_intr, dtype=np.float64).ravel()[:4 + n_dist]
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


def _solve_with_outliers(views, image_size, model, factor, floor_px, max_fraction, min_views, rejected) -> _Solution:
    views = list(views)
    max_drop = int(np.floor(max_fraction * len(views)))
    dropped = 0
    while True:
        sol = _solve(views, image_size, model)
        if dropped >= max_drop or len(views) <= min_views:
            return sol
        worst = int(np.argmax(sol.per_view_rms))
        others = np.delete(sol.per_view_rms, worst)
        limit = max(factor * float(np.median(others)), floor_px)
        if sol.per_view_rms[worst] <= limit:
            return sol
        rejected.append(Rejected(views[worst].name, "outlier",
                                 f"{sol.per_view_rms[worst]:.3f} px RMS > {limit:.3f} px ({factor:g} x median)"))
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


def _view_information(J_intr: np.ndarray, J_pose: np.ndarray) -> np.ndarray:
    """Information of one view on the intrinsics with its pose marginalised (Schur complement), unit noise."""
    A = J_intr.T @ J_intr
    B = J_intr.T @ J_pose
    C = J_pose.T @ J_pose
    return A - B @ np.linalg.solve(C, B.T)


def _covariance(sol: _Solution, model: str) -> tuple[np.ndarray, float]:
    """Covariance of the intrinsics (fx, fy, cx, cy, dist...) from the views' Jacobians; also s^2 per coordinate."""
    info = 0.0
    n_res = 0
    for v, r, t in zip(sol.views, sol.rvecs, sol.tvecs):
        Ji, Je = _jacobians(v.object_points, r, t, sol.K, sol.dist, model)
        info = info + _view_information(Ji, Je)
        n_res += 2 * len(v.object_points)
    n_par = info.shape[0] + 6 * len(sol.views)
    ssr = sum(float((s ** 2).sum()) for s in _residuals(sol, model))
    s2 = ssr / max(1, n_res - n_par)
    return s2 * np.linalg.pinv(info), s2


def _residuals(sol: _Solution, model: str) -> list[np.ndarray]:
    return [v.image_points - _project(v.object_points, r, t, sol.K, sol.dist, model)
            for v, r, t in zip(sol.views, sol.rvecs, sol.tvecs)]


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
        out.append(BoardView(v.name, uv_blob - (_polygon_centroids(poly) - centre), v.object_points))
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


def _select_views(views, image_size, model, n_keep, method, factor, floor_px):
    """D-optimal choice of ``n_keep`` views. Returns (kept views in input order, FrameSelection, pre-rejected)."""
    t0 = time.perf_counter()
    # first estimate from up to 20 views spread over the sequence (a video's neighbours are near duplicates)
    n_seed = min(len(views), max(20, n_keep // 2))
    seed_idx = np.unique(np.linspace(0, len(views) - 1, n_seed).round().astype(int))
    seed = _solve_with_outliers([views[i] for i in seed_idx], image_size, model, factor, floor_px, 1 / 3, 4, [])
    K, dist = seed.K, seed.dist
    infos, ok, pnp_rms = [], [], []
    for v in views:
        r, t, rms = _pose_from_view(v, K, dist, model)
        if r is None:
            ok.append(False)
            infos.append(None)
            pnp_rms.append(np.inf)
            continue
        Ji, Je = _jacobians(v.object_points, r, t, K, dist, model)
        infos.append(_view_information(Ji, Je))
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


def _result(sol: _Solution, image_size, model, rejected, sel, seconds, warnings, name) -> IntrinsicsResult:
    cov, _ = _covariance(sol, model)
    names = ("fx", "fy", "cx", "cy") + DIST_NAMES[model]
    std_vec = sol.std if sol.std is not None else np.sqrt(np.maximum(np.diag(cov), 0.0))
    camera = CameraModel(image_size[0], image_size[1], sol.K, sol.dist, model, name=name)
    T = {}
    for v, r, t in zip(sol.views, sol.rvecs, sol.tvecs):
        M = np.eye(4)
        M[:3, :3] = cv2.Rodrigues(r)[0]
        M[:3, 3] = t
        T[v.name] = M
    res = _residuals(sol, model)
    return IntrinsicsResult(
        camera=camera, rms_px=sol.rms,
        per_view_rms_px={v.name: float(e) for v, e in zip(sol.views, sol.per_view_rms)},
        rejected=tuple(rejected), std={k: float(s) for k, s in zip(names, std_vec)}, covariance=cov,
        param_names=names, T_cam_board=T, residuals_px={v.name: r for v, r in zip(sol.views, res)},
        image_points={v.name: v.image_points for v in sol.views}, selection=sel, seconds=seconds,
        warnings=tuple(warnings), n_points=int(sum(len(v.image_points) for v in sol.views)))


def _counts_text(rejected) -> str:
    counts: dict[str, int] = {}
    for r in rejected:
        counts[r.reason] = counts.get(r.reason, 0) + 1
    return ", ".join(f"{k}: {n}" for k, n in counts.items()) or "no view was rejected"
