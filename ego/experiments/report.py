"""The experiments' outputs: report.md (summary, tables, figures), results.json and one CSV per table."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

from ego.training.metrics import NOMINAL_1SIGMA, NOMINAL_2SIGMA

PAPER_ADE_M = 0.23  # the paper's ADE up to sigma = 5 %


def _f(x: Any, digits: int = 2, pct: bool = False) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if pct:
        return f"{100 * float(x):.{max(digits - 2, 0) if digits > 2 else 0}f} %"
    return f"{float(x):.{digits}f}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    return "\n".join(["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
                     + ["| " + " | ".join(r) + " |" for r in rows])


def _csv(path: Path, header: list[str], rows: list[list[Any]]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def _clean(obj: Any) -> Any:
    """NaN/inf -> None, tuples -> lists, numpy scalars -> Python: strict JSON."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if hasattr(obj, "item") and not isinstance(obj, str):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _level_index(levels: list[float], value: float) -> int | None:
    for i, v in enumerate(levels):
        if abs(v - value) < 1e-9:
            return i
    return None


def _span(values: list[float], digits: int = 2, unit: str = "") -> str:
    """'a-b unit' over values, or 'a unit' when they agree to the shown digits."""
    lo, hi = f"{min(values):.{digits}f}", f"{max(values):.{digits}f}"
    return (lo if lo == hi else f"{lo}-{hi}") + (f" {unit}" if unit else "")


