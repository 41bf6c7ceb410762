"""What the 3D scene draws, computed: pure geometry, unit-tested, no viser.

Millimetres in, millimetres out (the scene scales by :data:`MM` when it draws): the arm as a
polyline from the POE model, the triglide from its own kinematics, residual colours and
segments, capsule meshes and region drawings (the regions' geometry itself — distances, nearest
points — is :mod:`app.supervisor.regions`'), the initial camera, the panel's mode line.
"""

from __future__ import annotations

import html
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from app.supervisor.regions import Box, Capsule, Mesh, Region, Sphere, perpendicular
from calib_core.anatomy.paired import transform_points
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


# ---------------------------------------------------------------------------------- motion
# What the scene draws of a task (contract §10): its planned path, the executed trace coloured by
# tracking error (green at 0 → amber → red at the 0.8 mm max and beyond), and the
# constraint acting on the teleoperated tool (the regions it names highlighted, an arrow along the
# nearest one's outward normal at the tool).
TRACE_RED_MM = 0.8
TRACE_MAX_SEGMENTS = 2000  # a long trace is thinned to this many segments (one message, a few Hz)
PATH_COLOR: RGB = (40, 110, 230)
NO_ERROR_COLOR: RGB = (150, 150, 150)  # a trace sample without an error (not yet following)
REGION_ACTIVE_COLOR: RGB = (255, 210, 0)
CONSTRAINT_COLORS: dict[str, RGB] = {"constrained": (255, 150, 0), "held": (225, 30, 30)}
CONSTRAINT_ARROW_MM = 15.0


def trace_segments(
    measured_mm: Array,
    error_mm: Sequence[float | None],
    *,
    red_at_mm: float = TRACE_RED_MM,
    max_segments: int = TRACE_MAX_SEGMENTS,
) -> tuple[Array, Array]:
    """The executed trace as line segments ``(K, 2, 3)`` mm between consecutive measured tool
    points (``(M, 3)`` mm, camera frame) and their per-vertex colours ``(K, 2, 3)`` uint8 by each
    point's tracking error (``(M,)`` mm; None or NaN: grey). At most ``max_segments`` (evenly
    thinned, the last point kept); ``K = 0`` for fewer than two points."""
    P = np.asarray(measured_mm, dtype=float).reshape(-1, 3)
    e = np.array([np.nan if v is None else v for v in error_mm], dtype=float)
    if len(e) != len(P):
        raise ValueError(f"{len(P)} trace points but {len(e)} errors")
    if len(P) < 2:
        return np.zeros((0, 2, 3)), np.zeros((0, 2, 3), dtype=np.uint8)
    if len(P) - 1 > max_segments:
        keep = np.unique(np.round(np.linspace(0, len(P) - 1, max_segments + 1)).astype(int))
        P, e = P[keep], e[keep]
    colors = residual_colors(np.nan_to_num(e, nan=0.0), red_at_mm)
    colors[~np.isfinite(e)] = NO_ERROR_COLOR
    return polyline_segments(P), np.stack([colors[:-1], colors[1:]], axis=1)


def constraint_arrow(tool_mm: Array, region: Region, length_mm: float = CONSTRAINT_ARROW_MM) -> Array | None:
    """A segment ``(2, 3)`` mm from the tool along ``region``'s outward normal there (away from it:
    the direction the constraint pushes), or None where the normal is undefined (the tool on the
    boundary's nearest point itself)."""
    p = np.asarray(tool_mm, dtype=float)
    away = p - np.asarray(region.nearest_point(p), dtype=float)
    n = float(np.linalg.norm(away))
    if n < 1e-9:
        return None
    if region.distance(p) < 0:  # inside: out is towards the boundary
        away = -away
    return np.stack([p, p + length_mm * away / n])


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


