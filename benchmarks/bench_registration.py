"""Benchmark of the anatomy registration (issue 11): predicted against Monte Carlo TRE, weighted
against unweighted under the stereo camera's anisotropic noise, surface refinement against plain
ICP, and the time of a 50 000-triangle surface registration.

1. Isotropic FLE (0.25 mm 3-D RMS, 6 bone screws on the phantom's distal femur): Fitzpatrick's
   eq. 46 against the RMS TRE of 20 000 Monte Carlo registrations at a target among the fiducials
   and two far from them (mid-shaft ~75 mm, proximal end ~165 mm). Target: within 10 %.
2. Anisotropic FLE (σ 0.1 mm across and 0.3 mm along the line of sight, the simulator's default
   stereo noise; and the simulator's stereo rig's own covariance at 0.1 px): the weighted fit's
   first-order TRE against Monte Carlo, the unweighted fit's (sandwich) prediction and Monte
   Carlo, and what eq. 46 would claim with the same 3-D FLE.
3. Surface refinement (trimmed point-to-plane ICP, 7 starts) against plain trimmed point-to-point
   ICP (up to 200 iterations) from the same seeds: 200 points on the exposed distal bone
   (σ 0.25/√3 mm per axis), seeds 5 mm / 10° and 10 mm / 20° off; convergence (mid-shaft target
   within 1 mm) and RMS TRE; and the surface fit's predicted TRE against Monte Carlo (seeded at
   the truth, noise only).
4. Time: ``register`` with a 50 000-triangle mesh and 200 surface points (the k-d tree built
   inside), median of 9 runs. Target: < 1 s.

    python benchmarks/bench_registration.py [--quick] [--output DIR]

The full run writes ``benchmarks/results/registration.md`` and ``registration.json``; ``--quick``
(fewer trials) writes nothing unless ``--output`` is given.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

import common  # benchmarks/common.py (run as a script: its folder is on sys.path)

sys.path.insert(0, str(common.ROOT))  # this checkout's calib_core, whichever one is installed

from calib_core import se3
from calib_core.anatomy import SurfaceIndex, register
from calib_core.anatomy.paired import register_paired, register_weighted, transform_points, unweighted_pose_covariance
from calib_core.anatomy.phantom import Patient, bone_mesh
from calib_core.anatomy.surface import icp_point_to_point, refine_surface
from calib_core.anatomy.tre import fitzpatrick_tre, rms_from_covariance, target_covariance

FLE = 0.25
LATERAL, DEPTH = 0.1, 0.3
PIXEL_SIGMA = 0.1
SIGMA_SURFACE = 0.25 / np.sqrt(3)
PLAIN_ICP_ITERATIONS = 200


def mc_tre(T_est, T_true, targets):
    est = np.einsum("mij,tj->mti", T_est[:, :3, :3], targets) + T_est[:, None, :3, 3]
    return np.sqrt(np.mean(np.sum((est - transform_points(T_true, targets)) ** 2, axis=-1), axis=0))


def perturbed(T, centre, rng, deg, mm):
    a, b = rng.normal(size=3), rng.normal(size=3)
    R = se3.exp_so3(np.deg2rad(deg) * a / np.linalg.norm(a))
    return se3.make_transform(R, centre - R @ centre + mm * b / np.linalg.norm(b)) @ T


def plain_icp(index, S, seed):
    """The baseline with room to converge: point-to-point ICP is linear and slow along the shaft."""
    return icp_point_to_point(index, S, seed, max_iterations=PLAIN_ICP_ITERATIONS)


def section_isotropic(p: Patient, tg, names, trials: int, rng) -> list[dict]:
    Y = p.fiducials_camera + rng.normal(scale=FLE / np.sqrt(3), size=(trials, *p.fiducials_camera.shape))
    mc = mc_tre(register_paired(p.fiducials_model, Y), p.T_camera_model, tg)
    pred = fitzpatrick_tre(p.fiducials_model, tg, FLE)
    c = p.fiducials_model.mean(axis=0)
    return [
        {"target": n, "distance_mm": float(np.linalg.norm(t - c)), "predicted_mm": float(a), "mc_mm": float(b)}
        for n, t, a, b in zip(names, tg, pred, mc, strict=True)
    ]


def section_anisotropic(p: Patient, C, tg, names, trials: int, rng) -> list[dict]:
    X, Y0, T0 = p.fiducials_model, p.fiducials_camera, p.T_camera_model
    Y = p.noisy(Y0, C, rng, size=trials)
    mc_w = mc_tre(register_weighted(X, Y, np.broadcast_to(C, (trials, *C.shape))).T, T0, tg)
    mc_u = mc_tre(register_paired(X, Y), T0, tg)
    pred_w = rms_from_covariance(target_covariance(T0, register_weighted(X, Y0, C).covariance, tg))
    pred_u = rms_from_covariance(target_covariance(T0, unweighted_pose_covariance(T0, X, C), tg))
    fle3 = float(np.sqrt(np.mean(np.trace(C, axis1=1, axis2=2))))
    eq46 = fitzpatrick_tre(X, tg, fle3)
    return [
        {
            "target": n,
            "weighted_predicted_mm": float(a),
            "weighted_mc_mm": float(b),
            "unweighted_predicted_mm": float(c),
            "unweighted_mc_mm": float(d),
            "eq46_same_fle_mm": float(e),
        }
        for n, a, b, c, d, e in zip(names, pred_w, mc_w, pred_u, mc_u, eq46, strict=True)
    ]


def section_surface(p: Patient, index: SurfaceIndex, tg, trials: int, rng) -> tuple[list[dict], list[dict]]:
    T0 = p.T_camera_model
    rows = []
    for deg, mm in ((10.0, 5.0), (20.0, 10.0)):
        err = {"point-to-plane, 7 starts": [], "point-to-point": []}
        times = {k: [] for k in err}
        for _ in range(trials):
            S = transform_points(T0, p.surface_points_model(200, rng))
            S = S + rng.normal(scale=SIGMA_SURFACE, size=S.shape)
            seed = perturbed(T0, S.mean(axis=0), rng, deg, mm)
            for name, fn in (("point-to-plane, 7 starts", refine_surface), ("point-to-point", plain_icp)):
                dt, fit = common.timed(lambda fn=fn, S=S, seed=seed: fn(index, S, seed))
                times[name].append(dt)
                err[name].append(np.linalg.norm(transform_points(fit.T, tg) - transform_points(T0, tg), axis=1))
        for name, e in err.items():
            e = np.array(e)
            rows.append(
                {
                    "seed_error": f"{mm:.0f} mm / {deg:.0f}°",
                    "method": name,
                    "converged": float(np.mean(e[:, 1] < 1.0)),
                    "rms_tre_mm": np.sqrt(np.mean(e**2, axis=0)).tolist(),
                    "max_tre_mm": e.max(axis=0).tolist(),
                    "median_time_s": float(np.median(times[name])),
                }
            )
    # Predicted surface TRE against Monte Carlo: one set of points, noise redrawn, seeded at the truth.
    S0 = transform_points(T0, p.surface_points_model(200, rng))
    errs, preds = [], []
    for _ in range(trials * 3):
        fit = refine_surface(index, S0 + rng.normal(scale=SIGMA_SURFACE, size=S0.shape), T0, spread_deg=0.0)
        errs.append(transform_points(fit.T, tg) - transform_points(T0, tg))
        preds.append(rms_from_covariance(target_covariance(fit.T, fit.covariance, tg)))
    mc = np.sqrt(np.mean(np.sum(np.array(errs) ** 2, axis=-1), axis=0))
    pred = np.mean(preds, axis=0)
    return rows, [{"predicted_mm": float(a), "mc_mm": float(b)} for a, b in zip(pred, mc, strict=True)]


def section_time(p: Patient, repeats: int, rng) -> dict:
    T0 = p.T_camera_model
    S = transform_points(T0, p.surface_points_model(200, rng)) + rng.normal(scale=SIGMA_SURFACE, size=(200, 3))
    Y = p.fiducials_camera + rng.normal(scale=FLE / np.sqrt(3), size=p.fiducials_camera.shape)
    full, refine = [], []
    for _ in range(repeats):
        dt, _ = common.timed(
            lambda: register(p.fiducials_model, Y, mesh=p.mesh, surface_points=S, targets=p.targets_model)
        )
        full.append(dt)
    index = SurfaceIndex(p.mesh)
    seed = register_paired(p.fiducials_model, Y)
    for _ in range(repeats):
        refine.append(common.timed(lambda: refine_surface(index, S, seed))[0])
    return {
        "n_faces": len(p.mesh.faces),
        "n_points": 200,
        "register_median_s": float(np.median(full)),
        "register_max_s": float(np.max(full)),
        "refine_only_median_s": float(np.median(refine)),
        "repeats": repeats,
    }


def fmt(x: float, d: int = 3) -> str:
    return f"{x:.{d}f}"


def aniso_table(rows: list[dict]) -> str:
    return common.md_table(
        [
            "target",
            "weighted: predicted (mm)",
            "weighted: MC (mm)",
            "ratio",
            "unweighted: predicted (mm)",
            "unweighted: MC (mm)",
            "eq. 46 with the same 3-D FLE (mm)",
            "weighted / unweighted (MC)",
        ],
        [
            [
                r["target"],
                fmt(r["weighted_predicted_mm"]),
                fmt(r["weighted_mc_mm"]),
                fmt(r["weighted_predicted_mm"] / r["weighted_mc_mm"]),
                fmt(r["unweighted_predicted_mm"]),
                fmt(r["unweighted_mc_mm"]),
                fmt(r["eq46_same_fle_mm"]),
                fmt(r["weighted_mc_mm"] / r["unweighted_mc_mm"], 2),
            ]
            for r in rows
        ],
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke check: fewer trials, nothing written")
    ap.add_argument("--output", type=Path, default=None, help="directory for registration.md/.json")
    args = ap.parse_args(argv)
    mc_trials = 2000 if args.quick else 20000
    surface_trials = 5 if args.quick else 40
    t_start = time.perf_counter()
    load_before = os.getloadavg()[0]
    rng = np.random.default_rng(2026)
    p = Patient(mesh=bone_mesh(), seed=0)
    names = list(p.targets_model)
    tg = np.array(list(p.targets_model.values()))
    index = SurfaceIndex(p.mesh)

    iso = section_isotropic(p, tg, names, mc_trials, rng)
    C_sim = p.stereo_covariances(p.fiducials_camera, LATERAL, DEPTH / LATERAL)
    C_rig = p.camera_covariances(p.fiducials_camera, pixel_sigma=PIXEL_SIGMA)
    aniso = section_anisotropic(p, C_sim, tg, names, mc_trials, rng)
    rig = section_anisotropic(p, C_rig, tg, names, mc_trials, rng)
    rig_sd = np.sqrt(np.linalg.eigvalsh(C_rig))
    surf, surf_pred = section_surface(p, index, tg, surface_trials, rng)
    timing = section_time(p, 3 if args.quick else 9, rng)
    elapsed = time.perf_counter() - t_start
    load_after = os.getloadavg()[0]

    ok_iso = all(abs(r["predicted_mm"] / r["mc_mm"] - 1) <= 0.10 for r in iso)
    ok_aniso = all(abs(r["weighted_predicted_mm"] / r["weighted_mc_mm"] - 1) <= 0.10 for r in aniso + rig)
    ok_weighted = all(r["weighted_mc_mm"] <= r["unweighted_mc_mm"] for r in aniso + rig)
    plane = [r for r in surf if r["method"].startswith("point-to-plane")]
    point = [r for r in surf if r["method"] == "point-to-point"]
    ok_surface = all(
        a["converged"] >= b["converged"] and np.all(np.asarray(a["rms_tre_mm"]) <= 1.05 * np.asarray(b["rms_tre_mm"]))
        for a, b in zip(plane, point, strict=True)
    )
    ok_conv = plane[0]["converged"] == 1.0
    ok_surf_pred = all(abs(r["predicted_mm"] / r["mc_mm"] - 1) <= 0.10 for r in surf_pred)
    ok_time = timing["register_median_s"] < 1.0

    import scipy
    import trimesh

    machine = common.machine_info(numpy=np.__version__, scipy=scipy.__version__, trimesh=trimesh.__version__)
    src = common.source_info("calib_core")
    md = [
        "# Anatomy registration benchmark: predicted vs Monte Carlo TRE, weighted fit, surface refinement",
        "",
        f"Generated by `python benchmarks/bench_registration.py` on {common.utc_stamp()} in {elapsed:.0f} s.",
        "",
        f"- Machine: nproc = {machine['nproc']} ({machine['processor']}, {machine['platform']}), shared "
        f"(1-min load average {load_before:.1f} before the run, {load_after:.1f} after); CPython "
        f"{machine['python']}, numpy {np.__version__}, scipy {scipy.__version__}, trimesh {trimesh.__version__}.",
        f"- Code: commit {src['git_commit']}, calib_core modified: {src['calib_core_modified']}, "
        f"sha256 of calib_core/**/*.py {src['calib_core_sha256']}.",
        f"- Phantom: `calib_core.anatomy.phantom` — a distal-femur-like bone of {len(p.mesh.faces):,} triangles, "
        "200 mm long, ~800 mm from the camera; 6 fiducials (bone screws) on the distal end; targets `near` "
        "(among the fiducials), `mid` (mid-shaft) and `far` (the proximal end).",
        "",
        f"## 1. Isotropic FLE {FLE} mm (3-D RMS): eq. 46 against {mc_trials:,} Monte Carlo registrations",
        "",
        common.md_table(
            [
                "target",
                "from the fiducials' centroid (mm)",
                "predicted RMS TRE (mm)",
                "Monte Carlo (mm)",
                "ratio",
                "±10 %",
            ],
            [
                [
                    r["target"],
                    fmt(r["distance_mm"], 0),
                    fmt(r["predicted_mm"]),
                    fmt(r["mc_mm"]),
                    fmt(r["predicted_mm"] / r["mc_mm"]),
                    common.verdict(abs(r["predicted_mm"] / r["mc_mm"] - 1) <= 0.1),
                ]
                for r in iso
            ],
        ),
        "",
        f"## 2. Anisotropic FLE: σ {LATERAL} mm lateral, {DEPTH} mm along the line of sight "
        f"({mc_trials:,} Monte Carlo registrations)",
        "",
        aniso_table(aniso),
        "",
        f"With the simulator's stereo rig's own covariances (`Patient.camera_covariances`: σ_px² (JᵀJ)⁻¹, "
        f"{PIXEL_SIGMA} px, the front end's formula) at the fiducials, ~790 mm away: σ "
        f"{rig_sd[:, 0].mean():.3f} / {rig_sd[:, 1].mean():.3f} / {rig_sd[:, 2].mean():.3f} mm along the principal "
        f"directions (depth {rig_sd[:, 2].mean() / rig_sd[:, 0].mean():.0f}× lateral):",
        "",
        aniso_table(rig),
        "",
        "The weighted fit is the maximum-likelihood one (Gauss–Newton on SE(3), whitened residuals); its predicted "
        "TRE is √tr(A H⁻¹ Aᵀ) with H the weighted normal matrix. The unweighted prediction is the sandwich "
        "H₀⁻¹(Σ Aᵢᵀ Σᵢ Aᵢ)H₀⁻¹. Eq. 46 with the same 3-D FLE is what a tool that ignores the anisotropy reports.",
        "",
        f"## 3. Surface refinement against plain ICP ({surface_trials} trials per row, 200 points; plain ICP: "
        f"trimmed 15 %, exact closest points, up to {PLAIN_ICP_ITERATIONS} iterations)",
        "",
        common.md_table(
            [
                "seed error",
                "method",
                "converged (mid < 1 mm)",
                "RMS TRE near / mid / far (mm)",
                "max TRE mid (mm)",
                "median time (s)",
            ],
            [
                [
                    r["seed_error"],
                    r["method"],
                    f"{100 * r['converged']:.0f} %",
                    " / ".join(fmt(x) for x in r["rms_tre_mm"]),
                    fmt(r["max_tre_mm"][1], 2),
                    fmt(r["median_time_s"], 2),
                ]
                for r in surf
            ],
        ),
        "",
        f"Predicted TRE of the surface fit (σ² H_s⁻¹ mapped to the targets) against Monte Carlo ({3 * surface_trials} "
        "noise draws on one point set, seeded at the truth):",
        "",
        common.md_table(
            ["target", "predicted (mm)", "Monte Carlo (mm)", "ratio", "±10 %"],
            [
                [
                    n,
                    fmt(r["predicted_mm"]),
                    fmt(r["mc_mm"]),
                    fmt(r["predicted_mm"] / r["mc_mm"]),
                    common.verdict(abs(r["predicted_mm"] / r["mc_mm"] - 1) <= 0.1),
                ]
                for n, r in zip(names, surf_pred, strict=True)
            ],
        ),
        "",
        "## 4. Time",
        "",
        f"`register()` with {timing['n_faces']:,} triangles and {timing['n_points']} surface points "
        f"(mesh → k-d tree, paired fit, 7 starts, exact finish, TRE): median {timing['register_median_s']:.3f} s "
        f"(max {timing['register_max_s']:.3f} s, {timing['repeats']} runs); the refinement alone "
        f"{timing['refine_only_median_s']:.3f} s.",
        "",
        "## Targets",
        "",
        common.md_table(
            ["target", "result"],
            [
                ["predicted TRE within 10 % of Monte Carlo, isotropic, near and far", common.verdict(ok_iso)],
                ["predicted TRE within 10 % of Monte Carlo, anisotropic (weighted)", common.verdict(ok_aniso)],
                ["weighted fit at least as accurate as the unweighted one", common.verdict(ok_weighted)],
                ["surface refinement at least as accurate as plain ICP seeded the same", common.verdict(ok_surface)],
                ["converges from 5 mm / 10° landmark errors", common.verdict(ok_conv)],
                ["surface fit's predicted TRE within 10 % of Monte Carlo", common.verdict(ok_surf_pred)],
                ["50 000 triangles, 200 points in < 1 s (median)", common.verdict(ok_time)],
            ],
        ),
        "",
    ]
    res = {
        "machine": machine,
        "code": src,
        "date": common.utc_stamp(),
        "elapsed_s": elapsed,
        "load_average": [load_before, load_after],
        "settings": {
            "fle_mm": FLE,
            "lateral_mm": LATERAL,
            "depth_mm": DEPTH,
            "surface_sigma_mm": SIGMA_SURFACE,
            "mc_trials": mc_trials,
            "surface_trials": surface_trials,
            "n_faces": len(p.mesh.faces),
        },
        "isotropic": iso,
        "anisotropic": aniso,
        "anisotropic_stereo_rig": rig,
        "surface": surf,
        "surface_prediction": [{"target": n, **r} for n, r in zip(names, surf_pred, strict=True)],
        "time": timing,
        "targets": {
            "isotropic_within_10pct": ok_iso,
            "anisotropic_within_10pct": ok_aniso,
            "weighted_better": ok_weighted,
            "surface_at_least_plain_icp": ok_surface,
            "converges_5mm_10deg": ok_conv,
            "surface_prediction_within_10pct": ok_surf_pred,
            "time_under_1s": ok_time,
        },
    }
    text = "\n".join(md)
    print(text)
    common.write_results(common.results_dir(args.output, args.quick), "registration", text, common.to_jsonable(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
