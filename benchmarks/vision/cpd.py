"""Part 3, rigid CPD: ``calib_core.registration.rigid_cpd`` against pycpd and probreg on the board's
corners (ordered, shuffled, shuffled + 10 % outliers), the same initial guess for all.

pycpd and probreg are no project dependencies: they live in the side venv ``benchmarks/.venv-cpd``
(see ``bench_vision.py``), where the entry point runs this part as a worker (``--cpd-worker``).
Errors in mm and rad, times in ms.
"""

from __future__ import annotations

import cProfile
import json
import pstats
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import scipy

from calib_core import se3
from calib_core.registration import rigid_cpd, umeyama
from calib_core.simulate import ray_noise
from calib_core.vision import default_stereo_camera
from calib_core.vision.camera import StereoCamera

from common import timed  # benchmarks/common.py (the entry point's folder is on sys.path)
from vision.scene import PATTERN, Array, Log, corners_in_camera, ms_stats, random_visible_pose, rms

CPD_PYTHON = Path(__file__).resolve().parent.parent / ".venv-cpd" / "bin" / "python"
"""The side venv's interpreter, with pycpd and probreg."""
CPD_CASES = ("ordered", "shuffled", "outliers")
OUTLIER_FRACTION = 0.1
OUTLIER_BOX_MM = 20.0  # outliers uniform in the board's bounding box grown by this on every side
NOISE_LATERAL_MM, NOISE_DEPTH_MM = 0.1, 0.3
INIT_ROT_DEG, INIT_TRANS_MM = 5.0, 5.0
CPD_FAIL_ROT_DEG, CPD_FAIL_TRANS_MM = 1.0, 5.0
CPD_LABELS = {
    "ours": "ours (`rigid_cpd`, fixed scale)",
    "oracle": "Umeyama, true correspondences (floor)",
    "pycpd": "pycpd `RigidRegistration` (always estimates scale)",
    "probreg": "probreg `registration_cpd` rigid (update_scale=True, default)",
    "probreg_fixed_scale": "probreg rigid, update_scale=False",
}


def cpd_problem(rng: np.random.Generator, camera: StereoCamera, case: str) -> dict:
    """Truth, noisy measured points (shuffled / with outliers), the initial guess, the true labels."""
    T = random_visible_pose(camera, rng)
    X = corners_in_camera(T)
    Y = X + ray_noise(X, NOISE_LATERAL_MM, NOISE_DEPTH_MM, rng)
    labels = np.arange(len(Y))
    if case != "ordered":
        perm = rng.permutation(len(Y))
        Y, labels = Y[perm], labels[perm]
    if case == "outliers":
        k = round(OUTLIER_FRACTION * len(X))
        lo, hi = X.min(axis=0) - OUTLIER_BOX_MM, X.max(axis=0) + OUTLIER_BOX_MM
        Y = np.vstack([Y, rng.uniform(lo, hi, size=(k, 3))])
        labels = np.concatenate([labels, -np.ones(k, int)])
        order = rng.permutation(len(Y))
        Y, labels = Y[order], labels[order]
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    T0 = se3.make_transform(
        cv2.Rodrigues(axis * np.radians(INIT_ROT_DEG))[0] @ T[:3, :3], T[:3, 3] + INIT_TRANS_MM * direction
    )
    return {"T": T, "Y": Y, "labels": labels, "T0": T0, "w": 0.1 if case == "outliers" else 0.0}


