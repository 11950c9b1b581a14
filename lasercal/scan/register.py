"""Register scan targets to the robot's body frame through the body-fixed fiducials (spheres on the hull).

Frames: ``points_scan`` / ``targets_scan`` are in the scan frame (the scan file's own frame, possibly UTM-scale
coordinates: float64 throughout, and every fit runs about a local origin so that eastings of 500 km do not cancel);
``fiducials_body`` are the CAD / total-station coordinates in the body frame. The result ``T_body_scan`` (4, 4) maps
scan points into the body frame, ``p_body = T_body_scan @ p_scan``.

Three steps, each a pure function on arrays (no files, no printing):

- :func:`match_fiducials` finds which scan targets are fiducials from the distance pattern alone (no initial
  guess): fiducial triangles are looked up among the scan's target triangles through a sorted table of pairwise
  distances, each candidate gives a rigid hypothesis, the hypothesis that explains most fiducials (then the lowest
  RMS) wins. A second hypothesis with as many fiducials, a comparable RMS and a different transform means the
  layout (or its visible part) is symmetric: that raises :class:`DegenerateError` naming the fiducial to move.
- :func:`fit_rigid` is the weighted least-squares fit with the full 3x3 target covariances and the covariance of
  ``T_body_scan`` in the per-axis deviation of FORMATS.md.
- :func:`register_scan` does both and returns a :class:`Registration` with its diagnostics and warnings.

Noise model and tolerances: sphere centres from a terrestrial scanner carry about 0.5-1 mm per axis, CAD or total
station coordinates about 1 mm. A distance between two targets then has a standard deviation of about
``sqrt(2 (0.7^2 + 1^2)) = 1.7 mm``; the default matching tolerance ``tol_m = 0.010`` is about 6 of those, so true
matches are never missed while random scene targets rarely fit a fiducial triangle. Scale it with the noise
(``tol_m ~ 6 sqrt(2 (sigma_scan^2 + sigma_body^2))``), and never below about 4 mm.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from itertools import combinations
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import DegenerateError
from ..geometry.pose import T_from_R_t, skew

DEFAULT_TOL_M = 0.010
"""Matching tolerance on distances and on fiducial positions (metres), about 6 sigma of a distance (see above)."""

COLLINEAR_RMS_M = 0.005
"""Points whose RMS distance from their best-fit line is below this are collinear (rotation about it unknown)."""

AMBIGUITY_TRANSLATION_M = 0.005
AMBIGUITY_ROTATION_RAD = 0.005
"""Two registrations closer than this (at the fiducials, and in rotation) are the same one, not an ambiguity."""

AMBIGUITY_RMS_RATIO = 3.0
"""A rival with as many fiducials and an RMS below this times the best one's (or below tol_m / 3) is ambiguous."""

OUTLIER_SIGMA = 4.0
"""A matched fiducial whose Mahalanobis residual exceeds this is reported in the warnings."""

NEAR_MISS_M = 0.10
"""An unmatched fiducial with a scan target this close to its predicted place is reported (moved? wrong CAD?)."""


# --- helpers ----------------------------------------------------------------------------------------------------------

def _points(a, name: str) -> np.ndarray:
    p = np.asarray(a, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name}.shape={p.shape} but expected (N, 3)")
    if not np.isfinite(p).all():
        raise ValueError(f"{name} holds NaN or inf")
    return p


