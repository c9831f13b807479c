"""Pose from pedestrians: two depth cameras with wide baselines (90 and 180 degrees apart) and an ETH/UCY crowd.

Each world is recorded by `coop simulate` (the agent pipeline: simulated RGB-D detector with the depth noise
model, Kalman tracker, 0.4 s grid) and read back; `ego.pose.from_tracks.PoseMonitor` then runs over the two
cameras' recorded TrackBatches tick by tick, as the live ego does. Camera B (cam1) may be turned (yaw, in
place) mid-run by the simulator (the scenario's `cameras[].turn`): its detections follow the new pose, so its
field of view changes and its tracker loses the tracks whose detections jump past its gate, as a real bumped
camera's would; each turn is its own recording. The true relative pose is `shared.scenario.relative_pose` of
the scenario's cameras (of B as turned from the first tick at or after the turn time on; tick k is at k * 0.4 s
of scenario time).

World frame as in `shared.scenario` (X, Y ground, Z up, yaw counter-clockwise from +X). The ego (camera A,
cam2) is at the origin looking along +X at the shared area centred `DISTANCE_M` ahead; camera B is
`DISTANCE_M` from that centre on the far side (180 degrees) or on the right (90 degrees), looking at it.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ego.config import PoseFromTracksConfig
from ego.experiments import layouts
from ego.experiments.sim_recording import SimRun
from ego.pose.chi2 import chi2_quantile
from ego.pose.from_tracks import PoseMonitor, TrackPose, TrackPoseConfig, TrackSnapshot, log_so3
from ego.track_pose import snapshot_of
from shared.geometry import rotation_angle_deg
from shared.scenario import Scenario, Turn, relative_pose
from shared.wire import TrackBatch

DISTANCE_M = 6.5  # camera to the centre of the shared area
WORLDS = {"opposite": 180.0, "corner": 90.0}  # name -> angle between the optical axes, degrees
CROWD_SCENE = "zara2"  # ETH/UCY held-out slice: a few to ~20 people at once
TICK_S = 0.4


def world(name: str, angle_deg: float, eth_ucy: Path, duration_s: float, turn: Turn | None = None
          ) -> tuple[Scenario, int]:
    """The scenario of one world (no walls), camera B turned by `turn` if given, and how many pedestrians its
    crowd window has."""
    centre = (DISTANCE_M, 0.0)
    a = math.radians(180.0 - angle_deg)  # B's position seen from the centre
    bx, by = centre[0] + DISTANCE_M * math.cos(a), centre[1] + DISTANCE_M * math.sin(a)
    cams = [layouts.camera("cam2", 0.0, 0.0, 0.0),
            dataclasses.replace(layouts.camera("cam1", bx, by, math.degrees(math.atan2(centre[1] - by, centre[0] - bx))),
                                turn=turn)]
    src, n = layouts.crowd_source(eth_ucy, CROWD_SCENE, duration_s, centre, 0.0)
    return Scenario(site=name, cameras=cams, walls=[], boxes=[], eth_ucy=src), n


def snapshot(batch: TrackBatch | None) -> TrackSnapshot:
    """A recorded TrackBatch as the live ego gives it to its monitors (`ego.track_pose.snapshot_of`: the visible
    tracks, the config's default covariance where a track has none)."""
    if batch is None:
        return TrackSnapshot.empty()
    return snapshot_of(batch, PoseFromTracksConfig().default_std_m)


@dataclass
class Trace:
    """Per tick of one monitor run: scenario time (s), state, accepted pose errors and sigmas."""

    t_s: list[float]
    state: list[str]
    rot_err_deg: list[float]
    trans_err_m: list[float]
    rot_sigma_deg: list[float]
    trans_sigma_m: list[float]
    nees: list[float]
    reference_agrees: list[bool | None]


def _errors(pose: TrackPose | None, R: np.ndarray, t: np.ndarray) -> tuple[float, float, float]:
    if pose is None or pose.R is None or pose.t is None or pose.covariance is None:
        return math.nan, math.nan, math.nan
    e = np.concatenate([log_so3(pose.R @ R.T), pose.t - t])
    idx = [2, 3, 4] if pose.planar else list(range(6))
    try:
        nees = float(e[idx] @ np.linalg.solve(pose.covariance[np.ix_(idx, idx)], e[idx]))
    except np.linalg.LinAlgError:
        nees = math.nan
    return rotation_angle_deg(pose.R, R), float(np.linalg.norm(pose.t - t)), nees


def run_monitor(run: SimRun, scenario: Scenario, ego: str, other: str, config: TrackPoseConfig | None = None
                ) -> dict[str, Any]:
    """PoseMonitor over the recording of `scenario`, whose camera `other` may turn (its `turn`). The true pose
    before the turn is given as the `reference` (an ORB pose computed before the camera was bumped)."""
    A, B = run.camera(ego), run.camera(other)
    cam_a, cam_b = scenario.camera(ego), scenario.camera(other)
    turn = cam_b.turn
    turn_deg, turn_at_s = (turn.yaw_deg, turn.at_s) if turn is not None else (0.0, 0.0)
    R0, t0 = relative_pose(cam_a, cam_b)
    R1, t1 = relative_pose(cam_a, cam_b.at(turn_at_s)) if turn is not None else (R0, t0)
    ticks = sorted(set(A.batches) | set(B.batches))
    first = ticks[0]
    # scenario time of tick k: k * TICK_S (the simulator's grid starts at 0)
    turn_tick = math.ceil(turn_at_s / TICK_S - 1e-9) if turn is not None else None
    mon = PoseMonitor(config)
    tr = Trace([], [], [], [], [], [], [], [])
    est_ms: list[float] = []
    step_ms: list[float] = []
    tracks_a, tracks_b = [], []
    events: dict[str, float | None] = {"first_accept_s": None, "noticed_s": None, "reaccepted_s": None,
                                       "reference_flagged_s": None}
    false_alarms = 0
    first_pose: tuple[float, float, float, TrackPose] | None = None
    reaccept_pose: tuple[float, float, float, TrackPose] | None = None
    for k in ticks:
        a, b = snapshot(A.batches.get(k)), snapshot(B.batches.get(k))
        after = turn_tick is not None and k >= turn_tick
        R, t = (R1, t1) if after else (R0, t0)
        tracks_a.append(len(a.ids))
        tracks_b.append(len(b.ids))
        n_est = mon.estimates
        c0 = time.perf_counter()
        st = mon.step(k, a, b, reference=(R0, t0))
        dt = 1000 * (time.perf_counter() - c0)
        (est_ms if mon.estimates != n_est else step_ms).append(dt)
        ts = k * TICK_S  # scenario time
        re, te, nees = _errors(st.pose, R, t)
        tr.t_s.append(ts)
        tr.state.append(st.state)
        tr.rot_err_deg.append(re)
        tr.trans_err_m.append(te)
        tr.rot_sigma_deg.append(st.pose.rotation_sigma_deg if st.pose else math.nan)
        tr.trans_sigma_m.append(st.pose.translation_sigma_m if st.pose else math.nan)
        tr.nees.append(nees)
        tr.reference_agrees.append(st.reference_agrees)
        if st.accepted_now and st.pose is not None and events["first_accept_s"] is None:
            events["first_accept_s"], first_pose = ts, (re, te, nees, st.pose)
        if st.state == "changed" and (turn_tick is None or k < turn_tick):
            if len(tr.state) < 2 or tr.state[-2] != "changed":
                false_alarms += 1
        if after and st.state == "changed" and events["noticed_s"] is None:
            events["noticed_s"] = ts
        if after and events["noticed_s"] is not None and st.accepted_now and st.pose is not None \
                and events["reaccepted_s"] is None:
            events["reaccepted_s"], reaccept_pose = ts, (re, te, nees, st.pose)
        if after and st.reference_agrees is False and events["reference_flagged_s"] is None:
            events["reference_flagged_s"] = ts
    if turn_tick is not None:  # B's track ids in view just before the turn that are still in view 2 s after it
        def b_ids(k: int) -> set[int]:
            batch = B.batches.get(k)
            return {tr.id for tr in batch.tracks if tr.visible} if batch is not None else set()
        held = b_ids(turn_tick - 1)
        kept_b = len(held & b_ids(turn_tick + round(2.0 / TICK_S)))
    pre = [i for i in range(len(tr.t_s)) if tr.state[i] == "ok" and (turn_tick is None or ticks[i] < turn_tick)]
    ok_nees = [tr.nees[i] for i in pre if math.isfinite(tr.nees[i])]
    ref_pre = [bool(tr.reference_agrees[i]) for i in pre if tr.reference_agrees[i] is not None]
    last_pre = pre[-1] if pre else None
    out: dict[str, Any] = {
        "turn_deg": turn_deg, "turn_at_s": turn_at_s if turn_deg else None, "duration_s": tr.t_s[-1],
        "first_tick_s": first * TICK_S,
        "tracks_per_tick_a": float(np.mean(tracks_a)), "tracks_per_tick_b": float(np.mean(tracks_b)),
        "max_tracks_a": int(max(tracks_a)), "max_tracks_b": int(max(tracks_b)),
        **events, "false_alarms_before_turn": false_alarms,
        "b_tracks_at_turn": len(held) if turn_tick is not None else None,
        "b_tracks_kept_2s_after_turn": kept_b if turn_tick is not None else None,
        "ok_ticks_before_turn": len(pre),
        "mean_nees_ok_ticks": float(np.mean(ok_nees)) if ok_nees else None,
        "nees_within_99": float(np.mean(np.array(ok_nees) <= chi2_quantile(0.99, 6))) if ok_nees else None,
        "reference_agrees_share_before_turn": float(np.mean(ref_pre)) if ref_pre else None,
        "estimate_ms_median": float(np.median(est_ms)) if est_ms else None,
        "estimate_ms_max": float(np.max(est_ms)) if est_ms else None, "estimates": len(est_ms),
        "step_ms_median": float(np.median(step_ms)) if step_ms else None,
        "step_ms_max": float(np.max(step_ms)) if step_ms else None,
    }
    for key, val in (("first", first_pose), ("reaccepted", reaccept_pose)):
        if val is not None:
            re, te, nees, pose = val
            out[f"{key}_rotation_error_deg"], out[f"{key}_translation_error_m"], out[f"{key}_nees"] = re, te, nees
            out[f"{key}_rotation_sigma_deg"], out[f"{key}_translation_sigma_m"] = pose.rotation_sigma_deg, pose.translation_sigma_m
            out[f"{key}_associations"], out[f"{key}_points"] = pose.associations, pose.points
    if last_pre is not None:
        out.update(pre_turn_rotation_error_deg=tr.rot_err_deg[last_pre], pre_turn_translation_error_m=tr.trans_err_m[last_pre],
                   pre_turn_rotation_sigma_deg=tr.rot_sigma_deg[last_pre], pre_turn_translation_sigma_m=tr.trans_sigma_m[last_pre])
    if events["noticed_s"] is not None and turn_deg:
        out["time_to_notice_s"] = events["noticed_s"] - turn_at_s
    if events["reaccepted_s"] is not None and turn_deg:
        out["time_to_reaccept_s"] = events["reaccepted_s"] - turn_at_s
    out["trace"] = {"t_s": tr.t_s, "state": tr.state, "rot_err_deg": tr.rot_err_deg, "trans_err_m": tr.trans_err_m,
                    "rot_sigma_deg": tr.rot_sigma_deg, "trans_sigma_m": tr.trans_sigma_m}
    return out


def evaluate(runs: dict[str, list[tuple[SimRun, Scenario]]], pedestrians: dict[str, int],
             turns_at_s: tuple[float, ...], figure: Path | None, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Every world's recordings (world -> (recording, its scenario), B steady or turned); the figure (the steady
    run and each turn at the first of `turns_at_s`) if a path is given."""
    out: dict[str, Any] = {"worlds": [], "turns_at_s": list(turns_at_s), "config": dataclasses.asdict(TrackPoseConfig())}
    for name, recorded in runs.items():
        R0, t0 = relative_pose(recorded[0][1].camera("cam2"), recorded[0][1].camera("cam1"))
        rows = []
        for run, sc in recorded:
            res = run_monitor(run, sc, "cam2", "cam1")
            rows.append(res)
            log(f"tracks-pose {name} turn {res['turn_deg']:g} deg at {res['turn_at_s'] or 0:g} s: first pose at "
                f"{_s(res['first_accept_s'])} s (rot err {res.get('first_rotation_error_deg', math.nan):.2f} deg, sigma "
                f"{res.get('first_rotation_sigma_deg', math.nan):.2f}), noticed {_s(res.get('time_to_notice_s'))} s, "
                f"re-accepted {_s(res.get('time_to_reaccept_s'))} s after the turn (rot err "
                f"{res.get('reaccepted_rotation_error_deg', math.nan):.2f} deg, sigma "
                f"{res.get('reaccepted_rotation_sigma_deg', math.nan):.2f}), false alarms {res['false_alarms_before_turn']}, "
                f"mean NEES {res['mean_nees_ok_ticks'] or math.nan:.1f}, estimate {res['estimate_ms_median'] or math.nan:.1f} ms median")
        out["worlds"].append({"name": name, "angle_deg": WORLDS.get(name), "pedestrians_in_window": pedestrians.get(name),
                              "true_rotation_deg": rotation_angle_deg(np.eye(3), R0),
                              "true_baseline_m": float(np.linalg.norm(t0)), "runs": rows})
    if figure is not None:
        from ego.experiments import figures as fig

        shown = [{**w, "runs": [r for r in w["runs"] if not r["turn_deg"] or r["turn_at_s"] == turns_at_s[0]]}
                 for w in out["worlds"]]
        fig.tracks_pose_figure(figure, shown)
    for w in out["worlds"]:  # the per-tick traces only where the figure shows them
        for r in w["runs"]:
            if r["turn_deg"] and r["turn_at_s"] != turns_at_s[0]:
                r.pop("trace", None)
    return out


def _s(x: float | None) -> str:
    return "-" if x is None else f"{x:.1f}"
