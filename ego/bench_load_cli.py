"""`coop bench-load`: a whole site's traffic into one real coop-ego process, in real time, on loopback.

Starts coop-ego (recording on, surveyed poses for every agent, clock at real speed) on a free port and one or
two publisher processes that simulate `--agents` agents of `--tracks` walking pedestrians each: every 0.4 s
tick each agent publishes its TrackBatch (congestion control BLOCK) and holds its liveliness token, as
coop-agent does. The bench listens to the ego's forecasts and samples its CPU and memory from /proc. After
`--duration` it stops everything and counts the track batches in the ego's MCAP files against those sent.

Printed: tick latency (forecast publish minus the tick's instant, which includes waiting for the last agent)
p50/p99, forecasts per tick, ticks without a forecast, how often and how far the ego degraded (its
budget), ego CPU (% of one core) and peak RSS, batches recorded vs sent. A run keeps up in real time when
every tick has its forecast, no tick was skipped or late, p99 latency stays inside the tick and nothing sent
is missing from the record. `--sweep` repeats shorter runs with more agents until one does not keep up, and
reports the largest site that did. `--flood RATE` adds a hostile sender (unknown agent, malformed batches on
a configured-but-absent agent's key, forged outputs of another ego) at RATE messages/s during the run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shared import keys
from shared.bus import free_loopback_port, open_session, reliable_publisher
from shared.config import BusConfig
from shared.paths import PROJECT_ROOT
from shared.recording import read_records
from shared.timegrid import STEP_S, tick_of, time_of
from shared.wire import Header, Track, TrackBatch, encode

SITE = "bench"
WARMUP_S = 6.0  # not measured: 8 ticks to fill the histories, and fusion's first association of everyone
MODELS = PROJECT_ROOT / "ego" / "models"
ABSENT = "absent"  # a configured agent that never runs: the flood's misbehaving sender uses its key


def agent_names(n: int) -> list[str]:
    return [f"a{i:03d}" for i in range(n)]


def agent_offset(i: int) -> tuple[float, float, float]:
    """Pose translation of simulated agent i: each agent's pedestrians land in their own 25 m square of the
    ego ground plane (X_ego = X_agent - t), so no two agents see the same person."""
    return (-25.0 * (i % 10), 0.0, -25.0 * (i // 10))


def walkers(agent: int, n: int, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities (n, 3) at time t of agent `agent`'s pedestrians, camera frame (m, m/s):
    straight walks at 0.8-1.6 m/s from a 10 m square in front of the camera, 5 s out and 5 s back."""
    rng = np.random.default_rng(agent)
    start = np.column_stack([rng.uniform(-5, 5, n), np.zeros(n), rng.uniform(2, 12, n)])
    heading = rng.uniform(0, 2 * np.pi, n)
    speed = rng.uniform(0.8, 1.6, n)
    period = 10.0
    phase = (t % period) / period
    sign = np.where(phase < 0.5, 1.0, -1.0)
    along = np.where(phase < 0.5, phase, 1.0 - phase) * period * speed
    d = np.column_stack([np.cos(heading), np.zeros(n), np.sin(heading)])
    return start + d * along[:, None], d * (speed * sign)[:, None]


def ego_config(path: Path, names: list[str], endpoint: str, record_dir: Path, forecaster: dict[str, object],
               budget_ms: float | None) -> None:
    cfg: dict[str, object] = {
        "site": SITE, "name": "ego1", "camera": names[0], "agents": [*names, ABSENT],
        "poses": {n: {"rpy_deg": [0, 0, 0], "t": list(agent_offset(i))} for i, n in enumerate(names) if i},
        "bus": {"listen": [endpoint]}, "forecaster": forecaster, "pose_recovery": {"enabled": False},
        "recording": {"dir": str(record_dir)}, "state_dir": str(record_dir / "state"),
    }
    if budget_ms is not None:
        cfg["budget"] = {"tick_budget_ms": budget_ms}
    path.write_text(json.dumps(cfg))


