"""What the 3D scene draws, computed: pure geometry, unit-tested, no viser.

Millimetres in, millimetres out (the scene scales by :data:`MM` when it draws): the arm as a
polyline from the POE model, the triglide from its own kinematics, residual colours and
segments, capsule meshes and region drawings (the regions' geometry itself — distances, nearest
points — is :mod:`app.supervisor.regions`'), the initial camera, the panel's mode line.
"""

from __future__ import annotations

import html
from dataclasses import dataclass

import numpy as np

from app.supervisor.regions import Box, Capsule, Mesh, Region, Sphere, perpendicular
from calib_core.serial import SerialArm
from calib_core.triglide import Triglide

MM = 1e-3
"""Scene units per millimetre (the scene is in metres)."""

Array = np.ndarray
RGB = tuple[int, int, int]

# Residual colour map: green (0) → amber (scale_max / 2) → red (≥ scale_max). Red never falls and
# green never rises along it, so the colour is monotone in the magnitude.
RESIDUAL_STOPS: tuple[RGB, RGB, RGB] = ((0, 200, 0), (255, 191, 0), (255, 0, 0))
RISK_COLORS: dict[str | None, RGB] = {"low": (40, 180, 70), "medium": (255, 176, 0), "high": (225, 30, 30)}
NO_RISK_COLOR: RGB = (150, 150, 150)  # no tracked tool or no verdict yet
MODE_COLORS: dict[str, RGB] = {
    "standby": (120, 125, 135),
    "calibrating": (30, 120, 215),
    "active": (45, 160, 70),
    "tele_surgical": (125, 75, 230),
    "fault": (225, 30, 30),
}
REGION_COLOR: RGB = (235, 80, 60)
REGION_OPACITY = 0.3


def _unit_or(v: Array, fallback: Array) -> Array:
    n = np.linalg.norm(v)
    return v / n if n > 1e-12 else fallback


