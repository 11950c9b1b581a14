"""Match one image's target detections to the body-frame scan targets, and estimate the camera pose from them.

Two ways in, one way out:

- ``"nominal"``: the camera's nominal pose (FORMATS.md: within about 5 deg / 0.2 m) predicts every target's pixel.
  The gate around each prediction is that nominal error projected, ``f * (rot * (1 + r^2) + trans / z)`` (r the
  normalised image radius, z the depth): about 100 px on the 752 px thermal camera, 150 px on the visible one.
  Inside it, pairs of (detection, target) candidates give rotation corrections of the nominal (the dominant error;
  a 2-ray Kabsch fit, scored in one vectorised pass), which leave only the translation-sized gate ``f * trans / z``.
  From the best few distinct corrections: assign (``scipy.optimize.linear_sum_assignment``, a dummy per detection so
  that any detection may stay unmatched), verify with robust PnP, re-predict with the new pose, re-assign in the
  tight gate (a few px), until the pairs stop changing.
- ``"p3p"``: without a nominal, or when the nominal path fails: triples of detections (large triangles first, seeded
  order) against every ordered triple of kind-compatible targets through ``cv2.solveP3P`` (SOLVEPNP_P3P, Ding et al.
  2023). Target triples are pruned before P3P by the camera region (a camera on the robot is within a few metres of
  the body origin, or of the nominal position: each target pair must be seeable at its detection pair's ray angle
  from the ranges that allows) and poses after it by their centre; every pose is verified at once by projecting
  all targets in front of the camera and counting, through a label image, the detections that have one within a
  few pixels. The best hypothesis of a detection triple goes through the same assign-PnP
  loop; the search stops at a pose that explains almost all detections and predicted targets.

Ambiguity is reported, never resolved silently: two hypotheses that explain the same number of detections with
different correspondences and clearly different poses (repeated or symmetric layouts), and, at the final pose, a
detection with two targets in its gate (or a target with two detections), are listed in ``MatchResult.ambiguous``
with the detection indices and target ids; the ambiguous pairs are left out of ``pairs`` and of the pose.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field, replace
from typing import Sequence

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.transform import Rotation

from ..errors import DegenerateError
from ..geometry.camera import CameraModel
from ..geometry.pose import T_from_R_t, deviation, invert, inverse_transform_points
from .pnp import PnPResult, default_threshold_px, pixel_jacobian, solve_pnp, undistorted_pixels

NOMINAL_ROT_RAD = np.radians(5.0)
"""Stated accuracy of a nominal pose, rotation (FORMATS.md: 'within about 5 deg / 0.2 m')."""
NOMINAL_TRANS_M = 0.2
"""Stated accuracy of a nominal pose, translation."""

CAMERA_WITHIN_M = 3.0
"""Default bound of the search on the camera's distance from the body origin (or from the nominal position)."""

_FORBIDDEN = 1e18


