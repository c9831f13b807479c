"""Faults with real processes on 127.0.0.1: agents killed, frozen and restarted, the ego killed while recording
and restarted, a router restarted under its clients, duplicated/reordered/late/future batches, skewed clocks,
and the daemons' sd_notify over a real datagram socket.

The bounds printed here (time to notice, time to resume) are measured on this machine and stated in
deploy/README.md; the assertions hold them to about twice that, since the tests share the machine.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import zenoh

from shared import keys
from shared.bus import free_loopback_port, open_session, reliable_publisher
from shared.config import BusConfig
from shared.paths import PROJECT_ROOT
from shared.recording import read_records
from shared.timegrid import STEP_S, Clock, tick_of, time_of
from shared.wire import ForecastBatch, Header, Health, PoseEstimate, Track, TrackBatch, decode, encode
from tests.daemons import (
    ROOT,
    Site,
    health_when,
    notifications_until,
    query_health,
    spawn_notified,
    wait_until,
)

pytestmark = pytest.mark.slow
LEASE_S = 2.0
SPEED = 2.0  # the fault site's simulated clock: a tick is 0.2 s of wall time
MAX_AGE_WALL_S = 2.0 / SPEED  # fusion.max_age_s (2 s) on that clock
LATE_FORECASTS = 6  # forecast batches looked at after the killed agent's tracks should be gone


class Observer:
    """A session beside the daemons: keeps every forecast and track batch it hears, asks for health."""

    def __init__(self, bus: BusConfig, site: str = "demo", agents: tuple[str, ...] = ("cam1", "cam2")) -> None:
        """A session of `bus` (if it listens, agents can dial it too, so it hears them from their start),
        subscribed to the ego's forecasts and to the tracks of `agents`."""
        self.session = open_session(bus)
        self.site = site
        self.lock = threading.Lock()
        self.forecasts: list[tuple[float, ForecastBatch]] = []
        self.tracks: list[tuple[float, TrackBatch]] = []
        self.session.declare_subscriber(keys.forecasts(site, "ego1"), self._on_forecast)
        for a in agents:
            self.session.declare_subscriber(keys.tracks(site, a), self._on_tracks)

    def _on_forecast(self, sample: zenoh.Sample) -> None:
        fb = decode(sample.payload.to_bytes(), ForecastBatch)
        with self.lock:
            self.forecasts.append((time.monotonic(), fb))

    def _on_tracks(self, sample: zenoh.Sample) -> None:
        b = decode(sample.payload.to_bytes(), TrackBatch)
        with self.lock:
            self.tracks.append((time.monotonic(), b))

    def health(self) -> Health | None:
        return query_health(self.session, self.site)

    def wait_health(self, pred: Callable[[Health], bool], timeout: float, period: float = 0.05) -> float:
        """Seconds until the ego's health satisfies `pred` (polled every `period`); fails after `timeout`."""
        t0 = time.monotonic()
        last = None
        while time.monotonic() - t0 < timeout:
            h = self.health()
            if h is not None:
                last = h
                if pred(h):
                    return time.monotonic() - t0
            time.sleep(period)
        raise AssertionError(f"health never satisfied the condition in {timeout} s; last: {last}")

    def health_when(self, pred: Callable[[Health], bool], timeout: float) -> Health | None:
        """The first health that satisfies `pred`, or the last one heard after `timeout` s."""
        return health_when(self.session, pred, timeout, self.site)

    def forecasts_between(self, t0: float, t1: float) -> list[ForecastBatch]:
        with self.lock:
            return [fb for t, fb in self.forecasts if t0 <= t < t1]

    def forecasts_after(self, t0: float, count: int, timeout: float) -> list[ForecastBatch]:
        """The forecasts heard since `t0` once there are `count` of them, or those heard by `timeout` s."""
        deadline = time.monotonic() + timeout
        while len(got := self.forecasts_between(t0, math.inf)) < count and time.monotonic() < deadline:
            time.sleep(0.05)
        return got

    def close(self) -> None:
        self.session.close()


def accepted(h: Health) -> int:
    return h.counters.get("tracks_accepted", 0)


def fresh(h: Health, agent: str, within_s: float = 0.5) -> bool:
    return h.staleness_s.get(agent, 1e9) < within_s and agent not in stale_list(h)


def stale_list(h: Health) -> list[str]:
    for part in h.status.split("; "):
        if part.startswith("stale: "):
            return part[len("stale: "):].split(",")
    return []


