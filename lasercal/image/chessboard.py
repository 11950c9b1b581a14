"""Find a chessboard's inner corners in one 8-bit image: whole boards, partial ones, and checks that reject wrong ones.

:func:`find_chessboard` tries, in order of cost,

1. ``cv2.findChessboardCorners`` (the classic detector: fast when it succeeds, on sharp visible boards),
2. X-junctions and a grid grown from them (:mod:`lasercal.image.xcorners`): boards cut by the border, under a
   marker or an occluder, steeply inclined -- the corners the view has, labelled consistently within the view,
   or, when the board carries an ArUco marker over its centre (``chessboard:COLSxROWS:SQUARE_M:DICT``), labelled
   on the board from the marker's position and orientation,
3. ``cv2.findChessboardCornersSB`` (the sector-based detector: blurred and low-contrast boards; no
   ``CALIB_CB_NORMALIZE_IMAGE``, which lost 34 of the 47 real LWIR views of thermal_board_czha626), preferred to the
   X-junction grid when it finds the whole board, and not tried when that grid shows rows or columns of the board
   out of view, or a block of 2 x 2 corners hidden (it cannot find such a board; on rendered partial views it took
   as long as the classic detector to fail). With ``sector_first`` (thermal frames) it is tried first, before the
   classic detector: that one finds 3 of the 47 real LWIR views and takes ~1.5x the sector detector's time to fail
   on the others.

The corners are then refined (:mod:`lasercal.image.corner_refine`: several refinements, the best-fitting kept) and
checked (:func:`grid_problem`): every cell of the grid must be a convex quadrilateral of the same orientation as the
others (a mirrored, folded or shuffled grid has some that are not), spacing along rows and columns changes smoothly
(perspective and distortion change it slowly; a skipped or repeated row jumps), and the corners fit the board's
smooth image (:func:`lasercal.image.corner_refine.smooth_fit_rms`) with no corner off it by more than
``MISPLACED_CORNER_PX`` (a corner refined onto a neighbouring feature). A whole-board detection also must not be
part of a larger board: X-junctions just outside it mean the spec counts fewer corners than the board has (a
sub-board spec), and the view is rejected with that reason rather than trusted.

Grid positions ``ij`` are (column, row) of the board's inner corners, OpenCV's order ``k = row * cols + col``.
Pixels are OpenCV's (the centre of the top-left pixel is (0, 0)).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from . import xcorners
from .corner_refine import refine_corners, smooth_fit_residuals

CLASSIC_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
"""OpenCV's default flags. CALIB_CB_FAST_CHECK was measured slower where the board is found (its pre-check runs on
every view; the 13 OpenCV samples 0.22-0.33 s against 0.17 s) and lost one of the two rendered partial views the
classic detector finds; on views without a whole board it saved 0-18 %."""
SB_FLAGS = 0
"""Measured on thermal_board_czha626 (47 real LWIR views): SB without flags 47/47, with NORMALIZE_IMAGE 13/47, with
NORMALIZE_IMAGE | EXHAUSTIVE 34/47; ACCURACY changed the calibration by 0.3 px in fx at 3x the time."""

MISPLACED_CORNER_PX = 1.0
MISPLACED_CORNER_SIGMAS = 6.0
"""A corner off the board's smooth image by more than both (px; robust standard deviations of the others) was
placed on the wrong feature."""

MAX_SMOOTH_FIT_RMS_PX = 3.0
MAX_SMOOTH_FIT_SQUARES = 0.1
"""A board's corners fit its smooth image (corner_refine.smooth_fit_rms) to at most the larger of these: px, and
squares (the median side of the grid's squares in the image). 0.02-0.41 px on every real and rendered set of
tools/bench_intrinsics.py (images up to 1278 px wide); the cubic surface leaves more on a large, tilted, distorted
image of the board (3.3-6.6 px on a 1278 px camera at f 700 px, k1 -0.2, tilted 30-60 deg; up to 20 px at 4000 px,
0.02 squares there), so the limit grows with the squares. The scrambled grids findChessboardCornersSB returns on a
sub-board spec were at 8.7-21 px, about 0.4 squares, and the checks relative to the grid's own noise pass them
(their noise estimate is as large)."""

MAX_PRUNED_FRACTION = 0.1
"""A grid grown from X-junctions may lose up to this fraction of its corners as misplaced; more is a bad view."""

SPACING_STEP_LIMIT = 0.3
"""Neighbouring spacings along a row or column differ by at most this fraction, plus four standard deviations of
the corner noise (perspective and distortion change them by a few percent per square; a skipped or repeated row
changes them by 50 % or more)."""

OUTSIDE_X_FRACTION = 0.5
"""A whole-board detection with X-junctions at this fraction of the positions just outside one of its sides is
part of a larger board."""


@dataclass(frozen=True)
class ChessboardFind:
    """The result of :func:`find_chessboard`.

    uv : (N, 2) float64 px, or None when nothing usable was found
    ij : (N, 2) int (column, row) board positions of the corners (see ``absolute``)
    absolute : True when ``ij`` are the board's own positions (a whole board in OpenCV's order, or fixed by the
        marker); False when they are consistent within this view only (origin and direction arbitrary)
    method : the detector ("findChessboardCorners", "findChessboardCornersSB", "x-junctions", "... + marker")
    refinement : the sub-pixel refinement kept
    fit_rms_px : RMS residual of the board's smooth image fit after refinement (the view's corner noise bound)
    reason : when ``uv`` is None, why (not found, or found and rejected by the checks)
    """

    uv: np.ndarray | None
    ij: np.ndarray | None
    absolute: bool = False
    method: str = ""
    refinement: str = ""
    fit_rms_px: float = float("nan")
    reason: str = ""

    @property
    def found(self) -> bool:
        return self.uv is not None


def find_chessboard(gray: np.ndarray, board, refine_gray: np.ndarray | None = None, *, use_opencv: bool = True,
                    use_sb: bool = True, use_xcorners: bool = True, sector_first: bool = False) -> ChessboardFind:
    """Find ``board`` (a chessboard :class:`~lasercal.image.boards.BoardSpec`) in ``gray`` ((H, W) uint8); corners
    are refined on ``refine_gray`` (default ``gray``; a plain stretch when ``gray`` is CLAHE-equalised). See the
    module docstring."""
    img = np.asarray(gray)
    if img.dtype != np.uint8 or img.ndim != 2:
        raise ValueError(f"{img.dtype=}, {img.shape=} but expected (H, W) uint8")
    refine = img if refine_gray is None else np.asarray(refine_gray)
    reasons = []
    defer_sb = use_opencv and use_sb and use_xcorners and not sector_first
    if use_opencv:
        final, why = _whole_board(img, refine, board, use_sb=use_sb and not defer_sb, sector_first=sector_first)
        if final is not None:
            return final
        reasons.append(why)
    partial = find_partial_board(img, board, refine) if use_xcorners else None
    if partial is not None and partial.found and (not _spans_board(partial.ij, board) or _hidden_block(partial.ij)):
        return partial              # rows, columns or a block of corners out of view or hidden: no finder sees them
    if defer_sb:
        final, why = _whole_board(img, refine, board, use_classic=False)
        if final is not None:
            return final
        reasons.append(why)
    if partial is not None:
        if partial.found:
            return partial
        reasons.append(partial.reason)
    return ChessboardFind(None, None, reason="; ".join(r for r in reasons if r) or "board not found")


def _whole_board(img, refine, board, **finders) -> tuple[ChessboardFind | None, str]:
    """OpenCV's whole-board detections (:func:`whole_board_detections` with ``finders``, in order), refined and
    checked: the first that passes (or its rejection as part of a larger board, which ends the search), else None and
    why ("" when no finder returned a board). A finder's grid that fails the checks does not stop the next finder:
    on a sub-board spec findChessboardCornersSB returns scrambled grids that change from call to call."""
    reasons = []
    for uv, method in whole_board_detections(img, board, **finders):
        outside = _corners_outside(uv, img.shape)
        if outside:
            reasons.append(f"{method}: {outside}")
            continue
        found = _refined_and_checked(refine, uv, grid_positions(board), True, method, board, prune=False)
        if not found.found:
            reasons.append(f"{method}: {found.reason}")
            continue
        larger = _part_of_larger_board(refine, found.uv, found.ij, board)
        return (ChessboardFind(None, None, reason=larger) if larger else found), ""
    return None, "; ".join(reasons)


def _hidden_block(ij: np.ndarray) -> bool:
    """A 2 x 2 block of grid positions inside the extent of ``ij`` (N, 2) has no corner (a marker or an occluder over
    them: the X-junction detector misses single blurred corners, not blocks of four neighbours)."""
    ij = np.asarray(ij) - np.asarray(ij).min(axis=0)
    empty = np.ones(ij.max(axis=0) + 1, bool)
    empty[ij[:, 0], ij[:, 1]] = False
    return bool((empty[:-1, :-1] & empty[1:, :-1] & empty[:-1, 1:] & empty[1:, 1:]).any())


def _spans_board(ij: np.ndarray, board) -> bool:
    """The grid positions ``ij`` (N, 2) reach across the board's whole extent (cols x rows, either way round)."""
    span = np.ptp(np.asarray(ij), axis=0) + 1
    return sorted(int(x) for x in span) == sorted((board.cols, board.rows))


