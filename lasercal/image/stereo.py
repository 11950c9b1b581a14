"""A stereo pair from board views: both cameras' intrinsics and T_right_left, with a bootstrap sigma.

:func:`calibrate_stereo` calibrates each camera alone (:func:`lasercal.image.intrinsics.calibrate`, the same
checks, outliers and sigmas as ``lasercal intrinsics``), then the relative pose from the pairs in which both views
carry the board's own labels:

1. Labels: OpenCV's finders may start a board at any of its corners, and a board whose square counts are both odd
   (4x6 inner corners: 5x7 squares) looks the same turned by 180 deg, so the two views of a pair can label the
   board differently (6 of the 11 BoofCV pairs do). For each pair, the right view's labels are taken through the
   board's symmetries (identity, 180 deg, the two flips -- each a proper rotation of the plane's points) and the
   one whose relative pose ``T_right_board @ inv(T_left_board)`` agrees with the most other pairs is kept.
2. ``cv2.stereoCalibrate`` on the corners both views share, intrinsics held (``CALIB_FIX_INTRINSIC``): the relative
   pose only; pairs whose RMS error is far above the others' (the same outlier rule as the views of one camera)
   are dropped and the solve repeated. ``joint=True`` then refines intrinsics and pose together
   (``CALIB_USE_INTRINSIC_GUESS``, with the same fixed parameters).
3. A bootstrap over the pairs gives the standard deviations of the baseline and of the six axes of
   ``T_right_left`` (``cv2.stereoCalibrate`` returns none): each resample recalibrates both cameras on its views
   and then the pose, so the intrinsics' uncertainty is in it (with the intrinsics held, the rotation's spread was
   a third of its error on rendered rigs).
4. ``cv2.stereoRectify`` gives the rectification (R1, R2, P1, P2, Q) for ROS's stereo camera_info files.

``T_right_left`` maps points in the left camera's optical frame into the right camera's (OpenCV's R, T of
stereoCalibrate: ``p_right = R p_left + T``); the baseline is ``|T|``, metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Sequence

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import DegenerateError
from .boards import BoardSpec
from .intrinsics import (BoardView, IntrinsicsOptions, IntrinsicsResult, OUTLIER_FLOOR_MIN_PX,
                         OUTLIER_FLOOR_NOISE_MULTIPLE, Rejected, calibrate)

LABEL_AGREEMENT_RAD = np.radians(3.0)
"""Two pairs agree on the relative rotation within this (a relabelled board is off by 180 deg or a flip)."""

MIN_PAIRS = 3


@dataclass(frozen=True)
class StereoResult:
    """A calibrated stereo pair.

    left, right : each camera's :class:`IntrinsicsResult` (after ``joint``: intrinsics refined with the pose; the
        sigmas stay those of the camera alone)
    T_right_left : (4, 4) maps left optical-frame points into the right optical frame
    rms_px : RMS reprojection error of the stereo solve over both cameras' points, px
    per_pair_rms_px : {left view name: RMS of that pair}
    pairs : ((left view name, right view name), ...) used, in input order
    rejected : pairs left out, :class:`~lasercal.image.intrinsics.Rejected` named by the left view
    relabelled : left view names of the pairs whose right labels were turned to match the left
    sigma : {"baseline_m", "x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad"} bootstrap standard deviations
        (rotation: rotvec of the deviation from the estimate; translation in the right camera's frame); empty when
        the bootstrap did not run
    n_bootstrap : resamples that converged
    rectification : {"R1", "R2", "P1", "P2", "Q"} of cv2.stereoRectify
    E, F : essential and fundamental matrices
    """

    left: IntrinsicsResult
    right: IntrinsicsResult
    T_right_left: np.ndarray
    rms_px: float
    per_pair_rms_px: dict
    pairs: tuple
    rejected: tuple
    relabelled: tuple
    sigma: dict
    n_bootstrap: int
    rectification: dict
    E: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    F: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.T_right_left[:3, 3]))


def calibrate_stereo(left_views: Sequence[BoardView], right_views: Sequence[BoardView], board: BoardSpec,
                     left_size, right_size, options: IntrinsicsOptions | None = None, *, joint: bool = False,
                     names: tuple[str, str] = ("left", "right"), bootstrap: int | None = None,
                     seed: int = 0) -> StereoResult:
    """Calibrate a stereo pair from views paired by index (``left_views[k]`` and ``right_views[k]`` taken at the same
    time); see the module docstring. Raises :class:`DegenerateError` with fewer than MIN_PAIRS usable pairs."""
    if len(left_views) != len(right_views):
        raise ValueError(f"{len(left_views)=} but {len(right_views)=}: views are paired by index")
    opt = (options or IntrinsicsOptions()).normalised()
    if opt.model == "equidistant":
        raise DegenerateError("stereo calibration of fisheye (equidistant) cameras is not supported here",
                              fix="use --model plumb_bob or rational, or calibrate the pair with Kalibr")
    left = calibrate(left_views, board, left_size, opt, name=names[0])
    right = calibrate(right_views, board, right_size, opt, name=names[1])
    rejected: list[Rejected] = []
    candidates = []
    for lv, rv in zip(left_views, right_views):
        why = _pair_problem(lv, rv, left, right)
        if why:
            rejected.append(Rejected(lv.name, why))
            continue
        candidates.append((lv, rv))
    if len(candidates) < MIN_PAIRS:
        raise DegenerateError(f"only {len(candidates)} usable stereo pairs (need {MIN_PAIRS}); "
                              + "; ".join(f"{r.name}: {r.reason}" for r in rejected[:3]),
                              fix="give pairs where both cameras see the whole board (or a board with a centre "
                                  "marker: chessboard:COLSxROWS:SQUARE_M:DICT)")
    aligned, relabelled = _align_labels(candidates, left, right, board)
    pairs = [_common_points(lv, rv) for lv, rv in aligned]
    floor = max(OUTLIER_FLOOR_MIN_PX, OUTLIER_FLOOR_NOISE_MULTIPLE * float(np.median(
        [left.view_noise_px[lv.name] for lv, _ in aligned] + [right.view_noise_px[rv.name] for _, rv in aligned])))
    K1, D1, K2, D2 = left.camera.K, left.camera.dist, right.camera.K, right.camera.dist
    keep = list(range(len(pairs)))
    max_drop = len(pairs) // 3
    while True:
        sol = _stereo_solve([pairs[k] for k in keep], K1, D1, K2, D2, left_size, cv2.CALIB_FIX_INTRINSIC)
        errs = sol["per_view"]
        worst = int(np.argmax(errs))
        others = np.delete(errs, worst)
        limit = max(opt.outlier_factor * float(np.median(others)), floor) if len(others) else np.inf
        if errs[worst] <= limit or len(rejected) >= max_drop or len(keep) <= MIN_PAIRS:
            break
        rejected.append(Rejected(aligned[keep[worst]][0].name, "outlier",
                                 f"{errs[worst]:.3f} px RMS > {limit:.3f} px"))
        del keep[worst]
    used = [pairs[k] for k in keep]
    if joint:
        flags = cv2.CALIB_USE_INTRINSIC_GUESS | opt.flags() | (
            cv2.CALIB_RATIONAL_MODEL if opt.model == "rational_polynomial" else 0)
        sol = _stereo_solve(used, K1, D1, K2, D2, left_size, flags, R0=sol["R"], T0=sol["T"])
        left = _with_camera(left, sol["K1"], sol["D1"])
        right = _with_camera(right, sol["K2"], sol["D2"])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = sol["R"], sol["T"]
    n_boot = opt.bootstrap if bootstrap is None else bootstrap
    sigma, n_ok = _bootstrap_pose(used, sol, left_size, T, n_boot, seed, opt, right_size)
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(sol["K1"], sol["D1"], sol["K2"], sol["D2"], tuple(left_size),
                                                sol["R"], sol["T"].reshape(3, 1))
    names_used = [(aligned[k][0].name, aligned[k][1].name) for k in keep]
    return StereoResult(left, right, T, float(sol["rms"]),
                        {n[0]: float(e) for n, e in zip(names_used, sol["per_view"])}, tuple(names_used),
                        tuple(rejected), tuple(n for n in relabelled if n in {u[0] for u in names_used}), sigma, n_ok,
                        {"R1": R1, "R2": R2, "P1": P1, "P2": P2, "Q": Q}, sol["E"], sol["F"])


def _pair_problem(lv: BoardView, rv: BoardView, left: IntrinsicsResult, right: IntrinsicsResult) -> str:
    if lv.name not in left.T_cam_board:
        return f"left view not used ({_why(lv.name, left)})"
    if rv.name not in right.T_cam_board:
        return f"right view {rv.name} not used ({_why(rv.name, right)})"
    if not (lv.board_labels and rv.board_labels):
        return "a partial board without a marker: its corners cannot be matched between the cameras"
    return ""


def _why(name: str, result: IntrinsicsResult) -> str:
    for r in result.rejected:
        if r.name == name:
            return r.reason
    return "not found"


def _symmetries(board: BoardSpec) -> list[tuple[str, np.ndarray]]:
    """Board symmetries as (name, 4x4 G) with x' = G x mapping board points to relabelled board points; each maps
    the board's corner grid onto itself and is a proper rigid motion."""
    W, H = (board.cols - 1) * board.pitch_m, (board.rows - 1) * board.pitch_m
    out = [("identity", np.eye(4))]
    for name, R, t in (("180 deg", np.diag([-1.0, -1.0, 1.0]), [W, H, 0.0]),
                       ("flip x", np.diag([-1.0, 1.0, -1.0]), [W, 0.0, 0.0]),
                       ("flip y", np.diag([1.0, -1.0, -1.0]), [0.0, H, 0.0])):
        G = np.eye(4)
        G[:3, :3], G[:3, 3] = R, t
        out.append((name, G))
    if board.cols == board.rows:            # a square board also maps onto itself turned by 90 deg
        for name, R, t in (("90 deg", [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], [W, 0.0, 0.0]),
                           ("270 deg", [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], [0.0, H, 0.0])):
            G = np.eye(4)
            G[:3, :3], G[:3, 3] = R, t
            out.append((name, G))
    return out


def _align_labels(candidates, left, right, board):
    """Pairs with the right view's object points relabelled by the symmetry that makes the pair's relative rotation
    agree with the most others; and the names of the pairs that were relabelled."""
    syms = _symmetries(board)
    options = []          # per pair: [(name, G, R_right_left)]
    for lv, rv in candidates:
        T_l = left.T_cam_board[lv.name]
        T_r = right.T_cam_board[rv.name]
        per = []
        for name, G in syms:
            T_r_new = T_r @ np.linalg.inv(G)          # the right camera's pose of the relabelled board
            per.append((name, G, (T_r_new @ np.linalg.inv(T_l))[:3, :3]))
        options.append(per)
    best_ref, best_support = None, -1
    for per in options:
        for _, _, R in per:
            support = sum(min(_angle(R, R2) for _, _, R2 in other) < LABEL_AGREEMENT_RAD for other in options)
            if support > best_support:
                best_ref, best_support = R, support
    aligned, relabelled = [], []
    for (lv, rv), per in zip(candidates, options):
        name, G, _ = min(per, key=lambda o: _angle(o[2], best_ref))
        if name != "identity":
            obj = rv.object_points @ G[:3, :3].T + G[:3, 3]
            rv = replace(rv, object_points=np.round(obj, 12))
            relabelled.append(lv.name)
        aligned.append((lv, rv))
    return aligned, relabelled


def _angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.linalg.norm(Rotation.from_matrix(Ra @ Rb.T).as_rotvec()))