@dataclass
class FaultRun:
    site: Site
    figures: dict[str, float] = field(default_factory=dict)
    forecasts_after_kill: list[ForecastBatch] = field(default_factory=list)
    forecasts_late_after_kill: list[ForecastBatch] = field(default_factory=list)
    health_after_return: Health | None = None
    sent_before_ego_kill: list[tuple[float, TrackBatch]] = field(default_factory=list)
    heard_by_kill: list[tuple[float, TrackBatch]] = field(default_factory=list)  # until 0.5 s after the kill
    forecasts_before_ego_kill: list[tuple[float, ForecastBatch]] = field(default_factory=list)
    ego_kill_at: float = 0.0
    cam1_down: tuple[float, float] = (0.0, 0.0)  # from cam1's SIGKILL to the start of its new process
    cam1_continued: tuple[float, float] = (0.0, 0.0)  # from cam1's SIGCONT to the ego hearing it fresh again
    first_recording: Path | None = None
    restarted_health: Health | None = None
    restarted_poses: list[PoseEstimate] = field(default_factory=list)


free_port = free_loopback_port


@pytest.fixture(scope="module")
def fault_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FaultRun]:
    """One site (ego with pose recovery, cam1, cam2; clock x2) taken through every process fault in turn."""
    site = Site(free_port(), tmp_path_factory.mktemp("faults"), speed=SPEED)
    run = FaultRun(site)
    ego_args = ("--forecaster", "constant_velocity")
    site.start_ego(*ego_args)
    # the agents dial the observer as well: it hears every batch they send, whatever happens to the ego
    obs_endpoint = f"tcp/127.0.0.1:{free_port()}"
    obs = Observer(BusConfig(connect=[site.endpoint], listen=[obs_endpoint]))
    agent_args = ("--connect", site.endpoint, "--connect", obs_endpoint)
    for cam in ("cam1", "cam2"):
        site.start_agent(cam, *agent_args, wait=False)
    for cam in ("cam1", "cam2"):
        site.wait_ready(cam)
    fig = run.figures
    try:
        fig["pose_recovered_s"] = obs.wait_health(lambda h: h.counters.get("pose_accepted_cam1", 0) > 0, 60.0)
        obs.wait_health(lambda h: fresh(h, "cam1") and fresh(h, "cam2"), 10.0)

        # --- an agent killed with SIGKILL, then started again ---
        time.sleep(1.0)
        base = accepted(obs.health())  # type: ignore[arg-type]
        site.procs["cam1"].kill()
        t_kill = time.monotonic()
        fig["kill_stale_s"] = obs.wait_health(lambda h: "cam1" in stale_list(h), 5.0, 0.02)
        # the forecasts of 6 ticks after max_age_s has run out for cam1's tracks (and all those before)
        late = t_kill + MAX_AGE_WALL_S + 3 * STEP_S / SPEED
        run.forecasts_late_after_kill = obs.forecasts_after(late, LATE_FORECASTS, 20.0)
        run.forecasts_after_kill = obs.forecasts_between(t_kill + 2 * STEP_S / SPEED, math.inf)
        t_start = time.monotonic()
        site.start_agent("cam1", *agent_args)  # returns once it is READY (its first frame went through)
        fig["agent_start_s"] = time.monotonic() - t_start
        run.cam1_down = (t_kill, t_start)
        fig["kill_resume_s"] = obs.wait_health(lambda h: fresh(h, "cam1") and accepted(h) > base, 30.0, 0.02)
        run.health_after_return = obs.health_when(lambda h: fresh(h, "cam1") and h.counters.get(
            "agent_restarted_cam1", 0) >= 1 and h.counters.get("agent_lost_cam1", 0) >= 1, 10.0)

        # --- an agent frozen (SIGSTOP: the link stays up, nothing moves), then continued ---
        os.kill(site.procs["cam1"].pid, signal.SIGSTOP)
        lost_before = obs.health().counters.get("agent_lost_cam1", 0)  # type: ignore[union-attr]
        t_stop = time.monotonic()
        fig["freeze_stale_s"] = obs.wait_health(lambda h: "cam1" in stale_list(h), 5.0, 0.02)
        obs.wait_health(lambda h: h.counters.get("agent_lost_cam1", 0) > lost_before, 3 * LEASE_S, 0.02)
        fig["freeze_lease_s"] = time.monotonic() - t_stop
        time.sleep(0.5)
        os.kill(site.procs["cam1"].pid, signal.SIGCONT)
        t_cont = time.monotonic()
        fig["continue_resume_s"] = obs.wait_health(lambda h: fresh(h, "cam1", 0.3), 20.0, 0.02)
        run.cam1_continued = (t_cont, time.monotonic())

        # --- the ego killed with SIGKILL while recording, then started again on the same state ---
        time.sleep(1.5)
        site.procs["ego"].kill()
        run.ego_kill_at = time.monotonic()
        site.procs["ego"].wait(10)
        with obs.lock:
            run.sent_before_ego_kill = [(t, b) for t, b in obs.tracks if t < run.ego_kill_at]
            run.forecasts_before_ego_kill = [(t, f) for t, f in obs.forecasts if t < run.ego_kill_at]
        (run.first_recording,) = site.recordings()
        time.sleep(0.5)
        with obs.lock:
            run.heard_by_kill = [(t, b) for t, b in obs.tracks if t < run.ego_kill_at + 0.5]
        t_start = time.monotonic()
        site.start_ego(*ego_args)
        fig["ego_start_s"] = time.monotonic() - t_start
        fig["ego_restart_resume_s"] = obs.wait_health(
            lambda h: fresh(h, "cam1") and fresh(h, "cam2") and h.counters.get("ticks", 0) > 0, 30.0, 0.02)
        time.sleep(2.0)
        run.restarted_health = obs.health()
        # one reply per camera on the same key: without NONE, Zenoh's consolidation keeps only the last
        for r in obs.session.get(keys.poses("demo", "ego1"), timeout=2.0,
                                 consolidation=zenoh.ConsolidationMode.NONE):
            if r.ok is not None:
                run.restarted_poses.append(decode(r.ok.payload.to_bytes(), PoseEstimate))
        print("\nfault figures (s): " + ", ".join(f"{k} {v:.2f}" for k, v in fig.items()))
        yield run
    finally:
        obs.close()
        codes = site.stop()
        assert codes.get("ego") == 0, site.log("ego")[-3000:]


