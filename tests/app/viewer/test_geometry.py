"""The viewer's pure geometry: what it draws agrees with the kinematics and the regions it shows.

Tolerances: 1e-9 mm where the same quantity is computed two ways in float64 on values of ~1000 mm
(rounding is ~1e-13 relative); the drawing is then sent as float32 (~0.1 µm at 1.2 m), checked in
the scene tests.
"""

from __future__ import annotations

import numpy as np
import pytest

from app.supervisor.regions import Capsule, Mesh
from app.viewer.geometry import (
    MM,
    RESIDUAL_STOPS,
    arm_points,
    capsule_mesh,
    initial_view,
    mode_html,
    polyline_segments,
    region_drawing,
    residual_colors,
    residual_segments,
    residual_stats,
    triglide_drawing,
)
from calib_core.simulate import SimulationConfig

from ..supervisor.test_regions import NEAREST_REGIONS

TOL_MM = 1e-9


def _slider_values(robot, n: int, seed: int = 0) -> np.ndarray:
    """``n`` slider triples on the stroke where the triglide assembles."""
    lo, hi = robot.parallel.stroke
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        p = rng.uniform(lo, hi, 3)
        try:
            robot.parallel.platform_position(p)
        except Exception:
            continue
        out.append(p)
    return np.array(out)


# ------------------------------------------------------------------------------ triglide
def test_triglide_drawing_agrees_with_the_triglide_kinematics(robot):
    tri = robot.parallel
    for p in _slider_values(robot, 20):
        d = triglide_drawing(tri, p)
        np.testing.assert_allclose(d.platform_origin, tri.platform_position(p), atol=TOL_MM)
        # Every limb has its length: slider to platform joint closes the chain.
        np.testing.assert_allclose(np.linalg.norm(d.limbs[:, 1] - d.limbs[:, 0], axis=1), tri.limb_lengths, atol=1e-9)
        np.testing.assert_allclose(d.limbs[:, 0], d.sliders, atol=0)
        np.testing.assert_allclose(d.limbs[:, 1], d.platform_joints, atol=0)
        np.testing.assert_allclose(d.platform_joints_local, tri.platform_joints, atol=TOL_MM)
        # Each slider is p_i along its rail, and the rail spans the stroke.
        along = np.einsum("ij,ij->i", d.sliders - tri.rail_origins, tri.rail_directions)
        np.testing.assert_allclose(along, p, atol=TOL_MM)
        np.testing.assert_allclose(np.cross(d.sliders - tri.rail_origins, tri.rail_directions), 0, atol=TOL_MM)
        lo, hi = tri.stroke
        np.testing.assert_allclose(d.rails[:, 0], tri.rail_origins + lo * tri.rail_directions, atol=TOL_MM)
        np.testing.assert_allclose(d.rails[:, 1], tri.rail_origins + hi * tri.rail_directions, atol=TOL_MM)
        np.testing.assert_allclose(d.base, tri.rail_origins, atol=0)


def test_triglide_drawing_placed_by_the_hybrid_kinematics_lands_on_the_platform(robot):
    """Drawn in the parallel base frame and placed at T_a F_serial(q) T_b (as the scene does),
    the platform origin is where the hybrid forward kinematics puts it."""
    cfg = SimulationConfig()
    rng = np.random.default_rng(1)
    lim = robot.serial.limits
    for p in _slider_values(robot, 5, seed=2):
        q = rng.uniform(lim[:, 0], lim[:, 1])
        T_pb = robot.parallel_base_to_camera(q, cfg.T_a, cfg.T_b)
        d = triglide_drawing(robot.parallel, p)
        platform = T_pb[:3, :3] @ d.platform_origin + T_pb[:3, 3]
        np.testing.assert_allclose(platform, robot.forward(q, p, cfg.T_a, cfg.T_b)[:3, 3], atol=1e-9)


def test_triglide_drawing_refuses_an_unreachable_configuration(robot):
    lo, hi = robot.parallel.stroke
    with pytest.raises(Exception, match="stroke"):
        triglide_drawing(robot.parallel, np.array([hi + 10.0, lo, lo]))


# ----------------------------------------------------------------------------------- arm
def test_arm_points_are_the_joint_points_then_the_parallel_base(robot):
    cfg = SimulationConfig()
    q = np.array([0.3, 0.5, -0.7, 0.2, 1.0])
    pts = arm_points(robot.serial, q, cfg.T_b)
    assert pts.shape == (robot.serial.dof + 3, 3)
    np.testing.assert_allclose(pts[:-1], robot.serial.joint_points(q), atol=0)
    # Placed by T_a it ends at the parallel base in the camera frame.
    end = cfg.T_a[:3, :3] @ pts[-1] + cfg.T_a[:3, 3]
    np.testing.assert_allclose(end, robot.parallel_base_to_camera(q, cfg.T_a, cfg.T_b)[:3, 3], atol=1e-9)
    segs = polyline_segments(pts)
    assert segs.shape == (len(pts) - 1, 2, 3)
    np.testing.assert_array_equal(segs[1:, 0], segs[:-1, 1])  # one connected polyline


