"""Build the simulated calibration site around a robot: ground, walls, the hull, fiducials and targets.

All coordinates are in the robot's body frame (REP 103), metres. The hull follows the robot's name when it is a
known one (``roaz2``: a catamaran on its trailer; ``tigre``: a four-wheeled rover); any other robot gets a box
around its fiducials. Targets stand 5-10 m in front of the cameras, as in the ROAZ II seed, mixing spheres on
stands, checkerboard quadrant targets and heated disks on boards, each facing between the scanner and the cameras.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.pose import R_from_rpy, T_from_R_t, rot_z
from .scene import Scene, Target


@dataclass(frozen=True)
class SiteOptions:
    """What to put in the scene.

    n_targets : scene targets (spheres, quadrant targets and disks; fiducials come on top)
    kinds : the cycle of target kinds used to fill the layout
    sphere_diameter_m, checkerboard_size_m, disk_diameter_m : target sizes
    target_distance_m : (near, far) distance of targets in front of the cameras
    """

    n_targets: int = 21
    kinds: tuple[str, ...] = ("sphere", "sphere", "circle", "sphere", "checkerboard", "sphere", "sphere")
    sphere_diameter_m: float = 0.145
    checkerboard_size_m: float = 0.2
    disk_diameter_m: float = 0.1
    target_distance_m: tuple[float, float] = (5.5, 10.0)
    heated_delta_k: float = 10.0


def materials(scene: Scene) -> dict[str, int]:
    """The materials of the site (scanner reflectance, visible albedo, temperature, emissivity)."""
    a = scene.ambient_c
    return {
        "ground": scene.material("ground", reflectance=0.30, albedo=0.35, temperature_c=a + 1.5, emissivity=0.95),
        "wall": scene.material("wall", reflectance=0.50, albedo=0.60, temperature_c=a + 0.5, emissivity=0.93),
        "hull": scene.material("hull", reflectance=0.70, albedo=0.85, temperature_c=a + 2.0, emissivity=0.90),
        "trailer": scene.material("trailer", reflectance=0.25, albedo=0.20, temperature_c=a, emissivity=0.40),
        "stand": scene.material("stand", reflectance=0.20, albedo=0.15, temperature_c=a, emissivity=0.30),
        "sphere": scene.material("sphere", reflectance=0.80, albedo=0.90, temperature_c=a + 10.0, emissivity=0.95),
        "fiducial": scene.material("fiducial", reflectance=0.80, albedo=0.90, temperature_c=a + 1.0,
                                   emissivity=0.95),
        "checker_black": scene.material("checker_black", reflectance=0.06, albedo=0.05, temperature_c=a + 8.0,
                                        emissivity=0.95),
        "checker_white": scene.material("checker_white", reflectance=0.85, albedo=0.92, temperature_c=a + 1.0,
                                        emissivity=0.15),
        "disk": scene.material("disk", reflectance=0.25, albedo=0.12, temperature_c=a + 15.0, emissivity=0.95),
        "board": scene.material("board", reflectance=0.75, albedo=0.85, temperature_c=a + 0.5, emissivity=0.90),
    }


def add_ground_and_walls(scene: Scene, mats, ground_z: float, extent_m: float = 16.0):
    """A ground plane, a back wall beyond the targets and a side wall; the sky stays open (no return)."""
    ex, ey, ez = np.eye(3)
    scene.add_rect([4.0, 0.0, ground_z], ex, ey, extent_m + 6, extent_m, mats["ground"], owner="ground")
    scene.add_rect([15.0, 0.0, ground_z + 3.0], ey, ez, extent_m, 3.0, mats["wall"], owner="wall")
    scene.add_rect([4.0, -11.0, ground_z + 2.0], ex, ez, 11.0, 2.0, mats["wall"], owner="wall")


def add_hull(scene: Scene, mats, robot_name: str, fiducials_xyz: np.ndarray) -> float:
    """The robot's body; returns the ground height z (body frame) under it."""
    I3 = np.eye(3)
    if robot_name == "roaz2":
        ground_z = -1.25
        for y in (-0.8, 0.8):  # two pontoons of the catamaran
            scene.add_box([0.0, y, -0.10], I3, [2.10, 0.25, 0.30], mats["hull"], owner="hull")
        scene.add_box([0.0, 0.0, 0.28], I3, [1.60, 0.85, 0.08], mats["hull"], owner="hull")  # deck
        scene.add_box([-0.40, 0.0, 0.75], I3, [0.55, 0.60, 0.40], mats["hull"], owner="hull")  # cabin
        scene.add_cylinder([0.40, 0.10, 1.15], [0, 0, 1], 0.04, 0.95, mats["stand"], owner="hull")  # mast
        scene.add_cylinder([1.30, 0.0, 0.36], [0, 0, 1], 0.05, 1.10, mats["stand"], owner="hull")  # camera post
        scene.add_box([1.0, 0.0, -0.75], I3, [2.0, 0.6, 0.10], mats["trailer"], owner="trailer")
        for x in (-0.8, 1.6):
            scene.add_cylinder([x, 0.0, ground_z], [0, 0, 1], 0.10, 0.40, mats["trailer"], owner="trailer")
        return ground_z
    if robot_name == "tigre":
        ground_z = 0.0
        scene.add_box([0.0, 0.0, 0.55], I3, [0.80, 0.50, 0.30], mats["hull"], owner="hull")
        for x in (-0.55, 0.55):
            for y in (-0.58, 0.58):
                scene.add_cylinder([x, y - 0.08, 0.30], [0, 1, 0], 0.30, 0.16, mats["trailer"], owner="hull")
        scene.add_cylinder([0.45, 0.0, 0.85], [0, 0, 1], 0.04, 0.65, mats["stand"], owner="hull")
        return ground_z
    # generic: a box inside the fiducials' bounding box
    lo, hi = fiducials_xyz.min(axis=0), fiducials_xyz.max(axis=0)
    centre = (lo + hi) / 2
    half = np.maximum((hi - lo) / 2 - 0.15, 0.1)
    ground_z = float(lo[2] - 0.5)
    scene.add_box(centre, I3, half, mats["hull"], owner="hull")
    return ground_z


