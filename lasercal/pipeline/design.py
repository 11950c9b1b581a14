"""`lasercal design`: the calibration site for a robot, before going there.

From the robot file alone: per camera the target size that keeps ``min_px`` pixels across at the far distance, the
heating contrast a thermal target needs against the camera's NETD, a suggested target layout in the body frame
that covers every image in depth and across the pan-tilt's working range, that layout checked with the planner
(the A-optimal captures, the sigma they will give, the solver's degeneracy warnings turned into advice), and the
fiducial layout checked with the registration's symmetric-layout guard. Nothing here parses arguments or prints.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

DEFAULT_PAN_RANGE = (-0.45, 0.45)
DEFAULT_TILT_RANGE = (-0.20, 0.10)
"""A pan-tilt's working range when none is given (the simulator's calibration sweep, radians)."""
LAYOUT_KIND = "sphere"
"""Suggested targets are heated spheres: one target seen alike by the scanner, a thermal and a visible camera from
any side (no incidence limit)."""
DEFAULT_CAPTURES = 8


@dataclass(frozen=True)
class DesignJob:
    """distance_m : (near, far) of the targets from the cameras; min_px : pixels across at the far distance;
    netd_k : thermal noise (None: the noise model's reference); n_captures : captures of the check plan;
    pan_range, tilt_range : the pan-tilt's working range (radians); predict : run the planner on the layout."""

    distance_m: tuple = (5.0, 10.0)
    min_px: float | None = None
    netd_k: float | None = None
    n_captures: int = DEFAULT_CAPTURES
    pan_range: tuple = DEFAULT_PAN_RANGE
    tilt_range: tuple = DEFAULT_TILT_RANGE
    step_rad: float = 0.05
    predict: bool = True


@dataclass(frozen=True, eq=False)
class DesignRun:
    """What design produced (see :func:`design_document` for the file form)."""

    robot: object
    job: DesignJob
    cameras: dict
    sizes_m: dict
    targets: object
    fiducials: object
    plan: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    advice: list = field(default_factory=list)
    log: list = field(default_factory=list)
    min_px: float = 0.0


def _ptu_poses(robot, name, job):
    """T_body_cam of a pan-tilt camera across the working range: pan positions 0.8 of a field of view apart, at
    the two ends of the tilt range (or the middle, when the range is within a field of view)."""
    spec = robot.cameras[name]
    chain = robot.pan_tilts[spec.mount].nominal
    hfov = 2 * np.arctan2(spec.intrinsics.width / 2, spec.intrinsics.fx)
    vfov = 2 * np.arctan2(spec.intrinsics.height / 2, spec.intrinsics.fy)
    lo, hi = job.pan_range
    n = max(1, int(np.ceil((hi - lo) / (0.8 * hfov))) + 1)
    t_lo, t_hi = job.tilt_range
    tilts = [0.5 * (t_lo + t_hi)] if t_hi - t_lo < 0.5 * vfov else [t_lo + 0.25 * vfov, t_hi - 0.25 * vfov]
    return [chain.T_body_cam(float(p), float(t)) for p in np.linspace(lo, hi, n) for t in tilts]


def design_site(robot, job: DesignJob = DesignJob(), progress: Callable[[str], None] | None = None) -> DesignRun:
    """Design the site for ``robot`` (a loaded lasercal.model.Robot)."""
    from ..solve.design import (MIN_PIXELS_ACROSS, advice_for, check_fiducials, heating_contrast_k, pixels_across,
                                suggested_targets, target_size_m)
    from ..solve.visibility import DetectionNoise

    say = progress or (lambda msg: None)
    log: list[str] = []

    def note(msg):
        log.append(msg)
        say(msg)

    near, far = job.distance_m
    min_px = job.min_px or MIN_PIXELS_ACROSS
    noise = DetectionNoise() if job.netd_k is None else DetectionNoise(netd_k=job.netd_k)
    cameras, sizes = {}, {}
    for name, spec in robot.cameras.items():
        cam = spec.intrinsics
        size = target_size_m(cam, far, min_px)
        hfov, vfov = (np.degrees(2 * np.arctan2(cam.width / 2, cam.fx)),
                      np.degrees(2 * np.arctan2(cam.height / 2, cam.fy)))
        entry = {"modality": spec.modality, "mount": spec.mount, "resolution": [cam.width, cam.height],
                 "fov_deg": [float(hfov), float(vfov)], "ifov_mrad": float(1e3 / min(cam.fx, cam.fy)),
                 "footprint_m": {"near": [float(cam.width * near / cam.fx), float(cam.height * near / cam.fy)],
                                 "far": [float(cam.width * far / cam.fx), float(cam.height * far / cam.fy)]},
                 "min_target_size_m": size}
        cameras[name] = entry
        sizes[name] = size
    size = max(sizes.values())
    for name, spec in robot.cameras.items():
        cam = spec.intrinsics
        e = cameras[name]
        e["pixels_across"] = {"near": pixels_across(cam, size, near), "far": pixels_across(cam, size, far)}
        if spec.modality == "thermal":
            detectable, recommended = heating_contrast_k(cam, noise, LAYOUT_KIND, size, far)
            e["heating"] = {"netd_k": noise.netd_k, "detectable_contrast_k": detectable,
                            "recommended_contrast_k": max(recommended, detectable)}
    note(f"targets {size * 100:.1f} cm across keep {min_px:.0f} px at {far:g} m in every camera")
    poses = {n: ([robot.cameras[n].nominal_T_body_cam] if robot.cameras[n].mount == "body" else
                 _ptu_poses(robot, n, job)) for n in robot.cameras}
    targets = suggested_targets({n: s.intrinsics for n, s in robot.cameras.items()}, poses, near, far,
                                {n: LAYOUT_KIND for n in robot.cameras}, {LAYOUT_KIND: size})
    note(f"layout: {len(targets)} targets at {near:g} and {far:g} m across the cameras' views")
    fid = check_fiducials(robot.fiducials_xyz_m, [f.id for f in robot.fiducials],
                          body_sigma_m=robot.fiducials_sigma_m)
    note(f"fiducials: {fid.status} ({fid.checked} layouts checked)")
    plan, warnings, advice = {}, [], []
    if job.predict:
        plan, warnings = _check_layout(robot, targets, fid, job, noise, note)
        advice = advice_for(warnings)
    return DesignRun(robot, job, cameras, {LAYOUT_KIND: size}, targets, fid, plan,
                     [w.message for w in warnings], advice, log, float(min_px))


def _check_layout(robot, targets, fid, job, noise, note):
    """The planner on the suggested layout: its A-optimal captures and their predicted sigma, and the solver's
    degeneracy warnings on them."""
    from ..solve.plan import (PlanOptions, RegistrationPrior, candidate_grid, candidate_information, design,
                              plan_captures, predict)
    from ..solve.visibility import VisibilityOptions
    from .plan import NOMINAL_POSE_SIGMA_RAD, plan_rig

    rig = plan_rig(robot)
    cov = np.zeros((6, 6))
    np.fill_diagonal(cov, fid.sigma_at_centroid ** 2)
    rig = type(rig)(**{**rig.__dict__, "registration": RegistrationPrior(cov, fid.centroid_body)})
    options = PlanOptions(noise=noise, visibility=VisibilityOptions(pose_sigma_rad=NOMINAL_POSE_SIGMA_RAD))
    positions = [{} for _ in range(job.n_captures)]
    for ptu in rig.pan_tilts:
        cand = candidate_information(rig, targets, ptu, candidate_grid(job.pan_range, job.tilt_range, job.step_rad),
                                     options, n_captures=job.n_captures)
        d = design(cand, min(job.n_captures, len(cand.positions)), options.criterion, options.solver)
        for k, i in enumerate(d.chosen):
            positions[k][ptu] = tuple(float(v) for v in cand.positions[i])
        note(f"check plan: {len(d.chosen)} positions of {ptu} among {len(cand.positions)} candidates")
    caps = plan_captures(positions if rig.pan_tilts else [{}] * job.n_captures, rig, 1)
    pred = predict(rig, targets, caps, options)
    plan = {"captures": [{"pan_tilt": {p: {"pan_rad": a[0], "tilt_rad": a[1]} for p, a in c.pan_tilt.items()},
                          "targets_seen": pred.n_seen.get(c.id, {})} for c in caps],
            "predicted_sigma": {c: p.sigma if p.determined else None for c, p in pred.cameras.items()},
            "predicted_sigma_without_registration": {c: p.sigma_pixels if p.determined else None
                                                     for c, p in pred.cameras.items()}}
    for c, p in pred.cameras.items():
        if not p.determined:
            note(f"check plan: camera {c} is not determined by these captures")
    return plan, pred.warnings


def design_document(run: DesignRun, command: str | None = None) -> dict:
    """The design as a JSON document (schema_version 1)."""
    import datetime as dt

    from .. import __version__
    from ..geometry.pose import deviation_dict

    fid = run.fiducials
    far = run.job.distance_m[1]
    lever = float(np.max(np.linalg.norm(run.targets.centres_body - fid.centroid_body, axis=1))) \
        if len(run.targets) else far
    doc = {
        "schema_version": 1,
        "generated": {"time": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
                      "lasercal_version": __version__, **({"command": command} if command else {})},
        "robot": run.robot.name, "distance_m": list(run.job.distance_m),
        "min_pixels_across": run.min_px,
        "cameras": run.cameras,
        "target_size_m": dict(run.sizes_m),
        "layout": {"kind": LAYOUT_KIND,
                   "targets": [{"id": i, "kind": k, "size_m": float(s), "xyz_m": [float(v) for v in p]}
                               for i, k, s, p in zip(run.targets.ids, run.targets.kinds, run.targets.size_m,
                                                     run.targets.centres_body)],
                   "rules": _rules(), "warnings": run.warnings, "advice": run.advice},
        "fiducials": {"status": fid.status, "layouts_checked": fid.checked,
                      "problems": [{"hidden": h, "message": m, "suggested_move": f} for h, m, f in fid.problems],
                      "registration_sigma_at_fiducials": deviation_dict(fid.sigma_at_centroid),
                      "spread_m": fid.span_m, "farthest_target_from_fiducials_m": lever,
                      "registration_sigma_at_farthest_target_m": float(
                          np.linalg.norm(fid.sigma_at_centroid[:3])
                          + lever * np.linalg.norm(fid.sigma_at_centroid[3:]))},
    }
    if run.plan:
        plan = run.plan
        doc["check_plan"] = {"captures": plan["captures"],
                             "predicted_sigma": {c: None if s is None else deviation_dict(s)
                                                 for c, s in plan["predicted_sigma"].items()},
                             "predicted_sigma_without_registration": {
                                 c: None if s is None else deviation_dict(s)
                                 for c, s in plan["predicted_sigma_without_registration"].items()}}
    return doc


def _rules() -> list[str]:
    from ..solve.diagnostics import MIN_COVERAGE, MIN_SPAN_RAD, MIN_TARGETS

    return [f"every camera sees at least {MIN_TARGETS} targets at every capture",
            f"the targets of an image span at least {100 * MIN_COVERAGE:.0f}% of its diagonal (towards the corners)",
            "targets at different depths (1-3 m apart), not in one plane around the image centre",
            f"pan-tilt captures span at least {MIN_SPAN_RAD} rad of pan and of tilt, at 3 or more positions "
            "(6-12 recommended)",
            "the targets seen by the scanner too: heated spheres or disks facing between the scanner and the cameras"]
