"""Chessboard corners as X-junctions, and the board grid grown from them: boards OpenCV's finders miss.

OpenCV's finders need the whole board in view. Real views are often partial: the board cut by the image border, a
fiducial marker printed over the centre corners, a hand or a reflection over part of it, a steep inclination that
merges the far squares. This module finds the corners a view has and labels them consistently, the way the
iterative detectors for coded infrared targets and libcbdetect (Geiger et al., ICRA 2012) do:

1. :func:`x_corner_candidates` -- saddle points of the image: the scale-normalised Hessian determinant
   ``-sigma^4 det(H)`` at three smoothing scales (an X-junction is a saddle, an edge has one zero curvature, a blob
   two of one sign), local maxima above a noise floor; each is kept when a ring around it crosses exactly four
   edges lying on two lines through it (the two edge directions are kept with it).
2. :func:`grow_grid` -- from the strongest candidate whose four edge neighbours are found along its edge
   directions (a 3 x 3 seed), the grid grows one position at a time: a homography fitted to the grid's nearest
   labelled corners (a local plane-to-image map: perspective exactly, lens distortion to first order over a few
   squares) predicts the next position; the nearest candidate there is taken when it is within a third of the local
   square and the four squares around it alternate with the parity of its grid position (sampled at the predicted
   square centres). Positions without a candidate (hidden under a marker or an occluder) stay empty, and the grid
   grows past them from the other sides.

Labels are grid coordinates ``(i, j)`` consistent within the view (origin and direction arbitrary), which is what
intrinsics need: each view has its own board pose. :func:`lasercal.image.chessboard.find_chessboard` turns them into
board coordinates and, when the board carries an ArUco marker, fixes the origin from it.

Pixels are OpenCV's (the centre of the top-left pixel is (0, 0)).
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

HESSIAN_SCALES_PX = (1.0, 2.0, 3.5, 6.0)
"""Smoothing scales of the saddle response: corners sharp to blurred by ~6 px (4x upscaled thermal video), squares
from ~8 px (the smallest ring below must fit inside them) up."""

NOISE_RESPONSE_GAIN = 1.1
"""Standard deviation of the saddle response of unit white noise, times s^2 (measured, see x_corner_candidates)."""

RESPONSE_NOISE_MULTIPLE = 8.0
"""A saddle response must exceed this many standard deviations of the response of the image noise alone."""

RING_SAMPLES = 48
RING_RADIUS_SCALES = 2.0
"""The verification ring's radius, in smoothing scales: outside the blurred core, inside the four squares."""

LINE_ANGLE_TOL_RAD = np.radians(25.0)
"""Opposite edge crossings of the ring must be pi apart within this: the two edges are lines through the corner
(off-centre seeds and perspective bend the crossings by a few degrees)."""

NEIGHBOUR_CONE_RAD = np.radians(18.0)
"""A seed's edge neighbour lies within this angle of the seed's edge direction."""

DIRECTION_MATCH_RAD = np.radians(22.0)
"""Edge directions of neighbouring corners agree within this (perspective turns them slowly across a board)."""

ACCEPT_RADIUS_SQUARES = 0.33
"""A candidate is taken for a predicted grid position when it lies within this fraction of the local square."""

GRID_RING_SQUARES = 0.3
"""Radius of the grid-scale verification ring, in local squares: inside the four squares around a corner even at
70 deg inclination, outside its blurred core."""

EDGE_PHASE_TOL_RAD = np.radians(20.0)
"""... its sign changes lie within this board angle of the four edge directions."""

OPPOSITE_QUADRANT_TOL = 0.4
"""... and its opposite quadrants differ by at most this fraction of the contrast between the two diagonals
(unevenly heated squares of a real LWIR board differ by ~0.2)."""

MIN_RING_RADIUS_PX = 1.5
"""A ring (ellipse) narrower than this in the image cannot be sampled outside the blurred core of the corner."""