def test_killed_agent_is_stale_within_the_lease(fault_run: FaultRun) -> None:
    # SIGKILL closes the agent's socket: its liveliness token goes at once, well inside the lease
    assert fault_run.figures["kill_stale_s"] < LEASE_S


def test_killed_agents_tracks_age_then_disappear(fault_run: FaultRun) -> None:
    """After the kill nothing from cam1 is presented as fresh: a forecast still holding cam1 carries the age
    of its last observation, and after fusion.max_age_s none is left."""
    seen = [f for fb in fault_run.forecasts_after_kill for f in fb.forecasts if "cam1" in f.sources]
    assert all(f.age_s > 0 for f in seen), [(f.gid, f.age_s) for f in seen if f.age_s == 0]
    assert all(f.age_s <= 2.0 + 1e-6 for f in seen)
    assert not [f for fb in fault_run.forecasts_late_after_kill for f in fb.forecasts if "cam1" in f.sources]
    assert len(fault_run.forecasts_late_after_kill) >= LATE_FORECASTS  # the ego kept forecasting meanwhile


def test_killed_agent_resumes_when_it_returns(fault_run: FaultRun) -> None:
    h = fault_run.health_after_return
    assert h is not None and fresh(h, "cam1")
    assert h.counters.get("agent_restarted_cam1", 0) >= 1  # its seq started again from 0: old ids dropped
    assert h.counters.get("agent_lost_cam1", 0) >= 1
    assert fault_run.figures["kill_resume_s"] < 3.0  # from the agent's READY to its batches taken


def test_frozen_agent_is_stale_then_dropped_within_the_lease_and_resumes(fault_run: FaultRun) -> None:
    fig = fault_run.figures
    assert fig["freeze_stale_s"] < 1.0  # silent for 3 ticks (0.6 s here) before the lease even runs out
    assert fig["freeze_lease_s"] < 2 * LEASE_S  # its liveliness token is withdrawn after one lease
    assert fig["continue_resume_s"] < 5.0  # the agent dials again by itself


