"""The viser 3D scene of the running robot, served by the service on ``--viewer-port`` (loopback).

The world is the camera frame (the stereo rig's left camera); the scene is in metres, as viser's
camera controls assume, so the robot's millimetres are scaled by :data:`MM`. The scene tree::

    /camera                           the world: axes and the two camera frusta
    /camera/serial_base               pose T_a: the arm (links between its joint points, joints), a floor grid
    /camera/parallel_base             pose T_a · F_serial(q) · T_b: base plate, rails, sliders, limbs
    /camera/parallel_base/platform    F_parallel(p) (a translation): platform, chessboard corners, axes
    /camera/regions/<i>               the supervisor's forbidden regions, translucent
    /camera/tool, /camera/clearance   the tracked tool tip; a line and label to the nearest region (risk colour)
    /camera/selection/...             a selected pose: measured and predicted corners, residual vectors
    /camera/mode_label, mode_lamp     the supervisor's mode (also at the top of the GUI panel)

Nodes are created once; a loop (:attr:`Viewer.RATE_HZ`) reads the runtime, compares with what it
last sent and assigns only the props that changed, all of one frame inside ``server.atomic()``: a
robot standing still costs the clients nothing, a client never sees half a frame. Static
geometry sits in the frames it is fixed in, so a moving arm sends poses and a few points, not
meshes. The loop logs its failures (each kind at once, its repeats at most every
:attr:`Viewer.ERROR_LOG_INTERVAL_S`) and carries on: the viewer must never take the service down.
The up direction and the initial camera are set once, from ``T_a`` at start-up.

The geometry the scene draws is computed by the module-level functions (pure, unit-tested):
:func:`arm_points`, :func:`triglide_drawing`, :func:`residual_colors`, :func:`nearest_point`,
:func:`capsule_mesh`, :func:`region_drawing`, :func:`initial_view`.
"""

from __future__ import annotations

import html
import logging
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np

from app.supervisor.regions import Box, Capsule, Mesh, Region, Sphere
from calib_core.serial import SerialArm
from calib_core.triglide import Triglide

log = logging.getLogger(__name__)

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
MAGNIFICATIONS = ("1", "3", "10", "30", "100", "300", "1000")


class PortInUse(RuntimeError):
    pass


def check_port_free(host: str, port: int) -> None:
    """Refuse a taken port: viser would silently move to the next one."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        # As uvicorn and viser bind: a port whose old connections linger in TIME_WAIT (a restart
        # right after a crash) is free; one with a listener is not.
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            raise PortInUse(f"port {port} on {host} is already in use") from None


# ----------------------------------------------------------------------------- pure geometry
def _wxyz(R: Array) -> Array:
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
    (:meth:`Triglide.forward_kinematics`; raises its :class:`ReachError` where it cannot assemble)."""
    p = np.asarray(p, dtype=float)
    P = tri.forward_kinematics(p)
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


def _closest_points_on_segments(p: Array, a: Array, b: Array) -> Array:
    """Closest point to ``p`` (3,) on each segment ``a``–``b`` (F, 3) each; (F, 3)."""
    ab = b - a
    den = np.einsum("ij,ij->i", ab, ab)
    s = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.where(den > 1e-300, den, 1.0), 0.0, 1.0)
    return a + s[:, None] * ab


