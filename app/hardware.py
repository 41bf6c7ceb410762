"""The device interface: where a lab plugs its hardware (docs/hardware.md), and the simulator.

The service talks to four kinds of device, each behind a :class:`typing.Protocol` here:

- the robot (:class:`Robot`): joint readings, motion commands, stop, in-position, heartbeat and
  fault; a real one is :class:`app.devices.scorbot.ScorbotRobot` (a SCORBOT controller in ACL over
  a serial port), the simulated one :class:`SimulatedRobot`;
- the stereo camera (:class:`Camera`): its calibration and the newest frame pair; a real one is
  :class:`SourceCamera` over any :func:`calib_core.vision.tracking.open_source` spec (two UVC
  cameras by index, one side-by-side stream, a folder of pairs);
- the surgeon's handles (:class:`Handles`): engaged + heartbeat (simulated only in this build);
- a hand controller (:class:`HandController`): absolute hand positions for teleoperation.

Units and frames: joints in rad (revolute) or mm (prismatic, the triglide's sliders); positions
in mm, camera frame; times on the runtime's ``clock`` (``time.monotonic``, or the simulator's
stepped time). Threading: the runtime's tick thread calls the robot's methods 50 times a second
and requests (captures, tasks) call them too: every method must be thread-safe and quick (no
serial round trip inside ``joints()``: an adapter polls in its own thread and answers from the
last reading). ``--sim`` uses the simulated hybrid robot (the seed's Table 1 truth for ``T_a``,
``T_b``; a built arm's kinematic errors and backlash, ``Settings.sim_arm_errors``), the simulated
stereo rig rendering the chessboard through :mod:`calib_core.vision.render` (so tracking and
capture run the real front end on real pixels), and simulated handles driven by the API. Without
``--sim``, :func:`make_hardware` builds the configured devices or refuses in one line naming what
is missing.
"""

from __future__ import annotations

import functools
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from app.history import History
from calib_core.errors import InputError
from calib_core.robot import HybridRobot
from calib_core.se3 import Array
from calib_core.simulate import SimulationConfig
from calib_core.vision.camera import StereoCamera, default_stereo_camera
from calib_core.vision.tracking import StereoFrame
from calib_core.workspace import IN_IMAGES, TRACKABLE_VIEW, sample_poses, visible


def simulator_truth() -> tuple[Array, Array]:
    """The simulated robot's true ``T_a``, ``T_b`` (4, 4) each: the seed's identified values (Table 1)."""
    truth = SimulationConfig()
    return truth.T_a, truth.T_b


class HardwareError(RuntimeError):
    """A device cannot be used (not configured, not reachable)."""


@dataclass(frozen=True)
class HandReading:
    """One sample of a hand controller (a haptic arm, a tracked stylus, an OpenIGTLink transform
    stream): its tip ``position_mm`` (3,) in axes aligned with the camera frame (the device's own
    registration to the camera is the adapter's), the deadman and the clutch, a sequence number
    that grows with every new sample, and its time on the runtime's clock (s)."""

    seq: int
    time: float
    position_mm: Array
    deadman: bool
    clutch: bool = False


class HandController(Protocol):
    """A device that streams the surgeon's hand (absolute positions): ``read()`` the newest
    sample, or None while it has none; a failed read raises (teleoperation then holds, latched)."""

    def read(self) -> HandReading | None: ...


