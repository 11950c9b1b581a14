"""The simulated world: analytic primitives, materials, targets and an exact vectorised ray caster.

Everything is expressed in the robot's body frame (REP 103: x forward, y left, z up), metres. The robot stands still
during a calibration, so the body frame doubles as the world frame of the simulation.

Primitives are exact (a sphere is a sphere, not a mesh), so a fitted sphere centre can be compared with the truth at
the micrometre level. The caster returns, for each ray, the nearest hit distance, the primitive, the surface normal
and the material (patterned primitives such as checkerboard quadrant targets choose the material per hit).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Material:
    """Surface properties seen by each sensor.

    reflectance : scanner return strength in [0, 1] (diffuse, at normal incidence)
    albedo : visible grey level in [0, 1] (Lambertian)
    temperature_c : surface temperature, degrees Celsius
    emissivity : thermal emissivity in [0, 1]; the rest reflects the ambient
    """

    name: str
    reflectance: float
    albedo: float
    temperature_c: float
    emissivity: float = 0.95


@dataclass(frozen=True)
class Primitive:
    """One analytic surface.

    kind : "rect" (finite plane: centre, u, v unit axes, half sizes), "sphere" (centre, radius),
           "disk" (centre, normal, radius), "cylinder" (centre of the base, unit axis, radius, height)
    material : index into :attr:`Scene.materials`
    pattern : None, or "quadrant" (rect only: quadrants with u*v > 0 use ``material``, the others ``material2``)
    owner : free label (target id, "hull", "floor", ...) used for ground truth and visibility checks
    """

    kind: str
    center: np.ndarray
    material: int
    u: np.ndarray | None = None
    v: np.ndarray | None = None
    half: tuple[float, float] = (0.0, 0.0)
    radius: float = 0.0
    normal: np.ndarray | None = None
    axis: np.ndarray | None = None
    height: float = 0.0
    pattern: str | None = None
    material2: int = -1
    owner: str = ""


@dataclass(frozen=True)
class Target:
    """A physical target in the scene (ground truth, body frame).

    kind : "sphere" | "checkerboard" | "circle"
    center_body : (3,) centre of the sphere, the quadrant target or the disk
    normal_body : (3,) facing direction of a flat target (unit), zeros for spheres
    size_m : sphere or disk diameter, or checkerboard side
    heated : warm in the thermal image
    fiducial : True for body fiducials (their ids are those of the robot file)
    """

    id: str
    kind: str
    center_body: np.ndarray
    normal_body: np.ndarray
    size_m: float
    heated: bool = True
    fiducial: bool = False


@dataclass
class Hits:
    """Result of :meth:`Scene.raycast` for N rays: distance ``t`` (inf when nothing is hit), primitive index
    (-1), hit points (N, 3), unit normals facing the ray (N, 3), material index (-1)."""

    t: np.ndarray
    prim: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    material: np.ndarray


@dataclass
class Scene:
    """A list of primitives with their materials and the targets they make up."""

    materials: list[Material] = field(default_factory=list)
    primitives: list[Primitive] = field(default_factory=list)
    targets: list[Target] = field(default_factory=list)
    ambient_c: float = 15.0

    # --- building --------------------------------------------------------------------------------------------
    def material(self, name: str, **props) -> int:
        """Index of the material ``name``, created from ``props`` the first time."""
        for i, m in enumerate(self.materials):
            if m.name == name:
                return i
        self.materials.append(Material(name=name, **props))
        return len(self.materials) - 1

    def add_rect(self, center, u, v, half_u, half_v, material, owner="", pattern=None, material2=-1):
        u = _unit(u)
        v = np.asarray(v, dtype=np.float64)
        v = _unit(v - u * (u @ v))
        self.primitives.append(Primitive("rect", np.asarray(center, float), material, u=u, v=v,
                                         half=(float(half_u), float(half_v)), normal=np.cross(u, v),
                                         owner=owner, pattern=pattern, material2=material2))

    def add_box(self, center, R, half_extents, material, owner=""):
        """Six rectangles of an oriented box (R: (3, 3), columns are the box axes in the body frame)."""
        c = np.asarray(center, float)
        R = np.asarray(R, float)
        h = np.asarray(half_extents, float)
        for k in range(3):
            i, j = (k + 1) % 3, (k + 2) % 3
            for s in (-1.0, 1.0):
                self.add_rect(c + s * h[k] * R[:, k], R[:, i] * s, R[:, j], h[i], h[j], material, owner)

    def add_sphere(self, center, radius, material, owner=""):
        self.primitives.append(Primitive("sphere", np.asarray(center, float), material, radius=float(radius),
                                         owner=owner))

    def add_disk(self, center, normal, radius, material, owner=""):
        self.primitives.append(Primitive("disk", np.asarray(center, float), material, radius=float(radius),
                                         normal=_unit(normal), owner=owner))

    def add_cylinder(self, base, axis, radius, height, material, owner=""):
        self.primitives.append(Primitive("cylinder", np.asarray(base, float), material, radius=float(radius),
                                         axis=_unit(axis), height=float(height), owner=owner))

    # --- queries ------------------------------------------------------------------------------------------------
    def target(self, target_id: str) -> Target:
        for t in self.targets:
            if t.id == target_id:
                return t
        raise KeyError(target_id)

    def raycast(self, origins, dirs, chunk: int = 1 << 19) -> Hits:
        """Nearest hit of each ray ``origins + t * dirs`` (t > 1e-6), all in the body frame.

        origins : (N, 3) or (3,) ray origins; dirs : (N, 3) directions (normalised here).
        """
        dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
        n = len(dirs)
        origins = np.broadcast_to(np.asarray(origins, dtype=np.float64), (n, 3))
        t = np.full(n, np.inf)
        prim = np.full(n, -1, dtype=np.int32)
        for s in range(0, n, chunk):
            sl = slice(s, min(n, s + chunk))
            o = origins[sl]
            d = dirs[sl] / np.linalg.norm(dirs[sl], axis=1, keepdims=True)
            tb, pb = t[sl], prim[sl]
            for k, p in enumerate(self.primitives):
                tk = _intersect(p, o, d)
                better = tk < tb
                tb[better] = tk[better]
                pb[better] = k
        d = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        hit = prim >= 0
        point = np.full((n, 3), np.nan)
        point[hit] = origins[hit] + t[hit, None] * d[hit]
        normal = np.zeros((n, 3))
        material = np.full(n, -1, dtype=np.int32)
        for k in np.unique(prim[hit]):
            m = prim == k
            p = self.primitives[k]
            normal[m] = _normal(p, point[m])
            material[m] = p.material
            if p.pattern == "quadrant":
                rel = point[m] - p.center
                second = (rel @ p.u) * (rel @ p.v) < 0
                mk = np.full(int(m.sum()), p.material, dtype=np.int32)
                mk[second] = p.material2
                material[m] = mk
        # normals face the incoming ray
        flip = np.einsum("ij,ij->i", normal, d) > 0
        normal[flip] *= -1
        return Hits(t=t, prim=prim, point=point, normal=normal, material=material)

    def owners(self, prim: np.ndarray) -> np.ndarray:
        """(N,) owner labels of primitive indices (empty string for -1)."""
        labels = np.array([p.owner for p in self.primitives] + [""], dtype=object)
        return labels[np.where(prim >= 0, prim, len(self.primitives))]


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _intersect(p: Primitive, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(N,) ray parameter of the first hit of unit rays (o, d) with primitive p, inf when missed."""
    eps = 1e-6
    if p.kind in ("rect", "disk"):
        n = p.normal
        denom = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((p.center - o) @ n) / denom
        t = np.where(np.abs(denom) > 1e-12, t, np.inf)
        t = np.where(t > eps, t, np.inf)
        ok = np.isfinite(t)
        q = o[ok] + t[ok, None] * d[ok] - p.center
        if p.kind == "rect":
            inside = (np.abs(q @ p.u) <= p.half[0]) & (np.abs(q @ p.v) <= p.half[1])
        else:
            inside = np.einsum("ij,ij->i", q, q) <= p.radius ** 2
        tt = t[ok]
        tt[~inside] = np.inf
        t[ok] = tt
        return t
    if p.kind == "sphere":
        oc = o - p.center
        b = np.einsum("ij,ij->i", oc, d)
        c = np.einsum("ij,ij->i", oc, oc) - p.radius ** 2
        disc = b * b - c
        t = np.full(len(o), np.inf)
        ok = disc >= 0
        sq = np.sqrt(disc[ok])
        t0 = -b[ok] - sq
        t1 = -b[ok] + sq
        tt = np.where(t0 > eps, t0, np.where(t1 > eps, t1, np.inf))
        t[ok] = tt
        return t
    if p.kind == "cylinder":
        a = p.axis
        oc = o - p.center
        d_perp = d - np.outer(d @ a, a)
        o_perp = oc - np.outer(oc @ a, a)
        A = np.einsum("ij,ij->i", d_perp, d_perp)
        B = np.einsum("ij,ij->i", d_perp, o_perp)
        C = np.einsum("ij,ij->i", o_perp, o_perp) - p.radius ** 2
        disc = B * B - A * C
        t = np.full(len(o), np.inf)
        ok = (disc >= 0) & (A > 1e-15)
        sq = np.sqrt(disc[ok])
        best = np.full(int(ok.sum()), np.inf)
        for tc in ((-B[ok] - sq) / A[ok], (-B[ok] + sq) / A[ok]):
            h = (oc[ok] @ a) + tc * (d[ok] @ a)
            good = (tc > eps) & (h >= 0) & (h <= p.height) & (tc < best)
            best[good] = tc[good]
        t[ok] = best
        return t
    raise ValueError(f"unknown primitive kind {p.kind!r}")


def _normal(p: Primitive, points: np.ndarray) -> np.ndarray:
    if p.kind in ("rect", "disk"):
        return np.broadcast_to(p.normal, points.shape).copy()
    if p.kind == "sphere":
        return (points - p.center) / p.radius
    if p.kind == "cylinder":
        rel = points - p.center
        radial = rel - np.outer(rel @ p.axis, p.axis)
        return radial / np.linalg.norm(radial, axis=1, keepdims=True)
    raise ValueError(p.kind)
