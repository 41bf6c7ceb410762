"""Benchmark of the identification of T_a and T_b: accuracy against the Cramér–Rao bound, and speed.

On simulated data sets (``calib_core.simulate``: 30 poses, corner noise 0.1 mm across and 0.3 mm
along the viewing ray) it compares

- ``paper``: the seed's LM on log(T_m T_c⁻¹) (``calibrate(method="paper")``),
- ``points-ml``: maximum likelihood on the corners (``calibrate(method="points-ml")``),
- OpenCV ``calibrateRobotWorldHandEye`` (Shah, Li) on the per-pose Umeyama fits of the chessboard,
- the Cramér–Rao lower bound (CRLB) at the true parameters with the true noise model,

as the RMS over the data sets of the translation error |t_est − t_true| (mm) and the rotation angle
of R_est R_trueᵀ (rad) of T_a and of T_b, and times every method in the same run (medians). Then it
times points-ml on one data set of 3000 poses.

    python benchmarks/bench_identification.py [--sets 20] [--quick] [--output DIR]

The full run writes ``benchmarks/results/identification.md`` and ``identification.json``; ``--quick``
(4 sets, fewer repeats, a smoke check) writes nothing unless ``--output`` is given.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import scipy

from calib_core import se3
from calib_core.formats import MeasurementSet, default_robot, default_robot_description, parse_measurements
from calib_core.identification import calibrate
from calib_core.identification.initial import robot_world_hand_eye
from calib_core.registration import umeyama
from calib_core.robot import HybridRobot
from calib_core.simulate import SimulationConfig, ray_covariance, simulate

import common  # benchmarks/common.py (run as a script: its folder is on sys.path)

Array = np.ndarray

SEEDS = tuple(range(1, 101))  # data set i uses seed SEEDS[i]
SEED_3000 = 0  # SimulationConfig(n_poses=3000) with its default seed
METHODS = ("paper", "points-ml", "opencv-shah", "opencv-li")
LABELS = {
    "paper": "paper",
    "points-ml": "points-ml",
    "opencv-shah": "OpenCV Shah",
    "opencv-li": "OpenCV Li",
    "crlb": "CRLB",
}
FIGURES = ("Ta_trans_mm", "Ta_rot_rad", "Tb_trans_mm", "Tb_rot_rad")
FIGURE_LABELS = ("T_a translation (mm)", "T_a rotation (rad)", "T_b translation (mm)", "T_b rotation (rad)")

# Targets of the issue.
CRLB_FACTOR = 1.2  # points-ml RMS ≤ 1.2 × CRLB on all four figures
SHAH_ACCURACY_FACTOR = 5.0  # Shah's T_a translation RMS ≥ 5 × points-ml's
TIME_30_MS = 20.0  # points-ml, 30 poses
TIME_SHAH_FACTOR = 5.0  # points-ml ≤ 5 × OpenCV Shah (with its 30 pose fits)
TIME_3000_FACTOR = 100.0  # 3000 poses ≤ 100 × 30 poses
SMALL_PER_ROUND = 10  # 30-pose calls timed after each 3000-pose call


# ------------------------------------------------------------------------------------ methods
def opencv_fit(ms: MeasurementSet, method: str) -> tuple[Array, Array]:
    """OpenCV robot-world/hand-eye on the per-pose chessboard fits, from the raw measurement set.

    Everything from the measurement set on is included (as it is in ``calibrate``): the serial and
    parallel forward kinematics, one batched Umeyama fit of the 30 poses, and OpenCV's solve.
    """
    robot = ms.robot
    Y = np.stack([p.points_camera for p in ms.poses])
    T_camera_platform = umeyama(robot.pattern, Y)  # (P, 4, 4), the 30 pose fits in one call
    P = robot.parallel.platform_position(np.stack([p.q_parallel for p in ms.poses]))
    G = robot.serial.forward_kinematics(np.stack([p.q_serial for p in ms.poses]))
    M = T_camera_platform @ se3.inverse(se3.translation(P))
    return robot_world_hand_eye(M, G, method=method)


def run_method(ms: MeasurementSet, method: str) -> tuple[Array, Array, float | None]:
    """``(T_a, T_b, solve_seconds)``; ``solve_seconds`` is None for OpenCV (no such field)."""
    if method in ("paper", "points-ml"):
        cal = calibrate(ms, method=method)
        return cal.T_a, cal.T_b, cal.solve_seconds
    T_a, T_b = opencv_fit(ms, method.removeprefix("opencv-"))
    return T_a, T_b, None


def pose_error(T_est: Array, T_true: Array) -> tuple[float, float]:
    """Translation error |t_est − t_true| (mm) and rotation angle of R_est R_trueᵀ (rad)."""
    dt_mm = float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))
    angle = float(se3.rotation_angle(T_est[:3, :3] @ T_true[:3, :3].T))
    return dt_mm, angle


def left_delta(T_est: Array, T_true: Array) -> Array:
    """Left perturbation δ with T_est = exp(δ^) T_true, (6,) as (v, w)."""
    return se3.log_se3(T_est @ se3.inverse(T_true))


# --------------------------------------------------------------------------------------- CRLB
def model_geometry(robot: HybridRobot, ms: MeasurementSet, T_a: Array, T_b: Array) -> tuple[Array, Array, Array]:
    """Predicted corners ŷ (P, N, 3), ``T_camera_flange`` (P, 4, 4) and z = T_b u (P, N, 3)."""
    G = robot.serial.forward_kinematics(np.stack([p.q_serial for p in ms.poses]))
    P = robot.parallel.platform_position(np.stack([p.q_parallel for p in ms.poses]))
    u = robot.pattern[None, :, :] + P[:, None, :]  # corners in the parallel base frame
    z = u @ T_b[:3, :3].T + T_b[:3, 3]  # corners in the flange frame
    T_af = T_a @ G
    y_hat = np.einsum("pij,pnj->pni", T_af[:, :3, :3], z) + T_af[:, None, :3, 3]
    return y_hat, T_af, z


def corner_jacobian(y_hat: Array, T_af: Array, z: Array) -> Array:
    """J (P, N, 3, 12) of ŷ w.r.t. left perturbations δa (camera frame) and δb (flange frame).

    ∂ŷ/∂δa = [I, −hat(ŷ)],  ∂ŷ/∂δb = R_{camera←flange} [I, −hat(T_b u)].
    """
    J = np.empty(y_hat.shape + (12,))
    J[..., :3] = np.eye(3)
    J[..., 3:6] = -se3.hat(y_hat)
    R = T_af[:, None, :3, :3]
    J[..., 6:9] = np.broadcast_to(R, J[..., 6:9].shape)
    J[..., 9:12] = -R @ se3.hat(z)
    return J


def check_jacobian(robot: HybridRobot, ms: MeasurementSet, T_a: Array, T_b: Array) -> float:
    """Compare the analytic corner Jacobian with central differences; returns the max abs error."""
    y_hat, T_af, z = model_geometry(robot, ms, T_a, T_b)
    J = corner_jacobian(y_hat, T_af, z)
    J_num = np.empty_like(J)
    h = 1e-5
    for k in range(12):
        d = np.zeros(12)
        d[k] = h
        yp = model_geometry(robot, ms, se3.exp_se3(d[:6]) @ T_a, se3.exp_se3(d[6:]) @ T_b)[0]
        ym = model_geometry(robot, ms, se3.exp_se3(-d[:6]) @ T_a, se3.exp_se3(-d[6:]) @ T_b)[0]
        J_num[..., k] = (yp - ym) / (2 * h)
    err = float(np.max(np.abs(J - J_num)))
    scale = float(np.max(np.abs(J)))
    assert err < 1e-6 * scale, f"corner Jacobian disagrees with finite differences: {err:.3e} (scale {scale:.3e})"
    return err


def fisher_information(robot: HybridRobot, ms: MeasurementSet, cfg: SimulationConfig) -> tuple[Array, Array]:
    """F = Σ_k J_kᵀ Σ_k⁻¹ J_k (12, 12) at the true parameters, true noise; also ŷ (P, N, 3)."""
    y_hat, T_af, z = model_geometry(robot, ms, cfg.T_a, cfg.T_b)
    J = corner_jacobian(y_hat, T_af, z).reshape(-1, 3, 12)
    cov = ray_covariance(y_hat, cfg.lateral_mm, cfg.depth_mm).reshape(-1, 3, 3)
    Jw = np.linalg.solve(cov, J)  # Σ⁻¹ J
    return np.einsum("kia,kib->ab", J, Jw), y_hat


def figure_maps(T_a: Array, T_b: Array) -> list[Array]:
    """Linear maps from (δa, δb) (12,) to the error vector behind each of the four figures."""
    L = []
    for off, T in ((0, T_a), (6, T_b)):
        Lt = np.zeros((3, 12))
        Lt[:, off : off + 3] = np.eye(3)
        Lt[:, off + 3 : off + 6] = -se3.hat(T[:3, 3])  # δt = v + w × t (left perturbation)
        Lr = np.zeros((3, 12))
        Lr[:, off + 3 : off + 6] = np.eye(3)
        L += [Lt, Lr]
    return L  # order of FIGURES


def crlb_figures(C: Array, T_a: Array, T_b: Array) -> Array:
    """Expected squared error (4,) of an efficient estimator, E|L δ|² = trace(L C Lᵀ)."""
    return np.array([np.trace(L @ C @ L.T) for L in figure_maps(T_a, T_b)])


def efficient_ratio_band(covs: list[Array], T_a: Array, T_b: Array, n_mc: int = 4000, seed: int = 7) -> Array:
    """5 %, 50 %, 95 % quantiles (3, 4) of RMS/CRLB over the sets if the estimator were efficient.

    δ ~ N(0, C_s) per set: shows how far from 1 the measured ratio can be from the finite number
    of data sets alone.
    """
    rng = np.random.default_rng(seed)
    Ls = figure_maps(T_a, T_b)
    sq = np.zeros((n_mc, len(covs), 4))
    crlb_ms = np.zeros(4)
    for s, C in enumerate(covs):
        d = rng.multivariate_normal(np.zeros(12), C, size=n_mc)
        for f, L in enumerate(Ls):
            sq[:, s, f] = np.sum((d @ L.T) ** 2, axis=1)
        crlb_ms += crlb_figures(C, T_a, T_b)
    ratio = np.sqrt(sq.mean(axis=1)) / np.sqrt(crlb_ms / len(covs))
    return np.quantile(ratio, [0.05, 0.5, 0.95], axis=0)


# ------------------------------------------------------------------------------------- timing
def time_methods(data: list[MeasurementSet], repeats: int) -> dict[str, dict[str, list[float]]]:
    """Per method: wall times of the whole call and (paper, points-ml) ``solve_seconds``, in s.

    The methods take turns (rotating order) on every data set, so load changes on the shared
    machine hit them alike.
    """
    out = {m: {"wall": [], "solve": [], "set": []} for m in METHODS}
    for s, ms in enumerate(data):
        for r in range(repeats):
            order = METHODS[r % len(METHODS) :] + METHODS[: r % len(METHODS)]
            for m in order:
                wall, (_, _, solve) = common.timed(lambda m=m, ms=ms: run_method(ms, m))
                out[m]["wall"].append(wall)
                out[m]["set"].append(s)
                if solve is not None:
                    out[m]["solve"].append(solve)
    return out


# ------------------------------------------------------------------------------------- output
def fmt_mm(x: float) -> str:
    return f"{x:.4f}"


def fmt_rad(x: float) -> str:
    return f"{x:.3e}"


def fmt_fig(i: int, x: float) -> str:
    return fmt_mm(x) if FIGURES[i].endswith("mm") else fmt_rad(x)


def machine_info() -> dict:
    """The common record, the numerical libraries' versions, and the BLAS/OpenMP thread variables set."""
    return common.machine_info(
        numpy=np.__version__,
        scipy=scipy.__version__,
        opencv=cv2.__version__,
        thread_env=common.thread_env(("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")),
    )


