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
    cal = calibrate(ms, method=args.method, init=args.init, robust=args.robust)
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

    images = _images_folder(args.images) if args.images else None
    if args.stereo and images is None:
        raise InputError("--stereo is the camera whose images are rendered: it needs --images DIR")
    raw = read_json(args.robot) if args.robot else default_robot_description()
    raw = raw.get("robot", raw) if isinstance(raw, dict) else raw
    robot = parse_robot(raw)
    if args.poses < 3:
        raise InputError(f"--poses must be at least 3, got {args.poses}")
    cfg = SimulationConfig(
        n_poses=args.poses,
        seed=args.seed,
        lateral_mm=args.lateral_noise,
        depth_mm=args.depth_noise,
        write_noise_model=args.write_noise_model,
    )
    if args.no_nominal:
        cfg.nominal = None
    truth_path = args.truth or str(Path(args.output).with_suffix("")) + ".truth.json"
    board = None
    if images is not None:
        from .vision.camera import StereoCamera, default_stereo_camera

        board = _rendered_board(raw, robot)
        cfg.view = cfg.view.seen_by(StereoCamera.load(args.stereo) if args.stereo else default_stereo_camera())
        # Check the output folders now, not after rendering every image.
        for path in (Path(args.output), Path(truth_path)):
            folder = path.parent if str(path.parent) else Path(".")
            if not folder.is_dir():
                raise InputError(f"{path}: cannot write, the folder {folder} does not exist")
    data = simulate(robot, raw, cfg)
    if images is not None:
        _write_images(images, cfg, data, board, Path(args.output), Path(truth_path))
    # The measurement file last (after every image and stereo.yaml): a failed run leaves none.
    write_json_atomic(args.output, data.measurements)
    write_json_atomic(truth_path, data.truth)
    xi_a = np.round(data.truth["xi_a"], 3).tolist()
    extra = f", {2 * cfg.n_poses} images in {images}" if images is not None else ""
    sys.stderr.write(f"wrote {args.output} ({cfg.n_poses} poses) and {truth_path} (true xi_a {xi_a}){extra}\n")
    return 0


def _write_images(images: Path, cfg, data, board: tuple[int, int, float], output: Path, truth: Path) -> None:
    """Render every pose's stereo pair into ``images``, save the camera, and reference both.

    Adds ``"images": {"left", "right"}`` (relative to the measurement file's folder) to each pose
    of ``data.measurements`` and ``"stereo"`` (relative to the truth file's folder) to
    ``data.truth``. If rendering or writing fails midway, the images written so far stay in the
    folder, but no measurement file refers to them (the caller writes it only afterwards).
    """
    import cv2
    import numpy as np

    from .vision.render import render_pair

    images.mkdir(parents=True, exist_ok=True)
    rows, cols, square = board
    # Image noise from its own stream, so the simulated points do not depend on the rendering.
    rng = np.random.default_rng([cfg.seed, 0x1A6E5])
    digits = max(3, len(str(cfg.n_poses - 1)))
    meas_dir, truth_dir = output.parent, truth.parent
    for i, (T, pose) in enumerate(zip(data.T_camera_platform, data.measurements["poses"], strict=True)):
        pair = render_pair(cfg.view.stereo, T, rows, cols, square, rng=rng)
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
    )
    result = m.to_json()
    if args.output:
        write_json_atomic(args.output, result)
    else:
        sys.stdout.write(json.dumps(result) + "\n")
    return 0


def _cmd_remeasure(args: argparse.Namespace) -> int:
    from .formats import parse_robot, read_json, write_json_atomic
    from .vision.camera import StereoCamera
    from .vision.detect import check_board
    from .vision.measure import remeasure_poses

    meas = read_json(args.measurements)
    if not isinstance(meas, dict) or not isinstance(meas.get("robot"), dict):
        raise InputError(f"{args.measurements}: not a measurement file with a robot description")
    robot = parse_robot(meas["robot"])
    if robot.pattern_rows is None or robot.pattern_cols is None:
        raise InputError(f"{args.measurements}: robot.pattern needs 'rows' and 'cols' to find the board in images")
    check_board(robot.pattern_rows, robot.pattern_cols)
    camera = StereoCamera.load(args.stereo)
    base = Path(args.measurements).parent
    out, failed = remeasure_poses(
        meas, base, camera, robot.pattern, robot.pattern_rows, robot.pattern_cols, detector=args.detector
    )
    if len(out["poses"]) < 3:  # one line: how many failed, and the first reason
        first = next(iter(failed.items()), None)
        why = f" (pose {first[0]}: {first[1]})" if first else ""
        raise InputError(
            f"only {len(out['poses'])} of {len(meas['poses'])} pairs could be measured; at least 3 are needed{why}"
        )
    for i, why in failed.items():
        sys.stderr.write(f"hybridcal: pose {i} left out: {why}\n")
    write_json_atomic(args.output, out)
    sys.stderr.write(f"measured {len(out['poses'])} of {len(meas['poses'])} poses into {args.output}\n")
    return 0