def test_ego_killed_while_recording_keeps_everything_up_to_the_last_flush(fault_run: FaultRun) -> None:
    path = fault_run.first_recording
    assert path is not None
    with pytest.raises(Exception):  # noqa: B017 - the file was never finished: a strict reader fails
        list(read_records(path))
    recs = list(read_records(path, recover=True))
    recovered = {(b.header.sender, b.header.tick, b.header.seq) for b in
                 (decode(r.data, TrackBatch) for r in recs if r.topic.endswith("/tracks"))}
    # The freeze outlasted the lease, so cam1's links to the ego and to the observer both closed; after SIGCONT
    # they come back at different times, and what cam1 sent while only the observer's was up never reached the
    # ego (a run here saw three such batches "lost", heard 2.3-2.6 s before the kill; CI at 843f3e3 one, 1.57 s
    # before it). From the ego's hearing cam1 fresh again on, every batch the observer hears reaches it too.
    cont, heard_again = fault_run.cam1_continued
    sent = [(t, b) for t, b in fault_run.sent_before_ego_kill
            if not (b.header.sender == "cam1" and cont <= t < heard_again)]
    sent_ids = {(b.header.sender, b.header.tick, b.header.seq): t for t, b in sent}
    # What the ego recorded just before it died, the observer may hear a little after the kill (each has its
    # own delivery): every recovered batch must be one the observer heard by 0.5 s after the kill.
    heard = {(b.header.sender, b.header.tick, b.header.seq) for t, b in fault_run.heard_by_kill}
    # The restarted cam1 dials the ego and the observer at once: its first batches can reach the ego before
    # its link to the observer is up, and while that link settles the observer can miss one it then hears
    # the next of. A recovered batch of cam1's new process that the observer did not hear is such a batch,
    # not an invented one, when it lies between the kill and a batch of the new process the observer heard,
    # in both its tick and its seq, and its tick and seq are the new process's (it counts its seq from 0, one
    # batch a tick).
    kill, start = fault_run.cam1_down
    before = max(b.header.tick for t, b in sent if b.header.sender == "cam1" and t < kill)
    new_process = [(b.header.tick, b.header.seq) for t, b in fault_run.heard_by_kill
                   if b.header.sender == "cam1" and t >= start]
    offsets = {tick - seq for tick, seq in new_process}  # tick of its seq 0 (more than one if it skipped a tick)
    unheard = {k for k in recovered - heard if k[0] == "cam1" and k[1] > before and k[1] - k[2] in offsets
               and any(k[1] < tick and k[2] < seq for tick, seq in new_process)}
    assert recovered - unheard <= heard, sorted(recovered - unheard - heard)
    flush_s = 1.0  # recording.flush_s
    margin = 0.5  # the subscriber and the ego hear a batch at slightly different times
    lost = {k: t for k, t in sent_ids.items() if k not in recovered}
    ages = sorted(fault_run.ego_kill_at - t for t in lost.values())
    assert all(age < flush_s + margin for age in ages), (
        f"{len(ages)} lost, the oldest {ages[-3:]} s before the kill; cam1 down {kill - fault_run.ego_kill_at:.2f} .. "
        f"{start - fault_run.ego_kill_at:.2f} s; lost {sorted((k, round(t - fault_run.ego_kill_at, 2)) for k, t in lost.items())}")
    n_fc = sum(1 for r in recs if r.topic.endswith("/forecasts"))
    gap = time.time() - (time.monotonic() - fault_run.ego_kill_at) - max(r.log_time_ns for r in recs) * 1e-9
    print(f"\nego SIGKILL: {len(recovered & sent_ids.keys())} of {len(sent_ids)} track batches sent before the kill recovered "
          f"({len(lost)} lost, all within {flush_s + margin:.1f} s of the kill; {len(unheard)} more of the "
          f"restarted cam1 before the observer heard it); {n_fc} of "
          f"{len(fault_run.forecasts_before_ego_kill)} forecast batches; {len(recs)} messages in all; the last "
          f"recovered one was logged {gap:.2f} s before the kill (recording.flush_s {flush_s} s)")
    assert len(recovered & sent_ids.keys()) >= len(sent_ids) - 2 * SPEED * flush_s / STEP_S * 2  # at most 2 agents x 2 flushes


def test_restarted_ego_takes_poses_from_its_state_file_without_asking(fault_run: FaultRun) -> None:
    h = fault_run.restarted_health
    assert h is not None
    assert not [k for k in h.counters if k.startswith(("pose_accepted", "pose_refused"))], h.counters
    assert not [k for k in h.counters if k.startswith("no_pose")], h.counters  # cam1's tracks were placed
    cam1 = [p for p in fault_run.restarted_poses if p.camera == "cam1"]
    assert cam1 and cam1[0].source == "stored"
    assert fault_run.figures["ego_restart_resume_s"] < 5.0  # from the ego's READY: the agents dial again


# --- duplicated, reordered, late, future batches and skewed clocks (speed 1: real seconds) ---
ORDER_EGO = """
site: demo
camera: cam2
agents: [cam1, cam2, cam3]
poses: {cam1: {t: [3.0, 0.0, 0.0]}, cam3: {t: [-3.0, 0.0, 0.0]}}
pose_recovery: {enabled: false}
# the shipped LSTM with a budget it cannot meet: the ego must say in its health that it degrades
forecaster: {kind: lstm, n_samples: 50, threads: 1}
budget: {tick_budget_ms: 1.0, min_samples: 4, min_tracks: 1}
# the slow agent's batches come 202 ms after their tick: the default 250 ms would leave them 48 ms to arrive
# on a loaded machine, this leaves 300
max_wait_s: 0.5
"""
SKEW = {"cam1": -0.2, "cam2": 0.0, "cam3": +0.2}  # each fake agent's clock minus the true time


