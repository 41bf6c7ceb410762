"""Human-readable calibration report: parameters like the seed's Table 1, errors like its Fig. 6."""

from __future__ import annotations

import numpy as np

from .identification import IdentificationResult

_AXES = ("v_x mm", "v_y mm", "v_z mm", "w_x rad", "w_y rad", "w_z rad")


def _row(label: str, values, fmt: str = "{:>10.4f}") -> str:
    return f"  {label:<22}" + "".join(fmt.format(v) for v in values)


def _bar(value: float, scale: float, width: int = 28) -> str:
    n = 0 if scale <= 0 else round(width * min(value / scale, 1.0))
    return "#" * n


def format_report(cal: IdentificationResult, nominal: tuple[np.ndarray, np.ndarray] | None = None) -> str:
    """The report as text (Table 1 with std; Fig. 6 as per-pose bars; summary before/after)."""
    j = cal.to_json()
    lines = [
        f"Calibration of T_a (serial base in camera) and T_b (parallel base on flange): method '{cal.method}'",
        f"  {cal.n_poses} poses, {cal.n_points} points; start: {cal.initialisation}; "
        f"{cal.iterations} iterations, {'converged' if cal.converged else 'NOT converged'}, "
        f"solve {cal.solve_seconds * 1e3:.1f} ms",
    ]
    noise = j["noise"]
    if "lateral_mm" in noise:
        lines.append(
            f"  noise ({noise['source']}): lateral {noise['lateral_mm']:.4f} mm, depth {noise['depth_mm']:.4f} mm"
        )
    elif noise.get("source") == "covariances":
        lines.append("  noise: per-point covariances from the measurement file")
    if "robot_translation_mm" in noise:
        share = noise["residual_share"]
        lines.append(
            f"  robot's reported flange poses (estimated): σ {noise['robot_translation_mm']:.4f} mm, "
            f"{np.rad2deg(noise['robot_rotation_rad']):.4f}° per axis; of the corner residual "
            f"{100 * share['robot']:.0f} % is the robot's, {100 * share['camera']:.0f} % the camera's"
        )
    lines += [
        "",
        "Parameters (twist coordinates, as the seed's Table 1):",
        "  " + " " * 22 + "".join(f"{a:>10}" for a in _AXES),
    ]
    from . import se3

    for name, T, std, nom in (
        ("xi_1 (T_a)", cal.T_a, cal.std[:6], None if nominal is None else nominal[0]),
        ("xi_2 (T_b)", cal.T_b, cal.std[6:], None if nominal is None else nominal[1]),
    ):
        if nom is not None:
            lines.append(_row(f"{name} nominal", se3.log_se3(nom)))
        lines.append(_row(f"{name} identified", se3.log_se3(T)))
        lines.append(_row("  ± one sigma", std, "{:>10.4f}" if std.max() >= 1e-4 else "{:>10.1e}"))
    sv = cal.singular_values
    lines.append(f"  identification Jacobian condition number (columns equilibrated): {sv[0] / sv[-1]:.3g}")

    summ = j["summary"]
    lines += ["", f"Errors between measured and computed platform poses (before = {cal.before_source}):"]
    header = f"  {'':<34}{'before mean':>13}{'before max':>12}{'after mean':>12}{'after max':>12}"
    lines.append(header)
    labels = {
        "position_mm": "position, Eq. (11) |v_c - v_m|, mm",
        "orientation_rad": "orientation, Eq. (12), rad",
        "distance_mm": "distance |t_c - t_m|, mm",
        "angle_rad": "rotation angle, rad",
    }
    for key, label in labels.items():
        b, a = summ["before"][key], summ["after"][key]
        lines.append(f"  {label:<34}{b['mean']:>13.4g}{b['max']:>12.4g}{a['mean']:>12.4g}{a['max']:>12.4g}")

    lines += [
        "",
        "Per pose after calibration (as the seed's Fig. 6), distance |t_c - t_m| mm and Eq. (12) rad:",
    ]
    dmax = max(e["distance_mm"] for e in cal.after)
    for i, e in enumerate(cal.after):
        lines.append(
            f"  {i:>3} {e['distance_mm']:>8.4f} {_bar(e['distance_mm'], dmax):<28} {e['orientation_rad']:>9.2e}"
        )
    if cal.outlier_poses:
        lines += ["", "Poses flagged as outliers (kept in the fit; check their joint readings and images):"]
        for o in cal.outlier_poses:
            lines.append(
                f"  pose {o['pose']}: corner RMS {o['rms_mm']:.3f} mm, {o['ratio_to_median']:.1f}x the median pose"
            )
    return "\n".join(lines) + "\n"