# --- the simulated agents (a publisher process) ---
def publish_agents(endpoint: str, first: int, count: int, tracks: int, duration: float, out: Path) -> None:
    """Agents first..first+count-1 publish one TrackBatch per tick for `duration` s; writes the (agent, seq,
    tick) of every batch sent, and per tick how long after it the last put returned (ms), to `out` as JSON."""
    names = agent_names(first + count)[first:]
    sent: list[tuple[str, int, int]] = []
    spread: list[float] = []
    with open_session(BusConfig(connect=[endpoint])) as session:
        tokens = [session.liveliness().declare_token(keys.alive(SITE, n)) for n in names]
        pubs = [reliable_publisher(session, keys.tracks(SITE, n)) for n in names]
        print("up", flush=True)
        tick = tick_of(time.time()) + 2
        end = time.time() + duration
        seq = 0
        cov = np.diag([0.02, 0.02, 0.05])
        while time_of(tick) < end:
            # Many agents on separate machines publish at their tick all at once; one process encoding them
            # one after the other would spread them over 100 ms. So the batches are encoded ahead (stamped
            # with their publish time, the tick) and put together when the tick comes.
            ready = []
            for i, name in enumerate(names):
                p, v = walkers(first + i, tracks, time_of(tick))
                batch = TrackBatch(Header(name, seq, tick, time_of(tick)),
                                   [Track(j, p[j], v[j], cov, True) for j in range(tracks)])
                ready.append(encode(batch))
            delay = time_of(tick) - time.time()
            if delay > 0:
                time.sleep(delay)
            for name, pub, data in zip(names, pubs, ready):
                pub.put(data)
                sent.append((name, seq, tick))
            spread.append((time.time() - time_of(tick)) * 1e3)
            seq += 1
            tick += 1
        for t in tokens:
            t.undeclare()
    out.write_text(json.dumps({"sent": sent, "spread_ms": spread}))


# --- the hostile sender ---
def flood(endpoint: str, rate: float, duration: float, site: str = SITE, absent: str = ABSENT,
          impersonate: str | None = None) -> dict[str, int]:
    """Publish hostile messages at about `rate` per second for `duration` s, round-robin over: a well-formed
    batch from an unknown agent, garbage on the key of a configured agent that does not run (`absent`), a
    forged forecast of another ego, and with `impersonate`, garbage on that real agent's own key. Returns how
    many of each were sent."""
    good = encode(TrackBatch(Header("intruder", 1, tick_of(time.time()), time.time()),
                             [Track(i, np.ones(3), np.zeros(3), None, True) for i in range(20)]))
    kinds = [(keys.tracks(site, "intruder"), good), (keys.tracks(site, absent), b'{"schema":' + b"[" * 64),
             (keys.forecasts(site, "forger"), b'{"schema":"coop.ForecastBatch","version":1}')]
    if impersonate:
        kinds.append((keys.tracks(site, impersonate), good.replace(b'"intruder"', f'"{impersonate}"'.encode())
                      .replace(b'"frame"', b'"frame":"ground","extra"')))
    sent = dict.fromkeys((k for k, _ in kinds), 0)
    with open_session(BusConfig(connect=[endpoint])) as session:
        pubs = [(k, session.declare_publisher(k), data) for k, data in kinds]
        t0 = time.monotonic()
        n = 0
        while (now := time.monotonic() - t0) < duration:
            target = int(now * rate) + 1
            while n < target:
                k, pub, data = pubs[n % len(pubs)]
                pub.put(data)
                sent[k] += 1
                n += 1
            time.sleep(0.001)
    return sent


# --- the bench ---
@dataclass
class RunResult:
    agents: int
    tracks: int
    duration_s: float
    ticks: int = 0
    ticks_missing: int = 0
    latency_ms: dict[str, float] = field(default_factory=dict)
    forecasts_per_tick: dict[str, float] = field(default_factory=dict)
    degraded_ticks: int = 0
    samples_used: list[str] = field(default_factory=list)
    cpu_pct: float = 0.0
    rss_mb: float = 0.0
    sent: int = 0
    recorded: int = 0
    counters: dict[str, int] = field(default_factory=dict)
    flood_sent: dict[str, int] = field(default_factory=dict)
    inputs_used: float = 0.0
    publish_delay_ms: dict[str, float] = field(default_factory=dict)
    victim: tuple[str, int, int, int] | None = None  # impersonated agent: batches sent, used, recorded
    timings_ms: dict[str, float] = field(default_factory=dict)

    @property
    def serves_everyone(self) -> bool:
        """Kept up, and every pedestrian was forecast with every sample on every tick of the window."""
        return (self.keeps_up and not self.samples_used
                and self.forecasts_per_tick.get("min", 0) >= self.agents * self.tracks)

    @property
    def keeps_up(self) -> bool:
        c = self.counters
        return (self.ticks > 0 and self.ticks_missing == 0 and c.get("ticks_skipped", 0) == 0
                and c.get("late", 0) == 0 and self.latency_ms.get("p99", 1e9) < STEP_S * 1e3
                and self.recorded >= self.sent and self.inputs_used >= 1.0)


