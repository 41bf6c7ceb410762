"""Forbidden regions in the camera (global) frame: their geometry, risk and active constraints.

A region given in the bone model's (CT) frame is placed in the camera frame by the registration
in force: every shape's ``transformed(T_camera_model)`` (a rigid motion: distances are kept).

This module owns every region's geometry; the supervisor, the service (stored regions) and the 3D
viewer call it. Signed distance: negative inside a region, positive outside, in mm. Shapes:
spheres, oriented boxes, capsules (swept spheres along a segment) and closed triangle meshes
(sign by the generalised winding number, which stays right for meshes with small defects). Every
shape gives its signed ``distance(p)`` and the ``nearest_point(p)`` of its surface, with
``|p − nearest_point(p)| = |distance(p)|``. Regions are stored as ``(kind, params)``
(:func:`region_from_params`). The risk of a tool position follows from its distance to the
nearest region and the configured margins; the velocity limit shrinks linearly to zero at the
exit margin; in tele-surgical mode a commanded motion that would come closer than the margin is
clipped at that boundary (an active constraint, as in Acrobot and MAKO).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

Array = np.ndarray


def _unit_or(v: Array, fallback: Array) -> Array:
    n = np.linalg.norm(v)
    return v / n if n > 1e-12 else fallback


def _point(T: ArrayLike, p: Array) -> Array:
    """``T`` (4, 4) applied to the point ``p`` (3,)."""
    T = np.asarray(T, float)
    return T[:3, :3] @ np.asarray(p, float) + T[:3, 3]


def perpendicular(v: Array) -> Array:
    """A unit vector perpendicular to ``v`` (3,)."""
    e = np.eye(3)[int(np.argmin(np.abs(v)))]
    return _unit_or(np.cross(v, e), np.array([1.0, 0.0, 0.0]))


@dataclass(frozen=True)
class Sphere:
    centre: Array  # (3,) mm, camera frame
    radius: float
    name: str = "sphere"

    def distance(self, p: Array) -> float:
        return float(np.linalg.norm(p - self.centre) - self.radius)

    def nearest_point(self, p: ArrayLike) -> Array:
        """The surface point (3,) nearest ``p`` (3,), mm (at the centre: any, the +x one)."""
        return self.centre + self.radius * _unit_or(np.asarray(p, float) - self.centre, np.array([1.0, 0.0, 0.0]))

    def transformed(self, T: ArrayLike) -> Sphere:
        """The sphere moved rigidly by ``T`` (4, 4): e.g. ``T_camera_model`` from the model frame into the camera's."""
        return Sphere(_point(T, self.centre), self.radius, self.name)


@dataclass(frozen=True)
class Box:
    centre: Array  # (3,) mm
    half_extents: Array  # (3,) mm, along the box's own axes
    rotation: Array = field(default_factory=lambda: np.eye(3))  # (3, 3) box axes in the camera frame
    name: str = "box"

    def distance(self, p: Array) -> float:
        q = np.abs(self.rotation.T @ (p - self.centre)) - self.half_extents
        outside = np.linalg.norm(np.maximum(q, 0.0))
        inside = min(float(q.max()), 0.0)
        return float(outside + inside)

    def nearest_point(self, p: ArrayLike) -> Array:
        """The surface point (3,) nearest ``p`` (3,), mm: clamped into the box from outside, out
        through the nearest face from inside."""
        R, h = self.rotation, self.half_extents
        local = R.T @ (np.asarray(p, float) - self.centre)
        q = np.abs(local) - h
        if np.any(q > 0):
            local = np.clip(local, -h, h)
        else:
            k = int(np.argmax(q))
            local = local.copy()
            local[k] = h[k] if local[k] >= 0 else -h[k]
        return self.centre + R @ local

    def transformed(self, T: ArrayLike) -> Box:
        """The box moved rigidly by ``T`` (4, 4): centre and axes."""
        return Box(_point(T, self.centre), self.half_extents, np.asarray(T, float)[:3, :3] @ self.rotation, self.name)


@dataclass(frozen=True)
class Capsule:
    a: Array  # (3,) mm, segment end
    b: Array  # (3,) mm, segment end
    radius: float
    name: str = "capsule"

    def _axis_point(self, p: Array) -> Array:
        ab = self.b - self.a
        s = np.clip(np.dot(p - self.a, ab) / max(float(np.dot(ab, ab)), 1e-300), 0.0, 1.0)
        return self.a + s * ab

    def distance(self, p: Array) -> float:
        return float(np.linalg.norm(p - self._axis_point(p)) - self.radius)

    def nearest_point(self, p: ArrayLike) -> Array:
        """The surface point (3,) nearest ``p`` (3,), mm (on the axis: any, perpendicular to it)."""
        p = np.asarray(p, float)
        c = self._axis_point(p)
        return c + self.radius * _unit_or(p - c, perpendicular(_unit_or(self.b - self.a, np.eye(3)[2])))

    def transformed(self, T: ArrayLike) -> Capsule:
        """The capsule moved rigidly by ``T`` (4, 4)."""
        return Capsule(_point(T, self.a), _point(T, self.b), self.radius, self.name)