def _kabsch_batch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unweighted rigid fits ``dst ~ R @ src + t`` of H point sets at once: (H, K, 3) each -> R (H, 3, 3), t (H, 3).

    Hand-written rather than pycolmap's ``estimate_rigid3d`` (one set per call) because matching fits thousands of
    triangles: one batched SVD is ~100x faster than a Python loop of library calls.
    """
    cs, cd = src.mean(axis=1), dst.mean(axis=1)
    C = np.einsum("hki,hkj->hij", dst - cd[:, None], src - cs[:, None])
    U, _, Vt = np.linalg.svd(C)
    d = np.sign(np.linalg.det(U @ Vt))
    d[d == 0] = 1.0
    U = U.copy()
    U[:, :, 2] *= d[:, None]
    R = U @ Vt
    return R, cd - np.einsum("hij,hj->hi", R, cs)


def _line_check(points: np.ndarray, ids: Sequence[str]) -> None:
    """Raise :class:`DegenerateError` if ``points`` (N, 3) are fewer than 3 or collinear."""
    if len(points) < 3:
        raise DegenerateError(f"only {len(points)} fiducial(s) ({', '.join(ids) or 'none'}): a rigid fit needs 3 "
                              "that are not on one line", fix="make at least 3 fiducials visible to the scanner")
    centred = points - points.mean(axis=0)
    _, s, Vt = np.linalg.svd(centred, full_matrices=False)
    off_line_rms = s[1] / np.sqrt(len(points))
    if off_line_rms < COLLINEAR_RMS_M or s[1] < 1e-3 * s[0]:
        along = centred @ Vt[0]
        a, b = (ids[k] for k in sorted((int(np.argmin(along)), int(np.argmax(along)))))
        raise DegenerateError(f"fiducials {', '.join(ids)} are collinear (RMS {off_line_rms * 1e3:.2f} mm off one "
                              "line): the rotation about that line is not determined",
                              fix=f"add a fiducial off the line through {a}-{b} (at least 0.1 m off it)")


def _ids(fiducial_ids, m: int) -> list[str]:
    if fiducial_ids is None:
        return [f"#{i}" for i in range(m)]
    ids = [str(i) for i in fiducial_ids]
    if len(ids) != m:
        raise ValueError(f"len(fiducial_ids)={len(ids)} but there are {m} fiducials")
    return ids


# --- matching ---------------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class FiducialMatch:
    """Which scan targets are the fiducials.

    ``matches``: {fiducial index: scan target index}; ``T_body_scan`` (4, 4) the unweighted fit on them;
    ``rms_m`` its RMS 3D residual (m); ``n_hypotheses``: distinct registrations considered;
    ``runner_up``: (fiducials explained, RMS m) of the best different registration, or None.
    """

    matches: dict[int, int]
    T_body_scan: np.ndarray
    rms_m: float
    n_hypotheses: int
    runner_up: tuple[int, float] | None = None


@dataclass(frozen=True, eq=False)
class _Hypothesis:
    matches: dict[int, int]   # fiducial index -> scan index
    R: np.ndarray             # local: fid_local = R @ scan_local + t
    t: np.ndarray
    rms_m: float


def _assign(pred_scan: np.ndarray, q: np.ndarray, tol: float) -> dict[int, int]:
    """One-to-one nearest assignment of predicted fiducials (M, 3) to scan targets (N, 3) within ``tol``."""
    d = np.linalg.norm(pred_scan[:, None, :] - q[None, :, :], axis=2)
    nearest = d.argmin(axis=1)
    best = d[np.arange(len(d)), nearest]
    out: dict[int, int] = {}
    taken: dict[int, int] = {}
    for f in np.argsort(best):
        if best[f] >= tol:
            break
        s = int(nearest[f])
        if s in taken:
            continue  # another fiducial is closer to this target
        taken[s] = int(f)
        out[int(f)] = s
    return dict(sorted(out.items()))


def _refine(matches: dict[int, int], q: np.ndarray, fb: np.ndarray, tol: float) -> _Hypothesis | None:
    """Refit on the matches and re-assign every fiducial within ``tol`` until the match set is stable."""
    for _ in range(6):
        if len(matches) < 3:
            return None
        f_idx, s_idx = np.array(list(matches)), np.array(list(matches.values()))
        R, t = _kabsch_batch(q[s_idx][None], fb[f_idx][None])
        R, t = R[0], t[0]
        new = _assign((fb - t) @ R, q, tol)  # fiducials predicted in the scan's local frame: R^T (fb - t)
        if new == matches:
            break
        matches = new
    if len(matches) < 3:
        return None
    f_idx, s_idx = np.array(list(matches)), np.array(list(matches.values()))
    res = q[s_idx] @ R.T + t - fb[f_idx]
    return _Hypothesis(matches, R, t, float(np.sqrt(np.mean(np.sum(res ** 2, axis=1)))))


def _triangle_height(a, b, c) -> float:
    """Smallest height of the triangle abc (m): how far it is from degenerate."""
    area2 = np.linalg.norm(np.cross(b - a, c - a))
    return area2 / max(np.linalg.norm(b - a), np.linalg.norm(c - a), np.linalg.norm(c - b))


def _differ(h1: _Hypothesis, h2: _Hypothesis, q: np.ndarray) -> tuple[bool, float, float]:
    """Whether two hypotheses are different registrations; also (max displacement at h1's targets m, angle rad)."""
    pts = q[list(h1.matches.values())]
    disp = np.max(np.linalg.norm(pts @ h1.R.T + h1.t - (pts @ h2.R.T + h2.t), axis=1))
    angle = Rotation.from_matrix(h1.R @ h2.R.T).magnitude()
    return bool(disp > AMBIGUITY_TRANSLATION_M or angle > AMBIGUITY_ROTATION_RAD), float(disp), float(angle)


def match_fiducials(points_scan, fiducials_body, tol_m: float = DEFAULT_TOL_M,
                    fiducial_ids: Sequence[str] | None = None) -> FiducialMatch:
    """Find the robot's fiducials among the scan targets by their distance pattern (no initial guess).

    Parameters
    ----------
    points_scan : (N, 3) float
        Target centres in the scan frame (m), fiducials and scene targets mixed, any order; UTM scale is fine.
    fiducials_body : (M, 3) float
        Fiducial coordinates in the body frame (m), M >= 3, not collinear.
    tol_m : float
        Tolerance (m) on triangle side lengths and on fiducial positions after the fit. About 6 sigma of a
        target-to-target distance: ``6 * sqrt(2 * (sigma_scan**2 + sigma_body**2))``; the default 10 mm suits
        sphere centres of 0.5-1 mm and CAD coordinates of ~1 mm.
    fiducial_ids : sequence of str, optional
        Names used in error messages (default ``#0, #1, ...``).

    Returns
    -------
    FiducialMatch
        ``matches`` {fiducial index: scan index} for at least 3 fiducials, and the unweighted ``T_body_scan``.

    Raises
    ------
    DegenerateError
        Fewer than 3 fiducials or targets; a collinear layout; no three targets fit any fiducial triangle; the
        visible fiducials are collinear; or the layout (or its visible part) is symmetric, so that two different
        registrations fit equally well (the message names the fiducial to move and by how much).
    """
    P = _points(points_scan, "points_scan")
    F = _points(fiducials_body, "fiducials_body")
    ids = _ids(fiducial_ids, len(F))
    tol = float(tol_m)
    if not tol > 0:
        raise ValueError(f"tol_m={tol_m} must be positive")
    _line_check(F, ids)
    n, m = len(P), len(F)
    if n < 3:
        raise DegenerateError(f"only {n} scan target(s): at least 3 fiducials must be found in the scan",
                              fix="check the target detection (lasercal scan-targets) and that the fiducials are "
                                  "visible from the scanner")
    q = P - P.mean(axis=0)          # local scan coordinates: UTM eastings would cancel in every difference
    fb = F - F.mean(axis=0)
    Ds = np.linalg.norm(q[:, None] - q[None], axis=2)
    Df = np.linalg.norm(fb[:, None] - fb[None], axis=2)

    # Every ordered scan pair, sorted by length: a fiducial edge looks up its candidates by binary search.
    a_all, b_all = np.nonzero(~np.eye(n, dtype=bool))
    d_all = Ds[a_all, b_all]
    order = np.argsort(d_all, kind="stable")
    a_all, b_all, d_all = a_all[order], b_all[order], d_all[order]

    fid_triples, scan_triples, thin_hits = [], [], []
    for i, j, k in combinations(range(m), 3):
        thin = _triangle_height(fb[i], fb[j], fb[k]) < 2 * tol
        lo, hi = np.searchsorted(d_all, [Df[i, j] - tol, Df[i, j] + tol])
        if lo == hi:
            continue
        A, B = a_all[lo:hi], b_all[lo:hi]
        ok = (np.abs(Ds[A] - Df[i, k]) < tol) & (np.abs(Ds[B] - Df[j, k]) < tol)
        ok[np.arange(len(A)), A] = False
        ok[np.arange(len(A)), B] = False
        ka, c = np.nonzero(ok)
        if not len(ka):
            continue
        if thin:  # the rotation about a thin triangle's long side is noise: no hypothesis, but remember it
            thin_hits.append((i, j, k))
            continue
        fid_triples.append(np.tile([i, j, k], (len(ka), 1)))
        scan_triples.append(np.column_stack([A[ka], B[ka], c]))

    if not fid_triples:
        if thin_hits:
            i, j, k = thin_hits[0]
            raise DegenerateError(f"only fiducials that are nearly on one line ({ids[i]}, {ids[j]}, {ids[k]}) were "
                                  "found in the scan: the rotation about that line is not determined",
                                  fix=f"add a fiducial off the line through {ids[i]}-{ids[k]} or make another one "
                                      "visible to the scanner")
        raise DegenerateError(f"no three of the {n} scan targets match the distances between any three of the {m} "
                              f"fiducials (within {tol * 1e3:.0f} mm)",
                              fix="check that the fiducials are visible and detected (lasercal scan-targets), that "
                                  "their coordinates in the robot file are body-frame metres, and the tolerance")
    fid_triples = np.concatenate(fid_triples)
    scan_triples = np.concatenate(scan_triples)

    # One rigid hypothesis per triangle match; loose first assignment (a small triangle extrapolates badly).
    nearest = []
    chunk = max(1, 2_000_000 // (m * n))                             # bound the (H, M, N) distance block
    for h0 in range(0, len(fid_triples), chunk):
        R, t = _kabsch_batch(q[scan_triples[h0:h0 + chunk]], fb[fid_triples[h0:h0 + chunk]])
        pred = np.einsum("hmj,hji->hmi", fb[None] - t[:, None], R)    # R^T (fb - t): fiducials in local scan
        d = np.linalg.norm(pred[:, :, None, :] - q[None, None], axis=3)
        nearest.append(np.where(d.min(axis=2) < 2 * tol, d.argmin(axis=2), -1))
    nearest = np.concatenate(nearest)
    seeds = {}
    for row in np.unique(nearest, axis=0):
        matches = {f: int(s) for f, s in enumerate(row) if s >= 0}
        if len(matches) >= 3 and len(set(matches.values())) == len(matches):
            seeds[tuple(row)] = matches

    hyps: dict[tuple, _Hypothesis] = {}
    for matches in seeds.values():
        h = _refine(matches, q, fb, tol)
        if h is not None:
            hyps.setdefault(tuple(sorted(h.matches.items())), h)
    if not hyps:
        raise DegenerateError(f"fiducial triangles match scan targets, but no registration puts 3 fiducials within "
                              f"{tol * 1e3:.0f} mm of targets", fix="check the fiducial coordinates and the tolerance")

    ranked = sorted(hyps.values(), key=lambda h: (-len(h.matches), h.rms_m))
    best = ranked[0]
    rivals, runner_up = [], None
    for h in ranked[1:]:
        different, _, _ = _differ(best, h, q)
        if not different:
            continue
        if runner_up is None:
            runner_up = (len(h.matches), h.rms_m)
        if len(h.matches) == len(best.matches) and h.rms_m <= max(AMBIGUITY_RMS_RATIO * best.rms_m, tol / 3):
            rivals.append(h)
    if rivals:
        raise _ambiguity_error(best, rivals, fb, q, ids, tol)

    # fb = R q + t with q = P - mean(P), fb = F - mean(F), hence F = R P + (mean(F) + t - R mean(P)).
    T_body_scan = T_from_R_t(best.R, F.mean(axis=0) + best.t - best.R @ P.mean(axis=0))
    return FiducialMatch(best.matches, T_body_scan, best.rms_m, len(hyps), runner_up)


def _cycles(perm: dict[int, int], ids: Sequence[str]) -> str:
    """{a: b, b: a, c: d, d: e, e: c} -> 'F1<->F2, F3->F4->F5->F3'."""
    seen, parts = set(), []
    for start in perm:
        if start in seen or perm[start] == start:
            continue
        cyc, f = [], start
        while f not in seen and f in perm:
            seen.add(f)
            cyc.append(f)
            f = perm[f]
        if len(cyc) == 2 and f == cyc[0]:
            parts.append("<->".join(ids[c] for c in sorted(cyc)))
        else:
            parts.append("->".join(ids[c] for c in cyc + ([f] if f in perm else [])))
    return ", ".join(parts)


def _ambiguity_error(best: _Hypothesis, rivals: list[_Hypothesis], fb: np.ndarray, q: np.ndarray,
                     ids: Sequence[str], tol: float) -> DegenerateError:
    """The error for a symmetric layout: which fiducials swap, which one to move, how far and which way."""
    target_of = best.matches
    fid_of = {s: f for f, s in target_of.items()}
    conflicts: Counter = Counter()
    fixed_by: dict[int, list[np.ndarray]] = {f: [] for f in target_of}   # rotation axes of rivals that fix f
    descriptions = []
    for h in rivals:
        perm = {}
        for f, s in h.matches.items():
            if target_of.get(f) != s:
                conflicts[f] += 1
                if s in fid_of:
                    perm[fid_of[s]] = f   # best's F(fid_of[s]) target is taken by F(f) in the rival
        rotvec = Rotation.from_matrix(h.R @ best.R.T).as_rotvec()   # the layout's symmetry, in the body frame
        for f in target_of:
            if h.matches.get(f) == target_of[f] and np.linalg.norm(rotvec) > 0:
                fixed_by[f].append(rotvec / np.linalg.norm(rotvec))
        _, _, angle = _differ(best, h, q)
        swaps = _cycles(perm, ids) if perm else "other scan targets"
        descriptions.append(f"{swaps} (turned {np.degrees(angle):.1f} deg, RMS {h.rms_m * 1e3:.1f} mm)")
    # Move the fiducial that takes part in most of the rival registrations (ties: file order).
    candidates = sorted(target_of, key=lambda f: (-conflicts[f], f))
    move = candidates[0]
    others = [f for f in target_of if f != move]
    # Direction: one that changes its distances to the other matched fiducials most (top right-singular vector;
    # moving a corner of a flat rectangle along the plane's normal would barely change any distance), kept off
    # the axes of the symmetries that leave it in place (moving a square's corner along its diagonal keeps the
    # flip about that diagonal).
    units = fb[others] - fb[move]
    units /= np.linalg.norm(units, axis=1, keepdims=True)
    basis = np.eye(3)
    if fixed_by[move]:
        _, sv, Vt = np.linalg.svd(np.array(fixed_by[move]))
        rank = int(np.sum(sv > 1e-3))
        if rank < 3:
            basis = Vt[rank:]                       # directions perpendicular to every such axis
    direction = basis.T @ np.linalg.svd(units @ basis.T)[2][0]
    direction /= np.linalg.norm(direction)
    direction *= np.sign(direction[np.argmax(np.abs(direction))])
    move_m = max(0.05, np.ceil(5 * tol * 100) / 100)
    seen = ", ".join(ids[f] for f in target_of)
    unmatched = [ids[f] for f in range(len(fb)) if f not in target_of]
    what = "the fiducial layout is symmetric" if not unmatched else \
        f"the visible fiducials ({seen}; not found: {', '.join(unmatched)}) are symmetric"
    msg = (f"{what}: {seen} fit the scan targets equally well in {1 + len(rivals)} ways "
           f"(best RMS {best.rms_m * 1e3:.1f} mm; also {'; '.join(descriptions[:3])}), so the registration would be "
           "a guess")
    fix = (f"move fiducial {ids[move]} by about {move_m * 1e3:.0f} mm (e.g. along body "
           f"[{direction[0]:.2f}, {direction[1]:.2f}, {direction[2]:.2f}]) and re-measure it, or add a fiducial "
           "that breaks the symmetry")
    if unmatched:
        fix += f"; or make {', '.join(unmatched)} visible to the scanner"
    return DegenerateError(msg, fix=fix)


# --- weighted fit -----------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class RigidFit:
    """Weighted least-squares ``T_body_scan`` and its diagnostics.

    ``T_body_scan`` (4, 4) maps scan points into the body frame. ``cov`` (6, 6) is the covariance of its per-axis
    deviation (FORMATS.md: ``t - t0`` along body x, y, z in m, then ``rotvec(R R0^T)`` about body x, y, z in rad;
    ``lasercal.geometry.pose.perturb``). Note that the translation of ``T_body_scan`` is where the *scan origin*
    lies in the body frame: for a georeferenced scan that is kilometres away, and its sigma is the rotation sigma
    times that lever arm. ``cov_at_centroid`` (6, 6) is the same deviation with the translation taken at the
    fiducials' centroid ``centroid_body`` (3,): how well a point on the robot is placed, the useful number.
    ``residuals_body_m`` (N, 3): ``T_body_scan @ p_scan - p_body``; ``residuals_m`` (N,) their norms;
    ``normalised_residuals`` (N,) Mahalanobis norms (1 ~ as noisy as stated); ``chi2`` and ``dof = 3 N - 6``.
    """

    T_body_scan: np.ndarray
    cov: np.ndarray
    cov_at_centroid: np.ndarray
    centroid_body: np.ndarray
    residuals_body_m: np.ndarray
    residuals_m: np.ndarray
    normalised_residuals: np.ndarray
    rms_m: float
    chi2: float
    dof: int
    iterations: int

    @property
    def sigma(self) -> np.ndarray:
        """(6,) standard deviations of the FORMATS.md deviation (m, m, m, rad, rad, rad)."""
        return np.sqrt(np.diag(self.cov))

    @property
    def sigma_at_centroid(self) -> np.ndarray:
        """(6,) standard deviations with the translation at the fiducials' centroid."""
        return np.sqrt(np.diag(self.cov_at_centroid))


def fit_rigid(points_scan, points_body, cov_scan=None, sigma_body_m: float = 0.001, *,
              sigma_scan_m: float = 0.001, ids: Sequence[str] | None = None, max_iterations: int = 20) -> RigidFit:
    """Weighted least-squares ``T_body_scan`` from matched points, with its covariance.

    Model: ``p_body + e_body = R (p_scan + e_scan) + t`` with ``e_scan ~ N(0, cov_scan[k])`` in the scan frame and
    ``e_body ~ N(0, sigma_body_m^2 I)``; each residual is weighted by ``(R cov_scan[k] R^T + sigma_body_m^2 I)^-1``.
    Start: weighted Kabsch (scipy ``Rotation.align_vectors``) about local origins; then Gauss-Newton on the left
    perturbation of :func:`lasercal.geometry.pose.perturb`, re-rotating the weights every iteration.

    Parameters
    ----------
    points_scan : (N, 3) float
        Target centres in the scan frame (m); UTM-scale coordinates are fine (fitted about their mean).
    points_body : (N, 3) float
        The same fiducials in the body frame (m).
    cov_scan : (N, 3, 3) float, optional
        Covariances of ``points_scan`` (m^2, scan axes). None: isotropic ``sigma_scan_m``.
    sigma_body_m : float
        Isotropic standard deviation of the body coordinates (CAD / total station), m.
    sigma_scan_m : float
        Used only when ``cov_scan`` is None.
    ids : sequence of str, optional
        Fiducial names for messages.

    Raises
    ------
    DegenerateError
        Fewer than 3 points, or collinear (the message names the line's end fiducials).
    """
    P = _points(points_scan, "points_scan")
    B = _points(points_body, "points_body")
    if P.shape != B.shape:
        raise ValueError(f"points_scan.shape={P.shape} but points_body.shape={B.shape}")
    n = len(P)
    ids = _ids(ids, n)
    if cov_scan is None:
        C = np.broadcast_to(np.eye(3) * float(sigma_scan_m) ** 2, (n, 3, 3)).copy()
    else:
        C = np.asarray(cov_scan, dtype=np.float64)
        if C.shape != (n, 3, 3):
            raise ValueError(f"cov_scan.shape={C.shape} but expected ({n}, 3, 3)")
    if not sigma_body_m >= 0:
        raise ValueError(f"sigma_body_m={sigma_body_m} must be >= 0")
    _line_check(B, ids)
    if np.any(np.linalg.eigvalsh(0.5 * (C + C.transpose(0, 2, 1))).min(axis=1) <= 0) and sigma_body_m == 0:
        raise ValueError("cov_scan must be positive definite when sigma_body_m is 0")

    o_scan, o_body = P.mean(axis=0), B.mean(axis=0)
    q, b = P - o_scan, B - o_body           # local coordinates: no cancellation at UTM scale
    var_body = float(sigma_body_m) ** 2

    def weights(R):
        return np.linalg.inv(R @ C @ R.T + var_body * np.eye(3))

    # Weighted Kabsch start, each point weighted by the inverse of its mean variance.
    w = 1.0 / (np.trace(C, axis1=1, axis2=2) / 3 + var_body)
    qc, bc = (w[:, None] * q).sum(0) / w.sum(), (w[:, None] * b).sum(0) / w.sum()
    rot, _ = Rotation.align_vectors(b - bc, q - qc, weights=w)
    R = rot.as_matrix()
    t = bc - R @ qc

    it = 0
    for it in range(1, max_iterations + 1):  # noqa: B007 (the count is reported after the loop)
        W = weights(R)
        Rq = q @ R.T
        r = Rq + t - b
        J = np.concatenate([np.broadcast_to(np.eye(3), (n, 3, 3)), -skew(Rq)], axis=2)   # d r / d(dt, drot)
        H = np.einsum("kai,kab,kbj->ij", J, W, J)
        g = np.einsum("kai,kab,kb->i", J, W, r)
        dx = -np.linalg.solve(H, g)
        t = t + dx[:3]
        R = Rotation.from_rotvec(dx[3:]).as_matrix() @ R
        if np.linalg.norm(dx[:3]) < 1e-10 and np.linalg.norm(dx[3:]) < 1e-12:
            break

    W = weights(R)
    Rq = q @ R.T
    r = Rq + t - b
    J = np.concatenate([np.broadcast_to(np.eye(3), (n, 3, 3)), -skew(Rq)], axis=2)
    cov_local = np.linalg.inv(np.einsum("kai,kab,kbj->ij", J, W, J))
    cov_local = 0.5 * (cov_local + cov_local.T)

    # T_body_scan = Tr(o_body) T_local Tr(-o_scan): same R, t_full = o_body + t - R o_scan, so a left rotation
    # drot moves t_full by skew(R o_scan) drot (the lever arm from the body origin to the scan origin).
    t_full = o_body + t - R @ o_scan
    A = np.eye(6)
    A[:3, 3:] = skew(R @ o_scan)
    cov = A @ cov_local @ A.T
    # Translation at the fiducial centroid: the scan point landing on o_body has R q_c = -t, so it moves by
    # dt + drot x (-t) = dt + skew(t) drot (t is ~0: the matched centroids nearly coincide).
    A_c = np.eye(6)
    A_c[:3, 3:] = skew(t)
    cov_c = A_c @ cov_local @ A_c.T

    chi2 = float(np.einsum("ka,kab,kb->", r, W, r))
    norms = np.linalg.norm(r, axis=1)
    return RigidFit(T_body_scan=T_from_R_t(R, t_full), cov=0.5 * (cov + cov.T), cov_at_centroid=0.5 * (cov_c + cov_c.T),
                    centroid_body=o_body, residuals_body_m=r, residuals_m=norms,
                    normalised_residuals=np.sqrt(np.einsum("ka,kab,kb->k", r, W, r)),
                    rms_m=float(np.sqrt(np.mean(norms ** 2))), chi2=chi2, dof=3 * n - 6, iterations=it)


# --- the whole registration ------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Registration:
    """Scan targets registered to the body frame.

    ``T_body_scan`` (4, 4) maps scan points into the body frame. ``cov`` (6, 6) and ``sigma`` (6,): per-axis
    deviation of FORMATS.md (x, y, z in m along body axes, roll, pitch, yaw in rad; the translation is that of the
    scan origin, see :class:`RigidFit`); ``cov_at_fiducials`` (6, 6), ``sigma_at_fiducials`` (6,) the same
    with the translation taken at the matched fiducials' centroid ``centroid_body`` (3,). At UTM scale use these
    to propagate: the FORMATS.md translation is the rotation error times a lever arm of kilometres, whose
    second-order term (|drot|^2 |lever| / 2, metres) swamps the millimetre-thin direction of ``cov``, so ``cov``
    is right axis by axis but its Mahalanobis norm is not meaningful there. ``matches`` {fiducial id: scan
    target index}; ``residuals_m`` {fiducial id: norm of ``T_body_scan @ p_scan - p_body`` (m)}; ``rms_m``;
    ``worst`` (fiducial id, residual m);
    ``unmatched_fiducials`` ids not found; ``warnings``: messages for a person; ``chi2_per_dof``: the weighted
    residual against the stated noise (~1 when the noise model is right; 3 fiducials leave 3 degrees of
    freedom); ``tol_m`` the matching tolerance used; ``fit`` the full :class:`RigidFit`.
    """

    T_body_scan: np.ndarray
    cov: np.ndarray
    sigma: np.ndarray
    sigma_at_fiducials: np.ndarray
    cov_at_fiducials: np.ndarray
    centroid_body: np.ndarray
    matches: dict[str, int]
    residuals_m: dict[str, float]
    rms_m: float
    worst: tuple[str, float]
    unmatched_fiducials: list[str]
    warnings: list[str]
    chi2_per_dof: float
    tol_m: float
    fit: RigidFit = field(repr=False)


def register_scan(targets_scan, cov_scan, robot_fiducials, *, tol_m: float = DEFAULT_TOL_M,
                  sigma_body_m: float = 0.001, sigma_scan_m: float = 0.001) -> Registration:
    """Find the fiducials among the scan targets and fit ``T_body_scan``.

    Parameters
    ----------
    targets_scan : (N, 3) float
        All target centres found in the scan (scan frame, m; UTM scale fine).
    cov_scan : (N, 3, 3) float or None
        Their covariances (m^2, scan axes); None: isotropic ``sigma_scan_m``.
    robot_fiducials : sequence of (id, xyz_body) or of ``lasercal.model.Fiducial``
        The robot's fiducials, body frame, m.
    tol_m : float
        Matching tolerance, see :func:`match_fiducials`.
    sigma_body_m : float
        Standard deviation of the fiducials' body coordinates (m).

    Raises
    ------
    DegenerateError
        See :func:`match_fiducials` and :func:`fit_rigid`.
    """
    P = _points(targets_scan, "targets_scan")
    ids, xyz = [], []
    for f in robot_fiducials:
        fid, p = (f.id, f.xyz_m) if hasattr(f, "xyz_m") else f
        ids.append(str(fid))
        xyz.append(np.asarray(p, dtype=np.float64))
    if len(set(ids)) != len(ids):
        raise ValueError(f"duplicate fiducial ids in {ids}")
    F = _points(np.array(xyz).reshape(-1, 3), "robot_fiducials xyz")
    if cov_scan is None:
        C = np.broadcast_to(np.eye(3) * float(sigma_scan_m) ** 2, (len(P), 3, 3)).copy()
    else:
        C = np.asarray(cov_scan, dtype=np.float64)
        if C.shape != (len(P), 3, 3):
            raise ValueError(f"cov_scan.shape={C.shape} but expected ({len(P)}, 3, 3)")
    if len(F) < 3:
        raise DegenerateError(f"the robot has {len(F)} fiducial(s); a registration needs 3 that are not on one line",
                              fix="add fiducials to the robot file")

    match = match_fiducials(P, F, tol_m=tol_m, fiducial_ids=ids)
    f_idx = np.array(list(match.matches))
    s_idx = np.array(list(match.matches.values()))
    fit = fit_rigid(P[s_idx], F[f_idx], C[s_idx], sigma_body_m=sigma_body_m, ids=[ids[i] for i in f_idx])

    matched_ids = [ids[i] for i in f_idx]
    residuals = {fid: float(v) for fid, v in zip(matched_ids, fit.residuals_m)}
    worst_k = int(np.argmax(fit.residuals_m))
    warnings: list[str] = []
    if len(f_idx) == 3:
        warnings.append(f"only 3 fiducials matched ({', '.join(matched_ids)}): no redundancy, the fit cannot be "
                        "checked; make a fourth fiducial visible to the scanner")
    for fid, z, r in zip(matched_ids, fit.normalised_residuals, fit.residuals_m):
        if z > OUTLIER_SIGMA:
            warnings.append(f"fiducial {fid}: residual {r * 1e3:.1f} mm is {z:.1f} sigma of the stated noise; "
                            "check its body coordinates (has it moved?) or its detection in the scan")
    chi2_per_dof = fit.chi2 / fit.dof
    if chi2_per_dof > 4.0:
        warnings.append(f"residuals are {np.sqrt(chi2_per_dof):.1f}x the stated noise (chi2/dof "
                        f"{chi2_per_dof:.1f}): the sigmas are optimistic; check the fiducial coordinates or raise "
                        "sigma_body_m")
    unmatched = [ids[i] for i in range(len(F)) if i not in match.matches]
    if unmatched:
        o = P.mean(axis=0)
        pred = (F - fit.T_body_scan[:3, 3]) @ fit.T_body_scan[:3, :3] - o   # local scan coordinates
        q = P - o
        taken = set(match.matches.values())
        for i in range(len(F)):
            if i in match.matches:
                continue
            d = np.linalg.norm(q - pred[i], axis=1)
            d[list(taken)] = np.inf
            if d.min() < NEAR_MISS_M:
                warnings.append(f"fiducial {ids[i]} not matched: the nearest scan target is {d.min() * 1e3:.0f} mm "
                                f"from where it should be (tolerance {tol_m * 1e3:.0f} mm); has it moved, or is "
                                "its body coordinate wrong?")
    return Registration(T_body_scan=fit.T_body_scan, cov=fit.cov, sigma=fit.sigma,
                        sigma_at_fiducials=fit.sigma_at_centroid, cov_at_fiducials=fit.cov_at_centroid,
                        centroid_body=fit.centroid_body,
                        matches={ids[f]: int(s) for f, s in match.matches.items()}, residuals_m=residuals,
                        rms_m=fit.rms_m, worst=(matched_ids[worst_k], float(fit.residuals_m[worst_k])),
                        unmatched_fiducials=unmatched, warnings=warnings, chi2_per_dof=float(chi2_per_dof),
                        tol_m=float(tol_m), fit=fit)