class Robot(Protocol):
    """The hybrid robot's controller. Joints are ``(q_serial (n,), q_parallel (3,))``: the arm's
    joints in rad (mm for a prismatic one), the triglide's sliders in mm, in the model's order and
    zero (:mod:`calib_core.robot`); an adapter converts from its encoders.

    The supervisor's side: the runtime feeds ``joints()`` and ``heartbeat()`` / ``fault()`` to it
    every tick; a heartbeat older than ``SupervisorConfig.robot_heartbeat_timeout_s`` or a fault
    latches ``fault`` (event ``robot_fault``, audited with the reason), as the e-stop does. When
    motion stops being permitted (standby, fault, a hold) the runtime calls ``stop()`` inside the
    supervisor's event: it must not block on the device (send and return)."""

    def joints(self) -> tuple[Array, Array]:
        """The encoders now (the last reading), ``(q_serial (n,) rad, q_parallel (3,) mm)``."""
        ...

    def check_target(self, q_serial: Array, q_parallel: Array) -> None:
        """Raise :class:`calib_core.errors.InputError` for joints off the limits or the stroke."""
        ...

    def command(self, q_serial: Array, q_parallel: Array) -> None:
        """Move there along the straight joint path (every joint arriving together); returns at
        once. A newer command replaces one not yet carried out. Checked as ``check_target``."""
        ...

    def stop(self) -> None:
        """Hold where it is, now; returns at once (it never waits for the device)."""
        ...

    def at(self, q_serial: Array, q_parallel: Array) -> bool:
        """Whether the encoders are at those joints (to the device's in-position window)."""
        ...

    @property
    def moving(self) -> bool:
        """Whether a commanded target is not reached yet."""
        ...

    def step(self, dt: float) -> None:
        """A simulator's motion over ``dt`` s; a real controller moves by itself (no-op)."""
        ...

    def heartbeat(self) -> float | None:
        """The time (runtime clock, s) of the device's last good reply; None before the first."""
        ...

    def fault(self) -> str | None:
        """Why the robot cannot be driven now (port gone, a controller error), or None."""
        ...


class Camera(Protocol):
    """The stereo camera: ``camera`` its calibration (:class:`StereoCamera`, mm, left camera
    frame), ``alive`` False when it delivers nothing, ``grab()`` the newest pair stamped with its
    capture time (runtime clock), or None (no frame)."""

    camera: StereoCamera
    alive: bool

    def grab(self) -> StereoFrame | None: ...


class Handles(Protocol):
    """The surgeon's handles: ``heartbeat()`` is ``(engaged, time)`` while the device reports, else
    None; the supervisor releases tele-surgical when it is older than ``heartbeat_timeout_s``."""

    engaged: bool

    def heartbeat(self) -> tuple[bool, float] | None: ...


SERIAL_BACKLASH_DEG = 0.1  # issue 12's play at scale 1: serial joints (deg)
PARALLEL_BACKLASH_MM = 0.01  # and the triglide's sliders (mm)
CAMERA_LATENCY_S = 0.03  # stepped time: a pose reaches the service this long after its capture
HISTORY_STEPS = 64  # the outputs' last steps kept (1.3 s at the 50 Hz tick): well over the latency


class Backlash:
    """A deadband of width ``play`` (per joint; rad or mm) between motor and output: the output
    follows the motor only once the motor has taken up the play, so after a reversal the motor
    moves ``play`` before the output moves at all, and then the output lags by ``play`` against
    the other direction. Starts in the middle of the play (output = motor)."""

    def __init__(self, play: Array, motor: Array):
        self.play = np.asarray(play, float)
        self.output = np.array(motor, float)

    def update(self, motor: Array) -> Array:
        """The output (a copy) for the new motor position (same shape as ``play``)."""
        half = self.play / 2
        self.output = np.clip(self.output, motor - half, motor + half)
        return self.output.copy()


def joint_backlash(q_serial: Array, q_parallel: Array, arm_errors: float) -> tuple[Backlash, Backlash]:
    """The serial joints' and the sliders' backlash at ``arm_errors`` times issue 12's play,
    centred at the motor positions ``q_serial`` (n,) rad and ``q_parallel`` (3,) mm."""
    serial = np.full(len(q_serial), np.deg2rad(SERIAL_BACKLASH_DEG) * arm_errors)
    return Backlash(serial, q_serial), Backlash(np.full(3, PARALLEL_BACKLASH_MM * arm_errors), q_parallel)