@dataclass(frozen=True)
class MatchOptions:
    """Tuning of :func:`match_detections` (the data, detections and targets, are its arguments).

    Attributes
    ----------
    nominal_rot_rad : stated rotation accuracy of the nominal pose, radians: the first gate around each predicted
        pixel is this error projected (FORMATS.md: nominal poses are good to about 5 deg)
    nominal_trans_m : stated translation accuracy of the nominal pose, metres (FORMATS.md: about 0.2 m)
    threshold_px : PnP inlier threshold on the residual norm, pixels (None: :func:`lasercal.solve.pnp.
        default_threshold_px`, 4.3 sigma of the noisiest detection); the tight gate at a verified pose is twice it
        plus 3 sigma of the predicted pixel
    min_matches : fewest pairs accepted from the nominal path (4 points give a pose, a fifth checks it)
    p3p_min_matches : fewest pairs accepted from the search without a nominal, and fewest detections to attempt it
        (the search tries thousands of hypotheses, so it needs more support than a nominal start before it believes
        one)
    accept_fraction : the search stops at a pose that matches this fraction of min(detections, targets in view)
        (the rest are spurious detections or hidden targets: waiting for all of them would search to the budget)
    max_iterations : rounds of assign, PnP, re-predict (bounds a start whose pairs keep changing)
    p3p_time_budget_s : wall-time bound of the search, seconds (a scene it cannot solve fails in bounded time)
    p3p_max_triples : detection triples tried at most by the search (bounds it on an image with many detections)
    camera_within_m : the search only considers camera centres within this distance, metres, of the camera centre
        argument of :func:`match_detections` (a camera on the robot is within a few metres of its body frame; the
        bound prunes target triples before P3P). None: no bound
    use_p3p : allow the search (as the fallback when a nominal is given)
    seed : seeds the search order and RANSAC, so results are reproducible
    """

    nominal_rot_rad: float = NOMINAL_ROT_RAD
    nominal_trans_m: float = NOMINAL_TRANS_M
    threshold_px: float | None = None
    min_matches: int = 5
    p3p_min_matches: int = 6
    accept_fraction: float = 0.8
    max_iterations: int = 10
    p3p_time_budget_s: float = 10.0
    p3p_max_triples: int = 60
    camera_within_m: float | None = CAMERA_WITHIN_M
    use_p3p: bool = True
    seed: int = 0

    def __post_init__(self):
        for name in ("nominal_rot_rad", "nominal_trans_m", "p3p_time_budget_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"MatchOptions.{name}={getattr(self, name)!r} but expected > 0")
        for name in ("threshold_px", "camera_within_m"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ValueError(f"MatchOptions.{name}={value!r} but expected > 0 or None")
        for name in ("min_matches", "p3p_min_matches"):
            if getattr(self, name) < 4:
                raise ValueError(f"MatchOptions.{name}={getattr(self, name)!r} but a pose needs at least 4")
        if not 0 < self.accept_fraction <= 1:
            raise ValueError(f"MatchOptions.accept_fraction={self.accept_fraction!r} but expected in (0, 1]")
        for name in ("max_iterations", "p3p_max_triples"):
            if getattr(self, name) < 1:
                raise ValueError(f"MatchOptions.{name}={getattr(self, name)!r} but expected >= 1")


@dataclass(frozen=True)
class MatchResult:
    """Correspondences of one image's detections with the scan targets, and the pose they give.

    Attributes
    ----------
    pairs : list of (detection index, target index), sorted by detection
    unmatched_detections : detection indices left unmatched (spurious, or ambiguous)
    unmatched_targets_in_view : targets that project into the image at the final pose but were not matched
    pnp : PnPResult of the pairs (the pose of the camera in the body frame, covariance, residuals)
    method : "nominal" (from the nominal pose) or "p3p" (search without one)
    ambiguous : messages naming the detections and targets whose correspondence is not unique; empty when clean
    iterations : assign-PnP rounds of the accepted solution
    notes : what else happened (nominal path rejected and why, search statistics)
    """

    pairs: list
    unmatched_detections: list
    unmatched_targets_in_view: list
    pnp: PnPResult
    method: str
    ambiguous: list
    iterations: int
    notes: list = field(default_factory=list)

    @property
    def T_body_cam(self) -> np.ndarray:
        return self.pnp.T_body_cam

    @property
    def ok(self) -> bool:
        """No ambiguity was found."""
        return not self.ambiguous


@dataclass
class _Problem:
    """Inputs shared by every stage, validated once."""

    uv: np.ndarray                    # (M, 2)
    uv_und: np.ndarray                # (M, 2) undistorted pinhole pixels
    rays: np.ndarray                  # (M, 3) unit bearing vectors of the detections
    points_body: np.ndarray           # (N, 3)
    camera: CameraModel
    allowed: np.ndarray               # (M, N) kind compatibility
    uv_cov: np.ndarray | None
    points_cov: np.ndarray | None
    threshold_px: float
    tight_px: float                   # gate at a verified pose
    r_max: float                      # largest normalised radius inside the image
    ids: list
    min_matches: int
    max_iterations: int
    seed: int


@dataclass
class _State:
    T_body_cam: np.ndarray
    pnp: PnPResult
    pairs: list
    iterations: int


# --- helpers ------------------------------------------------------------------------------------------------------

def _kinds_mask(detection_kinds, target_kinds, M, N) -> np.ndarray:
    if detection_kinds is None or target_kinds is None:
        return np.ones((M, N), dtype=bool)
    if len(detection_kinds) != M:
        raise ValueError(f"len(detection_kinds)={len(detection_kinds)} but there are {M} detections")
    if len(target_kinds) != N:
        raise ValueError(f"len(target_kinds)={len(target_kinds)} but there are {N} targets")
    dk = np.array([None if k is None else str(k) for k in detection_kinds], dtype=object)
    tk = np.array([None if k is None else str(k) for k in target_kinds], dtype=object)
    return (dk[:, None] == tk[None, :]) | (dk[:, None] == None) | (tk[None, :] == None)  # noqa: E711


def _image_r_max(camera: CameraModel) -> float:
    """Largest normalised (undistorted) radius of the image border."""
    w, h = camera.width - 0.5, camera.height - 0.5
    s = np.linspace(0, 1, 33)
    border = np.concatenate([np.column_stack([s * w, np.full_like(s, -0.5)]),
                             np.column_stack([s * w, np.full_like(s, h)]),
                             np.column_stack([np.full_like(s, -0.5), s * h]),
                             np.column_stack([np.full_like(s, w), s * h])])
    return float(np.linalg.norm(camera.unproject(border)[:, :2], axis=1).max())


def _predict(prob: _Problem, T_body_cam, margin_px=0.0):
    """Pixels of all targets at a pose, and which are in view (in front, inside the image grown by margin_px).

    Targets beyond the lens model's valid radius are out of view (a polynomial lens folds them back in)."""
    p = inverse_transform_points(T_body_cam, prob.points_body)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.linalg.norm(p[:, :2], axis=1) / p[:, 2]
    front = (p[:, 2] > 1e-6) & (r < 1.2 * prob.r_max)
    uv = np.full((len(p), 2), np.nan)
    uv[front] = prob.camera.project(p[front])
    margin = np.broadcast_to(np.asarray(margin_px, dtype=np.float64), (len(p),))
    view = front.copy()
    cam = prob.camera
    with np.errstate(invalid="ignore"):
        view &= (uv[:, 0] >= -0.5 - margin) & (uv[:, 0] <= cam.width - 0.5 + margin)
        view &= (uv[:, 1] >= -0.5 - margin) & (uv[:, 1] <= cam.height - 0.5 + margin)
    return uv, view, p


def _assign(prob: _Problem, uv_pred, view, gate_px) -> list:
    """One-to-one assignment inside the gate (linear_sum_assignment with one dummy column per detection)."""
    M, N = prob.allowed.shape
    gate = np.broadcast_to(np.asarray(gate_px, dtype=np.float64), (N,))
    d2 = ((prob.uv[:, None, :] - uv_pred[None, :, :]) ** 2).sum(axis=2)
    ok = prob.allowed & view[None, :] & np.isfinite(d2)
    with np.errstate(invalid="ignore"):
        ok &= d2 < gate[None, :] ** 2
    if not ok.any():
        return []
    # normalise by the gate so that a wide and a narrow target gate compete fairly; dummy cost 1 = the gate edge
    cost = np.full((M, N + M), _FORBIDDEN)
    cost[:, :N] = np.where(ok, d2 / np.maximum(gate[None, :] ** 2, 1e-12), _FORBIDDEN)
    cost[np.arange(M), N + np.arange(M)] = 1.0
    rows, cols = linear_sum_assignment(cost)
    return sorted((int(i), int(j)) for i, j in zip(rows, cols) if j < N and ok[i, j])


def _pnp(prob: _Problem, pairs, T_guess=None) -> PnPResult:
    di = np.array([p[0] for p in pairs], dtype=int)
    tj = np.array([p[1] for p in pairs], dtype=int)
    return solve_pnp(prob.points_body[tj], prob.uv[di], prob.camera,
                     uv_cov=None if prob.uv_cov is None else prob.uv_cov[di],
                     T_body_cam_guess=T_guess, ransac=True, threshold_px=prob.threshold_px,
                     points_cov=None if prob.points_cov is None else prob.points_cov[tj], seed=prob.seed)


def _tight_gate(prob: _Problem, pnp: PnPResult, base_px: float | None = None) -> np.ndarray:
    """(N,) gate at a verified pose: ``base_px`` (default the tight gate) plus 3 sigma of each predicted pixel."""
    p = inverse_transform_points(pnp.T_body_cam, prob.points_body)
    front = p[:, 2] > 1e-6
    gate = np.full(len(p), prob.tight_px if base_px is None else base_px)
    if front.any():
        _, J, _ = pixel_jacobian(prob.camera, pnp.T_body_cam, prob.points_body[front])
        S = J @ pnp.cov @ np.transpose(J, (0, 2, 1))
        gate[front] += 3.0 * np.sqrt(np.clip(np.linalg.eigvalsh(S)[:, -1], 0, None))
    # a pose from few or badly placed points can have a huge covariance: a gate wider than a tenth of the image
    # verifies nothing (and would make every detection "ambiguous")
    # (the base too: a threshold that large comes from a meaningless detection covariance, and means nothing)
    cap = 0.1 * float(np.hypot(prob.camera.width, prob.camera.height))
    return np.minimum(gate, cap)


def _refine(prob: _Problem, T_start, gate0, seen: set | None = None) -> _State | None:
    """Assign, verify by robust PnP, re-predict, re-assign in the tight gate, until the pairs stop changing.

    ``seen`` collects the first assignments already refined: a start that gives one of them again is skipped."""
    T, gate, previous = T_start, gate0, None
    pnp = None
    for iteration in range(1, prob.max_iterations + 1):
        uv_pred, view, _ = _predict(prob, T, margin_px=gate)
        pairs = _assign(prob, uv_pred, view, gate)
        if len(pairs) < 4:
            return None
        if iteration == 1 and seen is not None:
            if tuple(pairs) in seen:
                return None
            seen.add(tuple(pairs))
        if pairs == previous:
            # the last fit used exactly these pairs (its inliers): converged; keep its rows for these pairs only
            return _State(T, _subset(pnp, pnp.inliers), pairs, iteration)
        try:
            pnp = _pnp(prob, pairs, T_guess=T)
        except DegenerateError:
            return None
        previous = [pr for pr, ok in zip(pairs, pnp.inliers) if ok]
        T = pnp.T_body_cam
        gate = _tight_gate(prob, pnp)
    return _State(T, _subset(pnp, pnp.inliers), previous, prob.max_iterations) if pnp is not None else None


def _subset(pnp: PnPResult, rows: np.ndarray) -> PnPResult:
    """The same fit, reported for its inlier rows only (the fit used nothing else)."""
    return replace(pnp, inliers=pnp.inliers[rows], residuals_px=pnp.residuals_px[rows])


def _distinct(a: _State, b: _State) -> bool:
    """Different correspondences and poses that differ by more than 10 sigma on some axis."""
    if set(a.pairs) == set(b.pairs):
        return False
    dev = deviation(b.T_body_cam, a.T_body_cam)
    sigma = np.maximum(a.pnp.sigma, 1e-9)
    return bool(np.any(np.abs(dev) > 10.0 * sigma))


def _name(prob: _Problem, j: int) -> str:
    return str(prob.ids[j])


def _differences(prob: _Problem, a: _State, b: _State, limit: int = 6) -> str:
    """The detections that the two solutions match differently, 'd3: T7 or T8', at most ``limit`` of them."""
    pa, pb = dict(a.pairs), dict(b.pairs)
    diff = [i for i in sorted(set(pa) | set(pb)) if pa.get(i) != pb.get(i)]
    text = ", ".join(f"d{i}: {_name(prob, pa[i]) if i in pa else '-'} or {_name(prob, pb[i]) if i in pb else '-'}"
                     for i in diff[:limit])
    return text + (f", and {len(diff) - limit} more" if len(diff) > limit else "")


# --- nominal path -----------------------------------------------------------------------------------------------------

def _kabsch_two(a1, a2, b1, b2) -> np.ndarray:
    """(H, 3) unit rays -> (H, 3, 3) rotations R minimising |R b1 - a1|^2 + |R b2 - a2|^2.

    Closed form of Kabsch for two unit pairs: sum and difference of unit vectors are orthogonal, and the cost is
    minimal when R maps the sum and the difference directions of b onto those of a (no batched SVD needed)."""
    def frame(v1, v2):
        e1 = v1 + v2
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        e2 = v1 - v2
        e2 /= np.maximum(np.linalg.norm(e2, axis=1, keepdims=True), 1e-300)
        return np.stack([e1, e2, np.cross(e1, e2)], axis=2)           # columns e1 e2 e3
    A, B = frame(a1, a2), frame(b1, b2)
    return A @ np.transpose(B, (0, 2, 1))


def _nominal_starts(prob: _Problem, T_nominal, rot_rad, trans_m, max_starts=6, max_pairs=200_000,
                    max_hypotheses=4_000):
    """Rotation corrections of the nominal from pairs of gated candidates, best first, mutually distinct.

    Returns [(score, T_body_cam_start)], the residual (translation-sized) gate (N,), and the candidate count."""
    cam = prob.camera
    f = max(cam.fx, cam.fy)
    p = inverse_transform_points(T_nominal, prob.points_body)
    z = np.maximum(p[:, 2], 1e-6)
    with np.errstate(divide="ignore", invalid="ignore"):
        r2 = (p[:, :2] ** 2).sum(axis=1) / z ** 2
    front = (p[:, 2] > 1e-6) & (np.sqrt(r2) < 1.2 * prob.r_max + rot_rad + trans_m / z)
    gate_res = 1.25 * f * trans_m * np.sqrt(1 + r2) / z + 2 * prob.threshold_px
    gate_wide = 1.25 * f * rot_rad * (1 + r2) + gate_res
    upred = p[:, :2] / z[:, None] * [cam.fx, cam.fy] + [cam.cx, cam.cy]   # undistorted pinhole pixels
    d = np.linalg.norm(prob.uv_und[:, None, :] - upred[None, :, :], axis=2)
    cand = prob.allowed & front[None, :] & (d < gate_wide[None, :])
    ci, cj = np.nonzero(cand)
    if len(ci) < 2:
        return [], gate_res, len(ci)
    b = p / np.linalg.norm(p, axis=1, keepdims=True)
    rng = np.random.default_rng(prob.seed)
    n_pairs = len(ci) * (len(ci) - 1) // 2
    if n_pairs <= max_pairs:
        k1, k2 = np.triu_indices(len(ci), 1)
    else:                                   # dense scenes: a seeded sample of the candidate pairs keeps memory bounded
        k1, k2 = rng.integers(0, len(ci), max_pairs), rng.integers(0, len(ci), max_pairs)
    keep = (ci[k1] != ci[k2]) & (cj[k1] != cj[k2])
    k1, k2 = k1[keep], k2[keep]
    a1, a2 = prob.rays[ci[k1]], prob.rays[ci[k2]]
    b1, b2 = b[cj[k1]], b[cj[k2]]
    # the angle between two rays is unchanged by the rotation error; the translation changes it by ~trans / z
    ang_a = np.arccos(np.clip((a1 * a2).sum(axis=1), -1, 1))
    ang_b = np.arccos(np.clip((b1 * b2).sum(axis=1), -1, 1))
    zmin = np.minimum(z[cj[k1]], z[cj[k2]])
    tol = 2.5 * trans_m / zmin + 4 * prob.threshold_px / f
    keep = np.abs(ang_a - ang_b) < tol
    if not keep.any():
        return [], gate_res, len(ci)
    R = _kabsch_two(a1[keep], a2[keep], b1[keep], b2[keep])
    angle = Rotation.from_matrix(R).magnitude()
    limit = 1.5 * (rot_rad + trans_m / zmin[keep])
    R = R[angle < limit]
    if len(R) == 0:
        return [], gate_res, len(ci)
    if len(R) > max_hypotheses:
        R = R[rng.choice(len(R), max_hypotheses, replace=False)]
    # score: soft count of detections that land within the residual gate of some rotated prediction
    M, N = prob.allowed.shape
    mask = prob.allowed & front[None, :]
    score = np.empty(len(R))
    chunk = max(1, int(4e6 // (M * N)))
    for c in range(0, len(R), chunk):
        q = np.einsum("hij,nj->hni", R[c:c + chunk], p)                       # (H, N, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            uq = q[:, :, :2] / q[:, :, 2:3] * [cam.fx, cam.fy] + [cam.cx, cam.cy]
        diff = prob.uv_und[None, :, None, :] - uq[:, None, :, :]
        d2 = (diff[..., 0] ** 2 + diff[..., 1] ** 2) / gate_res[None, None, :] ** 2
        d2 = np.where(mask[None] & np.isfinite(d2), d2, np.inf)
        score[c:c + chunk] = np.clip(1.0 - d2.min(axis=2), 0.0, None).sum(axis=1)
    order = np.argsort(-score, kind="stable")
    starts, chosen = [], []
    separation = trans_m / z[front].max() if front.any() else trans_m
    T_cam_nominal = invert(T_nominal)
    cos_separation = np.cos(separation)
    for h in order:
        if len(starts) == max_starts or score[h] < 0.5 * score[order[0]]:
            break
        # rotation angle between hypotheses from the trace: cos = (tr(R_h R_c^T) - 1) / 2
        if chosen and np.max((np.einsum("ij,cij->c", R[h], np.array(chosen)) - 1) / 2) > cos_separation:
            continue
        chosen.append(R[h])
        starts.append((float(score[h]), invert(T_from_R_t(R[h], np.zeros(3)) @ T_cam_nominal)))
    return starts, gate_res, len(ci)


def _match_nominal(prob: _Problem, T_nominal, rot_rad, trans_m):
    """Returns (best state or None, alternatives with equal support, note)."""
    starts, gate_res, n_cand = _nominal_starts(prob, T_nominal, rot_rad, trans_m)
    if not starts:
        return None, [], (f"nominal: {n_cand} detection-target candidate(s) within the nominal gate, no consistent "
                          "rotation correction")
    states, seen = [], set()
    for _, T_start in starts:
        s = _refine(prob, T_start, gate_res, seen)
        if s is None:
            continue
        dev = deviation(s.T_body_cam, T_nominal)
        if np.linalg.norm(dev[3:]) > 2 * rot_rad or np.linalg.norm(dev[:3]) > 2 * trans_m:
            continue                                              # not the camera the nominal describes
        if not any(set(s.pairs) == set(o.pairs) for o in states):
            states.append(s)
    if not states:
        return None, [], "nominal: no pose within twice the nominal accuracy explains 4 or more detections"
    states.sort(key=lambda s: (-len(s.pairs), s.pnp.rms_px))
    best = states[0]
    if len(best.pairs) < prob.min_matches:
        return None, [], (f"nominal: best pose explains {len(best.pairs)} detection(s), fewer than "
                          f"min_matches={prob.min_matches}")
    ties = [s for s in states[1:] if len(s.pairs) >= len(best.pairs) and _distinct(best, s)]
    return best, ties, f"nominal: {len(starts)} start(s) from {n_cand} candidate(s), {len(states)} distinct solution(s)"


# --- P3P path --------------------------------------------------------------------------------------------------------

def _detection_triples(prob: _Problem, rng) -> list:
    """Detection triples with a well-conditioned triangle, in an order that spreads the detections.

    Large triangles (at least a quarter of the largest) come first; the next triple is always one whose members
    have been tried least often, so that one spurious detection cannot spoil a run of consecutive triples."""
    M = len(prob.uv)
    tri = np.array(list(itertools.combinations(range(M), 3)))
    e1, e2 = prob.uv_und[tri[:, 1]] - prob.uv_und[tri[:, 0]], prob.uv_und[tri[:, 2]] - prob.uv_und[tri[:, 0]]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    min_area = (2 * prob.tight_px) ** 2
    tri, area = tri[area > min_area], area[area > min_area]
    if len(tri) == 0:
        return []
    perm = rng.permutation(len(tri))
    tri, area = tri[perm], area[perm]
    good = area >= 0.25 * area.max()
    tri = np.concatenate([tri[good], tri[~good]])
    used = np.zeros(M, dtype=int)
    order, left = [], np.ones(len(tri), dtype=bool)
    for _ in range(len(tri)):
        load = np.where(left, used[tri].max(axis=1) * 4 + used[tri].sum(axis=1), np.iinfo(int).max)
        k = int(np.argmin(load))                      # first (largest-first, seeded) of the least used
        left[k] = False
        used[tri[k]] += 1
        order.append(tuple(int(i) for i in tri[k]))
    return order


def _range_bounds(prob: _Problem, centre_body, radius_m):
    """(N,) lower and upper camera-to-target ranges when the camera is within radius_m of centre_body."""
    d = np.linalg.norm(prob.points_body - centre_body, axis=1)
    return np.maximum(d - radius_m, 0.0), d + radius_m


def _pair_feasible(cos_theta: float, lo, hi, D2, rel_tol=0.05) -> np.ndarray:
    """(N, N) bool: targets j, k at squared distance D2[j, k] can be seen at ray angle theta from ranges in [lo, hi].

    ``D^2 = r1^2 + r2^2 - 2 r1 r2 cos(theta)`` is convex in (r1, r2): its maximum over the box is at a corner, its
    minimum at a corner or where an edge meets ``r1 = r2 cos(theta)`` (or ``r2 = r1 cos(theta)``)."""
    def f(r1, r2):
        return r1 ** 2 + r2 ** 2 - 2 * r1 * r2 * cos_theta
    a1, b1, a2, b2 = lo[:, None], hi[:, None], lo[None, :], hi[None, :]
    corners = [f(a1, a2), f(a1, b2), f(b1, a2), f(b1, b2)]
    edges = [f(np.clip(r2 * cos_theta, a1, b1), r2) for r2 in (a2, b2)]
    edges += [f(r1, np.clip(r1 * cos_theta, a2, b2)) for r1 in (a1, b1)]
    fmin = np.minimum.reduce(corners + edges)
    fmax = np.maximum.reduce(corners)
    return (D2 >= fmin * (1 - rel_tol) ** 2) & (D2 <= fmax * (1 + rel_tol) ** 2)


class _DetectionLookup:
    """Which detection (if any) lies within a gate of an undistorted pixel: a label image, one per kind class.

    Scoring a pose then costs one lookup per projected target instead of a distance to every detection."""

    def __init__(self, prob: _Problem, gate_px: float):
        g = min(float(gate_px), float(np.hypot(prob.camera.width, prob.camera.height)))
        # undistortion diverges far outside the lens's valid field: such a detection cannot be looked up (and a
        # label image spanning it would not fit in memory)
        w, h = prob.camera.width, prob.camera.height
        uvu = prob.uv_und
        sane = (np.isfinite(uvu).all(axis=1) & (uvu[:, 0] > -w) & (uvu[:, 0] < 2 * w) & (uvu[:, 1] > -h)
                & (uvu[:, 1] < 2 * h))
        if not sane.any():
            sane[:] = True
            uvu = np.zeros_like(uvu)
        lo = np.floor(uvu[sane].min(axis=0) - g - 1).astype(int)
        hi = np.ceil(uvu[sane].max(axis=0) + g + 1).astype(int)
        self.origin, self.shape = lo, tuple((hi - lo + 1)[::-1])            # rows = v, cols = u
        # detections whose kind sets are identical share a label image
        keys = [tuple(row) for row in prob.allowed]
        self.classes = {key: k for k, key in enumerate(dict.fromkeys(keys))}
        self.class_of_target = {}
        self.labels = np.full((len(self.classes),) + self.shape, -1, dtype=np.int32)
        r = int(np.ceil(g))
        du, dv = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1))
        for i, key in enumerate(keys):
            c = self.classes[key]
            if not sane[i]:
                continue
            cu, cv = prob.uv_und[i] - lo
            uu, vv = np.round(cu).astype(int) + du, np.round(cv).astype(int) + dv
            inside = ((uu - cu) ** 2 + (vv - cv) ** 2 <= g ** 2)
            self.labels[c, vv[inside], uu[inside]] = i
        # for each target, the label images of the detections it may match
        self.target_classes = np.array([[key[j] for key in self.classes] for j in range(prob.allowed.shape[1])])

    def count(self, u: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """u (H, N, 2) undistorted pixels, ok (H, N) -> (H,) number of distinct detections hit."""
        H, N = ok.shape
        iu = np.round(np.nan_to_num(u[..., 0], nan=-1e9) - self.origin[0])
        iv = np.round(np.nan_to_num(u[..., 1], nan=-1e9) - self.origin[1])
        ok = ok & (iu >= 0) & (iu < self.shape[1]) & (iv >= 0) & (iv < self.shape[0])
        iu, iv = np.where(ok, iu, 0).astype(np.intp), np.where(ok, iv, 0).astype(np.intp)
        hit = np.full((H, N, len(self.classes)), -1, dtype=np.int32)
        for c in range(len(self.classes)):
            lab = self.labels[c][iv, iu]
            hit[..., c] = np.where(ok & self.target_classes[None, :, c], lab, -1)
        hit = np.sort(hit.reshape(H, -1), axis=1)
        distinct = (hit[:, 1:] != hit[:, :-1]) & (hit[:, 1:] >= 0)
        return distinct.sum(axis=1) + (hit[:, 0] >= 0)


def _score_poses(prob: _Problem, lookup: _DetectionLookup, R_cam_body, t_cam_body, chunk=8192) -> np.ndarray:
    """(H,) number of detections with a kind-compatible target in front within the lookup's gate."""
    cam = prob.camera
    out = np.empty(len(R_cam_body), dtype=np.int64)
    X = prob.points_body
    for s in range(0, len(R_cam_body), chunk):
        R, t = R_cam_body[s:s + chunk], t_cam_body[s:s + chunk]
        q = np.einsum("hij,nj->hni", R, X) + t[:, None, :]
        z = q[:, :, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = q[:, :, :2] / z[:, :, None]
            ok = (z > 1e-6) & ((xy ** 2).sum(axis=2) < (1.2 * prob.r_max) ** 2)
        out[s:s + chunk] = lookup.count(xy * [cam.fx, cam.fy] + [cam.cx, cam.cy], ok)
    return out


def _p3p_poses(prob: _Problem, det, target_triples):
    """All cv2.solveP3P solutions of one detection triple against many target triples: (R (H,3,3), t (H,3), k)."""
    xy = np.ascontiguousarray(prob.rays[list(det)][:, :2] / prob.rays[list(det)][:, 2:3])
    I3 = np.eye(3)
    rvecs, tvecs, which = [], [], []
    X = prob.points_body
    for k, tt in enumerate(target_triples):
        n, rv, tv = cv2.solveP3P(np.ascontiguousarray(X[list(tt)]), xy, I3, None, flags=cv2.SOLVEPNP_P3P)
        for r, t in zip(rv[:n], tv[:n]):
            rvecs.append(r.ravel())
            tvecs.append(t.ravel())
            which.append(k)
    if not rvecs:
        return np.empty((0, 3, 3)), np.empty((0, 3)), np.empty(0, dtype=int)
    R = Rotation.from_rotvec(np.array(rvecs)).as_matrix()
    return R, np.array(tvecs), np.array(which)


def _match_p3p(prob: _Problem, min_support: int, accept_fraction: float, time_budget_s: float, max_triples: int,
               centre_body, radius_m):
    """Returns (best state or None, ties, note)."""
    M, N = prob.allowed.shape
    if M < min_support:
        return None, [], f"p3p: {M} detections, fewer than the {min_support} a search without a nominal needs"
    rng = np.random.default_rng(prob.seed)
    det_triples = _detection_triples(prob, rng)
    all_target_triples = np.array(list(itertools.permutations(range(N), 3)))
    verify_px = max(prob.tight_px, 0.01 * np.hypot(prob.camera.width, prob.camera.height))
    lookup = _DetectionLookup(prob, verify_px)
    if radius_m is not None:
        lo, hi = _range_bounds(prob, centre_body, radius_m)
        D2 = ((prob.points_body[:, None, :] - prob.points_body[None, :, :]) ** 2).sum(axis=2)
    t0 = time.perf_counter()
    best, best_ties, tried, n_p3p = None, [], 0, 0
    for det in det_triples[:max_triples]:
        if time.perf_counter() - t0 > time_budget_s:
            break
        tried += 1
        mask = np.ones(len(all_target_triples), dtype=bool)
        for pos, i in enumerate(det):
            mask &= prob.allowed[i, all_target_triples[:, pos]]
        if radius_m is not None:
            # prune: each target pair must be seeable at its detection pair's ray angle from the camera region
            for a, b in ((0, 1), (0, 2), (1, 2)):
                cos_theta = float(np.clip(prob.rays[det[a]] @ prob.rays[det[b]], -1, 1))
                ok = _pair_feasible(cos_theta, lo, hi, D2)
                mask &= ok[all_target_triples[:, a], all_target_triples[:, b]]
        R, t, _ = _p3p_poses(prob, det, all_target_triples[mask])
        n_p3p += int(mask.sum())
        if len(R) == 0:
            continue
        if radius_m is not None:
            # camera centre in the body frame, -R^T t, inside the region
            centre = -np.einsum("hji,hj->hi", R, t)
            inside = np.linalg.norm(centre - centre_body, axis=1) <= radius_m
            R, t = R[inside], t[inside]
            if len(R) == 0:
                continue
        score = _score_poses(prob, lookup, R, t)
        top = int(score.max())
        if top < min_support:
            continue
        # refine the best few distinct hypotheses of this triple (ties are the repeated-pattern case)
        states = []
        for h in np.argsort(-score, kind="stable")[:32]:
            if score[h] < top - 1 or len(states) >= 6:
                break
            T_start = invert(T_from_R_t(R[h], t[h]))
            if any(np.linalg.norm(deviation(T_start, s.T_body_cam)[3:]) < 1e-3 for s in states):
                continue
            s = _refine(prob, T_start, np.full(N, verify_px))
            if s is not None and not any(set(s.pairs) == set(o.pairs) for o in states):
                states.append(s)
        if not states:
            continue
        states.sort(key=lambda s: (-len(s.pairs), s.pnp.rms_px))
        cand = states[0]
        ties = [s for s in states[1:] if len(s.pairs) >= len(cand.pairs) and _distinct(cand, s)]
        if best is None or len(cand.pairs) > len(best.pairs):
            best, best_ties = cand, ties
        elif len(cand.pairs) == len(best.pairs) and _distinct(best, cand):
            best_ties = best_ties + [cand]
        _, view, _ = _predict(prob, best.T_body_cam)
        if len(best.pairs) >= max(min_support, accept_fraction * min(M, int(view.sum()))):
            break
    elapsed = time.perf_counter() - t0
    note = f"p3p: {tried} detection triple(s), {n_p3p} P3P problems in {elapsed:.2f} s"
    if best is None or len(best.pairs) < min_support:
        return None, [], note + f", no pose explains {min_support} or more detections"
    return best, best_ties, note


# --- final checks -----------------------------------------------------------------------------------------------------

def _gate_ambiguities(prob: _Problem, state: _State):
    """Detections with two targets in their gate and targets with two detections in theirs, at the final pose.

    The gate here is the PnP inlier threshold plus 3 sigma of the prediction: two candidates both that close
    cannot be told apart by the residuals."""
    gate = _tight_gate(prob, state.pnp, base_px=prob.threshold_px)
    uv_pred, view, _ = _predict(prob, state.T_body_cam, margin_px=gate)
    d = np.linalg.norm(prob.uv[:, None, :] - uv_pred[None, :, :], axis=2)
    with np.errstate(invalid="ignore"):
        inside = prob.allowed & view[None, :] & (d < gate[None, :])
    messages, bad_det, bad_tgt = [], set(), set()
    for i in np.flatnonzero(inside.sum(axis=1) >= 2):
        js = np.flatnonzero(inside[i])
        messages.append(f"detection {i} at ({prob.uv[i, 0]:.1f}, {prob.uv[i, 1]:.1f}) px has targets "
                        f"{', '.join(_name(prob, j) for j in js)} within {gate[js].max():.2g} px")
        bad_det.add(int(i))
    for j in np.flatnonzero(inside.sum(axis=0) >= 2):
        ii = np.flatnonzero(inside[:, j])
        messages.append(f"target {_name(prob, j)} has detections {', '.join(map(str, ii))} within "
                        f"{gate[j]:.2g} px")
        bad_tgt.add(int(j))
    return messages, bad_det, bad_tgt


def _finish(prob: _Problem, state: _State, ties, method, notes) -> MatchResult:
    ambiguous = []
    for s in ties:
        dev = deviation(s.T_body_cam, state.T_body_cam)
        ambiguous.append(f"{method}: two poses explain {len(state.pairs)} detections with different targets "
                         f"(repeated or symmetric layout; they differ by {np.degrees(np.linalg.norm(dev[3:])):.2g} "
                         f"deg, {np.linalg.norm(dev[:3]):.3g} m): {_differences(prob, state, s)}")
    messages, bad_det, bad_tgt = _gate_ambiguities(prob, state)
    ambiguous += messages
    if bad_det or bad_tgt:
        kept = [p for p in state.pairs if p[0] not in bad_det and p[1] not in bad_tgt]
        if len(kept) < len(state.pairs):
            try:
                pnp = _pnp(prob, kept, T_guess=state.T_body_cam)
                state = _State(pnp.T_body_cam, _subset(pnp, pnp.inliers),
                               [p for p, ok in zip(kept, pnp.inliers) if ok], state.iterations)
            except DegenerateError as err:
                ambiguous.append(f"without the ambiguous pairs the pose is not determined: {err}")
    matched_det = {i for i, _ in state.pairs}
    matched_tgt = {j for _, j in state.pairs}
    _, view, _ = _predict(prob, state.T_body_cam)
    return MatchResult(
        pairs=sorted(state.pairs),
        unmatched_detections=[i for i in range(len(prob.uv)) if i not in matched_det],
        unmatched_targets_in_view=[int(j) for j in np.flatnonzero(view) if j not in matched_tgt],
        pnp=state.pnp, method=method, ambiguous=ambiguous, iterations=state.iterations, notes=notes)


# --- public -----------------------------------------------------------------------------------------------------------

def match_detections(uv, points_body, camera: CameraModel, T_body_cam_nominal=None, *, uv_cov=None, points_cov=None,
                     detection_kinds: Sequence | None = None, target_kinds: Sequence | None = None,
                     target_ids: Sequence | None = None, camera_centre_body=None,
                     options: MatchOptions | None = None) -> MatchResult:
    """Match one image's detections to the body-frame scan targets of one camera, and solve its pose.

    Parameters
    ----------
    uv : (M, 2) float, detected target centres, pixels (OpenCV convention, distorted image)
    points_body : (N, 3) float, scan target centres in the body frame, metres
    camera : the camera's intrinsics
    T_body_cam_nominal : (4, 4) or None, nominal camera pose (maps optical-frame points into the body frame),
        good to about ``options.nominal_rot_rad`` / ``options.nominal_trans_m``. None: P3P search only.
    uv_cov : (M, 2, 2) or None, detection covariances (px^2), passed to :func:`lasercal.solve.pnp.solve_pnp`
    points_cov : (N, 3, 3) or None, target position covariances (m^2), propagated into the pose weights
    detection_kinds, target_kinds : (M,), (N,) sequences of str or None (e.g. "sphere", "circle"); a detection only
        matches a target of the same kind (None matches anything)
    target_ids : (N,) names used in messages (default the indices)
    camera_centre_body : (3,) or None, metres: the centre of the region the search looks for the camera in (radius
        ``options.camera_within_m``); default the nominal position if given, else the body origin
    options : MatchOptions (default ``MatchOptions()``): gates, acceptance, the search's limits, the seed

    Returns
    -------
    MatchResult. Check ``result.ambiguous`` (``result.ok``) before trusting ``pairs``.

    Raises
    ------
    DegenerateError : too few detections or targets, or no pose explains enough of them.
    """
    opt = options if options is not None else MatchOptions()
    uv = np.asarray(uv, dtype=np.float64)
    points_body = np.asarray(points_body, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"{uv.shape=} but expected (M, 2)")
    if points_body.ndim != 2 or points_body.shape[1] != 3:
        raise ValueError(f"{points_body.shape=} but expected (N, 3)")
    if not (np.isfinite(uv).all() and np.isfinite(points_body).all()):
        raise ValueError("uv and points_body must be finite")
    M, N = len(uv), len(points_body)
    if uv_cov is not None:
        uv_cov = np.asarray(uv_cov, dtype=np.float64)
        if uv_cov.shape != (M, 2, 2):
            raise ValueError(f"{uv_cov.shape=} but expected ({M}, 2, 2)")
    if points_cov is not None:
        points_cov = np.asarray(points_cov, dtype=np.float64)
        if points_cov.shape != (N, 3, 3):
            raise ValueError(f"{points_cov.shape=} but expected ({N}, 3, 3)")
    if target_ids is not None and len(target_ids) != N:
        raise ValueError(f"len(target_ids)={len(target_ids)} but there are {N} targets")
    if M < 4 or N < 4:
        raise DegenerateError(f"matching: {M} detection(s) and {N} target(s), but a camera pose needs 4 or more "
                              "of each", fix="capture from where more targets are in view, or add targets")
    thr = float(opt.threshold_px) if opt.threshold_px is not None else default_threshold_px(uv_cov)
    rays = camera.unproject(uv)
    prob = _Problem(uv=uv, uv_und=undistorted_pixels(camera, uv),
                    rays=rays / np.linalg.norm(rays, axis=1, keepdims=True), points_body=points_body,
                    camera=camera, allowed=_kinds_mask(detection_kinds, target_kinds, M, N), uv_cov=uv_cov,
                    points_cov=points_cov, threshold_px=thr, tight_px=2.0 * thr, r_max=_image_r_max(camera),
                    ids=list(target_ids) if target_ids is not None else list(range(N)),
                    min_matches=int(opt.min_matches), max_iterations=int(opt.max_iterations), seed=int(opt.seed))
    notes = []
    if T_body_cam_nominal is not None:
        T_nominal = np.asarray(T_body_cam_nominal, dtype=np.float64)
        best, ties, note = _match_nominal(prob, T_nominal, float(opt.nominal_rot_rad), float(opt.nominal_trans_m))
        notes.append(note)
        if best is not None:
            return _finish(prob, best, ties, "nominal", notes)
        if not opt.use_p3p:
            raise DegenerateError(f"matching: {note}", fix="check the nominal pose and the intrinsics, or allow the "
                                                           "search (MatchOptions.use_p3p)")
    if camera_centre_body is None:
        camera_centre_body = np.zeros(3) if T_body_cam_nominal is None else T_nominal[:3, 3]
    camera_centre_body = np.asarray(camera_centre_body, dtype=np.float64).reshape(3)
    best, ties, note = _match_p3p(prob, int(opt.p3p_min_matches), float(opt.accept_fraction),
                                  float(opt.p3p_time_budget_s), int(opt.p3p_max_triples), camera_centre_body,
                                  None if opt.camera_within_m is None else float(opt.camera_within_m))
    notes.append(note)
    if best is None:
        raise DegenerateError("matching: " + "; ".join(notes),
                              fix="give a nominal pose within about 5 deg / 0.2 m, or capture where 6 or more "
                                  "targets are in view")
    return _finish(prob, best, ties, "p3p", notes)
