"""Bone models (the CT's segmented bone surface, model frame, mm): uploaded mesh files, stored.

A file is read by the core (:func:`calib_core.anatomy.load_mesh`: STL binary/ASCII, PLY, OBJ
through trimesh, with its refusals: unreadable, empty, non-finite, all degenerate), and stored
losslessly as an ``.npz`` of float64 vertices and int64 faces; nothing is stored on a refusal.
Registrations take a stored model by id (its :class:`~calib_core.anatomy.SurfaceIndex` kept for
the next fit), the dashboard and the 3D scene draw it from :meth:`BoneModelService.mesh`.
"""

from __future__ import annotations

import io
import tempfile
import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np
from sqlalchemy import select

from app.db import BoneModelRow, Database
from app.db.models import MAX_ID, storable_text
from app.errors import NotFound
from calib_core.anatomy import SurfaceIndex, load_mesh, mesh_from_arrays
from calib_core.anatomy.mesh import MESH_SUFFIXES
from calib_core.errors import InputError

MAX_NAME = 255
INDEX_CACHE = 4  # surface indices kept (a k-d tree per model, ~0.05 s to build for 50 000 triangles)


def model_json(r: BoneModelRow) -> dict:
    return {
        "id": r.id,
        "name": r.name,
        "n_vertices": r.n_vertices,
        "n_faces": r.n_faces,
        "bounds_mm": r.bounds,
        "created_at": r.created_at.isoformat(),
        "operator": r.operator,
    }


def pack_mesh(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    """Lossless bytes of a mesh: ``.npz`` of float64 ``vertices`` (V, 3) and int64 ``faces`` (F, 3)."""
    buf = io.BytesIO()
    np.savez_compressed(buf, vertices=np.asarray(vertices, np.float64), faces=np.asarray(faces, np.int64))
    return buf.getvalue()


def unpack_mesh(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return z["vertices"], z["faces"]


def read_mesh_bytes(data: bytes, filename: str):
    """A validated ``trimesh.Trimesh`` from a file's bytes; ``filename``'s extension says the format."""
    name = Path(filename).name
    suffix = Path(name).suffix.lower()
    if not name or len(name) > MAX_NAME or not storable_text(name):
        raise InputError(f"filename: give the file's name (1 to {MAX_NAME} characters, no NUL), e.g. femur.stl")
    if suffix not in MESH_SUFFIXES:
        raise InputError(f"{name}: unsupported mesh format {suffix or '(no suffix)'}; use .stl, .ply or .obj")
    if not data:
        raise InputError(f"{name}: the file is empty")
    with tempfile.TemporaryDirectory(prefix="hybridcal-mesh-") as tmp:
        path = Path(tmp) / f"upload{suffix}"
        path.write_bytes(data)
        try:
            return load_mesh(path)
        except InputError as exc:  # name the upload, not the temporary file
            raise InputError(str(exc).replace(str(path), name)) from None


class BoneModelService:
    """The bone models of one robot's procedures, in the database."""

    def __init__(self, db: Database, *, robot_id: str):
        self.db, self.robot_id = db, robot_id
        self._indices: OrderedDict[int, SurfaceIndex] = OrderedDict()
        self._lock = threading.Lock()

    def create(self, *, name: str, data: bytes, actor: str) -> dict:
        """Read an uploaded mesh file (``name`` gives its format) and store it. :class:`InputError`
        with the core's one line if it cannot be used (nothing stored)."""
        mesh = read_mesh_bytes(data, name)
        return self.store(Path(name).name, np.asarray(mesh.vertices), np.asarray(mesh.faces), actor=actor)

    def store(self, name: str, vertices: np.ndarray, faces: np.ndarray, *, actor: str, session=None) -> dict:
        """Store a validated mesh (V, 3) mm, (F, 3); in ``session`` (a caller's transaction) if given."""
        V, F = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
        row = BoneModelRow(
            robot_id=self.robot_id,
            name=name[:MAX_NAME],
            operator=actor,
            n_vertices=len(V),
            n_faces=len(F),
            bounds=[V.min(axis=0).tolist(), V.max(axis=0).tolist()],
            mesh=pack_mesh(V, F),
        )
        if session is not None:
            session.add(row)
            session.flush()
            return model_json(row)
        with self.db.session() as s:
            s.add(row)
            s.flush()
            return model_json(row)

    def _row(self, s, model_id: int) -> BoneModelRow:
        row = s.get(BoneModelRow, model_id) if 0 <= model_id < MAX_ID else None
        if row is None or row.robot_id != self.robot_id:
            raise NotFound(f"no bone model {model_id}")
        return row

    def list(self) -> list[dict]:
        with self.db.session() as s:
            rows = s.execute(
                select(
                    BoneModelRow.id,
                    BoneModelRow.name,
                    BoneModelRow.n_vertices,
                    BoneModelRow.n_faces,
                    BoneModelRow.bounds,
                    BoneModelRow.created_at,
                    BoneModelRow.operator,
                )  # not the meshes themselves
                .where(BoneModelRow.robot_id == self.robot_id)
                .order_by(BoneModelRow.id)
            ).all()
            return [model_json(r) for r in rows]

    def get(self, model_id: int) -> dict:
        with self.db.session() as s:
            return model_json(self._row(s, model_id))

    def mesh(self, model_id: int) -> tuple[np.ndarray, np.ndarray]:
        """The model's vertices (V, 3) float64 mm and faces (F, 3) int64, model frame, exactly as stored."""
        with self.db.session() as s:
            data = self._row(s, model_id).mesh
        return unpack_mesh(data)

    def mesh_json(self, model_id: int) -> dict:
        """``GET /models/{id}/mesh``: ``{"vertices": V×3, "faces": F×3}`` (what the dashboard draws)."""
        V, F = self.mesh(model_id)
        return {"vertices": V.tolist(), "faces": F.tolist()}

    def surface_index(self, model_id: int) -> SurfaceIndex:
        """The model's exact closest-point index (kept for the next registrations). :class:`NotFound`."""
        with self._lock:
            index = self._indices.get(model_id)
            if index is not None:
                self._indices.move_to_end(model_id)
                return index
        V, F = self.mesh(model_id)
        index = SurfaceIndex(mesh_from_arrays(V, F, where=f"bone model {model_id}"))
        with self._lock:
            self._indices[model_id] = index
            while len(self._indices) > INDEX_CACHE:
                self._indices.popitem(last=False)
        return index
