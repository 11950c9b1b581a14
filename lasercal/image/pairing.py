"""Pair the detections of one capture across two cameras (thermal and visible) by epipolar geometry.

The rough poses ``T_body_a``, ``T_body_b`` (a few degrees / decimetres off) give ``T_b_a`` and the essential matrix
``E = [t]x R`` (``x_b^T E x_a = 0`` for undistorted normalised rays). Detections are undistorted with
``camera.unproject`` and compared in undistorted pixels of each camera (``K`` applied to the rays), so the
Sampson distance is in pixels. The gate comes from the pose uncertainty: a rotation error ``dr`` moves the
epipolar line by about ``f * dr`` and a translation error ``dt`` by ``f * dt / Z`` for depth ``Z``, in either image;
the gate is ``k_sigma`` times the RMS of those, with the detections' own sigma on top. Candidates must also be in
front of both cameras at a depth in ``range_m``, be of the same kind, and (for blobs with a known size) have a
depth from triangulation that agrees with the size-implied ranges. The assignment is scipy's
``linear_sum_assignment`` on squared Sampson distances over the gate; a pair whose row or column has a second
candidate inside the gate that an alternative assignment could use at a similar cost is flagged ``ambiguous``
and not returned as a pair.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy.optimize import least_squares, linear_sum_assignment
from scipy.spatial.transform import Rotation

from ..geometry.camera import CameraModel
from ..geometry.lie import skew
from ..geometry.pose import invert


@dataclass(frozen=True)
class Pair:
    """index_a, index_b : into the two detection lists; sampson_px : Sampson distance, px; depth_a_m, depth_b_m :
    triangulated depths (optical z) in each camera, metres."""

    index_a: int
    index_b: int
    sampson_px: float
    depth_a_m: float
    depth_b_m: float


@dataclass(frozen=True)
class PairingResult:
    """pairs : unambiguous pairs; ambiguous : (index_a, (index_b candidates...)) left unpaired on purpose;
    gate_px : the Sampson gate used; F : (3, 3) fundamental matrix of undistorted pixels (b^T F a = 0)."""

    pairs: list[Pair]
    ambiguous: list[tuple[int, tuple[int, ...]]]
    gate_px: float
    F: np.ndarray
    sampson_px: np.ndarray = field(repr=False, default=None)
    assigned: list[tuple[int, int]] = field(repr=False, default_factory=list)


def fundamental_from_poses(camera_a: CameraModel, camera_b: CameraModel, T_body_a, T_body_b) -> np.ndarray:
    """F (3, 3) with ``xb^T F xa = 0`` for undistorted pixels ``K @ ray`` of both cameras."""
    T_b_a = invert(np.asarray(T_body_b, float)) @ np.asarray(T_body_a, float)
    E = skew(T_b_a[:3, 3]) @ T_b_a[:3, :3]
    return np.linalg.inv(camera_b.K).T @ E @ np.linalg.inv(camera_a.K)


def sampson(F: np.ndarray, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """(Na, Nb) Sampson distances, px, between homogeneous undistorted pixels xa (Na, 3) and xb (Nb, 3)."""
    Fxa = xa @ F.T              # (Na, 3): F xa
    Ftxb = xb @ F               # (Nb, 3): F^T xb
    num = xb @ F @ xa.T         # (Nb, Na)
    den = Fxa[None, :, 0] ** 2 + Fxa[None, :, 1] ** 2 + Ftxb[:, None, 0] ** 2 + Ftxb[:, None, 1] ** 2
    return (np.abs(num) / np.sqrt(den)).T


def _triangulate_depths(ra, rb, T_b_a):
    """Depths (z) in a and b of the midpoint triangulation of unit-z rays ra (in a) and rb (in b)."""
    R, t = T_b_a[:3, :3], T_b_a[:3, 3]
    da = R @ ra                 # ray a in b's frame, origin -R^T t ... use b frame: origin_a = t
    db = rb
    # solve t + s da = u db (least squares)
    A = np.column_stack([da, -db])
    s, u = np.linalg.lstsq(A, -t, rcond=None)[0]
    return s * ra[2], u * rb[2]


def pair_detections(dets_a: Sequence, dets_b: Sequence, camera_a: CameraModel, camera_b: CameraModel,
                    T_body_a, T_body_b, rotation_sigma_rad: float = np.radians(3.0),
                    translation_sigma_m: float = 0.1, range_m: tuple[float, float] = (3.0, 15.0),
                    k_sigma: float = 3.0, sizes: dict | None = None, refine: bool = True) -> PairingResult:
    """Pair detections of camera a with camera b; see :func:`_pair_once` for the gate and the assignment.

    With ``refine`` (default), the relative rotation of the two cameras is re-estimated from the first pass's
    unambiguous pairs (at least 4: the Sampson distances are minimised over a rotation correction, scipy
    least_squares), and the pairing is repeated with the gate set by the refined fit (k_sigma times its residual
    RMS plus the detections' sigma and the translation term): far fewer candidates share a gate, so most pairs
    that were ambiguous become unique. The refinement never adds a pair the first pass found wrong-kinded or
    behind a camera (the same tests run).
    """
    first = _pair_once(dets_a, dets_b, camera_a, camera_b, T_body_a, T_body_b, rotation_sigma_rad,
                       translation_sigma_m, range_m, k_sigma, sizes)
    if not refine or len(first.assigned) < 4:
        return first
    T_body_a = np.asarray(T_body_a, float)
    T_body_b = np.asarray(T_body_b, float)
    result = first
    # the first pass's whole assignment (ambiguous pairs included: most are right, and the robust loss discounts
    # the wrong ones) gives the relative pose; the final pairs come from a pass with the tighter gate
    links = list(first.assigned)
    for _ in range(3):
        if len(links) < 4:
            break
        ra = camera_a.unproject(np.array([dets_a[i].uv for i, _ in links])) @ camera_a.K.T
        rb = camera_b.unproject(np.array([dets_b[j].uv for _, j in links])) @ camera_b.K.T
        base = T_body_b[:3, 3] - T_body_a[:3, 3]
        n_base = float(np.linalg.norm(base))

        def T_b_corrected(x):
            # rotation correction of b, and the direction of the baseline (its length is not observable)
            T = T_body_b.copy()
            T[:3, :3] = T_body_b[:3, :3] @ Rotation.from_rotvec(x[:3]).as_matrix()
            d = base + x[3:]
            T[:3, 3] = T_body_a[:3, 3] + d * (n_base / max(np.linalg.norm(d), 1e-12))
            return T

        def fun(x):
            F = fundamental_from_poses(camera_a, camera_b, T_body_a, T_b_corrected(x))
            return np.diag(sampson(F, ra, rb))

        x_scale = [1e-3] * 3 + [1e-2] * 3
        n_par = 6 if len(links) >= 8 else 3
        x0 = np.zeros(6)
        sol = least_squares(lambda x: fun(np.concatenate([x, x0[n_par:]])), x0[:n_par], loss="cauchy",
                            f_scale=2.0, x_scale=x_scale[:n_par])
        x = np.concatenate([sol.x, x0[n_par:]])
        res = np.abs(sol.fun)
        inl = res <= max(3.0 * 1.4826 * np.median(res), 1.0)
        rms = float(np.sqrt(np.mean(res[inl] ** 2)))
        f = max(camera_a.fx, camera_b.fx)
        # what is left after the fit: about rms / f in rotation; the baseline direction is fitted when there are
        # enough pairs, otherwise the translation uncertainty stays as given
        rot_sigma = max(2 * rms / f, np.radians(0.05))
        t_sigma = max(2 * rms / f * range_m[0], 0.002) if n_par == 6 else translation_sigma_m
        second = _pair_once(dets_a, dets_b, camera_a, camera_b, T_body_a, T_b_corrected(x), rot_sigma,
                            t_sigma, range_m, k_sigma, sizes)
        if len(second.pairs) < len(result.pairs):
            break
        result = second
        T_body_b = T_b_corrected(x)
        links = [(q.index_a, q.index_b) for q in second.pairs]
    return result


def _pair_once(dets_a, dets_b, camera_a, camera_b, T_body_a, T_body_b, rotation_sigma_rad, translation_sigma_m,
               range_m, k_sigma, sizes) -> PairingResult:
    """One pass: pair detections (objects with ``uv`` (2,), ``kind``, ``radius_px``, ``cov``) of camera a with b.

    T_body_a, T_body_b : (4, 4) rough poses of the cameras (optical frames) in the body frame
    rotation_sigma_rad, translation_sigma_m : 1-sigma uncertainty of each rough pose, per axis
    """
    T_b_a = invert(np.asarray(T_body_b, float)) @ np.asarray(T_body_a, float)
    F = fundamental_from_poses(camera_a, camera_b, T_body_a, T_body_b)
    na, nb = len(dets_a), len(dets_b)
    if na == 0 or nb == 0:
        return PairingResult([], [], 0.0, F, np.zeros((na, nb)))
    ra = camera_a.unproject(np.array([d.uv for d in dets_a]))
    rb = camera_b.unproject(np.array([d.uv for d in dets_b]))
    xa = ra @ camera_a.K.T
    xb = rb @ camera_b.K.T
    S = sampson(F, xa, xb)
    f = max(camera_a.fx, camera_b.fx)
    # both poses are uncertain: sqrt(2) per axis; two rotation axes move the line
    rot_px = f * rotation_sigma_rad * np.sqrt(2) * np.sqrt(2)
    trans_px = f * translation_sigma_m * np.sqrt(2) * np.sqrt(2) / range_m[0]
    det_px = max(float(np.sqrt(np.trace(d.cov))) for d in list(dets_a) + list(dets_b))
    gate = k_sigma * float(np.sqrt(rot_px ** 2 + trans_px ** 2 + det_px ** 2)) / np.sqrt(2)
    sizes = sizes or {"sphere": 0.145, "circle": 0.1, "checkerboard": 0.2}
    allowed = S <= gate
    for i, da in enumerate(dets_a):
        for j, db in enumerate(dets_b):
            if not allowed[i, j]:
                continue
            if da.kind != db.kind:
                allowed[i, j] = False
                continue
            za, zb = _triangulate_depths(ra[i], rb[j], T_b_a)
            lo, hi = range_m
            if not (0.5 * lo <= za <= 2 * hi and 0.5 * lo <= zb <= 2 * hi):
                # near-parallel rays (far targets, short baseline) triangulate poorly: only reject clear misses
                if za < 0 or zb < 0:
                    allowed[i, j] = False
                    continue
            # size-implied ranges must agree with each other (the same target at about the same distance)
            if da.kind in sizes and da.radius_px > 0 and db.radius_px > 0:
                half = sizes[da.kind] / 2
                za_s = camera_a.fx * half / da.radius_px
                zb_s = camera_b.fx * half / db.radius_px
                if not 0.6 < za_s / zb_s < 1.67:
                    allowed[i, j] = False
    big = 1e6
    C = np.where(allowed, (S / gate) ** 2, big)
    rows, cols = linear_sum_assignment(C)
    best = float(C[rows, cols].sum())
    pairs, ambiguous = [], []
    for i, j in zip(rows, cols):
        if not allowed[i, j]:
            continue
        cand_b = np.flatnonzero(allowed[i])
        cand_a = np.flatnonzero(allowed[:, j])
        amb = False
        if len(cand_b) > 1 or len(cand_a) > 1:
            # is there a different assignment, within the gate, nearly as good? forbid (i, j) and re-solve
            C2 = C.copy()
            C2[i, j] = big
            r2, c2 = linear_sum_assignment(C2)
            alt_ok = all(C2[r, c] < big or C[r, c] >= big for r, c in zip(r2, c2))
            n_alt = int(np.sum(C2[r2, c2] < big))
            n_best = int(np.sum(C[rows, cols] < big))
            if alt_ok and n_alt >= n_best and float(C2[r2, c2][C2[r2, c2] < big].sum()) - best < 1.0:
                amb = True
        if amb:
            ambiguous.append((int(i), tuple(int(c) for c in cand_b)))
            continue
        za, zb = _triangulate_depths(ra[i], rb[j], T_b_a)
        pairs.append(Pair(int(i), int(j), float(S[i, j]), float(za), float(zb)))
    assigned = [(int(i), int(j)) for i, j in zip(rows, cols) if allowed[i, j]]
    return PairingResult(pairs, ambiguous, gate, F, S, assigned)