def add_sphere_target(scene: Scene, mats, target_id: str, centre, diameter_m: float, ground_z: float | None,
                      material: str, heated: bool, fiducial: bool, post_axis=None):
    """A sphere, on a thin stand down to the ground (scene target) or on a short post (fiducial)."""
    r = diameter_m / 2
    centre = np.asarray(centre, float)
    scene.add_sphere(centre, r, mats[material], owner=target_id)
    if ground_z is not None and centre[2] - r > ground_z:
        scene.add_cylinder([centre[0], centre[1], ground_z], [0, 0, 1], 0.012, centre[2] - r * 0.9 - ground_z,
                           mats["stand"], owner="stand")
    elif post_axis is not None:
        # post_axis points from the sphere towards its mount: a 10 cm post from the mount up into the sphere
        toward_mount = np.asarray(post_axis, float) / np.linalg.norm(post_axis)
        base = centre + (r * 0.9 + 0.10) * toward_mount
        scene.add_cylinder(base, -toward_mount, 0.008, 0.10, mats["stand"], owner="stand")
    scene.targets.append(Target(target_id, "sphere", centre, np.zeros(3), diameter_m, heated, fiducial))


def _facing_frame(normal) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    u = np.cross([0.0, 0.0, 1.0], n)
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    return n, u, v


def add_checkerboard_target(scene: Scene, mats, target_id: str, centre, normal, size_m: float, ground_z: float):
    """A two-by-two quadrant target on a backing board, on a post."""
    n, u, v = _facing_frame(normal)
    centre = np.asarray(centre, float)
    # rotate the quadrants 45 deg in-plane half of the time? keep them axis-aligned with the board (usual prints)
    scene.add_rect(centre, u, v, size_m / 2, size_m / 2, mats["checker_black"], owner=target_id,
                   pattern="quadrant", material2=mats["checker_white"])
    scene.add_rect(centre - 0.004 * n, u, v, size_m * 0.75, size_m * 0.75, mats["board"], owner="board")
    scene.add_cylinder([centre[0], centre[1], ground_z], [0, 0, 1], 0.015,
                       centre[2] - size_m * 0.75 - ground_z, mats["stand"], owner="stand")
    scene.targets.append(Target(target_id, "checkerboard", centre, n, size_m, True, False))


def add_disk_target(scene: Scene, mats, target_id: str, centre, normal, diameter_m: float, ground_z: float):
    """A heated disk proud of a square backing board by 3 mm, on a post."""
    n, u, v = _facing_frame(normal)
    centre = np.asarray(centre, float)
    scene.add_disk(centre, n, diameter_m / 2, mats["disk"], owner=target_id)
    board = 1.25 * diameter_m
    scene.add_rect(centre - 0.003 * n, u, v, board, board, mats["board"], owner="board")
    scene.add_cylinder([centre[0], centre[1], ground_z], [0, 0, 1], 0.015, centre[2] - board - ground_z,
                       mats["stand"], owner="stand")
    scene.targets.append(Target(target_id, "circle", centre, n, diameter_m, True, False))


