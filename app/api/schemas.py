"""The API's data shapes, per resource: request bodies (``*In``) and answers (``*Out``).

Request bodies are strict — shapes, finite numbers, size limits — so bad input is a 422, never a
500; the numeric content is validated again by the core against the robot (joint limits,
stroke, number of pattern points), with the core's messages. Answers are typed so that OpenAPI
shows them; the contract's own files (measurements §2, result §3) are typed by their main keys
and carry the rest as they are. Units: mm, rad; times ISO 8601 UTC.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

from app.db.models import storable_text

MAX_POINTS = 2000  # chessboard corners per pose (a 6 × 9 board has 54)
MAX_JOINTS = 12
MAX_MESH_VERTICES = 200_000

# Numbers: finite, and strictly numbers (JSON true/false or "3" are not coerced to 1.0 / 3.0).
Number = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Positive = Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0)]
Vec3 = Annotated[list[Number], Field(min_length=3, max_length=3)]
Mat3 = Annotated[list[Vec3], Field(min_length=3, max_length=3)]
Row4 = Annotated[list[Number], Field(min_length=4, max_length=4)]
Mat4 = Annotated[list[Row4], Field(min_length=4, max_length=4)]
PointId = Annotated[int, Field(strict=True, ge=0, lt=MAX_POINTS)]  # a pattern point's index


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Nominal(Strict):
    T_a: Mat4
    T_b: Mat4


class SessionIn(Strict):
    robot: dict[str, Any] | None = None  # contract §1; default: the shipped SCORBOT-ER 4u + triglide
    nominal: Nominal | None = None


class Images(Strict):
    left: Annotated[str, Field(max_length=512)]
    right: Annotated[str, Field(max_length=512)]


class PoseIn(Strict):
    """One item of the measurement file's ``poses`` (contract §2): joint values ``q_serial`` and
    ``q_parallel``, or the flange pose the robot reports, ``T_base_flange`` (contract §8)."""

    q_serial: Annotated[list[Number], Field(min_length=1, max_length=MAX_JOINTS)] | None = None
    q_parallel: Vec3 | None = None
    T_base_flange: Mat4 | None = None
    points_camera: Annotated[list[Vec3], Field(min_length=3, max_length=MAX_POINTS)] | None = None
    points_covariance: Annotated[list[Mat3], Field(max_length=MAX_POINTS)] | None = None
    T_camera_platform: Mat4 | None = None
    ordered: Annotated[bool, Field(strict=True)] = True
    images: Images | None = None
    ids: Annotated[list[PointId], Field(min_length=3, max_length=MAX_POINTS)] | None = None  # contract §7
    half_turn_ambiguous: Annotated[bool, Field(strict=True)] = False  # contract §7: maybe in reverse order

    @model_validator(mode="after")
    def _joints_or_flange_pose(self) -> PoseIn:
        joints = self.q_serial is not None or self.q_parallel is not None
        if self.T_base_flange is not None:
            if joints:
                raise ValueError("give either T_base_flange or q_serial/q_parallel, not both")
        elif self.q_serial is None or self.q_parallel is None:
            missing = "q_serial" if self.q_serial is None else "q_parallel"
            raise ValueError(f"{missing} is missing: give q_serial and q_parallel, or the flange pose T_base_flange")
        return self


class PosePatch(Strict):
    excluded: Annotated[bool, Field(strict=True)]


class SolveIn(Strict):
    method: Literal["points-ml", "paper"] = "points-ml"
    robust: Literal["huber", "cauchy"] | None = None
    robot_noise: Literal["auto", "on", "off"] = "auto"  # the robot's pose error as a noise term (docs/formats.md §8)


class SelectionIn(Strict):
    """A pose to show in the 3D scene."""

    session: Annotated[str, Field(min_length=1, max_length=64)]
    index: Annotated[int, Field(strict=True, ge=0, lt=2**62)]


class CaptureIn(Strict):
    """Where to capture: given joint values, or (empty body) the suggested next pose."""

    q_serial: Annotated[list[Number], Field(min_length=1, max_length=MAX_JOINTS)] | None = None
    q_parallel: Vec3 | None = None


class ModeIn(Strict):
    target: Annotated[str, Field(max_length=32)]
    reason: Annotated[str, Field(max_length=500)] = ""


class ReasonIn(Strict):
    reason: Annotated[str, Field(max_length=500)] = ""


class SphereParams(Strict):
    centre: Vec3
    radius: Positive


class BoxParams(Strict):
    centre: Vec3
    half_extents: Annotated[list[Positive], Field(min_length=3, max_length=3)]
    rotation: Mat3 | None = None


class CapsuleParams(Strict):
    a: Vec3
    b: Vec3
    radius: Positive


class MeshParams(Strict):
    vertices: Annotated[list[Vec3], Field(min_length=4, max_length=MAX_MESH_VERTICES)]
    faces: Annotated[
        list[Annotated[list[Annotated[int, Field(ge=0, strict=True)]], Field(min_length=3, max_length=3)]],
        Field(min_length=4, max_length=2 * MAX_MESH_VERTICES),
    ]


class MeshParamsChecked(MeshParams):
    @model_validator(mode="after")
    def _faces_refer_to_vertices(self) -> MeshParamsChecked:
        if max(max(f) for f in self.faces) >= len(self.vertices):
            raise ValueError("mesh faces refer to a vertex that does not exist")
        import numpy as np

        v, f = np.asarray(self.vertices), np.asarray(self.faces)
        area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
        if not area.sum() > 1e-9:
            raise ValueError("the mesh has no area (every face is degenerate)")
        return self


def _storable(text: str) -> str:
    """A name for a text column: no NUL character (PostgreSQL's text cannot hold one)."""
    if not storable_text(text):
        raise ValueError("must not contain a NUL character")
    return text


RegionName = Annotated[str, Field(min_length=1, max_length=128), AfterValidator(_storable)]
#: The frame of a region's params: the camera's, or the bone model's (CT), placed by the registration in force.
RegionFrame = Literal["camera", "model"]


class SphereRegion(Strict):
    name: RegionName
    kind: Literal["sphere"]
    params: SphereParams
    frame: RegionFrame = "camera"


class BoxRegion(Strict):
    name: RegionName
    kind: Literal["box"]
    params: BoxParams
    frame: RegionFrame = "camera"


class CapsuleRegion(Strict):
    name: RegionName
    kind: Literal["capsule"]
    params: CapsuleParams
    frame: RegionFrame = "camera"


class MeshRegion(Strict):
    name: RegionName
    kind: Literal["mesh"]
    params: MeshParamsChecked
    frame: RegionFrame = "camera"


#: A forbidden region (mm, in its ``frame``: camera by default); ``kind`` says which ``params`` it takes.
RegionIn = Annotated[SphereRegion | BoxRegion | CapsuleRegion | MeshRegion, Field(discriminator="kind")]


# ------------------------------------------------------------------ registration (contract §9)
MAX_FIDUCIALS = 200
MAX_SURFACE_POINTS = 5000
MAX_CHECK_POINTS = 200
MAX_TARGETS = 100
Label = Annotated[str, Field(min_length=1, max_length=64)]
Index = Annotated[int, Field(strict=True, ge=0, lt=2**62)]


class InlineMeshIn(Strict):
    """A bone mesh given inline: vertices V×3 (mm, model frame), faces F×3 vertex indices."""

    vertices: Annotated[list[Vec3], Field(max_length=MAX_MESH_VERTICES)]
    faces: Annotated[
        list[Annotated[list[Annotated[int, Field(strict=True)]], Field(min_length=3, max_length=3)]],
        Field(max_length=2 * MAX_MESH_VERTICES),
    ]


class CheckPointsIn(Strict):
    """Touch-verification points, not used in the fit: model (K×3, model frame) and measured (K×3, camera)."""

    model: Annotated[list[Vec3], Field(max_length=MAX_CHECK_POINTS)]
    measured: Annotated[list[Vec3], Field(max_length=MAX_CHECK_POINTS)]
    names: Annotated[list[Label], Field(max_length=MAX_CHECK_POINTS)] | None = None


class CommonErrorIn(Strict):
    """An error every measured fiducial shares, ``y_i += R_i δ``, ``δ ~ N(0, Σ_δ)``: a tracked
    pointer's tip offset (``POST /pointer/digitise`` gives ``R_camera_pointer`` per point and
    ``tip_offset_covariance_mm2``). With it, ``measured_covariances`` are the camera's part only."""

    rotations: Annotated[list[Mat3], Field(max_length=MAX_FIDUCIALS)]  # one per fiducial, camera ← pointer
    covariance_mm2: Mat3  # Σ_δ, pointer frame


class RegistrationIn(Strict):
    """``POST /registrations`` (contract §9): fiducials paired by index (model frame / camera
    frame, mm), optionally weighted, refined on a bone surface, with targets and check points.
    Counts and configurations are the core's to judge (its one-line refusals)."""

    model_fiducials: Annotated[list[Vec3], Field(max_length=MAX_FIDUCIALS)]
    measured_fiducials: Annotated[list[Vec3], Field(max_length=MAX_FIDUCIALS)]
    fiducial_names: Annotated[list[Label], Field(max_length=MAX_FIDUCIALS)] | None = None
    measured_covariances: Annotated[list[Mat3], Field(max_length=MAX_FIDUCIALS)] | None = None  # mm², camera
    excluded: Annotated[list[Index], Field(max_length=MAX_FIDUCIALS)] | None = None  # left out of the fit
    model_id: Index | None = None  # a stored bone model (POST /models)
    mesh: InlineMeshIn | None = None  # or the mesh itself (stored as a bone model)
    surface_points: Annotated[list[Vec3], Field(max_length=MAX_SURFACE_POINTS)] | None = None  # camera frame
    targets: Annotated[dict[Label, Vec3], Field(max_length=MAX_TARGETS)] | None = None  # model frame
    check_points: CheckPointsIn | None = None
    fle_mm: Positive | None = None
    common_error: CommonErrorIn | None = None  # the pointer's shared tip-offset error


class ErrorOut(BaseModel):
    """Every 4xx answer: ``detail`` is a sentence, or for malformed requests a list of
    ``{loc, msg, type}`` (pydantic's reasons); ``code`` a stable identifier to branch on
    (``app/errors.py``); ``error`` the error class raised, if any."""

    detail: str | list[dict[str, Any]]
    code: str | None = None
    error: str | None = None


# ============================================================================== answers
Matrix4 = list[list[float]]


class Out(BaseModel):
    """An answer's shape (documentation and serialisation; the service builds it)."""


class HealthOut(Out):
    status: Literal["ok"]


class MeOut(Out):
    role: str
    label: str
    may: list[str]  # the actions of app.auth.PERMISSIONS this role may do


# ---------------------------------------------------------------------------------- mode
class AlarmOut(Out):
    """One kind of alarm, coalesced: raised ``count`` times since ``first_time`` while unacknowledged."""

    name: str
    priority: Literal["high", "medium"]
    time: str  # ISO, the latest occurrence
    first_time: str  # ISO
    count: int
    reason: str  # the latest occurrence's
    acknowledged: bool


class ModeOut(Out):
    """``GET /mode`` (contract §6) and the answer of every mode action."""

    mode: str
    since: str  # ISO
    reason: str
    allowed: list[str]  # the targets a request would reach now
    held: bool  # motion held inside the mode (calibrating while tracking is stale): it goes on by itself
    hold_reason: str | None
    alarms: list[AlarmOut]  # unacknowledged, latest last
    handles_engaged: bool


class ModeGraphOut(Out):
    table: dict[str, Any]  # modes, events, one rule per (mode, event)
    dot: str  # the transitions as a Graphviz digraph


# --------------------------------------------------------------------------------- audit
class VerificationOut(Out):
    ok: bool
    entries: int
    first_bad: int | None
    reason: str


class AuditOut(Out):
    total: int
    unstored: int = 0  # entries kept in memory while the database cannot take them (written in order later)
    entries: list[dict[str, Any]]  # hash-chained entries, oldest first (app.supervisor.audit)
    verification: VerificationOut


# ------------------------------------------------------------------------ robot, tracking
class InForceOut(Out):
    result_id: int | str
    T_a: Matrix4
    T_b: Matrix4
    error_mm: float  # mean |t_c − t_m| after calibration


class RobotOut(Out):
    robot_id: str
    description: dict[str, Any]  # contract §1
    simulated: bool
    q_serial: list[float]
    q_parallel: list[float]
    moving: bool
    calibration_in_force: InForceOut | None


class MillisecondsOut(Out):
    median: float | None
    max: float | None


class FailureOut(Out):
    age_s: float
    status: str
    reason: str


class PoseAgeBudgetOut(Out):
    """How old a tracked pose may be: ``(1 + missed_frames) · frame period + latency + tick``."""

    frame_period_ms: float
    missed_frames: int
    latency_ms: float  # measured capture → supervisor, 95th percentile with a margin
    tick_period_ms: float
    limit_ms: float
    capped: bool  # the sum exceeded the safety cap


class TrackingOut(Out):
    """The camera tracking's health over its last ~10 s (only ``frames`` before the first one)."""

    frames: int
    rate_hz: float | None = None
    latency_ms: MillisecondsOut | None = None  # capture to the supervisor
    capture_interval_ms: MillisecondsOut | None = None
    processing_ms: MillisecondsOut | None = None
    invalid: int | None = None
    last_failure: FailureOut | None = None
    max_pose_age_ms: float | None = None
    pose_age_budget: PoseAgeBudgetOut | None = None  # None until a second of frames measured the latency
    clock: Literal["real", "stepped"] | None = None


class ToolOut(Out):
    position_mm: list[float] | None  # camera frame
    nearest_region: str | None
    distance_mm: float | None
    risk: str | None
    pose_age_s: float | None
    tracking_fresh: bool | None
    speed_limit_mm_s: float | None


# -------------------------------------------------------------------------- calibrations
class SessionOut(Out):
    id: str
    robot_id: str
    created_at: str
    created_by: str
    pose_count: int
    excluded_count: int
    robot: dict[str, Any]  # contract §1
    nominal: dict[str, Any] | None
    latest_result_id: int | None = None  # a single session's answer only


class PoseOut(Out):
    """A stored pose (contract §2 item) and where it came from; listings without ``full`` carry
    only the joints, ``ordered`` and ``images``."""

    index: int
    excluded: bool
    source: str  # "api" or "capture"
    created_at: str
    q_serial: list[float] | None = None
    q_parallel: list[float] | None = None
    T_base_flange: Matrix4 | None = None
    points_camera: list[list[float]] | None = None
    points_covariance: list[list[list[float]]] | None = None
    T_camera_platform: Matrix4 | None = None
    ordered: bool | None = None
    images: dict[str, str] | None = None
    ids: list[int] | None = None  # contract §7: the pattern point of each row of points_camera
    half_turn_ambiguous: bool | None = None


class CaptureMeasurementOut(Out):
    T_camera_pattern: Matrix4
    pixel_sigma: float
    epipolar_rms_px: float
    reprojection_rms_px: float | None
    half_turn: str | None = None  # "colours", "prediction" (the kinematics decided) or "ambiguous"


class CapturedPoseOut(PoseOut):
    measurement: CaptureMeasurementOut


class MeasurementsOut(Out):
    """The contract's measurement file (§2)."""

    model_config = ConfigDict(extra="allow")
    format: str
    units: dict[str, str]
    robot: dict[str, Any]
    poses: list[dict[str, Any]]


class ResultOut(Out):
    """The contract's result file (§3), with ``result_id`` and the session's ``pose_indices``."""

    model_config = ConfigDict(extra="allow")
    format: str
    method: str
    T_a: Matrix4
    T_b: Matrix4
    xi_a: list[float]
    xi_b: list[float]
    std: dict[str, list[float]]
    residuals: dict[str, Any]
    summary: dict[str, Any]
    iterations: int
    converged: bool
    solve_seconds: float
    result_id: int
    pose_indices: list[int]


class ObservabilityOut(Out):
    poses: int
    condition_number: float | None  # None: the parameters are not determined yet


class NextPoseOut(Out):
    q_serial: list[float]
    q_parallel: list[float]
    information_gain: float
    condition_number: float | None
    condition_number_after: float | None
    poses: int
    candidates: int


class ActivationOut(Out):
    result_id: int
    activated_at: str
    error_mm: float
    reason: str


class CheckOut(Out):
    id: str
    check: str
    value: Any
    limit: Any
    passed: bool
    blocking: bool
    refusal: str | None = None  # what activate answers when a blocking check fails


class ReviewOut(Out):
    result_id: int
    checks: list[CheckOut]
    passed: bool  # every blocking check passes
    nominal_xi: dict[str, list[float]] | None


class PoseResidualOut(Out):
    index: int
    excluded: bool
    source: str
    rms_mm: float
    max_mm: float


class StatisticsOut(Out):
    poses: int
    corners: int
    rms_mm: float
    median_mm: float
    p95_mm: float
    max_mm: float
    worst_pose: int


class ToolTipOut(Out):
    result_id: int
    position_mm: list[float]
    sigma_mm: list[float]
    rms_mm: float
    bound95_mm: float


class InspectionOut(Out):
    source: str | None  # where T_a, T_b come from
    poses: list[PoseResidualOut]
    statistics: StatisticsOut | None
    tool_tip: ToolTipOut | None
    observability: ObservabilityOut


class CornersOut(Out):
    index: int
    excluded: bool
    source: str
    measured_mm: list[list[float]]
    predicted_mm: list[list[float]]
    residual_mm: list[float]
    rms_mm: float
    max_mm: float


# ------------------------------------------------------------------------ viewer, regions
class ViewerOut(Out):
    port: int | None  # None: the service runs without a viewer
    selection: str | None
    registration: str | None = None  # the label of the registration the scene shows
    path: str | None = None  # where the service proxies the viewer ("/viewer/"; None without one)


class ViewerRegistrationIn(Strict):
    """A stored registration to show in the 3D scene."""

    id: Annotated[int, Field(strict=True, ge=0, lt=2**62)]


class ViewerRegistrationOut(Out):
    registration: str  # the label the scene shows, e.g. "registration 3 (accepted)"
    id: int
    state: str
    mesh: bool  # whether its bone model is drawn (a registration without a model shows its points only)


class SelectionOut(Out):
    selection: str
    rms_mm: float
    max_mm: float


class RegionOut(Out):
    id: int
    name: str
    kind: str
    params: dict[str, Any]  # mm, in ``frame`` (as created)
    created_at: str
    frame: str = "camera"  # "camera" or "model" (the bone model's CT frame)
    placed: bool | None = None  # model-frame regions only: whether the registration in force places them


# -------------------------------------------------------------------- registration (contract §9)
class BoneModelOut(Out):
    id: int
    name: str
    n_vertices: int
    n_faces: int
    bounds_mm: list[list[float]]  # [[x, y, z] min, [x, y, z] max], model frame
    created_at: str
    operator: str


class MeshOut(Out):
    vertices: list[list[float]]  # V×3 mm, model frame
    faces: list[list[int]]  # F×3 vertex indices


class CheckPointOut(Out):
    name: str
    error_mm: float  # |T·model − measured|
    measured_camera: list[float]
    predicted_camera: list[float]


class FiducialsOut(Out):
    model: list[list[float]]  # N×3, all given (excluded ones too), model frame
    measured: list[list[float]]  # N×3, camera frame
    names: list[str] | None


class RegistrationOut(Out):
    """A registration: the contract's result (§9, ``hybrid-registration-result/1``, main keys
    typed, the rest as the core gives it) and what the service adds."""

    model_config = ConfigDict(extra="allow")
    id: int
    state: Literal["proposed", "accepted", "superseded", "rejected"]
    created_at: str
    operator: str
    decided_at: str | None
    decided_by: str | None
    model_id: int | None
    format: str
    method: str
    T_camera_model: Matrix4
    fre_mm: float
    residuals_mm: list[float]  # per fitted fiducial (``fitted_indices``)
    fle_mm: float
    predicted_tre_mm: dict[str, float]
    n_fiducials: int  # fitted
    warnings: list[str]
    excluded: list[int]
    fitted_indices: list[int]
    excluded_residuals_mm: dict[str, float]
    check_points: list[CheckPointOut]
    check_rms_mm: float | None
    fiducials: FiducialsOut
    surface_points: list[list[float]] | None = None
    surface_distances_mm: list[float] | None = None
    inputs: dict[str, Any]  # the request as given (an inline mesh replaced by its model_id)


class RegistrationSummaryOut(Out):
    id: int
    state: str
    created_at: str
    operator: str
    method: str
    fre_mm: float
    n_fiducials: int  # all given
    check_rms_mm: float | None
    model_id: int | None


# -------------------------------------------------------------------------------- simulation
class SimTruthOut(Out):
    T_a: Matrix4
    T_b: Matrix4
    T_camera_model: Matrix4 | None  # the simulated patient
    tool_tip_camera_mm: list[float]  # the true tool tip now


class SimPatientOut(Out):
    mesh_stl_url: str
    fiducials_model: list[list[float]]
    fiducial_names: list[str]
    targets: dict[str, list[float]]
    check_points_model: list[list[float]]


# ------------------------------------------------------------------------ the tracked pointer
MAX_POINTER_FRAMES = 32  # a digitised point's frames (≈ 70 ms each on the simulator)
MAX_PIVOT_POSES = 40


class PivotIn(Strict):
    """A pivot calibration from ``poses`` stereo pairs of the pointer pivoted in a divot."""

    poses: Annotated[int, Field(strict=True, ge=4, le=MAX_PIVOT_POSES)] = 16


class DigitiseIn(Strict):
    """The pointer's tip, averaged over ``frames`` stereo pairs of the still pointer."""

    frames: Annotated[int, Field(strict=True, ge=1, le=MAX_POINTER_FRAMES)] = 8


class SimPointerIn(Strict):
    """Where the simulated pointer's tip goes: a point of the simulated patient (model/CT frame) or
    of the camera frame (mm); exactly one of the two."""

    touch_model_mm: Vec3 | None = None
    touch_camera_mm: Vec3 | None = None

    @model_validator(mode="after")
    def _one_point(self):
        if (self.touch_model_mm is None) == (self.touch_camera_mm is None):
            raise ValueError("give exactly one of touch_model_mm and touch_camera_mm")
        return self


class PointerToolOut(Out):
    """The pointer's board (contract §7's ChArUco ``pattern``) and its drawing's tip."""

    kind: Literal["charuco"]
    dictionary: str
    rows: int
    cols: int
    square_mm: float
    marker_mm: float
    nominal_tip_offset_mm: list[float]


class PointerOut(Out):
    """``tracked``: the board was measured in a frame just now; ``tip_camera_mm`` the tip there
    (calibrated and tracked only); ``tip_offset_mm`` the pivot calibration's (pointer frame)."""

    tracked: bool
    calibrated: bool
    tip_offset_mm: list[float] | None
    pivot_rms_mm: float | None
    tip_camera_mm: list[float] | None
    T_camera_pointer: Matrix4 | None  # the board's pose measured in that frame (pointer frame → camera)
    reason: str  # why the board is not tracked ("" when it is)
    simulated: bool
    tool: PointerToolOut


class PivotOut(Out):
    tip_offset_mm: list[float]
    pivot_camera_mm: list[float]
    rms_mm: float
    n_poses: int
    residuals_mm: list[float]
    spread_deg: float
    tip_offset_sigma_mm: list[float]  # per axis, pointer frame
    calibrated_at: str
    operator: str


class DigitiseOut(Out):
    point_camera_mm: list[float]
    covariance_mm2: list[list[float]]  # everything: the camera's part and the tip offset's
    n_frames: int
    tool_rms_mm: float
    # For a registration (its common_error): the camera's part alone, the pointer's orientation,
    # and the tip offset's covariance (pointer frame), shared by every point of one pivot calibration.
    measurement_covariance_mm2: list[list[float]]
    R_camera_pointer: list[list[float]]
    tip_offset_covariance_mm2: list[list[float]]
    pivot_calibrated_at: str | None


class SimPointerOut(Out):
    tip_camera_mm: list[float]  # where the tip now is (the truth)
    T_camera_pointer: Matrix4
    in_view: bool  # every corner of the board inside both images


# ============================================================================== motion (contract §10)
MAX_TASK_POINTS = 5000


class TaskIn(Strict):
    """``POST /tasks``: a tool-tip path in the model (CT) or camera frame, mm."""

    frame: Literal["model", "camera"]
    points: Annotated[list[Vec3], Field(min_length=2, max_length=MAX_TASK_POINTS)]
    speed_mm_s: Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0, le=20)] = 2.0
    # The tool axis during the task (the points' frame); default: the arm's present pitch turned to the path.
    approach: Vec3 | None = None
    closed_loop: bool = True  # False: the model alone (the open-loop comparison)
    name: Annotated[str, Field(max_length=200)] = ""