def batch(agent: str, seq: int, tick: int, skew: float) -> bytes:
    t = time_of(tick)
    p = np.array([0.5 * np.sin(t), 0.0, 4.0 + 0.1 * (t % 10)])
    return encode(TrackBatch(Header(agent, seq, tick, time.time() + skew), [Track(1, p, np.zeros(3), None, True)]))


def test_duplicates_reorders_late_future_and_skewed_clocks_are_handled_and_counted(tmp_path: Path) -> None:
    """Three fake agents on real sessions: cam1's clock 200 ms slow, cam3's 200 ms fast, cam2 on time and
    misbehaving once of each kind. Every regular batch is used in a forecast; each fault is counted once.
    (The ego's tick budget is set too small for its LSTM: it degrades, and says so in its health. Its
    max_wait_s is 0.5 s: see ORDER_EGO.)"""
    cfg = tmp_path / "ego.yaml"
    cfg.write_text(ORDER_EGO)
    site = Site(free_port(), tmp_path, speed=1.0)
    site.start_ego("--config", str(cfg))
    used: set[tuple[str, int]] = set()
    forecast_ticks: set[int] = set()
    lock = threading.Lock()

    def on_forecast(sample: zenoh.Sample) -> None:
        fb = decode(sample.payload.to_bytes(), ForecastBatch)
        with lock:
            used.update(fb.inputs)
            forecast_ticks.add(fb.header.tick)

    try:
        with open_session(BusConfig(connect=[site.endpoint])) as s:
            s.declare_subscriber(keys.forecasts("demo", "ego1"), on_forecast)
            tokens = [s.liveliness().declare_token(keys.alive("demo", a)) for a in SKEW]
            pubs = {a: reliable_publisher(s, keys.tracks("demo", a)) for a in SKEW}
            k0 = tick_of(time.time()) + 3
            n, j, gap_at = 18, k0 + 9, k0 + 2
            seq = {a: 0 for a in SKEW}
            # an agent publishes tick k when its own clock reads k: a slow clock sends late, a fast one early
            events = sorted((time_of(k) - SKEW[a] + 0.002, a, k) for k in range(k0, k0 + n) for a in SKEW)
            regular: list[tuple[str, int]] = []
            cam2_sent: dict[int, bytes] = {}
            for at, a, k in events:
                delay = at - time.time()
                if delay > 0:
                    time.sleep(delay)
                if a == "cam2" and k == gap_at:
                    seq[a] += 1  # a seq number that never comes: counted as lost
                if a == "cam2" and k == j + 1:  # reorder: j+2 overtakes j+1
                    pubs[a].put(batch(a, seq[a] + 1, k + 1, 0.0))
                    pubs[a].put(batch(a, seq[a], k, 0.0))
                    regular += [(a, seq[a]), (a, seq[a] + 1)]
                    seq[a] += 2
                    continue
                if a == "cam2" and k == j + 2:
                    continue  # sent above
                data = batch(a, seq[a], k, SKEW[a])
                pubs[a].put(data)
                regular.append((a, seq[a]))
                seq[a] += 1
                if a == "cam2":
                    cam2_sent[k] = data
                if a == "cam2" and k == j:
                    pubs[a].put(data)  # duplicate
                    pubs[a].put(cam2_sent[j - 3])  # late: an old batch again
                    pubs[a].put(batch(a, 999, j + 10, 0.0))  # from the future
            # until the last tick is forecast, and the ego's health is that of the last tick or later
            last_tick = k0 + n - 1
            wait_until(lambda: last_tick in forecast_ticks, 10.0, "the forecast of the last tick")
            health = wait_until(lambda: (h if (h := query_health(s)) and h.header.tick >= last_tick else None),
                                10.0, "the health of the last tick")
            for t in tokens:
                t.undeclare()
    finally:
        site.stop()
    c = health.counters
    counts = {k: c.get(k, 0) for k in ("duplicate", "late", "from_future", "reordered", "seq_gap")}
    print(f"\nfault counters: {counts}; clock offsets (ms): "
          + ", ".join(f"{k} {v:.0f}" for k, v in health.timings_ms.items() if k.startswith("clock_")))
    assert counts == {"duplicate": 1, "late": 1, "from_future": 1, "reordered": 1, "seq_gap": 1}
    # +-200 ms of skew lose nothing: every regular batch of the run went into a forecast
    with lock:
        missing = [x for x in regular if x not in used]
    assert not missing, missing
    assert c.get("clock_skewed_cam1", 0) > 10 and c.get("clock_skewed_cam3", 0) > 10
    assert "clock_skewed_cam2" not in c
    assert abs(health.timings_ms["clock_behind_ms_cam1"] - 200) < 50
    assert abs(health.timings_ms["clock_ahead_ms_cam3"] - 200) < 50
    assert c.get("budget_degraded_ticks", 0) >= 3 and c.get("budget_samples_reduced_ticks", 0) >= 3
    assert "degraded: 4/50 samples" in health.status