class SimulatedRobot:
    """Joints that move toward a commanded target at bounded speed (rad/s, mm/s).

    ``arm_errors`` (a scale; 0: a perfect arm, 1: issue 12's magnitudes) makes the simulator a
    built robot's: its true serial arm is :func:`calib_core.simulate.true_robot` (joint zeros
    off 0.5°, axes tilted 0.2° and shifted 1 mm, a fixed draw) and every joint has backlash
    (:data:`SERIAL_BACKLASH_DEG`, :data:`PARALLEL_BACKLASH_MM`), all times the scale. The
    encoders (:meth:`joints`, what :meth:`at` and the controller see) read the *motor* side;
    :meth:`outputs` (what moves the platform) and :meth:`true_platform_pose` (the true arm at the
    outputs: what the camera renders, ``/sim/truth``) the output side. ``model`` stays the
    nominal robot (limits, the controller's kinematics); ``true_model`` is the built one. The
    outputs' last :data:`HISTORY_STEPS` steps are kept, stamped with ``clock``
    (:meth:`outputs_at`: what a camera with latency shows)."""

    def __init__(
        self,
        robot: HybridRobot,
        T_a: Array,
        T_b: Array,
        *,
        seed: int = 7,
        arm_errors: float = 0.0,
        clock: Callable[[], float] = time.monotonic,
    ):
        from calib_core.simulate import true_robot

        self.model, self.T_a, self.T_b, self.clock = robot, T_a, T_b, clock
        self.arm_errors = float(arm_errors)
        self.true_model = true_robot(robot, self.arm_errors)
        view = TRACKABLE_VIEW.seen_by(default_stereo_camera())
        q, p = sample_poses(self.true_model, 1, view=view, T_a=T_a, T_b=T_b, rng=np.random.default_rng(seed))
        self._q, self._p = q[0].copy(), p[0].copy()
        self.home = (self._q.copy(), self._p.copy())
        self._backlash = joint_backlash(self._q, self._p, self.arm_errors)
        self._out = (self._q.copy(), self._p.copy())
        self._history = History(maxlen=HISTORY_STEPS)  # the outputs by time (the camera's latency)
        self._history.append(clock(), *self._out)
        self._target: tuple[Array, Array] | None = None
        self._lock = threading.Lock()
        self.joint_speed_rad_s = 1.2
        self.stroke_speed_mm_s = 50.0

    def joints(self) -> tuple[Array, Array]:
        """The encoders: the motor positions ``(q_serial (n,) rad, q_parallel (3,) mm)``."""
        with self._lock:
            return self._q.copy(), self._p.copy()

    def outputs(self) -> tuple[Array, Array]:
        """Where the joints' outputs are (the motors less the backlash): what the platform follows."""
        with self._lock:
            return self._out[0].copy(), self._out[1].copy()

    def outputs_at(self, t: float) -> tuple[Array, Array]:
        """The outputs at time ``t`` of ``clock``: linear between steps, the oldest kept before them."""
        q, p = self._history.at(t)
        return q.copy(), p.copy()

    def check_target(self, q_serial: Array, q_parallel: Array) -> None:
        """Raise :class:`InputError` for joint values off the limits or the stroke."""
        self.model.serial.check_limits(np.asarray(q_serial, float), label="q_serial")
        self.model.parallel.check_stroke(np.asarray(q_parallel, float), label="q_parallel")

    def command(self, q_serial: Array, q_parallel: Array) -> None:
        """Move to the joint values (checked against limits and stroke: :class:`InputError`)."""
        self.check_target(q_serial, q_parallel)
        with self._lock:
            self._target = (np.array(q_serial, float), np.array(q_parallel, float))

    def at(self, q_serial: Array, q_parallel: Array, *, tol: float = 1e-9) -> bool:
        """Whether the joints (encoders) are at ``(q_serial, q_parallel)`` (rad, mm; to ``tol``)."""
        q, p = self.joints()
        return bool(np.all(np.abs(q - q_serial) <= tol) and np.all(np.abs(p - q_parallel) <= tol))

    def stop(self) -> None:
        """Hold where it is (the supervisor left a mode that moves)."""
        with self._lock:
            self._target = None

    @property
    def moving(self) -> bool:
        return self._target is not None

    def heartbeat(self) -> float | None:
        """The simulator always answers: now."""
        return self.clock()

    def fault(self) -> str | None:
        return None

    def step(self, dt: float) -> None:
        """Advance along the straight line in joint space (every joint arrives at the same time),
        at the speed of the slowest joint's limit — the path the capture planner checked; the
        outputs follow through the backlash and are recorded at ``clock()``."""
        with self._lock:
            if self._target is not None:
                tq, tp = self._target
                dq, dp = tq - self._q, tp - self._p
                remaining = max(
                    float(np.max(np.abs(dq))) / self.joint_speed_rad_s,
                    float(np.max(np.abs(dp))) / self.stroke_speed_mm_s,
                )
                if remaining <= dt:
                    self._q, self._p, self._target = tq.copy(), tp.copy(), None
                else:
                    f = dt / remaining
                    self._q, self._p = self._q + f * dq, self._p + f * dp
                self._out = (self._backlash[0].update(self._q), self._backlash[1].update(self._p))
            self._history.append(self.clock(), *self._out)  # standing still too: no blend across a start

    def true_platform_pose(self) -> Array:
        """``T_camera_platform`` (4, 4) of the true robot at the outputs (mm)."""
        q, p = self.outputs()
        return self.true_model.forward(q, p, self.T_a, self.T_b)