def initial_view(
    points_m: Array, up: Array, fov_rad: float, *, elevation_rad: float = 0.35, min_radius: float = 0.1
) -> tuple[Array, Array]:
    """A camera ``(position, look_at)`` (3,) each, scene units, that sees every point of
    ``points_m`` (N, 3): looking at their bounding box's centre from the side (perpendicular to
    ``up``, raised by ``elevation_rad``), far enough that their bounding sphere (at least
    ``min_radius``) fits ``fov_rad``."""
    up = _unit_or(np.asarray(up, dtype=float), np.array([0.0, 0.0, 1.0]))
    centre = 0.5 * (points_m.min(axis=0) + points_m.max(axis=0))
    radius = max(float(np.linalg.norm(points_m - centre, axis=1).max()), min_radius)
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


# --------------------------------------------------------------------------- registration
# What the scene draws of a registration of the patient's anatomy (contract §9): everything in the
# camera frame, mm. Fiducial residuals and surface distances are graded by the FLE when known: a
# residual the size of the FLE is what localisation noise gives; twice it is suspect.
REGISTRATION_GREEN_MM = 0.5  # without an FLE: green below 0.5 mm, red above 1 mm
REGISTRATION_RED_MM = 1.0
TRE_SCALES = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)
TRE_MIN_RADIUS_MM = 2.0  # a predicted-TRE sphere drawn smaller than this is lost on a 200 mm bone
TRE_COLOR: RGB = (60, 170, 230)
PREDICTED_COLOR: RGB = (200, 0, 200)  # where the fit (or the model) puts a point: pose corners, fiducials, checks
EXCLUDED_COLOR: RGB = (140, 140, 140)
BONE_COLOR: RGB = (230, 220, 195)


def registration_thresholds(fle_mm: float | None) -> tuple[float, float]:
    """``(green_below_mm, red_above_mm)`` of the registration's colour scale: ``(FLE, 2·FLE)`` for a
    positive finite FLE, else ``(0.5, 1.0)`` mm."""
    if fle_mm is not None and np.isfinite(fle_mm) and fle_mm > 0:
        return float(fle_mm), 2.0 * float(fle_mm)
    return REGISTRATION_GREEN_MM, REGISTRATION_RED_MM


def graded_colors(length_mm: Array, green_below_mm: float, red_above_mm: float) -> Array:
    """Colours ``(N, 3)`` uint8 of lengths ``(N,)`` mm: green up to ``green_below_mm``, amber halfway
    to ``red_above_mm``, red from it on (linear between; monotone in the length as
    :func:`residual_colors`)."""
    lo = float(green_below_mm)
    hi = max(float(red_above_mm), lo + 1e-12)
    t = (np.asarray(length_mm, dtype=float) - lo) / (hi - lo)
    return residual_colors(np.clip(t, 0.0, 1.0), 1.0)


def tre_scale(rms_mm: Sequence[float], min_radius_mm: float = TRE_MIN_RADIUS_MM) -> int:
    """One magnification (from :data:`TRE_SCALES`) for every predicted-TRE sphere: the smallest that
    draws the smallest RMS TRE at least ``min_radius_mm`` (the largest scale if none does). One
    factor for all keeps the spheres' sizes comparable."""
    values = [float(v) for v in rms_mm if np.isfinite(v) and v > 0]
    if not values:
        return 1
    smallest = min(values)
    for s in TRE_SCALES:
        if smallest * s >= min_radius_mm:
            return s
    return TRE_SCALES[-1]


@dataclass(frozen=True)
class TargetDrawing:
    name: str
    centre: Array  # (3,) camera frame, mm
    rms_mm: float  # predicted RMS TRE
    radius_mm: float  # drawn: rms_mm × the drawing's tre_scale


@dataclass(frozen=True)
class RegistrationDrawing:
    """What the scene draws of a registration; camera frame, mm."""

    T_camera_model: Array  # (4, 4)
    mesh_vertices: Array | None  # (V, 3) the bone mesh placed at T_camera_model
    mesh_faces: Array | None  # (F, 3)
    fiducials_predicted: Array  # (N, 3) the model fiducials mapped into the camera frame
    fiducials_measured: Array  # (N, 3) as digitised
    fiducial_names: list[str]
    fiducial_errors_mm: Array  # (N,) |T·model − measured|, excluded ones too
    excluded: Array  # (N,) bool: left out of the fit
    fiducial_colors: Array  # (N, 3) uint8, graded; excluded ones grey
    surface_points: Array | None  # (M, 3)
    surface_distances_mm: Array | None  # (M,) to the placed mesh
    surface_colors: Array | None  # (M, 3) uint8, graded
    targets: list[TargetDrawing]
    tre_scale: int
    check_names: list[str]
    check_measured: Array  # (K, 3)
    check_predicted: Array  # (K, 3)
    check_errors_mm: Array  # (K,)
    check_colors: Array  # (K, 3) uint8, graded
    thresholds_mm: tuple[float, float]  # (green below, red above)