def summary_lines(r: dict[str, Any]) -> list[str]:
    """The answers in numbers, in the report's opening section."""
    out = []
    q = r["q1_q2_q3"]
    pls = [p for p in q["placements"] if p.get("pedestrians")]
    rec = [p for p in pls if "recovered_vs_own" in p]
    if rec:
        means = [p["recovered_vs_own"]["mean_m"] for p in rec]
        maxes = [p["recovered_vs_own"]["max_m"] for p in rec]
        n = sum(p["recovered_vs_own"]["n"] for p in rec)
        within = sum(p["recovered_vs_own"]["within_1m"] * p["recovered_vs_own"]["n"] for p in rec) / max(n, 1)
        rot = [p["pose"]["true_rotation_deg"] for p in rec]
        rerr = [p["pose"]["rotation_error_deg"] for p in rec]
        terr = [p["pose"]["translation_error_m"] for p in rec]
        true_means = [p["true_pose_vs_own"]["mean_m"] for p in rec]
        share_true = sum(true_means) / max(sum(means), 1e-12)
        cause = ("so detection and tracking noise, not the pose, make most of it" if share_true >= 0.8 else
                 f"so the recovered pose adds {sum(means) / len(means) - sum(true_means) / len(true_means):.2f} m on average")
        out.append(
            f"**Q1 transform accuracy.** Over {len(rec)} camera placement{'s' if len(rec) > 1 else ''} (relative rotation "
            f"{_span(rot, 0, 'deg')}, baseline {_span([p['pose']['true_baseline_m'] for p in rec], 1, 'm')}) and "
            f"{sum(p['pedestrians'] for p in rec)} pedestrian tracks, camera 1's track brought into camera 2's frame with "
            f"the pose recovered from the images is {_span(means, 2, 'm')} from camera 2's own track on average (per "
            f"placement), at most {max(maxes):.2f} m; {100 * within:.1f} % of {n} steps are within 1 m (paper: transformed "
            f"tracks within 1 m). With the true pose the mean is {_span(true_means, 2, 'm')}, {cause}: the recovered poses "
            f"are {_span(rerr, 2, 'deg')} and {_span(terr, 3, 'm')} off.")
    poses = [p["pose"] for p in q["placements"]] + [v["pose"] for v in r.get("q4", {}).values()] + [
        p for lay in r.get("q5", {}).get("layouts", []) for p in lay["poses"]]
    ok = [p for p in poses if p["status"] == "ok" and p.get("rotation_sigma_deg") and p.get("translation_sigma_m")]
    if ok:
        zr = sorted(p["rotation_error_deg"] / p["rotation_sigma_deg"] for p in ok)
        zt = sorted(p["translation_error_m"] / p["translation_sigma_m"] for p in ok)
        first = sum(1 for p in poses if p["status"] == "ok" and p.get("attempts") == 1)
        out.append(
            f"**Pose registry.** {len(ok)} of {len(poses)} camera pairs got a pose ({first} from their first features "
            f"message, at most {max(p.get('attempts') or 1 for p in poses)} attempts, features every 10 s). Actual error "
            f"over the sigma the estimator reports (from its covariance): rotation median {zr[len(zr) // 2]:.1f} (max {zr[-1]:.1f}), "
            f"translation median {zt[len(zt) // 2]:.1f} (max {zt[-1]:.1f}); the sigmas are RMS of the error's norm, so "
            f"honest ones would give medians near 0.9.")
    refused = [p for p in q["placements"] if p["pose"]["status"] != "ok"]
    if refused:
        out.append("Pose refused for " + ", ".join(f"{p['name']} ({p['pose']['reason']})" for p in refused) + ".")
    q2 = q.get("q2", {})
    if q2.get("pairs"):
        kl, h = q2["kl_mean"], q2["entropy_mean"]
        out.append(
            f"**Q2 KL and entropy.** Over {q2['pairs']} paired forecasts ({q2['pedestrians']} pedestrian tracks), KL(p||q) "
            f"between the forecast from the ego's own view (p) and from camera 1's transformed track (q) falls from "
            f"{kl[0]:.2f} nats at step 1 to {kl[-1]:.2f} at step 12 while H(p) grows from {h[0]:.2f} to {h[-1]:.2f} nats "
            f"(mean KL / mean H {q2['kl_mean_over_h_mean'][-1]:.2f} at step 12; early steps have tiny, even negative-"
            f"entropy, ellipses, so a few centimetres between the two inputs cost many nats there). ADE/FDE "
            f"{q2['ade_p_m']:.2f}/{q2['fde_p_m']:.2f} m (own view) against {q2['ade_q_m']:.2f}/{q2['fde_q_m']:.2f} m "
            f"(transformed). Controls: KL of identical inputs {q2['kl_identical_inputs_max']:.1e} nats, Monte Carlo floor "
            f"{max(q2['kl_mc_floor_mean'], 0.0):.3f} nats.")
        cp, ct = q2["coverage_p"], q2["coverage_truth_input"]
        window = q2.get("window", "backward_difference")
        how = ("Kalman-smoothed windows" if window == "kalman" else "backward-difference velocities")
        less_accurate = q2["ade_p_m"] > q2["ade_truth_input_m"]
        less_calibrated = abs(cp[1] - NOMINAL_2SIGMA) > abs(ct[1] - NOMINAL_2SIGMA)
        costs = [w for w, hit in (("accuracy", less_accurate), ("calibration", less_calibrated)) if hit]
        verdict = (f"so tracking noise (through {how}) costs {' and '.join(costs)} here" if costs else
                   "so the tracked inputs cost no accuracy or calibration here")
        out.append(
            f"**Forecaster on tracked inputs.** The same forecaster fed the truth's own past positions at the same instants "
            f"gets ADE/FDE {q2['ade_truth_input_m']:.2f}/{q2['fde_truth_input_m']:.2f} m and 2-sigma coverage "
            f"{100 * ct[1]:.1f} %; on the ego's tracked inputs {q2['ade_p_m']:.2f}/{q2['fde_p_m']:.2f} m and "
            f"{100 * cp[1]:.1f} % (nominal {100 * NOMINAL_2SIGMA:.1f} %), {verdict}.")
    jump = q2.get("jump") if q2 else None
    if jump and jump["pairs"]:
        far = jump["horizons"][-1]
        out.append(
            f"**Forecast jump** (observed window: {q2.get('window', 'backward_difference')}). Over {jump['pairs']} pairs of "
            f"the ego's own-view forecasts of one pedestrian from consecutive ticks, the +{far['horizon_s']:.1f} s mean "
            f"moves a median {far['jump_m']['median']:.2f} m (p90 {far['jump_m']['p90']:.2f} m, max "
            f"{far['jump_m']['max']:.2f} m) from one tick to the next while the pedestrian's fused position moves "
            f"{jump['motion_m']['median']:.2f} m; the forecast of the same instant is revised by a median "
            f"{far['revision_m']['median']:.2f} m (p90 {far['revision_m']['p90']:.2f} m).")
    for sw in q.get("q3_ade", []):
        lv = sw["levels"]
        i5 = [i for i, v in enumerate(lv) if v <= 0.05 + 1e-9]
        top = len(lv) - 1
        if i5:
            out.append(
                f"**Q3 {sw['kind']} noise.** ADE of the transformed trajectory {_span([sw['ade_mean_m'][i] for i in i5], 2, 'm')} "
                f"for sigma up to 5 % (paper: ADE ~{PAPER_ADE_M} m up to 5 %), {sw['ade_mean_m'][top]:.2f} +- "
                f"{sw['ade_std_m'][top]:.2f} m at {100 * lv[top]:.0f} % ({sw['draws']} draws per level).")
    for cv in q.get("q3_coverage", []):
        lv = cv["levels"]
        if not lv or not cv["cov2_without"]:
            continue
        top = len(cv["cov2_without"]) - 1
        i0 = _level_index(lv, 0.0)
        base = f"{100 * cv['cov2_without'][i0]:.1f} % with the nominal pose, " if i0 is not None else ""
        out.append(
            f"2-sigma coverage of forecasts through a noisy pose ({cv['kind']} noise, nominal {100 * NOMINAL_2SIGMA:.1f} %): "
            f"{base}{100 * cv['cov2_without'][top]:.1f} % without and {100 * cv['cov2_with'][top]:.1f} % with the pose "
            f"uncertainty propagated at sigma = {100 * lv[top]:.0f} %; of the transformed states "
            f"{100 * cv['state_cov2_without'][top]:.1f} % without and {100 * cv['state_cov2_with'][top]:.1f} % with.")
    for name, res in r.get("q4", {}).items():
        c, a = res["cooperative"], res["ego_alone"]
        ci = c["at_instant"]
        if ci.get("n"):
            out.append(
                f"**Q4 {name}.** At T = 3.2 s the cooperative ego forecasts {c['forecast_at_instant']}/{c['pedestrians']} "
                f"pedestrians, ADE/FDE {ci['ade_m']:.2f}/{ci['fde_m']:.2f} m, truth inside 1/2 sigma for "
                f"{100 * ci['in_1sigma']:.0f}/{100 * ci['in_2sigma']:.0f} % of the steps; the ego alone forecasts "
                f"{a['forecast_at_instant']} then; its first forecast comes at T = {_f(a['first_forecast_T_s_mean'], 1)} s "
                f"on average, against {_f(c['first_forecast_T_s_mean'], 1)} s cooperative.")
    lays = r.get("q5", {}).get("layouts", [])
    if lays:
        parts, tracked, paired = [], [], []
        for lay in lays:
            a, c = lay["ego_alone"], lay["cooperative"]
            parts.append(f"{lay['name']} {_f(a['hidden_from_ego']['share_with_forecast'], 2, True)} -> "
                         f"{_f(c['hidden_from_ego']['share_with_forecast'], 2, True)}")
            tracked.append(f"{lay['name']} {_f(c['hidden_tracked_by_other']['share_with_forecast'], 2, True)}")
            ps = lay["paired"]["ego_sees"]
            if ps["n"]:
                paired.append(f"{lay['name']} {_f(ps['ade_alone_median_m'])} -> {_f(ps['ade_coop_median_m'])} m "
                              f"(mean {_f(ps['ade_alone_m'])} -> {_f(ps['ade_coop_m'])} m, {ps['n']} forecasts)")
        out.append(
            "**Q5 value of cooperation.** Share of the time a pedestrian hidden from the ego has a forecast at all, ego "
            "alone -> with the other cameras: " + "; ".join(parts) + ". Of the hidden time in which another camera has "
            "tracked the pedestrian for the last 3.2 s, the cooperative ego forecasts " + "; ".join(tracked) + ". "
            "Median (mean) ADE on pedestrians the ego sees, same (tick, pedestrian), alone -> cooperative: "
            + ("; ".join(paired) if paired else "-") + ".")
    tp_line = tracks_pose_summary(r.get("tracks_pose", {}))
    if tp_line:
        out.append(tp_line)
    return out