def closest_points_on_triangles(p: Array, tri: Array) -> Array:
    """Closest point to ``p`` (3,) on each triangle ``tri`` (F, 3, 3); (F, 3), same frame.

    The projection on the triangle's plane where it falls inside the triangle, else the closest
    of the three edges' closest points (degenerate triangles: edges only)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    nn = np.einsum("ij,ij->i", n, n)
    flat = nn > 1e-300
    proj = p - (np.einsum("ij,ij->i", p - a, n) / np.where(flat, nn, 1.0))[:, None] * n
    inside = flat.copy()
    for u, v in ((a, b), (b, c), (c, a)):  # the projection is left of every edge (seen along n)
        inside &= np.einsum("ij,ij->i", np.cross(v - u, proj - u), n) >= 0
    edges = np.stack(
        [
            _closest_points_on_segments(p, a, b),
            _closest_points_on_segments(p, b, c),
            _closest_points_on_segments(p, c, a),
        ],
        axis=1,
    )  # (F, 3 edges, 3)
    best = edges[np.arange(len(tri)), np.argmin(np.sum((edges - p) ** 2, axis=2), axis=1)]
    return np.where(inside[:, None], proj, best)


def _unit_or(v: Array, fallback: Array) -> Array:
    n = np.linalg.norm(v)
    return v / n if n > 1e-12 else fallback


def _perpendicular(v: Array) -> Array:
    """A unit vector perpendicular to ``v`` (3,)."""
    e = np.eye(3)[int(np.argmin(np.abs(v)))]
    return _unit_or(np.cross(v, e), np.array([1.0, 0.0, 0.0]))


def nearest_point(region: Region, p: Array) -> Array:
    """The point ``(3,)`` of the region's surface nearest ``p`` (3,), mm, camera frame, inside or
    outside the region: ``|p − nearest_point(r, p)| = |r.distance(p)|``."""
    p = np.asarray(p, dtype=float)
    if isinstance(region, Sphere):
        return region.centre + region.radius * _unit_or(p - region.centre, np.array([1.0, 0.0, 0.0]))
    if isinstance(region, Box):
        R, h = region.rotation, region.half_extents
        local = R.T @ (p - region.centre)
        q = np.abs(local) - h
        if np.any(q > 0):  # outside: clamp into the box
            local = np.clip(local, -h, h)
        else:  # inside: out through the nearest face
            k = int(np.argmax(q))
            local = local.copy()
            local[k] = h[k] if local[k] >= 0 else -h[k]
        return region.centre + R @ local
    if isinstance(region, Capsule):
        ab = region.b - region.a
        s = np.clip(np.dot(p - region.a, ab) / max(float(np.dot(ab, ab)), 1e-300), 0.0, 1.0)
        axis_point = region.a + s * ab
        return axis_point + region.radius * _unit_or(p - axis_point, _perpendicular(_unit_or(ab, np.eye(3)[2])))
    if isinstance(region, Mesh):
        pts = closest_points_on_triangles(p, region.vertices[region.faces])
        return pts[int(np.argmin(np.sum((pts - p) ** 2, axis=1)))]
    raise TypeError(f"no nearest point for a region of type {type(region).__name__}")


def capsule_mesh(a: Array, b: Array, radius: float, *, segments: int = 24, rings: int = 6) -> tuple[Array, Array]:
    """A closed triangle mesh of the capsule around segment ``a``–``b`` (3,) mm: vertices (V, 3)
    on its surface, outward faces (F, 3). Two hemispheres of ``rings`` latitude steps each and the
    cylinder between them, ``segments`` around."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    w = _unit_or(b - a, np.array([0.0, 0.0, 1.0]))
    u = _perpendicular(w)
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
    side = _perpendicular(up)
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
        return "box", {"dimensions": dims, "wxyz": _wxyz(R), "position": region.centre * MM, **style}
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


def _regions_of(supervisor) -> Sequence[Region]:
    """The supervisor's regions; ``set_regions`` replaces the list whole, so the identity of its
    elements tells when to redraw."""
    return supervisor.regions


def _same_regions(a: Sequence[Region] | None, b: Sequence[Region]) -> bool:
    """The same region objects (the caller holds ``a``: their identities cannot be reused)."""
    return a is b or (a is not None and len(a) == len(b) and all(x is y for x, y in zip(a, b, strict=True)))


