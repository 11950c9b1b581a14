"""The small camera rotation that best lays a scan's edges onto an image's own edges, with its uncertainty.

Inputs are arrays: the camera model and pose, edge points in the body frame (from the scan: depth discontinuities
and intensity edges, lasercal.scan.edges) with a point across each edge, and the image's edgels (sub-pixel
positions and gradient directions, lasercal.image.edges). The unknown is ``w`` (3,), a rotation of the camera
about its own centre in body axes (FORMATS.md's per-axis deviation: ``R_body_cam' = Rot(w) @ R_body_cam``; the
camera centre does not move: at 5-15 m a centimetre of translation is a fraction of the rotation's effect, and a
rotation is what drifts).

Procedure (as Levinson and Thrun's edge alignment, refined to sub-pixel as a chamfer/ICP fit):

1. project the edge points and their across-points (lens model applied) and the Jacobian of each pixel with
   respect to ``w``; keep one point per :data:`DECIMATE_PX` cell (scan edges are denser than pixels along an edge,
   and neighbouring points would count the same image noise twice);
2. coarse search: the image shifts (integer pixels within the search radius) that minimise the mean truncated
   squared distance to the nearest edgel (an OpenCV distance transform of the edgel map), turned into rotations;
3. fine fit, from zero and from the two best shifts (the one with the most points ending within :data:`MATCH_PX`
   of an edgel wins, zero unless beaten by :data:`SWITCH_MARGIN`): iterate association and Gauss-Newton. Each point is
   paired with the nearest edgel within a gate whose
   gradient is not across the scan edge's image direction (:data:`NORMAL_COS_MIN`); the residual is the point's
   distance to the edgel's line (along the edgel's normal); Tukey weights on a robust scale; the gate shrinks to
   :data:`GATE_SIGMAS` scales. The last step re-projects exactly.
4. uncertainty: the cluster-robust (sandwich) covariance with clusters of :data:`CLUSTER_PX` pixels, so residuals
   that share a cause (one edge's blur, one object's parallax) count once per cluster, not once per point.

``edge_rms_px`` is the RMS of the final inliers' distances at ``w = 0``: how far the calibration itself puts the
scan's edges from the image's (the diagnostic users quote; 5-7 px medians are reported for poorly calibrated
rigs on real natural scenes).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry.camera import CameraModel

DECIMATE_PX = 1.0
"""One edge point per cell of this size (pixels)."""
CLUSTER_PX = 40
"""Cell size (pixels) of the clusters of the robust covariance: a few edge blurs and a short run of one edge."""
NORMAL_COS_MIN = 0.5
"""An edgel is a candidate for a scan edge point only if its gradient is within 60 deg of the scan edge's normal
in the image (the direction from the edge point to its across-point)."""
TUKEY_C = 4.685
"""Tukey biweight constant (95 % efficiency under Gaussian noise), in robust scales."""
GATE_START_PX = 3.0
"""Association gate after the coarse search (its step is one pixel)."""
GATE_SIGMAS = 3.0
"""Final gate in robust scales of the residuals (at least MIN_GATE_PX)."""
MIN_GATE_PX = 1.0
MIN_SCALE_PX = 0.15
"""Floor of the robust residual scale (sub-pixel edgels of synthetic images can agree to a few hundredths)."""
MATCH_PX = 1.0
"""Candidate solutions (from zero and from the best coarse shifts) are compared by how many points end within 1 px
of a compatible edgel."""
SWITCH_MARGIN = 0.5
"""A solution away from zero correction replaces the one from zero only with 50 % more such matches (a scene with
few or repetitive edges can score almost as well several pixels off: the calibration is the better prior; a real
error beyond the association gate leaves the fit from zero with few matches)."""
COARSE_TRUNCATE_PX = 4.0
"""Distances beyond this count as this in the coarse search (an unmatched point costs the same anywhere)."""


@dataclass(frozen=True)
class AlignOptions:
    """search_px : radius of the coarse search (pixels); iterations : Gauss-Newton steps; min_points : fewest
    inliers for a result."""

    search_px: float = 12.0
    iterations: int = 15
    min_points: int = 40


@dataclass(frozen=True, eq=False)
class EdgeAlignment:
    """Result of :func:`align_edges`.

    correction_rad : (3,) rotation [roll, pitch, yaw] about body axes that moves the calibrated camera onto the
        image (``R_body_cam_true ~ Rot(w) @ R_body_cam``)
    cov : (3, 3) its covariance (cluster-robust), rad^2
    edge_rms_px : RMS distance of the inliers to the image edges at the calibrated pose (w = 0)
    edge_rms_corrected_px : the same after the correction
    median_px : median distance at w = 0
    n_points : edge points in the image (after decimation); n_inliers : used in the final fit; n_clusters
    inlier_uv : (n_inliers, 2) the inliers' pixels at w = 0 (for overlays); inlier_uv_corrected : after the
        correction; residual_px : (n_inliers,) their signed distances after the correction
    ok : a result was obtained; reason : why not
    """

    correction_rad: np.ndarray
    cov: np.ndarray
    edge_rms_px: float
    edge_rms_corrected_px: float
    median_px: float
    n_points: int
    n_inliers: int
    n_clusters: int
    inlier_uv: np.ndarray
    inlier_uv_corrected: np.ndarray
    residual_px: np.ndarray
    ok: bool = True
    reason: str = ""

    @property
    def sigma_rad(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.cov), 0.0))


def _failed(reason: str, n_points: int = 0) -> EdgeAlignment:
    nan3 = np.full(3, np.nan)
    return EdgeAlignment(nan3, np.full((3, 3), np.nan), float("nan"), float("nan"), float("nan"), n_points, 0, 0,
                         np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), ok=False, reason=reason)


def _decimate(uv: np.ndarray, cell: float) -> np.ndarray:
    """Indices of one point per ``cell``-sized pixel cell (the first in input order)."""
    key = np.floor(uv / cell).astype(np.int64)
    key = key[:, 0] * 1_000_003 + key[:, 1]
    _, first = np.unique(key, return_index=True)
    return np.sort(first)


def _coarse_shifts(uv: np.ndarray, dist: np.ndarray, radius: int, n_best: int = 2) -> list[np.ndarray]:
    """The ``n_best`` integer shifts (du, dv) within ``radius`` of lowest mean truncated squared distance to the
    edgels (local minima of the cost, at least 3 px apart), best first."""
    H, W = dist.shape
    u0 = np.rint(uv[:, 0]).astype(np.int64)
    v0 = np.rint(uv[:, 1]).astype(np.int64)
    d2 = np.minimum(dist, COARSE_TRUNCATE_PX) ** 2
    outside = COARSE_TRUNCATE_PX ** 2
    n = 2 * radius + 1
    cost = np.empty((n, n))
    for i, dv in enumerate(range(-radius, radius + 1)):
        v = v0 + dv
        vin = (v >= 0) & (v < H)
        for j, du in enumerate(range(-radius, radius + 1)):
            u = u0 + du
            ok = vin & (u >= 0) & (u < W)
            cost[i, j] = (d2[v[ok], u[ok]].sum() + outside * (len(u) - ok.sum())) / len(u)
    out = []
    order = np.argsort(cost, axis=None, kind="stable")
    for k in order:
        i, j = divmod(int(k), n)
        sh = np.array([j - radius, i - radius], float)
        if all(np.abs(sh - o).max() >= 3 for o in out):
            out.append(sh)
        if len(out) == n_best:
            break
    return out


def _associate(uv, d_img, edgels, tree, gate):
    """Nearest edgel within ``gate`` whose gradient is compatible with each point's edge direction: (has (M,),
    edgel uv (M, 2), edgel normal (M, 2))."""
    rows = np.arange(len(uv))
    dd, ii = tree.query(uv, k=4, distance_upper_bound=gate)
    cand_n = edgels.normal[np.minimum(ii, edgels.n - 1)]
    good = np.isfinite(dd) & (np.abs(np.einsum("nkj,nj->nk", cand_n, d_img)) >= NORMAL_COS_MIN)
    pick = np.argmax(good, axis=1)          # the nearest compatible of the 4 nearest
    has = good[rows, pick]
    idx = np.where(has, ii[rows, pick], 0)
    return has, edgels.uv[idx], edgels.normal[idx]


def _fine_fit(camera, T_body_cam, p, uv0, J, d_img, edgels, tree, w, options):
    """Association and Gauss-Newton from ``w``, re-linearised twice. Returns (w, edgel uv, edgel normals, inliers,
    scale, matches within MATCH_PX at the end) or None when too few points match."""
    gate, scale = GATE_START_PX, 1.0
    per_pass = max(options.iterations // 3, 2)
    for outer in range(3):
        uv_lin, J_lin = _project(camera, T_body_cam, p, w) if outer or np.any(w) else (uv0, J)
        base_w = w.copy()
        for it in range(per_pass):
            uv = uv_lin + np.einsum("nij,j->ni", J_lin, w - base_w)
            has, e_uv, e_n = _associate(uv, d_img, edgels, tree, gate)
            if int(has.sum()) < options.min_points:
                return None
            r = np.einsum("ni,ni->n", uv - e_uv, e_n)
            a = np.einsum("nij,ni->nj", J_lin, e_n)          # d r / d w
            scale = max(1.4826 * float(np.median(np.abs(r[has]))), MIN_SCALE_PX)
            u = r / (TUKEY_C * scale)
            wt = np.where(has & (np.abs(u) < 1), (1 - u ** 2) ** 2, 0.0)
            H = (a * wt[:, None]).T @ a
            try:
                step = -np.linalg.solve(H + 1e-12 * np.trace(H) * np.eye(3), (a * wt[:, None]).T @ r)
            except np.linalg.LinAlgError:
                return None
            w = w + step
            inl = wt > 0
            if outer or it >= 1:
                gate = max(GATE_SIGMAS * scale, MIN_GATE_PX)
    uv_end, _ = _project(camera, T_body_cam, p, w)
    has, _, e_n_end = _associate(uv_end, d_img, edgels, tree, MATCH_PX)
    return w, e_uv, e_n, inl, scale, int(has.sum())


def _project(camera, T_body_cam, points_body, w):
    from scipy.spatial.transform import Rotation

    from ..geometry.projection import projection_jacobian_rotation

    T = np.array(T_body_cam, dtype=np.float64)
    T[:3, :3] = Rotation.from_rotvec(w).as_matrix() @ T[:3, :3]
    return projection_jacobian_rotation(camera, T, points_body)


def align_edges(camera: CameraModel, T_body_cam, edge_points_body, across_body, edgels,
                options: AlignOptions = AlignOptions()) -> EdgeAlignment:
    """Fit the rotation correction of one image (see the module docstring).

    camera : lens model; T_body_cam : (4, 4) calibrated pose; edge_points_body, across_body : (M, 3) body frame,
    already reduced to the points the camera sees (not occluded); edgels : lasercal.image.edges.Edgels.
    """
    from scipy.spatial import cKDTree

    from ..geometry.projection import project_many, transform_to_camera

    p = np.asarray(edge_points_body, dtype=np.float64).reshape(-1, 3)
    x = np.asarray(across_body, dtype=np.float64).reshape(-1, 3)
    if edgels.n < options.min_points:
        return _failed(f"{edgels.n} image edgels (fewer than {options.min_points}): the image shows too few edges")
    T_cam_body = np.linalg.inv(np.asarray(T_body_cam, dtype=np.float64))
    uv_p, ok_p = project_many(camera, transform_to_camera(T_cam_body, p, np.float64), np.float64)
    uv_x, ok_x = project_many(camera, transform_to_camera(T_cam_body, x, np.float64), np.float64)
    inside = ok_p & ok_x & camera.in_image(uv_p, margin_px=2.0)
    sel = np.flatnonzero(inside)
    if sel.size:
        sel = sel[_decimate(uv_p[sel], DECIMATE_PX)]
    n_points = int(sel.size)
    if n_points < options.min_points:
        return _failed(f"{n_points} scan edge points in the image (fewer than {options.min_points}): too few edges "
                       "in view", n_points)
    p, uv0 = p[sel], uv_p[sel]
    d_img = uv_x[sel] - uv0
    d_img /= np.maximum(np.linalg.norm(d_img, axis=1, keepdims=True), 1e-9)
    _, J = _project(camera, T_body_cam, p, np.zeros(3))

    # --- coarse: image shifts on the distance transform; the fine fit from zero and from the best shift ------------
    dist = cv2.distanceTransform((1 - edgels.mask()).astype(np.uint8), cv2.DIST_L2, 3)
    shifts = _coarse_shifts(uv0, dist, int(np.ceil(options.search_px)))
    tree = cKDTree(edgels.uv)
    best = None
    for shift in [np.zeros(2)] + [sh for sh in shifts if np.any(sh)]:
        w0 = np.linalg.lstsq(J.reshape(-1, 3), np.tile(shift, len(p)), rcond=None)[0] if np.any(shift) \
            else np.zeros(3)
        fit = _fine_fit(camera, T_body_cam, p, uv0, J, d_img, edgels, tree, w0, options)
        if fit is not None and (best is None or fit[-1] > best[-1] * (1 + SWITCH_MARGIN)):
            best = fit
    if best is None:
        return _failed(f"fewer than {options.min_points} scan edge points matched an image edge", n_points)
    w, e_uv, e_n, inl, scale, _ = best

    # --- final residuals and the cluster-robust covariance ----------------------------------------------------------
    uv_w, J_w = _project(camera, T_body_cam, p, w)
    r = np.einsum("ni,ni->n", uv_w - e_uv, e_n)
    a = np.einsum("nij,ni->nj", J_w, e_n)
    u = r / (TUKEY_C * scale)
    wt = np.where(inl & (np.abs(u) < 1), (1 - u ** 2) ** 2, 0.0)
    inl = wt > 0
    n_in = int(inl.sum())
    if n_in < options.min_points:
        return _failed(f"{n_in} inliers after the fit (fewer than {options.min_points})", n_points)
    H = (a[inl] * wt[inl, None]).T @ a[inl]
    try:
        Hinv = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return _failed("the matched edges do not determine the rotation (degenerate)", n_points)
    cell = np.floor(uv0[inl] / CLUSTER_PX).astype(np.int64)
    ckey = cell[:, 0] * 100_003 + cell[:, 1]
    _, cid = np.unique(ckey, return_inverse=True)
    G = int(cid.max()) + 1
    score = a[inl] * (wt[inl] * r[inl])[:, None]
    S = np.zeros((G, 3))
    np.add.at(S, cid, score)
    meat = S.T @ S * (G / max(G - 3, 1))
    cov = Hinv @ meat @ Hinv
    r0 = np.einsum("ni,ni->n", uv0 - e_uv, e_n)
    return EdgeAlignment(correction_rad=w, cov=cov, edge_rms_px=float(np.sqrt(np.mean(r0[inl] ** 2))),
                         edge_rms_corrected_px=float(np.sqrt(np.mean(r[inl] ** 2))),
                         median_px=float(np.median(np.abs(r0[inl]))), n_points=n_points, n_inliers=n_in,
                         n_clusters=G, inlier_uv=uv0[inl], inlier_uv_corrected=uv_w[inl], residual_px=r[inl])