def _free_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_loopback_port()}"


def _proc_cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _proc_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def _wait_ready(sock: socket.socket, proc: subprocess.Popen[bytes], timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sock.settimeout(max(0.05, deadline - time.monotonic()))
        try:
            if b"READY=1" in sock.recv(4096):
                return
        except TimeoutError:
            break
    proc.kill()
    raise RuntimeError("coop-ego did not become ready")


def forecaster_settings(args: argparse.Namespace) -> dict[str, object]:
    kind = args.forecaster
    if kind == "auto":
        kind = "lstm" if (MODELS / "default.pt").is_file() else "constant_velocity"
    out: dict[str, object] = {"kind": kind, "threads": args.threads, "n_samples": args.samples}
    if args.model:
        out["model"] = str(Path(args.model).resolve())
    return out


def _health(session: object) -> dict[str, object]:
    for r in session.get(keys.health(SITE, "ego1"), timeout=5.0):  # type: ignore[attr-defined]
        if r.ok is not None:
            return dict(json.loads(r.ok.payload.to_bytes()))
    return {}


def run_once(args: argparse.Namespace, agents: int, duration: float) -> RunResult:
    names = agent_names(agents)
    tmp = Path(tempfile.mkdtemp(prefix="coop-bench-load-"))
    endpoint = _free_endpoint()
    ego_config(tmp / "ego.yaml", names, endpoint, tmp, forecaster_settings(args), args.budget_ms)
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify_name = f"coop-bench-{uuid.uuid4().hex}"
    notify.bind("\0" + notify_name)
    env = {**os.environ, "NOTIFY_SOCKET": "@" + notify_name}
    ego_log = (tmp / "ego.log").open("wb")
    ego = subprocess.Popen([sys.executable, "-m", "ego.daemon", "--config", str(tmp / "ego.yaml")],
                           cwd=PROJECT_ROOT, env=env, stdout=ego_log, stderr=subprocess.STDOUT)
    result = RunResult(agents, args.tracks, duration)
    forecasts: list[tuple[float, int, float, int, str, list[list[object]]]] = []
    lock = threading.Lock()

    def on_forecast(sample: object) -> None:
        d = json.loads(sample.payload.to_bytes())  # type: ignore[attr-defined]
        with lock:
            forecasts.append((time.time(), d["tick"], d["sent_at"], len(d["forecasts"]), d["model"],
                              [[i["agent"], i["seq"]] for i in d["inputs"]]))

    try:
        _wait_ready(notify, ego, 120.0)
        n_pub = max(1, min(args.publishers, agents))
        per = math.ceil(agents / n_pub)
        pubs = []
        for k in range(n_pub):
            first, count = k * per, min(per, agents - k * per)
            out = tmp / f"sent-{k}.json"
            code = ("import sys; from pathlib import Path; from ego.bench_load_cli import publish_agents; "
                    f"publish_agents({endpoint!r}, {first}, {count}, {args.tracks}, {WARMUP_S + duration}, "
                    f"Path({str(out)!r}))")
            pubs.append((subprocess.Popen([sys.executable, "-c", code], cwd=PROJECT_ROOT, stdout=subprocess.PIPE), out))
        for p, _ in pubs:
            assert p.stdout is not None
            p.stdout.readline()  # "up"
        measure_from = time.time() + WARMUP_S
        flooder = None
        with open_session(BusConfig(connect=[endpoint])) as session:
            session.declare_subscriber(keys.forecasts(SITE, "ego1"), on_forecast)
            time.sleep(WARMUP_S)
            if args.flood > 0:
                who = names[-1] if args.impersonate else None
                code = ("import json; from ego.bench_load_cli import flood; "
                        f"print(json.dumps(flood({endpoint!r}, {args.flood}, {duration}, impersonate={who!r})))")
                flooder = subprocess.Popen([sys.executable, "-c", code], cwd=PROJECT_ROOT, stdout=subprocess.PIPE)
            before = _health(session).get("counters", {})
            cpu0, t0 = _proc_cpu_s(ego.pid), time.monotonic()
            rss = 0.0
            while any(p.poll() is None for p, _ in pubs):
                time.sleep(1.0)
                rss = max(rss, _proc_rss_mb(ego.pid))
            result.cpu_pct = 100.0 * (_proc_cpu_s(ego.pid) - cpu0) / (time.monotonic() - t0)
            result.rss_mb = rss
            time.sleep(1.0)
            h = _health(session)
            after = h.get("counters", {})
            assert isinstance(before, dict) and isinstance(after, dict)
            result.counters = {k: v - before.get(k, 0) for k, v in after.items()}
            timings = h.get("timings_ms", {})
            assert isinstance(timings, dict)
            result.timings_ms = {k: v for k, v in timings.items() if k.endswith("_ms")}
        if flooder is not None:
            out_flood, _ = flooder.communicate(timeout=60)
            result.flood_sent = json.loads(out_flood.decode().strip().splitlines()[-1])
    finally:
        if ego.poll() is None:
            ego.terminate()
        ego.wait(timeout=60)
        notify.close()
        ego_log.close()
    published = [json.loads(out.read_text()) for _, out in pubs]
    sent = [tuple(x) for p in published for x in p["sent"]]
    spread = [x for p in published for x in p["spread_ms"]]
    result.publish_delay_ms = {"p50": float(np.percentile(spread, 50)), "p99": float(np.percentile(spread, 99))}
    sent_ticks = sorted({t for _, _, t in sent})
    recorded = set()
    for path in sorted(tmp.glob(f"{SITE}-ego1-*.mcap")):
        for rec in read_records(path, recover=True):
            if rec.topic.endswith("/tracks"):
                d = json.loads(rec.data)
                recorded.add((d["sender"], d["seq"], d["tick"]))
    # the ticks the agents covered after the warm-up, less the last (shut-down)
    window = {t for t in sent_ticks[:-1] if time_of(t) >= measure_from}
    fc = [f for f in forecasts if f[1] in window]
    result.ticks = len(window)
    result.ticks_missing = len(window - {f[1] for f in fc})
    lat = np.array([(f[2] - time_of(f[1])) * 1e3 for f in fc]) if fc else np.array([np.nan])
    result.latency_ms = {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                         "max": float(np.max(lat))}
    per_tick = np.array([f[3] for f in fc]) if fc else np.array([0])
    result.forecasts_per_tick = {"mean": float(per_tick.mean()), "min": float(per_tick.min()),
                                 "max": float(per_tick.max())}
    degraded = [f for f in fc if "@" in f[4]]
    result.degraded_ticks = result.counters.get("budget_degraded_ticks", 0)
    result.samples_used = sorted({f[4] for f in degraded})
    used = {(a, s) for f in fc for a, s in f[5]}
    victim = names[-1] if args.flood > 0 and args.impersonate else None  # its key is flooded: judged apart
    for victims, dest in ((False, "all"), (True, "victim")):
        mine = [x for x in sent if x[2] in window and (x[0] == victim) == victims]
        n_used = sum(1 for a, s, _ in mine if (a, s) in used)
        n_rec = len(recorded & set(mine))
        if dest == "all":
            result.sent, result.recorded = len(mine), n_rec
            result.inputs_used = n_used / max(1, len(mine))
        elif mine:
            result.victim = (victim or "", len(mine), n_used, n_rec)
    return result


def report(r: RunResult, full_tracks: int) -> None:
    c = r.counters
    due = r.agents * full_tracks
    print(f"{r.agents} agents x {r.tracks} tracks at 2.5 Hz for {r.duration_s:.0f} s "
          f"({r.agents * 2.5:.0f} batches/s, {due} pedestrians):")
    print(f"  tick latency (forecast publish - tick): p50 {r.latency_ms['p50']:.0f} ms, p99 "
          f"{r.latency_ms['p99']:.0f} ms, max {r.latency_ms['max']:.0f} ms (tick {STEP_S * 1e3:.0f} ms)")
    print(f"  forecasts per tick: mean {r.forecasts_per_tick['mean']:.0f}, min {r.forecasts_per_tick['min']:.0f}, "
          f"max {r.forecasts_per_tick['max']:.0f} of {due} pedestrians "
          f"({r.forecasts_per_tick['mean'] / max(due, 1):.2f})")
    print(f"  ticks: {r.ticks} in the window, {r.ticks_missing} without a forecast, "
          f"{c.get('ticks_skipped', 0)} skipped; batches late {c.get('late', 0)}, "
          f"dropped {c.get('dropped_queue_full', 0)}; agents' batches used in forecasts {r.inputs_used:.4f}"
          + (" (all but the impersonated agent)" if r.victim else ""))
    print(f"  budget: {r.degraded_ticks} degraded ticks ({c.get('budget_samples_reduced_ticks', 0)} with fewer "
          f"samples: {', '.join(r.samples_used) or '-'}), {c.get('budget_tracks_deferred', 0)} track-ticks deferred")
    print(f"  ego: CPU {r.cpu_pct:.0f} % of one core, peak RSS {r.rss_mb:.0f} MB; last tick "
          + ", ".join(f"{k} {v:.0f}" for k, v in sorted(r.timings_ms.items())))
    if r.publish_delay_ms:
        print(f"  simulated agents: a tick's batches all put {r.publish_delay_ms['p50']:.0f} ms after the tick "
              f"(p50), {r.publish_delay_ms['p99']:.0f} ms (p99)")
    print(f"  recorder: {r.recorded} of {r.sent} batches sent are in the MCAP ({r.recorded / max(r.sent, 1):.4f})")
    if r.flood_sent:
        n = sum(r.flood_sent.values())
        print(f"  flood: {n} hostile messages ({n / r.duration_s:.0f}/s): "
              + ", ".join(f"{k} {v}" for k, v in r.flood_sent.items()))
        print("  ego counted: " + ", ".join(f"{k} {c.get(k, 0)}" for k in (
            "rejected_unknown_sender", "rejected_malformed", "rejected_invalid", "dropped_suspect",
            "lane_suspected", "dropped_queue_full")))
    if r.victim:
        name, n, used, rec = r.victim
        print(f"  impersonated agent {name}: {used} of its {n} batches used, {rec} recorded (lost among the junk "
              f"on its key, as designed: the router's ACL keeps impersonators off)")
    print(f"  keeps up in real time: {'yes' if r.keeps_up else 'NO'}; every pedestrian forecast with every sample "
          f"on every tick: {'yes' if r.serves_everyone else 'no'}")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--agents", type=int, default=50)
    p.add_argument("--tracks", type=int, default=20, help="pedestrians per agent")
    p.add_argument("--duration", type=float, default=60.0, help="seconds of traffic")
    p.add_argument("--forecaster", choices=["auto", "constant_velocity", "lstm"], default="auto",
                   help="auto: lstm with ego/models/default.pt when it exists, else constant_velocity")
    p.add_argument("--model", default=None, help="TorchScript file for --forecaster lstm")
    p.add_argument("--samples", type=int, default=50, help="MC samples per pedestrian (lstm)")
    p.add_argument("--threads", type=int, default=2, help="torch threads of the ego (lstm)")
    p.add_argument("--budget-ms", type=float, default=None, help="budget.tick_budget_ms (default: the config's)")
    p.add_argument("--publishers", type=int, default=1, help="processes the simulated agents are spread over")
    p.add_argument("--flood", type=float, default=0.0, help="hostile messages per second during the run")
    p.add_argument("--impersonate", action="store_true", help="the flood also sends garbage on a real agent's key")
    p.add_argument("--sweep", action="store_true", help="then grow the site until the ego stops keeping up")
    p.add_argument("--sweep-duration", type=float, default=20.0)
    p.add_argument("--sweep-factor", type=float, default=1.5)


def run(args: argparse.Namespace) -> int:
    fc = forecaster_settings(args)
    print(f"coop bench-load: forecaster {fc['kind']}" + (f" ({fc['n_samples']} samples, {fc['threads']} threads)"
                                                        if fc["kind"] == "lstm" else "")
          + f", {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    first = run_once(args, args.agents, args.duration)
    report(first, args.tracks)
    if not args.sweep:
        return 0 if first.keeps_up else 1
    results = [first]
    agents = args.agents
    while results[-1].keeps_up:
        agents = int(math.ceil(agents * args.sweep_factor))
        r = run_once(args, agents, args.sweep_duration)
        report(r, args.tracks)
        results.append(r)
    good = [r.agents for r in results if r.keeps_up]
    full = [r.agents for r in results if r.serves_everyone]
    print(f"largest site kept up in real time: {max(good) if good else 'none'} agents x {args.tracks} tracks "
          f"({(max(good) if good else 0) * args.tracks} pedestrians; {results[-1].agents} agents did not); "
          f"largest served in full: {max(full) if full else 'none (the budget degraded every size tried)'}")
    return 0