def _cmd_stereo_calibrate(args: argparse.Namespace) -> int:
    from .formats import write_text_atomic
    from .vision.stereo_calibration import format_stereo_report, stereo_calibrate

    cal = stereo_calibrate(args.folder, args.rows, args.cols, args.square, detector=args.detector)
    report = format_stereo_report(cal)
    if args.report:
        write_text_atomic(args.report, report)
    folder = Path(args.output).parent if str(Path(args.output).parent) else Path(".")
    if not folder.is_dir():
        raise InputError(f"{args.output}: cannot write, the folder {folder} does not exist")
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
    p.add_argument("--report", help="write the human-readable report here instead of stderr")
    p.add_argument("-q", "--quiet", action="store_true", help="no report on stderr")
    p.set_defaults(func=_cmd_calibrate)

    p = sub.add_parser("measure", help="chessboard corners in the camera frame from a stereo pair")
    p.add_argument("--stereo", required=True, help="stereo camera file (OpenCV YAML, contract §4)")
    p.add_argument("--left", required=True, help="left image")
    p.add_argument("--right", required=True, help="right image")
    p.add_argument("--rows", type=int, required=True, help="inner corners per column")
    p.add_argument("--cols", type=int, required=True, help="inner corners per row")
    p.add_argument("--square", type=float, required=True, help="square size, mm")
    p.add_argument("-o", "--output", help="output JSON (default: stdout)")
    p.add_argument("--detector", choices=("classic", "sb"), default="classic")
    p.add_argument("--pixel-sigma", type=float, help="corner noise in px (default: estimated from the pair)")
    p.add_argument("--no-refine", action="store_true", help="skip the reprojection refinement of the pose")
    p.set_defaults(func=_cmd_measure)

    p = sub.add_parser("remeasure", help="measure every pose of a measurement file from its stereo images")
    p.add_argument("measurements", help="measurement file whose poses reference 'images'")
    p.add_argument("--stereo", required=True, help="stereo camera file (OpenCV YAML)")
    p.add_argument("-o", "--output", required=True, help="measurement file to write")
    p.add_argument("--detector", choices=("classic", "sb"), default="classic")
    p.set_defaults(func=_cmd_remeasure)

    p = sub.add_parser("stereo-calibrate", help="calibrate the stereo camera from chessboard image pairs")
    p.add_argument("folder", help="folder of NAME_left.png / NAME_right.png pairs (or left/ and right/)")
    p.add_argument("--rows", type=int, required=True, help="inner corners per column")
    p.add_argument("--cols", type=int, required=True, help="inner corners per row")
    p.add_argument("--square", type=float, required=True, help="square size, mm")
    p.add_argument("-o", "--output", required=True, help="stereo camera file to write (OpenCV YAML)")
    p.add_argument("--report", help="write the report here instead of stderr")
    p.add_argument("--detector", choices=("classic", "sb"), default="classic")
    p.set_defaults(func=_cmd_stereo_calibrate)

    p = sub.add_parser("simulate", help="write a simulated measurement file and its truth")
    p.add_argument("-o", "--output", required=True, help="measurement file to write")
    p.add_argument("--poses", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lateral-noise", type=float, default=0.1, help="corner noise across the ray, mm")
    p.add_argument("--depth-noise", type=float, default=0.3, help="corner noise along the ray, mm")
    p.add_argument("--truth", help="truth file (default: OUTPUT with .truth.json)")
    p.add_argument("--robot", help="robot description JSON (default: the shipped SCORBOT-ER 4u + triglide)")
    p.add_argument("--no-nominal", action="store_true", help="leave the nominal T_a, T_b out of the file")
    p.add_argument("--write-noise-model", action="store_true", help="put the true noise sigmas into the file")
    p.add_argument(
        "--images",
        help="also render each pose's stereo pair into this new or empty folder (with its stereo.yaml)",
    )
    p.add_argument("--stereo", help="stereo camera file for --images (default: the simulator's rig)")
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
