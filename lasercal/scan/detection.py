"""What target detection is tuned by and what it reports besides the targets.

:class:`DetectOptions` (the noise model and the tests' thresholds), :class:`Found` (one target in a part's local
frame, before ids are given), :class:`Rejection` (a candidate that failed a test, with the numbers) and
:class:`DetectReport` (the rejections and the notes of one :func:`lasercal.scan.targets.detect_targets` run).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .noise import TlsNoise


@dataclass(frozen=True)
class DetectOptions:
    """Tuning of :func:`detect_targets` (defaults: FARO Focus3D class, 2 mm range noise).

    Noise model (:mod:`lasercal.scan.noise`, :class:`~lasercal.scan.noise.TlsNoise`):
    range_sigma_m : range noise at normal incidence (on a return of ``reference_intensity``); covariances are the
        model's, scaled up by each fit's variance factor when its residuals are larger
    grazing_exponent : noise grows as 1 / cos(incidence) ** exponent
    intensity_exponent, reference_intensity : noise grows as (reference_intensity / intensity) ** exponent
    encoder_sigma_rad : angular noise of each point, radians
    beam_diameter_m, beam_divergence_rad : the beam's spot (edge blur, mixed pixels)
    angular_floor_rad, range_floor_m : per-target floor of the covariance (across / along the ray)
    dark_range_bias_m : the scanner's range bias on a return of zero intensity (weak returns read long), when known
        from its calibration; the fits then correct each point by it (0: unknown, not corrected; quadrant targets
        measure it themselves, their plane is that of the bright quadrants)

    Tests:
    min_points : fewer supporting points than this and a candidate is dropped
    min_coverage : a sphere must show at least this fraction of the points the grid should put on it
    max_incidence_deg : flat targets seen more obliquely are dropped. CONVENTIONS.md asks for <= 45 deg when
        targets are set up; a target found at a steeper angle is still measured (its covariance grows with the
        spacing along its tilted axis), up to this limit where the quadrants' points get too sparse and mixed
    min_quadrant_points : points per quadrant of a checkerboard (and a quarter of the points inside a disk)
    min_quadrant_spacings : a quadrant must be at least this many point spacings wide (along its tilted axis) to
        be searched for: candidates are the quadrants' edge-free cores, one pixel in from every edge, and a
        narrower quadrant leaves a core of one or two pixels, which any speck of texture matches. 4 spacings is
        >= 16 points a quadrant; 0.1 deg finds 200 mm targets out to ~14 m.
    min_disk_spacings : the same for a disk's diameter; 4.5 spacings is >= 16 points on the disk (4 a quadrant),
        which the disk's free-radius check needs to tell a disk of the right size from another dark blob.
    size_ratio : checkerboards whose fitted side lies within [size / ratio, size * ratio] of the given one are
        found (their fitted size is reported): prints are scaled, the spec is misremembered
    """

    range_sigma_m: float = 0.002
    grazing_exponent: float = 0.5
    intensity_exponent: float = 0.0
    reference_intensity: float = 0.8
    encoder_sigma_rad: float = 0.0
    beam_diameter_m: float = 0.0038
    beam_divergence_rad: float = 0.00019
    angular_floor_rad: float = 5e-6
    range_floor_m: float = 1e-4
    dark_range_bias_m: float = 0.0
    min_points: int = 12
    min_coverage: float = 0.5
    max_incidence_deg: float = 70.0
    min_quadrant_points: int = 4
    min_quadrant_spacings: float = 4.0
    min_disk_spacings: float = 4.5
    size_ratio: float = 1.6

    @property
    def noise(self) -> TlsNoise:
        """The noise model these options describe."""
        return TlsNoise(range_sigma_m=self.range_sigma_m, grazing_exponent=self.grazing_exponent,
                        intensity_exponent=self.intensity_exponent, reference_intensity=self.reference_intensity,
                        encoder_sigma_rad=self.encoder_sigma_rad, beam_diameter_m=self.beam_diameter_m,
                        beam_divergence_rad=self.beam_divergence_rad, angular_floor_rad=self.angular_floor_rad,
                        range_floor_m=self.range_floor_m, dark_range_bias_m=self.dark_range_bias_m)


@dataclass
class Found:
    """A target found in one part, in the part's local frame (see :class:`lasercal.scan.context.PartContext`).

    size_m : fitted size (checkerboard side, disk diameter) or the given one; incidence_deg : flat targets only
    """

    kind: str
    center_local: np.ndarray
    cov: np.ndarray
    n_points: int
    rms_m: float
    normal: np.ndarray = field(default_factory=lambda: np.zeros(3))
    size_m: float = float("nan")
    incidence_deg: float = float("nan")


def dedupe(fits: list[Found], min_sep: float) -> list[Found]:
    """The fits with most points first, dropping any within ``min_sep`` of one kept."""
    fits = sorted(fits, key=lambda f: -f.n_points)
    kept: list[Found] = []
    for f in fits:
        if all(np.linalg.norm(f.center_local - k.center_local) > min_sep for k in kept):
            kept.append(f)
    return kept


@dataclass(frozen=True)
class Rejection:
    """A candidate that failed a test: where, which test, and the numbers.

    kind : target kind searched for; part : index of the scan part; center : (3,) file frame, metres (the
    candidate's centre, fitted when the fit ran); test : short name of the test (e.g. "incidence", "contrast",
    "quadrant points", "size"); detail : the measured value against its limit, in words
    """

    kind: str
    part: int
    center: np.ndarray
    test: str
    detail: str

    def line(self) -> str:
        x, y, z = self.center
        return f"{self.kind} candidate at ({x:.3f}, {y:.3f}, {z:.3f}) in part {self.part}: {self.test}: {self.detail}"


@dataclass
class DetectReport:
    """What a detection run saw besides its targets: ``rejections`` (candidates that reached a fit or a test with
    numbers, and failed) and ``notes`` (kinds that cannot be detected at the part's sampling, with the sampling
    they would need)."""

    rejections: list[Rejection] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def reject(self, kind: str, part: int, center_file, test: str, detail: str) -> None:
        self.rejections.append(Rejection(kind, part, np.asarray(center_file, dtype=np.float64), test, detail))
