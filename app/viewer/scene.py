"""The viser 3D scene of the running robot, served by the service on ``--viewer-port`` (loopback).

The world is the camera frame (the stereo rig's left camera); the scene is in metres, as viser's
camera controls assume, so the robot's millimetres are scaled by :data:`~.geometry.MM`. The scene tree::

    /camera                           the world: axes and the two camera frusta
    /camera/serial_base               pose T_a: the arm (links between its joint points, joints), a floor grid
    /camera/parallel_base             pose T_a · F_serial(q) · T_b: base plate, rails, sliders, limbs
    /camera/parallel_base/platform    F_parallel(p) (a translation): platform, chessboard corners, axes
    /camera/regions/<i>               the supervisor's forbidden regions, translucent
    /camera/tool, /camera/clearance   the tracked tool tip; a line and label to the nearest region (risk colour)
    /camera/selection/...             a selected pose: measured and predicted corners, residual vectors
    /camera/registration_bone         pose T_camera_model of the registration shown: its bone mesh (model frame)
    /camera/registration/...          the registration's measured and mapped model fiducials with their
                                      residuals, surface points by distance, predicted-TRE spheres, check points
    /camera/mode_label, mode_lamp     the supervisor's mode (also at the top of the GUI panel)
    /camera/task/path, task/trace     the current task's planned path (1 mm polyline) and its executed
                                      trace (measured tool points) coloured by tracking error
    /camera/constraint, _label        teleoperation: an arrow along the acting region's normal at the tool
                                      (the regions the constraint names are highlighted)
    /camera/teleop_gizmo              teleoperation: a translation gizmo at the tool; dragging it is the hand
                                      (deadman held for the drag: :mod:`app.motion.gizmo`)

Nodes are created once (their handles in :class:`SceneHandles`); a loop (:attr:`Viewer.RATE_HZ`)
reads the runtime, compares with what it last sent and assigns only the props that changed, all
of one frame inside ``server.atomic()``: a robot standing still costs the clients nothing, a
client never sees half a frame. Static geometry sits in the frames it is fixed in, so a moving
arm sends poses and a few points, not meshes. The loop logs its failures (each kind at once, its
repeats at most every :attr:`Viewer.ERROR_LOG_INTERVAL_S`) and carries on: the viewer must never
take the service down. The up direction and the initial camera are set once, from ``T_a`` at
start-up. What is drawn is computed by :mod:`.geometry` (pure, unit-tested).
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
from typing import TYPE_CHECKING, Any

import numpy as np

from app.motion.gizmo import GizmoTeleop
from app.supervisor.regions import Region, nearest_region

from .geometry import (
    BONE_COLOR,
    CONSTRAINT_COLORS,
    MM,
    MODE_COLORS,
    NO_RISK_COLOR,
    PATH_COLOR,
    PREDICTED_COLOR,
    REGION_ACTIVE_COLOR,
    REGION_COLOR,
    TRE_COLOR,
    RegistrationDrawing,
    arm_points,
    constraint_arrow,
    initial_view,
    mode_html,
    polyline_segments,
    region_drawing,
    registration_drawing,
    registration_view,
    residual_colors,
    residual_segments,
    residual_stats,
    risk_color,
    trace_segments,
    triglide_drawing,
    wxyz,
)

if TYPE_CHECKING:  # viser is imported when a viewer starts, not with this module
    import viser

log = logging.getLogger(__name__)

Array = np.ndarray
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


@dataclass(frozen=True)
class SceneHandles:
    """The scene's nodes that change after start-up (the others are drawn once and left)."""

    serial_base: viser.FrameHandle  # pose T_a
    arm_links: viser.LineSegmentsHandle  # serial base frame
    arm_joints: viser.PointCloudHandle
    parallel_base: viser.FrameHandle  # pose T_a F_serial(q) T_b
    sliders: viser.PointCloudHandle  # parallel base frame
    limbs: viser.LineSegmentsHandle
    platform: viser.FrameHandle  # F_parallel(p)
    tool: viser.IcosphereHandle  # camera frame
    clearance: viser.LineSegmentsHandle
    clearance_label: viser.LabelHandle
    mode_label: viser.LabelHandle
    mode_lamp: viser.IcosphereHandle
    task_path: viser.LineSegmentsHandle  # camera frame
    task_trace: viser.LineSegmentsHandle
    constraint: viser.LineSegmentsHandle
    constraint_label: viser.LabelHandle
    teleop_gizmo: viser.TransformControlsHandle  # tele-surgical: drag it to move the tool (app.motion.gizmo)


