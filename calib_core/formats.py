"""Reading and writing the contract's files (contract §1–§3), validated at the boundary.

Every check here raises :class:`~calib_core.errors.InputError` with the JSON path of the offending
value (``poses[3].q_serial``) and what was expected, so that one line on stderr tells the user
what to fix. JSON Schemas of the same files ship in ``calib_core/schemas`` for other tools; this
module does not need a schema library (the core depends on numpy/scipy/opencv only).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from . import se3
from .errors import InputError
from .robot import HybridRobot, pattern_grid
from .se3 import Array
from .serial import Joint, SerialArm
from .triglide import Triglide

MEASUREMENTS_FORMAT = "hybrid-calibration-measurements/1"
RESULT_FORMAT = "hybrid-calibration-result/1"
TRUTH_FORMAT = "hybrid-calibration-truth/1"
MIN_POSES = 3
FLANGE_RIGID_TOLERANCE = 1e-4
"""Largest accepted ``|RᵀR − I|`` entry, ``|det R − 1|`` and bottom-row deviation of a reported
``T_base_flange``: robot controllers print rotations to 5–6 decimals (or from float32
quaternions), so 1e-4 accepts their rounding and still refuses anything that is not a rotation
(a 0.01 % scale or shear is refused). Accepted matrices are projected onto SO(3)."""

PRINTED_FACES = ("-z", "+z")
"""``pattern.printed_face`` (contract §7): the platform side the board is printed on."""
DEFAULT_ROBOT = "scorbot_er4u_triglide.json"
"""The robot description shipped in ``calib_core/data`` (see docs/robot.md for its sources)."""


@dataclass(frozen=True)
class Pose:
    """One measured pose (contract §2): joint values, or the flange pose the robot reports
    (contract §8), and what the camera saw of the platform."""

    q_serial: Array | None  # (n,) rad / mm; None for a flange pose
    q_parallel: Array | None  # (3,) mm; None for a flange pose
    points_camera: Array | None = None  # (N, 3) mm, camera frame
    T_camera_platform: Array | None = None  # (4, 4)
    ordered: bool = True
    points_covariance: Array | None = None  # (N, 3, 3) mm², camera frame (optional)
    ids: Array | None = None  # (N,) int: the pattern point of each row of points_camera (contract §7)
    T_base_flange: Array | None = None  # (4, 4) mm, flange in the robot's base frame (contract §8)

    @property
    def is_flange_pose(self) -> bool:
        return self.T_base_flange is not None

    half_turn_ambiguous: bool = False  # points in the pattern order or its exact reverse (contract §7)


@dataclass(frozen=True)
class NoiseModel:
    """Camera-frame point noise: ``σ_lateral`` across and ``σ_depth`` along the viewing ray (mm)."""

    lateral_mm: float
    depth_mm: float


@dataclass(frozen=True)
class MeasurementSet:
    """A parsed measurement file."""

    robot: HybridRobot
    poses: tuple[Pose, ...]
    nominal: tuple[Array, Array] | None = None  # (T_a, T_b)
    noise: NoiseModel | None = None
    raw_robot: dict = field(default_factory=dict, compare=False)


# ------------------------------------------------------------------------------ primitives
def _reject_constant(name: str) -> float:
    raise InputError(f"the file contains {name}, which is not a finite number")


def read_json(path: str | os.PathLike) -> Any:
    """Parse a JSON file; unreadable files, invalid JSON and NaN/Infinity are :class:`InputError`."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read the file ({exc.__class__.__name__}: {exc})") from None
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Write JSON to ``path`` through a temporary file and a rename: never a half-written file."""
    write_text_atomic(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise InputError(f"{path}: cannot write, the folder {folder} does not exist")
    fd, tmp = tempfile.mkstemp(dir=path.parent if str(path.parent) else ".", prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _object(value: Any, where: str) -> dict:
    """``value`` if it is a JSON object, else :class:`InputError` naming ``where``."""
    if not isinstance(value, dict):
        raise InputError(f"{where or 'the file'}: expected a JSON object, got {_json_type(value)}")
    return value


def _json_type(value: Any) -> str:
    names = {dict: "an object", list: "a list", str: "a string", bool: "true/false", type(None): "null"}
    return names.get(type(value), "a number")


def _get(obj: Any, key: str, where: str) -> Any:
    _object(obj, where)
    if key not in obj:
        raise InputError(f"{_join(where, key)}: missing")
    return obj[key]


def _join(where: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{where}[{key}]"
    return f"{where}.{key}" if where else key


def as_array(value: Any, shape: tuple[int | None, ...], where: str) -> Array:
    """A finite float array of the given shape (``None`` = any length), or :class:`InputError`."""
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError):  # ragged nesting
        raise InputError(f"{where}: expected numbers of shape {_shape_text(shape)}") from None
    if arr.dtype.kind not in "iuf" and not (arr.size == 0 and arr.dtype.kind == "f"):
        raise InputError(f"{where}: expected numbers of shape {_shape_text(shape)} (found non-numeric values)")
    arr = arr.astype(float)
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape, strict=True)):
        got = "x".join(map(str, arr.shape)) or "a single number"
        raise InputError(f"{where}: expected shape {_shape_text(shape)}, got {got}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{where}: contains a non-finite value (NaN or infinity)")
    return arr


def _shape_text(shape: tuple[int | None, ...]) -> str:
    return "x".join("N" if s is None else str(s) for s in shape)


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(f"{where}: expected a finite number")
    return float(value)


def as_transform(value: Any, where: str) -> Array:
    """A rigid 4×4 transform (orthonormal rotation, det +1, last row 0 0 0 1), or :class:`InputError`."""
    T = as_array(value, (4, 4), where)
    if not se3.is_rigid(T, tol=1e-6):
        raise InputError(f"{where}: not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
    T = T.copy()
    T[:3, :3] = se3.project_to_so3(T[:3, :3])  # clear JSON rounding
    return T


def as_flange_transform(value: Any, where: str) -> Array:
    """A robot-reported rigid 4×4 transform within :data:`FLANGE_RIGID_TOLERANCE`, projected
    onto SO(3); else :class:`InputError` saying which property fails."""
    T = as_array(value, (4, 4), where)
    R, tol = T[:3, :3], FLANGE_RIGID_TOLERANCE
    if np.max(np.abs(T[3] - [0, 0, 0, 1])) > tol:
        raise InputError(f"{where}: not a rigid transform (the last row must be 0 0 0 1)")
    det = float(np.linalg.det(R))
    if det < 0:
        raise InputError(f"{where}: not a rigid transform (the rotation has det {det:.4g}: a reflection)")
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > tol or abs(det - 1) > tol:
        raise InputError(
            f"{where}: not a rigid transform (rotation not orthonormal: |RᵀR − I| = {err:.2g}, det {det:.6g}; "
            f"tolerance {tol:g})"
        )
    T = T.copy()
    T[3] = [0, 0, 0, 1]
    T[:3, :3] = se3.project_to_so3(R)
    return T


def _unit(value: Any, where: str) -> Array:
    v = as_array(value, (3,), where)
    n = np.linalg.norm(v)
    if n < 1e-9:
        raise InputError(f"{where}: must be a non-zero direction")
    return v / n


# ------------------------------------------------------------------------------ robot (§1)
def parse_robot(obj: Any, where: str = "robot") -> HybridRobot:
    """The contract's robot description (§1) as a :class:`HybridRobot`.

    ``serial`` and ``parallel`` may be absent (contract §8: flange poses need only ``pattern``);
    the robot then has ``serial = parallel = None`` and takes only flange poses."""
    _object(obj, where)
    if "serial" not in obj or "parallel" not in obj:
        return _pattern_only_robot(obj, where)
    serial_obj = _object(_get(obj, "serial", where), _join(where, "serial"))
    w = _join(where, "serial")
    joints_obj = _get(serial_obj, "joints", w)
    if not isinstance(joints_obj, list) or not joints_obj:
        raise InputError(f"{w}.joints: expected a non-empty list")
    joints = []
    for i, j in enumerate(joints_obj):
        wj = f"{w}.joints[{i}]"
        jtype = _object(j, wj).get("type", "revolute")
        if jtype not in ("revolute", "prismatic"):
            raise InputError(f"{wj}.type: expected 'revolute' or 'prismatic', got {jtype!r}")
        lim = as_array(_get(j, "limits", wj), (2,), f"{wj}.limits")
        if lim[0] >= lim[1]:
            raise InputError(f"{wj}.limits: lower limit must be below upper limit")
        point = j.get("point", [0, 0, 0]) if jtype == "prismatic" else _get(j, "point", wj)
        joints.append(
            Joint(
                name=str(j.get("name", f"joint{i + 1}")),
                type=jtype,
                axis=_unit(_get(j, "axis", wj), f"{wj}.axis"),
                point=as_array(point, (3,), f"{wj}.point"),
                limits=(float(lim[0]), float(lim[1])),
            )
        )
    serial = SerialArm(
        name=str(serial_obj.get("name", "serial arm")),
        joints=tuple(joints),
        home=as_transform(_get(serial_obj, "home", w), f"{w}.home"),
    )

    wp = _join(where, "parallel")
    par = _object(_get(obj, "parallel", where), wp)
    if par.get("type", "triglide") != "triglide":
        raise InputError(f"{wp}.type: only 'triglide' is supported, got {par.get('type')!r}")
    rails = _get(par, "rails", wp)
    if not isinstance(rails, list) or len(rails) != 3:
        raise InputError(f"{wp}.rails: expected a list of 3 rails")
    for i, r in enumerate(rails):
        _object(r, f"{wp}.rails[{i}]")
    origins = np.stack(
        [as_array(_get(r, "origin", f"{wp}.rails[{i}]"), (3,), f"{wp}.rails[{i}].origin") for i, r in enumerate(rails)]
    )
    directions = np.stack(
        [_unit(_get(r, "direction", f"{wp}.rails[{i}]"), f"{wp}.rails[{i}].direction") for i, r in enumerate(rails)]
    )
    lengths = as_array(_get(par, "limb_lengths", wp), (3,), f"{wp}.limb_lengths")
    if np.any(lengths <= 0):
        raise InputError(f"{wp}.limb_lengths: must be positive")
    stroke = as_array(_get(par, "stroke", wp), (2,), f"{wp}.stroke")
    if stroke[0] >= stroke[1]:
        raise InputError(f"{wp}.stroke: lower bound must be below upper bound")
    branch = par.get("branch", "+z")
    if branch not in ("+z", "-z"):
        raise InputError(f"{wp}.branch: expected '+z' or '-z', got {branch!r}")
    triglide = Triglide(
        rail_origins=origins,
        rail_directions=directions,
        platform_joints=as_array(_get(par, "platform_joints", wp), (3, 3), f"{wp}.platform_joints"),
        limb_lengths=lengths,
        stroke=(float(stroke[0]), float(stroke[1])),
        branch=branch,
    )

    wpat = _join(where, "pattern")
    pat = _object(_get(obj, "pattern", where), wpat)
    charuco = parse_charuco_pattern(pat, wpat)  # None: a chessboard
    rows, cols = pat.get("rows"), pat.get("cols")
    for k, v in (("rows", rows), ("cols", cols)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 2):
            raise InputError(f"{wpat}.{k}: expected an integer ≥ 2")
    if charuco is not None:  # rows, cols count squares; the points are the inner corners
        points, rows, cols = charuco.points(), charuco.corner_rows, charuco.corner_cols
    elif "points" in pat:
        points = as_array(pat["points"], (None, 3), f"{wpat}.points")
        if rows is not None and cols is not None and rows * cols != len(points):
            raise InputError(f"{wpat}: rows × cols = {rows * cols} but {len(points)} points are given")
    else:
        for k in ("rows", "cols"):
            v = _get(pat, k, wpat)
            if isinstance(v, bool) or not isinstance(v, int) or v < 2:
                raise InputError(f"{wpat}.{k}: expected an integer ≥ 2")
        square = _number(_get(pat, "square_mm", wpat), f"{wpat}.square_mm")
        if square <= 0:
            raise InputError(f"{wpat}.square_mm: must be positive")
        points = pattern_grid(rows, cols, square)
    if len(points) < 3:
        raise InputError(f"{wpat}: at least 3 points are needed")
    tool = as_array(obj.get("tool_point", [0, 0, 0]), (3,), f"{where}.tool_point")
    face = pat.get("printed_face", "-z")
    if face not in PRINTED_FACES:
        raise InputError(f"{wpat}.printed_face: expected '-z' or '+z', got {face!r}")
    if charuco is not None and face == "+z":
        raise InputError(
            f"{wpat}.printed_face: a ChArUco board seen from its back shows mirrored markers, which cannot "
            "be decoded: print it facing the camera (printed_face '-z')"
        )
    return HybridRobot(serial, triglide, points, rows, cols, tool, charuco=charuco, printed_face=face)


PATTERN_TYPES = ("chessboard", "charuco")


def parse_charuco_pattern(pat: dict, where: str = "robot.pattern"):
    """The :class:`~calib_core.vision.charuco.CharucoSpec` of a ``pattern`` with ``"type": "charuco"``
    (contract §7: ``dictionary``, ``rows``, ``cols`` squares, ``square_mm``, ``marker_mm``), None for
    a chessboard (``type`` absent or ``"chessboard"``); :class:`InputError` otherwise."""
    ptype = pat.get("type", "chessboard")
    if ptype not in PATTERN_TYPES:
        raise InputError(f"{where}.type: expected one of {', '.join(map(repr, PATTERN_TYPES))}, got {ptype!r}")
    if ptype == "chessboard":
        return None
    from .vision.charuco import check_charuco  # OpenCV's aruco module: only for ChArUco boards

    if "points" in pat:
        raise InputError(f"{where}.points: a ChArUco board's points follow from its squares; leave 'points' out")
    values = [_get(pat, k, where) for k in ("dictionary", "rows", "cols", "square_mm", "marker_mm")]
    return check_charuco(*values, where=where)


def _pose_ids(value: Any, n_rows: int, n_points: int, where: str) -> Array:
    """A pose's ``ids`` (contract §7): one distinct pattern point index per row of ``points_camera``."""
    if not isinstance(value, list) or any(isinstance(v, bool) or not isinstance(v, int) for v in value):
        raise InputError(f"{where}: expected a list of integer pattern point indices")
    ids = np.asarray(value, dtype=int).reshape(-1)
    if len(ids) != n_rows:
        raise InputError(f"{where}: {len(ids)} ids for {n_rows} rows of points_camera (give one id per row)")
    bad = ids[(ids < 0) | (ids >= n_points)]
    if bad.size:
        raise InputError(f"{where}: id {int(bad[0])} is not a pattern point (the pattern has points 0…{n_points - 1})")
    uniq, counts = np.unique(ids, return_counts=True)
    if np.any(counts > 1):
        raise InputError(f"{where}: id {int(uniq[counts > 1][0])} is given twice (each corner once)")
    return ids


