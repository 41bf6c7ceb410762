"""The issue's targets, each judged on the measured numbers of parts 1–3."""

from __future__ import annotations

from vision.cpd import CPD_CASES
from vision.tracking import TARGET_FPS, WRONG_MM


def targets(res: dict) -> list[dict]:
    """The issue's targets, each with the measured number."""
    t1, t2, t3 = res["tracking"], res["accuracy"], res["cpd"]
    out = []
    frame_ms = 1e3 / TARGET_FPS
    for run, key, label in (
        ("moderate", "predicted", "1a steady-state tracking (predicted path, moderate run), median"),
        ("fast", "window", "1b window path (the tracker's own window frames, fast run), median"),
    ):
        st = t1[run]["paths"][key]["time"]
        if st["n"]:
            out.append(
                {
                    "target": f"{label} ≥ {TARGET_FPS:.0f} fps",
                    "ok": st["median_ms"] <= frame_ms,
                    "measured": f"{st['median_ms']:.2f} ms = {st['fps']:.0f} fps (n = {st['n']})",
                }
            )
    wc = t1["window_components"]["window_total"]
    out.append(
        {
            "target": f"1b window path (detect_board roi × 2 + measure_detections), median ≥ {TARGET_FPS:.0f} fps",
            "ok": wc["median_ms"] <= frame_ms,
            "measured": f"{wc['median_ms']:.2f} ms = {wc['fps']:.0f} fps (n = {wc['n']})",
        }
    )
    for key, label in (("full_classic", "1c full frame, classic"), ("full_sb", "1d full frame, sb")):
        st = t1[key]
        out.append(
            {
                "target": f"{label}, median ≥ {TARGET_FPS:.0f} fps",
                "ok": st["median_ms"] <= frame_ms,
                "measured": f"{st['median_ms']:.1f} ms = {st['fps']:.1f} fps (n = {st['n']})",
            }
        )
    mod = t1["moderate"]
    out.append(
        {
            "target": f"1 realistic run (moderate trajectory, all paths), mean ≥ {TARGET_FPS:.0f} fps",
            "ok": mod["fps_of_mean"] >= TARGET_FPS,
            "measured": f"mean {mod['mean_ms']:.2f} ms = {mod['fps_of_mean']:.0f} fps",
        }
    )
    wrong = sum(p["wrong"] for p in mod["paths"].values()) + sum(p["wrong"] for p in t1["fast"]["paths"].values())
    out.append(
        {
            "target": f"1 (implied) no valid tracked pose > {WRONG_MM:g} mm off, none while the board is hidden",
            "ok": wrong == 0 and not any(j["wrong"] for j in t1["jumps"]),
            "measured": f"{wrong} wrong valid poses in the moderate + fast runs "
            f"({t1['moderate']['paths']['hidden']['wrong']} of them on hidden frames); jump check wrong: "
            + (", ".join(f"{j['label']} {j['wrong']}/{j['cases']}" for j in t1["jumps"] if j["wrong"]) or "none"),
        }
    )
    out.append(
        {
            "target": "1d SB ~50× slower than classic on a full frame (issue's claim, informative)",
            "ok": None,
            "measured": f"detection {t1['sb_over_classic_detect']:.0f}×, "
            f"whole tracker frame {t1['sb_over_classic_pipeline']:.0f}×",
        }
    )
    plain = t2["corners"]["plain"]["rms_mm"]
    for key, label in (("ours_classic", "classic"), ("ours_sb", "sb")):
        ours = t2["corners"][key]["rms_mm"]
        out.append(
            {
                "target": f"2 3D corner RMS, ours ({label}) ≤ plain OpenCV",
                "ok": ours <= plain,
                "measured": f"{ours:.4f} vs {plain:.4f} mm ({ours / plain:.2f}×); over the pairs with no corner "
                f"> 5 mm off: {t2['corners'][key]['rms_mm_clean_pairs']:.4f} vs "
                f"{t2['corners']['plain']['rms_mm_clean_pairs']:.4f} mm",
            }
        )
    others = [m for m in t3["methods"] if m not in ("ours", "oracle")]
    for case in CPD_CASES:
        c = t3["cases"][case]
        if not others:
            out.append({"target": f"3 CPD {case}: ours vs pycpd/probreg", "ok": None, "measured": "no competitor ran"})
            continue
        best_rot = min(c[m]["rot_rms_rad"] for m in others)
        best_tr = min(c[m]["trans_rms_mm"] for m in others)
        fastest = min(others, key=lambda m: c[m]["time"]["median_ms"])
        acc_ok = c["ours"]["rot_rms_rad"] <= 1.01 * best_rot and c["ours"]["trans_rms_mm"] <= 1.01 * best_tr
        out.append(
            {
                "target": f"3 CPD {case}: ours at least as accurate as the best other (±1 %)",
                "ok": acc_ok,
                "measured": f"rot {c['ours']['rot_rms_rad']:.2e} vs best {best_rot:.2e} rad, "
                f"trans {c['ours']['trans_rms_mm']:.4f} vs best {best_tr:.4f} mm",
            }
        )
        ours_ms, best_ms = c["ours"]["time"]["median_ms"], c[fastest]["time"]["median_ms"]
        accurate = [
            m for m in others if c[m]["rot_rms_rad"] <= 1.01 * best_rot and c[m]["trans_rms_mm"] <= 1.01 * best_tr
        ]
        extra = ""
        if accurate:
            fa = min(accurate, key=lambda m: c[m]["time"]["median_ms"])
            fa_ms = c[fa]["time"]["median_ms"]
            extra = f"; vs the fastest of the most accurate others ({fa}): {ours_ms / fa_ms:.2f}×"
        out.append(
            {
                "target": f"3 CPD {case}: ours faster than every other",
                "ok": ours_ms < best_ms,
                "measured": f"{ours_ms:.2f} ms vs {best_ms:.2f} ms ({fastest}): "
                f"ours/fastest = {ours_ms / best_ms:.2f}× "
                f"(per-trial median {1 / c[fastest]['time_over_ours_median']:.2f}×)" + extra,
            }
        )
    return out
