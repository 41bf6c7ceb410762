"""``hybridcal``: the command line (contract §5).

Every user error ends as one line on stderr (``hybridcal: error: ...``) and a non-zero exit code
(2 bad input, 3 undetermined parameters, 4 no convergence); results are written atomically, so a
failed run leaves no file behind.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from .errors import HybridCalError, InputError


class _ArgumentParser(argparse.ArgumentParser):
    """argparse that reports usage errors in the same one-line form (exit 2)."""

    def error(self, message: str):  # type: ignore[override]
        raise InputError(message)


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from .formats import load_measurements, write_json_atomic, write_text_atomic
    from .identification import calibrate
    from .report import format_report

    ms = load_measurements(args.measurements)
    cal = calibrate(ms, method=args.method, init=args.init, robust=args.robust, robot_noise=args.robot_noise)
    result = cal.to_json()
    report = format_report(cal, ms.nominal)
    # The report file first: if it cannot be written, no result is left behind either.
    if args.report:
        write_text_atomic(args.report, report)
    if args.output:
        write_json_atomic(args.output, result)
    else:
        sys.stdout.write(json.dumps(result, indent=2) + "\n")
    if not args.report and not args.quiet:
        sys.stderr.write(report)
    return 0


def _images_folder(value: str) -> Path:
    """The ``--images`` folder: new or empty (so old images cannot be mixed into the data set)."""
    folder = Path(value)
    if folder.exists():
        if not folder.is_dir():
            raise InputError(f"--images {folder}: exists and is not a folder")
        if any(folder.iterdir()):
            raise InputError(f"--images {folder}: the folder is not empty (give a new or an empty folder)")
    return folder


def _rendered_board(raw: dict, robot) -> tuple[int, int, float]:
    """``(rows, cols, square_mm)`` of the robot's chessboard, which the renderer draws (contract §1)."""
    import numpy as np

    from .robot import pattern_grid

    pat = raw.get("pattern", {}) if isinstance(raw, dict) else {}
    rows, cols, square = pat.get("rows"), pat.get("cols"), pat.get("square_mm")
    if rows is None or cols is None or not isinstance(square, (int, float)) or isinstance(square, bool):
        raise InputError("--images needs the robot's pattern as 'rows', 'cols' and 'square_mm' (a chessboard to draw)")
    square = float(square)
    if robot.pattern.shape != (rows * cols, 3) or not np.allclose(
        robot.pattern, pattern_grid(rows, cols, square), atol=1e-6
    ):
        raise InputError("--images: the pattern's 'points' are not its rows × cols grid, so it cannot be drawn")
    return int(rows), int(cols), square


def _relative(path: Path, start: Path) -> str:
    """``path`` relative to the folder ``start``, with forward slashes (portable in JSON)."""
    return Path(os.path.relpath(path.resolve(), start.resolve())).as_posix()


def _cmd_simulate(args: argparse.Namespace) -> int:
    import numpy as np

    from .formats import default_robot_description, parse_robot, read_json, write_json_atomic
    from .simulate import SimulationConfig, simulate

    if args.robot == GENERIC_ROBOT:
        return _simulate_generic(args)
    images = _images_folder(args.images) if args.images else None
    if args.stereo and images is None:
        raise InputError("--stereo is the camera whose images are rendered: it needs --images DIR")
    raw = read_json(args.robot) if args.robot else default_robot_description()
    raw = raw.get("robot", raw) if isinstance(raw, dict) else raw
    spec = charuco_from_options(args)
    if spec is not None:  # the robot's board replaced by this ChArUco board
        raw = {**raw, "pattern": spec.to_json()} if isinstance(raw, dict) else raw
    robot = parse_robot(raw)
    if args.occlusion and robot.charuco is None:
        raise InputError("--occlusion hides parts of a ChArUco board: add --board charuco (or a robot with one)")
    if args.poses < 3:
        raise InputError(f"--poses must be at least 3, got {args.poses}")
    cfg = SimulationConfig(
        n_poses=args.poses,
        seed=args.seed,
        lateral_mm=args.lateral_noise,
        depth_mm=args.depth_noise,
        write_noise_model=args.write_noise_model,
        occlusion=args.occlusion or 0.0,
    )
    if args.no_nominal:
        cfg.nominal = None
    truth_path = _truth_path(args)
    board = None
    if images is not None:
        from .vision.camera import StereoCamera, default_stereo_camera

        board = robot.charuco if robot.charuco is not None else _rendered_board(raw, robot)
        cfg.view = cfg.view.seen_by(StereoCamera.load(args.stereo) if args.stereo else default_stereo_camera())
        _check_folders(args.output, truth_path)  # now, not after rendering every image
    data = simulate(robot, raw, cfg)
    if images is not None:
        _write_images(images, cfg, data, board, Path(args.output), Path(truth_path), printed_face=robot.printed_face)
    # The measurement file last (after every image and stereo.yaml): a failed run leaves none.
    write_json_atomic(args.output, data.measurements)
    write_json_atomic(truth_path, data.truth)
    xi_a = np.round(data.truth["xi_a"], 3).tolist()
    extra = f", {2 * cfg.n_poses} images in {images}" if images is not None else ""
    sys.stderr.write(f"wrote {args.output} ({cfg.n_poses} poses) and {truth_path} (true xi_a {xi_a}){extra}\n")
    return 0


