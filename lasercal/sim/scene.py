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
    pattern : None, or for rects:
              "quadrant": quadrants with u*v > 0 use ``material``, the others ``material2``;
              "checker": ``pattern_params = (n_u, n_v, square_m)`` squares centred on the rect, square (i, j) uses
              ``material`` when i + j is even, ``material2`` otherwise and outside the squares (a light border);
              "circles" / "acircles": ``pattern_params = (n_u, n_v, spacing_m, diameter_m)``, circles of
              ``material`` on ``material2``, a symmetric grid or OpenCV's asymmetric one (odd rows shifted by
              half a spacing, columns 2 * spacing apart)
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
    pattern_params: tuple = ()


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
    interest_body: np.ndarray | None = None
    """(K, 3) points the scanner window and the capture plan should cover when the scene has no targets
    (lasercal.sim.natural); None: the targets are what matters"""

    # --- building --------------------------------------------------------------------------------------------
    def material(self, name: str, **props) -> int:
        """Index of the material ``name``, created from ``props`` the first time."""
        for i, m in enumerate(self.materials):
            if m.name == name:
                return i
        self.materials.append(Material(name=name, **props))
        return len(self.materials) - 1

    def add_rect(self, center, u, v, half_u, half_v, material, owner="", pattern=None, material2=-1,
                 pattern_params=()):
        u = _unit(u)
        v = np.asarray(v, dtype=np.float64)
        v = _unit(v - u * (u @ v))
        self.primitives.append(Primitive("rect", np.asarray(center, float), material, u=u, v=v,
                                         half=(float(half_u), float(half_v)), normal=np.cross(u, v),
                                         owner=owner, pattern=pattern, material2=material2,
                                         pattern_params=tuple(pattern_params)))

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
        return self.hits_of(origins, dirs, t, prim)

    def hits_of(self, origins, dirs, t: np.ndarray, prim: np.ndarray) -> Hits:
        """The :class:`Hits` of rays ``origins + t * dirs`` (dirs normalised here) whose nearest surface is the
        primitive ``prim`` (N,) (-1: none) at ray parameter ``t`` (N,): points, normals facing the ray, materials
        (patterns resolved)."""
        dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
        n = len(dirs)
        origins = np.broadcast_to(np.asarray(origins, dtype=np.float64), (n, 3))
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
            if p.pattern:
                rel = point[m] - p.center
                second = pattern_second(p, rel @ p.u, rel @ p.v)
                mk = np.full(int(m.sum()), p.material, dtype=np.int32)
                mk[second] = p.material2
                material[m] = mk
        # normals face the incoming ray
        flip = np.einsum("ij,ij->i", normal, d) > 0
        normal[flip] *= -1
        return Hits(t=t, prim=prim, point=point, normal=normal, material=material)

    def bounding_spheres(self) -> tuple[np.ndarray, np.ndarray]:
        """(n_prims, 3) centres and (n_prims,) radii of spheres enclosing each primitive."""
        centers, radii = [], []
        for p in self.primitives:
            if p.kind == "rect":
                c, r = p.center, float(np.hypot(*p.half))
            elif p.kind in ("sphere", "disk"):
                c, r = p.center, p.radius
            elif p.kind == "cylinder":
                c, r = p.center + 0.5 * p.height * p.axis, float(np.hypot(p.radius, 0.5 * p.height))
            else:
                raise ValueError(f"unknown primitive kind {p.kind!r}")
            centers.append(np.asarray(c, dtype=np.float64))
            radii.append(r)
        return np.array(centers).reshape(-1, 3), np.array(radii, dtype=np.float64)

    def raycast_from(self, origin, dirs, tiles) -> Hits:
        """:meth:`raycast` for rays from one ``origin`` (a scanner, a camera), faster: rays are grouped by the
        labels ``tiles`` (N,) (neighbouring directions share a label) and each group is cast only against the
        primitives whose bounding sphere meets the group's cone of directions. Culling only skips primitives that no
        ray of the group can hit, so the hits are exactly those of :meth:`raycast`."""
        origin = np.asarray(origin, dtype=np.float64).reshape(3)
        dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
        dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        tiles = np.asarray(tiles).ravel()
        n = len(dirs)
        out = Hits(t=np.full(n, np.inf), prim=np.full(n, -1, dtype=np.int32), point=np.full((n, 3), np.nan),
                   normal=np.zeros((n, 3)), material=np.full(n, -1, dtype=np.int32))
        if n == 0 or not self.primitives:
            return out
        centers, radii = self.bounding_spheres()
        w = centers - origin
        dist = np.linalg.norm(w, axis=1)
        inside = dist <= radii
        safe = np.where(dist > 0, dist, 1.0)
        w_unit = w / safe[:, None]
        beta = np.arcsin(np.clip(radii / safe, 0.0, 1.0))  # angular radius of each bounding sphere
        order = np.argsort(tiles, kind="stable")
        bounds = np.flatnonzero(np.diff(tiles[order])) + 1
        for group in np.split(order, bounds):
            d = dirs[group]
            axis = d.sum(axis=0)
            axis /= np.linalg.norm(axis)
            half = np.arccos(np.clip((d @ axis).min(), -1.0, 1.0))
            angle = np.arccos(np.clip(w_unit @ axis, -1.0, 1.0))
            keep = np.flatnonzero(inside | (angle <= half + beta + 1e-9))
            if keep.size == 0:
                continue
            sub = Scene(materials=self.materials, primitives=[self.primitives[k] for k in keep],
                        ambient_c=self.ambient_c)
            h = sub.raycast(origin, d)
            hit = h.prim >= 0
            out.t[group] = h.t
            out.prim[group] = np.where(hit, keep[np.maximum(h.prim, 0)], -1)
            out.point[group] = h.point
            out.normal[group] = h.normal
            out.material[group] = h.material
        return out

    def owners(self, prim: np.ndarray) -> np.ndarray:
        """(N,) owner labels of primitive indices (empty string for -1)."""
        labels = np.array([p.owner for p in self.primitives] + [""], dtype=object)
        return labels[np.where(prim >= 0, prim, len(self.primitives))]


def pattern_second(p: Primitive, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) bool: the in-plane coordinates (a along u, b along v, metres from the centre) fall on ``material2``."""
    if p.pattern == "quadrant":
        return a * b < 0
    if p.pattern == "checker":
        n_u, n_v, sq = p.pattern_params
        i = np.floor(a / sq + n_u / 2)
        j = np.floor(b / sq + n_v / 2)
        inside = (i >= 0) & (i < n_u) & (j >= 0) & (j < n_v)
        return ~inside | ((i + j) % 2 == 1)
    if p.pattern in ("circles", "acircles"):
        n_u, n_v, sp, dia = p.pattern_params
        if p.pattern == "circles":
            cu = (np.arange(n_u) - (n_u - 1) / 2) * sp
            cv = (np.arange(n_v) - (n_v - 1) / 2) * sp
            centres = np.array([(x, y) for y in cv for x in cu])
        else:  # OpenCV asymmetric grid: point (i, j) at ((2 i + j % 2) * sp, j * sp)
            pts = np.array([((2 * i + j % 2) * sp, j * sp) for j in range(int(n_v)) for i in range(int(n_u))])
            centres = pts - pts.mean(axis=0)
        d2 = (a[:, None] - centres[None, :, 0]) ** 2 + (b[:, None] - centres[None, :, 1]) ** 2
        return d2.min(axis=1) > (dia / 2) ** 2
    raise ValueError(f"unknown pattern {p.pattern!r}")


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