def _common_points(lv: BoardView, rv: BoardView):
    """(object (M, 3), left (M, 2), right (M, 2), left name) of the board points both views hold."""
    key_l = {tuple(np.round(p / 1e-6).astype(np.int64)): k for k, p in enumerate(lv.object_points)}
    idx_l, idx_r = [], []
    for k, p in enumerate(rv.object_points):
        j = key_l.get(tuple(np.round(p / 1e-6).astype(np.int64)))
        if j is not None:
            idx_l.append(j)
            idx_r.append(k)
    return (lv.object_points[idx_l], lv.image_points[idx_l], rv.image_points[idx_r], lv.name)


def _stereo_solve(pairs, K1, D1, K2, D2, size, flags, R0=None, T0=None) -> dict:
    obj = [p[0].astype(np.float32).reshape(-1, 1, 3) for p in pairs]
    im1 = [p[1].astype(np.float32).reshape(-1, 1, 2) for p in pairs]
    im2 = [p[2].astype(np.float32).reshape(-1, 1, 2) for p in pairs]
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    R = np.eye(3) if R0 is None else R0.copy()
    T = np.zeros((3, 1)) if T0 is None else T0.reshape(3, 1).copy()
    try:
        out = cv2.stereoCalibrateExtended(obj, im1, im2, K1.copy(), D1.copy(), K2.copy(), D2.copy(), tuple(size), R,
                                          T, flags=flags, criteria=criteria)
    except cv2.error as e:
        raise DegenerateError(f"cv2.stereoCalibrate failed: {str(e).strip().splitlines()[-1]}",
                              fix="give more pairs with the whole board in both views") from None
    rms, K1o, D1o, K2o, D2o, R, T, E, F, _, _, per_view = out
    per_view = np.asarray(per_view, float).reshape(len(pairs), 2)
    # OpenCV's per-view errors are per camera RMS; the pair's RMS over both cameras' points:
    return {"rms": float(rms), "K1": K1o, "D1": D1o.ravel(), "K2": K2o, "D2": D2o.ravel(), "R": R,
            "T": np.asarray(T, float).ravel(), "E": E, "F": F, "per_view": np.sqrt((per_view ** 2).mean(axis=1))}


