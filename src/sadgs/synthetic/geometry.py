"""Analytic primitives and an exact, vectorised ray caster (numpy only).

Every primitive lives in its own local frame (`center`, rotation `R` local → world). It has
- `hit_distance(o, d)`: the first boundary crossing of unit rays given in the local frame (inf = miss),
  solved in closed form (quadrics, slabs, caps) or, for the torus, by sphere tracing its exact signed
  distance to 1e-7;
- `implicit(p)`: a function that is < 0 inside, > 0 outside and exactly 0 on the surface. Normals are
  its gradient, and the tests use it to check that every ray-cast pixel lies on the surface of the
  object whose id it carries.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from sadgs.synthetic.spec import PartSpec, SceneSpec

EPS_T = 1e-7
"""Smallest accepted ray parameter (metres): hits at the ray origin do not count."""


def matmul(rows: np.ndarray, M: np.ndarray) -> np.ndarray:
    """rows (N×3) · M (3×3) without BLAS: OpenBLAS threads on tall-skinny products cost more than they save
    on a shared 2-core machine."""
    return np.einsum("ij,jk->ik", rows, M)


def rotation_xyz(degrees: tuple[float, float, float]) -> np.ndarray:
    """Rotation about x, then y, then z (extrinsic), in degrees: R = Rz · Ry · Rx."""
    ax, ay, az = np.radians(np.asarray(degrees, dtype=np.float64))
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _quadratic(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both real roots of a·t² + 2·b·t + c = 0 (nan where none), numerically stable, a may vanish."""
    disc = b * b - a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        sq = np.sqrt(np.where(disc >= 0, disc, np.nan))
        q = -(b + np.copysign(sq, b))
        linear = np.abs(a) < 1e-12
        t0 = np.where(linear, -c / (2 * b), q / a)
        t1 = np.where(linear, np.nan, c / q)
    return t0, t1


def _first_positive(*candidates: np.ndarray) -> np.ndarray:
    """Element-wise smallest candidate > EPS_T, inf where none."""
    stack = np.stack(candidates)
    stack = np.where(np.isfinite(stack) & (stack > EPS_T), stack, np.inf)
    return stack.min(axis=0)