def _truth_path(args: argparse.Namespace) -> str:
    """``--truth``, or the output's name with ``.truth.json``."""
    return args.truth or str(Path(args.output).with_suffix("")) + ".truth.json"


def _check_folders(*paths: str) -> None:
    """Refuse output paths whose folder does not exist, before any work is done."""
    for path in map(Path, paths):
        folder = path.parent if str(path.parent) else Path(".")
        if not folder.is_dir():
            raise InputError(f"{path}: cannot write, the folder {folder} does not exist")


GENERIC_ROBOT = "generic"
"""``simulate --robot generic``: a generic 6-DOF arm that reports its flange poses (contract §8)."""


def _simulate_generic(args: argparse.Namespace) -> int:
    """``simulate --robot generic``: flange poses of a UR5-like arm, reported with the robot's noise."""
    import numpy as np

    from .formats import write_json_atomic
    from .simulate import FlangeSimulationConfig, simulate_flange

    if args.images or args.stereo or args.no_nominal or args.write_noise_model:
        raise InputError(
            "--robot generic writes flange poses only: --images, --stereo, --no-nominal and "
            "--write-noise-model do not apply (its file has no nominal)"
        )
    if args.poses < 3:
        raise InputError(f"--poses must be at least 3, got {args.poses}")
    cfg = FlangeSimulationConfig(
        n_poses=args.poses,
        seed=args.seed,
        lateral_mm=args.lateral_noise,
        depth_mm=args.depth_noise,
        robot_translation_mm=args.robot_translation_noise,
        robot_rotation_rad=args.robot_rotation_noise,
    )
    truth_path = _truth_path(args)
    _check_folders(args.output, truth_path)
    data = simulate_flange(cfg)
    write_json_atomic(args.output, data.measurements)
    write_json_atomic(truth_path, data.truth)
    xi_a = np.round(data.truth["xi_a"], 3).tolist()
    sys.stderr.write(
        f"wrote {args.output} ({cfg.n_poses} flange poses of a generic arm) and {truth_path} (true xi_a {xi_a})\n"
    )
    return 0


