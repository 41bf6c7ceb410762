"""Guided capture: move the robot to the next pose, grab a stereo pair, measure it, store it.

Only in ``calibrating`` (the robot moves on its own), one capture at a time. Any transition of
the supervisor during a capture — even one back to ``calibrating`` — interrupts it: the capture
was asked for before that hold, so it does not go on after it. Inside ``calibrating`` the
supervisor may *hold* the motion (stale tracking): the robot is stopped at once, and the capture
waits and moves on by itself when the supervisor releases the hold. Every motion command goes
through :meth:`Supervisor.command_motion`, so none is ever sent between a hold and its stop.
Times are the runtime's clock (real, or the simulator's stepped time).
"""

from __future__ import annotations

import asyncio
import uuid
from pathlib import Path

import cv2
import numpy as np
from starlette.concurrency import run_in_threadpool

from app.errors import BoardNotMeasured, Busy, CameraUnavailable, CaptureInterrupted, CaptureTimeout, Conflict
from app.events import EventHub
from app.runtime import Runtime
from app.supervisor import Mode
from calib_core.errors import HybridCalError, InputError
from calib_core.numbers import finite_or_none
from calib_core.vision.charuco import measure_charuco_pair
from calib_core.vision.measure import MeasurementError, measure_pair, resolve_half_turn
from calib_core.vision.tracking import StereoFrame

from . import planning
from .sessions import SessionService

MOVE_TIMEOUT_S = 30.0  # of motion: a planned pose is ~2–3 s away
HOLD_LIMIT_S = 60.0  # held that long (tracking stale), the capture gives up: the technician should look
POLL_S = 0.02  # real seconds between looks at the robot