def _pattern_only_robot(obj: dict, where: str) -> HybridRobot:
    """A robot for flange poses (contract §8): its pattern (and what else is given) validated by
    :func:`parse_robot` with the shipped arm standing in for a missing ``serial`` / ``parallel``,
    then neither kept, so joint poses are refused (:func:`parse_pose`)."""
    stand_in = default_robot_description()
    full = {
        **obj,
        "serial": obj.get("serial", stand_in["serial"]),
        "parallel": obj.get("parallel", stand_in["parallel"]),
    }
    return dataclasses.replace(parse_robot(full, where), serial=None, parallel=None)


# ------------------------------------------------------------------------ measurements (§2)
def parse_pose(p: Any, robot: HybridRobot, w: str = "pose", *, check_reach: bool = True) -> Pose:
    """One item of a measurement file's ``poses`` (contract §2), validated against ``robot``
    (shapes, pattern size, covariances, joint limits, stroke, assembly); ``w`` names it in errors.
    A pose with ``T_base_flange`` (contract §8) carries no joint values."""
    n_points = len(robot.pattern)
    _object(p, w)
    qs = qp = T_bf = None
    if "T_base_flange" in p:
        if "q_serial" in p or "q_parallel" in p:
            raise InputError(f"{w}: give either 'T_base_flange' or 'q_serial'/'q_parallel', not both")
        T_bf = as_flange_transform(p["T_base_flange"], f"{w}.T_base_flange")
    elif robot.serial is None or robot.parallel is None:
        raise InputError(
            f"{w}: joint values need robot.serial and robot.parallel, and the robot description lacks "
            "them: give each pose's measured flange pose as 'T_base_flange' instead, or describe the robot"
        )
    else:
        qs = as_array(_get(p, "q_serial", w), (robot.serial.dof,), f"{w}.q_serial")
        qp = as_array(_get(p, "q_parallel", w), (3,), f"{w}.q_parallel")
    ordered = p.get("ordered", True)
    if not isinstance(ordered, bool):
        raise InputError(f"{w}.ordered: expected true or false")
    ambiguous = p.get("half_turn_ambiguous", False)
    if not isinstance(ambiguous, bool):
        raise InputError(f"{w}.half_turn_ambiguous: expected true or false")
    if ambiguous and not ("points_camera" in p and ordered):
        raise InputError(
            f"{w}.half_turn_ambiguous: applies to ordered 'points_camera' only (their order or its exact reverse)"
        )
    if ambiguous and p.get("ids") is not None:
        raise InputError(f"{w}.half_turn_ambiguous: points with ids are identified corners, never in doubt")
    pts = T = cov = ids = None
    if p.get("ids") is not None and "points_camera" not in p:
        raise InputError(f"{w}.ids: only a pose with 'points_camera' can carry ids")
    if "points_camera" in p:
        pts = as_array(p["points_camera"], (None, 3), f"{w}.points_camera")
        if p.get("ids") is not None:
            if not ordered:
                raise InputError(f'{w}.ids: points with ids are in a known order; leave out "ordered": false')
            ids = _pose_ids(p["ids"], len(pts), n_points, f"{w}.ids")
        if ordered and ids is None and len(pts) != n_points:
            raise InputError(
                f"{w}.points_camera: {len(pts)} points, but the pattern has {n_points} "
                '(give all of them in pattern order, or set "ordered": false)'
            )
        if len(pts) < 3:
            raise InputError(f"{w}.points_camera: at least 3 points are needed")
        if "points_covariance" in p:
            cov = as_array(p["points_covariance"], (len(pts), 3, 3), f"{w}.points_covariance")
            eig = np.linalg.eigvalsh(0.5 * (cov + np.swapaxes(cov, 1, 2)))
            if np.any(eig <= 0):
                raise InputError(f"{w}.points_covariance: every 3×3 covariance must be positive definite")
    elif "T_camera_platform" in p:
        T = as_transform(p["T_camera_platform"], f"{w}.T_camera_platform")
    else:
        raise InputError(f"{w}: needs 'points_camera' or 'T_camera_platform'")
    if check_reach and T_bf is None:
        robot.serial.check_limits(qs, label=f"{w}.q_serial")
        robot.parallel.check_stroke(qp, label=f"{w}.q_parallel")
        try:
            robot.parallel.platform_position(qp)
        except InputError as exc:
            raise type(exc)(f"{w}: {exc}") from None
    return Pose(qs, qp, pts, T, ordered, cov, ids, T_base_flange=T_bf, half_turn_ambiguous=ambiguous)