# ----------------------------------------------------------------------------------- viewer
class Viewer:
    """The live 3D scene of ``runtime`` (:class:`app.runtime.Runtime`) on a viser server bound to
    ``host:port`` (:class:`PortInUse` if taken).

    ``select_pose`` / ``clear_selection`` may be called from any thread. ``loop=False`` starts no
    update thread: call :meth:`update` yourself (benchmarks). For tests and benchmarks:
    ``frames`` counts the frames computed (their rate is the loop's), ``errors`` the failed frame
    parts, ``sent[part]`` the frames in which a part (robot, regions, tool, mode) sent anything;
    ``gui_*`` are the panel's handles.
    """

    RATE_HZ = 30.0
    ERROR_LOG_INTERVAL_S = 30.0
    TOOL_DEADBAND_MM = 0.05  # tracking jitter (~0.01 mm per frame) below this is not resent
    MODE_LABEL_HEIGHT_MM = 500.0  # above the serial base, over the arm (~450 mm at its highest)

    def __init__(self, runtime, host: str, port: int, *, loop: bool = True):
        import viser

        check_port_free(host, port)
        self.runtime = runtime
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.port = self.server.get_port()
        if self.port != port:  # lost a race for the port after the check
            self.server.stop()
            raise PortInUse(f"port {port} on {host} is already in use")
        self.frames = 0  # frames computed and sent (the loop's rate: frames per second)
        self.errors = 0  # failed frame parts
        self.sent: Counter[str] = Counter()  # frames in which each part sent something
        self._lock = threading.RLock()  # scene changes: the loop's frames, selections, GUI callbacks
        self._last: dict[str, dict[str, Any]] = {}  # per part: the values last sent
        self._error_logged: dict[tuple[str, str], float] = {}  # failure kind -> when last logged
        self._regions_drawn: list[Region] | None = None
        self._regions_version = 0  # bumped by every redraw of the regions
        self._region_handles: list = []
        self._selection: tuple[str, Array, Array] | None = None
        self._selection_handles: dict[str, Any] = {}
        with self.server.atomic():
            self._build_scene()
            self._build_gui()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if loop:
            self._thread = threading.Thread(target=self._loop, name="hybridcal-viewer", daemon=True)
            self._thread.start()

    # ------------------------------------------------------------------------------ set-up
    def _frames_in_use(self) -> tuple[Array, Array]:
        """``T_a``, ``T_b`` of the calibration in force, else the hardware's nominal ones."""
        cal = self.runtime.calibration
        hw = self.runtime.hardware.robot
        return (cal.T_a, cal.T_b) if cal is not None else (hw.T_a, hw.T_b)

    def _build_scene(self) -> None:
        rt, sc = self.runtime, self.server.scene
        robot = rt.robot
        tri = robot.parallel
        sc.add_frame("/camera", axes_length=0.1, axes_radius=0.003)
        cam = rt.stereo
        fov = float(2 * np.arctan(cam.height / 2 / cam.M1[1, 1]))
        sc.add_camera_frustum("/camera/left", fov=fov, aspect=cam.width / cam.height, scale=0.08)
        R_right, t_right = cam.R.T, -cam.R.T @ cam.T  # the right camera in the left one's frame
        sc.add_camera_frustum(
            "/camera/right",
            fov=fov,
            aspect=cam.width / cam.height,
            scale=0.08,
            wxyz=_wxyz(R_right),
            position=t_right * MM,
        )
        q, p = rt.hardware.robot.joints()
        T_a, T_b = self._frames_in_use()
        h: dict[str, Any] = {}
        # The arm in its base frame (pose T_a): only the joint points move with q.
        h["serial_base"] = sc.add_frame("/camera/serial_base", show_axes=False)
        sc.add_grid(
            "/camera/serial_base/floor",
            width=1.2,
            height=1.2,
            cell_size=0.05,
            section_size=0.2,
            plane="xy",
            shadow_opacity=0.0,
        )
        pts = arm_points(robot.serial, q, T_b) * MM
        h["arm_links"] = sc.add_line_segments(
            "/camera/serial_base/links", polyline_segments(pts), (90, 90, 200), thickness=0.012
        )
        h["arm_joints"] = sc.add_point_cloud(
            "/camera/serial_base/joints",
            pts.astype(np.float32),
            (40, 40, 120),
            point_size=0.025,
            point_shape="circle",
            precision="float32",
        )
        # The triglide in its base frame (pose T_a F_serial T_b): plate and rails never change.
        h["parallel_base"] = sc.add_frame("/camera/parallel_base", show_axes=False)
        d = triglide_drawing(tri, p)
        sc.add_mesh_simple(
            "/camera/parallel_base/plate",
            (d.base * MM).astype(np.float32),
            np.array([[0, 1, 2]]),
            color=(160, 160, 175),
            opacity=0.5,
            side="double",
        )
        sc.add_line_segments("/camera/parallel_base/rails", d.rails * MM, (110, 110, 110), thickness=0.004)
        h["sliders"] = sc.add_point_cloud(
            "/camera/parallel_base/sliders",
            (d.sliders * MM).astype(np.float32),
            (230, 120, 30),
            point_size=0.012,
            point_shape="square",
            precision="float32",
        )
        h["limbs"] = sc.add_line_segments("/camera/parallel_base/limbs", d.limbs * MM, (60, 60, 60), thickness=0.003)
        # The platform only translates in the parallel base: its triangle and board are fixed in it.
        h["platform"] = sc.add_frame("/camera/parallel_base/platform", axes_length=0.03, axes_radius=0.002)
        sc.add_mesh_simple(
            "/camera/parallel_base/platform/plate",
            (d.platform_joints_local * MM).astype(np.float32),
            np.array([[0, 1, 2]]),
            color=(70, 140, 200),
            opacity=0.6,
            side="double",
        )
        sc.add_point_cloud(
            "/camera/parallel_base/platform/pattern",
            (robot.pattern * MM).astype(np.float32),
            (30, 30, 30),
            point_size=0.002,
            precision="float32",
        )
        # The tracked tool and its clearance to the nearest region.
        h["tool"] = sc.add_icosphere("/camera/tool", radius=0.005, color=NO_RISK_COLOR, subdivisions=2, visible=False)
        h["clearance"] = sc.add_line_segments(
            "/camera/clearance", np.zeros((1, 2, 3)), NO_RISK_COLOR, thickness=0.002, visible=False
        )
        h["clearance_label"] = sc.add_label(
            "/camera/clearance_label", "", font_screen_scale=0.8, anchor="bottom-left", visible=False
        )
        h["mode_label"] = sc.add_label("/camera/mode_label", "mode: …", anchor="bottom-center")
        h["mode_lamp"] = sc.add_icosphere("/camera/mode_lamp", radius=0.012, color=MODE_COLORS["standby"])
        self._h = h
        # Keep the robot upright: its base's +z (the first joint's axis) is up in the camera frame.
        up = T_a[:3, :3] @ np.array([0.0, 0.0, 1.0])
        sc.set_up_direction(tuple(float(v) for v in up))
        arm_cam = pts @ T_a[:3, :3].T + T_a[:3, 3] * MM
        T_pb = robot.parallel_base_to_camera(q, T_a, T_b)
        label = (T_a[:3, 3] + self.MODE_LABEL_HEIGHT_MM * up) * MM
        platform = (d.platform_joints @ T_pb[:3, :3].T + T_pb[:3, 3]) * MM
        seen = np.vstack([np.zeros((1, 3)), arm_cam, platform, label])  # the cameras, the robot, the mode
        cam0 = self.server.initial_camera
        position, look_at = initial_view(seen, up, cam0.fov)
        cam0.position, cam0.look_at = position, look_at

    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.set_panel_label("hybridcal")
        self.gui_mode = gui.add_html(mode_html("…", ""), order=0)
        with gui.add_folder("Tool", order=1):
            self.gui_tool = gui.add_markdown("No tracked tool.")
        with gui.add_folder("Selected pose", order=2):
            self.gui_selection = gui.add_markdown("No pose selected.")
            self.gui_magnification = gui.add_dropdown(
                "Residual ×", MAGNIFICATIONS, initial_value="100", hint="Residual vectors drawn this many times longer"
            )
            self.gui_color_max = gui.add_slider(
                "Red at (mm)", min=0.05, max=2.0, step=0.05, initial_value=0.5, hint="Residual colour scale maximum"
            )
            self.gui_legend = gui.add_markdown(self._legend())

        @self.gui_magnification.on_update
        def _(_event) -> None:
            self._redraw_residuals()

        @self.gui_color_max.on_update
        def _(_event) -> None:
            self.gui_legend.content = self._legend()
            self._redraw_residuals()

    def _legend(self) -> str:
        top = float(self.gui_color_max.value)
        return f"Residual colour: green 0 → amber {top / 2:.2f} → red ≥ {top:.2f} mm"

    # ---------------------------------------------------------------------------- selection
    @property
    def selection(self) -> str | None:
        """The label of the selected pose, or None."""
        sel = self._selection
        return None if sel is None else sel[0]

    def select_pose(self, label: str, measured_mm: np.ndarray, predicted_mm: np.ndarray) -> None:
        """Show a pose's measured and predicted chessboard corners ``(N, 3)`` each, mm, camera
        frame, and the residual vectors between them (replaces any earlier selection).
        Raises ValueError for arrays of other shapes or with non-finite values."""
        m = np.array(measured_mm, dtype=float)
        pr = np.array(predicted_mm, dtype=float)
        if m.ndim != 2 or m.shape[1] != 3 or m.shape != pr.shape or len(m) == 0:
            raise ValueError(
                f"measured and predicted corners must both be (N, 3) with N ≥ 1, got {m.shape} and {pr.shape}"
            )
        if not (np.isfinite(m).all() and np.isfinite(pr).all()):
            raise ValueError("measured and predicted corners must be finite")
        sc = self.server.scene
        with self._lock, self.server.atomic():
            self._remove_selection_nodes()
            self._selection = (str(label), m, pr)
            self._selection_handles = {
                "measured": sc.add_point_cloud(
                    "/camera/selection/measured",
                    (m * MM).astype(np.float32),
                    (0, 140, 255),
                    point_size=0.003,
                    point_shape="circle",
                    precision="float32",
                ),
                "predicted": sc.add_point_cloud(
                    "/camera/selection/predicted",
                    (pr * MM).astype(np.float32),
                    (200, 0, 200),
                    point_size=0.003,
                    point_shape="diamond",
                    precision="float32",
                ),
            }
            segs, colors = self._residual_geometry()
            self._selection_handles["residuals"] = sc.add_line_segments(
                "/camera/selection/residuals", segs, colors, thickness=0.0015
            )
            rms, worst = residual_stats(m, pr)
            self.gui_selection.content = (
                f"**{_md_escape(str(label))}**: RMS {rms:.3f} mm, max {worst:.3f} mm over {len(m)} corners "
                "(blue measured, magenta predicted)"
            )

    def clear_selection(self) -> None:
        """Remove the selected pose's corners and residuals from the scene."""
        with self._lock, self.server.atomic():
            self._remove_selection_nodes()
            self._selection = None
            self.gui_selection.content = "No pose selected."

    def _remove_selection_nodes(self) -> None:
        for handle in self._selection_handles.values():
            handle.remove()
        self._selection_handles = {}

    def _residual_geometry(self) -> tuple[Array, Array]:
        """Residual segments ``(N, 2, 3)`` m and their colours ``(N, 2, 3)`` uint8 at the GUI's scale."""
        _, m, pr = self._selection
        segs = residual_segments(m, pr, float(self.gui_magnification.value)) * MM
        colors = residual_colors(np.linalg.norm(pr - m, axis=1), float(self.gui_color_max.value))
        return segs.astype(np.float32), np.repeat(colors[:, None, :], 2, axis=1)

    def _redraw_residuals(self) -> None:
        with self._lock, self.server.atomic():
            handle = self._selection_handles.get("residuals")
            if handle is None:
                return
            handle.points, handle.colors = self._residual_geometry()

    # ------------------------------------------------------------------------------- frames
    def _changed(self, part: str, key: str, *values) -> bool:
        """True (and remember ``values``) if they differ from what ``part`` last sent under ``key``."""
        last = self._last.setdefault(part, {})
        old = last.get(key)
        if old is not None and len(old) == len(values) and all(_same(a, b) for a, b in zip(old, values, strict=True)):
            return False
        last[key] = tuple(v.copy() if isinstance(v, np.ndarray) else v for v in values)
        return True

    def update(self) -> None:
        """One frame: read the runtime, send what changed, atomically. A part (robot, regions,
        tool, mode) that fails is logged (rate-limited) and resent in full once it works again;
        the others still go out."""
        rt = self.runtime
        q, p = rt.hardware.robot.joints()
        T_a, T_b = self._frames_in_use()
        state = {"q": q, "p": p, "T_a": T_a, "T_b": T_b}
        planned: list[tuple[str, list[Callable[[], None]]]] = []
        for part, plan in (
            ("robot", self._plan_robot),
            ("regions", self._plan_regions),
            ("tool", self._plan_tool),
            ("mode", self._plan_mode),
        ):
            try:  # computing: nothing is sent yet
                ops = plan(state)
            except Exception as exc:
                self._part_failed(part, exc)
                continue
            if ops:
                planned.append((part, ops))
        if planned:
            with self._lock, self.server.atomic():
                for part, ops in planned:
                    try:
                        for op in ops:
                            op()
                    except Exception as exc:
                        self._part_failed(part, exc)
                        continue
                    self.sent[part] += 1
        self.frames += 1

    def _plan_robot(self, s: dict) -> list[Callable[[], None]]:
        robot, h, ops = self.runtime.robot, self._h, []
        q, p, T_a, T_b = s["q"], s["p"], s["T_a"], s["T_b"]
        if self._changed("robot", "serial_base", T_a):
            ops.append(partial(_assign, h["serial_base"], wxyz=_wxyz(T_a[:3, :3]), position=T_a[:3, 3] * MM))
        if self._changed("robot", "arm", q, T_b):
            pts = arm_points(robot.serial, q, T_b) * MM
            ops.append(partial(_assign, h["arm_links"], points=polyline_segments(pts)))
            ops.append(partial(_assign, h["arm_joints"], points=pts))
        if self._changed("robot", "parallel_base", q, T_a, T_b):
            T = robot.parallel_base_to_camera(q, T_a, T_b)
            ops.append(partial(_assign, h["parallel_base"], wxyz=_wxyz(T[:3, :3]), position=T[:3, 3] * MM))
        if self._changed("robot", "triglide", p):
            d = triglide_drawing(robot.parallel, p)
            ops.append(partial(_assign, h["sliders"], points=d.sliders * MM))
            ops.append(partial(_assign, h["limbs"], points=d.limbs * MM))
            ops.append(partial(_assign, h["platform"], position=d.platform_origin * MM))
        if self._changed("robot", "mode_anchor", T_a):
            up = T_a[:3, :3] @ np.array([0.0, 0.0, 1.0])
            anchor = (T_a[:3, 3] + self.MODE_LABEL_HEIGHT_MM * up) * MM
            ops.append(partial(_assign, h["mode_label"], position=anchor))
            ops.append(partial(_assign, h["mode_lamp"], position=anchor - 0.03 * up))
        return ops

    def _plan_regions(self, s: dict) -> list[Callable[[], None]]:
        regions = _regions_of(self.runtime.supervisor)
        if _same_regions(self._regions_drawn, regions) and "regions" in self._last:
            return []
        drawings = [region_drawing(r) for r in regions]  # raises here, before anything is removed
        self._last["regions"] = {}
        self._regions_drawn = list(regions)
        self._regions_version += 1
        return [partial(self._draw_regions, drawings)]

    def _draw_regions(self, drawings: Sequence[tuple[str, dict]]) -> None:
        sc = self.server.scene
        for handle in self._region_handles:
            handle.remove()
        self._region_handles = [
            getattr(sc, f"add_{kind}")(f"/camera/regions/{i}", **kwargs) for i, (kind, kwargs) in enumerate(drawings)
        ]

    def _plan_tool(self, s: dict) -> list[Callable[[], None]]:
        status = self.runtime.tool_status()
        h, ops = self._h, []
        pos, risk = status["position_mm"], status["risk"]
        name, dist = status["nearest_region"], status["distance_mm"]
        last = self._last.setdefault("tool", {})
        if pos is None:
            if last.get("shown") is not False:
                last.clear()
                last["shown"] = False
                ops += [partial(_assign, h[key], visible=False) for key in ("tool", "clearance", "clearance_label")]
                ops.append(partial(_assign, self.gui_tool, content="No tracked tool."))
            return ops
        p = np.asarray(pos, dtype=float)
        regions = self._regions_drawn or []
        key = (name, self._regions_version)
        moved = last.get("p") is None or np.linalg.norm(p - last["p"]) > self.TOOL_DEADBAND_MM
        refresh = moved or last.get("nearest") != key
        if refresh:
            last["p"], last["nearest"], last["shown"] = p, key, True
            ops.append(partial(_assign, h["tool"], position=p * MM, visible=True))
            candidates = [r for r in regions if r.name == name]
            if candidates:
                region = min(
                    candidates, key=lambda r: r.distance(p)
                )  # as regions.clearance picks (names need not be unique)
                seg = np.array([[p, nearest_point(region, p)]]) * MM
                ops.append(partial(_assign, h["clearance"], points=seg, visible=True))
                ops.append(partial(_assign, h["clearance_label"], position=seg[0].mean(axis=0), visible=True))
            else:
                ops.append(partial(_assign, h["clearance"], visible=False))
                ops.append(partial(_assign, h["clearance_label"], visible=False))
        if self._changed("tool", "risk", risk):
            refresh = True
            color = risk_color(risk)
            ops.append(partial(_assign, h["tool"], color=color))
            ops.append(partial(_assign, h["clearance"], colors=np.array(color, dtype=np.uint8)))
        if refresh:  # the distance moves no more than the tool: it waits for the deadband too
            if name is None or dist is None:
                text = "no regions" if name is None else f"{name}: distance unknown"
            elif dist < 0:
                text = f"inside {name} by {-dist:.1f} mm"
            else:
                text = f"{dist:.1f} mm to {name}"
            if self._changed("tool", "text", text):
                md = (
                    f"Tool at ({p[0]:.0f}, {p[1]:.0f}, {p[2]:.0f}) mm: {_md_escape(text)}, risk **{risk or 'unknown'}**"
                )
                ops.append(partial(_assign, h["clearance_label"], text=text))
                ops.append(partial(_assign, self.gui_tool, content=md))
        return ops

    def _plan_mode(self, s: dict) -> list[Callable[[], None]]:
        mode = self.runtime.supervisor.mode.value
        if not self._changed("mode", "mode", mode):
            return []
        # The reason changes only with the mode: ask for it (the status snapshot) on a change only.
        status = self.runtime.mode_status()
        if status["mode"] != mode:  # a snapshot from just before the change: try again next frame
            self._last["mode"].clear()
            return []
        h = self._h
        return [
            partial(_assign, self.gui_mode, content=mode_html(mode, status["reason"])),
            partial(_assign, h["mode_label"], text=f"mode: {mode}"),
            partial(_assign, h["mode_lamp"], color=MODE_COLORS.get(mode, (90, 90, 90))),
        ]

    # --------------------------------------------------------------------------------- loop
    def _part_failed(self, part: str, exc: BaseException) -> None:
        """Forget what ``part`` sent (it is resent in full once it works) and log the failure being
        handled: each kind (part, exception type) at once, its repeats at most every ERROR_LOG_INTERVAL_S."""
        self._last.pop(part, None)
        self.errors += 1
        kind = (part, type(exc).__name__)
        now = time.monotonic()
        last = self._error_logged.get(kind)
        if last is None or now - last >= self.ERROR_LOG_INTERVAL_S:
            self._error_logged[kind] = now
            log.exception(
                "viewer: updating the %s failed (%d failures in all; repeats logged at most every %.0f s)",
                part,
                self.errors,
                self.ERROR_LOG_INTERVAL_S,
            )

    def _loop(self) -> None:
        # Frames on a fixed schedule: a late wake-up (a busy machine, the GIL) is made up by the
        # next wait instead of adding to every period; more than a frame behind, the schedule
        # restarts from now rather than bursting frames to catch up.
        period = 1.0 / self.RATE_HZ
        deadline = time.monotonic()
        while not self._stop.is_set():
            try:
                self.update()
            except Exception as exc:  # reading the runtime failed: the viewer must not stop the service
                self._last.clear()
                self._part_failed("frame", exc)
            deadline += period
            now = time.monotonic()
            if deadline < now - period:
                deadline = now
            self._stop.wait(max(deadline - now, 0.0))

    LOOP_STOP_S = 0.5  # for our frame loop (a frame is a few ms) to end
    SERVER_STOP_S = 0.5  # for viser's own stop (~0.1 s; 0.5 s observed under GIL contention)

    def stop(self) -> None:
        """Stop the frame loop and the viser server, within ~1 s however the browsers behave.

        viser's ``stop`` can take 6 s (it joins its server thread for 1 s, then again for 5 s while
        connected browsers are torn down): it runs in a daemon thread that is given
        ``SERVER_STOP_S``; viser's threads are daemons, a straggler does not hold the process."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self.LOOP_STOP_S)
        stopper = threading.Thread(target=self.server.stop, name="hybridcal-viewer-stop", daemon=True)
        stopper.start()
        stopper.join(timeout=self.SERVER_STOP_S)
        if stopper.is_alive():
            log.warning("the 3D viewer's server did not stop within %.0f s: left to the exit", self.SERVER_STOP_S)


def _md_escape(text: str) -> str:
    """User text (pose labels, region names) shown literally inside a line of the panel's markdown."""
    return html.escape("".join("\\" + c if c in "\\`*_[]|~" else c for c in text))


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and np.array_equal(a, b)
    return a == b


def _assign(handle, **props) -> None:
    for name, value in props.items():
        setattr(handle, name, value)
