"""A simulated terrestrial laser scanner (FARO Focus3D class) that casts rays through a :class:`Scene`.

Scanner-local frame (E57 spherical convention, ../shared/CONVENTIONS.md): z up, azimuth measured from +x about +z,
elevation from the xy plane; ``p = r (cos el cos az, cos el sin az, sin el)``. ``T_body_scanner`` maps scanner-local
points into the scene's body frame.

The scan is an organised grid with the same angular step in azimuth and elevation. Row 0 is the highest elevation
(as FARO exports), columns go with increasing azimuth. Invalid returns (nothing hit, out of the range window, too
weak) stay in the grid with ``invalid=True`` and zero coordinates, as in a FARO E57 export.

Measurement model, per ray (``inc`` is the incidence angle between the beam and the surface normal, ``t`` the true
range, ``s`` the return strength below):

- angles: the file reports the nominal grid angles; the beam really leaves along the grid angles plus Gaussian
  encoder noise (``encoder_sigma_deg``, per point) plus a slow angular wobble (``wobble_sigma_deg``, a smooth random
  function of the column, i.e. of time, with correlation length ``wobble_correlation_deg``: tripod and mirror-axis
  motion that every point of a small target shares), so the point lands slightly off the reported direction;
- return strength: ``s = reflectance * cos(inc) / (1 + (t / intensity_falloff_range_m) ** 2)``; the return is
  invalid when ``s < min_return_strength`` (very dark or very grazing surfaces drop out: holes), when nothing is
  hit, or when ``t`` is outside ``[min_range_m, max_range_m]``;
- range noise: ``r = t + bias + N(0, sigma)`` along the reported direction, with (see :func:`range_sigma`)
  ``sigma = hypot(range_sigma_m * (reference_strength / s) ** strength_exponent / max(cos(inc), grazing_cos_floor)
  ** grazing_exponent, range_sigma_per_m * t)``: the phase noise of the return falls with its strength (shot noise:
  exponent 0.5; FARO's data sheet, 0.95 mm at 90 % and 2.2 mm at 10 % reflectance, gives about 0.4), and a grazing
  beam spreads its footprint over a range interval;
- range bias (:func:`range_bias`): weak returns read long, ``dark_range_bias_m * (1 - min(s / reference_strength,
  1))`` (amplitude-dependent phase: millimetres between the black and white quadrants of a target), plus one
  constant ``N(0, range_offset_sigma_m)`` per scan (the instrument's range zero drifts between scans);
- beam footprint and mixed pixels (``beam_diameter_m``, ``beam_divergence_rad``): the beam is a Gaussian spot of
  1/e^2 diameter ``beam_diameter_m + t * beam_divergence_rad``. Where it straddles an edge (another surface, another
  material, a range jump), the return mixes what the spot covers: strength = the beam-weighted mean strength,
  range = the strength-weighted mean range (a phase-based scanner measures the phase of the summed return), so
  edge pixels lie between foreground and background and intensity edges are blurred over the spot;
- intensity: ``clip(s + N(0, intensity_sigma), 0, 1)`` for valid returns, 0 for invalid ones.

All the effects above beyond the FARO-like defaults of wave 1 are off by default (a scan of the same seed is the
same as before); :meth:`ScannerOptions.realistic` switches them on with Focus3D-class values.

Random draws come from generators spawned from ``rng`` (range, intensity, azimuth, elevation; then wobble and range
offset when enabled) and are drawn in grid order, one value per ray (hit or not), so a scan depends only on the
seed and the options, not on the chunking.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from lasercal.geometry.pose import check_T
from lasercal.sim.scene import Scene

_FULL_TURN_DEG = 360.0
_EPS_STEPS = 1e-9


@dataclass
class ScannerOptions:
    """Settings of the simulated scanner.

    step_deg : angular step in azimuth and elevation, degrees (0.036 deg is FARO's 1/5 resolution, 10000 columns
        a turn; use an ``azimuth_deg`` sector to keep test scans small)
    azimuth_deg : (start, end) azimuth window, degrees; a full turn (end - start = 360) has end excluded
    elevation_deg : (lowest, highest) elevation window, degrees, within [-90, 90]; both ends included when on the grid
    range_sigma_m : range noise at normal incidence, metres (1 sigma)
    range_sigma_per_m : range-proportional noise term, metres per metre of range (added in quadrature; 0 = off)
    grazing_exponent, grazing_cos_floor : sigma = range_sigma_m / max(cos(inc), floor) ** exponent
    min_range_m, max_range_m : range window; hits outside it are invalid
    intensity_sigma : additive Gaussian noise on the intensity in [0, 1]
    intensity_falloff_range_m : range at which the return strength halves (None: no range falloff)
    min_return_strength : returns weaker than this (reflectance * cos(inc) * falloff) are invalid
    encoder_sigma_deg : angular encoder noise, degrees, on azimuth and elevation (FARO-like: 0.0015; default 0)
    strength_exponent, reference_strength : range noise grows as (reference_strength / s) ** strength_exponent with
        the return strength s (0: off)
    dark_range_bias_m : range bias of a return of zero strength; none at or above reference_strength (0: off)
    range_offset_sigma_m : std of one constant range offset per scan (0: off)
    beam_diameter_m, beam_divergence_rad : the beam's 1/e^2 diameter at the exit and its full-angle divergence;
        when either is > 0, returns at edges mix what the spot covers (mixed pixels)
    wobble_sigma_deg, wobble_correlation_deg : slow angular error on both axes, a smooth function of the column
        with that correlation length (0: off)
    """

    step_deg: float = 0.036
    azimuth_deg: tuple[float, float] = (-180.0, 180.0)
    elevation_deg: tuple[float, float] = (-60.0, 90.0)
    range_sigma_m: float = 0.002
    range_sigma_per_m: float = 0.0
    grazing_exponent: float = 0.5
    grazing_cos_floor: float = 0.1
    min_range_m: float = 0.6
    max_range_m: float = 120.0
    intensity_sigma: float = 0.01
    intensity_falloff_range_m: float | None = 100.0
    min_return_strength: float = 0.02
    encoder_sigma_deg: float = 0.0
    strength_exponent: float = 0.0
    reference_strength: float = 0.8
    dark_range_bias_m: float = 0.0
    range_offset_sigma_m: float = 0.0
    beam_diameter_m: float = 0.0
    beam_divergence_rad: float = 0.0
    wobble_sigma_deg: float = 0.0
    wobble_correlation_deg: float = 1.0

    @classmethod
    def realistic(cls, **overrides) -> "ScannerOptions":
        """A FARO Focus3D-class scanner with every measured effect on (values from its data sheet, or, where the
        sheet is silent, of the order reported for phase-based scanners):

        - 2 mm range noise on a return of strength 0.8, growing as s ** -0.4 (data sheet: 0.95 mm at 90 %, 2.2 mm at
          10 % reflectance, 10 m; raw, not noise-compressed), no separate grazing term (cos(inc) is in s);
        - 1 mm range bias on black, 0.1 mm range zero drift between scans;
        - beam 3.8 mm at the exit, 0.19 mrad divergence (data sheet), mixed pixels at every edge;
        - 0.002 deg encoder noise per point, 1 arcsec of slow wobble over 1 deg of azimuth.
        """
        values = dict(range_sigma_m=0.002, grazing_exponent=0.0, strength_exponent=0.4, reference_strength=0.8,
                      dark_range_bias_m=0.001, range_offset_sigma_m=0.0001, beam_diameter_m=0.0038,
                      beam_divergence_rad=0.00019, encoder_sigma_deg=0.002, wobble_sigma_deg=1.0 / 3600,
                      wobble_correlation_deg=1.0)
        values.update(overrides)
        return cls(**values)

    @property
    def has_footprint(self) -> bool:
        return self.beam_diameter_m > 0 or self.beam_divergence_rad > 0

    def validate(self) -> "ScannerOptions":
        """Raise ``ValueError`` naming the option and the fix when a setting is out of its domain."""
        if not (np.isfinite(self.step_deg) and self.step_deg > 0):
            raise ValueError(f"ScannerOptions.step_deg={self.step_deg} must be a positive angle in degrees")
        az0, az1 = (float(a) for a in self.azimuth_deg)
        if not (az1 > az0 and az1 - az0 <= _FULL_TURN_DEG + 1e-9):
            raise ValueError(f"ScannerOptions.azimuth_deg={self.azimuth_deg} must be (start, end) with "
                             f"start < end <= start + 360")
        el0, el1 = (float(e) for e in self.elevation_deg)
        if not (-90.0 <= el0 <= el1 <= 90.0):
            raise ValueError(f"ScannerOptions.elevation_deg={self.elevation_deg} must be (lowest, highest) "
                             f"within [-90, 90]")
        for name in ("range_sigma_m", "range_sigma_per_m", "intensity_sigma", "encoder_sigma_deg",
                     "min_return_strength", "grazing_exponent", "strength_exponent", "dark_range_bias_m",
                     "range_offset_sigma_m", "beam_diameter_m", "beam_divergence_rad", "wobble_sigma_deg"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"ScannerOptions.{name}={getattr(self, name)} must be >= 0")
        if not 0 < self.grazing_cos_floor <= 1:
            raise ValueError(f"ScannerOptions.grazing_cos_floor={self.grazing_cos_floor} must be in (0, 1]")
        if not 0 <= self.min_range_m < self.max_range_m:
            raise ValueError(f"ScannerOptions range window [{self.min_range_m}, {self.max_range_m}] m must have "
                             f"0 <= min_range_m < max_range_m")
        if not self.reference_strength > 0:
            raise ValueError(f"ScannerOptions.reference_strength={self.reference_strength} must be > 0")
        if not self.wobble_correlation_deg > 0:
            raise ValueError(f"ScannerOptions.wobble_correlation_deg={self.wobble_correlation_deg} must be > 0")
        if self.intensity_falloff_range_m is not None and not self.intensity_falloff_range_m > 0:
            raise ValueError(f"ScannerOptions.intensity_falloff_range_m={self.intensity_falloff_range_m} must be "
                             f"> 0, or None for no falloff")
        return self


@dataclass
class OrganisedScan:
    """One scan on its (rows, cols) grid, in the scanner's own local frame.

    xyz : (rows, cols, 3) float64 points, metres, scanner-local frame; 0 where invalid
    range_m : (rows, cols) float64 measured range, metres; 0 where invalid
    azimuth_rad, elevation_rad : (rows, cols) float64 reported beam angles (also set for invalid returns); azimuth
        increases with the column (unwrapped, as given by the window), elevation decreases with the row
    intensity : (rows, cols) float32 in [0, 1]; 0 where invalid
    invalid : (rows, cols) bool, True for no return (sky, out of range, too weak)
    prim : (rows, cols) int32 index of the primitive the beam truly hit (ground truth, also set for returns that
        are invalid because too weak or out of range), -1 where nothing was hit
    """

    rows: int
    cols: int
    xyz: np.ndarray
    range_m: np.ndarray
    azimuth_rad: np.ndarray
    elevation_rad: np.ndarray
    intensity: np.ndarray
    invalid: np.ndarray
    prim: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        """(rows, cols) bool, True for valid returns."""
        return ~self.invalid

    @property
    def n_valid(self) -> int:
        return int(np.count_nonzero(~self.invalid))

    def valid_points(self) -> np.ndarray:
        """(N, 3) float64 valid points in the scanner-local frame, in row-major grid order."""
        return self.xyz[~self.invalid]


def grid_angles(options: ScannerOptions) -> tuple[np.ndarray, np.ndarray]:
    """Reported beam angles of the grid: ``(azimuth_rad (cols,), elevation_rad (rows,))``.

    Azimuth runs from the window start upwards (a full turn excludes its end); elevation runs from the window top
    downwards, row 0 being the highest.
    """
    options.validate()
    step = float(options.step_deg)
    az0, az1 = (float(a) for a in options.azimuth_deg)
    el0, el1 = (float(e) for e in options.elevation_deg)
    span_az = az1 - az0
    if span_az >= _FULL_TURN_DEG - 1e-9:
        cols = int(round(_FULL_TURN_DEG / step))
    else:
        cols = int(np.floor(span_az / step + _EPS_STEPS)) + 1
    rows = int(np.floor((el1 - el0) / step + _EPS_STEPS)) + 1
    azimuth_deg = az0 + step * np.arange(cols)
    elevation_deg = el1 - step * np.arange(rows)
    return np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)


def grid_shape(options: ScannerOptions) -> tuple[int, int]:
    """``(rows, cols)`` of the scan grid the options produce."""
    az, el = grid_angles(options)
    return len(el), len(az)


def range_sigma(options: ScannerOptions, range_m, cos_incidence, strength=None) -> np.ndarray:
    """Range noise (1 sigma, metres) of returns at ``range_m`` hitting a surface with ``cos(incidence)``, of return
    strength ``strength`` (needed only when ``options.strength_exponent`` > 0).

    ``sigma = hypot(range_sigma_m * (reference_strength / s) ** strength_exponent / max(cos_inc, grazing_cos_floor)
    ** grazing_exponent, range_sigma_per_m * range_m)``
    """
    cos_eff = np.maximum(np.abs(np.asarray(cos_incidence, dtype=np.float64)), options.grazing_cos_floor)
    sigma = options.range_sigma_m / cos_eff ** options.grazing_exponent
    if options.strength_exponent:
        s = np.maximum(np.asarray(strength, dtype=np.float64), max(options.min_return_strength, 1e-6))
        sigma = sigma * (options.reference_strength / s) ** options.strength_exponent
    if options.range_sigma_per_m:
        sigma = np.hypot(sigma, options.range_sigma_per_m * np.asarray(range_m, dtype=np.float64))
    return sigma


def range_bias(options: ScannerOptions, strength) -> np.ndarray:
    """Range bias (metres, reads long) of returns of strength ``strength``: ``dark_range_bias_m * (1 - min(s /
    reference_strength, 1))``."""
    s = np.asarray(strength, dtype=np.float64)
    return options.dark_range_bias_m * (1.0 - np.minimum(s / options.reference_strength, 1.0))


def footprint_diameter_m(options: ScannerOptions, range_m) -> np.ndarray:
    """1/e^2 diameter of the beam spot at ``range_m``, metres."""
    return options.beam_diameter_m + np.asarray(range_m, dtype=np.float64) * options.beam_divergence_rad


def return_strength(options: ScannerOptions, reflectance, range_m, cos_incidence) -> np.ndarray:
    """Noise-free return strength ``reflectance * cos(inc) * falloff(range)`` in [0, 1]."""
    s = np.asarray(reflectance, dtype=np.float64) * np.abs(np.asarray(cos_incidence, dtype=np.float64))
    if options.intensity_falloff_range_m is not None:
        s = s / (1.0 + (np.asarray(range_m, dtype=np.float64) / options.intensity_falloff_range_m) ** 2)
    return s


def _unit_dirs(azimuth_rad: np.ndarray, elevation_rad: np.ndarray) -> np.ndarray:
    ce = np.cos(elevation_rad)
    return np.stack([ce * np.cos(azimuth_rad), ce * np.sin(azimuth_rad), np.sin(elevation_rad)], axis=-1)


def simulate_scan(scene: Scene, T_body_scanner, options: ScannerOptions | None = None,
                  rng: np.random.Generator | int | None = None,
                  progress: Callable[[int, int], None] | None = None,
                  chunk_rays: int = 1 << 18) -> OrganisedScan:
    """Scan ``scene`` from a scanner at ``T_body_scanner``.

    Parameters
    ----------
    scene : the world, body frame
    T_body_scanner : (4, 4) float, maps scanner-local points into the body frame
    options : :class:`ScannerOptions` (defaults: a full FARO 1/5-resolution dome, 41.7 M rays: use a sector)
    rng : numpy Generator or seed; the scan is a deterministic function of it
    progress : optional ``progress(done_rays, total_rays)``, called after each chunk
    chunk_rays : rays cast per chunk (bounds memory; does not change the result)

    Returns
    -------
    OrganisedScan on the grid of :func:`grid_angles`, points in the scanner-local frame.
    """
    options = (options or ScannerOptions()).validate()
    T_body_scanner = check_T(T_body_scanner)
    if chunk_rays < 1:
        raise ValueError(f"{chunk_rays=} must be >= 1")
    rng = np.random.default_rng(rng)
    rng_range, rng_intensity, rng_az, rng_el = rng.spawn(4)
    extra = options.wobble_sigma_deg > 0 or options.range_offset_sigma_m > 0 or options.has_footprint
    rng_wobble, rng_offset, rng_spot = rng.spawn(3) if extra else (None, None, None)

    az_cols, el_rows = grid_angles(options)
    rows, cols = len(el_rows), len(az_cols)
    n = rows * cols
    R_body_scanner = T_body_scanner[:3, :3]
    origin_body = T_body_scanner[:3, 3]
    reflectance = np.array([m.reflectance for m in scene.materials] + [0.0], dtype=np.float64)
    encoder_sigma_rad = np.deg2rad(options.encoder_sigma_deg)
    wobble_az, wobble_el = _wobble(options, cols, rng_wobble)
    range_offset_m = options.range_offset_sigma_m * rng_offset.standard_normal() if rng_offset is not None else 0.0

    xyz = np.zeros((n, 3), dtype=np.float64)
    range_m = np.zeros(n, dtype=np.float64)
    intensity = np.zeros(n, dtype=np.float32)
    invalid = np.ones(n, dtype=bool)
    prim = np.full(n, -1, dtype=np.int32)
    keep = _FootprintInputs(n) if options.has_footprint else None

    for start in range(0, n, chunk_rays):
        stop = min(n, start + chunk_rays)
        idx = np.arange(start, stop)
        az = az_cols[idx % cols]
        el = el_rows[idx // cols]
        # the beam leaves along the reported angles plus encoder error; the point is placed on the reported ones
        az_true = az + encoder_sigma_rad * rng_az.standard_normal(len(idx)) if encoder_sigma_rad else az
        el_true = el + encoder_sigma_rad * rng_el.standard_normal(len(idx)) if encoder_sigma_rad else el
        if wobble_az is not None:
            az_true = az_true + wobble_az[idx % cols]
            el_true = el_true + wobble_el[idx % cols]
        range_noise = rng_range.standard_normal(len(idx))
        intensity_noise = rng_intensity.standard_normal(len(idx))

        dirs_body = _unit_dirs(az_true, el_true) @ R_body_scanner.T
        # tiles of 16 x 16 grid cells: neighbouring beams are culled against the scene together
        tiles = (idx // cols // 16) * (cols // 16 + 1) + (idx % cols) // 16
        hits = scene.raycast_from(origin_body, dirs_body, tiles)
        hit = hits.prim >= 0
        t = hits.t
        cos_inc = np.zeros(len(idx))
        cos_inc[hit] = np.abs(np.einsum("ij,ij->i", hits.normal[hit], dirs_body[hit]))
        strength = np.zeros(len(idx))
        strength[hit] = return_strength(options, reflectance[hits.material[hit]], t[hit], cos_inc[hit])
        ok = hit & (t >= options.min_range_m) & (t <= options.max_range_m) & (strength >= options.min_return_strength)

        sl = slice(start, stop)
        _measure(options, sl, ok, t, cos_inc, strength, range_noise, intensity_noise, az, el, range_offset_m,
                 range_m, xyz, intensity)
        invalid[sl] = ~ok
        prim[sl] = hits.prim
        if keep is not None:
            keep.store(sl, t, strength, hits.material, cos_inc, range_noise, intensity_noise, az_true, el_true,
                       rng_spot.uniform(0, 2 * np.pi, len(idx)))
        if progress is not None:
            progress(stop, n)

    if keep is not None:
        _mix_footprints(scene, options, keep, rows, cols, az_cols, el_rows, R_body_scanner, origin_body, reflectance,
                        prim, range_offset_m, range_m, xyz, intensity, invalid)

    az_grid, el_grid = np.meshgrid(az_cols, el_rows)
    return OrganisedScan(rows=rows, cols=cols, xyz=xyz.reshape(rows, cols, 3), range_m=range_m.reshape(rows, cols),
                         azimuth_rad=az_grid, elevation_rad=el_grid, intensity=intensity.reshape(rows, cols),
                         invalid=invalid.reshape(rows, cols), prim=prim.reshape(rows, cols))


def _measure(options, sl, ok, t, cos_inc, strength, range_noise, intensity_noise, az, el, range_offset_m,
             range_m, xyz, intensity) -> None:
    """Measured range, point and intensity of the valid returns ``ok`` of one chunk (rays ``sl`` of the grid)."""
    r = t[ok] + range_sigma(options, t[ok], cos_inc[ok], strength[ok]) * range_noise[ok]
    if options.dark_range_bias_m:
        r = r + range_bias(options, strength[ok])
    if range_offset_m:
        r = r + range_offset_m
    range_m[sl][ok] = r
    xyz[sl][ok] = r[:, None] * _unit_dirs(az[ok], el[ok])
    intensity[sl][ok] = np.clip(strength[ok] + options.intensity_sigma * intensity_noise[ok], 0.0, 1.0)


def _wobble(options: ScannerOptions, cols: int, rng) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(cols,) slow angular errors (radians) of azimuth and elevation by column: white noise smoothed by a Gaussian
    of ``wobble_correlation_deg`` (a wrapped one for a full turn), rescaled to ``wobble_sigma_deg``; None when off."""
    if rng is None or not options.wobble_sigma_deg > 0:
        return None, None
    from scipy.ndimage import gaussian_filter1d

    width = max(options.wobble_correlation_deg / options.step_deg, 0.5)
    full = options.azimuth_deg[1] - options.azimuth_deg[0] >= _FULL_TURN_DEG - 1e-9
    out = []
    for _ in range(2):
        white = rng.standard_normal(cols + (0 if full else int(8 * width)))
        smooth = gaussian_filter1d(white, width, mode="wrap" if full else "reflect")
        smooth = smooth[:cols] / max(float(np.std(smooth)), 1e-12)
        out.append(np.deg2rad(options.wobble_sigma_deg) * smooth)
    return out[0], out[1]


