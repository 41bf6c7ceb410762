"""Forbidden regions: signed distances against independent references, risk, speed, active constraint.

References (none of them reuses the code under test):

- Box: the closest point by clamping in the box frame (outside), the nearest face (inside) — exact;
  cross-checked once against dense surface sampling.
- Capsule: the distance to the segment minimised over 200 001 samples of the segment parameter
  (error ≤ |ab| · 2.5e-6 mm, so tolerance 1e-3 mm for |ab| ≤ 100 mm), minus the radius.
- Sphere: dense Fibonacci samples of its surface (lower bound exact, upper bound the covering radius).
- Mesh: a cube is compared with the (verified) Box to 1e-9 mm; an icosphere (convex, 80 and 320
  faces) with dense barycentric samples of every triangle (covering radius < 0.12 mm) for the unsigned
  distance, the face planes for the sign (convex: inside iff behind every face plane) and for the
  exact inside distance; a non-convex union of two cubes with min of two Boxes.
- Every exact signed distance is 1-Lipschitz: |d(p) − d(q)| ≤ |p − q| (what clip_motion relies on).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from app.supervisor import Box, Capsule, Margins, Mesh, Sphere, clearance, clip_motion
from app.supervisor.regions import closest_points_on_triangles, icosphere
from calib_core.se3 import exp_se3, exp_so3

SETTINGS = settings(max_examples=60, deadline=None)
coord = st.floats(-60.0, 60.0, allow_nan=False)
point = st.tuples(coord, coord, coord).map(np.array)
small_vec = st.tuples(*[st.floats(-3.0, 3.0)] * 3).map(np.array)


def rotation(w) -> np.ndarray:
    return exp_so3(np.asarray(w, dtype=float))


# ------------------------------------------------------------------------------ references
def box_reference(box: Box, p: np.ndarray) -> float:
    local = box.rotation.T @ (p - box.centre)
    h = box.half_extents
    if np.all(np.abs(local) < h):
        return -float(np.min(h - np.abs(local)))  # nearest face, inside
    return float(np.linalg.norm(local - np.clip(local, -h, h)))


def capsule_reference(cap: Capsule, p: np.ndarray) -> float:
    t = np.linspace(0.0, 1.0, 200_001)[:, None]
    seg = cap.a + t * (cap.b - cap.a)
    return float(np.sqrt(np.min(np.sum((seg - p) ** 2, axis=1))) - cap.radius)


def fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5**0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)


def cube_mesh(centre, half, R=None, *, flip=False) -> Mesh:
    R = np.eye(3) if R is None else R
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = []
    for a, b, c, d in quads:
        faces += [(a, b, c), (a, c, d)]
    faces = np.array(faces)
    if flip:
        faces = faces[:, ::-1]
    verts = (v * np.asarray(half, dtype=float)) @ R.T + np.asarray(centre, dtype=float)
    return Mesh(verts, faces, "cube")


def mesh_samples(mesh: Mesh, n: int) -> np.ndarray:
    """Barycentric grid with n intervals on every triangle: (F · (n+1)(n+2)/2, 3)."""
    ij = np.array([(i, j) for i in range(n + 1) for j in range(n + 1 - i)], dtype=float) / n
    w = np.column_stack([1 - ij.sum(1), ij])  # (K, 3)
    tri = mesh.vertices[mesh.faces]  # (F, 3, 3)
    return np.einsum("kv,fvd->fkd", w, tri).reshape(-1, 3)


def face_planes(mesh: Mesh) -> tuple[np.ndarray, np.ndarray]:
    """Outward unit normals and offsets of a convex mesh's faces (outward: away from the centroid)."""
    tri = mesh.vertices[mesh.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1)[:, None]
    centroid = mesh.vertices.mean(axis=0)
    off = np.einsum("ij,ij->i", n, tri[:, 0])
    sign = np.sign(off - n @ centroid)
    return n * sign[:, None], off * sign


# ==================================================================================== sphere


@given(centre=point, radius=st.floats(1.0, 30.0), p=point)
@SETTINGS
def test_sphere_signed_distance_against_surface_samples(centre, radius, p):
    s = Sphere(centre, radius)
    d = s.distance(p)
    samples = centre + radius * fibonacci_sphere(20_000)
    ref = float(np.min(np.linalg.norm(samples - p, axis=1)))
    cover = radius * 0.03  # covering radius of 20 000 Fibonacci points is ≈ 0.014·r; 0.03·r is safe
    assert abs(d) <= ref + 1e-9  # the exact distance is never above a sampled one
    assert ref - abs(d) <= cover
    assert (d < 0) == (np.linalg.norm(p - centre) < radius)