def _bootstrap_pose(pairs, sol, size, T_right_left, n: int, seed: int, opt: IntrinsicsOptions,
                    right_size=None) -> tuple[dict, int]:
    """Bootstrap over the pairs: each resample recalibrates both cameras' intrinsics on its views (from the
    solution) and then the pose, so the pose's spread includes the intrinsics' uncertainty."""
    from .intrinsics import _solve

    if n <= 0 or len(pairs) < MIN_PAIRS:
        return {}, 0
    rng = np.random.default_rng(seed)
    devs = []
    for _ in range(n):
        idx = rng.integers(0, len(pairs), len(pairs))
        if len(np.unique(idx)) < max(MIN_PAIRS, opt.min_views):
            continue
        sub = [pairs[i] for i in idx]
        try:
            cams = []
            for side, K, D in ((1, sol["K1"], sol["D1"]), (2, sol["K2"], sol["D2"])):
                views = [BoardView(f"{k}", p[side], p[0]) for k, p in enumerate(sub)]
                s_cam = _solve(views, size if side == 1 else (right_size or size), opt, K, np.asarray(D).ravel(),
                               with_std=False)
                cams += [s_cam.K, s_cam.dist]
            s = _stereo_solve(sub, *cams, size, cv2.CALIB_FIX_INTRINSIC, R0=sol["R"], T0=sol["T"])
        except DegenerateError:
            continue
        rot = Rotation.from_matrix(s["R"] @ T_right_left[:3, :3].T).as_rotvec()
        devs.append(np.concatenate([s["T"] - T_right_left[:3, 3], rot, [np.linalg.norm(s["T"])]]))
    if len(devs) < 20:
        return {}, len(devs)
    d = np.array(devs)
    sd = d.std(axis=0, ddof=1)
    keys = ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad", "baseline_m")
    return {k: float(v) for k, v in zip(keys, sd)}, len(devs)


def _with_camera(result: IntrinsicsResult, K, D) -> IntrinsicsResult:
    cam = replace(result.camera, K=np.asarray(K, float), dist=np.asarray(D, float).ravel()[:len(result.camera.dist)])
    return replace(result, camera=cam)