def check_pose_kinds(poses: list[Pose] | tuple[Pose, ...], where: str = "poses") -> None:
    """Refuse a pose set mixing joint poses and flange poses (contract §8): the two have different
    models (with and without the triglide), so ``T_b`` would mean two things."""
    kinds = [p.is_flange_pose for p in poses]
    if any(kinds) and not all(kinds):
        first_joint, first_flange = kinds.index(False), kinds.index(True)
        raise InputError(
            f"{where}: mixes joint poses ({where}[{first_joint}] has q_serial/q_parallel) and flange poses "
            f"({where}[{first_flange}] has T_base_flange): give every pose the same way"
        )


def parse_measurements(obj: Any, *, check_reach: bool = True) -> MeasurementSet:
    """The contract's measurement file (§2) as a :class:`MeasurementSet`, fully validated."""
    _object(obj, "")
    fmt = _get(obj, "format", "")
    if fmt != MEASUREMENTS_FORMAT:
        raise InputError(f"format: expected '{MEASUREMENTS_FORMAT}', got {fmt!r}")
    units = _object(obj.get("units", {"length": "mm", "angle": "rad"}), "units")
    if units.get("length", "mm") != "mm" or units.get("angle", "rad") != "rad":
        raise InputError(f"units: only mm and rad are supported, got {units}")
    robot_obj = _get(obj, "robot", "")
    robot = parse_robot(robot_obj)

    nominal = None
    if obj.get("nominal") is not None:
        nom = _object(obj["nominal"], "nominal")
        nominal = (
            as_transform(_get(nom, "T_a", "nominal"), "nominal.T_a"),
            as_transform(_get(nom, "T_b", "nominal"), "nominal.T_b"),
        )
    noise = None
    if obj.get("noise") is not None:
        n = _object(obj["noise"], "noise")
        lat = _number(_get(n, "lateral_mm", "noise"), "noise.lateral_mm")
        dep = _number(_get(n, "depth_mm", "noise"), "noise.depth_mm")
        if lat <= 0 or dep <= 0:
            raise InputError("noise: lateral_mm and depth_mm must be positive")
        noise = NoiseModel(lat, dep)

    poses_obj = _get(obj, "poses", "")
    if not isinstance(poses_obj, list):
        raise InputError("poses: expected a list")
    if len(poses_obj) < MIN_POSES:
        raise InputError(f"poses: {len(poses_obj)} given, at least {MIN_POSES} are needed")
    poses = [parse_pose(p, robot, f"poses[{i}]", check_reach=check_reach) for i, p in enumerate(poses_obj)]
    check_pose_kinds(poses)
    return MeasurementSet(robot, tuple(poses), nominal, noise, raw_robot=robot_obj)