def test_sphere_exact_values():
    s = Sphere(np.array([1.0, 2.0, 3.0]), 5.0)
    assert s.distance(np.array([1.0, 2.0, 3.0])) == -5.0
    assert s.distance(np.array([1.0, 2.0, 11.0])) == 3.0
    assert s.distance(np.array([4.0, 6.0, 3.0])) == 0.0


# ======================================================================================= box


@given(
    centre=point,
    half=st.tuples(*[st.floats(0.05, 25.0)] * 3).map(np.array),
    w=small_vec,
    p=point,
)
@SETTINGS
def test_box_signed_distance_against_clamping(centre, half, w, p):
    box = Box(centre, half, rotation(w))
    assert box.distance(p) == pytest.approx(box_reference(box, p), abs=1e-9)


def test_box_against_surface_samples_and_its_axes():
    R = rotation([0.3, -0.5, 0.8])
    box = Box(np.array([5.0, -3.0, 2.0]), np.array([10.0, 4.0, 1.0]), R)
    g = np.linspace(-1, 1, 81)
    U, V = np.meshgrid(g, g)
    faces = []
    for ax in range(3):
        for sgn in (-1.0, 1.0):
            pts = np.zeros((U.size, 3))
            others = [k for k in range(3) if k != ax]
            pts[:, ax] = sgn
            pts[:, others[0]], pts[:, others[1]] = U.ravel(), V.ravel()
            faces.append(pts * box.half_extents)
    samples = np.concatenate(faces) @ R.T + box.centre  # grid step ≤ 20/80 = 0.25 mm
    rng = np.random.default_rng(0)
    for p in rng.uniform(-30, 30, (40, 3)):
        d = box.distance(p)
        ref = float(np.min(np.linalg.norm(samples - p, axis=1)))
        assert abs(d) <= ref + 1e-9 and ref - abs(d) <= 0.25 * math.sqrt(2) / 2 + 1e-9
    # Along each own axis, from the centre outwards.
    for k in range(3):
        for s in (-1, 1):
            e = R[:, k] * s
            h = box.half_extents[k]
            assert box.distance(box.centre + e * (h + 2.0)) == pytest.approx(2.0)
            assert box.distance(box.centre + e * h * 0.5) == pytest.approx(-min(h * 0.5, *box.half_extents))


# =================================================================================== capsule


@given(a=point, ab=st.tuples(*[st.floats(-40.0, 40.0)] * 3).map(np.array), radius=st.floats(0.5, 15.0), p=point)
@SETTINGS
def test_capsule_signed_distance_against_a_sampled_segment(a, ab, radius, p):
    cap = Capsule(a, a + ab, radius)
    assert cap.distance(p) == pytest.approx(capsule_reference(cap, p), abs=1e-3)


def test_capsule_degenerate_segment_is_a_sphere():
    c = np.array([3.0, 4.0, 0.0])
    cap = Capsule(c, c.copy(), 2.0)
    assert cap.distance(np.zeros(3)) == pytest.approx(3.0)
    assert cap.distance(c) == pytest.approx(-2.0)


# ====================================================================================== mesh


@pytest.mark.parametrize("flip", [False, True])
def test_cube_mesh_equals_the_box(flip):
    R = rotation([0.2, 0.7, -0.4])
    centre, half = np.array([10.0, -5.0, 3.0]), np.array([8.0, 5.0, 3.0])
    mesh, box = cube_mesh(centre, half, R, flip=flip), Box(centre, half, R)
    rng = np.random.default_rng(1)
    pts = np.concatenate([rng.uniform(-25, 35, (300, 3)), centre + rng.uniform(-1, 1, (200, 3)) * half])
    for p in pts:
        assert mesh.distance(p) == pytest.approx(box.distance(p), abs=1e-9), p