def _write_images(images: Path, cfg, data, board, output: Path, truth: Path, *, printed_face: str = "-z") -> None:
    """Render every pose's stereo pair into ``images``, save the camera, and reference both.

    Adds ``"images": {"left", "right"}`` (relative to the measurement file's folder) to each pose
    of ``data.measurements`` and ``"stereo"`` (relative to the truth file's folder) to
    ``data.truth``. If rendering or writing fails midway, the images written so far stay in the
    folder, but no measurement file refers to them (the caller writes it only afterwards).
    """
    import cv2
    import numpy as np

    from .vision.render import charuco_texture, render_pair

    images.mkdir(parents=True, exist_ok=True)
    # ``board``: (rows, cols, square_mm) of a chessboard, or a ChArUco board (with each pose's occluder).
    rows, cols, square = board if isinstance(board, tuple) else (0, 0, 0.0)
    # Image noise from its own stream, so the simulated points do not depend on the rendering.
    rng = np.random.default_rng([cfg.seed, 0x1A6E5])
    digits = max(3, len(str(cfg.n_poses - 1)))
    meas_dir, truth_dir = output.parent, truth.parent
    for i, (T, pose) in enumerate(zip(data.T_camera_platform, data.measurements["poses"], strict=True)):
        texture = None
        if not isinstance(board, tuple):
            hand = data.occluders[i] if data.occluders else None
            texture = charuco_texture(board, occluders=() if hand is None else (hand,))
        pair = render_pair(cfg.view.stereo, T, rows, cols, square, rng=rng, texture=texture, printed_face=printed_face)
        refs = {}
        for side, image in zip(("left", "right"), pair, strict=True):
            path = images / f"pose_{i:0{digits}d}_{side}.png"
            if not cv2.imwrite(str(path), image):
                raise InputError(f"{path}: cannot write the image")
            refs[side] = _relative(path, meas_dir)
        pose["images"] = refs
    stereo_path = images / "stereo.yaml"
    cfg.view.stereo.save(stereo_path)
    data.truth["stereo"] = _relative(stereo_path, truth_dir)


def _cmd_measure(args: argparse.Namespace) -> int:
    from .formats import write_json_atomic
    from .robot import pattern_grid
    from .vision.camera import StereoCamera
    from .vision.detect import check_board
    from .vision.measure import measure_pair, read_image

    spec = charuco_from_options(args)
    if spec is not None:
        from .vision.charuco import measure_charuco_pair

        camera = StereoCamera.load(args.stereo)
        left, right = read_image(args.left, camera), read_image(args.right, camera)
        m = measure_charuco_pair(camera, left, right, spec, pixel_sigma=args.pixel_sigma, refine=not args.no_refine)
        _write_or_print(args.output, m.to_json())
        return 0
    if args.rows is None or args.cols is None:
        raise InputError("measure needs --rows and --cols (inner corners) for a chessboard, or --board charuco")
    check_board(args.rows, args.cols)
    if not args.square > 0:
        raise InputError(f"--square must be positive, got {args.square}")
    camera = StereoCamera.load(args.stereo)
    left = read_image(args.left, camera)
    right = read_image(args.right, camera)
    m = measure_pair(
        camera,
        left,
        right,
        args.rows,
        args.cols,
        pattern_grid(args.rows, args.cols, args.square),
        detector=args.detector,
        pixel_sigma=args.pixel_sigma,
        refine=not args.no_refine,
        printed_face=args.printed_face,
    )
    result = m.to_json()
    if args.output:
        write_json_atomic(args.output, result)
    else:
        sys.stdout.write(json.dumps(result) + "\n")
    return 0


CHARUCO_OPTIONS = ("dictionary", "squares_x", "squares_y", "marker")


def charuco_from_options(args: argparse.Namespace):
    """The ChArUco board of ``--board charuco --dictionary D --squares-x C --squares-y R --square S
    --marker M`` (contract §7), or None for ``--board chessboard``; mixed-up options are refused."""
    given = [k for k in CHARUCO_OPTIONS if getattr(args, k, None) is not None]
    if args.board != "charuco":
        if given:
            flag = "--" + given[0].replace("_", "-")
            raise InputError(f"{flag} describes a ChArUco board: add --board charuco")
        return None
    from .vision.charuco import check_charuco

    for flag in ("rows", "cols"):
        if getattr(args, flag, None) is not None:
            raise InputError(
                f"--{flag} counts a chessboard's inner corners: a ChArUco board takes --squares-x/--squares-y"
            )
    missing = [k for k in (*CHARUCO_OPTIONS, "square") if getattr(args, k, None) is None]
    if missing:
        names = ", ".join("--" + k.replace("_", "-") for k in missing)
        raise InputError(f"--board charuco needs {names}")
    return check_charuco(
        args.dictionary, args.squares_y, args.squares_x, args.square, args.marker,
        where="--board charuco",
    )  # fmt: skip


def _write_or_print(output: str | None, result: dict) -> None:
    from .formats import write_json_atomic

    if output:
        write_json_atomic(output, result)
    else:
        sys.stdout.write(json.dumps(result) + "\n")


