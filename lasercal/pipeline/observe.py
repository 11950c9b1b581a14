"""Where a detection becomes an observation: one capture seen by one camera.

:func:`observe_capture` is the one per-image step of every job (both passes of ``calibrate``, and ``check``):

1. predict the targets in the image from a given camera pose ``T_body_cam`` (:func:`expected_targets`);
2. read the image and check its size against the intrinsics;
3. detect the targets near their predictions (and, when asked and too few are found there, in the whole image);
4. keep the plausible detections (:func:`detection_problem`: the detector's own rejections, a finite centre
   inside the image with a symmetric positive-definite covariance (:func:`valid_detection`), a sigma neither
   below :data:`MIN_DETECTION_SIGMA_PX` nor beyond a fraction of the target's image, and an image size near the
   prediction's); the others are dropped with their reason (``CaptureObservation.dropped``), never trusted;
5. associate them with target indices: the detector's association with the predictions (its ``target_id``), and,
   when there are enough detections, the PnP match against the scan targets
   (:func:`lasercal.solve.correspond.match_detections`, called only here).

The result, a :class:`CaptureObservation`, holds rows of image points (:class:`ImagePoint`: target index, uv, cov,
source) and the match; it does not decide whether the image is used: each job applies its own acceptance rule
(``calibrate`` wants a PnP-verified match or at least 3 distinct predicted targets; ``check`` takes every
associated point). Hand-picked image points (a ``picks`` CSV per capture and camera) are rows with source
``"picked"`` and their target from the pick's id (:func:`observe_picks`): the same record, without another copy of
the flow; :func:`observe` chooses between the two for a capture and camera.

:func:`detector_targets` resolves the session's target specs into what the detector looks for (kinds and sizes),
once for every job. Nothing here prints: what happened on the way is in ``CaptureObservation.notes``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DegenerateError, InputError
from ..geometry.pose import invert, transform_points

DEFAULT_DETECTION_KINDS = ("sphere", "circle", "checkerboard")
"""What the detector looks for when the session names no detectable kind (its targets are picked in the scan)."""
DEFAULT_TARGET_SIZE_M = 0.145
"""Size a target of a kind the session does not size is predicted with (the usual sphere's diameter): only the
predicted radius depends on it, and the detector measures the real one."""
PREDICTION_MARGIN = 0.1
"""Predictions this fraction of the larger image side outside the image are still searched (the nominal pose is
only good to a few degrees, so a target predicted just outside may be inside)."""
MIN_RANGE_M = 0.5
"""Targets nearer than this in front of the camera are not predicted (behind it or at the lens: no image)."""
MIN_DETECTION_SIGMA_PX = 1e-3
"""A detection claiming a smaller centre sigma is over-confident (8-bit quantisation alone gives ~0.005 px on a
target of a few pixels' radius): it would outweigh every other point in the joint fit."""
MAX_DETECTION_SIGMA_FRACTION = 0.5
"""A centre sigma above this fraction of the target's image radius means the fit did not locate the centre."""
MAX_SIZE_RATIO = 2.0
"""A detection associated with a prediction whose image radius differs from the predicted one by more than this
factor is not that target (the nominal pose is good to a few cm at metres: a few percent in size)."""


# --- inputs ----------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class DetectorTargets:
    """What the detector looks for, from the session's target specs.

    sizes_m : {kind: diameter (sphere, circle) or side (checkerboard), m}; kinds : the kinds to detect
    """

    sizes_m: dict
    kinds: tuple


def detector_targets(session) -> DetectorTargets:
    """The kinds and sizes of the session's ``scan.targets`` (picked points have neither)."""
    sizes = {}
    for spec in (session.scan_target_specs or (session.scan_targets,)):
        if spec.kind != "picked":
            sizes[spec.kind] = spec.diameter_m or spec.size_m
    return DetectorTargets(sizes, tuple(sizes) or DEFAULT_DETECTION_KINDS)


@dataclass(frozen=True, eq=False)
class BodyTargets:
    """The targets an observation looks for, in the body frame.

    ids : (N,) str; kinds : (N,) "sphere" | "circle" | "checkerboard" | "picked"; xyz_body : (N, 3) m;
    cov_body : (N, 3, 3) m^2; source : where they come from (for messages)
    """

    ids: tuple
    kinds: tuple
    xyz_body: np.ndarray
    cov_body: np.ndarray
    source: str = ""

    def index(self) -> dict:
        """{target id: index}."""
        return {tid: k for k, tid in enumerate(self.ids)}

    @property
    def match_kinds(self) -> tuple | None:
        """Kinds for the PnP match (a detection only matches a target of its kind); None when some target was
        picked by hand (a picked point has no kind the detector knows)."""
        return None if any(k == "picked" for k in self.kinds) else self.kinds


@dataclass(frozen=True)
class ObserveOptions:
    """How one image is searched.

    search_rad : how far (as an angle seen from the camera) a target may lie from its prediction
    min_matches : fewest valid detections for a PnP match of the image's own (None: no match, predictions only)
    whole_image_fallback : when fewer than ``min_matches`` are found near the predictions, detect in the whole
        image too and keep whichever found more (the prediction may be further off than the gate)
    """

    search_rad: float
    min_matches: int | None = None
    whole_image_fallback: bool = False


# --- the observation -----------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class ImagePoint:
    """One image point of a target.

    uv : (2,) px (OpenCV convention); cov : (2, 2) px^2; kind : the detector's kind (or the pick's);
    source : "detected" | "picked"; target : index into the BodyTargets this point is associated with by
    prediction (the detector's association, or a pick's id), None if none
    """

    uv: np.ndarray
    cov: np.ndarray
    kind: str
    source: str = "detected"
    target: int | None = None

    @property
    def sigma_px(self) -> np.ndarray:
        return np.sqrt(np.diag(self.cov))


@dataclass(frozen=True, eq=False)
class CaptureObservation:
    """One camera's image of one capture, observed.

    capture, camera, image : which image; T_body_cam : (4, 4) the pose the targets were predicted from;
    n_predicted : targets predicted in view; points : the valid image points, in order;
    match : the PnP match of ``points`` to the targets (MatchResult; for picks, their PnP with method "picked"), or
    None (too few points, or it failed);
    notes : what happened on the way (whole-image fallback, a failed match, dropped detections), for the log
    dropped : the detections dropped as implausible, "kind id at (u, v) px dropped: reason"
    """

    capture: str
    camera: str
    image: Path
    T_body_cam: np.ndarray
    n_predicted: int
    points: tuple[ImagePoint, ...]
    match: object = None
    notes: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()
    """things the user should fix that did not stop the observation (a pick with an unknown id, say)"""
    dropped: tuple[str, ...] = ()
    """detections that failed :func:`detection_problem`, each with its reason (also in ``notes``)"""

    @property
    def verified(self) -> bool:
        """The associations come from a PnP match of the image's own."""
        return self.match is not None

    def predicted_pairs(self) -> list[tuple[int, int]]:
        """(point index, target index) of the points associated by prediction."""
        return [(i, p.target) for i, p in enumerate(self.points) if p.target is not None]

    def pairs(self) -> list[tuple[int, int]]:
        """(point index, target index): the match's pairs when there is a match, else the predicted ones."""
        return list(self.match.pairs) if self.match is not None else self.predicted_pairs()


DETECTION_SIGMA_MAX_PX = 20.0
"""Largest standard deviation (px, along the worst axis) of a usable detection: scene targets 5-10 m away are tens
of pixels apart, so a centre less certain than this cannot say which target it is. Kept in, one such detection
(a quadrant fit that did not converge gave 26,000 px) sets the PnP inlier threshold and the ambiguity gate of the
whole image to 10^5 px, and every detection of it is reported "ambiguous"."""


def valid_detection(uv, cov) -> bool:
    """The one validity test of a detection: a finite centre with a symmetric positive definite covariance whose
    sigma is at most :data:`DETECTION_SIGMA_MAX_PX` (a fit that did not converge cleanly can return a degenerate or
    a meaningless one: such a detection is dropped, not trusted)."""
    cov = np.asarray(cov, float)
    if not (np.all(np.isfinite(uv)) and np.all(np.isfinite(cov)) and np.allclose(cov, cov.T, atol=1e-12)):
        return False
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        return False
    return float(np.linalg.eigvalsh(cov)[-1]) <= DETECTION_SIGMA_MAX_PX ** 2


def detection_problem(d, camera, expected_radius_px: float | None = None) -> str:
    """Why detection ``d`` (:class:`lasercal.image.detect.Detection`) must not be trusted, or "" when it is
    plausible (module docstring, step 4). ``expected_radius_px``: the predicted image radius of the target the
    detector associated it with (None: not associated)."""
    if not d.usable:
        return "rejected by the detector (" + ", ".join(f for f in d.flags if f in d.REJECT) + ")"
    if not valid_detection(d.uv, d.cov):
        return "degenerate fit (non-finite centre or covariance not positive definite)"
    u, v = np.asarray(d.uv, float)
    if not (-0.5 <= u <= camera.width - 0.5 and -0.5 <= v <= camera.height - 0.5):
        return f"centre ({u:.1f}, {v:.1f}) px outside the {camera.width}x{camera.height} image"
    sigma = float(np.sqrt(np.linalg.eigvalsh(np.asarray(d.cov, float)).max()))
    if sigma < MIN_DETECTION_SIGMA_PX:
        return f"sigma {sigma:.1e} px below {MIN_DETECTION_SIGMA_PX:g} px (an over-confident fit)"
    if np.isfinite(d.radius_px) and d.radius_px > 0 and sigma > MAX_DETECTION_SIGMA_FRACTION * d.radius_px:
        return (f"sigma {sigma:.2f} px above {MAX_DETECTION_SIGMA_FRACTION:g} of its {d.radius_px:.1f} px radius "
                "(centre not located)")
    if expected_radius_px and np.isfinite(d.radius_px) and d.radius_px > 0:
        ratio = d.radius_px / expected_radius_px
        if not 1 / MAX_SIZE_RATIO <= ratio <= MAX_SIZE_RATIO:
            return (f"radius {d.radius_px:.1f} px against {expected_radius_px:.1f} px predicted for target "
                    f"{d.target_id} (not that target)")
    return ""


def expected_targets(camera, T_body_cam, targets: BodyTargets, sizes_m: dict) -> list:
    """Predicted image positions and radii (:class:`lasercal.image.detect.ExpectedTarget`) of the targets in front
    of ``camera`` at ``T_body_cam`` (4, 4), for the detector."""
    from ..image.detect import ExpectedTarget

    p = transform_points(invert(T_body_cam), targets.xyz_body)
    uv = camera.project(p)
    inside = camera.in_image(uv, -PREDICTION_MARGIN * max(camera.width, camera.height))
    out = []
    for i in np.flatnonzero(inside & (p[:, 2] > MIN_RANGE_M)):
        kind = targets.kinds[i]
        size = sizes_m.get(kind, DEFAULT_TARGET_SIZE_M)
        out.append(ExpectedTarget(uv=uv[i], radius_px=float(camera.fx * (size / 2) / p[i, 2]),
                                  kind=kind if kind in sizes_m else None, target_id=targets.ids[i]))
    return out


def _read_checked(path, spec) -> np.ndarray:
    from ..image.load import read_image

    camera = spec.intrinsics
    img = read_image(path)
    if img.shape[:2] != (camera.height, camera.width):
        raise InputError(f"image is {img.shape[1]}x{img.shape[0]} but the intrinsics say "
                         f"{camera.width}x{camera.height}", path=str(path),
                         fix=f"check the image belongs to camera '{spec.name}'")
    return img


def _detect(img, spec, detector: DetectorTargets, expected=None, gate_px=None) -> tuple[list, list]:
    """(plausible detections, reasons of the dropped ones: "kind at (u, v): why"). Candidates the detector matched
    to no prediction ("unexpected": other blobs in the scene) are not targets and are not listed."""
    from ..image.detect import detect_targets

    found = detect_targets(img, spec.intrinsics, spec.modality, detector.kinds, detector.sizes_m, expected=expected,
                           search_radius_px=gate_px, keep_rejected=True)
    radius = {e.target_id: e.radius_px for e in (expected or ())}
    kept, dropped = [], []
    for d in found:
        if "unexpected" in d.flags:
            continue
        why = detection_problem(d, spec.intrinsics, radius.get(d.target_id))
        if not why:
            kept.append(d)
        elif d.usable or d.target_id is not None:      # the detector's own rejections of strays stay unlisted
            where = np.asarray(d.uv, float)
            dropped.append(f"{d.kind} {d.target_id or ''} at ({where[0]:.1f}, {where[1]:.1f}) px dropped: {why}"
                           .replace("  ", " "))
    return kept, dropped


def _match(points, targets: BodyTargets, spec, T_body_cam, min_matches: int):
    """The PnP match of the points to the targets from the predicted pose (the one call of match_detections)."""
    from ..solve.correspond import MatchOptions, match_detections

    return match_detections(np.array([p.uv for p in points]), targets.xyz_body, spec.intrinsics, T_body_cam,
                            uv_cov=np.array([p.cov for p in points]), detection_kinds=[p.kind for p in points],
                            target_kinds=targets.match_kinds, target_ids=list(targets.ids),
                            points_cov=targets.cov_body,
                            options=MatchOptions(min_matches=min_matches))


def observe_capture(capture: str, spec, image_path, T_body_cam: np.ndarray, targets: BodyTargets,
                    detector: DetectorTargets, options: ObserveOptions) -> CaptureObservation:
    """Observe one image: predict, read, detect, validate, associate, match (module docstring).

    Parameters
    ----------
    capture : the capture id; spec : the camera's :class:`lasercal.model.robot.CameraSpec`; image_path : its image
    T_body_cam : (4, 4) pose the targets are predicted from (the drawings' nominal, a solved chain, a calibration)
    targets : the targets in the body frame; detector : kinds and sizes (:func:`detector_targets`)
    options : search gate, PnP match and whole-image fallback (:class:`ObserveOptions`)

    Raises
    ------
    InputError / OSError : the image cannot be read or its size is not the intrinsics'. A failed PnP match is not an
    error: the observation then has ``match`` None and a note.
    """
    camera = spec.intrinsics
    img = _read_checked(image_path, spec)
    expected = expected_targets(camera, T_body_cam, targets, detector.sizes_m)
    gate_px = 0.5 * (camera.fx + camera.fy) * options.search_rad
    dets, dropped = _detect(img, spec, detector, expected, gate_px)
    notes = []
    if options.whole_image_fallback and options.min_matches is not None and len(dets) < options.min_matches:
        blind, blind_dropped = _detect(img, spec, detector)
        if len(blind) > len(dets):
            notes.append(f"{len(dets)} found near the predictions, {len(blind)} in the whole image: matching those")
            dets, dropped = blind, blind_dropped
    index = targets.index()
    points = tuple(ImagePoint(np.asarray(d.uv, float), np.asarray(d.cov, float), d.kind, "detected",
                              index.get(d.target_id)) for d in dets)
    match = None
    if options.min_matches is not None and len(points) >= options.min_matches:
        try:
            match = _match(points, targets, spec, T_body_cam, options.min_matches)
        except DegenerateError as exc:
            notes.append(f"PnP matching failed ({exc}); using the predictions")
    return CaptureObservation(capture, spec.name, Path(image_path), np.asarray(T_body_cam, float), len(expected),
                              points, match, tuple(notes) + tuple(dropped), dropped=tuple(dropped))


# --- picked image points -------------------------------------------------------------------------------------------

def observe_picks(capture, spec, targets: BodyTargets, pick_sigma_px: float, *, fiducial_ids=(),
                  require_pose: bool = True) -> CaptureObservation:
    """A camera's hand-picked image points in one capture as its observation (FORMATS.md "Picked image points").

    ``capture`` is the session's :class:`lasercal.model.Capture` (its ``picks[spec.name]`` file is read strictly: a
    malformed file raises InputError naming the file and line). Each pick is an :class:`ImagePoint` with source
    ``"picked"`` and its target from the pick's id; no image is read and nothing is detected. With ``require_pose``
    the picks must give the capture's own pose (PnP, :func:`lasercal.pipeline.picks.picked_pose`): too few usable
    picks or no pose from them raise DegenerateError with the reason, and the pose is the observation's ``match``
    (method ``"picked"``). Picks left out one by one (unknown id, outside the image) are in ``warnings``.
    """
    from ..solve.correspond import MatchResult
    from .picks import picked_observation, picked_pose

    picked = picked_observation(capture, spec.name, spec.intrinsics, targets.ids, pick_sigma_px, fiducial_ids)
    points = tuple(ImagePoint(picked.uv[k], picked.cov[k], "picked", "picked", int(t))
                   for k, t in enumerate(picked.target_index))
    warnings = tuple(f"{capture.id}/{spec.name}: pick left out: {i.text()}" for i in picked.issues if i.line)
    match = None
    if require_pose:
        if not picked.enough:
            raise DegenerateError(picked.reason, fix=f"pick at least 4 targets spread over the image in "
                                                     f"{picked.path.name}")
        pnp, why = picked_pose(picked, spec.intrinsics, targets.xyz_body, targets.cov_body)
        if pnp is None:
            raise DegenerateError(f"no pose from the picks in {picked.path.name}: {why}",
                                  fix="check the picks' ids and pixels (lasercal validate SESSION)")
        match = MatchResult(pairs=[(k, p.target) for k, p in enumerate(points)], unmatched_detections=[],
                            unmatched_targets_in_view=[], pnp=pnp, method="picked", ambiguous=[], iterations=0)
    return CaptureObservation(capture.id, spec.name, picked.path, np.full((4, 4), np.nan) if match is None
                              else match.T_body_cam, len(points), points, match,
                              (f"{picked.n_read} picked, {len(points)} used",), warnings)


def observe(capture, spec, T_body_cam: np.ndarray, targets: BodyTargets, detector: DetectorTargets,
            options: ObserveOptions, *, pick_sigma_px: float, fiducial_ids=(), require_pose: bool = True
            ) -> CaptureObservation:
    """The observation of camera ``spec`` in ``capture`` (a :class:`lasercal.model.Capture`): its picks when the
    capture has picks for that camera (:func:`observe_picks`), else its image (:func:`observe_capture`)."""
    if spec.name in capture.picks:
        return observe_picks(capture, spec, targets, pick_sigma_px, fiducial_ids=fiducial_ids,
                             require_pose=require_pose)
    return observe_capture(capture.id, spec, capture.images[spec.name], T_body_cam, targets, detector, options)
