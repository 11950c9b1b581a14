"""What a camera will see before any image is taken: which scan targets are in view at a pose, how large, how
obliquely, whether the scan shows something in the way, and how precisely the image detectors will locate each.

Used by the planner (:mod:`lasercal.solve.plan`). Pure functions on arrays, body frame, metres and radians.

- :class:`PlanTargets` the scene's targets as the planner knows them (centres, prior covariances, kinds, sizes,
  the normals of flat targets);
- :class:`Occluders` the scan's points (body frame) as a KD-tree: a target is hidden when scan points lie in a thin
  tube along the line of sight between the camera and the target's centre;
- :func:`visibility` frustum (the whole target inside the image, clear of the detector's border margin), apparent
  size, range, incidence and occlusion; ``p_in_view`` the probability that the target is in view when the pose is
  only known to ``pose_sigma_rad`` (a plan from the drawings' nominal poses);
- :class:`DetectionNoise` the standard deviation of a detection (px) against the target's kind, apparent radius and
  contrast to noise: the covariance the image detectors report for such a target, which is what the joint solver
  whitens by.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy.special import ndtr

from ..geometry.camera import CameraModel
from ..geometry.pose import invert

MIN_DIAMETER_PX = 6.0
"""Smallest apparent target diameter the detectors locate reliably (the DoG candidates need a blob of about 3 px
radius above the noise; a checkerboard's saddle fit needs a few pixels per quadrant)."""
BORDER_MARGIN_PX = 2.0
"""The detector rejects an outline within 2 px of the image border (``image.detect``: flag ``border``)."""
MAX_INCIDENCE_RAD = np.radians(60.0)
"""Flat targets (disks, quadrant targets) seen more obliquely than this are foreshortened to a sliver: the ellipse
and saddle fits lose their precision and their sign of tilt."""
DETECTION_RANGE_M = (3.0, 15.0)
"""The detector's plausible range of target distances (``image.detect.RANGE_M``)."""
OCCLUDER_TUBE_M = 0.03
"""Radius of the line-of-sight tube: a scan point this close to the ray from the camera to a target's centre is in
the way (a few scan point spacings at 5-10 m; well under a target's radius)."""
OCCLUDER_MIN_POINTS = 3
"""Scan points inside the tube that hide a target (one stray return, a mixed pixel, is not a wall)."""
OCCLUDER_CLEAR_EYE_M = 0.3
"""Scan points this close to the camera are its own housing or mount, not an occluder."""
OCCLUDER_CLEAR_TARGET_M = 0.08
"""Beyond its radius, points this close to a target's centre are its own surface and stand."""
MIN_P_IN_VIEW = 0.1
"""A target less likely than this to be in view at an uncertain pose is not counted."""


@dataclass(frozen=True, eq=False)
class PlanTargets:
    """The scene's targets in the body frame, as the planner knows them (from the scan, or a design).

    ids : target ids; kinds : "sphere" | "circle" | "checkerboard" | "picked"; size_m (N,) diameter of a sphere or
    disk, side of a quadrant target (0 for picked points); centres_body (N, 3) metres; cov_body (N, 3, 3) their prior
    covariance (scan noise), m^2; normals_body (N, 3) unit normal of a flat target towards the scanner (zeros for
    spheres and picked points: no incidence limit).
    """

    ids: tuple
    kinds: tuple
    size_m: np.ndarray
    centres_body: np.ndarray
    cov_body: np.ndarray
    normals_body: np.ndarray

    def __post_init__(self):
        c = np.asarray(self.centres_body, dtype=np.float64).reshape(-1, 3)
        n = len(c)
        object.__setattr__(self, "centres_body", c)
        object.__setattr__(self, "cov_body", np.asarray(self.cov_body, dtype=np.float64).reshape(n, 3, 3))
        object.__setattr__(self, "normals_body", np.asarray(self.normals_body, dtype=np.float64).reshape(n, 3))
        object.__setattr__(self, "size_m", np.asarray(self.size_m, dtype=np.float64).reshape(n))
        object.__setattr__(self, "ids", tuple(str(i) for i in self.ids))
        object.__setattr__(self, "kinds", tuple(str(k) for k in self.kinds))
        if len(self.ids) != n or len(self.kinds) != n:
            raise ValueError(f"{len(self.ids)} ids and {len(self.kinds)} kinds for {n} targets")

    def __len__(self) -> int:
        return len(self.centres_body)


@dataclass(frozen=True)
class VisibilityOptions:
    """min_diameter_px : smallest apparent diameter; border_px : clearance of the outline from the image border;
    max_incidence_rad : of flat targets; range_m : (near, far) distance the detectors accept; pose_sigma_rad :
    how well the camera's pose is known when planning (the drawings' nominal: degrees; a previous calibration:
    ~0), turned into an image shift of ``f * pose_sigma_rad`` pixels; tube_m, min_points, clear_eye_m,
    clear_target_m : the occlusion test (see the module constants)."""

    min_diameter_px: float = MIN_DIAMETER_PX
    border_px: float = BORDER_MARGIN_PX
    max_incidence_rad: float = MAX_INCIDENCE_RAD
    range_m: tuple[float, float] = DETECTION_RANGE_M
    pose_sigma_rad: float = 0.0
    tube_m: float = OCCLUDER_TUBE_M
    min_points: int = OCCLUDER_MIN_POINTS
    clear_eye_m: float = OCCLUDER_CLEAR_EYE_M
    clear_target_m: float = OCCLUDER_CLEAR_TARGET_M


@dataclass(frozen=True, eq=False)
class Visibility:
    """What one camera sees at one pose; every array (N,) over the targets.

    uv (N, 2) projected centres (NaN behind the camera); radius_px apparent radius; range_m; incidence_rad (0 for
    spheres); in_frustum (whole outline inside the image, clear of the border, at the pose given); occluded (the
    scan shows something in the way; False without a scan); p_in_view probability of being in view at the uncertain
    pose (1/0 when the pose is exact); seen = p_in_view >= MIN_P_IN_VIEW and every other test passed.
    """

    uv: np.ndarray
    radius_px: np.ndarray
    range_m: np.ndarray
    incidence_rad: np.ndarray
    in_frustum: np.ndarray
    occluded: np.ndarray
    p_in_view: np.ndarray
    seen: np.ndarray

    @property
    def n_seen(self) -> int:
        return int(np.count_nonzero(self.seen))


class Occluders:
    """The scan's points in the body frame, for line-of-sight tests (scipy ``cKDTree``).

    ``points_body`` (M, 3) metres. Results are cached per (camera centre rounded to a centimetre, target), so the
    many pan-tilt positions of a plan, whose camera centres differ by centimetres, cost little.
    """

    EYE_ROUND_M = 0.01

    def __init__(self, points_body: np.ndarray):
        from scipy.spatial import cKDTree

        p = np.asarray(points_body, dtype=np.float64).reshape(-1, 3)
        self.n_points = len(p)
        self.tree = cKDTree(p) if len(p) else None
        self._cache: dict = {}

    def blocked(self, eye_body: np.ndarray, targets: PlanTargets, options: VisibilityOptions,
                which: Sequence[int] | None = None) -> np.ndarray:
        """(N,) bool: scan points lie on the line of sight from ``eye_body`` (3,) to each target's centre."""
        out = np.zeros(len(targets), bool)
        if self.tree is None:
            return out
        key_eye = tuple(np.round(np.asarray(eye_body, float) / self.EYE_ROUND_M).astype(int))
        for i in (range(len(targets)) if which is None else which):
            key = (key_eye, int(i))
            if key not in self._cache:
                self._cache[key] = self._segment_blocked(np.asarray(eye_body, float), targets.centres_body[i],
                                                         0.5 * float(targets.size_m[i]), options)
            out[i] = self._cache[key]
        return out

    def _segment_blocked(self, eye, centre, radius_m, o: VisibilityOptions) -> bool:
        d = centre - eye
        length = float(np.linalg.norm(d))
        start, stop = o.clear_eye_m, length - radius_m - o.clear_target_m
        if stop <= start:
            return False
        s = np.arange(start, stop, o.tube_m)
        samples = eye + np.outer(s / length, d)
        counts = self.tree.query_ball_point(samples, o.tube_m, return_length=True)
        return int(np.sum(counts)) >= o.min_points


def visibility(camera: CameraModel, T_body_cam: np.ndarray, targets: PlanTargets,
               options: VisibilityOptions = VisibilityOptions(), occluders: Occluders | None = None) -> Visibility:
    """Which targets ``camera`` at ``T_body_cam`` (4, 4) sees (see :class:`Visibility`)."""
    n = len(targets)
    T_cam_body = invert(T_body_cam)
    p_cam = targets.centres_body @ T_cam_body[:3, :3].T + T_cam_body[:3, 3]
    uv = camera.project(p_cam)
    rng = np.linalg.norm(p_cam, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        radius = np.where(p_cam[:, 2] > 1e-6, 0.5 * camera.fx * targets.size_m / p_cam[:, 2], 0.0)
    ray = targets.centres_body - T_body_cam[:3, 3]
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
    flat = np.linalg.norm(targets.normals_body, axis=1) > 0.5
    # a flat target faces the scanner; from behind (normal away from the camera) it is not seen
    cos_inc = -np.einsum("ij,ij->i", ray, targets.normals_body)
    incidence = np.where(flat, np.arccos(np.clip(np.abs(cos_inc), 0.0, 1.0)), 0.0)
    facing = ~flat | ((cos_inc > 0) & (incidence <= options.max_incidence_rad))
    # clearance of the outline from the border, in pixels (negative: outside)
    finite = np.all(np.isfinite(uv), axis=1)
    uvf = np.where(finite[:, None], uv, -1e9)
    clear = np.min(np.column_stack([uvf[:, 0] + 0.5, camera.width - 0.5 - uvf[:, 0],
                                    uvf[:, 1] + 0.5, camera.height - 0.5 - uvf[:, 1]]), axis=1)
    clear = clear - radius - options.border_px
    in_frustum = finite & (p_cam[:, 2] > 0) & (clear >= 0)
    if options.pose_sigma_rad > 0:
        s_px = max(camera.fx, camera.fy) * options.pose_sigma_rad
        # each of the 4 borders independently: P(clear of u-min) P(clear of u-max) ... with a shift ~ N(0, s_px)
        du = np.column_stack([uvf[:, 0] + 0.5, camera.width - 0.5 - uvf[:, 0]]) - (radius + options.border_px)[:, None]
        dv = np.column_stack([uvf[:, 1] + 0.5, camera.height - 0.5 - uvf[:, 1]]) - (radius + options.border_px)[:, None]
        # one shift per axis moves the target towards one border and away from the other
        p_u = np.clip(ndtr(du[:, 0] / s_px) + ndtr(du[:, 1] / s_px) - 1.0, 0.0, 1.0)
        p_v = np.clip(ndtr(dv[:, 0] / s_px) + ndtr(dv[:, 1] / s_px) - 1.0, 0.0, 1.0)
        p = np.where(finite & (p_cam[:, 2] > 0), p_u * p_v, 0.0)
    else:
        p = in_frustum.astype(float)
    # a picked point has no known size (0): it is seen wherever its centre is in view
    sized = ((2 * radius >= options.min_diameter_px) | (targets.size_m <= 0)) & (rng >= options.range_m[0]) & \
        (rng <= options.range_m[1])
    candidate = sized & facing & (p >= MIN_P_IN_VIEW)
    occluded = np.zeros(n, bool)
    if occluders is not None and np.any(candidate):
        occluded = occluders.blocked(T_body_cam[:3, 3], targets, options, np.flatnonzero(candidate))
    seen = candidate & ~occluded
    return Visibility(uv, radius, rng, incidence, in_frustum, occluded, np.where(seen, p, 0.0), seen)


# ----------------------------------------------------------------------------------------------------------------
# Detection noise
# ----------------------------------------------------------------------------------------------------------------

REFERENCE_RADIUS_PX = 8.0
"""Apparent radius at which the coefficients of :data:`DETECTION_SIGMA` are given."""

DETECTION_SIGMA = {
    ("thermal", "sphere"): (0.0068, 0.6),
    ("thermal", "circle"): (0.0080, 0.5),
    ("thermal", "checkerboard"): (0.0185, 1.0),
    ("visible", "sphere"): (0.10, 1.7),
    ("visible", "circle"): (0.070, 0.5),
    ("visible", "checkerboard"): (0.046, 1.0),
}
"""(sigma px at :data:`REFERENCE_RADIUS_PX`, exponent b): ``sigma = a (r_ref / r)^b`` per modality and kind, at the
reference contrast to noise (thermal: :data:`REFERENCE_NETD_K` against :data:`REFERENCE_CONTRAST_K`; visible:
:data:`REFERENCE_NOISE_GREY` grey levels). Fitted by ``tools/bench_plan.py --fit-noise 101 102 103`` on the
simulator's ROAZ II sessions (0.05 deg scan; 151 thermal and 169 visible detections made at the true predictions):
``a`` is the RMS of the ACTUAL errors against the true projections (trimmed at 5x the median), ``b`` the log-log
slope of the detectors' claimed sigmas (clipped to 0.5..2). The detectors claim 0.75-1.0x these for thermal
targets and 0.35-0.7x for visible ones; calibrate scales a camera's covariances up by its residuals (variance
factor) when they are optimistic, so the actual errors are what its sigma rests on."""

PICKED_SIGMA_PX = 0.5
"""A point picked by hand in an image (a careful click at the target's centre)."""

REFERENCE_NETD_K = 0.05
"""Thermal noise at which :data:`DETECTION_SIGMA` holds (the THERMAL-EYE 5000XP class, the simulator's default)."""
REFERENCE_CONTRAST_K = 10.0
"""Target-to-background contrast at which :data:`DETECTION_SIGMA` holds (a sphere heated 10 K above ambient)."""
REFERENCE_NOISE_GREY = 2.0
"""Visible pixel noise (8-bit grey levels) at which :data:`DETECTION_SIGMA` holds."""


@dataclass(frozen=True)
class DetectionNoise:
    """The standard deviation of a detection's centre, per axis, pixels: ``a (r_ref / r)^b`` times the noise ratio.

    A least-squares edge or pixel fit's sigma is proportional to the image noise over the contrast, which is how
    the other conditions are scaled: thermal by ``(netd_k / REFERENCE_NETD_K) (REFERENCE_CONTRAST_K / contrast_k)``,
    visible by ``noise_grey / REFERENCE_NOISE_GREY``. ``override_px`` {camera: sigma px} replaces the model for a
    camera (e.g. from a previous calibration's residuals).
    """

    netd_k: float = REFERENCE_NETD_K
    contrast_k: float = REFERENCE_CONTRAST_K
    noise_grey: float = REFERENCE_NOISE_GREY
    coefficients: dict = field(default_factory=lambda: dict(DETECTION_SIGMA))
    override_px: dict = field(default_factory=dict)

    def ratio(self, modality: str) -> float:
        """The noise-to-contrast factor against the reference conditions."""
        if modality == "thermal":
            return (self.netd_k / REFERENCE_NETD_K) * (REFERENCE_CONTRAST_K / self.contrast_k)
        return self.noise_grey / REFERENCE_NOISE_GREY

    def sigma_px(self, camera: str, modality: str, kinds: Sequence[str], radius_px: np.ndarray) -> np.ndarray:
        """(N,) per-axis sigma of detections of targets of ``kinds`` at apparent radii ``radius_px``."""
        r = np.maximum(np.asarray(radius_px, dtype=np.float64), 1e-3)
        if camera in self.override_px:
            return np.full(len(r), float(self.override_px[camera]))
        out = np.empty(len(r))
        for i, (k, ri) in enumerate(zip(kinds, r)):
            if k == "picked":
                out[i] = PICKED_SIGMA_PX
                continue
            a, b = self.coefficients.get((modality, k), self.coefficients[(modality, "sphere")])
            out[i] = a * (REFERENCE_RADIUS_PX / ri) ** b
        return out * self.ratio(modality)