def _corners_outside(uv: np.ndarray, shape) -> str:
    """Why a detector's corners ``uv`` (N, 2) px cannot be the board's image in an image of ``shape`` (H, W): some lie
    outside the image (findChessboardCornersSB returns such scrambled grids on a wrong spec); "" when all are in."""
    h, w = shape[:2]
    out = ~(np.all(np.isfinite(uv), axis=1) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5)
            & (uv[:, 1] <= h - 0.5))
    if not out.any():
        return ""
    k = int(np.argmax(out))
    return (f"{int(out.sum())} of {len(uv)} corners outside the {w}x{h} image (e.g. at ({uv[k, 0]:.0f}, "
            f"{uv[k, 1]:.0f}) px): a scrambled grid")


def find_whole_board(img: np.ndarray, board, use_sb: bool = True, sector_first: bool = False,
                     use_classic: bool = True):
    """(uv (N, 2), detector name) of the first of OpenCV's finders that returns a board (see
    :func:`whole_board_detections`), or None."""
    return next(whole_board_detections(img, board, use_sb, sector_first, use_classic), None)


def whole_board_detections(img: np.ndarray, board, use_sb: bool = True, sector_first: bool = False,
                           use_classic: bool = True):
    """(uv (N, 2), detector name) from each of OpenCV's finders that returns a board, run lazily in order: the classic
    one first, or the sector-based one first with ``sector_first``; ``use_sb`` / ``use_classic`` False skip one."""
    finders = []
    if use_classic:
        finders.append(("findChessboardCorners", lambda: cv2.findChessboardCorners(img, board.pattern_size,
                                                                                    flags=CLASSIC_FLAGS)))
    if use_sb:
        sector = ("findChessboardCornersSB", lambda: cv2.findChessboardCornersSB(img, board.pattern_size,
                                                                                  flags=SB_FLAGS))
        finders.insert(0 if sector_first else 1, sector)
    for name, finder in finders:
        ok, c = finder()
        if ok and c is not None and len(c) == board.n_points:
            yield c.reshape(-1, 2).astype(np.float64), name