def target_positions(rng: np.random.Generator, n: int, eye_body: np.ndarray, ground_z: float,
                     distance_m: tuple[float, float]) -> np.ndarray:
    """(n, 3) target centres on a jittered grid in front of ``eye_body`` (the cameras), 5-10 m away."""
    cols = max(3, int(np.ceil(n / 3)))
    rows = int(np.ceil(n / cols))
    pts = []
    for k in range(rows * cols):
        i, j = divmod(k, cols)
        d = rng.uniform(*distance_m)
        az = np.radians(np.interp(j + rng.uniform(-0.25, 0.25), [0, cols - 1], [-24.0, 24.0]))
        el = np.radians(np.interp(i + rng.uniform(-0.3, 0.3), [0, max(rows - 1, 1)], [-11.0, 6.0]))
        p = eye_body + d * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        p[2] = max(p[2], ground_z + 0.45)
        pts.append(p)
    order = rng.permutation(len(pts))[:n]
    return np.array(pts)[np.sort(order)]


def survey_fiducials(robot, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """{fiducial id: (3,) true centre, body frame, m}: the robot file's coordinates plus its survey error, drawn
    N(0, sigma_m^2) per axis with each fiducial's ``sigma_m`` (lasercal.model.robot.Fiducial). The robot file is a
    measurement of the hull (total station, CAD), not the hull itself: the registration's covariance counts that
    error, so a simulated session must have it."""
    return {f.id: np.asarray(f.xyz_m, float) + rng.normal(0.0, float(f.sigma_m), 3) for f in robot.fiducials}


def fiducial_centres(robot, fiducials_body: dict | None) -> list[tuple[str, np.ndarray]]:
    """(id, (3,) body-frame centre) of each fiducial: ``fiducials_body`` (true, surveyed positions) when given,
    the robot file's coordinates otherwise."""
    return [(f.id, np.asarray(f.xyz_m, float) if fiducials_body is None else np.asarray(fiducials_body[f.id], float))
            for f in robot.fiducials]


def build_site(robot, rng: np.random.Generator, options: SiteOptions, scanner_xyz_body: np.ndarray,
               eye_body: np.ndarray, fiducials_body: dict | None = None) -> Scene:
    """The complete scene: ground and walls, the hull, the robot's fiducials and the scene targets.

    robot : lasercal.model.Robot (fiducials and their target spec are taken from it)
    scanner_xyz_body, eye_body : (3,) where the scanner stands and where the cameras look from
    fiducials_body : {id: (3,)} the fiducials' true centres (:func:`survey_fiducials`); None: exactly the robot
        file's coordinates. The hull is built on the robot file's (the drawing's) coordinates either way.
    """
    scene = Scene()
    mats = materials(scene)
    fid_xyz = np.array([f.xyz_m for f in robot.fiducials])
    ground_z = add_hull(scene, mats, robot.name, fid_xyz)
    add_ground_and_walls(scene, mats, ground_z)
    fid_d = robot.fiducial_target.diameter_m or options.sphere_diameter_m
    centre = fid_xyz.mean(axis=0)
    for fid, xyz in fiducial_centres(robot, fiducials_body):
        out = xyz - centre
        out[2] = 0.0
        post = -out / max(np.linalg.norm(out), 1e-9)  # the post points back into the hull
        add_sphere_target(scene, mats, fid, xyz, fid_d, None, "fiducial", heated=False, fiducial=True,
                          post_axis=post)
    positions = target_positions(rng, options.n_targets, eye_body, ground_z, options.target_distance_m)
    look = (np.asarray(scanner_xyz_body) + np.asarray(eye_body)) / 2
    for k, p in enumerate(positions):
        kind = options.kinds[k % len(options.kinds)]
        tid = f"S{k + 1:02d}"
        normal = look - p
        normal[2] *= 0.3
        if kind == "sphere":
            add_sphere_target(scene, mats, tid, p, options.sphere_diameter_m, ground_z, "sphere", True, False)
        elif kind == "checkerboard":
            add_checkerboard_target(scene, mats, tid, p, normal, options.checkerboard_size_m, ground_z)
        elif kind == "circle":
            add_disk_target(scene, mats, tid, p, normal, options.disk_diameter_m, ground_z)
        else:
            raise ValueError(f"unknown target kind {kind!r}")
    return scene


def scanner_pose(robot_name: str, rng: np.random.Generator, index: int = 0) -> np.ndarray:
    """``T_body_scanner`` for the ``index``-th scan station: on a tripod to port, levelled to 0.05 deg,
    turned to an arbitrary heading (so that no axis of the scan frame lines up with the body)."""
    if robot_name == "tigre":
        stations = [[-1.2, 3.6, 1.55], [-1.0, -3.8, 1.55]]
    else:
        ground = -1.25 if robot_name == "roaz2" else 0.0
        stations = [[-1.6, 4.4, ground + 1.55], [-1.4, -4.6, ground + 1.55]]
    xyz = np.asarray(stations[index % len(stations)], float)
    level = R_from_rpy(rng.normal(scale=np.radians(0.05), size=2).tolist() + [0.0])
    yaw = rng.uniform(-np.pi, np.pi)
    return T_from_R_t(rot_z(yaw)[:3, :3] @ level, xyz)