@pytest.mark.parametrize("subdivisions", [1, 2])
def test_icosphere_against_brute_force_and_face_planes(subdivisions):
    centre, radius = np.array([5.0, -10.0, 20.0]), 20.0
    mesh = icosphere(centre, radius, subdivisions)
    assert len(mesh.faces) == 20 * 4**subdivisions
    # Edges ≤ 11.5 / 2^(s−1) mm, so 64 / 2^(s−1) intervals: grid step < 0.18 mm, covering radius < 0.12 mm.
    tree = cKDTree(mesh_samples(mesh, 64 // 2 ** (subdivisions - 1)))
    normals, offsets = face_planes(mesh)
    rng = np.random.default_rng(2)
    dirs = rng.normal(size=(150, 3))
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    # Radii from deep inside to well outside, many of them within a few mm of the surface.
    radii = np.concatenate([rng.uniform(0, 40, 75), radius + rng.uniform(-3, 3, 75)])
    for p in centre + dirs * radii[:, None]:
        d = mesh.distance(p)
        plane = normals @ p - offsets  # signed distances to the face planes
        inside = bool(np.all(plane < 0))
        assert (d < 0) == inside, (p, d)
        ref = float(tree.query(p)[0])
        assert abs(d) <= ref + 1e-9 and ref - abs(d) < 0.12, (p, d, ref)
        if inside:  # exact: the nearest point of a convex body's boundary from inside is on a face plane
            assert d == pytest.approx(float(np.max(plane)), abs=1e-9)


def test_mesh_sign_just_inside_and_outside_every_face():
    mesh = icosphere(np.zeros(3), 15.0, 1)
    normals, _ = face_planes(mesh)
    centres = mesh.vertices[mesh.faces].mean(axis=1)
    for c, n in zip(centres, normals, strict=True):
        assert mesh.distance(c + 0.01 * n) == pytest.approx(0.01, abs=1e-9)
        assert mesh.distance(c - 0.01 * n) == pytest.approx(-0.01, abs=1e-9)


def test_non_convex_mesh_union_of_two_cubes():
    a = cube_mesh([-15.0, 0.0, 0.0], [5.0, 5.0, 5.0])
    b = cube_mesh([15.0, 0.0, 0.0], [5.0, 5.0, 5.0], flip=True)  # orientations need not agree between parts
    union = Mesh(np.concatenate([a.vertices, b.vertices]), np.concatenate([a.faces, b.faces + 8]), "two")
    boxes = [Box(np.array([-15.0, 0, 0]), np.full(3, 5.0)), Box(np.array([15.0, 0, 0]), np.full(3, 5.0))]
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.uniform(-25, 25, (300, 3)), [[0.0, 0, 0], [-15, 0, 0], [15, 0, 0], [0, 4, 4]]])
    for p in pts:  # (0, 0, 0) is in the bounding box, outside both cubes
        assert union.distance(p) == pytest.approx(min(bx.distance(p) for bx in boxes), abs=1e-9), p


def test_winding_number_is_one_inside_zero_outside():
    mesh = icosphere(np.zeros(3), 10.0, 2)
    assert mesh.winding_number(np.zeros(3)) == pytest.approx(1.0, abs=1e-9)
    assert mesh.winding_number(np.array([9.0, 0, 0])) == pytest.approx(1.0, abs=1e-6)
    assert mesh.winding_number(np.array([11.0, 0, 0])) == pytest.approx(0.0, abs=1e-6)
    assert mesh.winding_number(np.array([30.0, 30, 30])) == pytest.approx(0.0, abs=1e-9)


# ================================================================================ Lipschitz

SHAPES = [
    Sphere(np.array([1.0, 2.0, 3.0]), 7.0),
    Box(np.array([-3.0, 1.0, 0.0]), np.array([6.0, 0.2, 9.0]), rotation([0.4, 0.1, -0.3])),
    Capsule(np.array([-10.0, 0.0, 0.0]), np.array([10.0, 5.0, 2.0]), 3.0),
    cube_mesh([0.0, 0.0, 0.0], [6.0, 3.0, 0.3], rotation([0.1, 0.2, 0.3])),
    icosphere(np.array([2.0, 0.0, -1.0]), 9.0, 1),
]


@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: type(s).__name__)
@given(p=st.tuples(*[st.floats(-20.0, 20.0)] * 3).map(np.array), dp=small_vec)
@SETTINGS
def test_signed_distance_is_1_lipschitz(shape, p, dp):
    assert abs(shape.distance(p + dp) - shape.distance(p)) <= np.linalg.norm(dp) + 1e-9


# ================================================================================ clearance

RANK = {"low": 0, "medium": 1, "high": 2}