class _FootprintInputs:
    """What the footprint pass needs of every ray of the first pass (kept only when the footprint is simulated)."""

    def __init__(self, n: int):
        self.t = np.full(n, np.inf)
        self.strength = np.zeros(n, dtype=np.float32)
        self.material = np.full(n, -1, dtype=np.int32)
        self.cos_inc = np.zeros(n, dtype=np.float32)
        self.range_noise = np.zeros(n, dtype=np.float32)
        self.intensity_noise = np.zeros(n, dtype=np.float32)
        self.az_true = np.zeros(n)
        self.el_true = np.zeros(n)
        self.spot_turn = np.zeros(n, dtype=np.float32)

    def store(self, sl, t, strength, material, cos_inc, range_noise, intensity_noise, az_true, el_true, spot_turn):
        self.spot_turn[sl] = spot_turn
        self.t[sl] = t
        self.strength[sl] = strength
        self.material[sl] = material
        self.cos_inc[sl] = cos_inc
        self.range_noise[sl] = range_noise
        self.intensity_noise[sl] = intensity_noise
        self.az_true[sl] = az_true
        self.el_true[sl] = el_true


def _spot_pattern() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sub-ray offsets of a Gaussian spot: rings every 0.3 spot radii (1/e^2 radius w) out to 1.5 w, of 1, 6, 12,
    ... rays (about equal areas a ray), weighted exp(-2 rho^2). Returns (rho (K,), phi (K,), weight (K,), summing
    to 1). Each spot turns the pattern by its own random angle, so that no ring structure aliases with the grid."""
    rho, phi = [0.0], [0.0]
    for j in range(1, 6):
        k = 6 * j
        rho += [0.3 * j] * k
        phi += list(2 * np.pi * (np.arange(k) + 0.5 * (j % 2)) / k)
    rho, phi = np.array(rho), np.array(phi)
    weight = np.exp(-2 * rho ** 2)
    return rho, phi, weight / weight.sum()


_SPOT_RHO, _SPOT_PHI, _SPOT_WEIGHT = _spot_pattern()


def _mix_footprints(scene, options, keep, rows, cols, az_cols, el_rows, R_body_scanner, origin_body, reflectance,
                    prim, range_offset_m, range_m, xyz, intensity, invalid, chunk_cells: int = 1 << 13) -> None:
    """Re-measure the rays whose spot may straddle an edge (see the module docstring), in place."""
    step = np.deg2rad(options.step_deg)
    P = prim.reshape(rows, cols)
    M = keep.material.reshape(rows, cols)
    T = np.where(np.isfinite(keep.t), keep.t, 1e6).reshape(rows, cols)
    edge = np.zeros((rows, cols), dtype=bool)
    for a, b in (((slice(None), slice(1, None)), (slice(None), slice(None, -1))),
                 ((slice(1, None), slice(None)), (slice(None, -1), slice(None)))):
        jump = np.maximum(0.02, 3 * step * np.minimum(T[a], T[b]))
        differs = (P[a] != P[b]) | (M[a] != M[b]) | (np.abs(T[a] - T[b]) > jump)
        edge[a] |= differs
        edge[b] |= differs
    finite = np.isfinite(keep.t)
    if not np.any(edge) or not np.any(finite):
        return
    # spots wider than the grid step reach past the neighbours: widen the edge band to the largest spot radius
    t_near = float(np.min(keep.t[finite]))
    reach = int(np.ceil(1.35 * footprint_diameter_m(options, t_near) / 2 / max(t_near * step, 1e-9)))
    if reach > 1:
        from scipy.ndimage import binary_dilation

        edge = binary_dilation(edge, iterations=min(reach, 4) - 1)
    cells = np.flatnonzero(edge.ravel())
    t_fallback = float(np.median(keep.t[finite]))
    for a in range(0, len(cells), chunk_cells):
        c = cells[a:a + chunk_cells]
        t_ref = np.where(finite[c], keep.t[c], t_fallback)
        w_rad = footprint_diameter_m(options, t_ref) / 2 / t_ref  # 1/e^2 spot radius, as an angle
        u = _unit_dirs(keep.az_true[c], keep.el_true[c])
        e1 = np.column_stack([-np.sin(keep.az_true[c]), np.cos(keep.az_true[c]), np.zeros(len(c))])
        e2 = np.cross(u, e1)
        off = _SPOT_RHO[None, :] * w_rad[:, None]
        phi = _SPOT_PHI[None, :] + keep.spot_turn[c][:, None]
        dirs = (u[:, None, :] + off[..., None] * (np.cos(phi)[..., None] * e1[:, None, :]
                                                 + np.sin(phi)[..., None] * e2[:, None, :]))
        k = len(_SPOT_RHO)
        dirs_body = dirs.reshape(-1, 3) @ R_body_scanner.T
        tiles = np.repeat((c // cols // 16) * (cols // 16 + 1) + (c % cols) // 16, k)
        hits = scene.raycast_from(origin_body, dirs_body, tiles)
        t_sub = hits.t.reshape(-1, k)
        hit = (hits.prim >= 0).reshape(-1, k)
        cos_sub = np.zeros(hit.shape)
        cos_sub[hit] = np.abs(np.einsum("ij,ij->i", hits.normal.reshape(-1, k, 3)[hit],
                                        (dirs_body / np.linalg.norm(dirs_body, axis=1, keepdims=True))
                                        .reshape(-1, k, 3)[hit]))
        s_sub = np.zeros(hit.shape)
        mat = hits.material.reshape(-1, k)
        s_sub[hit] = return_strength(options, reflectance[mat[hit]], t_sub[hit], cos_sub[hit])
        in_window = hit & (t_sub >= options.min_range_m) & (t_sub <= options.max_range_m)
        amp_k = np.where(in_window, _SPOT_WEIGHT[None, :] * s_sub, 0.0)
        amp = amp_k.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            t_mix = (amp_k * np.where(in_window, t_sub, 0.0)).sum(axis=1) / amp
            cos_mix = (amp_k * cos_sub).sum(axis=1) / amp
        ok = (amp >= options.min_return_strength) & np.isfinite(t_mix)
        rows_c, cols_c = c // cols, c % cols
        az, el = az_cols[cols_c], el_rows[rows_c]
        range_m[c] = 0.0
        xyz[c] = 0.0
        intensity[c] = 0.0
        sub_range, sub_xyz, sub_int = np.zeros(len(c)), np.zeros((len(c), 3)), np.zeros(len(c), dtype=np.float32)
        _measure(options, slice(None), ok, np.where(ok, t_mix, 0.0), np.where(ok, cos_mix, 1.0), amp,
                 keep.range_noise[c].astype(np.float64), keep.intensity_noise[c].astype(np.float64), az, el,
                 range_offset_m, sub_range, sub_xyz, sub_int)
        range_m[c] = sub_range
        xyz[c] = sub_xyz
        intensity[c] = sub_int
        invalid[c] = ~ok
