"""Mesh files through trimesh: STL (binary, ASCII), PLY, OBJ round trips; unreadable ones refused."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from calib_core.anatomy.mesh import SurfaceIndex, load_mesh, mesh_from_arrays
from calib_core.errors import InputError


@pytest.fixture(scope="module")
def small_mesh():
    return trimesh.creation.icosphere(subdivisions=2, radius=25.0)


@pytest.mark.parametrize(
    ("name", "kwargs"), [("b.stl", {}), ("a.stl", {"file_type": "stl_ascii"}), ("m.ply", {}), ("m.obj", {})]
)
def test_round_trip(tmp_path, small_mesh, name, kwargs):
    path = tmp_path / name
    small_mesh.export(path, **kwargs)
    if "file_type" in kwargs:
        assert path.read_bytes().startswith(b"solid")  # really ASCII
    loaded = load_mesh(path)
    assert len(loaded.faces) == len(small_mesh.faces)
    # Same surface: every vertex of one lies on the other (float32 in STL: ~1e-5 mm).
    _, d, _ = SurfaceIndex(loaded).closest(small_mesh.vertices)
    assert d.max() < 1e-4


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("empty.stl", b"", "cannot read|empty"),
        ("junk.ply", b"this is not a mesh at all", "cannot read|empty|no triangle"),
        ("none.obj", b"# nothing here\n", "cannot read|empty|no triangle"),
        ("bone.vtk", b"x", "unsupported mesh format"),
        ("nan.obj", b"v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n", "not finite|cannot read"),
    ],
)
def test_unreadable_meshes_are_one_line(tmp_path, name, content, message):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(InputError, match=message) as info:
        load_mesh(path)
    assert "\n" not in str(info.value)


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        load_mesh(tmp_path / "absent.stl")


def test_mesh_from_arrays_validates():
    V = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]
    assert len(mesh_from_arrays(V, [[0, 1, 2]]).faces) == 1
    with pytest.raises(InputError, match="does not exist"):
        mesh_from_arrays(V, [[0, 1, 3]])
    with pytest.raises(InputError, match="degenerate"):
        mesh_from_arrays(V, [[0, 1, 1]])


def test_closest_points_are_exact(small_mesh):
    from trimesh.triangles import closest_point

    rng = np.random.default_rng(0)
    P = rng.normal(size=(60, 3)) * 30.0
    index = SurfaceIndex(small_mesh, k=2)  # few candidates: the exactness bound has to widen the search
    c, d, _ = index.closest(P)
    tris = small_mesh.triangles
    brute = np.array(
        [np.linalg.norm(closest_point(tris, np.repeat(p[None], len(tris), 0)) - p, axis=1).min() for p in P]
    )
    np.testing.assert_allclose(d, brute, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(c - P, axis=1), d, atol=1e-9)