def test_clearance_risk_levels_and_speed_limit_are_monotone_in_distance():
    m = Margins(enter_mm=20.0, exit_mm=10.0, max_speed_mm_s=50.0)
    sphere = Sphere(np.zeros(3), 10.0)
    last_rank, last_speed = 3, -1.0
    for d in np.linspace(-9.0, 80.0, 891):  # from 1 mm off the centre, in 0.1 mm steps
        c = clearance([sphere], [10.0 + d, 0, 0], m)
        assert c.distance_mm == pytest.approx(d, abs=1e-9)
        if min(abs(d - 10.0), abs(d - 20.0)) > 1e-6:  # exactly on a margin is tested below
            assert c.risk == ("low" if d > 20.0 else "medium" if d > 10.0 else "high"), d
        assert RANK[c.risk] <= last_rank and c.speed_limit_mm_s >= last_speed - 1e-12
        last_rank, last_speed = RANK[c.risk], c.speed_limit_mm_s
        assert 0.0 <= c.speed_limit_mm_s <= 50.0
        if d <= 10.0:
            assert c.speed_limit_mm_s == 0.0
        if d >= 40.0:
            assert c.speed_limit_mm_s == 50.0
    # Linear between the exit margin (0) and twice the enter margin (full speed).
    assert clearance([sphere], [10.0 + 25.0, 0, 0], m).speed_limit_mm_s == pytest.approx(25.0)


@pytest.mark.parametrize(("d", "risk"), [(25.0, "low"), (20.0, "low"), (19.99, "medium"), (10.0, "medium")])
def test_clearance_margins_are_inclusive_on_the_safe_side(d, risk):
    c = clearance([Sphere(np.zeros(3), 10.0)], [10.0 + d, 0, 0], Margins(20.0, 10.0))
    assert c.risk == risk


def test_clearance_picks_the_nearest_region_by_name():
    regions = [
        Sphere(np.array([100.0, 0, 0]), 10.0, "far"),
        Box(np.array([0.0, 30.0, 0]), np.full(3, 5.0), name="box"),
        Capsule(np.array([0.0, 0, 50]), np.array([0.0, 0, 60]), 2.0, "cap"),
    ]
    c = clearance(regions, [0.0, 0, 0], Margins())
    assert (c.nearest, c.distance_mm) == ("box", pytest.approx(25.0))
    empty = clearance([], [0.0, 0, 0], Margins())
    assert empty.distance_mm == math.inf and empty.nearest is None and empty.risk == "low"


@pytest.mark.parametrize(("enter", "exit_"), [(10.0, 10.0), (10.0, 20.0), (10.0, -1.0)])
def test_margins_need_a_hysteresis_gap(enter, exit_):
    with pytest.raises(ValueError, match="exit < enter"):
        Margins(enter_mm=enter, exit_mm=exit_)


# ============================================================================= nearest points
NEAREST_REGIONS = [
    Sphere(np.array([10.0, -20.0, 900.0]), 40.0, "sphere"),
    Box(
        np.array([0.0, 50.0, 950.0]),
        np.array([30.0, 10.0, 20.0]),
        exp_se3(np.r_[0, 0, 0, 0.3, -0.5, 0.9])[:3, :3],
        "box",
    ),
    Capsule(np.array([-40.0, 0.0, 900.0]), np.array([40.0, 30.0, 1000.0]), 15.0, "capsule"),
    icosphere(np.array([0.0, 0.0, 1000.0]), 50.0, 2, "ico320"),
    cube_mesh([5.0, 5.0, 950.0], 25.0),
]
TOL_NEAREST_MM = 1e-9  # the same quantity two ways in float64 on values of ~1000 mm


@pytest.mark.parametrize("region", NEAREST_REGIONS, ids=lambda r: r.name)
def test_nearest_point_is_at_the_regions_distance_and_on_its_surface(region):
    rng = np.random.default_rng(3)
    if isinstance(region, Mesh):
        centre = region.vertices.mean(axis=0)
    elif isinstance(region, Capsule):
        centre = 0.5 * (region.a + region.b)
    else:
        centre = region.centre
    # Points near and far, inside and outside the region.
    points = centre + rng.normal(0, 1, (200, 3)) * rng.choice([5.0, 20.0, 60.0, 200.0], (200, 1))
    inside = 0
    for p in points:
        d = region.distance(p)
        inside += d < 0
        q = region.nearest_point(p)
        assert np.linalg.norm(p - q) == pytest.approx(abs(d), abs=TOL_NEAREST_MM)
        assert region.distance(q) == pytest.approx(0.0, abs=TOL_NEAREST_MM)
    assert 10 < inside < 190, "the sample covers both sides of the surface"


