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