# --- a client/router site whose router restarts under it ---


def router_site_configs(tmp: Path, endpoint: str) -> tuple[Path, Path]:
    client = str(PROJECT_ROOT / "deploy" / "zenoh" / "client.json5")
    bus = {"mode": "client", "zenoh_config": client, "connect": [endpoint], "listen": []}
    scenario = str(PROJECT_ROOT / "configs" / "demo_scenario.yaml")
    ego = tmp / "ego.yaml"
    ego.write_text(json.dumps({"site": "demo", "camera": "cam2", "agents": ["cam1", "cam2"], "bus": bus,
                               "poses_from_scenario": scenario, "pose_recovery": {"enabled": False},
                               "forecaster": {"kind": "constant_velocity"}, "recording": {"dir": str(tmp)},
                               "state_dir": str(tmp / "state")}))
    agent = tmp / "agent-cam1.yaml"
    agent.write_text(json.dumps({"site": "demo", "camera": "cam1", "bus": bus,
                                 "source": {"kind": "simulated", "scenario": scenario}}))
    return ego, agent


def test_router_restart_under_its_clients(tmp_path: Path) -> None:
    """Ego and agent are clients of `coop router`; the router is killed and started again on its port:
    both clients dial it again by themselves (connect.retry of client.json5) and traffic resumes."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router_cmd = ["-m", "shared.cli", "router", "--config", str(PROJECT_ROOT / "deploy" / "zenoh" / "router.json5"),
                  "--listen", endpoint]
    ego_cfg, agent_cfg = router_site_configs(tmp_path, endpoint)
    procs = []
    try:
        router, rsock = spawn_notified(router_cmd, tmp_path / "router.log")
        procs.append(router)
        notifications_until(rsock, "READY=1", 30)
        ego, esock = spawn_notified(["-m", "ego.daemon", "--config", str(ego_cfg)], tmp_path / "ego.log")
        agent, asock = spawn_notified(["-m", "agent.daemon", "--config", str(agent_cfg)], tmp_path / "cam1.log")
        procs += [ego, agent]
        notifications_until(esock, "READY=1", 60)
        notifications_until(asock, "READY=1", 60)
        obs = Observer(BusConfig(mode="client", connect=[endpoint],
                                 zenoh_config=str(PROJECT_ROOT / "deploy" / "zenoh" / "client.json5")))
        try:
            obs.wait_health(lambda h: fresh(h, "cam1"), 20.0)
            base = accepted(obs.health())  # type: ignore[arg-type]
            router.kill()
            router.wait(10)
            t_kill = time.monotonic()
            time.sleep(1.0)
            router, rsock = spawn_notified(router_cmd, tmp_path / "router2.log")
            procs.append(router)
            notifications_until(rsock, "READY=1", 30)
            t_back = time.monotonic()
            obs.wait_health(lambda h: fresh(h, "cam1") and accepted(h) > base, 20.0, 0.02)
            resumed = time.monotonic()
        finally:
            obs.close()
        print(f"\nrouter killed and restarted: traffic agent -> ego resumed {resumed - t_back:.2f} s after the new "
              f"router was READY ({resumed - t_kill:.2f} s after the kill, 1 s of it with no router)")
        assert resumed - t_back < 5.0  # the clients' retry period reaches 2 s at most, plus one tick
        assert ego.poll() is None and agent.poll() is None
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()


def test_daemons_notify_ready_watchdog_and_stopping(tmp_path: Path) -> None:
    """coop-ego and coop-agent under a real $NOTIFY_SOCKET: READY once up, WATCHDOG while running (at least
    every half of WATCHDOG_USEC), STOPPING on SIGTERM, then a clean exit."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    ego, esock = spawn_notified(["-m", "ego.daemon", "--listen", endpoint, "--forecaster", "constant_velocity",
                                 "--record-dir", str(tmp_path), "--state-dir", str(tmp_path / "state")],
                                tmp_path / "ego.log")
    agent, asock = spawn_notified(["-m", "agent.daemon", "--camera", "cam1", "--connect", endpoint],
                                  tmp_path / "cam1.log")
    try:
        for sock in (esock, asock):
            notifications_until(sock, "READY=1", 60)
        for sock in (esock, asock):
            t0 = time.monotonic()
            notifications_until(sock, "WATCHDOG=1", 2.0)
            notifications_until(sock, "WATCHDOG=1", 2.0)
            assert time.monotonic() - t0 < 2.0  # WATCHDOG_USEC is 1 s: pings come at least every 0.5 s
        for proc, sock in ((agent, asock), (ego, esock)):
            proc.send_signal(signal.SIGTERM)
            notifications_until(sock, "STOPPING=1", 10.0)
            assert proc.wait(20) == 0
    finally:
        for p in (agent, ego):
            if p.poll() is None:
                p.kill()
                p.wait(10)