def _points(value, where: str, *, n: int | None = None) -> Array:
    a = np.asarray(value, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3 or (n is not None and len(a) != n):
        want = f"({n}, 3)" if n is not None else "(N, 3)"
        raise ValueError(f"{where}: expected {want} points, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{where}: contains a non-finite value")
    return a


def registration_drawing(
    payload: dict, vertices: Array | None = None, faces: Array | None = None
) -> RegistrationDrawing:
    """The drawing of a stored registration ``payload`` (``POST /registrations``' answer: the
    contract §9 result with ``fiducials``, ``excluded``, ``check_points``, ``surface_points`` and
    ``surface_distances_mm``) and its bone mesh (``vertices`` (V, 3) mm, ``faces`` (F, 3), model
    frame; None: no mesh drawn). Surface distances the payload lacks are measured to the mesh.
    Raises ValueError for a payload it cannot draw (missing keys, wrong shapes, non-finite values,
    a non-rigid transform)."""
    try:
        T = np.asarray(payload["T_camera_model"], dtype=float)
        fid = payload["fiducials"]
        model = fid["model"]
        measured = fid["measured"]
    except (KeyError, TypeError) as exc:
        raise ValueError(
            f"the registration lacks {exc} (T_camera_model and fiducials.model/measured are needed)"
        ) from None
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"T_camera_model must be a finite 4×4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0 or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError("T_camera_model must be a rigid transform (a rotation and a translation)")
    X = _points(model, "fiducials.model")
    Y = _points(measured, "fiducials.measured", n=len(X))
    n = len(X)
    excluded = np.zeros(n, dtype=bool)
    for i in payload.get("excluded") or []:
        if not (isinstance(i, int) and 0 <= i < n):
            raise ValueError(f"excluded: {i!r} is not a fiducial index (0 to {n - 1})")
        excluded[i] = True
    # All names in fiducials.names (the result's fiducial_names follow the fitted ones only).
    names = fid.get("names") if isinstance(fid, dict) else None
    if not names or len(names) != n:
        names = payload.get("fiducial_names")
    names = [str(s) for s in names] if names and len(names) == n else [f"F{i + 1}" for i in range(n)]
    green, red = registration_thresholds(payload.get("fle_mm"))
    predicted = transform_points(T, X)
    errors = np.linalg.norm(predicted - Y, axis=1)
    fid_colors = graded_colors(errors, green, red)
    fid_colors[excluded] = EXCLUDED_COLOR

    mesh_v = mesh_f = None
    if vertices is not None:
        V = _points(vertices, "mesh vertices")
        F = np.asarray(faces, dtype=np.int64)
        if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0 or F.min() < 0 or F.max() >= len(V):
            raise ValueError(f"mesh faces: expected (F, 3) indices of the {len(V)} vertices")
        mesh_v, mesh_f = transform_points(T, V), F

    surf = dist = surf_colors = None
    if payload.get("surface_points") is not None:
        surf = _points(payload["surface_points"], "surface_points")
        if payload.get("surface_distances_mm") is not None:
            dist = np.asarray(payload["surface_distances_mm"], dtype=float)
            if dist.shape != (len(surf),) or not np.isfinite(dist).all():
                raise ValueError(f"surface_distances_mm: expected {len(surf)} finite distances")
        elif vertices is not None:
            from calib_core.anatomy.mesh import SurfaceIndex, mesh_from_arrays

            # The mesh and the points in the same frame: the points back into the model's.
            index = SurfaceIndex(mesh_from_arrays(np.asarray(vertices, dtype=float), mesh_f))
            dist = index.closest(transform_points(np.linalg.inv(T), surf))[1]
        if dist is not None:
            surf_colors = graded_colors(dist, green, red)

    targets_in = payload.get("targets") or {}
    rms_of = payload.get("predicted_tre_mm") or {}
    rows = []
    for name, t in targets_in.items():
        centre = np.asarray(t["point_camera"], dtype=float) if isinstance(t, dict) and "point_camera" in t else None
        if centre is None:  # a bare model-frame point
            model_point = np.asarray(t["point_model"] if isinstance(t, dict) else t, dtype=float)
            centre = transform_points(T, model_point[None])[0]
        rms = float(t.get("rms_mm", rms_of.get(name, np.nan)) if isinstance(t, dict) else rms_of.get(name, np.nan))
        if centre.shape != (3,) or not np.isfinite(centre).all() or not np.isfinite(rms):
            raise ValueError(f"target {name}: expected a finite point and RMS TRE")
        rows.append((str(name), centre, rms))
    scale = tre_scale([r for _, _, r in rows])
    targets = [TargetDrawing(name, c, r, r * scale) for name, c, r in rows]

    checks = payload.get("check_points") or []
    k = len(checks)
    check_names = [str(c.get("name") or f"C{i + 1}") for i, c in enumerate(checks)]
    cm = _points([c["measured_camera"] for c in checks], "check_points measured") if k else np.zeros((0, 3))
    cp = _points([c["predicted_camera"] for c in checks], "check_points predicted") if k else np.zeros((0, 3))
    ce = np.linalg.norm(cp - cm, axis=1)
    return RegistrationDrawing(
        T_camera_model=T,
        mesh_vertices=mesh_v,
        mesh_faces=mesh_f,
        fiducials_predicted=predicted,
        fiducials_measured=Y,
        fiducial_names=names,
        fiducial_errors_mm=errors,
        excluded=excluded,
        fiducial_colors=fid_colors,
        surface_points=surf,
        surface_distances_mm=dist,
        surface_colors=surf_colors,
        targets=targets,
        tre_scale=scale,
        check_names=check_names,
        check_measured=cm,
        check_predicted=cp,
        check_errors_mm=ce,
        check_colors=graded_colors(ce, green, red),
        thresholds_mm=(green, red),
    )


def registration_view(
    d: RegistrationDrawing, fov_rad: float, up: Array, avoid: Array | None = None
) -> tuple[Array, Array]:
    """A camera ``(position, look_at)`` (3,) each, scene units, that frames the registration's bone
    (its mesh, else its fiducials and surface points), far enough that its bounding sphere fits
    ``fov_rad``. Seen from the stereo camera's side (on the line of sight from the camera frame's
    origin); with ``avoid`` (3,) scene units (the robot's base), from the side of the line from it
    to the bone (perpendicular to ``up``), a little away from it, tipped toward the camera: the
    robot beside the patient stands beside the bone in the picture, not in front of it."""
    parts = [d.fiducials_measured, d.fiducials_predicted]
    if d.mesh_vertices is not None:
        parts.append(d.mesh_vertices)
    if d.surface_points is not None:
        parts.append(d.surface_points)
    pts = np.vstack(parts) * MM
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    radius = max(float(np.linalg.norm(pts - centre, axis=1).max()), 0.02)
    up = _unit_or(np.asarray(up, dtype=float), np.array([0.0, 0.0, 1.0]))
    toward_camera = _unit_or(-centre, -perpendicular(up))
    direction = _unit_or(toward_camera + 0.25 * up, toward_camera)
    if avoid is not None:
        # Across the line from the robot's base to the bone, on the camera's side: the robot then
        # stands beside the bone in the picture, neither in front of it nor right behind it.
        away = centre - np.asarray(avoid, dtype=float)
        away = _unit_or(away - (away @ up) * up, perpendicular(up))
        side = np.cross(up, away)
        if side @ toward_camera < 0:
            side = -side
        direction = _unit_or(side + 0.4 * away + 0.5 * toward_camera, side)
    distance = 1.15 * radius / np.sin(fov_rad / 2)
    return centre + distance * direction, centre