class SimulatedImages:
    """What the simulated stereo rig sees of the simulated robot at given joints: the chessboard
    rendered by :class:`calib_core.vision.render.LiveRenderer` where it lies inside both images,
    a plain background elsewhere. The last joints' platform pose and visibility are kept, so a
    robot standing still costs only the rendering (fresh noise on the same board)."""

    def __init__(self, model: HybridRobot, T_a: Array, T_b: Array, camera: StereoCamera, *, seed: int, occluders=()):
        from calib_core.vision.render import LiveRenderer, charuco_texture

        self.model, self.T_a, self.T_b, self.camera = model, T_a, T_b, camera
        square = float(np.linalg.norm(model.pattern[1] - model.pattern[0]))  # row-major grid
        # A ChArUco board, with the simulated hands over it (polygons, board mm); else the chessboard.
        texture = None if model.charuco is None else charuco_texture(model.charuco, occluders=tuple(occluders))
        self._renderer = LiveRenderer(
            camera,
            model.pattern_rows,
            model.pattern_cols,
            square,
            seed=seed,
            texture=texture,
            printed_face=model.printed_face,
        )
        self._view = IN_IMAGES.seen_by(camera)
        w, h = camera.image_size
        self._blank = np.full((h, w), 40, np.uint8)
        self._last: tuple[Array, Array | None] | None = None  # (joints, platform pose if visible)

    def pair(self, q_serial: Array, q_parallel: Array) -> tuple[np.ndarray, np.ndarray]:
        """The left and right images (uint8) with the robot at ``(q_serial, q_parallel)``."""
        q = np.concatenate([q_serial, q_parallel])
        if self._last is None or not np.array_equal(q, self._last[0]):
            T = self.model.forward(q_serial, q_parallel, self.T_a, self.T_b)
            self._last = (q, T if visible(self.model, T[None], self._view)[0] else None)
        T = self._last[1]
        if T is None:
            return self._blank, self._blank.copy()
        return self._renderer.render_pair(T)