def cpd_methods(libs: dict) -> dict[str, Callable[[dict], dict]]:
    """Each method: problem → {"T": similarity (4, 4) with Y ≈ T X, "scale", "iterations"}.

    pycpd and probreg get the initial guess by pre-transforming the model points (source = T0 X);
    their result is composed with T0.
    """

    def ours(p):
        r = rigid_cpd(PATTERN, p["Y"], w=p["w"], initial=p["T0"])
        return {"T": r.T, "scale": 1.0, "iterations": r.iterations, "correspondence": r.correspondence}

    def oracle(p):  # Umeyama with the true correspondences, inliers only: the floor
        keep = p["labels"] >= 0
        return {"T": umeyama(PATTERN[p["labels"][keep]], p["Y"][keep]), "scale": 1.0, "iterations": 0}

    methods = {"ours": ours, "oracle": oracle}
    if "pycpd" in libs:
        pycpd = libs["pycpd"]

        def pycpd_rigid(p):
            src = PATTERN @ p["T0"][:3, :3].T + p["T0"][:3, 3]
            reg = pycpd.RigidRegistration(X=p["Y"], Y=src, w=p["w"])
            _, (s, R, t) = reg.register()
            # pycpd: TY = s · Y R + t, so the rotation acting on column vectors is Rᵀ.
            T = np.eye(4)
            T[:3, :3] = s * R.T @ p["T0"][:3, :3]
            T[:3, 3] = s * R.T @ p["T0"][:3, 3] + np.ravel(t)
            return {"T": T, "scale": float(s), "iterations": int(reg.iteration)}

        methods["pycpd"] = pycpd_rigid
    if "probreg" in libs:
        cpd = libs["probreg"]

        def make(update_scale: bool):
            def probreg_rigid(p):
                src = PATTERN @ p["T0"][:3, :3].T + p["T0"][:3, 3]
                res = cpd.registration_cpd(src, p["Y"], tf_type_name="rigid", w=p["w"], update_scale=update_scale)
                tf = res.transformation  # y = scale · rot x + t
                T = np.eye(4)
                T[:3, :3] = tf.scale * tf.rot @ p["T0"][:3, :3]
                T[:3, 3] = tf.scale * tf.rot @ p["T0"][:3, 3] + tf.t
                return {"T": T, "scale": float(tf.scale), "iterations": -1, "sigma2": float(res.sigma2)}

            return probreg_rigid

        methods["probreg"] = make(True)
        methods["probreg_fixed_scale"] = make(False)
    return methods


def similarity_error(T_est: Array, T_true: Array) -> tuple[float, float]:
    """Board-centre position error (mm) and rotation error (rad) of a similarity estimate."""
    s = np.cbrt(np.linalg.det(T_est[:3, :3]))
    R = se3.project_to_so3(T_est[:3, :3] / s)
    trans = float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))
    return trans, float(se3.rotation_angle(R @ T_true[:3, :3].T))


def cpd_benchmark(trials: int, log: Log) -> dict:
    """Part 3, in whatever interpreter runs this (the CPD venv, normally)."""
    libs: dict = {}
    info: dict = {"python": sys.executable, "numpy": np.__version__, "scipy": scipy.__version__}
    try:
        import pycpd

        libs["pycpd"] = pycpd
        info["pycpd"] = _dist_version("pycpd")
        # pycpd 2.0.0 (its PyPI release) swallows unknown keyword arguments: is scale=False honoured?
        rng = np.random.default_rng(0)
        A = rng.normal(size=(30, 3))
        reg = pycpd.RigidRegistration(X=0.5 * A, Y=A, scale=False)
        _, (s, _, _) = reg.register()
        info["pycpd_scale_false_honoured"] = bool(abs(s - 1.0) < 1e-9)
        info["pycpd_scale_false_result_s"] = float(s)
    except Exception as exc:
        info["pycpd_error"] = f"{type(exc).__name__}: {exc}"
    try:
        from probreg import cpd

        libs["probreg"] = cpd
        info["probreg"] = _dist_version("probreg")
        info["open3d"] = _dist_version("open3d")
    except Exception as exc:
        info["probreg_error"] = f"{type(exc).__name__}: {exc}"

    camera = default_stereo_camera()
    methods = cpd_methods(libs)
    names = list(methods)
    # Warm-up (imports inside the functions, caches) on a throw-away problem.
    warm = cpd_problem(np.random.default_rng(99), camera, "outliers")
    for f in methods.values():
        f(warm)
    out: dict = {"info": info, "methods": names, "cases": {}}
    problems_by_case = {}
    for ci, case in enumerate(CPD_CASES):
        rng = np.random.default_rng(100 + ci)
        problems = [cpd_problem(rng, camera, case) for _ in range(trials)]
        problems_by_case[case] = problems
        rec = {m: {"s": [], "trans": [], "rot": [], "scale": [], "iterations": []} for m in names}
        labels_ok = []
        for k, p in enumerate(problems):
            order = names[k % len(names) :] + names[: k % len(names)]  # rotate: load hits all alike
            for m in order:
                s, r = timed(lambda m=m, p=p: methods[m](p))
                trans, rot = similarity_error(r["T"], p["T"])
                rec[m]["s"].append(s)
                rec[m]["trans"].append(trans)
                rec[m]["rot"].append(rot)
                rec[m]["scale"].append(r["scale"])
                rec[m]["iterations"].append(r["iterations"])
                if m == "ours":
                    labels_ok.append(float(np.mean(r["correspondence"] == p["labels"])))
        summary = {}
        for m in names:
            tr, ro = np.asarray(rec[m]["trans"]), np.asarray(rec[m]["rot"])
            summary[m] = {
                "time": ms_stats(rec[m]["s"]),
                "trans_rms_mm": rms(tr),
                "trans_median_mm": float(np.median(tr)),
                "rot_rms_rad": rms(ro),
                "rot_median_rad": float(np.median(ro)),
                "failures": int(np.sum((ro > np.radians(CPD_FAIL_ROT_DEG)) | (tr > CPD_FAIL_TRANS_MM))),
                "scale_median": float(np.median(rec[m]["scale"])),
                "scale_max_dev": float(np.max(np.abs(np.asarray(rec[m]["scale"]) - 1.0))),
                "iterations_median": float(np.median(rec[m]["iterations"])),
                # per trial, the same problem: robust to load changes between trials
                "time_over_ours_median": float(np.median(np.asarray(rec[m]["s"]) / np.asarray(rec["ours"]["s"]))),
            }
        summary["ours"]["labels_correct_median"] = float(np.median(labels_ok))
        summary["ours"]["labels_all_correct_trials"] = int(sum(v == 1.0 for v in labels_ok))
        out["cases"][case] = summary
        log(f"[3] {case}: done")
    out["profile"] = profile_ours(problems_by_case)
    return out