@dataclass(frozen=True)
class Mesh:
    """A closed triangle mesh: ``vertices`` (V, 3) mm, ``faces`` (F, 3) vertex indices, outward or not."""

    vertices: Array
    faces: Array
    name: str = "mesh"

    def __post_init__(self):
        tri = self.vertices[self.faces]  # (F, 3, 3)
        object.__setattr__(self, "_tri", tri)
        object.__setattr__(self, "_lo", tri.reshape(-1, 3).min(axis=0))
        object.__setattr__(self, "_hi", tri.reshape(-1, 3).max(axis=0))

    def nearest_point(self, p: ArrayLike) -> Array:
        """The surface point (3,) nearest ``p`` (3,), mm."""
        p = np.asarray(p, float)
        pts = closest_points_on_triangles(p, self._tri)
        return pts[int(np.argmin(np.sum((pts - p) ** 2, axis=1)))]

    def transformed(self, T: ArrayLike) -> Mesh:
        """The mesh moved rigidly by ``T`` (4, 4) (a rotation keeps the faces' orientation)."""
        T = np.asarray(T, float)
        return Mesh(self.vertices @ T[:3, :3].T + T[:3, 3], self.faces, self.name)

    def unsigned_distance(self, p: Array) -> float:
        return float(np.sqrt(np.sum((closest_points_on_triangles(p, self._tri) - p) ** 2, axis=1).min()))

    def winding_number(self, p: Array) -> float:
        """Generalised winding number (Jacobson et al. 2013): ≈ 1 inside, ≈ 0 outside."""
        v = self._tri - p  # (F, 3, 3)
        a, b, c = v[:, 0], v[:, 1], v[:, 2]
        la, lb, lc = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1), np.linalg.norm(c, axis=1)
        det = np.einsum("ij,ij->i", a, np.cross(b, c))
        dot = lambda x, y: np.einsum("ij,ij->i", x, y)  # noqa: E731
        den = la * lb * lc + dot(a, b) * lc + dot(b, c) * la + dot(c, a) * lb
        return float(abs(np.sum(2 * np.arctan2(det, den)) / (4 * np.pi)))

    def distance(self, p: Array) -> float:
        d = self.unsigned_distance(p)
        # Outside the bounding box the point cannot be inside: skip the winding number.
        if np.any(p < self._lo) or np.any(p > self._hi):
            return d
        return -d if self.winding_number(p) > 0.5 else d


Region = Sphere | Box | Capsule | Mesh
REGION_KINDS = ("sphere", "box", "capsule", "mesh")


def region_from_params(kind: str, params: dict[str, Any], *, name: str) -> Region:
    """A region from its stored form: ``kind`` and its ``params`` (mm, camera frame) as the API's
    region bodies carry them (validated there); ValueError for an unknown kind."""
    a = lambda key: np.asarray(params[key], dtype=float)  # noqa: E731
    if kind == "sphere":
        return Sphere(a("centre"), float(params["radius"]), name)
    if kind == "box":
        rot = a("rotation") if params.get("rotation") is not None else np.eye(3)
        return Box(a("centre"), a("half_extents"), rot, name)
    if kind == "capsule":
        return Capsule(a("a"), a("b"), float(params["radius"]), name)
    if kind == "mesh":
        return Mesh(a("vertices"), np.asarray(params["faces"], dtype=int), name)
    raise ValueError(f"unknown region kind {kind!r}: one of {', '.join(REGION_KINDS)}")