def load_measurements(path: str | os.PathLike) -> MeasurementSet:
    """Read and validate a measurement file; errors name the file and the offending value."""
    obj = read_json(path)
    try:
        return parse_measurements(obj)
    except InputError as exc:
        raise type(exc)(f"{path}: {exc}") from None


def measurements_to_json(
    raw_robot: dict,
    poses: list[dict],
    *,
    nominal: tuple[Array, Array] | None = None,
    noise: NoiseModel | None = None,
) -> dict:
    """Assemble a measurement file (§2) from JSON-ready parts."""
    out: dict[str, Any] = {
        "format": MEASUREMENTS_FORMAT,
        "units": {"length": "mm", "angle": "rad"},
        "robot": raw_robot,
    }
    if nominal is not None:
        out["nominal"] = {"T_a": nominal[0].tolist(), "T_b": nominal[1].tolist()}
    if noise is not None:
        out["noise"] = {"lateral_mm": noise.lateral_mm, "depth_mm": noise.depth_mm}
    out["poses"] = poses
    return out


# ----------------------------------------------------------------------------- results (§3)
def mean_position_error_mm(result: dict) -> float:
    """Mean ``|t_c − t_m|`` over the poses after calibration (mm) of a result file (§3): the
    calibration-quality figure the service's checks and the supervisor's guard use.

    Not the seed's Eq. (11) ``position_mm``: that is the twists' ``v`` difference, which mixes the
    measured pose's rotation noise times its distance from the camera into "position"."""
    return float(result["summary"]["after"]["distance_mm"]["mean"])


# ------------------------------------------------------------------------- shipped robot
def default_robot_description() -> dict:
    """The shipped SCORBOT-ER 4u + triglide description as a JSON-ready dict (contract §1)."""
    return json.loads(resources.files("calib_core.data").joinpath(DEFAULT_ROBOT).read_text())


def default_robot() -> HybridRobot:
    """The shipped SCORBOT-ER 4u + triglide robot."""
    return parse_robot(default_robot_description())
