"""A scene without targets: natural structure with depth and temperature edges, for the thermal model and for
checking a calibration against the scan's own edges (``lasercal simulate --scene natural``).

Built around the robot like :func:`lasercal.sim.layout.build_site` (same hull, same fiducials on it, same ground),
but instead of targets: a yard in front of the cameras with a building wall (door, windows, posters, a warm
radiator, a painted band), a side wall, crates and stacks of crates, square and round posts, a warm machine (a
cabinet with a hot panel, a tank and an exhaust pipe) and a few people-size warm figures. Every object has its own
scanner reflectance, visible albedo, temperature and emissivity, drawn from ranges a real yard has, so the scan
has depth discontinuities and intensity edges and the images have thermal and visible edges, not all at the same
places. All coordinates are body frame (REP 103), metres.

``scene.interest_body`` lists the objects' centres: the simulator points the scanner's window and the pan-tilt
plan at them (there are no targets to aim at).

:func:`scene_to_dict` / :func:`scene_from_dict` write the scene into truth.yaml and read it back, so a test can
ask the exact ray caster what a camera really sees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.pose import rot_z
from .layout import add_hull, add_sphere_target, materials as site_materials
from .scene import Primitive, Scene


SUN_DISTANCE_M = 1000.0
DAYLIGHT = {"light_body": SUN_DISTANCE_M * np.array([np.cos(np.radians(40)) * np.cos(np.radians(-35)),
                                                    np.cos(np.radians(40)) * np.sin(np.radians(-35)),
                                                    np.sin(np.radians(40))]),
            "light_power": 0.7 * SUN_DISTANCE_M ** 2, "ambient": 0.3}
"""Visible lighting of the yard (lasercal.sim.render.VisibleOptions fields): a sun 40 deg high to the front right,
far enough to be parallel light (irradiance 0.7 of full scale on a surface facing it), and a skylight ambient."""
HALL_LIGHT = {"light_body": np.array([6.0, 0.0, 4.5]), "light_power": 30.0, "ambient": 0.35}
"""Lighting of the enclosed hall: a lamp under the roof above the middle of the hall."""


def lighting(options: "NaturalOptions") -> dict:
    """The VisibleOptions fields that light the natural scene."""
    return HALL_LIGHT if options.enclosed else DAYLIGHT


@dataclass(frozen=True)
class NaturalOptions:
    """What the natural yard holds.

    n_crates : single crates and stacks on the ground (0.4-1.2 m)
    n_posts : posts (half square, half round), 2-3.5 m tall
    n_people : people-size warm figures (body 0.36 m wide, 1.5 m, a head)
    machine : a warm machine (cabinet with a hot panel, a tank, a hot exhaust pipe)
    distance_m : (near, far) distance of the objects in front of the cameras
    wall_distance_m : distance of the building wall in front of the cameras
    wall_features : the building wall's door, windows, posters, radiator and band (False: a plain wall; with no
        objects either, a scene without edges, for checking that verify says it cannot)
    enclosed : a hall instead of a yard: walls all round and a roof 7 m up (a full-dome scan then returns almost
        every beam: the 40 M-point benchmark scene), lit by lamps under the roof instead of the sun
    """

    n_crates: int = 7
    n_posts: int = 5
    n_people: int = 2
    machine: bool = True
    distance_m: tuple[float, float] = (4.0, 11.0)
    wall_distance_m: float = 14.0
    wall_features: bool = True
    enclosed: bool = False


def _mat(scene: Scene, rng: np.random.Generator, name: str, reflectance, albedo, dT_k, emissivity) -> int:
    """A material with properties drawn uniformly from the given (low, high) ranges (or fixed values)."""
    def draw(v):
        return float(rng.uniform(*v)) if isinstance(v, tuple) else float(v)

    a = scene.ambient_c
    return scene.material(name, reflectance=draw(reflectance), albedo=draw(albedo), temperature_c=a + draw(dT_k),
                          emissivity=draw(emissivity))


def _yaw_R(yaw: float) -> np.ndarray:
    return rot_z(yaw)[:3, :3]


def add_building(scene: Scene, rng, ground_z: float, x_wall: float, eye: np.ndarray, features: bool = True
                 ) -> list[np.ndarray]:
    """The wall in front (facing the robot) with a door, windows, posters, a radiator and a painted band, and a
    side wall; returns the centres of its features."""
    ex, ey, ez = np.eye(3)
    wall = _mat(scene, rng, "brick", (0.35, 0.5), (0.4, 0.55), (0.0, 1.0), 0.93)
    scene.add_rect([x_wall, 0.0, ground_z + 3.5], ey, ez, 16.0, 3.5, wall, owner="wall")
    side = _mat(scene, rng, "concrete", (0.45, 0.6), (0.55, 0.7), (-0.5, 0.5), 0.94)
    scene.add_rect([x_wall / 2, -9.0, ground_z + 2.5], ex, ez, x_wall / 2 + 1, 2.5, side, owner="wall")
    out = [np.array([x_wall, float(eye[1]) + dy, ground_z + h]) for dy in np.arange(-6.0, 6.1, 1.5)
           for h in (1.0, 3.0)]
    if not features:
        return out
    front = -ex  # features sit 2-4 cm proud of the wall, facing the robot
    y_eye = float(eye[1])
    slots = np.linspace(y_eye - 7.0, y_eye + 7.0, 7) + rng.uniform(-0.4, 0.4, 7)
    kinds = rng.permutation(["door", "window", "window", "poster", "poster", "radiator", "window"])
    for y, kind in zip(slots, kinds):
        if kind == "door":
            m = _mat(scene, rng, f"door{y:.1f}", (0.08, 0.15), (0.08, 0.15), (-1.5, -0.5), 0.9)
            c = [x_wall - 0.03, y, ground_z + 1.05]
            scene.add_rect(c, ey, ez, 0.5, 1.05, m, owner="door")
        elif kind == "window":
            m = _mat(scene, rng, f"glass{y:.1f}", (0.03, 0.06), (0.1, 0.2), (-4.0, -2.0), 0.85)
            frame = _mat(scene, rng, f"frame{y:.1f}", (0.6, 0.8), (0.8, 0.9), (0.0, 0.5), 0.9)
            c = [x_wall - 0.03, y, ground_z + 1.8]
            scene.add_rect(np.add(c, 0.01 * front), ey, ez, 0.55, 0.6, m, owner="window")
            scene.add_rect(c, ey, ez, 0.65, 0.7, frame, owner="window_frame")
        elif kind == "poster":
            m = _mat(scene, rng, f"poster{y:.1f}", (0.75, 0.9), (0.85, 0.95), (0.5, 1.5), 0.92)
            c = [x_wall - 0.02, y, ground_z + rng.uniform(1.3, 2.0)]
            scene.add_rect(c, ey, ez, rng.uniform(0.3, 0.5), rng.uniform(0.4, 0.6), m, owner="poster")
        else:
            m = _mat(scene, rng, f"radiator{y:.1f}", (0.5, 0.7), (0.7, 0.85), (20.0, 30.0), 0.9)
            c = [x_wall - 0.06, y, ground_z + 0.6]
            scene.add_box(c, np.eye(3), [0.04, 0.6, 0.3], m, owner="radiator")
        out.append(np.asarray(c, float))
    band = _mat(scene, rng, "band", (0.12, 0.2), (0.15, 0.25), (1.0, 2.0), 0.95)
    scene.add_rect([x_wall - 0.015, 0.0, ground_z + 3.2], ey, ez, 16.0, 0.15, band, owner="band")
    out.append(np.array([x_wall, y_eye, ground_z + 3.2]))
    return out


def add_hall(scene: Scene, rng, ground_z: float, x_wall: float, height_m: float = 7.0, half_width_m: float = 12.0):
    """Walls behind and beside the robot and a roof: with the front wall, a closed hall."""
    ex, ey, ez = np.eye(3)
    wall = _mat(scene, rng, "hall_wall", (0.4, 0.55), (0.5, 0.65), (0.0, 1.0), 0.93)
    roof = _mat(scene, rng, "roof", (0.3, 0.45), (0.6, 0.75), (2.0, 4.0), 0.9)
    x_back = -8.0
    xc, xh = (x_wall + x_back) / 2, (x_wall - x_back) / 2
    z_mid = ground_z + height_m / 2
    scene.add_rect([x_back, 0.0, z_mid], ey, ez, half_width_m, height_m / 2, wall, owner="hall_wall")
    for y in (-half_width_m, half_width_m):
        scene.add_rect([xc, y, z_mid], ex, ez, xh, height_m / 2, wall, owner="hall_wall")
    scene.add_rect([xc, 0.0, ground_z + height_m], ex, ey, xh, half_width_m, roof, owner="roof")


def add_crates(scene: Scene, rng, n: int, ground_z: float, eye: np.ndarray, distance_m) -> list[np.ndarray]:
    out = []
    for k in range(n):
        d = rng.uniform(*distance_m)
        az = np.radians(rng.uniform(-28.0, 28.0))
        base = eye[:2] + d * np.array([np.cos(az), np.sin(az)])
        yaw = rng.uniform(-0.8, 0.8)
        half = rng.uniform(0.2, 0.6, size=3)
        m = _mat(scene, rng, f"crate{k}", (0.2, 0.8), (0.2, 0.85), (-1.0, 3.0), (0.85, 0.95))
        centre = np.array([base[0], base[1], ground_z + half[2]])
        scene.add_box(centre, _yaw_R(yaw), half, m, owner=f"crate{k}")
        out.append(centre)
        if rng.random() < 0.4:  # a smaller crate on top, turned
            h2 = half * rng.uniform(0.5, 0.8, size=3)
            m2 = _mat(scene, rng, f"crate{k}top", (0.2, 0.8), (0.2, 0.85), (-1.0, 3.0), (0.85, 0.95))
            c2 = centre + np.array([0.0, 0.0, half[2] + h2[2]])
            scene.add_box(c2, _yaw_R(yaw + rng.uniform(-0.5, 0.5)), h2, m2, owner=f"crate{k}top")
            out.append(c2)
    return out


def add_posts(scene: Scene, rng, n: int, ground_z: float, eye: np.ndarray, distance_m) -> list[np.ndarray]:
    out = []
    for k in range(n):
        d = rng.uniform(*distance_m)
        az = np.radians(rng.uniform(-30.0, 30.0))
        base = eye[:2] + d * np.array([np.cos(az), np.sin(az)])
        h = rng.uniform(2.0, 3.5)
        m = _mat(scene, rng, f"post{k}", (0.2, 0.7), (0.15, 0.7), (-1.0, 2.0), (0.3, 0.95))
        if k % 2 == 0:
            half = rng.uniform(0.05, 0.1)
            scene.add_box([base[0], base[1], ground_z + h / 2], _yaw_R(rng.uniform(0, np.pi / 2)), [half, half, h / 2],
                          m, owner=f"post{k}")
        else:
            scene.add_cylinder([base[0], base[1], ground_z], [0, 0, 1], rng.uniform(0.04, 0.1), h, m,
                               owner=f"post{k}")
        out.append(np.array([base[0], base[1], ground_z + h / 2]))
    return out


def add_machine(scene: Scene, rng, ground_z: float, eye: np.ndarray, distance_m) -> list[np.ndarray]:
    d = rng.uniform(*distance_m)
    az = np.radians(rng.uniform(-20.0, 20.0))
    base = eye[:2] + d * np.array([np.cos(az), np.sin(az)])
    yaw = rng.uniform(-0.5, 0.5)
    R = _yaw_R(yaw)
    body = _mat(scene, rng, "machine", (0.4, 0.6), (0.3, 0.5), (8.0, 15.0), 0.9)
    hot = _mat(scene, rng, "machine_panel", (0.3, 0.5), (0.2, 0.35), (30.0, 45.0), 0.95)
    tank = _mat(scene, rng, "tank", (0.5, 0.7), (0.6, 0.8), (15.0, 25.0), 0.9)
    pipe = _mat(scene, rng, "exhaust", (0.2, 0.3), (0.1, 0.2), (50.0, 70.0), 0.95)
    half = np.array([0.75, 0.5, 0.6])
    centre = np.array([base[0], base[1], ground_z + half[2]])
    scene.add_box(centre, R, half, body, owner="machine")
    # a hot panel on the face towards the robot, 1 cm proud
    toward = -R[:, 0] if (eye[:2] - base) @ R[:2, 0] < 0 else R[:, 0]
    scene.add_rect(centre + (half[0] + 0.01) * toward + np.array([0, 0, 0.1]), R[:, 1], [0, 0, 1], 0.3, 0.25, hot,
                   owner="machine_panel")
    tank_base = centre + 1.1 * R[:, 1] + np.array([0.0, 0.0, -half[2]])
    scene.add_cylinder(tank_base, [0, 0, 1], 0.35, 1.4, tank, owner="tank")
    scene.add_cylinder(centre + np.array([0.0, 0.0, half[2]]) - 0.4 * R[:, 1], [0, 0, 1], 0.06, 1.2, pipe,
                       owner="exhaust")
    return [centre, tank_base + np.array([0, 0, 0.7])]


def add_people(scene: Scene, rng, n: int, ground_z: float, eye: np.ndarray, distance_m) -> list[np.ndarray]:
    out = []
    for k in range(n):
        d = rng.uniform(*distance_m)
        az = np.radians(rng.uniform(-25.0, 25.0))
        base = eye[:2] + d * np.array([np.cos(az), np.sin(az)])
        cloth = _mat(scene, rng, f"clothes{k}", (0.1, 0.6), (0.1, 0.7), (12.0, 16.0), 0.95)
        skin = _mat(scene, rng, f"skin{k}", (0.4, 0.5), (0.5, 0.7), (18.0, 20.0), 0.98)
        h = rng.uniform(1.35, 1.5)
        scene.add_cylinder([base[0], base[1], ground_z], [0, 0, 1], 0.18, h, cloth, owner=f"person{k}")
        scene.add_sphere([base[0], base[1], ground_z + h + 0.12], 0.11, skin, owner=f"person{k}_head")
        out.append(np.array([base[0], base[1], ground_z + h / 2]))
    return out


def build_natural_site(robot, rng: np.random.Generator, options: NaturalOptions, scanner_xyz_body: np.ndarray,
                       eye_body: np.ndarray) -> Scene:
    """The natural scene for ``robot`` (lasercal.model.Robot): hull, fiducials, ground, building, objects.

    scanner_xyz_body, eye_body : (3,) where the scanner stands and where the cameras look from. The scene has no
    targets besides the robot's fiducials; ``scene.interest_body`` holds the objects' centres.
    """
    scene = Scene()
    mats = site_materials(scene)
    fid_xyz = np.array([f.xyz_m for f in robot.fiducials])
    ground_z = add_hull(scene, mats, robot.name, fid_xyz)
    ground = _mat(scene, rng, "asphalt", (0.15, 0.25), (0.2, 0.3), (2.0, 4.0), 0.95)
    scene.add_rect([6.0, 0.0, ground_z], [1, 0, 0], [0, 1, 0], 24.0, 18.0, ground, owner="ground")
    fid_d = robot.fiducial_target.diameter_m or 0.145
    centre = fid_xyz.mean(axis=0)
    for f in robot.fiducials:
        out = np.asarray(f.xyz_m) - centre
        out[2] = 0.0
        post = -out / max(np.linalg.norm(out), 1e-9)
        add_sphere_target(scene, mats, f.id, f.xyz_m, fid_d, None, "fiducial", heated=False, fiducial=True,
                          post_axis=post)
    eye = np.asarray(eye_body, float)
    x_wall = float(eye[0] + options.wall_distance_m)
    interest = add_building(scene, rng, ground_z, x_wall, eye, options.wall_features)
    interest += add_crates(scene, rng, options.n_crates, ground_z, eye, options.distance_m)
    interest += add_posts(scene, rng, options.n_posts, ground_z, eye, options.distance_m)
    if options.machine:
        interest += add_machine(scene, rng, ground_z, eye, options.distance_m)
    interest += add_people(scene, rng, options.n_people, ground_z, eye, options.distance_m)
    if options.enclosed:
        add_hall(scene, rng, ground_z, x_wall)
    scene.interest_body = np.array(interest, dtype=np.float64).reshape(-1, 3)
    return scene


# --- truth file form -------------------------------------------------------------------------------------------------

_VECTORS = ("center", "u", "v", "normal", "axis")


def scene_to_dict(scene: Scene) -> dict:
    """Plain-data form of a scene (materials and primitives), for truth.yaml."""
    mats = [{"name": m.name, "reflectance": m.reflectance, "albedo": m.albedo, "temperature_c": m.temperature_c,
             "emissivity": m.emissivity} for m in scene.materials]
    prims = []
    for p in scene.primitives:
        d = {"kind": p.kind, "material": int(p.material), "owner": p.owner}
        for k in _VECTORS:
            v = getattr(p, k)
            if v is not None:
                d[k] = [float(x) for x in np.asarray(v).ravel()]
        if p.kind == "rect":
            d["half"] = [float(h) for h in p.half]
        if p.kind in ("sphere", "disk", "cylinder"):
            d["radius"] = float(p.radius)
        if p.kind == "cylinder":
            d["height"] = float(p.height)
        if p.pattern:
            d.update(pattern=p.pattern, material2=int(p.material2), pattern_params=[float(x) for x in
                                                                                     p.pattern_params])
        prims.append(d)
    return {"ambient_c": float(scene.ambient_c), "materials": mats, "primitives": prims}


def scene_from_dict(data: dict) -> Scene:
    """Inverse of :func:`scene_to_dict` (targets are not restored: truth.yaml lists them separately)."""
    from .scene import Material

    scene = Scene(ambient_c=float(data["ambient_c"]))
    scene.materials = [Material(**m) for m in data["materials"]]
    for d in data["primitives"]:
        kw = {k: np.asarray(d[k], float) for k in _VECTORS if k in d}
        scene.primitives.append(Primitive(
            kind=d["kind"], material=int(d["material"]), owner=d.get("owner", ""), half=tuple(d.get("half", (0, 0))),
            radius=float(d.get("radius", 0.0)), height=float(d.get("height", 0.0)), pattern=d.get("pattern"),
            material2=int(d.get("material2", -1)), pattern_params=tuple(d.get("pattern_params", ())), **kw))
    return scene