def _same_regions(a: Sequence[Region] | None, b: Sequence[Region]) -> bool:
    """The same region objects (the supervisor's ``set_regions`` replaces its list whole, so the
    identity of its elements tells when to redraw; the caller holds ``a``: they cannot be reused)."""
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
    TRACE_HZ = 4.0  # the executed trace is read and resent at most this often (it grows at 30 Hz)
    FINAL_TASK_STATES = ("done", "aborted")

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
        self._registration: tuple[str, RegistrationDrawing] | None = None
        self._registration_handles: dict[str, Any] = {}
        self._bone: tuple[Array, Array, Any, Any] | None = None  # model V, F, frame and mesh handles
        self._task_shown = None  # the task drawn: the current one, else the last one that was
        self._trace_read_at = -np.inf  # time.monotonic() of the last read of its trace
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
        """``T_a``, ``T_b`` of the calibration in force, else the hardware's nominal ones (a real
        robot's adapter has none: the seed's nominal placement, Table 1)."""
        cal = self.runtime.calibration
        hw = self.runtime.hardware.robot
        if cal is not None:
            return cal.T_a, cal.T_b
        if not hasattr(hw, "T_a"):
            from calib_core.simulate import SimulationConfig

            return SimulationConfig().nominal
        return hw.T_a, hw.T_b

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
            wxyz=wxyz(R_right),
            position=t_right * MM,
        )
        q, p = rt.hardware.robot.joints()
        T_a, T_b = self._frames_in_use()
        h: dict[str, Any] = {}  # SceneHandles, as they are made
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
        # Motion: the task's path and trace, the constraint's arrow; hidden until there is one.
        h["task_path"] = sc.add_line_segments(
            "/camera/task/path", np.zeros((1, 2, 3)), PATH_COLOR, thickness=0.002, visible=False
        )
        h["task_trace"] = sc.add_line_segments(
            "/camera/task/trace", np.zeros((1, 2, 3)), NO_RISK_COLOR, thickness=0.004, visible=False
        )
        h["constraint"] = sc.add_line_segments(
            "/camera/constraint", np.zeros((1, 2, 3)), CONSTRAINT_COLORS["held"], thickness=0.004, visible=False
        )
        h["constraint_label"] = sc.add_label(
            "/camera/constraint_label", "", font_screen_scale=0.8, anchor="top-left", visible=False
        )
        h["teleop_gizmo"] = gizmo = sc.add_transform_controls(
            "/camera/teleop_gizmo", scale=0.04, disable_rotations=True, depth_test=False, visible=False
        )
        self.gizmo = GizmoTeleop(self.runtime.motion, self.runtime.clock) if hasattr(self.runtime, "motion") else None
        if self.gizmo is not None:

            async def on_gizmo(event) -> None:  # async: viser keeps the drag's phases in order
                phase = getattr(event, "phase", "update")
                if phase == "start":
                    self.gizmo.start(gizmo.position)
                elif phase == "end":
                    self.gizmo.end()
                else:
                    self.gizmo.moved(gizmo.position)

            gizmo.on_update(on_gizmo)
        self._h = SceneHandles(**h)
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
        self._up, self._robot_view = up, (position, look_at)  # a registration's view, and back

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

        with gui.add_folder("Registration", order=3):
            self.gui_registration = gui.add_markdown("No registration shown.")
            self.gui_reg_magnification = gui.add_dropdown(
                "Fiducial residual ×",
                MAGNIFICATIONS,
                initial_value="30",
                hint="Fiducial and check-point residual vectors drawn this many times longer",
            )
            self.gui_reg_view = gui.add_button("View the bone", hint="Frame the registered bone")

        with gui.add_folder("Motion", order=4):
            self.gui_motion = gui.add_markdown("No task.")

        @self.gui_magnification.on_update
        def _(_event) -> None:
            self._redraw_residuals()

        @self.gui_reg_magnification.on_update
        def _(_event) -> None:
            self._redraw_registration_residuals()

        @self.gui_reg_view.on_click
        def _(_event) -> None:
            reg = self._registration
            if reg is not None:
                self._look(*self._registration_view(reg[1]), initial=False)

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
                    PREDICTED_COLOR,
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

    # ------------------------------------------------------------------------- registration
    @property
    def registration(self) -> str | None:
        """The label of the registration shown, or None."""
        reg = self._registration
        return None if reg is None else reg[0]

    @property
    def drawn_registration(self) -> RegistrationDrawing | None:
        """What is drawn of the registration shown (camera frame, mm), or None."""
        reg = self._registration
        return None if reg is None else reg[1]

    def show_registration(
        self, payload: dict, vertices: Array | None = None, faces: Array | None = None, *, label: str | None = None
    ) -> None:
        """Show a registration (``payload``: ``POST /registrations``' answer, see
        :func:`~.geometry.registration_drawing`) with its bone mesh (``vertices`` (V, 3) mm,
        ``faces`` (F, 3), model frame; None: no mesh) in the camera frame, replacing any earlier
        one; the browsers' cameras turn to it when it is the first shown or its bone is another
        (not at a re-fit of the same one). Raises ValueError (nothing changed) for a
        payload it cannot draw."""
        d = registration_drawing(payload, vertices, faces)  # raises here, before anything is removed
        if label is None:
            label = f"registration {payload.get('id', '?')} ({payload.get('state', 'unsaved')})"
        sc = self.server.scene
        f32 = lambda a: (np.asarray(a) * MM).astype(np.float32)  # noqa: E731 - mm to scene metres
        with self._lock, self.server.atomic():
            first = self._registration is None
            self._remove_registration_nodes()
            self._registration = (str(label), d)
            h: dict[str, Any] = {}
            new_view = self._place_bone(d, vertices, faces) or first

            def cloud(name: str, points, colors, size: float, shape: str):
                return sc.add_point_cloud(
                    f"/camera/registration/{name}",
                    f32(points),
                    colors,
                    point_size=size,
                    point_shape=shape,
                    precision="float32",
                )

            h["measured"] = cloud("measured", d.fiducials_measured, d.fiducial_colors, 0.004, "circle")
            h["predicted"] = cloud("predicted", d.fiducials_predicted, PREDICTED_COLOR, 0.003, "diamond")
            segs, colors = self._residual_pairs(d.fiducials_measured, d.fiducials_predicted, d.fiducial_colors)
            h["residuals"] = sc.add_line_segments("/camera/registration/residuals", segs, colors, thickness=0.0015)
            for i, name in enumerate(d.fiducial_names):
                err = d.fiducial_errors_mm[i]
                text = f"{name} excluded, {err:.2f} mm" if d.excluded[i] else f"{name} {err:.2f} mm"
                h[f"fiducial_label/{i}"] = sc.add_label(
                    f"/camera/registration/fiducial_labels/{i}",
                    text,
                    position=d.fiducials_measured[i] * MM,
                    font_screen_scale=0.7,
                    anchor="bottom-left",
                )
            if d.surface_points is not None:
                colors = d.surface_colors if d.surface_colors is not None else (0, 140, 255)
                h["surface"] = cloud("surface", d.surface_points, colors, 0.002, "circle")
            for i, t in enumerate(d.targets):
                h[f"target/{i}"] = sc.add_icosphere(
                    f"/camera/registration/targets/{i}",
                    radius=t.radius_mm * MM,
                    color=TRE_COLOR,
                    opacity=0.45,
                    subdivisions=3,
                    position=t.centre * MM,
                )
                scale = f" (sphere ×{d.tre_scale})" if d.tre_scale != 1 else ""
                h[f"target_label/{i}"] = sc.add_label(
                    f"/camera/registration/target_labels/{i}",
                    f"{t.name}: TRE {t.rms_mm:.2f} mm{scale}",
                    position=t.centre * MM,
                    font_screen_scale=0.8,
                    anchor="top-left",
                )
            if len(d.check_measured):
                h["check_measured"] = cloud("check_measured", d.check_measured, d.check_colors, 0.004, "square")
                h["check_predicted"] = cloud("check_predicted", d.check_predicted, PREDICTED_COLOR, 0.003, "diamond")
                csegs, ccolors = self._residual_pairs(d.check_measured, d.check_predicted, d.check_colors)
                h["check_lines"] = sc.add_line_segments(
                    "/camera/registration/check_lines", csegs, ccolors, thickness=0.0015
                )
                for i, name in enumerate(d.check_names):
                    h[f"check_label/{i}"] = sc.add_label(
                        f"/camera/registration/check_labels/{i}",
                        f"{name} check {d.check_errors_mm[i]:.2f} mm",
                        position=d.check_measured[i] * MM,
                        font_screen_scale=0.7,
                        anchor="bottom-right",
                    )
            self._registration_handles = h
            self.gui_registration.content = registration_markdown(str(label), payload, d)
            if new_view:  # a first registration or another bone: the cameras turn to it (not at each re-fit)
                self._look(*self._registration_view(d), initial=True)

    def _place_bone(self, d: RegistrationDrawing, vertices: Array | None, faces: Array | None) -> bool:
        """The bone mesh in its model frame under ``/camera/registration_bone``, posed at
        ``T_camera_model``: a re-fit or an accept of the same model moves the frame; only a
        different model sends its mesh (50 000 triangles) again. True if it was sent."""
        if vertices is None:
            self._remove_bone()
            return False
        V, F = np.asarray(vertices, dtype=float), np.asarray(faces)
        bone = self._bone
        if bone is None or not (np.array_equal(bone[0], V) and np.array_equal(bone[1], F)):
            self._remove_bone()
            sc = self.server.scene
            frame = sc.add_frame("/camera/registration_bone", show_axes=True, axes_length=0.03, axes_radius=0.001)
            # Translucent: the fiducials (bone screws) sit on the surface, half of them behind it.
            mesh = sc.add_mesh_simple(
                "/camera/registration_bone/mesh",
                (V * MM).astype(np.float32),
                F,
                color=BONE_COLOR,
                opacity=0.55,
                side="double",
            )
            bone = self._bone = (V.copy(), F.copy(), frame, mesh)
            sent = True
        else:
            sent = False
        T = d.T_camera_model
        bone[2].wxyz, bone[2].position = wxyz(T[:3, :3]), T[:3, 3] * MM
        return sent

    def _remove_bone(self) -> None:
        if self._bone is not None:
            self._bone[3].remove()
            self._bone[2].remove()
            self._bone = None

    def clear_registration(self) -> None:
        """Remove the registration from the scene; new browsers open on the robot again."""
        with self._lock, self.server.atomic():
            self._remove_registration_nodes()
            self._remove_bone()
            self._registration = None
            self.gui_registration.content = "No registration shown."
            cam0 = self.server.initial_camera
            cam0.position, cam0.look_at = self._robot_view

    def _remove_registration_nodes(self) -> None:
        for handle in self._registration_handles.values():
            handle.remove()
        self._registration_handles = {}

    def _registration_view(self, d: RegistrationDrawing) -> tuple[Array, Array]:
        """The bone framed from across it from the robot's base (the arm stands behind it)."""
        T_a, _ = self._frames_in_use()
        return registration_view(d, self.server.initial_camera.fov, self._up, avoid=T_a[:3, 3] * MM)

    def _look(self, position: Array, look_at: Array, *, initial: bool) -> None:
        """Turn every connected browser's camera (and, if ``initial``, that of browsers to come) to
        look at ``look_at`` from ``position`` (scene units)."""
        cams = [c.camera for c in self.server.get_clients().values()]
        if initial:
            cams.append(self.server.initial_camera)
        for cam in cams:
            cam.position = position
            cam.look_at = look_at

    def _residual_pairs(self, measured: Array, predicted: Array, colors: Array) -> tuple[Array, Array]:
        """Residual segments ``(N, 2, 3)`` m (measured → mapped model point, at the registration
        panel's magnification) and their colours ``(N, 2, 3)`` uint8: fiducials and check points."""
        segs = residual_segments(measured, predicted, float(self.gui_reg_magnification.value)) * MM
        return segs.astype(np.float32), np.repeat(colors[:, None, :], 2, axis=1)

    def _redraw_registration_residuals(self) -> None:
        with self._lock, self.server.atomic():
            reg = self._registration
            if reg is None:
                return
            h = self._registration_handles
            d = reg[1]
            h["residuals"].points, h["residuals"].colors = self._residual_pairs(
                d.fiducials_measured, d.fiducials_predicted, d.fiducial_colors
            )
            if "check_lines" in h:
                h["check_lines"].points, h["check_lines"].colors = self._residual_pairs(
                    d.check_measured, d.check_predicted, d.check_colors
                )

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
            ("motion", self._plan_motion),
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
            ops.append(partial(_assign, h.serial_base, wxyz=wxyz(T_a[:3, :3]), position=T_a[:3, 3] * MM))
        if self._changed("robot", "arm", q, T_b):
            pts = arm_points(robot.serial, q, T_b) * MM
            ops.append(partial(_assign, h.arm_links, points=polyline_segments(pts)))
            ops.append(partial(_assign, h.arm_joints, points=pts))
        if self._changed("robot", "parallel_base", q, T_a, T_b):
            T = robot.parallel_base_to_camera(q, T_a, T_b)
            ops.append(partial(_assign, h.parallel_base, wxyz=wxyz(T[:3, :3]), position=T[:3, 3] * MM))
        if self._changed("robot", "triglide", p):
            d = triglide_drawing(robot.parallel, p)
            ops.append(partial(_assign, h.sliders, points=d.sliders * MM))
            ops.append(partial(_assign, h.limbs, points=d.limbs * MM))
            ops.append(partial(_assign, h.platform, position=d.platform_origin * MM))
        if self._changed("robot", "mode_anchor", T_a):
            up = T_a[:3, :3] @ np.array([0.0, 0.0, 1.0])
            anchor = (T_a[:3, 3] + self.MODE_LABEL_HEIGHT_MM * up) * MM
            ops.append(partial(_assign, h.mode_label, position=anchor))
            ops.append(partial(_assign, h.mode_lamp, position=anchor - 0.03 * up))
        return ops

    def _plan_regions(self, s: dict) -> list[Callable[[], None]]:
        regions = self.runtime.supervisor.regions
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
                ops += [partial(_assign, handle, visible=False) for handle in (h.tool, h.clearance, h.clearance_label)]
                ops.append(partial(_assign, self.gui_tool, content="No tracked tool."))
            return ops
        p = np.asarray(pos, dtype=float)
        regions = self._regions_drawn or []
        key = (name, self._regions_version)
        moved = last.get("p") is None or np.linalg.norm(p - last["p"]) > self.TOOL_DEADBAND_MM
        refresh = moved or last.get("nearest") != key
        if refresh:
            last["p"], last["nearest"], last["shown"] = p, key, True
            ops.append(partial(_assign, h.tool, position=p * MM, visible=True))
            # The region the supervisor's clearance names (names need not be unique: the nearest of
            # those); only those are measured again, not every region (100 meshes: ~30 ms a frame).
            found = nearest_region([r for r in regions if r.name == name], p)
            if found is not None:
                seg = np.array([[p, found[0].nearest_point(p)]]) * MM
                ops.append(partial(_assign, h.clearance, points=seg, visible=True))
                ops.append(partial(_assign, h.clearance_label, position=seg[0].mean(axis=0), visible=True))
            else:  # drawn regions and the status disagree for a frame (a change in flight)
                ops.append(partial(_assign, h.clearance, visible=False))
                ops.append(partial(_assign, h.clearance_label, visible=False))
        if self._changed("tool", "risk", risk):
            refresh = True
            color = risk_color(risk)
            ops.append(partial(_assign, h.tool, color=color))
            ops.append(partial(_assign, h.clearance, colors=np.array(color, dtype=np.uint8)))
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
                ops.append(partial(_assign, h.clearance_label, text=text))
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
            partial(_assign, h.mode_label, text=f"mode: {mode}"),
            partial(_assign, h.mode_lamp, color=MODE_COLORS.get(mode, (90, 90, 90))),
        ]

    def _plan_motion(self, s: dict) -> list[Callable[[], None]]:
        """The current task's path and trace, and the teleoperation's constraint (nothing without
        the runtime's motion controller)."""
        motion = getattr(self.runtime, "motion", None)
        if motion is None:
            return []
        return self._plan_task(motion) + self._plan_constraint(motion) + self._plan_gizmo()

    def _plan_task(self, motion) -> list[Callable[[], None]]:
        h, ops = self._h, []
        task = motion.current_task() or self._task_shown  # a finished task stays drawn until the next runs
        if task is None:
            return []
        if task is not self._task_shown:
            self._task_shown, self._trace_read_at = task, -np.inf
        tid = getattr(task, "id", None)
        path = np.asarray(task.path_camera, dtype=float).reshape(-1, 3)
        if self._changed("motion", "path", tid, len(path)) and len(path) >= 2:
            ops.append(
                partial(_assign, h.task_path, points=(polyline_segments(path) * MM).astype(np.float32), visible=True)
            )
        state = getattr(task, "state", None)
        now = time.monotonic()
        # The trace at a few Hz; once the task is over, read one last time and then left alone.
        over = state in self.FINAL_TASK_STATES and self._last["motion"].get("trace_final") == (tid, state)
        if over or now - self._trace_read_at < 1.0 / self.TRACE_HZ:
            return ops
        self._trace_read_at = now
        trace = motion.trace(tid)  # a copy, taken under the controller's lock
        measured, errors = trace["measured_mm"], trace["error_mm"]
        if not self._changed("motion", "trace", tid, len(measured), state):
            return ops
        if state in self.FINAL_TASK_STATES:
            self._last["motion"]["trace_final"] = (tid, state)
        segs, colors = trace_segments(measured, errors)
        if len(segs):
            ops.append(
                partial(_assign, h.task_trace, points=(segs * MM).astype(np.float32), colors=colors, visible=True)
            )
        else:
            ops.append(partial(_assign, h.task_trace, visible=False))
        ops.append(partial(_assign, self.gui_motion, content=task_markdown(task, errors)))
        return ops

    def _plan_constraint(self, motion) -> list[Callable[[], None]]:
        """In tele-surgical mode, the constraint when it acts: the regions it names highlighted, an
        arrow at the tool along the nearest one's normal. Hidden otherwise."""
        h, ops = self._h, []
        status = motion.teleop_status() if self.runtime.supervisor.mode.value == "tele_surgical" else {}
        c = status.get("constraint") or {}
        kind = c.get("status")
        active = tuple(sorted(c.get("active") or ())) if kind in ("constrained", "held") else ()
        if self._changed("motion", "active", active, self._regions_version):
            ops.append(partial(self._highlight_regions, set(active)))
        tool = self.runtime.supervisor.tool_position() if active else None
        arrow, region = None, None
        if tool is not None:
            found = nearest_region([r for r in (self._regions_drawn or []) if r.name in active], np.asarray(tool))
            if found is not None:
                region = found[0]
                arrow = constraint_arrow(np.asarray(tool, dtype=float), region)
        if arrow is None:
            if self._changed("motion", "arrow", None):
                ops += [partial(_assign, x, visible=False) for x in (h.constraint, h.constraint_label)]
            return ops
        # To a tenth of a millimetre: tracking jitter does not resend the arrow every frame.
        if self._changed("motion", "arrow", np.round(arrow, 1), kind, active):
            color = np.array(CONSTRAINT_COLORS[kind], dtype=np.uint8)
            power = "" if c.get("power_enabled", True) else ", tool power OFF"
            ops.append(
                partial(_assign, h.constraint, points=(arrow[None] * MM).astype(np.float32), colors=color, visible=True)
            )
            ops.append(
                partial(
                    _assign,
                    h.constraint_label,
                    position=arrow[1] * MM,
                    text=f"{kind} by {', '.join(active)}{power}",
                    visible=True,
                )
            )
        return ops

    def _plan_gizmo(self) -> list[Callable[[], None]]:
        """The drag gizmo: shown in tele-surgical mode; while not dragged it sits at the tool; while
        dragged (and held still) the operator's presence is renewed (the teleop watchdog)."""
        g = self.gizmo
        if g is None:
            return []
        tele = self.runtime.supervisor.mode.value == "tele_surgical"
        if not tele and g.dragging:
            g.end()
        if g.dragging:
            g.heartbeat()
            return []
        ops = []
        if self._changed("motion", "gizmo_visible", tele):
            ops.append(partial(_assign, self._h.teleop_gizmo, visible=tele))
        tool = self.runtime.supervisor.tool_position() if tele else None
        if tool is not None and self._changed("motion", "gizmo_at", np.round(np.asarray(tool), 1)):
            ops.append(partial(_assign, self._h.teleop_gizmo, position=np.asarray(tool, float) * MM))
        return ops

    def _highlight_regions(self, active: set[str]) -> None:
        """The drawn regions named in ``active`` in the highlight colour, the others in their own
        (runs inside the frame, after a redraw of the regions planned in the same frame)."""
        for region, handle in zip(self._regions_drawn or [], self._region_handles, strict=False):
            handle.color = REGION_ACTIVE_COLOR if region.name in active else REGION_COLOR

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