def find_partial_board(img: np.ndarray, board, refine: np.ndarray | None = None) -> ChessboardFind:
    """The corners a view has, from X-junctions (see the module docstring)."""
    refine = img if refine is None else refine
    candidates = xcorners.x_corner_candidates(img)
    grid = xcorners.grow_grid(img, candidates, max_extent=board.pattern_size)
    if grid is None:
        return ChessboardFind(None, None, reason="board not found")
    if grid.reason:
        return ChessboardFind(None, None, reason=grid.reason)
    ij = _orient_to_board(grid.ij, board)
    method = "x-junctions"
    absolute = False
    if getattr(board, "centre_marker", ""):
        fixed = marker_positions(img, grid.uv, ij, board)
        if fixed is not None:
            ij, absolute, method = fixed, True, "x-junctions + marker"
    return _refined_and_checked(refine, grid.uv, ij, absolute, method, board, prune=True)


def grid_positions(board) -> np.ndarray:
    """(cols * rows, 2) int (column, row) of the board's corners in OpenCV's order."""
    k = np.arange(board.cols * board.rows)
    return np.column_stack([k % board.cols, k // board.cols])


def _orient_to_board(ij: np.ndarray, board) -> np.ndarray:
    """Grid coordinates with the longer extent along the board's longer side (a label consistent within the view),
    origin at 0."""
    ij = ij - ij.min(axis=0)
    span = ij.max(axis=0) + 1
    fits = span[0] <= board.cols and span[1] <= board.rows
    if not fits:
        ij = ij[:, ::-1]
    return ij


def _refined_and_checked(refine_img, uv, ij, absolute, method, board, prune: bool) -> ChessboardFind:
    ref = refine_corners(refine_img, uv, ij, detector_label=method)
    uv_r, ij_r = ref.uv, np.asarray(ij)
    bad = misplaced_corners(uv_r, ij_r)
    if bad.any():
        if not prune or bad.mean() > MAX_PRUNED_FRACTION:
            res, _ = smooth_fit_residuals(uv_r, ij_r)
            worst = float(np.linalg.norm(res, axis=1).max())
            return ChessboardFind(None, None, reason=f"{int(bad.sum())} of {len(uv_r)} corners off the board's image "
                                                      f"by up to {worst:.1f} px (misplaced corners)")
        uv_r, ij_r = uv_r[~bad], ij_r[~bad]
        if len(uv_r) < xcorners.MIN_GRID_CORNERS:
            return ChessboardFind(None, None, reason="too few corners left after removing misplaced ones")
    problem = grid_problem(uv_r, ij_r)
    if problem:
        return ChessboardFind(None, None, reason=problem)
    fit = smooth_fit_residuals(uv_r, ij_r)
    rms = float(np.sqrt((fit[0] ** 2).sum() / max(fit[1], 1)))
    limit = smooth_fit_limit_px(uv_r, ij_r)
    if rms > limit:
        return ChessboardFind(None, None, reason=f"the corners fit a smooth board image only to {rms:.1f} px RMS "
                                                  f"(limit {limit:.1f} px): a scrambled grid")
    return ChessboardFind(uv_r, ij_r, absolute, method, ref.method, rms)


def median_square_px(uv: np.ndarray, ij: np.ndarray) -> float:
    """Median distance, px, between grid neighbours (one square side) of labelled corners ``uv`` (N, 2) at integer
    grid positions ``ij`` (N, 2); NaN when no two corners are neighbours."""
    index = {(int(a), int(b)): k for k, (a, b) in enumerate(np.rint(np.asarray(ij, float)).astype(int))}
    sides = [np.hypot(*(uv[index[(a + da, b + db)]] - uv[k])) for (a, b), k in index.items()
             for da, db in ((1, 0), (0, 1)) if (a + da, b + db) in index]
    return float(np.median(sides)) if sides else float("nan")


def smooth_fit_limit_px(uv: np.ndarray, ij: np.ndarray) -> float:
    """The largest RMS, px, of a board's corners about its smooth image (MAX_SMOOTH_FIT_RMS_PX or
    MAX_SMOOTH_FIT_SQUARES of a square, whichever is larger)."""
    side = median_square_px(uv, ij)
    return max(MAX_SMOOTH_FIT_RMS_PX, MAX_SMOOTH_FIT_SQUARES * side) if np.isfinite(side) else MAX_SMOOTH_FIT_RMS_PX


def misplaced_corners(uv: np.ndarray, ij: np.ndarray) -> np.ndarray:
    """(N,) bool: corners off the board's smooth image by more than MISPLACED_CORNER_PX and MISPLACED_CORNER_SIGMAS
    robust standard deviations."""
    res, _ = smooth_fit_residuals(uv, ij)
    r = np.linalg.norm(res, axis=1)
    sigma = 1.4826 * float(np.median(r)) / 1.18        # median of a 2D Rayleigh radius is 1.18 sigma
    return r > max(MISPLACED_CORNER_PX, MISPLACED_CORNER_SIGMAS * sigma)


def grid_problem(uv: np.ndarray, ij: np.ndarray) -> str:
    """Why the labelled corners cannot be a planar board's image, or "" when they can (see the module docstring).

    uv : (N, 2) px; ij : (N, 2) integer grid positions (unique)
    """
    uv = np.asarray(uv, float)
    ij = np.asarray(ij, int)
    ij0 = ij - ij.min(axis=0)
    n_i, n_j = ij0.max(axis=0) + 1
    grid = np.full((n_j, n_i, 2), np.nan)                 # grid[j, i] = pixel of corner (i, j), NaN where absent
    grid[ij0[:, 1], ij0[:, 0]] = uv
    if np.isfinite(grid[..., 0]).sum() != len(uv):
        return "two corners share one board position"
    # cells: corners (i, j), (i+1, j), (i+1, j+1), (i, j+1) in order; cross products of consecutive edges
    quad = np.stack([grid[:-1, :-1], grid[:-1, 1:], grid[1:, 1:], grid[1:, :-1]], axis=2)      # (J-1, I-1, 4, 2)
    e = np.roll(quad, -1, axis=2) - quad
    e_next = np.roll(e, -1, axis=2)
    cross = e[..., 0] * e_next[..., 1] - e[..., 1] * e_next[..., 0]                          # (J-1, I-1, 4)
    whole = np.all(np.isfinite(cross), axis=2)
    if whole.any():
        c = cross[whole]
        convex = np.all(c > 0, axis=1) | np.all(c < 0, axis=1)
        if not convex.all():
            return f"{int((~convex).sum())} cells of the grid are not convex quadrilaterals (corners out of order)"
        signs = np.sign(c[:, 0])
        n_minor = int(min((signs > 0).sum(), (signs < 0).sum()))
        if n_minor:
            return f"{n_minor} of {len(signs)} cells are mirrored against the others (corners out of order)"
    if len(uv) < 3:
        return ""
    res, _ = smooth_fit_residuals(uv, ij)
    sigma = 1.4826 * float(np.median(np.linalg.norm(res, axis=1))) / 1.18    # corner noise per coordinate, px
    worst, worst_ratio = 0.0, 1.0
    for d in (np.linalg.norm(np.diff(grid, axis=1), axis=2), np.linalg.norm(np.diff(grid, axis=0), axis=2).T):
        d1, d2 = d[:, :-1], d[:, 1:]                     # consecutive spacings along rows (then columns)
        ok = np.isfinite(d1) & np.isfinite(d2)
        if not ok.any():
            continue
        d1, d2 = d1[ok], d2[ok]
        if np.any(np.minimum(d1, d2) <= 0):
            return "two corners coincide"
        # the difference of two spacings has noise 2 sigma: allow 4 of those beside the smooth change
        excess = np.abs(d2 - d1) - SPACING_STEP_LIMIT * np.minimum(d1, d2) - 8.0 * sigma
        k = int(np.argmax(excess))
        if excess[k] > worst:
            worst, worst_ratio = float(excess[k]), float(max(d1[k], d2[k]) / min(d1[k], d2[k]))
    if worst > 0:
        return (f"corner spacing jumps by {100 * (worst_ratio - 1):.0f} % between neighbouring squares "
                "(a skipped or repeated row or column)")
    return ""


def _part_of_larger_board(img, uv, ij, board) -> str:
    """A reason when X-junctions continue the grid beyond one of its sides (the spec counts fewer corners than the
    board has), else "". Each side's positions one step outside are predicted by a homography of the side's two
    outer rows (or columns) and tested as X-junctions of the grid's squares (all sides in one batch)."""
    cols, rows = board.cols, board.rows
    h, w = img.shape
    sides = {"left": (0, 0, -1), "right": (0, cols - 1, cols), "top": (1, 0, -1), "bottom": (1, rows - 1, rows)}
    tests = []                                                  # (side, grid positions, pixels, homography)
    for name, (axis, edge, outside) in sides.items():
        inner = np.abs(ij[:, axis] - edge) <= 1               # the side's two outer rows / columns
        if inner.sum() < 4:
            continue
        H, _ = cv2.findHomography(ij[inner].astype(np.float64), uv[inner], 0)
        if H is None:
            continue
        along = np.arange(rows if axis == 0 else cols)
        q = np.column_stack([np.full(len(along), outside), along]) if axis == 0 else \
            np.column_stack([along, np.full(len(along), outside)])
        p = xcorners._apply_h(H, q.astype(float))
        inside = np.all(np.isfinite(p), axis=1) & (p[:, 0] >= 0) & (p[:, 0] <= w - 1) & (p[:, 1] >= 0) & \
            (p[:, 1] <= h - 1)
        tests.append((name, q[inside].astype(float), p[inside], H))
    if not any(len(q) for _, q, _, _ in tests):
        return ""
    hits = xcorners.x_at_grid_scale_batch(img, np.concatenate([p for _, _, p, _ in tests]),
                                          np.concatenate([q for _, q, _, _ in tests]),
                                          np.concatenate([np.repeat(H[None], len(q), axis=0)
                                                          for _, q, _, H in tests]))
    start = 0
    for name, q, _, _ in tests:
        tested, n_hits = len(q), int(hits[start:start + len(q)].sum())
        start += len(q)
        if tested >= 2 and n_hits >= OUTSIDE_X_FRACTION * tested:
            return (f"the board continues beyond the {cols}x{rows} corners found ({n_hits} of {tested} positions "
                    f"past its {name} side are corners too): the spec counts fewer inner corners than the board has")
    return ""


def marker_positions(img, uv, ij, board):
    """Board positions of grid corners ``ij`` (consistent within the view) fixed by the ArUco marker printed over
    the board's centre (its centre on the board's centre, its x axis along the board's columns); None when no
    marker is found or it does not sit on the grid as expected."""
    aruco = cv2.aruco
    dictionary = aruco.getPredefinedDictionary(getattr(aruco, board.centre_marker))
    corners, ids, _ = aruco.ArucoDetector(dictionary, aruco.DetectorParameters()).detectMarkers(img)
    if ids is None or len(ids) == 0:
        return None
    m = np.asarray(corners[0], float).reshape(4, 2)
    H, _ = cv2.findHomography(uv, ij.astype(np.float64), 0)          # pixels -> grid
    if H is None:
        return None
    m_grid = xcorners._apply_h(H, m)
    centre = m_grid.mean(axis=0)
    ax = (m_grid[1] - m_grid[0]) + (m_grid[2] - m_grid[3])
    ay = (m_grid[3] - m_grid[0]) + (m_grid[2] - m_grid[1])
    A = np.array([np.round(ax / np.linalg.norm(ax)), np.round(ay / np.linalg.norm(ay))])   # grid -> board axes
    if abs(round(np.linalg.det(A))) != 1 or np.abs(np.abs(A).sum(axis=1) - 1).max() > 0:
        return None
    board_centre = np.array([(board.cols - 1) / 2, (board.rows - 1) / 2])
    offset = board_centre - A @ centre
    if np.abs(offset - np.round(offset)).max() > 0.3:
        return None
    out = (ij @ A.T + np.round(offset)).astype(int)
    if out.min() < 0 or np.any(out.max(axis=0) > [board.cols - 1, board.rows - 1]):
        return None
    return out