def test_nearest_point_at_a_degenerate_spot_is_still_on_the_surface():
    s = NEAREST_REGIONS[0]
    assert s.distance(s.nearest_point(s.centre)) == pytest.approx(0.0, abs=TOL_NEAREST_MM)
    c = NEAREST_REGIONS[2]
    assert c.distance(c.nearest_point(0.5 * (c.a + c.b))) == pytest.approx(0.0, abs=TOL_NEAREST_MM)


def test_closest_points_on_triangles_agree_with_trimesh():
    """Ericson's closest points against an independent implementation (trimesh's)."""
    import trimesh

    rng = np.random.default_rng(4)
    tri = rng.normal(0, 30, (500, 3, 3))
    for p in rng.normal(0, 40, (20, 3)):
        reference = trimesh.triangles.closest_point(tri, np.tile(p, (len(tri), 1)))
        np.testing.assert_allclose(closest_points_on_triangles(p, tri), reference, rtol=0, atol=1e-9)


# ============================================================================= clip_motion

TOL = 0.01  # clip_motion's default: it stops once the remaining room is under 0.01 mm


def path_min_distance(regions, start, end, n=20_001) -> float:
    s = np.linspace(0.0, 1.0, n)[:, None]
    pts = np.asarray(start) + s * (np.asarray(end) - np.asarray(start))
    return min(min(r.distance(p) for r in regions) for p in pts)


def test_motion_toward_a_sphere_stops_at_the_margin():
    sphere = Sphere(np.zeros(3), 10.0)
    out = clip_motion([sphere], [60.0, 0, 0], [0.0, 0, 0], 5.0)
    assert out[1] == 0.0 and out[2] == 0.0
    assert 5.0 <= sphere.distance(out) <= 5.0 + TOL + 1e-9


def test_oblique_motion_stops_at_the_margin():
    sphere = Sphere(np.zeros(3), 10.0)
    start, end = np.array([60.0, 8.0, 0.0]), np.array([-60.0, 8.0, 0.0])
    out = clip_motion([sphere], start, end, 5.0)
    assert 5.0 <= sphere.distance(out) <= 5.0 + TOL + 1e-9
    assert np.allclose(out[1:], start[1:]) and out[0] > 0  # on the segment, on the near side
    assert path_min_distance([sphere], start, out) >= 5.0 - 1e-9


def test_motion_away_or_past_is_not_clipped():
    sphere = Sphere(np.zeros(3), 10.0)
    end = np.array([60.0, 0, 0])
    assert np.array_equal(clip_motion([sphere], [16.0, 0, 0], end, 5.0), end)  # away
    end = np.array([-60.0, 30.0, 0])
    assert np.array_equal(clip_motion([sphere], [60.0, 30.0, 0], end, 5.0), end)  # past, 20 mm off
    assert np.array_equal(clip_motion([], [0.0, 0, 0], end, 5.0), end)


@pytest.mark.parametrize("margin", [0.0, 2.0])
@pytest.mark.parametrize("half_thickness", [0.05, 0.5])
def test_no_tunnelling_through_a_thin_box(margin, half_thickness):
    wall = Box(np.zeros(3), np.array([half_thickness, 40.0, 40.0]))
    out = clip_motion([wall], [-30.0, 1.0, 2.0], [30.0, 1.0, 2.0], margin)
    assert out[0] <= -half_thickness  # still on the near side (touching it with margin 0)
    assert margin - 1e-9 <= wall.distance(out) <= margin + TOL + 1e-9


def test_no_tunnelling_through_a_thin_mesh():
    slab = cube_mesh([0.0, 0.0, 0.0], [0.1, 30.0, 30.0])
    out = clip_motion([slab], [-20.0, 3.0, -4.0], [20.0, 3.0, -4.0], 1.0)
    assert out[0] < -0.1 and 1.0 - 1e-9 <= slab.distance(out) <= 1.0 + TOL + 1e-9


