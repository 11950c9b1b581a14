"""Diagnostics of a joint problem and its solution: degeneracy warnings that say what to add, the conditioning of
each parameter block, and leave-one-target-out cross-validation.

Pure functions on a :class:`~lasercal.solve.joint.JointProblem` (and a :class:`~lasercal.solve.joint.JointResult`);
they return records, the CLI prints them.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..geometry.lie import skew
from ..geometry.pose import inverse_transform_points
from .joint import JointProblem, JointResult, JointState, project_batch, solve_joint

MIN_TARGETS = 6
"""Distinct targets a camera should see (a pose has 6 unknowns; fewer leaves no redundancy to find an outlier)."""
MIN_COVERAGE = 0.2
"""Fraction of the image diagonal the detections should span."""
MIN_SPAN_RAD = 0.1
"""Span of pan and of tilt angles that fits a chain axis well enough to extrapolate (about 6 degrees)."""
ANGLE_TOL_RAD = 0.005
"""Angles closer than this count as one position."""


@dataclass(frozen=True)
class DegeneracyWarning:
    """code : what is wrong ("few_targets", "small_coverage", "coplanar_centred", "few_angles", "small_span");
    subject : the camera, capture or pan-tilt concerned; message : what is wrong and what to add."""

    code: str
    subject: str
    message: str


@dataclass(frozen=True)
class BlockCondition:
    """Condition numbers of one parameter block (after scaling to unit diagonal, so units do not count).

    conditional : of the block of J^T J (the other parameters held fixed)
    marginal : of the block of the covariance (the other parameters free): large when the block's parameters trade
    with each other given the data
    """

    name: str
    n_params: int
    conditional: float
    marginal: float


@dataclass(frozen=True, eq=False)
class TargetPrediction:
    """Leave-one-target-out: the target's detections predicted from a solve without it, at its scanned position.

    errors_px : (n,) predicted-minus-detected distance per detection; rms_px; normalised_rms : RMS of the errors
    whitened by the predicted covariance (detection + poses + the target's prior), ~1 when consistent.
    """

    target: int
    n_points: int
    rms_px: float
    normalised_rms: float
    errors_px: np.ndarray


@dataclass(frozen=True, eq=False)
class Diagnostics:
    warnings: list
    conditions: list
    cross_validation: list


def _distinct(values, tol=ANGLE_TOL_RAD) -> list[float]:
    out = []
    for v in sorted(values):
        if not out or v - out[-1] > tol:
            out.append(v)
    return out


def check_degeneracy(problem: JointProblem, state: JointState | None = None, inliers=None, *,
                     min_targets: int = MIN_TARGETS, min_coverage: float = MIN_COVERAGE,
                     min_span_rad: float = MIN_SPAN_RAD) -> list[DegeneracyWarning]:
    """Warnings for data that cannot determine, or only weakly determines, the calibration.

    ``state`` (default the problem's initial state) places the targets in each camera frame for the planarity test;
    ``inliers`` (n_obs,) bool restricts the detections (default all of scan targets).
    """
    state = state or problem.initial_state()
    obs = problem.observations
    ok = np.array([o.target >= 0 for o in obs], bool) if inliers is None else np.asarray(inliers, bool)
    out: list[DegeneracyWarning] = []
    for cam_name, mount in problem.mounts.items():
        cam = problem.cameras[cam_name]
        diag = float(np.hypot(cam.width, cam.height))
        idx = [i for i, o in enumerate(obs) if o.camera == cam_name and ok[i]]
        targets = sorted({obs[i].target for i in idx})
        if len(targets) < min_targets:
            out.append(DegeneracyWarning(
                "few_targets", cam_name,
                f"camera {cam_name!r} sees {len(targets)} distinct targets (< {min_targets}); add targets in its "
                f"field of view until it sees at least {min_targets}, spread over the image and in depth"))
        # groups whose image coverage and geometry matter: all captures of a fixed camera, each capture on a pan-tilt
        groups = ({"all captures": idx} if mount == "body" else
                  {k: [i for i in idx if obs[i].capture == k] for k in problem.captures})
        for label, g in groups.items():
            if len(g) < 3:
                if mount != "body" and g:
                    out.append(DegeneracyWarning(
                        "few_targets", f"{cam_name}@{label}",
                        f"capture {label!r}: camera {cam_name!r} sees {len(g)} targets; its own pose needs at least "
                        f"4: add targets in view at this pan-tilt position or drop the capture"))
                continue
            uv = np.array([obs[i].uv for i in g])
            span = float(np.hypot(*(uv.max(0) - uv.min(0)))) / diag
            where = f"camera {cam_name!r}" + ("" if mount == "body" else f" in capture {label!r}")
            if span < min_coverage:
                out.append(DegeneracyWarning(
                    "small_coverage", cam_name if mount == "body" else f"{cam_name}@{label}",
                    f"the detections of {where} span {100 * span:.0f}% of the image diagonal (< "
                    f"{100 * min_coverage:.0f}%); spread targets across the field of view (towards the corners) "
                    f"or bring them closer"))
            k = obs[g[0]].capture
            T = state.T_body_cam(cam_name, k, problem.mounts)
            p_cam = (state.targets_body[[obs[i].target for i in g]] - T[:3, 3]) @ T[:3, :3]
            centred = p_cam - p_cam.mean(0)
            sv = np.linalg.svd(centred, compute_uv=False)
            centre_off = np.linalg.norm(uv.mean(0) - [cam.cx, cam.cy]) / diag
            if len(g) >= 4 and sv[2] < 0.05 * sv[0] and span < 0.5 and centre_off < 0.15:
                out.append(DegeneracyWarning(
                    "coplanar_centred", cam_name if mount == "body" else f"{cam_name}@{label}",
                    f"the targets of {where} lie nearly in one plane (thickness {sv[2] / np.sqrt(len(g)):.3f} m "
                    f"over {sv[0] / np.sqrt(len(g)):.2f} m) around the image centre: depth trades with rotation; add "
                    f"targets at other depths (1-3 m nearer or farther) and towards the image corners"))
    for ptu in problem.pan_tilts:
        cam_name = problem.camera_on(ptu)
        seen = {o.capture for i, o in enumerate(obs) if o.camera == cam_name and ok[i]}
        ang = [problem.angles[k][ptu] for k in problem.captures if k in seen and ptu in problem.angles.get(k, {})]
        for axis, name in ((0, "pan"), (1, "tilt")):
            vals = _distinct([a[axis] for a in ang])
            if not vals:
                continue
            span = vals[-1] - vals[0]
            if len(vals) < 2:
                out.append(DegeneracyWarning(
                    "few_angles", ptu,
                    f"pan-tilt {ptu!r} was captured at one {name} ({vals[0]:.3f} rad): its {name} axis cannot be "
                    f"fitted; add captures at {name} >= {vals[0] + min_span_rad:.3f} rad "
                    f"(or <= {vals[0] - min_span_rad:.3f} rad)"))
            elif span < min_span_rad:
                out.append(DegeneracyWarning(
                    "small_span", ptu,
                    f"pan-tilt {ptu!r} was captured over a {name} span of {span:.3f} rad (< {min_span_rad} rad): "
                    f"the {name} axis is weakly fitted and poses at other angles extrapolate; add captures at "
                    f"{name} >= {vals[0] + min_span_rad:.3f} rad"))
        n_pos = len({(round(a[0] / ANGLE_TOL_RAD), round(a[1] / ANGLE_TOL_RAD)) for a in ang})
        if 0 < n_pos < 3:
            out.append(DegeneracyWarning(
                "few_angles", ptu,
                f"pan-tilt {ptu!r} was captured at {n_pos} distinct positions; the chain needs at least 3 with both "
                f"pan and tilt varied (6-12 spread over the working range recommended)"))
    return out


def _cond(A) -> float:
    d = np.sqrt(np.abs(np.diag(A)))
    if A.size == 0 or np.any(d == 0):
        return float("inf")
    lam = np.linalg.eigvalsh(A / np.outer(d, d))
    return float(lam[-1] / lam[0]) if lam[0] > 0 else float("inf")


def block_conditions(result: JointResult) -> list[BlockCondition]:
    """Condition numbers of each camera, chain, the angles of each pan-tilt, and the targets."""
    cov = result.covariance
    groups: dict[str, list[str]] = {}
    for name in cov.blocks:
        key = name if not name.startswith("angles/") else "angles/" + name.rsplit("/", 1)[1]
        groups.setdefault(key, []).append(name)
    out = []
    for key, names in groups.items():
        idx = np.concatenate([np.arange(cov.n_params)[cov.blocks[n]] for n in names])
        if idx.size == 0:
            continue
        info = cov.information[np.ix_(idx, idx)]
        C = cov.matrix[np.ix_(idx, idx)]
        out.append(BlockCondition(key, int(idx.size), _cond(info), _cond(C)))
    return out


def leave_one_target_out(problem: JointProblem, result: JointResult, targets=None) -> list[TargetPrediction]:
    """Re-solve without each target (its detections dropped; outliers of ``result`` and the detections of the
    captures it left out stay out; warm start from the result, with its options but no rejection, no integrity test
    and no own estimates) and predict its detections from its scanned
    position ``problem.targets_body[k]``."""
    obs = problem.observations
    tgt = np.array([o.target for o in obs])
    if targets is None:
        targets = sorted({int(t) for t in tgt[result.inliers]})
    out = []
    for k in targets:
        mine = np.flatnonzero((tgt == k) & result.inliers)
        if mine.size == 0:
            continue
        exclude = np.union1d(mine, np.flatnonzero(~result.inliers))
        r = solve_joint(problem, start=result.state, exclude=exclude,
                        options=replace(result.options, reject_outliers=False, own_estimates=False,
                                        integrity=False))
        errs, norm2 = [], []
        for i in mine:
            o = obs[i]
            T, C_pose = r.covariance.capture_pose_cov(o.camera, o.capture)
            p = problem.targets_body[k]
            q = inverse_transform_points(T, p)
            uv, J = project_batch(problem.cameras[o.camera], q[None])
            J = J[0]
            R = T[:3, :3]
            # d(uv)/d(deviation): translation -R^T, rotation R^T [p - t]x (left perturbation about body axes)
            G = np.hstack([-J @ R.T, J @ R.T @ skew(p - T[:3, 3])])
            C = o.cov + G @ C_pose @ G.T + (J @ R.T) @ problem.targets_cov[k] @ (J @ R.T).T
            e = uv[0] - o.uv
            errs.append(float(np.linalg.norm(e)))
            norm2.append(float(e @ np.linalg.solve(C, e)) / 2)
        errs = np.array(errs)
        out.append(TargetPrediction(int(k), int(mine.size), float(np.sqrt(np.mean(errs ** 2))),
                                    float(np.sqrt(np.mean(norm2))), errs))
    return out


def diagnose(problem: JointProblem, result: JointResult, *, cross_validate: bool = True) -> Diagnostics:
    """All diagnostics of a solved problem."""
    return Diagnostics(check_degeneracy(problem, result.state, result.inliers), block_conditions(result),
                       leave_one_target_out(problem, result) if cross_validate else [])


# --- is each pan-tilt chain determined by the data? ------------------------------------------------------------------

MIN_CHAIN_POSITIONS = 3
"""Distinct (pan, tilt) positions with matches a chain needs at least: it has 14 free parameters and a position's
camera pose gives 6 equations (2 positions give 12: some direction of the chain is always left free)."""
MIN_AXIS_POSITIONS = 2
"""Distinct pan and distinct tilt angles with matches: an axis seen at one angle has no direction or position."""
MIN_DETERMINED_SPAN_RAD = 0.05
"""Pan and tilt span (rad, about 3 deg) below which a chain is refused: half :data:`MIN_SPAN_RAD`; the axis then
comes from pose differences a few times their own noise (0.3-1 mrad a thermal capture over 50 mrad of travel gives
an axis direction good to only 1-2 deg), and the linear covariance is no longer a fair account of it."""
CHAIN_MARGINAL_RCOND = 1e-10
"""A chain direction whose marginal information (the Schur complement over every other parameter, scaled to unit
conditional diagonal) is below this fraction of its conditional information is not determined by the data: the
covariance's pseudo-inverse (rcond 1e-12) drops it, so its sigma reads too small. Measured: a chain seen at one pan
(2 positions) has 4 such directions at 1e-16; the bundled demo's weakest direction (8 positions, tilt span 0.1 rad)
is at 1.5e-7, its sigma honest."""
EDGE_SIGMA_MAX_M = 0.010
"""1-sigma (m, any of x y z) of the chain's camera pose at the corners of the commanded pan-tilt range above which
calibrate warns: twice the default repeatability tolerance (5 mm), beyond which a drift cannot be told from the
calibration's own uncertainty."""
MESSAGE_POSITIONS = 6
"""Positions and captures a message lists (an error line stays short)."""
MESSAGE_REASONS = 3
"""Reasons a message gives (all are in ``reasons``): the error line keeps room for the fix."""
EDGE_SIGMA_MAX_RAD = 0.004
"""The same for roll, pitch, yaw (rad): twice the default repeatability tolerance of 2 mrad (about two thermal
pixels of 1.5-2 mrad)."""


@dataclass(frozen=True)
class ChainDetermination:
    """Whether one pan-tilt chain is determined by the matched data.

    positions : distinct (pan, tilt) positions (rad, reported scale) of captures in which the camera on the unit has
        matches; captures : those captures' ids; capture_angles : their (pan, tilt) each
    pan_values, tilt_values : the distinct pan and tilt angles among them (rad)
    pan_span_rad, tilt_span_rad : their spans
    weak_directions : chain directions not determined (marginal information below CHAIN_MARGINAL_RCOND)
    commanded_corners : (pan, tilt) corners of the commanded range where the sigma was evaluated
    edge_sigma_m, edge_sigma_rad : the largest 1-sigma of the camera pose over those corners (translation m,
        rotation rad; chain covariance only, as solved)
    reasons : why the chain is not determined (empty: it is)
    """

    pan_tilt: str
    camera: str
    positions: tuple
    captures: tuple
    capture_angles: tuple
    pan_values: tuple
    tilt_values: tuple
    pan_span_rad: float
    tilt_span_rad: float
    weak_directions: int
    commanded_corners: tuple
    edge_sigma_m: float
    edge_sigma_rad: float
    reasons: tuple = ()

    @property
    def determined(self) -> bool:
        return not self.reasons

    @property
    def imprecise(self) -> bool:
        """Determined, but its 1-sigma at the corners of the commanded range is above :data:`EDGE_SIGMA_MAX_M` or
        :data:`EDGE_SIGMA_MAX_RAD` (a warning)."""
        return self.edge_sigma_m > EDGE_SIGMA_MAX_M or self.edge_sigma_rad > EDGE_SIGMA_MAX_RAD

    def message(self) -> str:
        """One line: which captures (at which angles) were usable, the spans, what is wrong (the fix:
        :meth:`what_to_add`)."""
        shown = [f"{k} ({p:.3f}, {t:.3f})" for k, (p, t) in zip(self.captures, self.capture_angles)]
        more = " ..." if len(shown) > MESSAGE_POSITIONS else ""
        return (f"pan-tilt {self.pan_tilt!r} not determined: {self.camera!r} matched in {len(self.captures)} "
                f"capture(s) at {len(self.positions)} position(s) (pan, tilt rad): "
                f"{', '.join(shown[:MESSAGE_POSITIONS]) or 'none'}{more}; pan span {self.pan_span_rad:.3f} rad "
                f"({_angles(len(self.pan_values))}), tilt span {self.tilt_span_rad:.3f} rad "
                f"({_angles(len(self.tilt_values))}); " + "; ".join(self.reasons[:MESSAGE_REASONS])
                + (" ..." if len(self.reasons) > MESSAGE_REASONS else ""))

    def what_to_add(self) -> str:
        """The fix: captures at which angles."""
        def where(name, vals):
            if not vals:
                return f"{name} over >= {MIN_SPAN_RAD} rad"
            if len(vals) == 1 or vals[-1] - vals[0] < MIN_SPAN_RAD:
                return f"{name} >= {vals[0] + MIN_SPAN_RAD:.3f} or <= {vals[-1] - MIN_SPAN_RAD:.3f} rad"
            return f"{name} outside [{vals[0]:.3f}, {vals[-1]:.3f}] rad"
        return (f"add captures where {self.camera!r} sees >= 4 targets at {where('pan', self.pan_values)}, "
                f"{where('tilt', self.tilt_values)} (>= {MIN_CHAIN_POSITIONS} positions, spans >= {MIN_SPAN_RAD} rad)")


def _angles(n: int) -> str:
    return f"{n} angle" + ("" if n == 1 else "s")


def _chain_marginal_weak(cov, ptu: str, rcond: float = CHAIN_MARGINAL_RCOND) -> tuple[int, float]:
    """(number of weak directions, smallest relative eigenvalue) of the chain's marginal information."""
    info = np.asarray(cov.information, float)
    n = info.shape[0]
    c = np.arange(n)[cov.blocks[f"chain/{ptu}"]]
    o = np.setdiff1d(np.arange(n), c)
    I_cc = info[np.ix_(c, c)]
    if o.size:
        I_oo = info[np.ix_(o, o)]
        d = np.sqrt(np.where(np.diag(I_oo) > 0, np.diag(I_oo), 1.0))
        inv_oo = np.linalg.pinv(I_oo / np.outer(d, d), rcond=1e-12, hermitian=True) / np.outer(d, d)
        I_co = info[np.ix_(c, o)]
        marginal = I_cc - I_co @ inv_oo @ I_co.T
    else:
        marginal = I_cc
    d = np.sqrt(np.where(np.diag(I_cc) > 0, np.diag(I_cc), 1.0))
    lam = np.linalg.eigvalsh(0.5 * (marginal + marginal.T) / np.outer(d, d))
    return int(np.sum(lam < rcond)), float(lam.min(initial=np.inf))


def _corners(values: np.ndarray) -> list[tuple[float, float]]:
    lo, hi = values.min(axis=0), values.max(axis=0)
    return sorted({(float(p), float(t)) for p in (lo[0], hi[0]) for t in (lo[1], hi[1])})


def check_chains(problem: JointProblem, result: JointResult, commanded: dict | None = None
                 ) -> list[ChainDetermination]:
    """Is each pan-tilt chain of ``problem`` determined by the data ``result`` kept (its inliers, captures not
    flagged)? The rules (constants above): at least :data:`MIN_CHAIN_POSITIONS` distinct positions and
    :data:`MIN_AXIS_POSITIONS` distinct pans and tilts with matches, pan and tilt spans >=
    :data:`MIN_DETERMINED_SPAN_RAD`, no chain direction with marginal information below
    :data:`CHAIN_MARGINAL_RCOND`. The pose's 1-sigma at the corners of the commanded range (``commanded``:
    pan-tilt -> (K, 2) pan, tilt in rad; default the problem's captures) is measured too; above
    :data:`EDGE_SIGMA_MAX_M` / :data:`EDGE_SIGMA_MAX_RAD` the chain is determined but imprecise (``imprecise``): an
    honest sigma (measured on weak chains of span 0.03-0.06 rad: RMS error / sigma 0.54-1.07), so a warning, not a
    refusal (a picks-only calibration with 3 mm scan picks has 14 mm there, honestly).
    """
    obs = problem.observations
    flagged = set(result.flagged) if getattr(result, "flagged", None) is not None else set()
    out = []
    for ptu in problem.pan_tilts:
        cam = problem.camera_on(ptu)
        seen = {o.capture for i, o in enumerate(obs)
                if o.camera == cam and result.inliers[i] and (o.capture, o.camera) not in flagged}
        caps = tuple(k for k in problem.captures if k in seen and ptu in problem.angles.get(k, {}))
        ang = np.array([problem.angles[k][ptu] for k in caps], float).reshape(-1, 2)
        positions = tuple(sorted({(round(float(p) / ANGLE_TOL_RAD) * ANGLE_TOL_RAD,
                                   round(float(t) / ANGLE_TOL_RAD) * ANGLE_TOL_RAD) for p, t in ang}))
        pans, tilts = tuple(_distinct(ang[:, 0])), tuple(_distinct(ang[:, 1]))
        pan_span = pans[-1] - pans[0] if pans else 0.0
        tilt_span = tilts[-1] - tilts[0] if tilts else 0.0
        n_weak, _ = _chain_marginal_weak(result.covariance, ptu)
        cmd = commanded.get(ptu) if commanded else None
        if cmd is None or len(cmd) == 0:
            cmd = [problem.angles[k][ptu] for k in problem.captures if ptu in problem.angles.get(k, {})]
        cmd = np.asarray(cmd, float).reshape(-1, 2)
        corners = _corners(cmd) if len(cmd) else [(0.0, 0.0)]
        sig = np.array([np.sqrt(np.clip(np.diag(result.covariance.pose_cov(cam, p, t)[1]), 0.0, None))
                        for p, t in corners])
        sig_m, sig_rad = float(sig[:, :3].max()), float(sig[:, 3:].max())
        reasons = []
        if len(positions) < MIN_CHAIN_POSITIONS:
            reasons.append(f"{len(positions)} position(s) < {MIN_CHAIN_POSITIONS}")
        for name, vals, span in (("pan", pans, pan_span), ("tilt", tilts, tilt_span)):
            if len(vals) < MIN_AXIS_POSITIONS:
                reasons.append(f"one {name} angle ({name} axis free)")
            elif span < MIN_DETERMINED_SPAN_RAD:
                reasons.append(f"{name} span {span:.3f} rad < {MIN_DETERMINED_SPAN_RAD} rad")
        if n_weak:
            reasons.append(f"{n_weak} of 14 chain directions free (sigma too small)")
        out.append(ChainDetermination(ptu, cam, positions, caps, tuple(map(tuple, ang.tolist())), pans, tilts,
                                      float(pan_span), float(tilt_span), n_weak, tuple(corners), sig_m, sig_rad,
                                      tuple(reasons)))
    return out