TRACKS_POSE_HEADER = [
    "world", "angle_deg", "turn_deg", "turn_at_s", "first_pose_s", "first_rot_err_deg", "first_rot_sigma_deg", "first_trans_err_m",
    "first_trans_sigma_m", "first_associations", "pre_turn_rot_err_deg", "pre_turn_rot_sigma_deg", "pre_turn_trans_err_m",
    "pre_turn_trans_sigma_m", "mean_nees_6dof", "nees_within_99", "false_alarms_before_turn", "noticed_after_s",
    "reaccepted_after_s", "reaccepted_rot_err_deg", "reaccepted_rot_sigma_deg", "reaccepted_trans_err_m",
    "reaccepted_trans_sigma_m", "reaccepted_nees", "b_tracks_at_turn", "b_tracks_kept_2s_after_turn",
    "reference_flagged_s", "tracks_a", "tracks_b", "estimate_ms_median", "estimate_ms_max", "step_ms_median"]


def _tracks_pose_rows(tp: dict[str, Any]) -> list[dict[str, Any]]:
    """One dict per monitor run, keyed by TRACKS_POSE_HEADER."""
    rows = []
    for w in tp.get("worlds", []):
        for r in w["runs"]:
            flagged, at = r.get("reference_flagged_s"), r.get("turn_at_s")
            vals = [
                w["name"], w["true_rotation_deg"], r["turn_deg"], at, r.get("first_accept_s"),
                r.get("first_rotation_error_deg"), r.get("first_rotation_sigma_deg"), r.get("first_translation_error_m"),
                r.get("first_translation_sigma_m"), r.get("first_associations"), r.get("pre_turn_rotation_error_deg"),
                r.get("pre_turn_rotation_sigma_deg"), r.get("pre_turn_translation_error_m"),
                r.get("pre_turn_translation_sigma_m"), r.get("mean_nees_ok_ticks"), r.get("nees_within_99"),
                r["false_alarms_before_turn"], r.get("time_to_notice_s"), r.get("time_to_reaccept_s"),
                r.get("reaccepted_rotation_error_deg"), r.get("reaccepted_rotation_sigma_deg"),
                r.get("reaccepted_translation_error_m"), r.get("reaccepted_translation_sigma_m"), r.get("reaccepted_nees"),
                r.get("b_tracks_at_turn"), r.get("b_tracks_kept_2s_after_turn"),
                flagged - at if flagged is not None and at is not None else None,
                r["tracks_per_tick_a"], r["tracks_per_tick_b"], r.get("estimate_ms_median"), r.get("estimate_ms_max"),
                r.get("step_ms_median")]
            rows.append(dict(zip(TRACKS_POSE_HEADER, vals)))
    return rows


def tracks_pose_summary(tp: dict[str, Any]) -> str | None:
    """The section's answer in one sentence (None without results)."""
    rows = _tracks_pose_rows(tp)
    if not rows:
        return None
    steady = [x for x in rows if not x["turn_deg"]]
    turned = [x for x in rows if x["turn_deg"]]
    first = [x["first_pose_s"] for x in steady if x["first_pose_s"] is not None]
    pre = [x["pre_turn_rot_err_deg"] for x in steady if x["pre_turn_rot_err_deg"] is not None]
    noticed = [x["noticed_after_s"] for x in turned if x["noticed_after_s"] is not None]
    back = [x["reaccepted_after_s"] for x in turned if x["reaccepted_after_s"] is not None]
    angles = ", ".join(f"{x['angle_deg']:.0f}" for x in steady)
    return (
        f"**Pose from pedestrians** (two depth cameras {angles} deg apart, "
        f"ETH/UCY crowd): first accepted pose after {_span(first, 1, 's') if first else '-'}; rotation error at the "
        f"end of the steady runs {_span(pre, 2, 'deg') if pre else '-'}; camera B turned by "
        f"{', '.join(f'{t:g}' for t in sorted({x['turn_deg'] for x in turned}))} deg: noticed after "
        f"{_span(noticed, 1, 's') if noticed else 'never'} ({len(noticed)}/{len(turned)} turns), new pose accepted after "
        f"{_span(back, 1, 's') if back else 'never'} ({len(back)}/{len(turned)}); "
        f"{sum(x['false_alarms_before_turn'] for x in rows)} false alarms in {len(rows)} runs.")


