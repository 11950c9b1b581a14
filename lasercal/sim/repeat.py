"""Repeated simulated scans of single targets (same scene, independent noise and grid phase), for the sigma-honesty
tests of the scan targets (tests/test_scan_sigma.py) and tools/bench_scan_sigma.py.

A target stands on its post (board, stand, ground behind) at a given distance and incidence from a realistic
scanner (lasercal.sim.scanner.ScannerOptions.realistic: strength-dependent noise, dark range bias, beam footprint
and mixed pixels, encoder noise, wobble, range-zero drift). Each repeat scans a small window around the target with
its grid shifted by a random fraction of a step (a scanner never starts at the same angle twice), so the sampling
phase of every edge changes between repeats, as it does between real repeated scans.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lasercal.geometry.pose import T_from_R_t, rot_z
from lasercal.scan.read import GridImages, Scan, ScanPart
from lasercal.sim.layout import add_checkerboard_target, add_disk_target, add_sphere_target, materials
from lasercal.sim.scanner import ScannerOptions, simulate_scan
from lasercal.sim.scene import Scene

GROUND_Z = -1.4


@dataclass
class Placement:
    kind: str          # sphere | checkerboard | circle
    size_m: float      # diameter or side
    distance_m: float
    incidence_deg: float = 0.0   # flat targets: angle between the beam and the board normal (about z)
    azimuth_deg: float = 0.0
    height_m: float = 0.0


def target_scene(p: Placement) -> tuple[Scene, np.ndarray]:
    """A scene with one target (and its post, board, ground and a wall behind); returns (scene, centre)."""
    scene = Scene()
    mats = materials(scene)
    ex, ey, ez = np.eye(3)
    scene.add_rect([10.0, 0.0, GROUND_Z], ex, ey, 30.0, 30.0, mats["ground"], owner="ground")
    az = np.radians(p.azimuth_deg)
    d = np.array([np.cos(az), np.sin(az), 0.0])
    centre = p.distance_m * d + np.array([0.0, 0.0, p.height_m])
    wall = centre + 2.5 * d
    scene.add_rect(wall, np.cross(ez, d), ez, 6.0, 3.0, mats["wall"], owner="wall")
    normal = rot_z(np.radians(p.incidence_deg))[:3, :3] @ (-d)
    if p.kind == "sphere":
        add_sphere_target(scene, mats, "T", centre, p.size_m, GROUND_Z, "sphere", True, False)
    elif p.kind == "checkerboard":
        add_checkerboard_target(scene, mats, "T", centre, normal, p.size_m, GROUND_Z)
    else:
        add_disk_target(scene, mats, "T", centre, normal, p.size_m, GROUND_Z)
    return scene, centre


def scan_part(org, T_file_scan, name="sim") -> Scan:
    """A Scan of an OrganisedScan (scanner-local points -> file frame), with its grid images, as read_scan gives."""
    valid = ~org.invalid
    rows, cols = np.nonzero(valid)
    local = org.xyz[valid]
    pts = local @ T_file_scan[:3, :3].T + T_file_scan[:3, 3]
    inten = org.intensity[valid].astype(np.float32)
    images = GridImages.from_points((org.rows, org.cols), rows, cols, np.linalg.norm(local, axis=1), inten)
    part = ScanPart(name=name, points=pts, intensity=inten, color=None, row=rows.astype(np.int32),
                    col=cols.astype(np.int32), grid=(org.rows, org.cols), T_file_scan=T_file_scan,
                    fields=["cartesianX", "cartesianY", "cartesianZ", "intensity"], images=images)
    return Scan(path=f"{name}.e57", points=pts, intensity=inten, color=None, parts=[part])


def repeated_scans(p: Placement, n: int, seed: int, step_deg: float = 0.036, options: ScannerOptions | None = None,
                   margin: float = 1.15):
    """Yield (scan, true centre in the file frame) for ``n`` repeated window scans of one target."""
    scene, centre = target_scene(p)
    rng = np.random.default_rng(seed)
    az_c = np.degrees(np.arctan2(centre[1], centre[0]))
    el_c = np.degrees(np.arctan2(centre[2], np.hypot(centre[0], centre[1])))
    half = np.degrees(margin * p.size_m / p.distance_m)
    T_file_scan = T_from_R_t(rot_z(0.3)[:3, :3], [500000.0, 4000000.0, 50.0])
    base = options or ScannerOptions.realistic()
    for _ in range(n):
        da, de = rng.uniform(0, step_deg, 2)
        opts = ScannerOptions(**{**base.__dict__, "step_deg": step_deg,
                                 "azimuth_deg": (az_c - half + da, az_c + half + da),
                                 "elevation_deg": (el_c - half + de, el_c + half + de)})
        org = simulate_scan(scene, np.eye(4), opts, rng=int(rng.integers(1 << 31)))
        yield scan_part(org, T_file_scan), T_file_scan[:3, :3] @ centre + T_file_scan[:3, 3]


def honesty(centres: np.ndarray, covs: np.ndarray) -> dict:
    """Spread over the repeats against the reported sigma, for one target.

    centres (N, 3), covs (N, 3, 3). Returns ``whitened`` = sqrt(mean |L^-1 (c - mean)|^2 / 3 * N / (N - 1)) with L
    the Cholesky factor of the mean reported covariance (1: honest; 2: the spread is twice the sigma), and the same
    per principal axis of that covariance (``axes``, largest sigma first) with the sigmas (``sigma_m``) and spreads
    (``spread_m``) along them.
    """
    n = len(centres)
    d = centres - centres.mean(axis=0)
    C = covs.mean(axis=0)
    w, V = np.linalg.eigh(C)
    order = np.argsort(w)[::-1]
    w, V = w[order], V[:, order]
    proj = d @ V
    corr = n / max(n - 1, 1)
    spread = np.sqrt(np.mean(proj ** 2, axis=0) * corr)
    L = np.linalg.cholesky(C)
    white = np.linalg.solve(L, d.T).T
    return {"whitened": float(np.sqrt(np.mean(white ** 2) * corr)), "axes": spread / np.sqrt(w),
            "sigma_m": np.sqrt(w), "spread_m": spread}


def matching_detect_options(options: ScannerOptions | None = None, **overrides):
    """The detector's noise model (lasercal.scan.targets.DetectOptions) that describes the simulated scanner
    ``options`` (default: ScannerOptions.realistic()), as a user would set it from the scanner's data sheet."""
    from lasercal.scan.targets import DetectOptions

    o = options or ScannerOptions.realistic()
    values = dict(range_sigma_m=o.range_sigma_m, grazing_exponent=o.grazing_exponent,
                  intensity_exponent=o.strength_exponent, reference_intensity=o.reference_strength,
                  encoder_sigma_rad=float(np.radians(o.encoder_sigma_deg)), beam_diameter_m=o.beam_diameter_m,
                  beam_divergence_rad=o.beam_divergence_rad,
                  angular_floor_rad=float(np.radians(o.wobble_sigma_deg)), range_floor_m=o.range_offset_sigma_m,
                  dark_range_bias_m=o.dark_range_bias_m)
    values.update(overrides)
    return DetectOptions(**values)


