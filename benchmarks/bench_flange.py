"""Benchmark of calibration from measured flange poses (contract §8) and of the robot-noise term.

On simulated data sets of a generic 6-DOF arm (``calib_core.simulate.simulate_flange``: a UR5-like
arm showing a 6 × 9 board, 20 mm squares, to a stereo camera at ~0.8 m; 30 poses; corner noise 0.1
mm across / 0.3 mm along the ray; the flange pose reported with σ_t per axis and σ_r per axis) it
compares on the same flange poses

- ``points-ml + robot``: points-ml with the robot's pose error as a noise term (the default for
  flange poses, ``calib_core.identification.robot_noise``),
- ``points-ml camera-only``: points-ml with the camera's noise model alone (``robot_noise="off"``),
- ``paper``: the seed's LM on log(T_m T_c⁻¹),
- OpenCV ``calibrateRobotWorldHandEye`` (Shah, Li) on the per-pose chessboard fits,

as the RMS over the data sets of |t_est − t_true| (mm) and the rotation angle of R_est R_trueᵀ (rad)
of T_a and T_b; the coverage of the reported 95 % intervals (±1.96 std, the 12 twist coordinates
pooled) for the two points-ml variants; and the estimated σ_t, σ_r against the truth.

    python benchmarks/bench_flange.py [--sets 20] [--quick] [--output DIR]

The full run writes ``benchmarks/results/flange.md`` and ``flange.json``; ``--quick`` (4 sets) writes
nothing unless ``--output`` is given.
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
from calib_core.formats import parse_measurements
from calib_core.identification import calibrate
from calib_core.identification.initial import robot_world_hand_eye
from calib_core.identification.problem import build_problem
from calib_core.simulate import FlangeSimulationConfig, simulate_flange

import common  # benchmarks/common.py (run as a script: its folder is on sys.path)

SEED0 = 1000  # data set i of a scenario uses seed SEED0 + i
N_POSES = 30
SCENARIOS = {  # name: (σ_t mm, σ_r rad) of the reported flange pose
    "robot 0.5 mm / 0.02° (default)": (0.5, float(np.deg2rad(0.02))),
    "robot 1.0 mm / 0.05°": (1.0, float(np.deg2rad(0.05))),
    "robot 0.1 mm / 0.005°": (0.1, float(np.deg2rad(0.005))),
    "exact robot": (0.0, 0.0),
}
METHODS = ("robot", "camera-only", "paper", "opencv-shah", "opencv-li")
LABELS = {
    "robot": "points-ml + robot noise",
    "camera-only": "points-ml camera-only",
    "paper": "paper",
    "opencv-shah": "OpenCV Shah",
    "opencv-li": "OpenCV Li",
}
FIGURES = ("Ta_trans_mm", "Ta_rot_rad", "Tb_trans_mm", "Tb_rot_rad")
FIGURE_LABELS = ("T_a translation (mm)", "T_a rotation (rad)", "T_b translation (mm)", "T_b rotation (rad)")


def _errors(T_a, T_b, truth_a, truth_b) -> dict:
    def rot(R, R0):
        return float(se3.rotation_angle(R @ R0.T))

    return {
        "Ta_trans_mm": float(np.linalg.norm(T_a[:3, 3] - truth_a[:3, 3])),
        "Ta_rot_rad": rot(T_a[:3, :3], truth_a[:3, :3]),
        "Tb_trans_mm": float(np.linalg.norm(T_b[:3, 3] - truth_b[:3, 3])),
        "Tb_rot_rad": rot(T_b[:3, :3], truth_b[:3, :3]),
    }


def run_scenario(sigma_t: float, sigma_r: float, n_sets: int) -> dict:
    errs = {m: [] for m in METHODS}
    inside = {"robot": [], "camera-only": []}
    sig_t, sig_r, se_t, se_r, share, seconds = [], [], [], [], [], {m: [] for m in METHODS}
    for i in range(n_sets):
        data = simulate_flange(
            FlangeSimulationConfig(
                n_poses=N_POSES, seed=SEED0 + i, robot_translation_mm=sigma_t, robot_rotation_rad=sigma_r
            )
        )
        ms = parse_measurements(data.measurements)
        xi_true = np.concatenate([se3.log_se3(data.T_a), se3.log_se3(data.T_b)])
        for m in METHODS:
            t0 = time.perf_counter()
            if m.startswith("opencv"):
                prob = build_problem(ms)
                T_a, T_b = robot_world_hand_eye(prob.parallel_base_measured, prob.G, m.split("-")[1])
            else:
                res = calibrate(
                    ms,
                    method="paper" if m == "paper" else "points-ml",
                    robot_noise={"robot": "auto", "camera-only": "off"}.get(m, "auto"),
                )
                T_a, T_b = res.T_a, res.T_b
                if m in inside:
                    xi = np.concatenate([res.xi_a, res.xi_b])
                    inside[m].append(np.abs(xi - xi_true) < 1.96 * res.std)
                if m == "robot":
                    n = res.to_json()["noise"]
                    sig_t.append(n["robot_translation_mm"])
                    sig_r.append(n["robot_rotation_rad"])
                    se_t.append(n["robot_translation_se_mm"] or np.nan)
                    se_r.append(n["robot_rotation_se_rad"] or np.nan)
                    share.append(n["residual_share"]["robot"])
            seconds[m].append(time.perf_counter() - t0)
            errs[m].append(_errors(T_a, T_b, data.T_a, data.T_b))
    rms = {m: {f: float(np.sqrt(np.mean([e[f] ** 2 for e in errs[m]]))) for f in FIGURES} for m in METHODS}
    return {
        "sigma_t_mm": sigma_t,
        "sigma_r_rad": sigma_r,
        "rms": rms,
        "coverage95": {m: float(np.mean(v)) for m, v in inside.items()},
        "coverage_count": {m: int(np.size(v)) for m, v in inside.items()},
        "estimated": {
            "sigma_t_mm": {"mean": float(np.mean(sig_t)), "sd": float(np.std(sig_t, ddof=1))},
            "sigma_r_rad": {"mean": float(np.mean(sig_r)), "sd": float(np.std(sig_r, ddof=1))},
            "se_t_mm_mean": float(np.nanmean(se_t)) if np.isfinite(se_t).any() else None,
            "se_r_rad_mean": float(np.nanmean(se_r)) if np.isfinite(se_r).any() else None,
            "robot_share_mean": float(np.mean(share)),
        },
        "median_ms": {m: 1e3 * float(np.median(v)) for m, v in seconds.items()},
        "per_set": {
            m: [[round(e[f], 6 if f.endswith("mm") else 9) for f in FIGURES] for e in errs[m]] for m in METHODS
        },
        "per_set_columns": list(FIGURES),
    }


def _fmt(x: float) -> str:
    return f"{x:.3g}" if abs(x) >= 1e-3 else f"{x:.2e}"


def markdown(res: dict) -> str:
    out = [
        "# Calibration from measured flange poses (contract §8)",
        "",
        f"{res['date']}; `{res['command']}`; {res['config']['sets']} data sets per scenario, "
        f"{N_POSES} poses each, generic UR5-like arm (`simulate --robot generic`), corner noise 0.1 mm "
        "lateral / 0.3 mm depth; the reported flange pose has σ_t, σ_r per axis as each scenario says. "
        f"Commit {res['source']['git_commit']} (calib_core modified: {res['source']['calib_core_modified']}); "
        f"runtime {res['runtime_s']:.0f} s.",
        "",
        "## Summary",
        "",
        common.md_table(
            [
                "scenario",
                "T_a transl. RMS mm: + robot / camera-only / Shah",
                "95 % coverage: + robot / camera-only",
                "σ_t mm: truth / estimated",
                "robot's share",
            ],
            [
                [
                    name,
                    " / ".join(_fmt(sc["rms"][m]["Ta_trans_mm"]) for m in ("robot", "camera-only", "opencv-shah")),
                    f"{100 * sc['coverage95']['robot']:.1f} % / {100 * sc['coverage95']['camera-only']:.1f} %",
                    f"{_fmt(sc['sigma_t_mm'])} / {_fmt(sc['estimated']['sigma_t_mm']['mean'])}",
                    f"{100 * sc['estimated']['robot_share_mean']:.0f} %",
                ]
                for name, sc in res["scenarios"].items()
            ],
        ),
        "",
        "The reported SE of a σ is the REML information's, through the delta method: meaningless where",
        "the estimate is near 0 (the exact robot, σ_r at 0.005°, which the camera cannot resolve per pose).",
        "",
    ]
    for name, sc in res["scenarios"].items():
        out += [f"## {name}", "", "RMS error against the truth over the data sets:", ""]
        rows = [[LABELS[m], *(_fmt(sc["rms"][m][f]) for f in FIGURES), f"{sc['median_ms'][m]:.1f}"] for m in METHODS]
        out.append(common.md_table(["method", *FIGURE_LABELS, "median ms"], rows) + "\n")
        cov = sc["coverage95"]
        est = sc["estimated"]
        out += [
            f"Coverage of the reported 95 % intervals (12 coordinates × sets = {sc['coverage_count']['robot']}): "
            f"with the robot-noise term **{100 * cov['robot']:.1f} %**, "
            f"camera-only **{100 * cov['camera-only']:.1f} %**.",
            "",
            common.md_table(
                ["noise", "truth", "estimated mean", "sd over sets", "mean reported SE"],
                [
                    [
                        "σ_t (mm)",
                        _fmt(sc["sigma_t_mm"]),
                        _fmt(est["sigma_t_mm"]["mean"]),
                        _fmt(est["sigma_t_mm"]["sd"]),
                        "—" if est["se_t_mm_mean"] is None else _fmt(est["se_t_mm_mean"]),
                    ],
                    [
                        "σ_r (rad)",
                        _fmt(sc["sigma_r_rad"]),
                        _fmt(est["sigma_r_rad"]["mean"]),
                        _fmt(est["sigma_r_rad"]["sd"]),
                        "—" if est["se_r_rad_mean"] is None else _fmt(est["se_r_rad_mean"]),
                    ],
                ],
            ),
            "",
            f"Mean share of the corner residual that is the robot's: {100 * est['robot_share_mean']:.0f} %.",
            "",
        ]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sets", type=int, default=None, help="data sets per scenario (default 20, 4 with --quick)")
    ap.add_argument("--quick", action="store_true", help="smoke check: 4 sets, nothing written")
    ap.add_argument("--output", type=Path, default=None, help="directory for flange.md/.json")
    args = ap.parse_args(argv)
    n_sets = args.sets or (4 if args.quick else 20)
    out_dir = common.results_dir(args.output, args.quick)
    t0 = time.perf_counter()
    scenarios = {}
    for name, (st, sr) in SCENARIOS.items():
        print(f"{name}: {n_sets} sets", flush=True)
        scenarios[name] = run_scenario(st, sr, n_sets)
    res = {
        "command": " ".join(["python benchmarks/bench_flange.py", *(sys.argv[1:] if argv is None else argv)]),
        "date": common.utc_stamp(),
        "runtime_s": time.perf_counter() - t0,
        "machine": common.machine_info(numpy=np.__version__, scipy=scipy.__version__, opencv=cv2.__version__),
        "source": common.source_info("calib_core"),
        "config": {"sets": n_sets, "poses": N_POSES, "seeds": [SEED0, SEED0 + n_sets - 1]},
        "scenarios": scenarios,
    }
    md = markdown(res)
    print(md)
    common.write_results(out_dir, "flange", md, common.to_jsonable(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