@given(
    start=st.tuples(*[st.floats(-50.0, 50.0)] * 3).map(np.array),
    end=st.tuples(*[st.floats(-50.0, 50.0)] * 3).map(np.array),
    margin=st.floats(0.0, 8.0),
)
@settings(max_examples=150, deadline=None)
# Found in CI: a start exactly on the margin heading straight away was held where it was (a tool
# resting against a region could not leave it).
@example(start=np.array([12.0, 0.0, 0.0]), end=np.array([13.0, 0.0, 0.0]), margin=0.0)
# Found in CI: a segment that only grazes the margin (tangent at its end) is stopped where its
# distance comes within the tolerance of the margin, short of the end: within the contract below.
@example(start=np.array([0.0, 1.0, 12.0]), end=np.array([0.0, 0.0, 12.0]), margin=0.0)
def test_clipped_motion_never_comes_closer_than_the_margin(start, end, margin):
    """Against a sphere, where the first contact along the segment is known in closed form.

    The contract, to the tolerance: the clipped point lies on the segment, never past its first
    crossing into the margin; it is the end, or a point within ``TOL`` of the margin from which the
    command heads closer (stopping there is the clip; stopping anywhere else would freeze the tool)."""
    sphere = Sphere(np.zeros(3), 12.0)
    if sphere.distance(start) < margin:
        return  # the start-inside-margin case is tested on its own
    out = clip_motion([sphere], start, end, margin)
    seg = end - start
    length = float(np.linalg.norm(seg))
    if length == 0:
        assert np.array_equal(out, end)
        return
    u = seg / length
    s_out = float(np.dot(out - start, u))
    assert np.allclose(out, start + s_out * u, atol=1e-9) and -1e-9 <= s_out <= length + 1e-9
    # First s with |start + s u| = r + margin (if any, within the segment).
    b, c = float(np.dot(start, u)), float(np.dot(start, start)) - (12.0 + margin) ** 2
    disc = b * b - c
    s_hit = -b - math.sqrt(disc) if disc > 0 else math.inf
    if 0 <= s_hit <= length:
        assert s_out <= s_hit + 1e-9  # never past the boundary
    if np.array_equal(out, end):
        return
    assert margin - 1e-9 <= sphere.distance(out) <= margin + TOL + 1e-6  # stopped at the margin ...
    assert np.dot(out, u) < 0  # ... where the command heads closer (d/ds |p| = p·u / |p|)


@pytest.mark.parametrize("offset", [0.0, 0.4 * TOL, -0.4 * TOL])
def test_a_tool_resting_on_the_margin_may_leave_it_but_not_come_closer(offset):
    """Teleoperation holds the tool at the margin; from there (exactly on it, or within the
    tolerance either side) a command away or along the boundary is kept, one inward is held."""
    sphere, margin = Sphere(np.zeros(3), 12.0), 5.0
    start = np.array([12.0 + margin + offset, 0.0, 0.0])
    away, along = start + [10.0, 0, 0], start + [0, 3.0, 0]
    assert np.array_equal(clip_motion([sphere], start, away, margin), away)
    assert np.array_equal(clip_motion([sphere], start, along, margin), along)
    assert np.array_equal(clip_motion([sphere], start, start - [4.0, 0, 0], margin), start)


@pytest.mark.parametrize("region", ["thin_box", "sphere"])
def test_a_start_inside_the_margin_cannot_move_through_the_region(region):
    """Tele-surgical: the tool is already within the margin (allowed there) and the command goes
    *through* the region to a point on the far side that happens to be a little farther away.
    clip_motion's own contract: "a start already inside the margin may only move away". The path
    taken must neither enter the region nor come closer than it started."""
    if region == "thin_box":
        shape = Box(np.zeros(3), np.array([0.5, 50.0, 50.0]))  # a 1 mm wall (a vessel wall, a nerve sheet)
        start, end = np.array([-5.5, 0.0, 0.0]), np.array([9.0, 0.0, 0.0])  # 5 mm before, 8.5 mm beyond
    else:
        shape = Sphere(np.zeros(3), 20.0)
        start, end = np.array([25.0, 0.0, 0.0]), np.array([-26.0, 0.0, 0.0])  # 5 mm, then 6 mm
    margin = 10.0
    d0 = shape.distance(start)
    assert 0 < d0 < margin and shape.distance(end) > d0
    out = clip_motion([shape], start, end, margin)
    assert path_min_distance([shape], start, out) >= 0.0, f"the motion to {out} passes through the region"
    assert path_min_distance([shape], start, out) >= d0 - TOL - 1e-9


def test_a_start_inside_the_margin_may_move_straight_away():
    sphere = Sphere(np.zeros(3), 20.0)
    start = np.array([25.0, 0.0, 0.0])
    assert np.array_equal(clip_motion([sphere], start, [40.0, 0, 0], 10.0), [40.0, 0, 0])
    assert np.array_equal(clip_motion([sphere], start, [22.0, 0, 0], 10.0), start)  # closer: held