def tracks_pose_section(out: Path, tp: dict[str, Any]) -> list[str]:
    """The report's pose-from-pedestrians section (markdown lines); writes tracks_pose.csv."""
    rows = _tracks_pose_rows(tp)
    md = ["## Pose from pedestrians", ""]
    if not rows:
        return md + ["Not run.", ""]
    cfg = tp.get("config", {})
    md += [
        "Two level depth cameras 6.5 m from the centre of a shared area, their optical axes 180 deg (facing each other, "
        "'opposite') and 90 deg ('corner') apart, no background in common; an ETH/UCY crowd (held-out zara2 slice) walks "
        "through. Both worlds are recorded by `coop simulate` (simulated RGB-D detector with sigma_z = a + b z^2, Kalman "
        "tracker, 0.4 s grid) and `ego.pose.from_tracks.PoseMonitor` runs over the two cameras' recorded TrackBatches "
        "tick by tick, as the live ego does (the visible tracks, with the tracker's covariances: `ego.track_pose.snapshot_of`). "
        f"Camera B (cam1) is turned (yaw, in place) by each angle at t = {', '.join(f'{a:g}' for a in tp.get('turns_at_s', []))} "
        "s by the simulator (one recording each, same seed as the steady one): its detections follow the new pose, so its "
        "field of view changes and its tracker drops the tracks whose detections jump past its gate and starts new ones, "
        "as a bumped camera's would. "
        "Times are scenario times (tick k at k * 0.4 s). "
        "The true pose is `shared.scenario.relative_pose` of the scenario's cameras (B turned from the first tick at or after "
        "the turn); the true pose before the turn is "
        "also given as the `reference` (an ORB pose from before the bump), whose disagreement is timed. Errors: rotation "
        "angle of R_est R_true^T (deg) and |t_est - t_true| (m); sigma: 1-sigma of the worst-determined direction of the "
        "pose covariance; NEES: the 6-dof normalised error of the accepted pose at every tick it is accepted, mean "
        "(6 if calibrated) and share within the 99 % chi-square bound. 'first': the first accepted pose; 'pre-turn': the "
        "pose accepted at the last tick before the turn (or the end). The figure shows the steady run and each turn at "
        "the first time. Times from the first tick; 'noticed', "
        "'re-accepted', 'reference flagged': after the turn. Monitor: estimate every "
        f"{cfg.get('estimate_every_ticks')} ticks over {cfg.get('window_ticks')} ticks (associations) / "
        f"{cfg.get('fit_ticks')} ticks (fit); change tests at a false-alarm rate of {cfg.get('false_alarm_rate')} per tick "
        f"in all (a third each: the associated pairs over {cfg.get('monitor_ticks')} and over {cfg.get('accumulate_ticks')} "
        "ticks, and a new estimate from the pedestrians seen since the associated ones left the view). Timing: wall clock of `step` on this machine, with and without a full "
        "estimate in it.", ""]
    head = ["world", "turn", "first pose s", "first: rot err / sigma deg", "trans err / sigma m", "pairs",
            "pre-turn: rot err / sigma deg", "trans err / sigma m", "NEES mean (in 99 %)", "false alarms",
            "noticed after s", "re-accepted after s", "new pose: rot err / sigma deg", "trans err / sigma m",
            "reference flagged after s", "B tracks at turn / kept 2 s on",
            "tracks A / B", "estimate ms median (max)", "step ms"]
    table = []
    for x in rows:
        turned = bool(x["turn_deg"])
        table.append([
            f"{x['world']} ({x['angle_deg']:.0f} deg)",
            f"{x['turn_deg']:g} deg at {x['turn_at_s']:g} s" if turned else "steady", _f(x["first_pose_s"], 1),
            f"{_f(x['first_rot_err_deg'])} / {_f(x['first_rot_sigma_deg'])}",
            f"{_f(x['first_trans_err_m'], 3)} / {_f(x['first_trans_sigma_m'], 3)}", str(x["first_associations"] or "-"),
            f"{_f(x['pre_turn_rot_err_deg'])} / {_f(x['pre_turn_rot_sigma_deg'])}",
            f"{_f(x['pre_turn_trans_err_m'], 3)} / {_f(x['pre_turn_trans_sigma_m'], 3)}",
            f"{_f(x['mean_nees_6dof'], 1)} ({_f(x['nees_within_99'], 2, True)})", str(x["false_alarms_before_turn"]),
            _f(x["noticed_after_s"], 1) if turned else "-", _f(x["reaccepted_after_s"], 1) if turned else "-",
            f"{_f(x['reaccepted_rot_err_deg'])} / {_f(x['reaccepted_rot_sigma_deg'])}" if turned else "-",
            f"{_f(x['reaccepted_trans_err_m'], 3)} / {_f(x['reaccepted_trans_sigma_m'], 3)}" if turned else "-",
            _f(x["reference_flagged_s"], 1) if turned else "-",
            f"{x['b_tracks_at_turn']} / {x['b_tracks_kept_2s_after_turn']}" if turned else "-", f"{_f(x['tracks_a'], 1)} / {_f(x['tracks_b'], 1)}",
            f"{_f(x['estimate_ms_median'], 1)} ({_f(x['estimate_ms_max'], 1)})", _f(x["step_ms_median"], 1)])
    md += [_table(head, table), "", "![pose from pedestrians](figures/tracks_pose.png)", ""]
    _csv(out / "tracks_pose.csv", TRACKS_POSE_HEADER, [[x[h] for h in TRACKS_POSE_HEADER] for x in rows])
    return md