class SimulatedCamera:
    """The simulator's stereo rig looking at the simulated robot's chessboard."""

    def __init__(
        self,
        robot: SimulatedRobot,
        camera: StereoCamera | None = None,
        *,
        seed: int = 3,
        clock: Callable[[], float] = time.monotonic,
        occluders=(),  # simulated hands over a ChArUco board: polygons (K, 2), board mm
    ):
        self.robot, self.clock = robot, clock
        self.camera = camera or default_stereo_camera()
        model = getattr(robot, "true_model", robot.model)  # it sees the built arm, not the nominal one
        self._images = SimulatedImages(model, robot.T_a, robot.T_b, self.camera, seed=seed, occluders=occluders)
        self._lock = threading.Lock()  # the renderer's generator is not thread-safe
        self.alive = True  # False: a dead camera (no frames)

    def grab(self, *, age_s: float = 0.0) -> StereoFrame | None:
        """The newest pair; with ``age_s``, the one captured ``age_s`` ago (stamped then): the
        frame a camera with that latency delivers now. Rendered at the joints' outputs."""
        if not self.alive:
            return None
        t = self.clock() - age_s
        q, p = self.robot.outputs_at(t)
        with self._lock:
            left, right = self._images.pair(q, p)
        return StereoFrame(left, right, t)