def registration_markdown(label: str, payload: dict, d: RegistrationDrawing) -> str:
    """The panel's lines about the registration shown: FRE, FLE, surface, TRE, check points, legend."""

    def mm(v) -> str:
        return "—" if v is None else f"{float(v):.2f} mm"

    n, n_ex = len(d.excluded), int(d.excluded.sum())
    lines = [
        f"**{_md_escape(label)}** ({_md_escape(str(payload.get('method', '')))}): FRE {mm(payload.get('fre_mm'))} "
        f"over {n - n_ex} fiducials" + (f" ({n_ex} excluded)" if n_ex else "") + f", FLE {mm(payload.get('fle_mm'))}",
    ]
    surface = payload.get("surface")
    if surface:
        lines.append(f"Surface: RMS {mm(surface.get('rms_mm'))}, max {mm(surface.get('max_mm'))}")
    if d.targets:
        tre = ", ".join(f"{_md_escape(t.name)} {t.rms_mm:.2f} mm" for t in d.targets)
        lines.append(f"Predicted TRE: {tre} (spheres ×{d.tre_scale})")
    if len(d.check_errors_mm):
        lines.append(f"Check points: {', '.join(f'{e:.2f}' for e in d.check_errors_mm)} mm")
    green, red = d.thresholds_mm
    lines.append(f"Colour: green < {green:.2f} mm → amber → red > {red:.2f} mm; grey: excluded")
    return "  \n".join(lines)


def task_markdown(task, errors: Sequence[float | None]) -> str:
    """The panel's line about the task drawn: id, name, state and phase, progress, and the tracking
    error over its trace (RMS, max, samples)."""
    e = np.array([v for v in errors if v is not None], dtype=float)
    e = e[np.isfinite(e)]
    name = getattr(task, "name", "") or ""
    phase = getattr(task, "phase", None)
    progress = getattr(task, "progress", None)
    head = f"**Task {_md_escape(str(getattr(task, 'id', '?')))}**" + (f" {_md_escape(name)}" if name else "")
    head += f" ({_md_escape(str(getattr(task, 'state', '?')))}" + (f", {_md_escape(str(phase))}" if phase else "") + ")"
    if isinstance(progress, int | float):
        head += f" {100 * progress:.0f} %"
    err = (
        f"tracking error RMS {np.sqrt(np.mean(e**2)):.3f} mm, max {e.max():.3f} mm over {len(e)} samples"
        if len(e)
        else "no tracking samples yet"
    )
    return f"{head}  \n{err}  \nPath blue; trace green → amber → red at ≥ 0.8 mm"


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and np.array_equal(a, b)
    return a == b


def _assign(handle, **props) -> None:
    for name, value in props.items():
        setattr(handle, name, value)