# --- a flood from an unknown and a misbehaving sender ---
FLOOD_EGO = """
site: demo
camera: cam2
agents: [cam1, cam2, cam3]
forecaster: {kind: constant_velocity}
"""


# where the ego counts a hostile message: refused for its reason, dropped unread on a suspect lane, or pushed
# out of a full lane
FLOOD_S = 6.0
HOSTILE = ("rejected_unknown_sender", "rejected_malformed", "rejected_invalid", "dropped_suspect", "dropped_queue_full")


def test_flood_does_not_starve_the_real_agents(tmp_path: Path) -> None:
    """20k hostile messages/s (asked for) from another process for 6 s while cam1 and cam2 run: a well-formed
    batch of an unknown agent, junk on the key of the configured but absent cam3, forged outputs of another ego,
    and junk on cam1's own key (an impersonator). Every tick still has its forecast and every batch of cam2
    is used in one; every hostile message is counted, once; cam1's are lost among the junk on its key, and its
    lane is named suspect.

    Real time (clock speed 1), as the README's flood figure: an agent's batch leaves about 0.1 s after its
    tick and the ego waits max_wait_s (0.25 s) for it, which on a doubled clock would be 0.05 s and 0.125 s of
    wall time, too little for a 2-core machine that also runs the flood. The flood's puts block instead of
    dropping (`flood(block=True)`), so every message it counts reached the ego and must be counted there."""
    cfg = tmp_path / "ego.yaml"
    cfg.write_text(FLOOD_EGO)
    site = Site(free_port(), tmp_path, speed=1.0)
    site.start_ego("--config", str(cfg))
    obs_endpoint = f"tcp/127.0.0.1:{free_port()}"
    # cam2's tracks and the forecasts: the junk on cam1's key would cost this process a core to decode
    obs = Observer(BusConfig(connect=[site.endpoint], listen=[obs_endpoint]), agents=("cam2",))
    try:
        for cam in ("cam1", "cam2"):
            site.start_agent(cam, "--connect", site.endpoint, "--connect", obs_endpoint)
        obs.wait_health(lambda h: fresh(h, "cam1") and fresh(h, "cam2"), 20.0)
        before = obs.health()
        assert before is not None
        t_before = time.monotonic()
        code = ("import json, time; from ego.bench.load import flood; t0 = time.monotonic(); "
                f"sent = flood({site.endpoint!r}, 20000, {FLOOD_S}, 'demo', 'cam3', 'cam1', block=True); "
                "print(json.dumps({'start': t0, 'sent': sent}))")
        done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=90)
        assert done.returncode == 0, done.stderr
        report = json.loads(done.stdout.strip().splitlines()[-1])
        # the flood runs FLOOD_S from the moment its session is open, within a second of `start` (monotonic:
        # one clock for all processes)
        t0, n = report["start"], sum(report["sent"].values())
        t1 = t0 + FLOOD_S

        def counted(h: Health) -> int:
            return sum(h.counters.get(k, 0) - before.counters.get(k, 0) for k in HOSTILE)

        after = obs.health_when(lambda h: counted(h) >= n, 20.0)  # what is still in the ego's inbox is counted
        t_after = time.monotonic()
        with obs.lock:  # every batch of cam2 sent while the flood surely ran
            real = [(b.header.sender, b.header.seq, b.header.tick) for t, b in obs.tracks if t0 + 1.0 <= t <= t1 - 0.5]
        last_tick = max((tick for _, _, tick in real), default=0)
        wait_until(lambda: any(fb.header.tick >= last_tick for fb in obs.forecasts_between(t0, math.inf)), 10.0,
                   "the forecast of the last tick of the flood")
        assert site.procs["ego"].poll() is None, site.log("ego")
    finally:
        obs.close()
        codes = site.stop()
    assert codes["ego"] == 0
    assert after is not None
    c0, c1 = before.counters, after.counters
    forecasts = obs.forecasts_between(t0, math.inf)
    by_tick = {fb.header.tick: fb for fb in forecasts}
    unused = [(a, seq) for a, seq, tick in real if tick not in by_tick or (a, seq) not in by_tick[tick].inputs]
    ticks = sorted(fb.header.tick for fb in forecasts)
    got = {k: c1.get(k, 0) - c0.get(k, 0) for k in (*HOSTILE, "tracks_accepted")}
    print(f"\nflood: {n} hostile messages in {t1 - t0:.1f} s ({n / (t1 - t0):.0f}/s sent); the ego counted {got}; "
          f"{len(real) - len(unused)} of {len(real)} batches of cam2 used, {len(ticks)} forecast ticks in a row, "
          f"suspect lanes {c1.get('lane_suspected', 0) - c0.get('lane_suspected', 0)}")
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks)))  # no tick without its forecast
    assert len(real) >= 9 and not unused, unused
    # every hostile message is counted once (HOSTILE); besides them only cam1's own batches can be, dropped
    # while its lane was suspect
    cam1_batches = math.ceil((t_after - t_before) / STEP_S) + 1
    assert n <= counted(after) <= n + cam1_batches, (n, got)
    assert c1.get("lane_suspected", 0) - c0.get("lane_suspected", 0) >= 2  # cam1's and cam3's at least
    assert got["tracks_accepted"] >= len(real)


