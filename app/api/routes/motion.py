"""``/tasks`` and ``/teleop`` (contract §10): tasks in ``active``, teleoperation in ``tele_surgical``.

Thin: :class:`app.motion.controller.MotionController` (``runtime.motion``) plans, runs and
refuses; a refusal in the wrong mode is a 409 with the reason, a path the robot cannot run a 422
saying why. Planning solves the arm's inverse kinematics (tens of ms): plain ``def`` handlers,
run in the thread pool. A teleop message is applied at once (the motion follows within the
request), and is also accepted on the ``/events`` WebSocket.
"""

from __future__ import annotations

from fastapi import APIRouter

from app.api.deps import CanRead, CanRunTasks, CanTakeOver, RuntimeDep
from app.api.schemas import TaskIn, TaskListOut, TaskOut, TaskTraceOut, TeleopIn, TeleopOut, TeleopScaleIn

router = APIRouter(tags=["motion"])


@router.post("/tasks", status_code=201)
def create_task(body: TaskIn, rt: RuntimeDep, p: CanRunTasks) -> TaskOut:
    """Plan a tool-tip path: the arm's placement(s) over it with the calibration in force."""
    task = rt.motion.create_task(
        frame=body.frame,
        points=body.points,
        speed_mm_s=body.speed_mm_s,
        approach=body.approach,
        closed_loop=body.closed_loop,
        name=body.name,
        actor=p.actor,
    )
    return TaskOut(**task.to_json())


@router.get("/tasks")
def list_tasks(rt: RuntimeDep, _: CanRead) -> TaskListOut:
    tasks = sorted(rt.motion.tasks.values(), key=lambda t: -t.id)
    return TaskListOut(tasks=[TaskOut(**t.to_json(path=False)) for t in tasks])


@router.get("/tasks/{task_id}")
def get_task(task_id: int, rt: RuntimeDep, _: CanRead) -> TaskOut:
    return TaskOut(**rt.motion.get(task_id).to_json())


@router.get("/tasks/{task_id}/trace")
def get_trace(task_id: int, rt: RuntimeDep, _: CanRead) -> TaskTraceOut:
    """The tool measured by the camera against the path point of each frame's capture time."""
    return TaskTraceOut(**rt.motion.trace(task_id))


@router.post("/tasks/{task_id}/start")
def start_task(task_id: int, rt: RuntimeDep, p: CanRunTasks) -> TaskOut:
    """Run a planned task, or resume a paused one: only in ``active`` (409 otherwise)."""
    return TaskOut(**rt.motion.start(task_id, actor=p.actor).to_json(path=False))


@router.post("/tasks/{task_id}/pause")
def pause_task(task_id: int, rt: RuntimeDep, p: CanRunTasks) -> TaskOut:
    return TaskOut(**rt.motion.pause(task_id, actor=p.actor).to_json(path=False))


@router.post("/tasks/{task_id}/abort")
def abort_task(task_id: int, rt: RuntimeDep, p: CanRunTasks) -> TaskOut:
    return TaskOut(**rt.motion.abort(task_id, actor=p.actor).to_json(path=False))


@router.get("/teleop")
def get_teleop(rt: RuntimeDep, _: CanRead) -> TeleopOut:
    return TeleopOut(**rt.motion.teleop_status())


@router.post("/teleop")
async def teleop(body: TeleopIn, rt: RuntimeDep, _: CanTakeOver) -> TeleopOut:
    """One hand message: the tool moves by ``scale · delta_mm`` (conditioned, never into a forbidden
    region). On the event loop: it is a few hundred µs, and a thread-pool hop would add to the latency."""
    return TeleopOut(
        **rt.motion.teleop_message(seq=body.seq, delta_mm=body.delta_mm, deadman=body.deadman, clutch=body.clutch)
    )


@router.put("/teleop/scale")
def set_scale(body: TeleopScaleIn, rt: RuntimeDep, _: CanTakeOver) -> TeleopOut:
    """The scale (tool mm per hand mm): only while the clutch is pressed (409 otherwise)."""
    return TeleopOut(**rt.motion.set_teleop_scale(body.scale))
