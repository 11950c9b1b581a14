"""Find targets in a laser scan, with covariances: :func:`detect_targets`.

Kinds (FORMATS.md "Target spec"): spheres of a known diameter, two-by-two checkerboard quadrant targets of side
``size_m``, flat disks of a known diameter. Every detection is a :class:`ScanTarget` in the FILE frame (float64: UTM
coordinates keep their millimetres) with a 3x3 covariance from its fit.

Two paths, same fits (:mod:`lasercal.scan.sphere`, :mod:`lasercal.scan.planar`):

- FAST PATH, organised scans (E57 rowIndex/columnIndex, organised PCD): the points are scattered into the
  scanner's range / intensity images, candidates are found with whole-image numpy / scipy.ndimage operations, and
  only candidate neighbourhoods are fitted. Cost: a few passes over the image, below the cost of reading the file.
- GENERAL PATH, unorganised clouds (PLY, LAS, XYZ, or parts without a grid): normal voting (spheres) and intensity
  regions on a k-nearest-neighbour graph (flat targets), candidates fitted the same way.

The scanner position of a part is the translation of its ``T_file_scan`` for organised parts and for parts with a
pose; otherwise it is unknown and the fits fall back to isotropic surface residuals.

Checks that keep false targets out: the fitted sphere must explain its silhouette (no points seen THROUGH it:
"free-space violations"), hold at least half the points a sphere there should show, fit at the noise level; flat
targets must be planar, of the right size, show high intensity contrast explained by the model, four quadrants of
at least 4 points each (checkerboard) at an incidence below ``max_incidence_deg``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..errors import InputError
from .context import PartContext
from .detection import DetectOptions, DetectReport, Found, Rejection
from .find_flat import find_flat
from .find_spheres import find_spheres

Progress = Callable[[int, int], None]
KIND_ORDER = ("sphere", "checkerboard", "circle")


@dataclass(frozen=True)
class ScanTarget:
    """One target found in the scan.

    id : "T01", "T02", ... (by part, then kind, then azimuth)
    kind : "sphere" | "checkerboard" | "circle"
    center : (3,) float64, FILE frame, metres (centre of the sphere / the quadrant crossing / the disk)
    cov : (3, 3) float64 covariance of ``center``, m^2 (:mod:`lasercal.scan.noise`)
    n_points : points in the final fit
    rms_m : RMS residual, metres (sphere: range residuals along the rays; flat: distance to the fitted plane)
    normal : (3,) unit normal of a flat target, towards the scanner; zeros for spheres
    part : index of the scan (``Scan.parts``) it was found in
    size_m : the target's size as measured: a checkerboard's side from its outer edge, a disk's fitted diameter;
        the given diameter for spheres; NaN when the scan does not show it (a quadrant print on a plain wall)
    incidence_deg : flat targets: angle between the beam and the target's normal (NaN when the scanner position
        is unknown, and for spheres)
    """

    id: str
    kind: str
    center: np.ndarray
    cov: np.ndarray
    n_points: int
    rms_m: float
    normal: np.ndarray
    part: int
    size_m: float = float("nan")
    incidence_deg: float = float("nan")

    @property
    def sigma_m(self) -> np.ndarray:
        """(3,) standard deviations of x, y, z, metres."""
        return np.sqrt(np.clip(np.diag(self.cov), 0.0, None))


# --- spec --------------------------------------------------------------------------------------------------------

def _specs(spec) -> list[tuple[str, float]]:
    """Normalise ``spec`` (TargetSpec, dict, or a sequence of them) to ``[(kind, size_m)]``."""
    items = spec if isinstance(spec, (list, tuple)) else [spec]
    out = []
    for s in items:
        if isinstance(s, dict):
            kind = s.get("kind")
            size = s.get("size_m") if kind == "checkerboard" else s.get("diameter_m")
        else:
            kind = getattr(s, "kind", None)
            size = getattr(s, "size_m", None) if kind == "checkerboard" else getattr(s, "diameter_m", None)
        if kind == "picked":
            raise InputError("targets of kind 'picked' are not detected in the scan",
                             fix="read them with lasercal.scan.read_picks, or give kind sphere|checkerboard|circle")
        if kind not in KIND_ORDER:
            raise InputError(f"unknown target kind {kind!r}", fix=f"use one of {', '.join(KIND_ORDER)}")
        if size is None or not np.isfinite(size) or not 0.005 <= float(size) <= 2.0:
            key = "size_m" if kind == "checkerboard" else "diameter_m"
            raise InputError(f"target {key}={size!r} is not a size in metres",
                             fix=f"give {key} in metres, e.g. {0.2 if kind == 'checkerboard' else 0.145}")
        out.append((kind, float(size)))
    if not out:
        raise InputError("no target kind given", fix="give at least one {kind: sphere, diameter_m: 0.145}")
    return out


# --- entry point -------------------------------------------------------------------------------------------------

def detect_targets(scan, spec, progress: Progress | None = None, options: DetectOptions | None = None,
                   report: DetectReport | None = None) -> list[ScanTarget]:
    """Find the targets of ``spec`` in every part of ``scan``.

    Parameters
    ----------
    scan : lasercal.scan.read.Scan
    spec : TargetSpec or dict ``{kind, diameter_m | size_m}``, or a sequence of them (several kinds in one pass)
    progress : optional ``progress(done, total)`` called as parts and stages finish
    options : DetectOptions
    report : a DetectReport to fill with the candidates that failed a test (with the test and its numbers) and
        notes on kinds that this scan's sampling cannot show

    Returns
    -------
    list of ScanTarget, file frame, ids T01.. by part, kind and azimuth. Empty when nothing was found.
    """
    specs = _specs(spec)
    options = options or DetectOptions()
    report = report if report is not None else DetectReport()
    total = max(len(scan.parts) * (1 + len(specs)), 1)
    done = 0
    found: list[tuple[int, float, int, Found, np.ndarray]] = []
    for ip, part in enumerate(scan.parts):
        ctx = PartContext(part, index=ip)
        done += 1
        if progress is not None:
            progress(done, total)
        for kind, size in specs:
            if ctx.n == 0:
                hits = []
            elif kind == "sphere":
                hits = find_spheres(ctx, size / 2, options, report)
            else:
                hits = find_flat(ctx, kind, size, options, report)
            for h in hits:
                found.append((ip, KIND_ORDER.index(kind), ctx.azimuth(h.center_local), h, ctx.local_origin))
            done += 1
            if progress is not None:
                progress(done, total)
    found.sort(key=lambda f: (f[0], f[1], f[2]))
    out = []
    for k, (ip, _, _, h, local_origin) in enumerate(found, start=1):
        out.append(ScanTarget(id=f"T{k:02d}", kind=h.kind, center=local_origin + h.center_local, cov=h.cov,
                              n_points=int(h.n_points), rms_m=float(h.rms_m), normal=np.asarray(h.normal, float),
                              part=ip, size_m=float(h.size_m), incidence_deg=float(h.incidence_deg)))
    return out


def angular_step_rad(part) -> float | None:
    """The angular step of an organised part (radians, between rows), or None for an unorganised one."""
    ctx = PartContext(part)
    if ctx.grid is None:
        return None
    return float(ctx.grid["step_row"])


def expected_sphere_points(step_rad: float, diameter_m: float, range_m: float) -> float:
    """Points a sphere of ``diameter_m`` shows at ``range_m`` on a grid of step ``step_rad`` (about)."""
    alpha = np.arcsin(min(diameter_m / 2 / range_m, 1.0))
    return float(np.pi * alpha ** 2 / step_rad ** 2)


__all__ = ["DetectOptions", "DetectReport", "Rejection", "ScanTarget", "angular_step_rad", "detect_targets",
           "expected_sphere_points"]