class SimulatedHandles:
    """The surgeon's two handles: engaged or not, and a heartbeat while the device is alive."""

    def __init__(self, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.engaged = False
        self.alive = True
        self.clock = clock

    def heartbeat(self) -> tuple[bool, float] | None:
        return (self.engaged, self.clock()) if self.alive else None


@functools.cache
def simulated_patient():
    """The simulator's patient: :class:`calib_core.anatomy.phantom.Patient` in its default pose
    (a ~50 000-triangle bone ~800 mm before the camera, 6 fiducials, known ``T_camera_model``).
    Built once per process, on first use (~1.5 s)."""
    from calib_core.anatomy.phantom import Patient

    return Patient()


class SourceCamera:
    """A real stereo camera: frames from a :func:`calib_core.vision.tracking.open_source` spec
    (``device:0,1`` two UVC cameras, ``device:0`` one side-by-side stream, ``folder:PATH`` pairs
    of images), its calibration from a stereo file (:meth:`StereoCamera.load`). The source is
    opened on the first :meth:`grab` (captures); tracking opens its own in its process."""

    def __init__(self, spec: str, camera: StereoCamera):
        self.spec, self.camera = spec, camera
        self.alive = True
        self._source = None
        self._lock = threading.Lock()

    def grab(self) -> StereoFrame | None:
        from calib_core.vision.tracking import open_source

        with self._lock:
            if self._source is None:
                self._source = open_source(self.spec)
            return self._source.read()

    def close(self) -> None:
        with self._lock:
            if self._source is not None:
                self._source.close()
                self._source = None


class NoHandles:
    """No handles device: never a heartbeat. ``tele_surgical`` needs the handles' heartbeat, so it
    cannot be entered by request, and a takeover (always accepted) holds in ``standby`` at the next
    tick (``heartbeat_lost``): the robot stops rather than follow a surgeon it cannot hear."""

    def __init__(self) -> None:
        self.engaged = False

    def heartbeat(self) -> tuple[bool, float] | None:
        return None


@dataclass
class Hardware:
    robot: Robot
    camera: Camera
    handles: Handles
    simulated: bool
    patient_factory: Callable[[], object] | None = None  # the simulated patient (its truth), built on demand
    # A hand controller driving teleoperation (absolute positions); None: POST /teleop and the
    # WebSocket's delta messages drive it.
    hand: HandController | None = None

    def close(self) -> None:
        """Release the devices (a serial port, a camera); the simulator's have nothing to release."""
        for device in (self.robot, self.camera):
            close = getattr(device, "close", None)
            if close is not None:
                close()

    @property
    def patient(self):
        """The simulated patient (``calib_core.anatomy.phantom.Patient``, with its true
        ``T_camera_model``), or None without the simulator."""
        return None if self.patient_factory is None else self.patient_factory()


@dataclass(frozen=True)
class DeviceConfig:
    """The physical devices ``serve`` starts with (without ``--sim``): the robot controller's
    serial port and its adapter config (None: the shipped ER-4u defaults), the camera source
    spec and its stereo calibration file."""

    robot_serial: str | None = None
    robot_config: str | None = None
    camera_source: str | None = None
    stereo: str | None = None

    def missing(self) -> list[str]:
        """What is not configured, one phrase per device (empty: all there)."""
        out = []
        if not self.robot_serial:
            out.append("no robot: give --robot-serial PORT")
        if not self.camera_source:
            out.append("no camera: give --camera SOURCE (device:L,R, device:N side by side, folder:PATH)")
        elif not self.stereo:
            out.append("no stereo calibration for the camera: give --stereo FILE")
        return out


def device_config(settings) -> DeviceConfig:
    """The devices an :class:`app.settings.Settings` configures."""
    return DeviceConfig(
        robot_serial=settings.robot_serial,
        robot_config=None if settings.robot_config is None else str(settings.robot_config),
        camera_source=settings.camera_source,
        stereo=None if settings.stereo_calibration is None else str(settings.stereo_calibration),
    )


def probe_devices(settings) -> None:
    """Open every configured device once and close it again (``serve`` before it starts):
    :class:`HardwareError` in one line naming what is missing, what cannot be opened, or what
    does not answer (the robot's encoders, a camera's first frame)."""
    from calib_core.formats import default_robot
    from calib_core.vision.tracking import open_source

    hardware = make_real_hardware(default_robot(), device_config(settings))
    try:
        try:
            source = open_source(settings.camera_source)
        except Exception as exc:  # CameraError, InputError, a folder without pairs: one line
            raise HardwareError(f"cannot open the camera {settings.camera_source}: {exc}") from None
        try:
            if source.read() is None:
                raise HardwareError(f"the camera {settings.camera_source} gives no frame")
        finally:
            source.close()
    finally:
        hardware.close()


def make_real_hardware(
    robot: HybridRobot, devices: DeviceConfig, *, clock: Callable[[], float] = time.monotonic
) -> Hardware:
    """The configured devices, opened: :class:`HardwareError` in one line naming what is missing
    or what does not answer (the robot controller must give an encoder reading)."""
    from app.devices.scorbot import AclError, ScorbotConfig, ScorbotRobot

    missing = devices.missing()
    if missing:
        raise HardwareError("; ".join(missing) + " (or --sim: the simulated robot and camera)")
    try:
        stereo = StereoCamera.load(devices.stereo)
    except Exception as exc:  # whatever the file holds: one line
        raise HardwareError(f"cannot load the stereo calibration {devices.stereo}: {exc}") from None
    try:
        config = ScorbotConfig.load(devices.robot_config)
        r = ScorbotRobot(devices.robot_serial, robot, config, clock=clock).start()
    except (AclError, InputError) as exc:
        raise HardwareError(str(exc)) from None
    return Hardware(r, SourceCamera(devices.camera_source, stereo), NoHandles(), simulated=False)


def make_hardware(
    robot: HybridRobot,
    *,
    sim: bool,
    T_a: Array,
    T_b: Array,
    clock: Callable[[], float] = time.monotonic,
    occluders=(),
    arm_errors: float = 0.0,
    devices: DeviceConfig | None = None,
) -> Hardware:
    """The devices: the simulator with ``sim`` (``T_a``, ``T_b`` its truth); otherwise the configured
    ``devices`` (:func:`make_real_hardware`; none: refused in one line). ``occluders``: simulated
    hands over a ChArUco board (polygons, board mm); ``arm_errors``: the simulated arm's kinematic
    errors and backlash (a scale, see :class:`SimulatedRobot`)."""
    if not sim:
        return make_real_hardware(robot, devices or DeviceConfig(), clock=clock)
    if robot.pattern_rows is None or robot.pattern_cols is None:
        raise InputError("the robot description needs pattern rows and cols for the simulated camera")
    r = SimulatedRobot(robot, T_a, T_b, arm_errors=arm_errors, clock=clock)
    camera = SimulatedCamera(r, clock=clock, occluders=occluders)
    return Hardware(r, camera, SimulatedHandles(clock=clock), simulated=True, patient_factory=simulated_patient)
