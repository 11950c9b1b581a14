"""A simulated terrestrial laser scanner (FARO Focus3D class) that casts rays through a :class:`Scene`.

Scanner-local frame (E57 spherical convention, ../shared/CONVENTIONS.md): z up, azimuth measured from +x about +z,
elevation from the xy plane; ``p = r (cos el cos az, cos el sin az, sin el)``. ``T_body_scanner`` maps scanner-local
points into the scene's body frame.

The scan is an organised grid with the same angular step in azimuth and elevation. Row 0 is the highest elevation
(as FARO exports), columns go with increasing azimuth. Invalid returns (nothing hit, out of the range window, too
weak) stay in the grid with ``invalid=True`` and zero coordinates, as in a FARO E57 export.

Measurement model, per ray (``inc`` is the incidence angle between the beam and the surface normal):

- angles: the file reports the nominal grid angles; the beam really leaves along the grid angles plus Gaussian
  encoder noise (``encoder_sigma_deg``, default 0), so the point lands slightly off the reported direction;
- range: ``r = t_true + N(0, sigma)`` along the reported direction, with
  ``sigma = hypot(range_sigma_m / max(cos(inc), grazing_cos_floor) ** grazing_exponent, range_sigma_per_m * t)``
  (see :func:`range_sigma`): a grazing beam spreads its footprint over a range interval, so the noise grows;
- return strength: ``s = reflectance * cos(inc) / (1 + (t / intensity_falloff_range_m) ** 2)``; the return is
  invalid when ``s < min_return_strength`` (very dark or very grazing surfaces drop out), when nothing is hit, or
  when ``t`` is outside ``[min_range_m, max_range_m]``;
- intensity: ``clip(s + N(0, intensity_sigma), 0, 1)`` for valid returns, 0 for invalid ones.

Random draws come from four generators spawned from ``rng`` (range, intensity, azimuth, elevation) and are drawn in
grid order, one value per ray (hit or not), so a scan depends only on the seed and the options, not on the chunking.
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
                     "min_return_strength", "grazing_exponent"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"ScannerOptions.{name}={getattr(self, name)} must be >= 0")
        if not 0 < self.grazing_cos_floor <= 1:
            raise ValueError(f"ScannerOptions.grazing_cos_floor={self.grazing_cos_floor} must be in (0, 1]")
        if not 0 <= self.min_range_m < self.max_range_m:
            raise ValueError(f"ScannerOptions range window [{self.min_range_m}, {self.max_range_m}] m must have "
                             f"0 <= min_range_m < max_range_m")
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


def range_sigma(options: ScannerOptions, range_m, cos_incidence) -> np.ndarray:
    """Range noise (1 sigma, metres) of returns at ``range_m`` hitting a surface with ``cos(incidence)``.

    ``sigma = hypot(range_sigma_m / max(cos_inc, grazing_cos_floor) ** grazing_exponent, range_sigma_per_m * range_m)``
    """
    cos_eff = np.maximum(np.abs(np.asarray(cos_incidence, dtype=np.float64)), options.grazing_cos_floor)
    sigma = options.range_sigma_m / cos_eff ** options.grazing_exponent
    if options.range_sigma_per_m:
        sigma = np.hypot(sigma, options.range_sigma_per_m * np.asarray(range_m, dtype=np.float64))
    return sigma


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

    az_cols, el_rows = grid_angles(options)
    rows, cols = len(el_rows), len(az_cols)
    n = rows * cols
    R_body_scanner = T_body_scanner[:3, :3]
    origin_body = T_body_scanner[:3, 3]
    reflectance = np.array([m.reflectance for m in scene.materials] + [0.0], dtype=np.float64)
    encoder_sigma_rad = np.deg2rad(options.encoder_sigma_deg)

    xyz = np.zeros((n, 3), dtype=np.float64)
    range_m = np.zeros(n, dtype=np.float64)
    intensity = np.zeros(n, dtype=np.float32)
    invalid = np.ones(n, dtype=bool)
    prim = np.full(n, -1, dtype=np.int32)

    for start in range(0, n, chunk_rays):
        stop = min(n, start + chunk_rays)
        idx = np.arange(start, stop)
        az = az_cols[idx % cols]
        el = el_rows[idx // cols]
        # the beam leaves along the reported angles plus encoder error; the point is placed on the reported ones
        az_true = az + encoder_sigma_rad * rng_az.standard_normal(len(idx)) if encoder_sigma_rad else az
        el_true = el + encoder_sigma_rad * rng_el.standard_normal(len(idx)) if encoder_sigma_rad else el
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

        r = t[ok] + range_sigma(options, t[ok], cos_inc[ok]) * range_noise[ok]
        sl = slice(start, stop)
        range_m[sl][ok] = r
        xyz[sl][ok] = r[:, None] * _unit_dirs(az[ok], el[ok])
        intensity[sl][ok] = np.clip(strength[ok] + options.intensity_sigma * intensity_noise[ok], 0.0, 1.0)
        invalid[sl] = ~ok
        prim[sl] = hits.prim
        if progress is not None:
            progress(stop, n)

    az_grid, el_grid = np.meshgrid(az_cols, el_rows)
    return OrganisedScan(rows=rows, cols=cols, xyz=xyz.reshape(rows, cols, 3), range_m=range_m.reshape(rows, cols),
                         azimuth_rad=az_grid, elevation_rad=el_grid, intensity=intensity.reshape(rows, cols),
                         invalid=invalid.reshape(rows, cols), prim=prim.reshape(rows, cols))