def add_charuco_options(p: argparse.ArgumentParser, *, square: bool = False) -> None:
    """``--board``, ``--dictionary``, ``--squares-x``, ``--squares-y``, ``--marker`` (and ``--square``)."""
    p.add_argument("--board", choices=("chessboard", "charuco"), default="chessboard", help="board type")
    p.add_argument("--dictionary", help="ChArUco: OpenCV ArUco dictionary, e.g. DICT_5X5_100")
    p.add_argument("--squares-x", type=int, help="ChArUco: squares along the board's x (columns)")
    p.add_argument("--squares-y", type=int, help="ChArUco: squares along the board's y (rows)")
    p.add_argument("--marker", type=float, help="ChArUco: marker side, mm (smaller than --square)")
    if square:
        p.add_argument("--square", type=float, help="ChArUco: square side, mm")


def _cmd_remeasure(args: argparse.Namespace) -> int:
    from .formats import parse_robot, read_json
    from .vision.camera import StereoCamera
    from .vision.detect import check_board
    from .vision.measure import remeasure_poses

    meas = read_json(args.measurements)
    if not isinstance(meas, dict) or not isinstance(meas.get("robot"), dict):
        raise InputError(f"{args.measurements}: not a measurement file with a robot description")
    robot = parse_robot(meas["robot"])
    if robot.charuco is not None:
        from .vision.charuco import remeasure_charuco_poses

        camera = StereoCamera.load(args.stereo)
        out, failed = remeasure_charuco_poses(meas, Path(args.measurements).parent, camera, robot.charuco)
        return _finish_remeasure(args, meas, out, failed)
    if robot.pattern_rows is None or robot.pattern_cols is None:
        raise InputError(f"{args.measurements}: robot.pattern needs 'rows' and 'cols' to find the board in images")
    check_board(robot.pattern_rows, robot.pattern_cols)
    camera = StereoCamera.load(args.stereo)
    base = Path(args.measurements).parent
    face = args.printed_face or robot.printed_face  # the option overrides the robot description's
    out, failed = remeasure_poses(
        meas,
        base,
        camera,
        robot.pattern,
        robot.pattern_rows,
        robot.pattern_cols,
        detector=args.detector,
        printed_face=face,
    )
    return _finish_remeasure(args, meas, out, failed)


def _finish_remeasure(args: argparse.Namespace, meas: dict, out: dict, failed: dict[int, str]) -> int:
    from .formats import write_json_atomic

    if len(out["poses"]) < 3:  # one line: how many failed, and the first reason
        first = next(iter(failed.items()), None)
        why = f" (pose {first[0]}: {first[1]})" if first else ""
        raise InputError(
            f"only {len(out['poses'])} of {len(meas['poses'])} pairs could be measured; at least 3 are needed{why}"
        )
    for i, why in failed.items():
        sys.stderr.write(f"hybridcal: pose {i} left out: {why}\n")
    write_json_atomic(args.output, out)
    ambiguous = sum(bool(p.get("half_turn_ambiguous")) for p in out["poses"])
    extra = f" ({ambiguous} with an ambiguous half turn, for calibrate to resolve)" if ambiguous else ""
    sys.stderr.write(f"measured {len(out['poses'])} of {len(meas['poses'])} poses into {args.output}{extra}\n")
    return 0


def _cmd_stereo_calibrate(args: argparse.Namespace) -> int:
    from .formats import write_json_atomic, write_text_atomic
    from .vision.stereo_calibration import format_stereo_report, stereo_calibrate

    _check_folders(*(path for path in (args.output, args.json) if path))
    cal = stereo_calibrate(
        args.folder, args.rows, args.cols, args.square, detector=args.detector, keep_outliers=args.keep_outliers
    )
    report = format_stereo_report(cal)
    if args.report:
        write_text_atomic(args.report, report)
    if args.json:
        write_json_atomic(args.json, cal.to_json())
    cal.camera.save(args.output)
    if not args.report:
        sys.stderr.write(report)
    return 0