class TrackingErrorOut(Out):
    rms: float | None
    max: float | None
    samples: int


class TaskOut(Out):
    id: int
    name: str
    state: Literal["planned", "running", "paused", "done", "aborted"]
    phase: Literal["placing", "approaching", "following"] | None
    progress: float
    tracking_error_mm: TrackingErrorOut
    reason: str
    frame: Literal["model", "camera"]
    speed_mm_s: float
    closed_loop: bool
    length_mm: float
    segments: int
    segment: int
    approach_camera: list[float]
    calibration_id: str
    registration_id: str | None
    power_enabled: bool
    created_by: str
    origin: Literal["rest", "igtl"] = "rest"  # "igtl": proposed from 3D Slicer, waits for a surgeon's start
    created_at: str
    path_camera: list[list[float]] | None = None


class TaskListOut(Out):
    tasks: list[TaskOut]


class TaskTraceOut(Out):
    t: list[float]
    measured_mm: list[list[float]]
    target_mm: list[list[float]]
    error_mm: list[float]


class TeleopIn(Strict):
    """``POST /teleop``: the hand's motion since the last message (mm, camera frame)."""

    seq: Annotated[int, Field(strict=True, ge=0)]
    delta_mm: Annotated[
        list[Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-50, le=50)]],
        Field(min_length=3, max_length=3),
    ] = [0.0, 0.0, 0.0]
    deadman: bool
    clutch: bool = False


