"""Design the calibration site before going there: target sizes, the heating they need, where to put them, and
whether the robot's fiducials register unambiguously.

Pure functions on arrays (body frame, metres, radians):

- :func:`target_size_m` the size a target needs to be ``min_px`` pixels across at the far distance (the
  thermal-depth seed's rule: ``pixels = f size / distance``);
- :func:`heating_contrast_k` the contrast a thermal target needs: detectable (:data:`DETECT_CONTRAST_TO_NOISE`
  times the NETD) and precise (its detection sigma, from the planner's noise model, no worse than the scan's own
  sigma of the target seen from the camera);
- :func:`suggested_targets` target positions that fill each camera's image (three columns, two rows) at alternating
  near and far distances, across a pan-tilt camera's working range: the image covered (the solver's
  ``small_coverage``), depth spread (``coplanar_centred``), every pan-tilt position seeing several targets
  (``few_targets``);
- :func:`advice_for` the solver's degeneracy warnings turned into what to change on the site;
- :func:`check_fiducials` the registration's symmetric-layout guard (``scan.register.match_fiducials``) on the
  fiducial layout, whole and with each fiducial hidden, with the move it suggests, and the registration's predicted
  sigma (``scan.register.fit_rigid``).
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np

from ..errors import DegenerateError
from ..geometry.camera import CameraModel
from .visibility import DetectionNoise, PlanTargets

MIN_PIXELS_ACROSS = 10.0
"""Default apparent size a target should keep at the far distance: above the detectors' 6 px floor
(``visibility.MIN_DIAMETER_PX``) with room for the edge fits (the detection sigma falls with the size)."""
DETECT_CONTRAST_TO_NOISE = 20.0
"""A blob is a candidate when its difference-of-Gaussians response exceeds 8 noise sigmas (``image.detect``); the
response of a blob at its own scale is about 0.4 of its contrast, so contrast >= 20 NETD."""
SCAN_SIGMA_M = 0.0007
"""A sphere or disk centre from a FARO-class scan at 5-10 m (scan.register's noise model: 0.5-1 mm)."""
CAD_SIGMA_M = 0.001
"""Fiducial body coordinates from CAD or a total station."""
IMAGE_FRACTIONS_U = (0.2, 0.5, 0.8)
IMAGE_FRACTIONS_V = (0.3, 0.7)
"""Where suggested targets fall in the image (fractions of width and height): towards the corners, clear of the
border by more than a pose error of the drawings."""
MERGE_M = 0.6
"""Suggested targets closer than this are one target."""

ADVICE = {
    "few_targets": "add targets in the camera's field of view until it sees at least 6 at every capture, spread "
                   "over the image and 1-3 m apart in depth",
    "small_coverage": "spread the targets across the image, towards the corners (at least a fifth of the image "
                      "diagonal between the outermost ones), or bring them closer",
    "coplanar_centred": "put targets at different distances (some 1-3 m nearer, some farther) and towards the image "
                        "corners: depth trades with rotation when they lie in one plane in the middle",
    "few_angles": "capture at 3 or more pan-tilt positions with both pan and tilt varied (6-12 spread over the "
                  "working range): place targets so that every such position sees 6",
    "small_span": "spread the captures over at least 0.1 rad of pan and of tilt: place targets across the working "
                  "range so that the extreme positions still see 6",
}
"""What to change on the site for each of the solver's degeneracy warnings (``solve.diagnostics``)."""


@dataclass(frozen=True)
class FiducialCheck:
    """The registration's symmetric-layout guard on the fiducials.

    status : "ok" or "ambiguous"; problems : [(hidden fiducial id or None, message, suggested move)];
    sigma_at_centroid (6,) predicted T_body_scan sigma (m, rad) at the fiducials' centroid, all visible;
    centroid_body (3,); span_m : RMS distance of the fiducials from their centroid.
    """

    status: str
    problems: tuple
    sigma_at_centroid: np.ndarray
    centroid_body: np.ndarray
    span_m: float
    checked: int


def target_size_m(camera: CameraModel, far_m: float, min_px: float = MIN_PIXELS_ACROSS) -> float:
    """Diameter (or side) a target needs to be ``min_px`` pixels across at ``far_m`` (the smaller focal length)."""
    return float(min_px * far_m / min(camera.fx, camera.fy))


def pixels_across(camera: CameraModel, size_m: float, distance_m: float) -> float:
    return float(min(camera.fx, camera.fy) * size_m / distance_m)


def heating_contrast_k(camera: CameraModel, noise: DetectionNoise, kind: str, size_m: float, far_m: float,
                       scan_sigma_m: float = SCAN_SIGMA_M) -> tuple[float, float]:
    """(detectable, recommended) thermal contrast of a target against its background, kelvin, at ``far_m``.

    Detectable: :data:`DETECT_CONTRAST_TO_NOISE` x NETD. Recommended: the contrast at which the predicted detection
    sigma (px) equals the scan's sigma of the target as the camera sees it (``f scan_sigma / far``): more heating
    than that buys little, the scan then limits.
    """
    r = 0.5 * pixels_across(camera, size_m, far_m)
    at_ref = float(DetectionNoise(netd_k=noise.netd_k, contrast_k=1.0,
                                  coefficients=noise.coefficients).sigma_px("", "thermal", [kind], [r])[0])
    goal_px = min(camera.fx, camera.fy) * scan_sigma_m / far_m
    return float(DETECT_CONTRAST_TO_NOISE * noise.netd_k), float(at_ref / goal_px)


def suggested_targets(cameras: dict, poses: dict, near_m: float, far_m: float, kinds: dict,
                      sizes_m: dict, scan_sigma_m: float = SCAN_SIGMA_M) -> PlanTargets:
    """Target positions that fill every camera's image at alternating near and far distances.

    cameras : name -> CameraModel; poses : name -> list of T_body_cam (4, 4) (one for a fixed camera, several across
    a pan-tilt's working range); kinds : name -> target kind for that camera's targets; sizes_m : kind -> size.
    Targets face the camera that placed them; their prior sigma is ``scan_sigma_m``.
    """
    pts, kind_of, normals = [], [], []
    for name, cam in cameras.items():
        for p_i, T in enumerate(poses[name]):
            for iu, fu in enumerate(IMAGE_FRACTIONS_U):
                for iv, fv in enumerate(IMAGE_FRACTIONS_V):
                    depth = near_m if (iu + iv + p_i) % 2 == 0 else far_m
                    ray = cam.unproject(np.array([[fu * (cam.width - 1), fv * (cam.height - 1)]]))[0]
                    p_cam = ray / np.linalg.norm(ray) * depth
                    p = T[:3, :3] @ p_cam + T[:3, 3]
                    if any(np.linalg.norm(p - q) < MERGE_M for q in pts):
                        continue
                    pts.append(p)
                    kind_of.append(kinds[name])
                    n = T[:3, 3] - p
                    normals.append(n / np.linalg.norm(n) if kinds[name] != "sphere" else np.zeros(3))
    n = len(pts)
    return PlanTargets(ids=[f"D{k + 1:02d}" for k in range(n)], kinds=kind_of,
                       size_m=[sizes_m[k] for k in kind_of], centres_body=np.array(pts).reshape(-1, 3),
                       cov_body=np.broadcast_to(np.eye(3) * scan_sigma_m ** 2, (n, 3, 3)).copy(),
                       normals_body=np.array(normals).reshape(-1, 3))


def advice_for(warnings) -> list[str]:
    """One line per degeneracy warning: what is wrong (the solver's words) and what to change on the site."""
    out = []
    for w in warnings:
        out.append(f"{w.subject}: {w.message} -> {ADVICE.get(w.code, 'see the message')}")
    return out


def check_fiducials(fiducials_body: np.ndarray, ids, tol_m: float | None = None,
                    scan_sigma_m: float = SCAN_SIGMA_M, body_sigma_m: float = CAD_SIGMA_M) -> FiducialCheck:
    """Run the registration's matching on the fiducial layout itself, whole and with each fiducial hidden (a
    scanner rarely sees every one), so that a symmetric layout is found at the desk rather than at the dock."""
    from ..scan.register import DEFAULT_TOL_M, fit_rigid, match_fiducials

    F = np.asarray(fiducials_body, float).reshape(-1, 3)
    ids = [str(i) for i in ids]
    tol = DEFAULT_TOL_M if tol_m is None else tol_m
    problems = []
    subsets = [None] + (list(range(len(F))) if len(F) > 3 else [])
    for hidden in subsets:
        keep = [i for i in range(len(F)) if i != hidden]
        try:
            match_fiducials(F[keep], F, tol_m=tol, fiducial_ids=ids)
        except DegenerateError as exc:
            text = str(exc)
            move = exc.fix or ""
            problems.append((None if hidden is None else ids[hidden], text, move))
    cov = np.broadcast_to(np.eye(3) * scan_sigma_m ** 2, (len(F), 3, 3))
    fit = fit_rigid(F, F, cov, sigma_body_m=body_sigma_m, ids=ids)
    span = float(np.sqrt(np.mean(np.sum((F - F.mean(axis=0)) ** 2, axis=1))))
    return FiducialCheck("ok" if not problems else "ambiguous", tuple(problems), fit.sigma_at_centroid,
                         fit.centroid_body, span, len(subsets))


def symmetric_pairs(fiducials_body: np.ndarray, tol_m: float) -> list[tuple[int, int]]:
    """Pairs of fiducials whose distance to every other fiducial agrees within ``tol_m`` (a mirror pair): a quick
    reading aid for the message of :func:`check_fiducials`."""
    F = np.asarray(fiducials_body, float)
    D = np.linalg.norm(F[:, None] - F[None], axis=2)
    out = []
    for a, b in combinations(range(len(F)), 2):
        others = [k for k in range(len(F)) if k not in (a, b)]
        if others and np.all(np.abs(np.sort(D[a, others]) - np.sort(D[b, others])) < tol_m):
            out.append((a, b))
    return out