SIZES_M = {"sphere": 0.145, "checkerboard": 0.2, "circle": 0.1}
"""Target sizes of the honesty placements (the site's)."""
PLACEMENTS = {
    "sphere": [Placement("sphere", 0.145, 5.0), Placement("sphere", 0.145, 10.0, azimuth_deg=20.0),
               Placement("sphere", 0.145, 15.0, azimuth_deg=-10.0)],
    "checkerboard": [Placement("checkerboard", 0.2, 6.0, 10.0), Placement("checkerboard", 0.2, 10.0, 40.0),
                     Placement("checkerboard", 0.2, 8.0, 60.0)],
    "circle": [Placement("circle", 0.1, 5.0, 0.0), Placement("circle", 0.1, 8.0, 30.0),
               Placement("circle", 0.1, 6.0, 50.0)],
}
"""Per kind, targets near and far, square to the beam and oblique (flat targets up to 60 deg)."""


def sigma_honesty(kind: str, n: int = 16, seed: int = 7, placements=None, options=None) -> dict:
    """Repeated scans of each placement of ``kind``; returns per placement the :func:`honesty` figures, the mean
    error against the truth (``bias_m``), the count found, and ``pooled``: sqrt(mean of the placements' whitened^2)
    (spread over sigma, all placements together)."""
    from lasercal.scan.targets import detect_targets

    options = options or matching_detect_options()
    key = "size_m" if kind == "checkerboard" else "diameter_m"
    rows = []
    for p in placements or PLACEMENTS[kind]:
        C, S, E = [], [], []
        for scan, truth in repeated_scans(p, n, seed=seed):
            found = [t for t in detect_targets(scan, {"kind": kind, key: p.size_m}, options=options)
                     if np.linalg.norm(t.center - truth) < 0.05]
            if found:
                C.append(found[0].center)
                S.append(found[0].cov)
                E.append(found[0].center - truth)
        row = {"placement": p, "found": len(C), "n": n}
        if len(C) >= 3:
            row.update(honesty(np.array(C), np.array(S)))
            row["bias_m"] = float(np.linalg.norm(np.mean(E, axis=0)))
        rows.append(row)
    white = [r["whitened"] for r in rows if "whitened" in r]
    return {"kind": kind, "rows": rows, "pooled": float(np.sqrt(np.mean(np.square(white)))) if white else None}