class TeleopScaleIn(Strict):
    scale: Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0.05, le=1.0)]


class ConstraintOut(Out):
    status: Literal["free", "constrained", "held"]
    active: list[str]
    power_enabled: bool


class TeleopOut(Out):
    mode: str
    engaged: bool
    deadman: bool
    clutch: bool
    scale: float
    hold_reason: str | None
    commanded_mm: list[float] | None
    limited: list[str]
    nearest_region: str | None
    distance_mm: float | None
    constraint: ConstraintOut | None
    seq: int | None


class IgtlErrorOut(Out):
    time: float  # Unix s
    reason: str


class IgtlOut(Out):
    """``GET /igtl``: the OpenIGTLink bridge (docs/slicer.md). Without ``--igtl-port`` only
    ``enabled: false`` and the zero counts."""

    enabled: bool
    host: str | None = None
    port: int | None = None
    listening: bool = False
    client_connected: bool = False
    client: str | None = None  # host:port of the connected client
    connections: int = 0
    sent: int = 0  # messages written to clients
    received: int = 0  # messages taken (POINT lists)
    dropped: int = 0  # received messages dropped: unknown type, bad CRC, malformed, refused proposals
    send_dropped: int = 0  # outgoing messages dropped (oldest first) because the client did not keep up
    proposals: int = 0  # POINT lists planned as tasks (origin "igtl")
    queued: int = 0
    last_error: IgtlErrorOut | None = None


# ---------------------------------------------------------------------------------- tickets
class TicketIn(Strict):
    """What the ticket opens: the event stream (``/events?ticket=``) or the 3D viewer's page
    (``/viewer/?ticket=``)."""

    purpose: Literal["events", "viewer"]


class TicketOut(Out):
    ticket: str  # single use, in the URL of one WebSocket or one iframe load
    purpose: Literal["events", "viewer"]
    expires_at: str  # ISO 8601, UTC
    expires_in_s: float