class CaptureService:
    """Captures into the sessions of :class:`SessionService` with the runtime's robot and camera."""

    def __init__(self, sessions: SessionService, runtime: Runtime, hub: EventHub, *, data_dir: Path):
        self.sessions, self.runtime, self.hub, self.data_dir = sessions, runtime, hub, Path(data_dir)
        self._lock = asyncio.Lock()

    async def capture(
        self, session_id: str, *, q_serial: list[float] | None = None, q_parallel: list[float] | None = None
    ) -> dict:
        """Move to the given joints (both or neither: then the suggested next pose), grab, measure
        and store; returns the stored pose with its ``measurement``."""
        rt, sup = self.runtime, self.runtime.supervisor
        if sup.mode is not Mode.CALIBRATING:
            raise Conflict(f"capture moves the robot: request 'calibrating' first (mode is {sup.mode.value})")
        if self._lock.locked():
            raise Busy("a capture is already in progress")
        entered = sup.since  # any transition during the capture interrupts it, even one back

        def check_not_interrupted() -> None:
            if sup.mode is not Mode.CALIBRATING or sup.since != entered:
                raise CaptureInterrupted(f"capture interrupted: the mode changed (now {sup.mode.value})")

        async with self._lock:
            self.sessions.get(session_id)  # 404 before moving
            self.sessions.require_kinematics(session_id, "a capture")  # 409 before moving
            if (q_serial is None) != (q_parallel is None):
                raise InputError("give both q_serial and q_parallel, or neither (the suggested pose)")
            if q_serial is None:
                nxt = await run_in_threadpool(self._plan, session_id)
                q_serial, q_parallel = nxt["q_serial"], nxt["q_parallel"]
            q, qp = np.asarray(q_serial, float), np.asarray(q_parallel, float)
            # Planning took a while: the supervisor may have held the robot meanwhile. A motion
            # is commanded only if the mode is still the one entered (checked with the command).
            check_not_interrupted()
            rt.hardware.robot.check_target(q, qp)  # off limits: the request's fault (422), before anything moves
            self.hub.publish("capture", session=session_id, state="moving", q_serial=q.tolist(), q_parallel=qp.tolist())
            await self._move(q, qp, entered, check_not_interrupted, session_id)
            self.hub.publish("capture", session=session_id, state="measuring")
            frame = await run_in_threadpool(rt.hardware.camera.grab)
            if frame is None:
                raise CameraUnavailable("the camera delivers no frames")
            jq, jp = rt.hardware.robot.joints()
            out = await run_in_threadpool(self._measure_and_store, session_id, frame, jq, jp)
        self.hub.publish("capture", session=session_id, state="stored", index=out["index"])
        self.hub.publish("pose", session=session_id, index=out["index"], source="capture")
        return out

    def _plan(self, session_id: str) -> dict:
        rt = self.runtime
        return planning.next_pose(
            self.sessions, session_id, stereo=rt.stereo, current=rt.hardware.robot.joints(), tracked=rt.tracked_pose()
        )

    async def _move(
        self, q: np.ndarray, qp: np.ndarray, entered: float, check_not_interrupted, session_id: str
    ) -> None:
        """Bring the robot to ``(q, qp)`` inside the calibrating mode entered at ``entered``:
        while the supervisor holds the motion, wait (the robot is stopped); when it releases it,
        command the target again. :class:`CaptureInterrupted` on a transition,
        :class:`CaptureTimeout` after ``MOVE_TIMEOUT_S`` of motion or ``HOLD_LIMIT_S`` of holds."""
        rt, sup, robot = self.runtime, self.runtime.supervisor, self.runtime.hardware.robot
        moving_s = held_s = 0.0
        commanded = False
        last = rt.clock()
        while not robot.at(q, qp):
            try:
                check_not_interrupted()
            except CaptureInterrupted:
                robot.stop()  # standby and fault stopped it already; takeover must not inherit the target
                raise
            now = rt.clock()
            if sup.held:
                held_s += now - last
                if commanded:
                    commanded = False
                    self.hub.publish("capture", session=session_id, state="held", reason=sup.hold_reason)
                if held_s > HOLD_LIMIT_S:
                    raise CaptureTimeout(f"the robot was held for {held_s:.0f} s (tracking stale): capture given up")
            else:
                moving_s += now - last
                # Not yet commanded, or stopped by a hold that has ended. Refused when a hold or a
                # transition came meanwhile: the next look says which.
                if not robot.moving and sup.command_motion(
                    lambda: robot.command(q, qp), mode=Mode.CALIBRATING, since=entered
                ):
                    if held_s > 0:
                        self.hub.publish(
                            "capture",
                            session=session_id,
                            state="moving",
                            q_serial=q.tolist(),
                            q_parallel=qp.tolist(),
                            resumed=True,
                        )
                    commanded = True
                if moving_s > MOVE_TIMEOUT_S:
                    robot.stop()
                    raise CaptureTimeout("the robot did not reach the pose in time")
            last = now
            await asyncio.sleep(POLL_S)

    def _predicted_platform(self, session_id: str, robot, q: np.ndarray, p: np.ndarray) -> np.ndarray | None:
        """``T_camera_platform`` the kinematics expect at the joints ``(q, p)`` with the session's
        best estimate (its latest result, a quick solve, else the nominal), or None without one."""
        try:
            est = self.sessions.estimate(session_id)
            return robot.forward(q, p, est.T_a, est.T_b)
        except (HybridCalError, Conflict):  # neither a result nor a nominal: nothing to predict with
            return None

    def _measure_and_store(self, session_id: str, frame: StereoFrame, q: np.ndarray, p: np.ndarray) -> dict:
        """Measure a grabbed stereo pair, keep its images, store the pose.

        A ChArUco board gives its corners by id (a partly covered board still gives a pose). A
        chessboard whose half turn the colours cannot tell (contract §7) is resolved by the pose the
        kinematics predict at the measured joints; if even that cannot decide, the pose is stored
        with ``half_turn_ambiguous`` and the solve resolves it from the other poses."""
        robot = self.sessions.robot(session_id)
        args = (self.runtime.stereo, frame.left, frame.right, robot.pattern_rows, robot.pattern_cols, robot.pattern)
        try:
            if robot.charuco is not None:
                m = measure_charuco_pair(self.runtime.stereo, frame.left, frame.right, robot.charuco)
                half_turn = "ids"
            else:
                m = measure_pair(*args, printed_face=robot.printed_face)
                half_turn = "colours"
            if getattr(m, "half_turn_ambiguous", False):
                predicted = self._predicted_platform(session_id, robot, q, p)
                if predicted is not None:
                    resolved, _ = resolve_half_turn(self.runtime.stereo, robot.pattern, m, predicted)
                    m, half_turn = (resolved, "prediction") if resolved is not None else (m, "ambiguous")
                else:
                    half_turn = "ambiguous"
        except MeasurementError as exc:  # the request was fine: the camera did not see a usable board
            raise BoardNotMeasured(f"the stereo pair at this pose gives no board: {exc}") from None
        images = self._save_images(session_id, frame)
        pose = {
            "q_serial": q.tolist(),
            "q_parallel": p.tolist(),
            "points_camera": m.points_camera.tolist(),
            "points_covariance": m.covariance.tolist(),
            "images": images,
        }
        if getattr(m, "ids", None) is not None:
            pose["ids"] = m.ids.tolist()
        if getattr(m, "half_turn_ambiguous", False):
            pose["half_turn_ambiguous"] = True
        stored = self.sessions.add_pose(session_id, pose, source="capture")
        stored["measurement"] = {
            "T_camera_pattern": m.T_camera_pattern.tolist(),
            "pixel_sigma": m.pixel_sigma,
            "epipolar_rms_px": m.epipolar_rms_px,
            "reprojection_rms_px": finite_or_none(m.reprojection_rms_px),
            "half_turn": half_turn,
        }
        return stored

    def _save_images(self, session_id: str, frame: StereoFrame) -> dict[str, str]:
        """The pair as PNGs under ``data_dir/images/<session>/`` (written whole, then renamed);
        their paths relative to ``data_dir``."""
        folder = self.data_dir / "images" / session_id
        folder.mkdir(parents=True, exist_ok=True)
        stamp = uuid.uuid4().hex[:8]
        names = {}
        for side, img in (("left", frame.left), ("right", frame.right)):
            path = folder / f"{stamp}_{side}.png"
            tmp = path.with_suffix(".tmp.png")
            if not cv2.imwrite(str(tmp), img):
                raise OSError(f"cannot write {path}")
            tmp.replace(path)
            names[side] = str(path.relative_to(self.data_dir))
        return names