def test_a_frozen_agent_resumes_on_the_current_tick_without_catch_up_batches(tmp_path: Path) -> None:
    """cam1 frozen (SIGSTOP) for 10 ticks of its clock, then continued: its first batch after SIGCONT is for
    the tick then current and none for the ticks it slept through (they would all be late, their tracks
    interpolated across the freeze and marked visible); the ego counts at most that first one late.

    cam1's batches are read from the ego's recording, which keeps every valid batch the ego received, late
    ones included (on their `unused` topic): a test subscriber's own link to cam1 may come back later than
    the ego's after the freeze (CI once saw none in the 4 ticks after it) and would miss the first ones."""
    site = Site(free_port(), tmp_path, speed=SPEED)
    site.start_ego("--forecaster", "constant_velocity")
    obs = Observer(BusConfig(connect=[site.endpoint]), agents=())
    clock = Clock(site.speed, site.epoch)
    try:
        for cam in ("cam1", "cam2"):
            site.start_agent(cam, "--connect", site.endpoint)
        obs.wait_health(lambda h: fresh(h, "cam1") and fresh(h, "cam2"), 20.0)
        time.sleep(1.0)
        os.kill(site.procs["cam1"].pid, signal.SIGSTOP)
        stopped_tick = tick_of(clock.now())
        time.sleep(10 * STEP_S / SPEED)
        before = obs.health()
        assert before is not None
        os.kill(site.procs["cam1"].pid, signal.SIGCONT)
        cont_tick = tick_of(clock.now())
        obs.wait_health(lambda h: fresh(h, "cam1", 0.3), 20.0, 0.02)
        time.sleep(4 * STEP_S / SPEED)
        after = obs.health()
        assert after is not None
    finally:
        obs.close()
        codes = site.stop()
    assert codes["ego"] == 0, site.log("ego")[-3000:]
    (recording,) = site.recordings()
    cam1 = [decode(r.data, TrackBatch) for r in read_records(recording)
            if r.topic in (keys.tracks("demo", "cam1"), keys.unused(keys.tracks("demo", "cam1")))]
    ticks = sorted(b.header.tick for b in cam1 if b.header.tick > stopped_tick)  # all sent after SIGCONT
    print(f"\nresume: cam1 stopped at tick {stopped_tick}, continued at {cont_tick}; batches after SIGCONT for ticks "
          f"{[t - cont_tick for t in ticks]} (relative); late {after.counters.get('late', 0) - before.counters.get('late', 0)}")
    assert len(ticks) >= 4 and ticks[0] >= cont_tick - 1, ticks  # no catch-up batch for the ticks it slept through
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks)))  # then one per tick
    # at most the batch of the tick current at SIGCONT is late: the ego does not wait for an agent it lost
    assert after.counters.get("late", 0) - before.counters.get("late", 0) <= 1, after.counters
    assert "stale ticks not published" in site.log("cam1")