def closest_points_on_triangles(p: Array, tri: Array) -> Array:
    """The point of each triangle ``tri`` (F, 3, 3) closest to ``p`` (3,); (F, 3), same frame.

    Ericson, Real-Time Collision Detection §5.1.5: the Voronoi region of ``p`` (a vertex, an edge,
    or the face) decides, all triangles at once; degenerate triangles fall to their edges."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    # Default: the projection falls inside the face.
    denom = va + vb + vc
    safe = np.where(np.abs(denom) > 1e-300, denom, 1.0)
    v, w = vb / safe, vc / safe
    closest = a + ab * v[:, None] + ac * w[:, None]

    # Vertex and edge regions, in reverse order of precedence so the first match wins at the end.
    def pick(mask, point):
        nonlocal closest
        closest = np.where(mask[:, None], point, closest)

    t_bc = np.clip((d4 - d3) / np.where(np.abs((d4 - d3) + (d5 - d6)) > 1e-300, (d4 - d3) + (d5 - d6), 1.0), 0, 1)
    pick((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), b + (c - b) * t_bc[:, None])
    t_ac = np.clip(d2 / np.where(np.abs(d2 - d6) > 1e-300, d2 - d6, 1.0), 0, 1)
    pick((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + ac * t_ac[:, None])
    t_ab = np.clip(d1 / np.where(np.abs(d1 - d3) > 1e-300, d1 - d3, 1.0), 0, 1)
    pick((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + ab * t_ab[:, None])
    pick((d6 >= 0) & (d5 <= d6), c)
    pick((d3 >= 0) & (d4 <= d3), b)
    pick((d1 <= 0) & (d2 <= 0), a)
    return closest


@dataclass(frozen=True)
class Margins:
    """Clearances (mm): enter ``active`` only beyond ``enter``, leave it below ``exit`` (< enter)."""

    enter_mm: float = 20.0
    exit_mm: float = 10.0
    max_speed_mm_s: float = 50.0

    def __post_init__(self):
        if not 0 <= self.exit_mm < self.enter_mm:
            raise ValueError("margins need 0 ≤ exit < enter (the gap is the hysteresis)")


@dataclass(frozen=True)
class Clearance:
    distance_mm: float  # to the nearest region (inf without regions)
    nearest: str | None  # its name
    risk: str  # "low", "medium", "high"
    speed_limit_mm_s: float


def nearest_region(regions: list[Region], p: ArrayLike) -> tuple[Region, float] | None:
    """The region nearest ``p`` (3,) and its signed distance (mm); the first of equals; None without regions."""
    p = np.asarray(p, dtype=float)
    if not regions:
        return None
    dists = [r.distance(p) for r in regions]
    i = int(np.argmin(dists))
    return regions[i], dists[i]


def clearance(regions: list[Region], tool: ArrayLike, margins: Margins) -> Clearance:
    """Distance to the nearest region, the risk level and the speed limit at ``tool`` (3,), mm."""
    found = nearest_region(regions, tool)
    if found is None:
        return Clearance(float("inf"), None, "low", margins.max_speed_mm_s)
    region, d = found
    risk = "low" if d >= margins.enter_mm else ("medium" if d >= margins.exit_mm else "high")
    # Linear from zero at the exit margin to full speed at twice the enter margin.
    frac = np.clip((d - margins.exit_mm) / (2 * margins.enter_mm - margins.exit_mm), 0.0, 1.0)
    return Clearance(float(d), region.name, risk, float(frac * margins.max_speed_mm_s))


def clip_motion(
    regions: list[Region], start: ArrayLike, end: ArrayLike, margin_mm: float, *, tol_mm: float = 0.01
) -> Array:
    """The farthest point along ``start → end`` that keeps ``margin_mm`` from every region.

    Conservative advancement (sphere tracing): a step never exceeds the current clearance minus
    the floor, and the distance is 1-Lipschitz, so no point of the step comes closer than the
    floor and the segment cannot tunnel through a thin region. The floor is ``margin_mm``; a start
    already inside the margin (tele-surgical work near tissue), or on it (within ``tol_mm``), has
    the floor where it stands, less ``tol_mm``: it may move away or along, never through or closer
    (a command heading closer is held at the start). The second case matters: tracing from a start
    exactly on the margin has no room at all, and a tool resting against a region could not leave it.
    """
    p0, p1 = np.asarray(start, dtype=float), np.asarray(end, dtype=float)
    if not regions:
        return p1
    dist = lambda p: min(r.distance(p) for r in regions)  # noqa: E731
    length = float(np.linalg.norm(p1 - p0))
    if length == 0:
        return p1
    u = (p1 - p0) / length
    d0 = dist(p0)
    if d0 >= margin_mm + tol_mm:
        floor, stop = margin_mm, tol_mm
    else:  # within the margin or on it
        if dist(p0 + min(tol_mm, length) * u) < d0:
            return p0  # heading closer
        floor, stop = min(d0, margin_mm) - tol_mm, tol_mm / 2
    s = 0.0
    for _ in range(10_000):
        room = dist(p0 + s * u) - floor
        if room <= stop:
            break
        s = min(s + room, length)
        if s >= length:
            return p1
    return p0 + s * u


def _midpoint(verts: list, cache: dict, i: int, j: int) -> int:
    """Index of the (unit-sphere) midpoint of edge ij, made once per edge."""
    key = (min(i, j), max(i, j))
    if key not in cache:
        m = verts[i] + verts[j]
        verts.append(m / np.linalg.norm(m))
        cache[key] = len(verts) - 1
    return cache[key]


def icosphere(centre: ArrayLike, radius: float, subdivisions: int, name: str | None = None) -> Mesh:
    """A closed, outward-facing triangle mesh of a sphere: the icosahedron (20 faces) subdivided
    ``subdivisions`` times (×4 faces each), vertices on the sphere of ``radius`` (mm) at ``centre``.
    A quick stand-in for a segmented structure when only its rough extent is known."""
    t = (1 + 5**0.5) / 2
    v = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t)]
    v += [(0, -1, -t), (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    verts = [np.array(p, float) / np.linalg.norm(p) for p in v]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2)]
    faces += [(10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5)]
    faces += [(2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}
        new = []
        for a, b, c in faces:
            ab, bc, ca = (_midpoint(verts, cache, i, j) for i, j in ((a, b), (b, c), (c, a)))
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new
    return Mesh(np.array(verts) * radius + np.asarray(centre, float), np.array(faces), name or f"ico{len(faces)}")