def render_markdown(res: dict) -> str:
    cfg, mach, acc, tim, big = res["config"], res["machine"], res["accuracy"], res["timing"], res["poses_3000"]
    src = res["source"]
    out = []
    out.append("# Identification benchmark: accuracy against the CRLB, and speed\n")
    out.append(
        f"Generated by `{res['command']}` on {res['date']} in {res['runtime_s']:.0f} s.\n\n"
        f"- Data: {cfg['sets']} simulated data sets (`simulate(default_robot(), default_robot_description(), "
        f"SimulationConfig(seed=s))`, seeds {cfg['seeds'][0]}–{cfg['seeds'][-1]}), {cfg['poses']} poses each, "
        f"{cfg['corners_per_pose']} chessboard corners per pose; corner noise Gaussian, "
        f"σ = {cfg['lateral_mm']} mm across and {cfg['depth_mm']} mm along the viewing ray. The noise model is "
        "not in the files, so points-ml estimates it (its default path).\n"
        "- Truth: the seed's Table 1 identified values. Errors: |t_est − t_true| (mm) and the angle of "
        "R_est R_trueᵀ (rad) of T_a (serial base in camera) and T_b (parallel base on flange), RMS over the "
        "data sets.\n"
        "- CRLB: Fisher information at the true parameters with the true noise model, "
        "F = Σ_k J_kᵀ Σ_k⁻¹ J_k over all corners (J w.r.t. left perturbations of T_a and T_b, checked against "
        f"finite differences: max abs error {res['jacobian_check_max_abs_error']:.1e}), mapped to each figure "
        "as trace(L C Lᵀ) with C = F⁻¹ (for translations L = [I, −hat(t)], since a left perturbation moves "
        "t by v + w × t), then sqrt of the mean over the data sets. T_a's translation error includes its "
        f"rotation error times the lever arm from the camera to the serial base (|t_a| = {cfg['lever_arm_mm']:.0f} "
        "mm).\n"
        "- OpenCV: `cv2.calibrateRobotWorldHandEye` (Shah, Li) via `calib_core.identification.initial."
        "robot_world_hand_eye` on M_i = T_camera_platform,i · translation(P_i)⁻¹, T_camera_platform,i from "
        "one batched `umeyama` over the poses.\n"
        f"- Machine: nproc = {mach['nproc']} ({mach['processor']}, {mach['platform']}), shared and noisy; "
        f"Python {mach['python']}, numpy {mach['numpy']}, scipy {mach['scipy']}, OpenCV {mach['opencv']}"
        + (f", thread env {mach['thread_env']}" if mach["thread_env"] else "")
        + ".\n"
        f"- Code: commit {src['git_commit']}"
        + (" with uncommitted changes to calib_core" if src["calib_core_modified"] else "")
        + f", sha256 of calib_core/**/*.py {src['calib_core_sha256']}.\n"
    )

    out.append("## Accuracy (RMS over the data sets)\n")
    rows = []
    for m in (*METHODS, "crlb"):
        rows.append([LABELS[m]] + [fmt_fig(i, acc["rms"][m][f]) for i, f in enumerate(FIGURES)])
    out.append(common.md_table(["method", *FIGURE_LABELS], rows) + "\n")

    out.append("### Ratios\n")
    band = acc["efficient_ratio_band"]
    rows = [
        ["points-ml / CRLB"] + [f"{acc['ratio_points_ml_crlb'][f]:.3f}" for f in FIGURES],
        ["paper / CRLB"] + [f"{acc['rms']['paper'][f] / acc['rms']['crlb'][f]:.2f}" for f in FIGURES],
        ["OpenCV Shah / CRLB"] + [f"{acc['rms']['opencv-shah'][f] / acc['rms']['crlb'][f]:.2f}" for f in FIGURES],
        ["OpenCV Li / CRLB"] + [f"{acc['rms']['opencv-li'][f] / acc['rms']['crlb'][f]:.2f}" for f in FIGURES],
        ["efficient estimator / CRLB, 5–95 % over sets*"]
        + [f"{band['q05'][f]:.2f}–{band['q95'][f]:.2f}" for f in FIGURES],
    ]
    out.append(common.md_table(["ratio", *FIGURE_LABELS], rows) + "\n")
    ps = acc["points_ml_per_set_ratio"]
    out.append(
        f"OpenCV Shah / points-ml on T_a translation: **{acc['ratio_shah_points_ml_Ta_trans']:.1f}×** "
        f"(OpenCV Li / points-ml: {acc['ratio_li_points_ml_Ta_trans']:.1f}×; paper / points-ml: "
        f"{acc['ratio_paper_points_ml_Ta_trans']:.1f}×).\n\n"
        "\\* Where an exactly efficient estimator's RMS/CRLB would fall with this many data sets "
        "(Monte Carlo, δ ~ N(0, F⁻¹) per set): the sampling spread of the ratio itself.\n\n"
        "Per data set, points-ml error / that set's CRLB (median [min, max]): "
        + "; ".join(
            f"{lab.split(' (')[0]} {ps[f]['median']:.2f} [{ps[f]['min']:.2f}, {ps[f]['max']:.2f}]"
            for f, lab in zip(FIGURES, FIGURE_LABELS, strict=True)
        )
        + ".\n\n"
        "Normalised estimation error squared δᵀ F δ (12 parameters; an efficient estimator gives 12 on "
        "average, ± "
        f"{np.sqrt(24 / cfg['sets']):.1f} over {cfg['sets']} sets): "
        + ", ".join(f"{LABELS[m]} {acc['nees_mean'][m]:.1f}" for m in METHODS)
        + ".\n"
    )

    out.append("## Solve time, 30 poses (median over data sets × repeats, same run)\n")
    rows = []
    shah = tim["median_ms"]["opencv-shah"]
    for m in METHODS:
        solve = tim["median_solve_ms"].get(m)
        rows.append(
            [
                LABELS[m],
                f"{tim['median_ms'][m]:.2f}",
                "—" if solve is None else f"{solve:.2f}",
                f"{tim['p10_ms'][m]:.2f}–{tim['p90_ms'][m]:.2f}",
                f"{tim['median_ms'][m] / shah:.2f}",
                f"{tim['paired_ratio_to_shah'][m]:.2f}",
            ]
        )
    out.append(
        common.md_table(
            [
                "method",
                "calibrate() / call, median ms",
                "Calibration.solve_seconds, median ms",
                "10–90 % ms",
                "ratio to Shah (medians)",
                "ratio to Shah (median per set)",
            ],
            rows,
        )
        + "\n"
    )
    out.append(
        f"{tim['samples_per_method']} timed calls per method ({cfg['sets']} sets × {tim['repeats']} repeats, "
        "methods in rotating order, after a warm-up; garbage collector paused during each call). "
        "OpenCV times include the forward kinematics and the 30 Umeyama pose fits; calibrate() includes "
        "the same plus its closed-form start (an OpenCV Shah solve), the fit, and the residual report; "
        "solve_seconds stops before the residual report and outlier flagging.\n"
    )

    out.append("## 3000 poses (points-ml)\n")
    out.append(
        common.md_table(
            ["", "median ms", "ratio to the 30-pose median"],
            [
                [
                    "calibrate(), 3000 poses, per round",
                    f"{big['median_ms']:.1f}",
                    f"{big['ratio_median_of_rounds']:.1f} (median of per-round ratios, range "
                    f"{min(big['per_round_ratio']):.1f}–{max(big['per_round_ratio']):.1f})",
                ],
                [
                    "calibrate(), 3000 poses, against the 30-pose table's median",
                    f"{big['median_ms']:.1f}",
                    f"{big['ratio_to_30']:.1f}",
                ],
                [
                    "solve_seconds, 3000 poses, per round (the target)",
                    f"{big['median_solve_ms']:.1f}",
                    f"**{big['ratio_median_of_rounds_solve']:.1f}** (median of per-round ratios, range "
                    f"{min(big['per_round_ratio_solve']):.1f}–{max(big['per_round_ratio_solve']):.1f})",
                ],
                [
                    "solve_seconds, 3000 poses, against the 30-pose table's median",
                    f"{big['median_solve_ms']:.1f}",
                    f"{big['ratio_to_30_solve']:.1f}",
                ],
                [
                    "calibrate(), 30 poses timed between the 3000-pose runs",
                    f"{big['interleaved_30_median_ms']:.2f}",
                    f"{big['ratio_to_30_interleaved']:.1f} (3000 / this)",
                ],
            ],
        )
        + "\n"
    )
    out.append(
        f"{big['repeats']} timed rounds (after {big['warmup']} warm-up), each one 3000-pose call followed by "
        f"{big['small_calls_per_round']} 30-pose calls; `SimulationConfig(n_poses=3000, seed={big['seed']})`, "
        f"{big['points']} corners. Accuracy at 3000 poses: points-ml / CRLB = "
        + ", ".join(f"{big['ratio_crlb'][f]:.2f}" for f in FIGURES)
        + f" (single data set, so each ratio is one draw); δᵀ F δ = {big['nees']:.1f} (12 expected).\n"
    )

    out.append("## Targets\n")
    rows = [[t["target"], t["measured"], common.verdict(t["pass"])] for t in res["targets"]]
    out.append(common.md_table(["target", "measured", "result"], rows) + "\n")
    return "\n".join(out)