# ----------------------------------------------------------------------------- residuals
def test_residual_colours_are_monotone_in_the_magnitude():
    top = 0.5
    mags = np.linspace(0.0, 3 * top, 301)
    c = residual_colors(mags, top).astype(int)
    assert c.shape == (301, 3) and residual_colors(mags, top).dtype == np.uint8
    assert np.all(np.diff(c[:, 0]) >= 0), "red never falls"
    assert np.all(np.diff(c[:, 1]) <= 0), "green never rises"
    assert np.any(np.diff(c[:, 0]) > 0) and np.any(np.diff(c[:, 1]) < 0)
    green, amber, red = RESIDUAL_STOPS
    np.testing.assert_array_equal(
        residual_colors(np.array([0.0, top / 2, top, 10 * top]), top), [green, amber, red, red]
    )
    # The scale moves the map: the same magnitude is greener on a wider scale.
    assert residual_colors(np.array([0.3]), 1.0)[0, 1] > residual_colors(np.array([0.3]), 0.4)[0, 1]


def test_residual_segments_and_stats():
    m = np.array([[0.0, 0.0, 1000.0], [10.0, 0.0, 1000.0]])
    r = np.array([[0.3, 0.4, 0.0], [0.0, 0.0, -0.1]])
    segs = residual_segments(m, m + r, 100.0)
    np.testing.assert_allclose(segs[:, 0], m)
    np.testing.assert_allclose(segs[:, 1] - segs[:, 0], 100.0 * r, atol=1e-9)
    rms, worst = residual_stats(m, m + r)
    assert rms == pytest.approx(np.sqrt((0.25 + 0.01) / 2), abs=1e-12)
    assert worst == pytest.approx(0.5, abs=1e-12)


# ------------------------------------------------------------------------------- regions
def test_capsule_mesh_is_the_capsules_closed_outward_surface():
    for a, b in ((np.array([0.0, 0, 900]), np.array([30.0, 10, 960])), (np.array([5.0, 5, 5]),) * 2):
        cap = Capsule(a, b, 12.0)
        verts, faces = capsule_mesh(a, b, 12.0)
        assert max(abs(cap.distance(v)) for v in verts) < 1e-9
        mesh = Mesh(verts, faces)
        mid = 0.5 * (a + b)
        assert mesh.winding_number(mid) == pytest.approx(1.0, abs=1e-9), "closed: inside counts once"
        assert mesh.winding_number(mid + np.array([50.0, 0, 0])) == pytest.approx(0.0, abs=1e-9)
        tri = verts[faces]
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        area = np.linalg.norm(normal, axis=1)
        outward = np.einsum("ij,ij->i", normal, tri.mean(axis=1) - mid)
        assert np.all(outward[area > 1e-9] > 0), "faces point outward (a = b leaves zero-area ones at the equator)"


def test_region_drawings_are_in_metres_and_translucent():
    for region in NEAREST_REGIONS:  # one of each kind (the regions' own tests)
        kind, kw = region_drawing(region)
        assert kw["opacity"] == pytest.approx(0.3)
        if kind == "icosphere":
            assert kw["radius"] == pytest.approx(region.radius * MM)
            np.testing.assert_allclose(kw["position"], region.centre * MM)
        elif kind == "box":
            np.testing.assert_allclose(kw["dimensions"], 2 * region.half_extents * MM)
            w, x, y, z = kw["wxyz"]  # the quaternion's rotation is the box's
            R = np.array(
                [
                    [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                    [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                    [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
                ]
            )
            np.testing.assert_allclose(R, region.rotation, atol=1e-12)
        else:
            assert kind == "mesh_simple" and np.max(np.abs(kw["vertices"])) < 2.0  # metres, not mm
    with pytest.raises(TypeError, match="cannot draw"):
        region_drawing(object())


# --------------------------------------------------------------------------------- views
def test_initial_view_sees_every_point():
    rng = np.random.default_rng(5)
    up = np.array([0.0, 0.0, 1.0])
    fov = np.deg2rad(75.0)
    for _ in range(10):
        pts = rng.normal(0, 0.3, (30, 3)) + rng.normal(0, 1, 3)
        position, look_at = initial_view(pts, up, fov)
        axis = (look_at - position) / np.linalg.norm(look_at - position)
        rays = (pts - position) / np.linalg.norm(pts - position, axis=1)[:, None]
        assert np.all(np.degrees(np.arccos(np.clip(rays @ axis, -1, 1))) < np.degrees(fov / 2))
        assert np.dot(position - look_at, up) > 0, "from above the horizon"


def test_mode_html_escapes_the_reason():
    out = mode_html("fault", "e-stop <script>alert(1)</script>")
    assert "Mode: fault" in out and "<script>" not in out and "&lt;script&gt;" in out
