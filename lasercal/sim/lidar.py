"""A simulated multi-beam spinning LiDAR (Velodyne class) that casts rays through a :class:`Scene`, and its PCD writer.

Such a sensor has a fixed fan of beams at their own elevations (denser about the horizon on 32-beam units) turning
about its z axis; every turn gives one point per beam and azimuth step. Its clouds are what the scan targets'
general path must survive: sparse (0.2 deg azimuth, 0.3-1.3 deg between rings), noisy (1-3 cm range), and full of
ring arcs on the ground, which a careless sphere fit takes for spheres.

Sensor frame: x forward, z up (the spin axis), azimuth from +x about +z. Points are written in the sensor frame as
an unorganised PCD (``HEIGHT 1``), float32 x y z and intensity (0-255), as ROS drivers save them.

Model per ray: range = true range + N(0, range_sigma_m); return strength = reflectance * cos(inc); a return is
kept when it is at least ``min_return_strength`` and within [min_range_m, max_range_m]; intensity =
255 * clip(strength + N(0, 0.02), 0, 1). The beams leave from the sensor's centre (the few-cm offsets of the real
lasers are left out).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from lasercal.geometry.pose import check_T
from lasercal.sim.scene import Scene

VLP32C_ELEVATIONS_DEG = (
    -25.0, -15.639, -11.31, -8.843, -7.254, -6.148, -5.333, -4.667, -4.0, -3.667, -3.333, -3.0, -2.667, -2.333,
    -2.0, -1.667, -1.333, -1.0, -0.667, -0.333, 0.0, 0.333, 0.667, 1.0, 1.333, 1.667, 2.333, 3.333, 4.667, 7.0,
    10.333, 15.0)
"""Beam elevations of a Velodyne VLP-32C (its manual), degrees: 0.33 deg apart about the horizon, 10 deg at the
bottom."""
HDL64_ELEVATIONS_DEG = tuple(np.round(np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.33, 32)]),
                                      3).tolist())
"""Beam elevations of a Velodyne HDL-64E, degrees: an upper block of 32 beams 1/3 deg apart from +2 deg and a lower
block of 32 beams 1/2 deg apart down to -24.33 deg."""


@dataclass(frozen=True)
class LidarOptions:
    """A multi-beam LiDAR.

    elevations_deg : the beams' elevations, degrees
    azimuth_step_deg : azimuth between firings (0.2 deg: VLP-32C at 10 Hz; 0.17 deg: HDL-64E at 10 Hz)
    range_sigma_m : range noise (1 sigma), metres
    min_range_m, max_range_m : range window
    min_return_strength : weaker returns (reflectance * cos(inc)) are lost
    """

    elevations_deg: tuple = VLP32C_ELEVATIONS_DEG
    azimuth_step_deg: float = 0.2
    range_sigma_m: float = 0.02
    min_range_m: float = 1.0
    max_range_m: float = 100.0
    min_return_strength: float = 0.02

    @classmethod
    def vlp32c(cls, **kw) -> "LidarOptions":
        return cls(**{"elevations_deg": VLP32C_ELEVATIONS_DEG, "azimuth_step_deg": 0.2, **kw})

    @classmethod
    def hdl64(cls, **kw) -> "LidarOptions":
        return cls(**{"elevations_deg": HDL64_ELEVATIONS_DEG, "azimuth_step_deg": 0.17, **kw})


@dataclass
class LidarScan:
    """One turn: ``points`` (N, 3) float64 sensor frame, ``intensity`` (N,) 0-255, ``ring`` (N,) beam index,
    ``prim`` (N,) primitive hit (ground truth)."""

    points: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray
    prim: np.ndarray


def simulate_lidar(scene: Scene, T_body_sensor, options: LidarOptions | None = None, rng=None) -> LidarScan:
    """One full turn of the LiDAR at ``T_body_sensor`` (maps sensor points into the body frame)."""
    options = options or LidarOptions()
    T_body_sensor = check_T(T_body_sensor)
    rng = np.random.default_rng(rng)
    el = np.radians(np.asarray(options.elevations_deg, dtype=np.float64))
    az = np.radians(np.arange(0.0, 360.0, options.azimuth_step_deg))
    EL, AZ = np.meshgrid(el, az, indexing="ij")
    dirs = np.stack([np.cos(EL) * np.cos(AZ), np.cos(EL) * np.sin(AZ), np.sin(EL)], axis=-1).reshape(-1, 3)
    ring = np.repeat(np.arange(len(el)), len(az))
    tiles = ring * 10_000 + (np.tile(np.arange(len(az)), len(el)) // 16)
    R, origin = T_body_sensor[:3, :3], T_body_sensor[:3, 3]
    hits = scene.raycast_from(origin, dirs @ R.T, tiles)
    reflectance = np.array([m.reflectance for m in scene.materials] + [0.0])
    hit = hits.prim >= 0
    cos_inc = np.zeros(len(dirs))
    cos_inc[hit] = np.abs(np.einsum("ij,ij->i", hits.normal[hit], dirs[hit] @ R.T))
    strength = np.where(hit, reflectance[hits.material] * cos_inc, 0.0)
    ok = hit & (hits.t >= options.min_range_m) & (hits.t <= options.max_range_m) & \
        (strength >= options.min_return_strength)
    r = hits.t[ok] + options.range_sigma_m * rng.standard_normal(int(np.count_nonzero(ok)))
    inten = np.clip(strength[ok] + 0.02 * rng.standard_normal(len(r)), 0.0, 1.0) * 255.0
    return LidarScan(points=r[:, None] * dirs[ok], intensity=np.rint(inten), ring=ring[ok], prim=hits.prim[ok])


def write_pcd(path, points, intensity=None, T_file_sensor=None) -> None:
    """Write an unorganised binary PCD (``HEIGHT 1``) of float32 x y z [intensity], atomically. ``T_file_sensor``
    (4, 4): the points are given in the file frame and the sensor's pose is written as the ``VIEWPOINT`` (PCL's
    sensor origin and orientation); default identity (points in the sensor frame)."""
    from scipy.spatial.transform import Rotation

    from lasercal.sim.scanfiles import _atomic_target

    T = np.eye(4) if T_file_sensor is None else check_T(T_file_sensor)
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    viewpoint = " ".join(f"{v:.10g}" for v in [*T[:3, 3], w, x, y, z])

    points = np.asarray(points, dtype=np.float32)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + ([("intensity", "<f4")] if intensity is not None else [])
    record = np.empty(len(points), dtype=fields)
    record["x"], record["y"], record["z"] = points.T
    if intensity is not None:
        record["intensity"] = np.asarray(intensity, dtype=np.float32)
    names = " ".join(f for f, _ in fields)
    header = (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {names}\n"
              f"SIZE {' '.join('4' for _ in fields)}\nTYPE {' '.join('F' for _ in fields)}\n"
              f"COUNT {' '.join('1' for _ in fields)}\nWIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT {viewpoint}\n"
              f"POINTS {len(points)}\nDATA binary\n")
    with _atomic_target(os.fspath(path)) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(header.encode("ascii"))
            fh.write(record.tobytes())


def lidar_site(robot, rng, sphere_diameter_m: float = 0.3, n_targets: int = 14):
    """The calibration site of ``robot`` (lasercal.sim.layout.build_site: ground, walls, hull, fiducials) with
    ``n_targets`` sphere targets of ``sphere_diameter_m`` 3-8 m in front of the cameras, and a LiDAR on a tripod at
    the scanner's station (1.55 m above the ground: its lowest rings meet the ground 3-5 m away). Returns
    ``(scene, T_body_sensor)``."""
    from lasercal.sim.layout import SiteOptions, build_site, scanner_pose

    T_body_sensor = scanner_pose(robot.name, rng)
    eye = np.mean([robot.nominal_T_body_cam(c)[:3, 3] for c in robot.cameras], axis=0)
    site = SiteOptions(n_targets=n_targets, kinds=("sphere",), sphere_diameter_m=sphere_diameter_m,
                       target_distance_m=(3.0, 8.0))
    return build_site(robot, rng, site, T_body_sensor[:3, 3], eye), T_body_sensor