def _cmd_register(args: argparse.Namespace) -> int:
    """Contract §9: register the anatomy, write ``hybrid-registration-result/1``."""
    from .anatomy import load_mesh, register
    from .anatomy.files import load_points, load_targets
    from .formats import write_json_atomic

    if (args.mesh is None) != (args.surface_points is None):
        raise InputError("--mesh and --surface-points go together (the surface refinement needs both)")
    X, names, _ = load_points(args.model_fiducials, minimum=3)
    Y, _, cov = load_points(args.measured_fiducials, minimum=3, allow_covariances=True)
    targets = load_targets(args.targets) if args.targets else None
    mesh = surface = None
    if args.mesh:
        mesh = load_mesh(args.mesh)
        surface, _, _ = load_points(args.surface_points, minimum=6)
    reg = register(
        X, Y, covariances=cov, fle_mm=args.fle_mm, targets=targets, mesh=mesh, surface_points=surface, names=names
    )
    result = reg.to_json()
    if args.output:
        write_json_atomic(args.output, result)
    else:
        sys.stdout.write(json.dumps(result, indent=2) + "\n")
    for w in reg.warnings:
        sys.stderr.write(f"hybridcal: warning: {w}\n")
    return 0


def build_parser(extend=None) -> argparse.ArgumentParser:
    """The parser; ``extend(subparsers)`` adds commands (the service adds ``serve`` and ``token``)."""
    from .identification import INITS, METHODS
    from .identification.points_ml import ROBUST_LOSSES
    from .identification.robot_noise import ROBOT_NOISE_MODES

    parser = _ArgumentParser(prog="hybridcal", description="Calibration of the hybrid surgical robot.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_ArgumentParser)

    p = sub.add_parser("calibrate", help="identify T_a and T_b from a measurement file")
    p.add_argument("measurements", help="measurement file (hybrid-calibration-measurements/1)")
    p.add_argument("-o", "--output", help="result file (default: stdout)")
    p.add_argument("--method", choices=METHODS, default="points-ml")
    p.add_argument(
        "--init",
        choices=INITS,
        default="best",
        help="starting point (default: the better of nominal and closed form)",
    )
    p.add_argument("--robust", choices=ROBUST_LOSSES, help="robust loss for points-ml")
    p.add_argument(
        "--robot-noise",
        choices=ROBOT_NOISE_MODES,
        default="auto",
        help="estimate the robot's own pose error as a noise term (points-ml; auto: for flange poses)",
    )
    p.add_argument("--report", help="write the human-readable report here instead of stderr")
    p.add_argument("-q", "--quiet", action="store_true", help="no report on stderr")
    p.set_defaults(func=_cmd_calibrate)

    p = sub.add_parser("measure", help="chessboard corners in the camera frame from a stereo pair")
    p.add_argument("--stereo", required=True, help="stereo camera file (OpenCV YAML, contract §4)")
    p.add_argument("--left", required=True, help="left image")
    p.add_argument("--right", required=True, help="right image")
    p.add_argument("--rows", type=int, help="chessboard: inner corners per column")
    p.add_argument("--cols", type=int, help="chessboard: inner corners per row")
    p.add_argument("--square", type=float, required=True, help="square size, mm")
    add_charuco_options(p)
    p.add_argument("-o", "--output", help="output JSON (default: stdout)")
    p.add_argument("--detector", choices=("classic", "sb"), default="classic")
    p.add_argument("--pixel-sigma", type=float, help="corner noise in px (default: estimated from the pair)")
    p.add_argument("--no-refine", action="store_true", help="skip the reprojection refinement of the pose")
    p.add_argument(
        "--printed-face",
        choices=("-z", "+z"),
        default="-z",
        help="the platform side the board is printed on (contract §7; default -z)",
    )
    p.set_defaults(func=_cmd_measure)

    p = sub.add_parser("remeasure", help="measure every pose of a measurement file from its stereo images")
    p.add_argument("measurements", help="measurement file whose poses reference 'images'")
    p.add_argument("--stereo", required=True, help="stereo camera file (OpenCV YAML)")
    p.add_argument("-o", "--output", required=True, help="measurement file to write")
    p.add_argument("--detector", choices=("classic", "sb"), default="classic")
    p.add_argument(
        "--printed-face",
        choices=("-z", "+z"),
        help="the platform side the board is printed on (default: the robot's pattern.printed_face)",
    )
    p.set_defaults(func=_cmd_remeasure)

    p = sub.add_parser("stereo-calibrate", help="calibrate the stereo camera from chessboard image pairs")
    p.add_argument("folder", help="folder of NAME_left.png / NAME_right.png pairs (or left/ and right/)")
    p.add_argument("--rows", type=int, required=True, help="inner corners per column")
    p.add_argument("--cols", type=int, required=True, help="inner corners per row")
    p.add_argument("--square", type=float, required=True, help="square size, mm")
    p.add_argument("-o", "--output", required=True, help="stereo camera file to write (OpenCV YAML)")
    p.add_argument("--report", help="write the report here instead of stderr")
    p.add_argument("--json", help="also write the report as JSON here")
    p.add_argument("--detector", choices=("classic", "sb"), default="classic")
    p.add_argument(
        "--keep-outliers",
        action="store_true",
        help="keep views whose error is far above the others' (default: leave them out and calibrate again)",
    )
    p.set_defaults(func=_cmd_stereo_calibrate)

    p = sub.add_parser("simulate", help="write a simulated measurement file and its truth")
    p.add_argument("-o", "--output", required=True, help="measurement file to write")
    p.add_argument("--poses", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lateral-noise", type=float, default=0.1, help="corner noise across the ray, mm")
    p.add_argument("--depth-noise", type=float, default=0.3, help="corner noise along the ray, mm")
    p.add_argument("--truth", help="truth file (default: OUTPUT with .truth.json)")
    p.add_argument(
        "--robot",
        help="robot description JSON (default: the shipped SCORBOT-ER 4u + triglide), or 'generic': a "
        "UR5-like arm whose poses carry its reported flange pose (T_base_flange, contract §8)",
    )
    p.add_argument(
        "--robot-translation-noise",
        type=float,
        default=0.5,
        help="--robot generic: σ per axis of the reported flange position, mm (default 0.5)",
    )
    p.add_argument(
        "--robot-rotation-noise",
        type=float,
        default=0.02 * 3.141592653589793 / 180,
        help="--robot generic: σ per axis of the reported flange rotation, rad (default 0.000349 = 0.02°)",
    )
    p.add_argument("--no-nominal", action="store_true", help="leave the nominal T_a, T_b out of the file")
    p.add_argument("--write-noise-model", action="store_true", help="put the true noise sigmas into the file")
    p.add_argument(
        "--images",
        help="also render each pose's stereo pair into this new or empty folder (with its stereo.yaml)",
    )
    p.add_argument("--stereo", help="stereo camera file for --images (default: the simulator's rig)")
    add_charuco_options(p, square=True)
    p.add_argument(
        "--occlusion",
        type=float,
        help="ChArUco: fraction of poses whose board is partly covered (their points carry ids)",
    )
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("register", help="register the patient's anatomy: T_camera_model from fiducials (+ surface)")
    p.add_argument(
        "--model-fiducials", required=True, help='fiducials in the model (CT) frame: {"points": N×3, "names"}'
    )
    p.add_argument("--measured-fiducials", required=True, help="the same fiducials in the camera frame (+ covariances)")
    p.add_argument("--mesh", help="bone surface, model frame: STL (binary or ASCII), PLY or OBJ, mm")
    p.add_argument("--surface-points", help="points digitised on the bone, camera frame (with --mesh)")
    p.add_argument("--targets", help="named targets, model frame, for the predicted TRE")
    p.add_argument("--fle-mm", type=float, help="fiducial localisation error, 3-D RMS, mm (default: from the FRE)")
    p.add_argument("-o", "--output", help="result file, hybrid-registration-result/1 (default: stdout)")
    p.set_defaults(func=_cmd_register)
    if extend is not None:
        extend(sub)
    return parser


def main(argv: list[str] | None = None, *, extend=None) -> int:
    """Entry point of the console script; returns the exit code."""
    try:
        args = build_parser(extend).parse_args(argv)
        return args.func(args)
    except HybridCalError as exc:
        sys.stderr.write(f"hybridcal: error: {exc}\n")
        return exc.exit_code
    except KeyboardInterrupt:
        sys.stderr.write("hybridcal: interrupted\n")
        return 130
    except OSError as exc:  # e.g. the output folder does not exist or is not writable
        sys.stderr.write(f"hybridcal: error: {exc.filename or ''}: {exc.strerror or exc}\n")
        return 2


if __name__ == "__main__":
    sys.exit(main())