# --------------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sets", type=int, default=None, help="number of data sets (default 20, 4 with --quick)")
    ap.add_argument("--quick", action="store_true", help="smoke check: 4 sets, fewer repeats, nothing written")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per method and data set (default 15)")
    ap.add_argument("--output", type=Path, default=None, help="directory for identification.md/.json")
    args = ap.parse_args(argv)
    n_sets = args.sets or (4 if args.quick else 20)
    if not 1 <= n_sets <= len(SEEDS):
        ap.error(f"--sets must be between 1 and {len(SEEDS)}")
    repeats = args.repeats or (2 if args.quick else 15)
    big_repeats, big_warmup = (1, 0) if args.quick else (7, 1)
    out_dir = common.results_dir(args.output, args.quick)

    t_start = time.perf_counter()
    robot, raw = default_robot(), default_robot_description()
    seeds = list(SEEDS[:n_sets])
    cfgs = [SimulationConfig(seed=s) for s in seeds]
    sims = [simulate(robot, raw, c) for c in cfgs]
    data = [parse_measurements(s.measurements) for s in sims]
    truth = cfgs[0]
    T_a, T_b = truth.T_a, truth.T_b
    print(f"{n_sets} data sets, {truth.n_poses} poses, {len(robot.pattern)} corners per pose", flush=True)

    # CRLB per set; check the Jacobian once and that the model reproduces the simulator's points.
    jac_err = check_jacobian(robot, data[0], T_a, T_b)
    fishers, covs, crlb_sq = [], [], []
    for sim, ms, c in zip(sims, data, cfgs, strict=True):
        F, y_hat = fisher_information(robot, ms, c)
        assert np.allclose(y_hat, sim.points_true, atol=1e-9), "forward model differs from the simulator's"
        C = np.linalg.inv(F)
        fishers.append(F)
        covs.append(C)
        crlb_sq.append(crlb_figures(C, c.T_a, c.T_b))
    crlb_sq = np.array(crlb_sq)  # (S, 4)

    # Accuracy (this pass also warms every method up).
    sq = {m: np.zeros((n_sets, 4)) for m in METHODS}
    nees = {m: np.zeros(n_sets) for m in METHODS}
    for s, ms in enumerate(data):
        for m in METHODS:
            Ta_est, Tb_est, _ = run_method(ms, m)
            ea, ra = pose_error(Ta_est, T_a)
            eb, rb = pose_error(Tb_est, T_b)
            sq[m][s] = np.array([ea, ra, eb, rb]) ** 2
            d = np.concatenate([left_delta(Ta_est, T_a), left_delta(Tb_est, T_b)])
            nees[m][s] = float(d @ fishers[s] @ d)
    rms = {m: dict(zip(FIGURES, np.sqrt(sq[m].mean(axis=0)).tolist(), strict=True)) for m in METHODS}
    rms["crlb"] = dict(zip(FIGURES, np.sqrt(crlb_sq.mean(axis=0)).tolist(), strict=True))
    ratio_ml = {f: rms["points-ml"][f] / rms["crlb"][f] for f in FIGURES}
    per_set = np.sqrt(sq["points-ml"] / crlb_sq)
    band = efficient_ratio_band(covs, T_a, T_b)
    print("accuracy done", flush=True)

    # Timing, 30 poses.
    for ms in data[:1]:  # one more warm-up round, in the timing loop's own code path
        for m in METHODS:
            run_method(ms, m)
    times = time_methods(data, repeats)
    wall = {m: common.summary(times[m]["wall"], ("median", "p10", "p90"), scale=1e3) for m in METHODS}
    med = {m: wall[m]["median_ms"] for m in METHODS}
    med_solve = {  # OpenCV has no solve_seconds
        m: common.summary(times[m]["solve"], ("median",), scale=1e3)["median_ms"] for m in METHODS if times[m]["solve"]
    }
    p10 = {m: wall[m]["p10_ms"] for m in METHODS}
    p90 = {m: wall[m]["p90_ms"] for m in METHODS}
    per_set_med = {
        m: np.array([np.median(np.array(times[m]["wall"])[np.array(times[m]["set"]) == s]) for s in range(n_sets)])
        for m in METHODS
    }
    paired = {m: float(np.median(per_set_med[m] / per_set_med["opencv-shah"])) for m in METHODS}
    print("timing done", flush=True)

    # 3000 poses: points-ml, with 30-pose calls in between for a same-moment reference.
    cfg_big = SimulationConfig(seed=SEED_3000, n_poses=3000)
    sim_big = simulate(robot, raw, cfg_big)
    ms_big = parse_measurements(sim_big.measurements)
    # Each round: one 3000-pose call, then SMALL_PER_ROUND 30-pose calls (cycling over the data
    # sets); the round's ratio compares calls made within about a second of each other, so a
    # load change on the shared machine between the 30-pose phase and this one does not enter.
    big_wall, big_solve, small_wall, round_ratio = [], [], [], []
    round_ratio_solve: list[float] = []
    k = 0
    for r in range(big_warmup + big_repeats):
        w, cal_big = common.timed(lambda: calibrate(ms_big, method="points-ml"))
        sm, sm_solve = [], []
        for _ in range(SMALL_PER_ROUND):
            s_small, cal_small = common.timed(lambda ms=data[k % n_sets]: calibrate(ms, method="points-ml"))
            sm.append(s_small)
            sm_solve.append(cal_small.solve_seconds)
            k += 1
        if r >= big_warmup:
            big_wall.append(w)
            big_solve.append(cal_big.solve_seconds)
            small_wall += sm
            round_ratio.append(w / float(np.median(sm)))
            round_ratio_solve.append(cal_big.solve_seconds / float(np.median(sm_solve)))
    F_big, _ = fisher_information(robot, ms_big, cfg_big)
    crlb_big = crlb_figures(np.linalg.inv(F_big), T_a, T_b)
    ea, ra = pose_error(cal_big.T_a, T_a)
    eb, rb = pose_error(cal_big.T_b, T_b)
    d_big = np.concatenate([left_delta(cal_big.T_a, T_a), left_delta(cal_big.T_b, T_b)])
    nees_big = float(d_big @ F_big @ d_big)
    ratio_big = dict(zip(FIGURES, (np.array([ea, ra, eb, rb]) / np.sqrt(crlb_big)).tolist(), strict=True))
    big_med = 1e3 * float(np.median(big_wall))
    big_med_solve = 1e3 * float(np.median(big_solve))
    small_med = 1e3 * float(np.median(small_wall))
    r_big_rounds = float(np.median(round_ratio))
    r_big_rounds_solve = float(np.median(round_ratio_solve))
    print("3000 poses done", flush=True)

    # Targets.
    targets = []
    for f, lab in zip(FIGURES, FIGURE_LABELS, strict=True):
        targets.append(
            {
                "target": f"points-ml RMS ≤ {CRLB_FACTOR}× CRLB, {lab}",
                "measured": f"{ratio_ml[f]:.3f}×",
                "pass": bool(ratio_ml[f] <= CRLB_FACTOR),
            }
        )
    shah_acc = rms["opencv-shah"]["Ta_trans_mm"] / rms["points-ml"]["Ta_trans_mm"]
    targets.append(
        {
            "target": f"points-ml ≥ {SHAH_ACCURACY_FACTOR:.0f}× more accurate than OpenCV Shah on T_a translation",
            "measured": f"{shah_acc:.1f}×",
            "pass": bool(shah_acc >= SHAH_ACCURACY_FACTOR),
        }
    )
    targets.append(
        {
            "target": f"points-ml solve, 30 poses ≤ {TIME_30_MS:.0f} ms (solve_seconds)",
            "measured": f"{med_solve['points-ml']:.2f} ms (whole calibrate() with the residual report: "
            f"{med['points-ml']:.2f} ms)",
            "pass": bool(med_solve["points-ml"] <= TIME_30_MS),
        }
    )
    r_shah = med["points-ml"] / med["opencv-shah"]
    r_shah_solve = med_solve["points-ml"] / med["opencv-shah"]
    targets.append(
        {
            "target": f"points-ml 30-pose time ≤ {TIME_SHAH_FACTOR:.0f}× OpenCV Shah (with its 30 pose fits)",
            "measured": f"{r_shah_solve:.2f}× (solve_seconds; whole calibrate(): {r_shah:.2f}×, median per set: "
            f"{paired['points-ml']:.2f}×)",
            "pass": bool(r_shah_solve <= TIME_SHAH_FACTOR),
        }
    )
    r_big = big_med / med["points-ml"]
    targets.append(
        {
            "target": f"3000 poses ≤ {TIME_3000_FACTOR:.0f}× the 30-pose time (solve_seconds, interleaved rounds)",
            "measured": f"{r_big_rounds_solve:.1f}× (median of per-round ratios; whole calibrate(): "
            f"{r_big_rounds:.1f}×, against the 30-pose table's median: {r_big:.1f}×)",
            "pass": bool(r_big_rounds_solve <= TIME_3000_FACTOR),
        }
    )

    res = {
        "command": " ".join(["python benchmarks/bench_identification.py", *(sys.argv[1:] if argv is None else argv)]),
        "date": common.utc_stamp(),
        "runtime_s": 0.0,
        "machine": machine_info(),
        "source": common.source_info("calib_core"),
        "config": {
            "sets": n_sets,
            "seeds": seeds,
            "poses": truth.n_poses,
            "corners_per_pose": len(robot.pattern),
            "lateral_mm": truth.lateral_mm,
            "depth_mm": truth.depth_mm,
            "lever_arm_mm": float(np.linalg.norm(T_a[:3, 3])),
        },
        "jacobian_check_max_abs_error": jac_err,
        "accuracy": {
            "figures": list(FIGURES),
            "rms": rms,
            "ratio_points_ml_crlb": ratio_ml,
            "ratio_shah_points_ml_Ta_trans": shah_acc,
            "ratio_li_points_ml_Ta_trans": rms["opencv-li"]["Ta_trans_mm"] / rms["points-ml"]["Ta_trans_mm"],
            "ratio_paper_points_ml_Ta_trans": rms["paper"]["Ta_trans_mm"] / rms["points-ml"]["Ta_trans_mm"],
            "points_ml_per_set_ratio": {
                f: {
                    "median": float(np.median(per_set[:, i])),
                    "min": float(per_set[:, i].min()),
                    "max": float(per_set[:, i].max()),
                }
                for i, f in enumerate(FIGURES)
            },
            "efficient_ratio_band": {
                q: dict(zip(FIGURES, band[k].tolist(), strict=True)) for k, q in enumerate(("q05", "q50", "q95"))
            },
            "nees_mean": {m: float(nees[m].mean()) for m in METHODS},
            "per_set_sq_errors": {m: sq[m].tolist() for m in METHODS},
            "per_set_crlb_sq": crlb_sq.tolist(),
        },
        "timing": {
            "repeats": repeats,
            "samples_per_method": len(times["points-ml"]["wall"]),
            "median_ms": med,
            "median_solve_ms": med_solve,
            "p10_ms": p10,
            "p90_ms": p90,
            "paired_ratio_to_shah": paired,
        },
        "poses_3000": {
            "seed": SEED_3000,
            "points": len(ms_big.poses) * len(robot.pattern),
            "repeats": big_repeats,
            "warmup": big_warmup,
            "median_ms": big_med,
            "median_solve_ms": big_med_solve,
            "ratio_to_30": r_big,
            "ratio_to_30_solve": big_med_solve / med_solve["points-ml"],
            "interleaved_30_median_ms": small_med,
            "ratio_to_30_interleaved": big_med / small_med,
            "small_calls_per_round": SMALL_PER_ROUND,
            "per_round_ratio": round_ratio,
            "ratio_median_of_rounds": r_big_rounds,
            "per_round_ratio_solve": round_ratio_solve,
            "ratio_median_of_rounds_solve": r_big_rounds_solve,
            "ratio_crlb": ratio_big,
            "nees": nees_big,
            "iterations": cal_big.iterations,
        },
        "targets": targets,
    }
    res["runtime_s"] = time.perf_counter() - t_start
    md = render_markdown(res)
    print()
    print(md)
    common.write_results(out_dir, "identification", md, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