PARITY_MIN_FRACTION = 0.35
"""The four squares around an accepted corner alternate with at least this fraction of the grid's median contrast."""

MIN_GRID_CORNERS = 9
"""Fewer corners than a 3 x 3 block do not determine a view's board pose with the intrinsics."""


@dataclass(frozen=True)
class XCorner:
    """A saddle point of the image.

    uv : (2,) px (integer-pixel peak refined by a quadratic fit of the response)
    edge_angles_rad : (2,) directions of the two edges through it, in [0, pi)
    strength : scale-normalised saddle response (image units squared)
    scale_px : smoothing scale it was found at
    """

    uv: np.ndarray
    edge_angles_rad: np.ndarray
    strength: float
    scale_px: float


@dataclass(frozen=True)
class GrownGrid:
    """Corners labelled by grid coordinates.

    uv : (N, 2) float64 px
    ij : (N, 2) int grid coordinates (i along the first edge direction of the seed), origin at the minimum
    contrast : median alternation of the squares around the corners, image units (sign removed)
    reason : "" when the grid is usable, else why not (e.g. it has more corners than the board)
    """

    uv: np.ndarray
    ij: np.ndarray
    contrast: float
    reason: str = ""


# --- candidates --------------------------------------------------------------------------------------------------


def x_corner_candidates(gray: np.ndarray, scales_px=HESSIAN_SCALES_PX, max_candidates: int = 1500,
                        noise: float | None = None) -> list[XCorner]:
    """Saddle points of ``gray`` ((H, W) uint8 / uint16 / float), strongest first; see the module docstring."""
    f = np.asarray(gray, dtype=np.float32)
    if f.ndim != 2:
        raise ValueError(f"{f.shape=} but expected (H, W)")
    noise = float(noise) if noise is not None else _noise(f)
    found: list[tuple[float, int, int, float]] = []
    smoothed = {}
    for s in scales_px:
        g = cv2.GaussianBlur(f, (0, 0), s)
        smoothed[s] = g
        gxx = cv2.Sobel(g, cv2.CV_32F, 2, 0, ksize=3)
        gyy = cv2.Sobel(g, cv2.CV_32F, 0, 2, ksize=3)
        gxy = cv2.Sobel(g, cv2.CV_32F, 1, 1, ksize=3) / 4.0
        resp = -(gxx * gyy - gxy * gxy) * s ** 4
        # white noise alone gives a response of standard deviation ~ noise^2 / s^2 (measured: 0.74, 0.98, 1.08
        # noise^2 / s^2 at s = 1.5, 3, 6 px for these Sobel kernels)
        noise_resp = NOISE_RESPONSE_GAIN * noise ** 2 / s ** 2
        win = 2 * int(np.ceil(s)) + 1
        peak = (resp >= cv2.dilate(resp, np.ones((win, win), np.uint8))) & (resp > RESPONSE_NOISE_MULTIPLE *
                                                                            noise_resp)
        ys, xs = np.nonzero(peak)
        found += [(float(resp[y, x]), int(x), int(y), s) for y, x in zip(ys, xs)]
        smoothed[(s, "resp")] = resp
    if not found:
        return []
    H, W = f.shape
    img8 = f if f.dtype == np.uint8 else None
    if np.asarray(gray).dtype == np.uint8:
        img8 = np.asarray(gray)
    else:
        lo, hi = float(f.min()), float(f.max())
        img8 = np.clip((f - lo) * (255.0 / max(hi - lo, 1e-6)), 0, 255).astype(np.uint8)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.05)
    cands: list[tuple[float, np.ndarray, float, np.ndarray]] = []
    for s in scales_px:
        peaks = sorted((c for c in found if c[3] == s), reverse=True)[:4 * max_candidates]
        if not peaks:
            continue
        # Hessian peaks of skewed junctions (steep views) lie pixels off the junction: re-centre them on it by
        # cornerSubPix (gradients orthogonal to the point's direction) before the ring test
        pts = np.array([[x, y] for _, x, y, _ in peaks], np.float32).reshape(-1, 1, 2)
        win = max(2, int(round(2 * s)))
        inside = ((pts[:, 0, 0] > win + 1) & (pts[:, 0, 0] < W - win - 2) & (pts[:, 0, 1] > win + 1) &
                  (pts[:, 0, 1] < H - win - 2))
        if inside.any():
            pts[inside] = cv2.cornerSubPix(img8, np.ascontiguousarray(pts[inside]), (win, win), (-1, -1), criteria)
        pts = pts.reshape(-1, 2).astype(np.float64)
        r = RING_RADIUS_SCALES * s + 1.0
        ok_pos = (pts[:, 0] >= r) & (pts[:, 0] <= W - 1 - r) & (pts[:, 1] >= r) & (pts[:, 1] <= H - 1 - r)
        ok_pos &= np.hypot(pts[:, 0] - [p[1] for p in peaks], pts[:, 1] - [p[2] for p in peaks]) <= 2 * r
        idx = np.nonzero(ok_pos)[0]
        angles = ring_edge_angles_batch(smoothed[s], pts[idx], r, noise)
        for k, a in zip(idx, angles):
            if a is not None:
                cands.append((peaks[k][0], pts[k], s, a))
    cands.sort(key=lambda c: -c[0])
    out: list[XCorner] = []
    cells: dict = {}
    for strength, uv, s, a in cands:
        cell = (int(uv[0]) // 8, int(uv[1]) // 8)
        near = [out[k].uv for dx in (-1, 0, 1) for dy in (-1, 0, 1) for k in cells.get((cell[0] + dx, cell[1] + dy),
                                                                                          ())]
        if near and min(np.hypot(*(q - uv)) for q in near) < max(2.0, s):
            continue                        # the same junction at another scale, or two peaks on one junction
        cells.setdefault(cell, []).append(len(out))
        out.append(XCorner(uv, a, strength, s))
        if len(out) >= max_candidates:
            break
    return out


def ring_edge_angles(img: np.ndarray, uv, radius_px: float, noise: float = 0.0) -> np.ndarray | None:
    """(2,) directions in [0, pi) of the two edges through ``uv``, from a ring of radius ``radius_px`` that must
    cross exactly four edges lying on two lines through the point (an X-junction); None otherwise."""
    return ring_edge_angles_batch(img, np.asarray(uv, float).reshape(1, 2), radius_px, noise)[0]


def ring_edge_angles_batch(img: np.ndarray, uv: np.ndarray, radius_px: float, noise: float = 0.0) -> list:
    """:func:`ring_edge_angles` for (N, 2) points at once."""
    t = np.arange(RING_SAMPLES) * (2 * np.pi / RING_SAMPLES)
    mx = (uv[:, 0:1] + radius_px * np.cos(t)[None, :]).astype(np.float32)
    my = (uv[:, 1:2] + radius_px * np.sin(t)[None, :]).astype(np.float32)
    rings = cv2.remap(np.asarray(img, np.float32), mx, my, cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    # the level between the two colours (a median would sit on the wider colour of a skewed junction)
    ordered = np.sort(rings, axis=1)
    k10, k90 = int(0.1 * RING_SAMPLES), int(0.9 * RING_SAMPLES)
    rings -= (0.5 * (ordered[:, k10] + ordered[:, k90]))[:, None]
    c1 = np.abs(rings @ np.exp(-1j * t))
    c2 = np.abs(rings @ np.exp(-2j * t))
    ok = (c2 > 1.5 * c1) & (c2 > 4.0 * noise * np.sqrt(RING_SAMPLES))
    sign = np.where(rings >= 0, 1, -1)
    change = sign != np.roll(sign, -1, axis=1)
    ok &= change.sum(axis=1) == 4
    out: list = [None] * len(uv)
    step = 2 * np.pi / RING_SAMPLES
    for n in np.nonzero(ok)[0]:
        ring = rings[n]
        k = np.nonzero(change[n])[0]
        k1 = (k + 1) % RING_SAMPLES
        a = np.sort((t[k] + ring[k] / (ring[k] - ring[k1]) * step) % (2 * np.pi))
        d13 = _wrap(a[2] - a[0] - np.pi)
        d24 = _wrap(a[3] - a[1] - np.pi)
        if abs(d13) > LINE_ANGLE_TOL_RAD or abs(d24) > LINE_ANGLE_TOL_RAD:
            continue
        e1 = (a[0] + d13 / 2) % np.pi
        e2 = (a[1] + d24 / 2) % np.pi
        if _line_angle(e1, e2) < np.radians(20.0):     # both crossing pairs on one line: not a junction
            continue
        out[n] = np.array([e1, e2])
    return out


# --- grid ----------------------------------------------------------------------------------------------------------


def grow_grid(image: np.ndarray, corners: list[XCorner], max_extent: tuple[int, int] | None = None,
              max_seeds: int = 12) -> GrownGrid | None:
    """The largest consistent grid grown from ``corners`` (see the module docstring), or None.

    image : the image the candidates came from (for the square-parity test)
    max_extent : (cols, rows) of the board's inner corners: a grid wider than the board in both orientations is
        returned with ``reason`` set (wrong board spec or a grid that jumped rows)
    max_seeds : seeds tried (strongest first) when the first grid does not cover most candidates
    """
    if len(corners) < MIN_GRID_CORNERS:
        return None
    img = cv2.GaussianBlur(np.asarray(image, np.float32), (0, 0), 1.0)
    uv = np.array([c.uv for c in corners])
    tree = cKDTree(uv)
    best: dict | None = None
    used_as_seed = 0
    for k in range(len(corners)):
        if used_as_seed >= max_seeds:
            break
        if best is not None and k in best["members"]:
            continue
        seed = _seed(k, corners, uv, tree)
        if seed is None:
            continue
        used_as_seed += 1
        grid = _grow(seed, corners, uv, tree, img)
        if grid is not None and (best is None or len(grid["members"]) > len(best["members"])):
            best = grid
            if len(best["members"]) >= 0.8 * len(corners):
                break
    if best is None or len(best["members"]) < MIN_GRID_CORNERS:
        return None
    ij = np.array(list(best["labels"].keys()), dtype=int)
    idx = np.array(list(best["labels"].values()), dtype=int)
    ij = ij - ij.min(axis=0)
    span = ij.max(axis=0) + 1
    reason = ""
    if max_extent is not None:
        cols, rows = max_extent
        if not ((span[0] <= cols and span[1] <= rows) or (span[0] <= rows and span[1] <= cols)):
            reason = (f"a grid of {span[0]}x{span[1]} corners was found, more than the board's {cols}x{rows} "
                      f"inner corners")
    if len(np.unique(ij[:, 0])) < 3 or len(np.unique(ij[:, 1])) < 3:
        reason = reason or f"the corners found span {span[0]}x{span[1]} positions (need 3 rows and 3 columns)"
    return GrownGrid(uv[idx].astype(np.float64), ij, float(best["contrast"]), reason)


def _seed(k: int, corners, uv, tree):
    """A 3 x 3 seed around candidate k: {(i, j): candidate} with (i, j) in {-1, 0, 1}^2, or None."""
    c = corners[k]
    dirs = [np.array([np.cos(a), np.sin(a)]) for a in c.edge_angles_rad]
    near_d, near_i = tree.query(uv[k], k=min(len(uv), 30))
    labels = {(0, 0): k}
    steps = []
    for axis, d in enumerate(dirs):
        found = []
        for sgn in (1, -1):
            best = None
            for dist, j in zip(np.atleast_1d(near_d), np.atleast_1d(near_i)):
                if j == k or dist < 2.0 or not np.isfinite(dist):
                    continue
                v = (uv[j] - uv[k]) / dist
                if np.arccos(np.clip(sgn * v @ d, -1, 1)) > NEIGHBOUR_CONE_RAD:
                    continue
                if not _directions_match(corners[j].edge_angles_rad, c.edge_angles_rad):
                    continue
                best = (dist, j)
                break                                   # nearest first
            if best is None:
                return None
            found.append(best)
        (d_plus, j_plus), (d_minus, j_minus) = found
        if max(d_plus, d_minus) > 1.6 * min(d_plus, d_minus):
            return None
        e = (1, 0) if axis == 0 else (0, 1)
        labels[e] = j_plus
        labels[(-e[0], -e[1])] = j_minus
        steps.append(0.5 * (d_plus + d_minus))
    # diagonals: predicted by the parallelogram rule, the nearest candidate within the tolerance
    for di in (-1, 1):
        for dj in (-1, 1):
            p = uv[labels[(di, 0)]] + uv[labels[(0, dj)]] - uv[k]
            dist, j = tree.query(p)
            if dist < ACCEPT_RADIUS_SQUARES * min(steps) and j not in labels.values():
                labels[(di, dj)] = int(j)
    if len(labels) < 7:
        return None
    return labels


def _grow(labels: dict, corners, uv, tree, img) -> dict | None:
    labels = dict(labels)
    H_all = _homography(labels, uv)
    if H_all is None:
        return None
    for q, k in list(labels.items()):
        pred = _predict(q, labels, uv, min_points=5)
        if pred is None or not _x_at_grid_scale(img, uv[k], q, pred[3]):
            if q == (0, 0):
                return None
            del labels[q]
    if len(labels) < 6:
        return None
    sign, contrast = _parity_sign(labels, uv, img)
    if sign == 0:
        return None
    members = set(labels.values())
    for reach in (1, 2, 3, 1):      # across gaps of up to two hidden corners (an occluder, a marker)
        # a position is (re)tried when it is new to the frontier or a corner was added near it since its last try
        heap = [(-_support(q, labels, reach), k, q) for k, q in enumerate(_frontier(labels, reach))]
        heapq.heapify(heap)
        queued = {q for _, _, q in heap}
        count = len(heap)
        while heap:
            _, _, q = heapq.heappop(heap)       # best supported first (support as counted when queued)
            queued.discard(q)
            if q in labels:
                continue
            pred = _predict(q, labels, uv, radius=max(2, reach + 1), min_points=6 if reach < 3 else 9)
            if pred is None:
                continue
            p, square_px, dirs, H = pred
            dist, j = tree.query(p)
            j = int(j)
            if dist > ACCEPT_RADIUS_SQUARES * square_px or j in members:
                continue
            if not _directions_match(corners[j].edge_angles_rad, dirs):
                continue
            if not _x_at_grid_scale(img, uv[j], q, H):
                continue
            s = _square_alternation(q, labels, uv, img, uv[j], H)
            if s is None or np.sign(s) != sign * (-1) ** (q[0] + q[1]) or abs(s) < PARITY_MIN_FRACTION * contrast:
                continue
            labels[q] = j
            members.add(j)
            for di in range(-reach, reach + 1):
                for dj in range(-reach, reach + 1):
                    n = (q[0] + di, q[1] + dj)
                    if n not in labels and n not in queued:
                        count += 1
                        heapq.heappush(heap, (-_support(n, labels, reach), count, n))
                        queued.add(n)
    return {"labels": labels, "members": members, "contrast": contrast}


def _x_at_grid_scale(img, p, q, H, offset=None) -> bool:
    """The point p is an X-junction of the grid's squares at grid position q: on a circle of GRID_RING_SQUARES
    squares around q on the board (an ellipse in the image, through the local homography H, shifted onto p; ``img``
    and ``p`` may be a crop, H maps grid to full-image pixels: only the ring's shape is taken from it) the image
    changes sign exactly at the four edge directions, within EDGE_PHASE_TOL_RAD, and opposite quadrants are alike
    (a corner beside a marker's quiet zone, an occluder or the board's edge has one or two squares cut, and fails)."""
    return bool(x_at_grid_scale_batch(img, np.asarray(p, float).reshape(1, 2), np.asarray(q, float).reshape(1, 2),
                                      H)[0])


def x_at_grid_scale_batch(img, P: np.ndarray, Q: np.ndarray, H) -> np.ndarray:
    """:func:`_x_at_grid_scale` for points P (n, 2) at grid positions Q (n, 2) under one homography H (3, 3), or one
    per point (n, 3, 3): (n,) bool."""
    t = np.arange(RING_SAMPLES) * (2 * np.pi / RING_SAMPLES) + np.pi / RING_SAMPLES
    circle = GRID_RING_SQUARES * np.column_stack([np.cos(t), np.sin(t)])
    n = len(P)
    ring_ij = Q[:, None, :] + circle[None, :, :]                                  # (n, RING_SAMPLES, 2)
    H = np.asarray(H, float)
    if H.ndim == 2:
        centre = _apply_h(H, Q)
        ring = _apply_h(H, ring_ij.reshape(-1, 2)).reshape(n, RING_SAMPLES, 2)
    else:
        centre = _apply_h_each(H, Q[:, None, :])[:, 0]
        ring = _apply_h_each(H, ring_ij)
    pts = ring - centre[:, None, :] + P[:, None, :]
    h, w = img.shape
    ok = np.all(np.isfinite(pts), axis=(1, 2))
    ok &= (pts[..., 0].min(axis=1) >= 0) & (pts[..., 0].max(axis=1) <= w - 1)
    ok &= (pts[..., 1].min(axis=1) >= 0) & (pts[..., 1].max(axis=1) <= h - 1)
    ok &= np.linalg.norm(pts - P[:, None, :], axis=2).min(axis=1) >= MIN_RING_RADIUS_PX
    if not ok.any():
        return ok
    safe = np.where(ok[:, None, None], pts, 0.0).astype(np.float32)
    rings = cv2.remap(np.asarray(img, np.float32), np.ascontiguousarray(safe[..., 0]),
                      np.ascontiguousarray(safe[..., 1]), cv2.INTER_LINEAR).astype(np.float64)
    ordered = np.sort(rings, axis=1)                            # the 10th and 90th percentiles of each ring
    k10, k90 = int(0.1 * RING_SAMPLES), int(0.9 * RING_SAMPLES)
    rings -= (0.5 * (ordered[:, k10] + ordered[:, k90]))[:, None]
    sign = np.where(rings >= 0, 1, -1)
    change = sign != np.roll(sign, -1, axis=1)
    ok &= change.sum(axis=1) == 4
    crossing_t = (t + np.pi / RING_SAMPLES) % (2 * np.pi)
    phase = np.abs(_wrap(4 * crossing_t) / 4)                  # distance to the nearest multiple of pi/2
    ok &= ~np.any(change & (phase > EDGE_PHASE_TOL_RAD)[None, :], axis=1)
    # opposite quadrants alike: a T-junction (a square's corner on the board's edge, a marker's quiet zone) has
    # two quadrants of one other level and fails this where its crossings may pass
    quadrant = (t // (np.pi / 2)).astype(int) % 4
    inner = np.abs(_wrap(4 * t) / 4) > EDGE_PHASE_TOL_RAD
    m = np.stack([rings[:, (quadrant == k) & inner].mean(axis=1) for k in range(4)], axis=1)
    contrast = np.abs((m[:, 0] + m[:, 2]) - (m[:, 1] + m[:, 3])) / 2
    ok &= (contrast > 0) & (np.maximum(np.abs(m[:, 0] - m[:, 2]), np.abs(m[:, 1] - m[:, 3]))
                            <= OPPOSITE_QUADRANT_TOL * contrast)
    return ok


def _support(q, labels: dict, reach: int) -> int:
    """Labelled corners within ``reach`` of grid position q."""
    return sum((q[0] + di, q[1] + dj) in labels for di in range(-reach, reach + 1) for dj in range(-reach, reach + 1))


def _frontier(labels: dict, reach: int) -> list:
    """Unlabelled grid positions within ``reach`` of a labelled one, most labelled neighbours first."""
    counts: dict = {}
    for (i, j) in labels:
        for di in range(-reach, reach + 1):
            for dj in range(-reach, reach + 1):
                q = (i + di, j + dj)
                if q not in labels:
                    counts[q] = counts.get(q, 0) + 1
    return sorted(counts, key=lambda q: -counts[q])


def _predict(q, labels: dict, uv, radius: int = 2, min_points: int = 6):
    """Predicted pixel of grid position q from a homography of the labelled corners within ``radius`` grid steps
    (widened to 3 when too few), the local square size (px), the two local edge directions (angles) and the
    homography (grid -> pixels)."""
    for r in (radius, radius + 1):
        near = [(ij, k) for ij, k in labels.items() if max(abs(ij[0] - q[0]), abs(ij[1] - q[1])) <= r]
        if len(near) >= min_points:
            break
    else:
        return None
    ij = np.array([n[0] for n in near], float)
    if np.ptp(ij[:, 0]) == 0 or np.ptp(ij[:, 1]) == 0:          # one row or one column: no homography
        return None
    H = _fit_h(ij, uv[[n[1] for n in near]])
    if H is None:
        return None
    pts = _apply_h(H, np.array([q, (q[0] + 1, q[1]), (q[0], q[1] + 1)], float))
    if not np.all(np.isfinite(pts)):
        return None
    e1, e2 = pts[1] - pts[0], pts[2] - pts[0]
    square = min(np.linalg.norm(e1), np.linalg.norm(e2))
    dirs = np.array([np.arctan2(e1[1], e1[0]) % np.pi, np.arctan2(e2[1], e2[0]) % np.pi])
    return pts[0], square, dirs, H


def _square_alternation(q, labels: dict, uv, img, at_uv=None, H=None) -> float | None:
    """(a + c) / 2 - (b + d) / 2 of the image at the centres of the four squares around grid position q (a, c the
    (+, +) and (-, -) squares), predicted by the local homography; None when it cannot be predicted."""
    if H is None:
        for radius in (2, 3, 4):
            near = [(ij, k) for ij, k in labels.items() if max(abs(ij[0] - q[0]), abs(ij[1] - q[1])) <= radius]
            if len(near) >= 6:
                break
        if len(near) < 4:
            return None
        ij = np.array([n[0] for n in near], float)
        H = _fit_h(ij, uv[[n[1] for n in near]])
    if H is None:
        return None
    centres = _apply_h(H, np.array([(q[0] + 0.5, q[1] + 0.5), (q[0] - 0.5, q[1] - 0.5),
                                    (q[0] + 0.5, q[1] - 0.5), (q[0] - 0.5, q[1] + 0.5)]))
    if at_uv is not None:   # centre the squares on the candidate itself
        centres = centres - _apply_h(H, np.array([q], float))[0] + np.asarray(at_uv)
    h, w = img.shape
    if not (np.all(centres >= 0) and np.all(centres[:, 0] <= w - 1) and np.all(centres[:, 1] <= h - 1)):
        return None
    vals = cv2.remap(img, centres[:, 0].astype(np.float32).reshape(-1, 1),
                     centres[:, 1].astype(np.float32).reshape(-1, 1), cv2.INTER_LINEAR).ravel()
    return float((vals[0] + vals[1]) / 2 - (vals[2] + vals[3]) / 2)


def _parity_sign(labels: dict, uv, img) -> tuple[int, float]:
    """The sign s with alternation(q) ~ s (-1)^(i + j) over the seed, and the seed's median |alternation|."""
    vals = []
    for q in labels:
        a = _square_alternation(q, labels, uv, img)
        if a is not None:
            vals.append(a * (-1) ** (q[0] + q[1]))
    if len(vals) < 4:
        return 0, 0.0
    vals = np.array(vals)
    sign = int(np.sign(np.median(vals)))
    if np.mean(np.sign(vals) == sign) < 0.8:
        return 0, 0.0
    return sign, float(np.median(np.abs(vals)))


def _homography(labels: dict, uv):
    ij = np.array(list(labels.keys()), float)
    return _fit_h(ij, uv[list(labels.values())])


_HOMOGRAPHIES: dict = {}
_NOT_CACHED = object()
HOMOGRAPHY_CACHE_SIZE = 4096
"""Local homographies remembered: growing a grid fits the same neighbourhood again whenever a position near it is
retried (half of the ~3400 fits of the rendered partial views of tools/bench_intrinsics.py were repeats)."""


def _fit_h(ij: np.ndarray, pts: np.ndarray):
    """Homography grid -> pixels by normalised DLT (least squares); None when degenerate."""
    if len(ij) < 4:
        return None
    ij, pts = np.asarray(ij, np.float64), np.asarray(pts, np.float64)
    key = (ij.tobytes(), pts.tobytes())
    hit = _HOMOGRAPHIES.get(key, _NOT_CACHED)          # one lookup: another worker thread may clear the cache
    if hit is not _NOT_CACHED:
        return hit
    H, _ = cv2.findHomography(ij, pts, 0)
    if H is None or not np.all(np.isfinite(H)):
        H = None
    else:
        H.setflags(write=False)                      # shared through the cache
    if len(_HOMOGRAPHIES) >= HOMOGRAPHY_CACHE_SIZE:
        _HOMOGRAPHIES.clear()
    _HOMOGRAPHIES[key] = H
    return H


def _apply_h(H, pts: np.ndarray) -> np.ndarray:
    p = np.column_stack([pts, np.ones(len(pts))]) @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return p[:, :2] / p[:, 2:3]


def _apply_h_each(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Homographies H (n, 3, 3) applied to points pts (n, m, 2), each to its own row: (n, m, 2)."""
    p = np.concatenate([pts, np.ones(pts.shape[:2] + (1,))], axis=2) @ np.transpose(H, (0, 2, 1))
    with np.errstate(divide="ignore", invalid="ignore"):
        return p[..., :2] / p[..., 2:3]


def _directions_match(a, b) -> bool:
    """The two edge directions of one corner match those of another (in either order), within tolerance."""
    a, b = np.asarray(a), np.asarray(b)
    straight = max(_line_angle(a[0], b[0]), _line_angle(a[1], b[1]))
    crossed = max(_line_angle(a[0], b[1]), _line_angle(a[1], b[0]))
    return min(straight, crossed) <= DIRECTION_MATCH_RAD


def _line_angle(a: float, b: float) -> float:
    """Angle between two undirected lines given by their angles, in [0, pi/2]."""
    d = abs((a - b) % np.pi)
    return min(d, np.pi - d)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _refine_peak(resp: np.ndarray, x: int, y: int) -> np.ndarray:
    """Sub-pixel peak of the response by a separable parabola through the 3 x 3 neighbourhood."""
    h, w = resp.shape
    if not (0 < x < w - 1 and 0 < y < h - 1):
        return np.array([x, y], float)
    def vertex(m, c, p):
        den = m - 2 * c + p
        return 0.0 if den >= 0 else float(np.clip(0.5 * (m - p) / den, -0.5, 0.5))
    dx = vertex(resp[y, x - 1], resp[y, x], resp[y, x + 1])
    dy = vertex(resp[y - 1, x], resp[y, x], resp[y + 1, x])
    return np.array([x + dx, y + dy], float)


def _noise(f: np.ndarray) -> float:
    """Per-pixel noise std from the MAD of horizontal neighbour differences (at least a quarter grey level)."""
    d = np.diff(f[::2, :], axis=1).ravel()
    mad = float(np.median(np.abs(d - np.median(d))))
    return max(1.4826 * mad / np.sqrt(2), 0.25)