@dataclass
class Primitive:
    shape: str
    object_id: int
    """0 = table (background), 1.. = the spec's objects in order."""
    center: np.ndarray
    R: np.ndarray
    """3×3 rotation local → world."""
    part: PartSpec
    bound_radius: float
    """Radius of a sphere around `center` that holds the primitive (culls rays)."""

    # -- geometry in the local frame --------------------------------------------------------------

    def hit_distance(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        return _HIT[self.shape](self.part, o, d)

    def implicit(self, p: np.ndarray) -> np.ndarray:
        return _IMPLICIT[self.shape](self.part, p)

    def normal_local(self, p: np.ndarray) -> np.ndarray:
        """Unit outward normal: closed form for boxes (most pixels are the table), else central differences
        of the implicit function (exact up to O(h²) on the smooth pieces)."""
        if self.shape == "box":
            excess = np.abs(p) - np.asarray(self.part.size) / 2
            axis = excess.argmax(axis=1)
            normal = np.zeros_like(p)
            normal[np.arange(len(p)), axis] = np.sign(p[np.arange(len(p)), axis])
            return normal
        h = 1e-6
        grad = np.empty_like(p)
        for axis in range(3):
            step = np.zeros(3)
            step[axis] = h
            grad[:, axis] = self.implicit(p + step) - self.implicit(p - step)
        norm = np.linalg.norm(grad, axis=1, keepdims=True)
        return grad / np.maximum(norm, 1e-30)

    def to_local(self, points: np.ndarray) -> np.ndarray:
        return matmul(points - self.center, self.R)

    def half_extent(self) -> np.ndarray:
        """Half size of the local bounding box (used by the `cube` texture)."""
        if self.shape == "box":
            return np.asarray(self.part.size) / 2
        return np.full(3, self.bound_radius)


# -- closed-form hits ------------------------------------------------------------------------------


def _hit_sphere(part: PartSpec, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    r = part.radius
    b = np.einsum("ij,ij->i", o, d)
    c = np.einsum("ij,ij->i", o, o) - r * r
    return _first_positive(*_quadratic(np.ones_like(b), b, c))


def _hit_ellipsoid(part: PartSpec, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    inv = 1.0 / np.asarray(part.radii)
    os, ds = o * inv, d * inv
    a = np.einsum("ij,ij->i", ds, ds)
    b = np.einsum("ij,ij->i", os, ds)
    c = np.einsum("ij,ij->i", os, os) - 1.0
    return _first_positive(*_quadratic(a, b, c))


def _hit_box(part: PartSpec, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    half = np.asarray(part.size) / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(d == 0, 1e-300, d)
        t1 = (-half - o) * inv
        t2 = (half - o) * inv
    tmin = np.minimum(t1, t2).max(axis=1)
    tmax = np.maximum(t1, t2).min(axis=1)
    hit = tmax >= np.maximum(tmin, EPS_T)
    return np.where(hit, np.where(tmin > EPS_T, tmin, tmax), np.inf)


def _frustum_hits(o: np.ndarray, d: np.ndarray, r0: float, r1: float, height: float) -> np.ndarray:
    """Solid {0 <= z <= height, rho <= r0 + (r1 - r0) z / height}: side (a quadric) and both caps."""
    k = (r1 - r0) / height
    ox, oy, oz = o.T
    dx, dy, dz = d.T
    rz = r0 + k * oz
    a = dx * dx + dy * dy - k * k * dz * dz
    b = ox * dx + oy * dy - rz * k * dz
    c = ox * ox + oy * oy - rz * rz
    candidates = []
    for t in _quadratic(a, b, c):
        z = oz + t * dz
        candidates.append(np.where((z >= 0) & (z <= height), t, np.nan))
    with np.errstate(divide="ignore", invalid="ignore"):
        for z_cap, r_cap in ((0.0, r0), (height, r1)):
            t = (z_cap - oz) / dz
            rho2 = (ox + t * dx) ** 2 + (oy + t * dy) ** 2
            candidates.append(np.where(rho2 <= r_cap * r_cap, t, np.nan))
    return _first_positive(*candidates)


def _hit_cylinder(part: PartSpec, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    return _frustum_hits(o, d, part.radius, part.radius, part.height)


def _hit_cone(part: PartSpec, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    return _frustum_hits(o, d, part.r_bottom, part.r_top, part.height)


def _hit_bowl(part: PartSpec, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Spherical shell r_in <= |p| <= radius below the rim plane z = 0: the first of its boundary crossings."""
    r_out, r_in = part.radius, part.radius - part.thickness
    b = np.einsum("ij,ij->i", o, d)
    oo = np.einsum("ij,ij->i", o, o)
    ones = np.ones_like(b)
    candidates = []
    for radius in (r_out, r_in):
        for t in _quadratic(ones, b, oo - radius * radius):
            z = o[:, 2] + t * d[:, 2]
            candidates.append(np.where(z <= 0, t, np.nan))
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[:, 2] / d[:, 2]
        rho2 = (o[:, 0] + t * d[:, 0]) ** 2 + (o[:, 1] + t * d[:, 1]) ** 2
        candidates.append(np.where((rho2 <= r_out * r_out) & (rho2 >= r_in * r_in), t, np.nan))
    return _first_positive(*candidates)


def _hit_torus(part: PartSpec, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Sphere tracing of the torus' exact signed distance, started where the ray enters its bounding sphere."""
    bound = part.major + part.minor
    b = np.einsum("ij,ij->i", o, d)
    c = np.einsum("ij,ij->i", o, o) - bound * bound
    disc = b * b - c
    out = np.full(len(o), np.inf)
    active = np.flatnonzero(disc > 0)
    sq = np.sqrt(disc[active])
    t = np.maximum(-b[active] - sq, 0.0)
    t_exit = -b[active] + sq
    for _ in range(300):
        if active.size == 0:
            break
        p = o[active] + t[:, None] * d[active]
        dist = _implicit_torus(part, p)
        done = dist < 1e-8
        out[active[done & (t > EPS_T)]] = t[done & (t > EPS_T)]
        keep = ~done & (t <= t_exit)
        active, t, t_exit = active[keep], (t + dist)[keep], t_exit[keep]
    return out


# -- implicit functions (0 on the surface) -------------------------------------------------------


def _implicit_sphere(part: PartSpec, p: np.ndarray) -> np.ndarray:
    return np.linalg.norm(p, axis=1) - part.radius


def _implicit_ellipsoid(part: PartSpec, p: np.ndarray) -> np.ndarray:
    radii = np.asarray(part.radii)
    return (np.linalg.norm(p / radii, axis=1) - 1.0) * radii.min()


def _implicit_box(part: PartSpec, p: np.ndarray) -> np.ndarray:
    return (np.abs(p) - np.asarray(part.size) / 2).max(axis=1)


def _implicit_frustum(p: np.ndarray, r0: float, r1: float, height: float) -> np.ndarray:
    k = (r1 - r0) / height
    rho = np.hypot(p[:, 0], p[:, 1])
    side = (rho - (r0 + k * p[:, 2])) / np.sqrt(1.0 + k * k)
    return np.maximum(np.maximum(-p[:, 2], p[:, 2] - height), side)


def _implicit_cylinder(part: PartSpec, p: np.ndarray) -> np.ndarray:
    return _implicit_frustum(p, part.radius, part.radius, part.height)


def _implicit_cone(part: PartSpec, p: np.ndarray) -> np.ndarray:
    return _implicit_frustum(p, part.r_bottom, part.r_top, part.height)


def _implicit_torus(part: PartSpec, p: np.ndarray) -> np.ndarray:
    q = np.hypot(p[:, 0], p[:, 1]) - part.major
    return np.hypot(q, p[:, 2]) - part.minor


def _implicit_bowl(part: PartSpec, p: np.ndarray) -> np.ndarray:
    r = np.linalg.norm(p, axis=1)
    return np.maximum(np.maximum(r - part.radius, (part.radius - part.thickness) - r), p[:, 2])


_HIT: dict[str, Callable[[PartSpec, np.ndarray, np.ndarray], np.ndarray]] = {
    "sphere": _hit_sphere,
    "ellipsoid": _hit_ellipsoid,
    "box": _hit_box,
    "cylinder": _hit_cylinder,
    "cone": _hit_cone,
    "torus": _hit_torus,
    "bowl": _hit_bowl,
}
_IMPLICIT: dict[str, Callable[[PartSpec, np.ndarray], np.ndarray]] = {
    "sphere": _implicit_sphere,
    "ellipsoid": _implicit_ellipsoid,
    "box": _implicit_box,
    "cylinder": _implicit_cylinder,
    "cone": _implicit_cone,
    "torus": _implicit_torus,
    "bowl": _implicit_bowl,
}


def bound_radius_of(part: PartSpec) -> float:
    """Radius of a sphere around the local origin that contains the part."""
    if part.shape == "sphere":
        return part.radius
    if part.shape == "ellipsoid":
        return max(part.radii)
    if part.shape == "box":
        return float(np.linalg.norm(part.size) / 2)
    if part.shape in ("cylinder", "cone"):
        r = part.radius if part.shape == "cylinder" else max(part.r_bottom, part.r_top)
        return float(np.hypot(r, part.height))
    if part.shape == "torus":
        return part.major + part.minor
    return part.radius  # bowl


def build_primitives(spec: SceneSpec) -> list[Primitive]:
    """The table (object id 0) and every part of every object (ids 1..K in spec order)."""
    size = spec.table.size
    table = PartSpec(shape="box", center=(0.0, 0.0, -size[2] / 2), size=size, texture=spec.table.texture)
    parts = [(0, table)] + [(i + 1, part) for i, obj in enumerate(spec.objects) for part in obj.parts]
    return [
        Primitive(part.shape, oid, np.asarray(part.center, dtype=np.float64), rotation_xyz(part.rotate), part, bound_radius_of(part))
        for oid, part in parts
    ]


@dataclass
class Hits:
    t: np.ndarray
    """Distance along the unit ray to the first surface, inf where the ray hits nothing."""
    primitive: np.ndarray
    """Index into the primitive list, -1 where nothing is hit."""


def cast_rays(
    primitives: list[Primitive], origins: np.ndarray, dirs: np.ndarray, candidate_sets: list[np.ndarray] | None = None
) -> Hits:
    """First hit of each unit ray (origins may be one 3-vector for all rays). `candidate_sets` optionally
    gives, per primitive, the indices of the rays that can hit it (a conservative screen rectangle);
    otherwise each primitive's bounding sphere selects them."""
    n = len(dirs)
    shared_origin = np.ndim(origins) == 1
    best_t = np.full(n, np.inf)
    best_p = np.full(n, -1, dtype=np.int64)
    for index, prim in enumerate(primitives):
        if shared_origin:
            oc1 = np.asarray(origins) - prim.center
        else:
            oc = origins - prim.center
        if candidate_sets is not None:
            candidates = candidate_sets[index]
        elif shared_origin:  # one camera centre: the bounding-sphere test is a matrix-vector product
            b = np.einsum("ij,j->i", dirs, oc1)
            disc = b * b - (oc1 @ oc1 - prim.bound_radius**2)
            sq = np.sqrt(np.maximum(disc, 0.0))
            candidates = np.flatnonzero((disc > 0) & (-b + sq > EPS_T) & (-b - sq < best_t))
        else:
            b = np.einsum("ij,ij->i", oc, dirs)
            disc = b * b - (np.einsum("ij,ij->i", oc, oc) - prim.bound_radius**2)
            sq = np.sqrt(np.maximum(disc, 0.0))
            candidates = np.flatnonzero((disc > 0) & (-b + sq > EPS_T) & (-b - sq < best_t))
        if candidates.size == 0:
            continue
        o_local = np.broadcast_to(oc1 @ prim.R, (candidates.size, 3)) if shared_origin else matmul(oc[candidates], prim.R)
        t = prim.hit_distance(o_local, matmul(dirs[candidates], prim.R))
        closer = t < best_t[candidates]
        best_t[candidates[closer]] = t[closer]
        best_p[candidates[closer]] = index
    return Hits(best_t, best_p)