def _dist_version(name: str) -> str:
    from importlib.metadata import version

    try:
        return version(name)
    except Exception:
        return "?"


def profile_ours(problems_by_case: dict) -> dict:
    """cProfile of ``rigid_cpd`` over every trial: total per call, and where the time goes."""
    out = {}
    for case, problems in problems_by_case.items():
        prof = cProfile.Profile()
        prof.enable()
        for p in problems:
            rigid_cpd(PATTERN, p["Y"], w=p["w"], initial=p["T0"])
        prof.disable()
        st = pstats.Stats(prof).stats  # (file, line, name) → (cc, nc, tt, ct, callers)
        total = sum(v[2] for v in st.values())

        def cum(pred, st=st) -> float:
            return sum(v[3] for k, v in st.items() if pred(k))

        groups = {
            "scipy.special.logsumexp": cum(lambda k: k[2] == "logsumexp" and "_logsumexp" in k[0]),
            "scipy.optimize.linear_sum_assignment": cum(lambda k: "linear_sum_assignment" in k[2]),
            "umeyama (final refit)": cum(lambda k: k[2] == "umeyama"),
            "numpy.linalg.svd (EM M-step)": sum(
                v[3]
                for k, v in st.items()
                if k[2] == "svd" and "_linalg" in k[0] and any(c[2] == "rigid_cpd" for c in v[4])
            ),
        }
        own = sum(v[2] for k, v in st.items() if k[2] == "rigid_cpd")
        groups["rigid_cpd's own lines (distance matrix, exp, sums)"] = own
        top = sorted(st.items(), key=lambda kv: kv[1][2], reverse=True)[:8]
        out[case] = {
            "calls": len(problems),
            "ms_per_call": 1e3 * total / len(problems),
            "groups_ms_per_call": {k: 1e3 * v / len(problems) for k, v in groups.items()},
            "top_tottime": [
                {
                    "function": f"{Path(k[0]).name}:{k[1]}({k[2]})",
                    "ms_per_call": 1e3 * v[2] / len(problems),
                    "ncalls": v[1],
                }
                for k, v in top
            ],
        }
    return out


def run_cpd_part(trials: int, cpd_python: Path, log: Log, *, script: Path) -> dict:
    """Part 3 in the CPD venv (``cpd_python`` running the entry point ``script`` as a worker), or
    in-process where pycpd imports; ours only, with the reason in ``info``, where neither works."""
    try:
        import pycpd  # noqa: F401

        log("[3] pycpd importable here: running part 3 in-process")
        return cpd_benchmark(trials, log)
    except ImportError:
        pass
    if not cpd_python.exists():
        log(f"[3] {cpd_python} missing: ours only")
        res = cpd_benchmark(trials, log)
        res["info"]["worker_error"] = f"{cpd_python} does not exist (see the docstring to create it)"
        return res
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "cpd.json"
        cmd = [str(cpd_python), str(script), "--cpd-worker", str(out), "--trials", str(trials)]
        log("[3] " + " ".join(cmd))
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        sys.stderr.write(proc.stderr)
        if proc.returncode != 0 or not out.exists():
            log(f"[3] worker failed (exit {proc.returncode}): ours only")
            res = cpd_benchmark(trials, log)
            res["info"]["worker_error"] = f"exit {proc.returncode}: {proc.stderr.strip()[-2000:]}"
            return res
        res = json.loads(out.read_text())
        res["info"]["command"] = " ".join(cmd)
        return res
