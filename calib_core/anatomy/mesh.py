"""Bone meshes (model/CT frame, mm): loading through trimesh, and exact closest-point queries.

:func:`load_mesh` reads STL (binary or ASCII), PLY and OBJ with trimesh; anything unreadable,
empty or non-finite is one :class:`InputError` line. :class:`SurfaceIndex` answers "closest
point on the surface" exactly without trimesh's optional R-tree dependency: scipy's ``cKDTree``
over the triangle centroids proposes the ``k`` nearest triangles, ``trimesh.triangles.closest_point``
measures the exact distance to each, and the answer is accepted only when no other triangle can
be closer — a triangle whose centroid is at least ``d_k`` away (the k-th candidate's centroid
distance) is at least ``d_k − ρ`` away, ``ρ`` the largest centroid-to-vertex distance of the
mesh; points that fail the bound are asked again with 4× the candidates.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from ..errors import InputError
from ..se3 import Array

MESH_SUFFIXES = (".stl", ".ply", ".obj")


def mesh_from_arrays(vertices: ArrayLike, faces: ArrayLike, where: str = "mesh"):
    """A validated ``trimesh.Trimesh`` from vertices (V, 3) mm and faces (F, 3) vertex indices."""
    import trimesh

    try:
        V = np.asarray(vertices, dtype=float)
        F = np.asarray(faces)
    except (TypeError, ValueError):
        raise InputError(f"{where}: vertices must be V×3 numbers and faces F×3 indices") from None
    if V.ndim != 2 or V.shape[1] != 3 or len(V) < 3:
        raise InputError(f"{where}: vertices must be V×3 numbers (at least 3), got shape {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0 or F.dtype.kind not in "iu":
        raise InputError(f"{where}: faces must be F×3 vertex indices (at least one triangle)")
    if not np.all(np.isfinite(V)):
        raise InputError(f"{where}: a vertex is not finite (NaN or infinity)")
    if F.min() < 0 or F.max() >= len(V):
        raise InputError(f"{where}: a face refers to a vertex that does not exist (indices 0..{len(V) - 1})")
    return _checked(trimesh.Trimesh(vertices=V, faces=F, process=False), where)


def load_mesh(path: str | os.PathLike):
    """Read a triangle mesh (STL binary/ASCII, PLY, OBJ) as a ``trimesh.Trimesh``, model frame, mm."""
    import trimesh

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InputError(f"{path}: unsupported mesh format {suffix or '(no suffix)'}; use .stl, .ply or .obj")
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        mesh = trimesh.load_mesh(path, file_type=suffix[1:], process=False)
    except Exception as exc:  # trimesh raises anything from ValueError to struct.error on bad bytes
        raise InputError(f"{path}: cannot read the mesh ({exc.__class__.__name__}: {exc})".splitlines()[0]) from None
    if isinstance(mesh, trimesh.Scene):  # an OBJ with several objects: one mesh of all of them
        geoms = [g for g in mesh.geometry.values() if isinstance(g, trimesh.Trimesh)]
        if not geoms:
            raise InputError(f"{path}: the file holds no triangles")
        mesh = trimesh.util.concatenate(geoms)
    if not isinstance(mesh, trimesh.Trimesh):
        raise InputError(f"{path}: the file holds no triangle mesh")
    return _checked(mesh, str(path))


def _checked(mesh, where: str):
    if len(mesh.faces) == 0 or len(mesh.vertices) < 3:
        raise InputError(f"{where}: the mesh is empty (no triangles)")
    if not np.all(np.isfinite(mesh.vertices)):
        raise InputError(f"{where}: a vertex is not finite (NaN or infinity)")
    area = float(mesh.area)
    if not area > 0:
        raise InputError(f"{where}: every triangle is degenerate (zero area)")
    return mesh


@dataclass
class SurfaceIndex:
    """Exact closest points on a triangle mesh (model frame), see the module docstring."""

    mesh: object  # trimesh.Trimesh
    k: int = 64
    triangles: Array = field(init=False)  # (F, 3, 3)
    normals: Array = field(init=False)  # (F, 3) unit face normals
    radius: float = field(init=False)  # ρ: largest centroid-to-vertex distance, mm

    def __post_init__(self) -> None:
        from scipy.spatial import cKDTree

        self.triangles = np.asarray(self.mesh.triangles, dtype=float)
        centroids = self.triangles.mean(axis=1)
        n = np.cross(self.triangles[:, 1] - self.triangles[:, 0], self.triangles[:, 2] - self.triangles[:, 0])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        self.normals = np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)
        self.radius = float(np.max(np.linalg.norm(self.triangles - centroids[:, None], axis=2)))
        self._tree = cKDTree(centroids)

    @property
    def n_faces(self) -> int:
        return len(self.triangles)

    def nearest_planes(self, points: ArrayLike) -> tuple[Array, Array]:
        """The plane (a point (M, 3) on it, its unit normal (M, 3)) of the triangle whose centroid is
        nearest to each point (M, 3): one k-d tree query, for the ICP's inner iterations (the
        residual to that plane differs from the exact point-to-surface one by second-order terms
        in the triangle size); :meth:`closest` for the exact answer."""
        _, idx = self._tree.query(np.atleast_2d(np.asarray(points, dtype=float)), k=1)
        return self.triangles[idx, 0], self.normals[idx]

    def closest(self, points: ArrayLike) -> tuple[Array, Array, Array]:
        """Closest surface points (M, 3), distances (M,) mm and face indices (M,) of points (M, 3)."""
        from trimesh.triangles import closest_point

        P = np.atleast_2d(np.asarray(points, dtype=float))
        out_c = np.empty_like(P)
        out_d = np.empty(len(P))
        out_f = np.empty(len(P), dtype=int)
        todo = np.arange(len(P))
        k = min(self.k, self.n_faces)
        while len(todo):
            dc, idx = self._tree.query(P[todo], k=k)
            dc, idx = dc.reshape(len(todo), k), idx.reshape(len(todo), k)
            cand = closest_point(self.triangles[idx.ravel()], np.repeat(P[todo], k, axis=0)).reshape(len(todo), k, 3)
            d = np.linalg.norm(cand - P[todo, None], axis=2)
            best = np.argmin(d, axis=1)
            rows = np.arange(len(todo))
            dbest = d[rows, best]
            ok = (dbest <= dc[:, -1] - self.radius) | (k >= self.n_faces)
            sel = todo[ok]
            out_c[sel] = cand[rows[ok], best[ok]]
            out_d[sel] = dbest[ok]
            out_f[sel] = idx[rows[ok], best[ok]]
            todo = todo[~ok]
            k = min(4 * k, self.n_faces)
        return out_c, out_d, out_f