def write_tracks_pose_outputs(out: Path, r: dict[str, Any]) -> str:
    """`coop experiments --only tracks-pose`: report.md with that section alone, results.json, the CSV; returns
    the summary text."""
    r = _clean(r)
    (out / "results.json").write_text(json.dumps(r, indent=1, allow_nan=False) + "\n")
    cfg = r.get("config", {})
    summary = tracks_pose_summary(r["tracks_pose"]) or "pose from pedestrians: no results"
    md = ["# coop experiments: pose from pedestrians", "", "## Summary", "", f"- {summary}", "",
          f"Seed {cfg.get('seed')}. Command: `{cfg.get('command', '')}`.", ""]
    md += tracks_pose_section(out, r["tracks_pose"])
    rt = r.get("runtime", {})
    md += ["## Runtime", "", ", ".join(f"{k} {v:.1f}" for k, v in rt.items()) + " (seconds).", ""]
    (out / "report.md").write_text("\n".join(md))
    return summary


def write_outputs(out: Path, r: dict[str, Any]) -> str:
    """Write report.md, results.json and the CSVs into `out`; returns the summary text."""
    r = _clean(r)
    (out / "results.json").write_text(json.dumps(r, indent=1, allow_nan=False) + "\n")
    cfg = r.get("config", {})
    q = r["q1_q2_q3"]
    md: list[str] = ["# coop experiments", ""]
    summary = summary_lines(r)
    md += ["## Summary", ""] + [f"- {s}" for s in summary] + [""]
    md += [
        "## Setup", "",
        f"Forecaster `{cfg.get('forecaster')}` ({cfg.get('model')}, {cfg.get('samples')} MC samples for the LSTM); seed "
        f"{cfg.get('seed')}; {'quick (reduced) run' if cfg.get('quick') else 'full run'}. Command: `{cfg.get('command', '')}`.",
        "",
        "Every world was recorded by `coop simulate` (simulated RGB-D detector -> Kalman tracker -> 0.4 s grid, the agent "
        "pipeline; ORB features of each camera's rendered view with depth noise sigma_z = a + b z^2), and read back by the ego "
        "side from the MCAP file. Poses are recovered from the recorded features (`estimate_pose`, method auto). Pedestrian "
        "motion: ETH/UCY test scenes, only their held-out part (from the first frame of each test file's `*_val` part on), "
        "whose windows no shipped forecaster's weights were fitted on (the default LSTM used them for early stopping and "
        "covariance calibration, the CV fit not at all). Camera tracks are matched to truth pedestrians per tick (gated "
        "Hungarian, 1 m). Ground frame of the ego: x right, y forward (metres).",
        "",
        "Pedestrians: " + ", ".join(f"{s['source']}#{s['ped_id']}" for s in r.get("segments", [])) + ".",
        "",
    ]
    # Q1
    md += ["## Q1: transform accuracy (camera 1's track in camera 2's frame)", ""]
    head = ["placement", "rotation deg", "baseline m", "pose (attempt)", "rot. err deg (sigma)", "trans. err m (sigma)",
            "peds", "steps",
            "mean abs x", "mean abs y", "max abs x", "max abs y", "mean", "max", "within 1 m",
            "true pose: mean", "true pose: max", "true: within 1 m", "own vs truth", "noise model rms"]
    rows, csv_rows = [], []
    for p in q["placements"]:
        po = p["pose"]
        rv = p.get("recovered_vs_own", {})
        tv = p.get("true_pose_vs_own", {})
        vals = [p["name"], po["true_rotation_deg"], po["true_baseline_m"], f"{po['status']} {po['reason']}".strip(),
                po.get("rotation_error_deg"), po.get("translation_error_m"), p.get("pedestrians"), rv.get("n"),
                rv.get("mean_abs_x_m"), rv.get("mean_abs_y_m"), rv.get("max_abs_x_m"), rv.get("max_abs_y_m"),
                rv.get("mean_m"), rv.get("max_m"), rv.get("within_1m"), tv.get("mean_m"), tv.get("max_m"),
                tv.get("within_1m"), p.get("own_vs_truth", {}).get("mean_m"), p.get("noise_model_rms_m")]
        csv_rows.append([*vals, po.get("attempts"), po.get("rotation_sigma_deg"), po.get("translation_sigma_m")])
        rows.append([str(vals[0]), _f(vals[1], 1), _f(vals[2]), f"{vals[3]} ({po.get('attempts')})",
                     f"{_f(vals[4])} ({_f(po.get('rotation_sigma_deg'))})",
                     f"{_f(vals[5], 3)} ({_f(po.get('translation_sigma_m'), 3)})", str(vals[6]),
                     str(vals[7]), *[_f(v) for v in vals[8:14]], _f(vals[14], 3, True), _f(vals[15]), _f(vals[16]),
                     _f(vals[17], 3, True), _f(vals[18]), _f(vals[19])])
    md += ["Errors in metres, ego ground frame, over every tick both cameras track the pedestrian: camera 1's track "
           "transformed with the recovered pose minus camera 2's own track; then the same with the true pose (detection and "
           "tracking error only); camera 2 against the truth; and the RMS the two trackers' own covariances predict for "
           "the true-pose difference. Every step's x/y errors are in `q1_steps.csv`.", "", _table(head, rows), ""]
    _csv(out / "q1_transform.csv", [*head, "attempts", "rotation_sigma_deg", "translation_sigma_m"], csv_rows)
    _csv(out / "q1_steps.csv", q["steps_header"], q["steps"])
    for p in q["placements"]:
        md.append(f"![{p['name']}](figures/q1_{p['name']}.png)")
    md += ["", "![error by step](figures/q1_error_by_step.png)", ""]
    # Q2
    q2 = q.get("q2", {})
    md += ["## Q2: KL divergence and entropy per future step", ""]
    if q2.get("pairs"):
        md += [f"p = forecast from camera 2's own view, q = forecast from camera 1's track transformed with the recovered "
               f"pose, both by the EgoPipeline, at every tick both forecast a pedestrian from a fresh sample: {q2['pairs']} "
               f"pairs, {q2['pedestrians']} pedestrians. KL and H in nats; H(p) of a 2-D Gaussian is negative when its "
               f"ellipse is small ({100 * q2['entropy_negative_share']:.0f} % of the (pair, step) entries here), which makes "
               f"a per-pair KL/H meaningless there, so the ratio is given as mean KL over mean H beside the per-pair median.",
               ""]
        head = ["step", "KL mean", "KL median", "H(p) mean", "mean KL / mean H", "median KL/H"]
        rows = [[str(i + 1), _f(q2["kl_mean"][i], 3), _f(q2["kl_median"][i], 3), _f(q2["entropy_mean"][i], 3),
                 _f(q2["kl_mean_over_h_mean"][i], 3), _f(q2["kl_over_h_median"][i], 3)] for i in range(len(q2["kl_mean"]))]
        md += [_table(head, rows), ""]
        _csv(out / "q2_per_step.csv", ["step", "kl_mean", "kl_median", "entropy_mean", "kl_mean_over_h_mean", "kl_over_h_median"],
             [[i + 1, q2["kl_mean"][i], q2["kl_median"][i], q2["entropy_mean"][i], q2["kl_mean_over_h_mean"][i],
               q2["kl_over_h_median"][i]] for i in range(len(q2["kl_mean"]))])
        md += [f"ADE/FDE against the truth: own view {_f(q2['ade_p_m'])}/{_f(q2['fde_p_m'])} m, transformed "
               f"{_f(q2['ade_q_m'])}/{_f(q2['fde_q_m'])} m; mean distance between the two forecast means "
               f"{_f(q2['mean_gap_m'])} m. 1/2-sigma coverage of the truth: own view {_f(q2['coverage_p'][0], 3, True)}/"
               f"{_f(q2['coverage_p'][1], 3, True)}, transformed {_f(q2['coverage_q'][0], 3, True)}/"
               f"{_f(q2['coverage_q'][1], 3, True)} (nominal {100 * NOMINAL_1SIGMA:.1f}/{100 * NOMINAL_2SIGMA:.1f} %). "
               f"The same forecaster fed the truth's own 8 past positions at the same instants (noise-free tracking): "
               f"ADE/FDE {_f(q2['ade_truth_input_m'])}/{_f(q2['fde_truth_input_m'])} m, coverage "
               f"{_f(q2['coverage_truth_input'][0], 3, True)}/{_f(q2['coverage_truth_input'][1], 3, True)}. Controls: KL of identical inputs {q2['kl_identical_inputs_max']:.1e} nats; "
               f"Monte Carlo floor (same histories, another dropout seed) {max(q2['kl_mc_floor_mean'], 0.0):.4f} nats.", "",
               "![KL](figures/q2_kl_entropy.png)", ""]
        jump = q2.get("jump")
        if jump and jump["pairs"]:
            hs = jump["horizons"]
            md += [f"Forecast jump (shared/forecast_jump.py; observed window {q2.get('window', 'backward_difference')}): "
                   f"{jump['pairs']} pairs of own-view forecasts of one pedestrian from consecutive ticks; 'jump' is the "
                   f"same horizon's mean moving from one tick to the next (the fused position itself moves median "
                   f"{_f(jump['motion_m']['median'])} m, p90 {_f(jump['motion_m']['p90'])} m), 'revision' the forecast of "
                   "the same instant changing, in m:", "",
                   _table(["horizon s", *[f"{h['horizon_s']:.1f}" for h in hs]],
                          [[name, *[_f(h[col][stat]) for h in hs]]
                           for name, col, stat in (("jump median", "jump_m", "median"), ("jump p90", "jump_m", "p90"),
                                                   ("revision median", "revision_m", "median"),
                                                   ("revision p90", "revision_m", "p90"))]), ""]
    else:
        md += ["No pairs (no placement with an accepted pose).", ""]
    # Q3
    md += ["## Q3: robustness to pose noise", ""]
    ades = q.get("q3_ade", [])
    if ades:
        md += ["Noise: zero-mean Gaussian on each Euler angle with sigma = s x |angle| (rotation), or on each translation "
               f"component with sigma = s x |t_i| (translation), around the recovered pose; {ades[0]['draws']} draws per level. "
               "Euler convention of `ego/pose/`'s `rpy_deg` (= `shared.geometry`): roll, pitch, yaw in degrees of "
               "R itself, R = Rz(yaw) Ry(pitch) Rx(roll) about the OpenCV camera axes, so a level camera's pan is the pitch "
               "slot (and, with level cameras, nominal roll and yaw are ~0 and get ~no noise). ADE = mean distance of camera "
               "1's transformed track to the truth, over all its samples; mean +- std over the draws.", ""]
        lv = ades[0]["levels"]
        head = ["sigma"] + [f"ADE, {sw['kind']} noise [m]" for sw in ades]
        rows = [[f"{100 * s:g} %"] + [f"{sw['ade_mean_m'][i]:.3f} +- {sw['ade_std_m'][i]:.3f}" for sw in ades] for i, s in enumerate(lv)]
        md += [_table(head, rows), ""]
        crow = []
        for sw in ades:
            for name, vals in sw["per_placement"].items():
                for i, s in enumerate(sw["levels"]):
                    crow.append([sw["kind"], name, s, vals[i][0], vals[i][1]])
            for i, s in enumerate(sw["levels"]):
                crow.append([sw["kind"], "all", s, sw["ade_mean_m"][i], sw["ade_std_m"][i]])
        _csv(out / "q3_ade.csv", ["kind", "placement", "sigma_rel", "ade_mean_m", "ade_std_m"], crow)
        md += ["Per placement (mean ADE per level) in `q3_ade.csv`.", "", "![ADE vs sigma](figures/q3_ade_vs_sigma.png)", "",
               f"Examples ({q.get('q3_example_placement')}), sigma = 2 % and 40 %:", "",
               "![rotation](figures/q3_examples_rotation.png)", "", "![translation](figures/q3_examples_translation.png)", ""]
    covs = q.get("q3_coverage", [])
    if covs:
        md += ["**Propagating the pose uncertainty.** The registry's uncertainty of a noisy pose is taken to be the injected "
               "noise (plus the recovered pose's own sigma). First order: J = d(ego ground position)/d(rpy, t) by "
               "central differences; a transformed state's covariance gets J S J^T; a forecast's step-k covariance gets "
               "J_k S J_k^T with J_k at that step's mean lifted back into camera 1's frame (a pose error moves the whole "
               "track rigidly and the forecaster, working in a canonical frame, moves its forecast with it). One forecast "
               f"instant per pedestrian (its first paired tick), {covs[0]['draws']} draws per level. Nominal coverage "
               f"{100 * NOMINAL_1SIGMA:.1f} % (1 sigma) and {100 * NOMINAL_2SIGMA:.1f} % (2 sigma).", ""]
        head = ["noise", "sigma", "forecast ADE", "FDE", "1s without", "1s with", "2s without", "2s with",
                "state 2s without", "state 2s with", "added std at step 12"]
        rows, crow = [], []
        for cv in covs:
            for i, s in enumerate(cv["levels"][: len(cv["ade_m"])]):
                vals = [cv["kind"], s, cv["ade_m"][i], cv["fde_m"][i], cv["cov1_without"][i], cv["cov1_with"][i],
                        cv["cov2_without"][i], cv["cov2_with"][i], cv["state_cov2_without"][i], cv["state_cov2_with"][i],
                        cv["added_std_final_m"][i]]
                crow.append(vals)
                rows.append([cv["kind"], f"{100 * s:g} %", _f(vals[2]), _f(vals[3]), *[_f(v, 3, True) for v in vals[4:10]],
                             _f(vals[10])])
        md += [_table(head, rows), "", "![coverage](figures/q3_coverage.png)", ""]
        _csv(out / "q3_coverage.csv", ["kind", "sigma_rel", "ade_m", "fde_m", "cov1_without", "cov1_with", "cov2_without",
                                        "cov2_with", "state_cov2_without", "state_cov2_with", "added_std_final_m"], crow)
    # Q4
    md += ["## Q4: occlusion scenarios", ""]
    q4 = r.get("q4", {})
    if q4:
        md += ["Intermittent: the ego does not see the pedestrian from T = 1 s to 3 s after it appears; partial: not before "
               "T = 1 s (occlusion windows of `coop simulate`); camera 1 sees it throughout. Both run through the real "
               "EgoPipeline on the AgentPipeline outputs, cooperative (ego + camera 1, recovered pose) and ego alone. "
               "'at T = 3.2 s': the forecast made 8 steps after the pedestrian appeared; 'all ticks': every forecast with a "
               "12-step truth. In 1/2 sigma: share of the forecast steps whose truth is inside the ellipse (final: step 12 "
               "only).", ""]
        head = ["scenario", "mode", "forecasts at T=3.2 s", "ADE", "FDE", "in 1s", "in 2s", "final in 1s", "final in 2s",
                "first forecast T s", "all ticks: n", "ADE (median)", "FDE", "in 2s"]
        rows, crow = [], []
        for name, res in q4.items():
            for mode in ("cooperative", "ego_alone"):
                m = res[mode]
                a, e = m["at_instant"], m["all_ticks"]
                vals = [name, mode, f"{m['forecast_at_instant']}/{m['pedestrians']}", a.get("ade_m"), a.get("fde_m"),
                        a.get("in_1sigma"), a.get("in_2sigma"), a.get("final_in_1sigma"), a.get("final_in_2sigma"),
                        m["first_forecast_T_s_mean"], e.get("n"), e.get("ade_m"), e.get("fde_m"), e.get("in_2sigma"),
                        e.get("ade_median_m")]
                crow.append(vals)
                rows.append([name, mode, vals[2], _f(vals[3]), _f(vals[4]), *[_f(v, 2, True) for v in vals[5:9]],
                             _f(vals[9], 1), str(vals[10] or 0), f"{_f(vals[11])} ({_f(vals[14])})", _f(vals[12]),
                             _f(vals[13], 2, True)])
        md += [_table(head, rows), ""]
        _csv(out / "q4_occlusion.csv", ["scenario", "mode", "forecasts_at_instant", "ade_m", "fde_m", "in_1sigma", "in_2sigma",
                                         "final_in_1sigma", "final_in_2sigma", "first_forecast_T_s", "all_n", "all_ade_m",
                                         "all_fde_m", "all_in_2sigma", "all_ade_median_m"], crow)
        for name in q4:
            md.append(f"![{name}](figures/q4_{name}.png)")
        md.append("")
    # Q5
    md += ["## Q5: the value of cooperation", ""]
    lays = r.get("q5", {}).get("layouts", [])
    if lays:
        md += ["Crowd slices of the held-out ETH/UCY test scenes in occlusion layouts (walls hide parts of the ego's view). "
               "Each (tick, pedestrian) is classed by the truth: seen by the ego; hidden from it (any reason); hidden while "
               "inside its field of view and range (occluded); hidden but seen by another camera; hidden while another camera "
               "has tracked it on each of the last 8 ticks (the most a forecaster needing 8 observed steps can cover). "
               "'with forecast': share of "
               "those the mode forecasts (the ego alone forecasts a lost pedestrian from its stale samples for up to 2 s). "
               "ADE/FDE and 2-sigma coverage over forecasts with a 12-step truth; 'now': error of the forecast's estimate of "
               "the current position. Paired: both modes on the same (tick, pedestrian).", ""]
        head = ["layout", "mode", "cameras used", "peds", "hidden samples", "hidden: with forecast",
                "hidden, seen by other: with forecast", "hidden, tracked 3.2 s by other: with forecast",
                "occluded in view: with forecast", "hidden: ADE (median)", "hidden: FDE",
                "hidden: now err", "hidden: in 2s", "seen: with forecast", "seen: ADE (median)", "seen: in 2s"]
        rows, crow = [], []
        for lay in lays:
            used = {"ego_alone": lay["ego"], "cooperative": ", ".join([lay["ego"]] + [p["camera"] for p in lay["poses"]
                                                                                      if p["status"] == "ok"])}
            for mode in ("ego_alone", "cooperative"):
                m = lay[mode]
                h, hs, ht = m["hidden_from_ego"], m["hidden_seen_by_other"], m["hidden_tracked_by_other"]
                oc, se = m["occluded_in_ego_view"], m["ego_sees"]
                vals = [lay["name"], mode, used[mode], lay["pedestrians_seen"], h["samples"], h["share_with_forecast"],
                        hs["share_with_forecast"], ht["share_with_forecast"], oc["share_with_forecast"], h.get("ade_m"),
                        h.get("fde_m"), h.get("now_error_m"), h.get("cov2"), se["share_with_forecast"], se.get("ade_m"),
                        se.get("cov2"), h.get("ade_median_m"), se.get("ade_median_m")]
                crow.append(vals)
                rows.append([lay["name"], mode, vals[2], str(vals[3]), str(vals[4]), *[_f(v, 2, True) for v in vals[5:9]],
                             f"{_f(vals[9])} ({_f(vals[16])})", _f(vals[10]), _f(vals[11]), _f(vals[12], 2, True),
                             _f(vals[13], 2, True), f"{_f(vals[14])} ({_f(vals[17])})", _f(vals[15], 2, True)])
        md += [_table(head, rows), ""]
        _csv(out / "q5_cooperation.csv", ["layout", "mode", "cameras", "pedestrians", "hidden_samples", "hidden_share_forecast",
                                          "hidden_seen_by_other_share_forecast", "hidden_tracked_by_other_share_forecast",
                                          "occluded_in_view_share_forecast",
                                          "hidden_ade_m", "hidden_fde_m", "hidden_now_error_m", "hidden_cov2",
                                          "seen_share_forecast", "seen_ade_m", "seen_cov2", "hidden_ade_median_m",
                                          "seen_ade_median_m"], crow)
        prow = []
        for lay in lays:
            for cl, v in lay["paired"].items():
                prow.append([lay["name"], cl, str(v["n"]), _f(v["ade_alone_m"]), _f(v["ade_coop_m"]),
                             _f(v.get("ade_alone_median_m")), _f(v.get("ade_coop_median_m"))])
        md += ["Paired ADE [m] on the (tick, pedestrian) both modes forecast (mean, and median: a few identity switches "
               "in crowds give velocity spikes and forecasts metres off, which dominate a mean):", "",
               _table(["layout", "class", "n", "ego alone", "cooperative", "median: ego alone", "median: cooperative"], prow),
               ""]
        pose_rows = [[lay["name"], p["camera"], f"{p['status']} {p['reason']}".strip(), _f(p.get("rotation_error_deg")),
                      _f(p.get("translation_error_m"), 3)] for lay in lays for p in lay["poses"]]
        md += ["Recovered poses of the layouts' cameras:", "",
               _table(["layout", "camera", "pose", "rot. err deg", "trans. err m"], pose_rows), "",
               "![share](figures/q5_share_hidden_with_forecast.png)", "", "![ade](figures/q5_ade.png)", ""]
    if "tracks_pose" in r:
        md += tracks_pose_section(out, r["tracks_pose"])
    # comparison and runtime
    md += ["## Against the paper", "",
           "The paper reports transformed tracks within 1 m of the ego's own view and an ADE of about 0.23 m up to sigma = 5 % "
           "pose noise (one camera pair, relative yaw ~19 deg). See the summary for this run's figures; the placements here "
           "span 5-40 deg, the noise is relative to each placement's own angles, so the larger rotations get more absolute "
           "noise at the same sigma.", ""]
    rt = r.get("runtime", {})
    md += ["## Runtime", "", ", ".join(f"{k} {v:.1f}" for k, v in rt.items()) + " (seconds).", ""]
    (out / "report.md").write_text("\n".join(md))
    return "\n".join(summary)