def wxyz(R: Array) -> Array:
    """Unit quaternion ``(w, x, y, z)`` (4,) of a rotation matrix (3, 3), as viser takes it."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


def arm_points(serial: SerialArm, q: Array, T_b: Array) -> Array:
    """The arm as a polyline ``(n + 3, 3)``, mm, serial base frame: the base origin, each joint's
    axis point, the flange origin (:meth:`SerialArm.joint_points`), then the parallel base origin
    (``F_serial(q) · T_b``), so the drawn arm ends where the triglide starts."""
    parallel_base = (serial.forward_kinematics(q) @ T_b)[:3, 3]
    return np.vstack([serial.joint_points(q), parallel_base])


def polyline_segments(points: Array) -> Array:
    """Consecutive points ``(K, 3)`` as line segments ``(K − 1, 2, 3)`` (viser's layout)."""
    return np.stack([points[:-1], points[1:]], axis=1)


@dataclass(frozen=True)
class TriglideDrawing:
    """What the scene draws of the triglide at slider values ``p``; mm, parallel base frame."""

    base: Array  # (3, 3) the rail origins: corners of the base plate
    rails: Array  # (3, 2, 3) each rail over the stroke, origin + stroke · direction
    sliders: Array  # (3, 3) s_i = origin_i + p_i · direction_i
    platform_origin: Array  # (3,) P = F_parallel(p) (the platform only translates)
    platform_joints: Array  # (3, 3) P + b_i, the limbs' platform ends
    limbs: Array  # (3, 2, 3) slider → platform joint; |limb_i| = L_i

    @property
    def platform_joints_local(self) -> Array:
        """The platform joints ``b_i`` (3, 3) in the platform frame (the platform triangle's corners)."""
        return self.platform_joints - self.platform_origin


def triglide_drawing(tri: Triglide, p: Array) -> TriglideDrawing:
    """The triglide's drawing at slider values ``p`` (3,) mm, from its own kinematics
    (:meth:`Triglide.platform_position`; raises its :class:`ReachError` where it cannot assemble)."""
    p = np.asarray(p, dtype=float)
    P = tri.platform_position(p)
    sliders = tri.rail_origins + p[:, None] * tri.rail_directions
    joints = P + tri.platform_joints
    lo, hi = tri.stroke
    rails = np.stack([tri.rail_origins + lo * tri.rail_directions, tri.rail_origins + hi * tri.rail_directions], axis=1)
    return TriglideDrawing(
        base=tri.rail_origins.copy(),
        rails=rails,
        sliders=sliders,
        platform_origin=P,
        platform_joints=joints,
        limbs=np.stack([sliders, joints], axis=1),
    )


def residual_colors(magnitude_mm: Array, scale_max_mm: float) -> Array:
    """Colours ``(N, 3)`` uint8 of residual magnitudes ``(N,)`` mm: green at 0, amber at half of
    ``scale_max_mm``, red at and beyond it (linear between the stops)."""
    t = np.clip(np.asarray(magnitude_mm, dtype=float) / max(float(scale_max_mm), 1e-12), 0.0, 1.0)
    stops = np.array(RESIDUAL_STOPS, dtype=float)
    out = np.empty(t.shape + (3,))
    for ch in range(3):
        out[..., ch] = np.interp(t, (0.0, 0.5, 1.0), stops[:, ch])
    return np.round(out).astype(np.uint8)


def residual_segments(measured_mm: Array, predicted_mm: Array, magnification: float) -> Array:
    """Residual vectors ``(N, 2, 3)`` mm: from each measured corner toward its predicted one,
    ``magnification`` times as long (sub-millimetre residuals are invisible at scale 1)."""
    return np.stack([measured_mm, measured_mm + magnification * (predicted_mm - measured_mm)], axis=1)


def residual_stats(measured_mm: Array, predicted_mm: Array) -> tuple[float, float]:
    """RMS and max of the corner residuals ``|predicted − measured|`` (mm)."""
    r = np.linalg.norm(predicted_mm - measured_mm, axis=1)
    return float(np.sqrt(np.mean(r**2))), float(r.max())


def capsule_mesh(a: Array, b: Array, radius: float, *, segments: int = 24, rings: int = 6) -> tuple[Array, Array]:
    """A closed triangle mesh of the capsule around segment ``a``–``b`` (3,) mm: vertices (V, 3)
    on its surface, outward faces (F, 3). Two hemispheres of ``rings`` latitude steps each and the
    cylinder between them, ``segments`` around."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    w = _unit_or(b - a, np.array([0.0, 0.0, 1.0]))
    u = perpendicular(w)
    v = np.cross(w, u)
    theta = 2 * np.pi * np.arange(segments) / segments
    around = np.cos(theta)[:, None] * u + np.sin(theta)[:, None] * v  # (segments, 3)
    # Latitude rings from the bottom pole up: the lower hemisphere about a, the upper about b.
    lat = np.linspace(-np.pi / 2, 0.0, rings + 1)[1:]
    ring_list = [a + radius * (np.cos(phi) * around + np.sin(phi) * w) for phi in lat]
    ring_list += [b + radius * (np.cos(phi) * around - np.sin(phi) * w) for phi in lat[::-1]]
    rings_arr = np.stack(ring_list)  # (2 rings, segments, 3); a sphere (a = b) repeats its equator, harmless
    n_rings = len(rings_arr)
    verts = np.vstack([a - radius * w, rings_arr.reshape(-1, 3), b + radius * w])
    top = len(verts) - 1
    ring = lambda i: 1 + i * segments + np.arange(segments)  # noqa: E731 - vertex indices of ring i
    nxt = lambda idx: np.roll(idx, -1)  # noqa: E731
    faces = [np.stack([np.zeros(segments, int), nxt(ring(0)), ring(0)], axis=1)]  # bottom fan
    for i in range(n_rings - 1):
        lo, hi = ring(i), ring(i + 1)
        faces += [np.stack([lo, nxt(lo), nxt(hi)], axis=1), np.stack([lo, nxt(hi), hi], axis=1)]
    last = ring(n_rings - 1)
    faces.append(np.stack([last, nxt(last), np.full(segments, top)], axis=1))  # top fan
    return verts, np.vstack(faces)


def initial_view(points_m: Array, up: Array, fov_rad: float, *, elevation_rad: float = 0.35) -> tuple[Array, Array]:
    """A camera ``(position, look_at)`` (3,) each, scene units, that sees every point of
    ``points_m`` (N, 3): looking at their bounding box's centre from the side (perpendicular to
    ``up``, raised by ``elevation_rad``), far enough that their bounding sphere fits ``fov_rad``."""
    up = _unit_or(np.asarray(up, dtype=float), np.array([0.0, 0.0, 1.0]))
    centre = 0.5 * (points_m.min(axis=0) + points_m.max(axis=0))
    radius = max(float(np.linalg.norm(points_m - centre, axis=1).max()), 0.1)
    side = perpendicular(up)
    side = _unit_or(side + np.cross(up, side), side)  # 45° between two horizontal directions
    direction = np.cos(elevation_rad) * side + np.sin(elevation_rad) * up
    distance = 1.15 * radius / np.sin(fov_rad / 2)  # the bounding sphere inside the cone, with a margin
    return centre + distance * direction, centre


def region_drawing(region: Region) -> tuple[str, dict]:
    """How the scene draws a region: the viser ``add_<kind>`` and its keyword arguments (metres,
    camera frame), translucent. Raises TypeError for a shape it does not know."""
    style = {"color": REGION_COLOR, "opacity": REGION_OPACITY}
    if isinstance(region, Sphere):
        return "icosphere", {"radius": region.radius * MM, "position": region.centre * MM, "subdivisions": 3, **style}
    if isinstance(region, Box):
        R = np.asarray(region.rotation, dtype=float)
        if np.linalg.det(R) < 0:  # a reflection: flipping one box axis gives the same box
            R = R @ np.diag([1.0, 1.0, -1.0])
        dims = tuple(float(v) for v in 2 * region.half_extents * MM)
        return "box", {"dimensions": dims, "wxyz": wxyz(R), "position": region.centre * MM, **style}
    if isinstance(region, Capsule):
        verts, faces = capsule_mesh(region.a, region.b, region.radius)
        return "mesh_simple", {"vertices": verts * MM, "faces": faces, **style}
    if isinstance(region, Mesh):  # its faces may point in or out: draw both sides
        return "mesh_simple", {"vertices": region.vertices * MM, "faces": region.faces, "side": "double", **style}
    raise TypeError(f"cannot draw a region of type {type(region).__name__}")


def risk_color(risk: str | None) -> RGB:
    return RISK_COLORS.get(risk, NO_RISK_COLOR)


def mode_html(mode: str, reason: str) -> str:
    """The GUI panel's mode line: the mode on its colour, the reason after it."""
    r, g, b = MODE_COLORS.get(mode, (90, 90, 90))
    return (
        f'<div style="padding:6px 10px;border-radius:6px;background:rgb({r},{g},{b});color:white;'
        f'font-weight:600">Mode: {html.escape(mode)}</div>'
        f'<div style="font-size:0.85em;opacity:0.8;margin-top:2px">{html.escape(reason or "")}</div>'
    )
