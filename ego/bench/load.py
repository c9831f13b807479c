"""A whole site's traffic into one real coop-ego process, in real time, on loopback (`coop bench-load`).

`run_once` starts coop-ego (recording on, surveyed poses for every agent, clock at real speed) on a free port
and one or more publisher processes that simulate the agents, each with its walking pedestrians: every
0.4 s tick each agent publishes its TrackBatch (congestion control BLOCK) and holds its liveliness token, as
coop-agent does. The bench listens to the ego's forecasts and samples its CPU and memory from /proc. After
the run's duration it stops everything and counts the track batches in the ego's MCAP files against those
sent.

Measured (`RunResult`): tick latency (forecast publish minus the tick's instant, which includes waiting for
the last agent) p50/p99, forecasts per tick, ticks without a forecast, how often and how far the ego
degraded (its budget), ego CPU (% of one core) and peak RSS, batches recorded vs sent. A run keeps up in
real time when every tick has its forecast, no tick was skipped or late, p99 latency stays inside the tick
and nothing sent is missing from the record. `flood` is a hostile sender (unknown agent, malformed batches
on a configured-but-absent agent's key, forged outputs of another ego) at a given rate during the run.
"""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np
import zenoh

from ego.forecast.registry import default_model_path
from shared import keys
from shared.bus import free_loopback_port, open_session, reliable_publisher
from shared.config import BusConfig
from shared.paths import PROJECT_ROOT
from shared.recording import read_records
from shared.run_folder import run_folder
from shared.timegrid import STEP_S, Clock, tick_of, time_of
from shared.wire import Header, Track, TrackBatch, encode

SITE = "bench"
ZENOH_DIR = PROJECT_ROOT / "deploy" / "zenoh"  # the shipped Zenoh configs (routers, clients)
WARMUP_S = 6.0  # not measured: 8 ticks to fill the histories, and fusion's first association of everyone
PUBLISHERS_START_S = 3.0  # about how long the publisher processes take to start (imports, sessions)
ABSENT = "absent"  # a configured agent that never runs: the flood's misbehaving sender uses its key


def agent_names(n: int) -> list[str]:
    """The names of `n` simulated agents: a000, a001, ..."""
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
def publish_agents(endpoint: str | list[str], first: int, count: int, tracks: int, duration: float, out: Path,
                   mode: str = "peer", speed: float = 1.0, epoch: float = 0.0, site: str = SITE,
                   prefix: str = "", end_at: float | None = None) -> None:
    """Agents first..first+count-1 publish one TrackBatch per tick for `duration` s (or until the wall time
    `end_at`, so that several publisher processes end after the same tick); writes the (agent, seq, tick) of
    every batch sent, and per tick how long after it the last put returned (ms), to `out` as JSON. After the
    last batch the agents stay alive one more tick before their liveliness tokens go, as an agent that stops
    does: a token withdrawn at once can reach the ego before the last batches and let it close their tick
    without them (which then count as late). `endpoint`: the ego's (a peer), or with `mode` "client" the
    routers to connect to. `speed`, `epoch`: the site's simulated clock (shared.timegrid.Clock); `duration` is
    wall seconds. `site`, and `prefix` before each agent's name (a000, ...)."""
    clock = Clock(speed, epoch)
    names = [prefix + n for n in agent_names(first + count)[first:]]
    sent: list[tuple[str, int, int]] = []
    spread: list[float] = []
    connect = [endpoint] if isinstance(endpoint, str) else endpoint
    bus = BusConfig(connect=connect) if mode == "peer" else BusConfig(
        mode="client", zenoh_config=str(ZENOH_DIR / "client-redundant.json5"), connect=connect)
    with open_session(bus) as session:
        tokens = [session.liveliness().declare_token(keys.alive(site, n)) for n in names]
        pubs = [reliable_publisher(session, keys.tracks(site, n)) for n in names]
        print("up", flush=True)
        tick = tick_of(clock.now()) + 2
        end = time.time() + duration if end_at is None else end_at
        seq = 0
        cov = np.diag([0.02, 0.02, 0.05])
        while clock.wall_of(time_of(tick)) < end:
            # Many agents on separate machines publish at their tick all at once; one process encoding them
            # one after the other would spread them over 100 ms. So the batches are encoded ahead (stamped
            # with their publish time, the tick) and put together when the tick comes.
            ready = []
            for i, name in enumerate(names):
                p, v = walkers(first + i, tracks, time_of(tick))
                batch = TrackBatch(Header(name, seq, tick, clock.wall_of(time_of(tick))),
                                   [Track(j, p[j], v[j], cov, True) for j in range(tracks)])
                ready.append(encode(batch))
            delay = clock.wall_of(time_of(tick)) - time.time()
            if delay > 0:
                time.sleep(delay)
            for name, pub, data in zip(names, pubs, ready):
                pub.put(data)
                sent.append((name, seq, tick))
            spread.append((time.time() - clock.wall_of(time_of(tick))) * 1e3)
            seq += 1
            tick += 1
        time.sleep(STEP_S / speed)
        for t in tokens:
            t.undeclare()
    out.write_text(json.dumps({"sent": sent, "spread_ms": spread}))


# --- the hostile sender ---
def flood(endpoint: str, rate: float, duration: float, site: str = SITE, absent: str = ABSENT,
          impersonate: str | None = None, block: bool = False) -> dict[str, int]:
    """Publish hostile messages at about `rate` per second for `duration` s, round-robin over: a well-formed
    batch from an unknown agent, garbage on the key of a configured agent that does not run (`absent`), a
    forged forecast of another ego, and with `impersonate`, garbage on that real agent's own key. Returns how
    many of each were sent. Zenoh drops what a congested link cannot take, as an attacker would have it;
    with `block` a put waits instead, and the session stays open until the site's egos have read every message
    (a query of their health, which travels behind the puts), so every message counted here reached them."""
    good = encode(TrackBatch(Header("intruder", 1, tick_of(time.time()), time.time()),
                             [Track(i, np.ones(3), np.zeros(3), None, True) for i in range(20)]))
    kinds = [(keys.tracks(site, "intruder"), good), (keys.tracks(site, absent), b'{"schema":' + b"[" * 64),
             (keys.forecasts(site, "forger"), b'{"schema":"coop.ForecastBatch","version":1}')]
    if impersonate:
        kinds.append((keys.tracks(site, impersonate), good.replace(b'"intruder"', f'"{impersonate}"'.encode())
                      .replace(b'"frame"', b'"frame":"ground","extra"')))
    sent = dict.fromkeys((k for k, _ in kinds), 0)
    with open_session(BusConfig(connect=[endpoint])) as session:
        congestion = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        pubs = [(k, session.declare_publisher(k, congestion_control=congestion), data) for k, data in kinds]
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
        if block:  # closing now would reset the link and discard what is still on its way
            list(session.get(keys.health(site, "*"), timeout=60.0))
    return sent


# --- the bench ---
@dataclass
class RunResult:
    """What one run measured (module docstring); `keeps_up` and `serves_everyone` are its verdicts."""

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
    mcap_mb_per_min: float = 0.0  # the ego's recording: bytes on disk per minute of the run (warm-up included)
    unrecorded_at_stop: int = 0  # what the ego received but could not record before it stopped (its last log line)
    kept: Path | None = None  # where the run's files were kept (None: removed with their temporary folder)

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


@dataclass(frozen=True)
class SiteLoad:
    """How a run is set up: `tracks` pedestrians per agent; the ego's `forecaster` config section (see
    `forecaster_settings`) and `budget_ms` (budget.tick_budget_ms; None: the config's default); the simulated
    agents spread over `publishers` processes; a hostile `flood` of that many messages/s (0: none) that with
    `impersonate` also sends garbage on a real agent's key."""

    tracks: int = 20
    forecaster: dict[str, object] = field(default_factory=lambda: {"kind": "constant_velocity"})
    budget_ms: float | None = None
    publishers: int = 1
    flood: float = 0.0
    impersonate: bool = False


def _free_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_loopback_port()}"


def spawn_notified(argv: list[str], log: Path) -> tuple[subprocess.Popen[bytes], socket.socket]:
    """Starts `argv` from the project root, its output into the file `log`, with an sd_notify socket of its
    own; returns the process and that socket (`_wait_ready` reads its READY)."""
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    name = f"coop-bench-{uuid.uuid4().hex}"
    notify.bind("\0" + name)
    with log.open("wb") as out:  # the child keeps its own descriptor
        proc = subprocess.Popen(argv, cwd=PROJECT_ROOT, env={**os.environ, "NOTIFY_SOCKET": "@" + name},
                                stdout=out, stderr=subprocess.STDOUT)
    return proc, notify


def _proc_cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _proc_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def _wait_ready(sock: socket.socket, proc: subprocess.Popen[bytes], timeout: float, what: str = "coop-ego") -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sock.settimeout(max(0.05, deadline - time.monotonic()))
        try:
            if b"READY=1" in sock.recv(4096):
                return
        except TimeoutError:
            break
    proc.kill()
    raise RuntimeError(f"{what} did not become ready")


def forecaster_settings(kind: str, model: str | None, samples: int, threads: int,
                        parts: bool = True) -> dict[str, object]:
    """The ego config's `forecaster` section for `kind` ("auto": lstm when ego/models/default.pt exists, else
    constant_velocity), its `model` file (None: the shipped one), MC `samples`, `threads` and `parts`."""
    if kind == "auto":
        kind = "lstm" if default_model_path("lstm").is_file() else "constant_velocity"
    out: dict[str, object] = {"kind": kind, "threads": threads, "n_samples": samples, "parts": parts}
    if model:
        out["model"] = str(Path(model).resolve())
    return out


def _health(session: object, site: str = SITE, ego: str = "ego1") -> dict[str, object]:
    for r in session.get(keys.health(site, ego), timeout=5.0):  # type: ignore[attr-defined]
        if r.ok is not None:
            return dict(json.loads(r.ok.payload.to_bytes()))
    return {}


def run_once(load: SiteLoad, agents: int, duration: float, keep: Path | None = None) -> RunResult:
    """One run of `agents` simulated agents for `duration` s (after WARMUP_S) into a fresh coop-ego; its files
    (ego config and log, recording) go to `keep` if given, else to a temporary folder removed afterwards."""
    with run_folder("coop-bench-load-", keep) as tmp:
        result = _run_in(tmp, load, agents, duration)
    result.kept = keep
    return result


class _SeenInput(msgspec.Struct):
    agent: str
    seq: int


class _Seen(msgspec.Struct):
    """What the bench reads of a ForecastBatch: its forecasts are counted, not read (json.loads took 270 ms
    for a tick's 4000 forecasts, on the cores the ego it measures shares)."""

    tick: int
    sent_at: float
    model: str
    inputs: list[_SeenInput]
    forecasts: list[msgspec.Raw]


_SEEN = msgspec.json.Decoder(_Seen)


def _run_in(tmp: Path, load: SiteLoad, agents: int, duration: float) -> RunResult:
    """run_once in the folder `tmp`."""
    names = agent_names(agents)
    endpoint = _free_endpoint()
    ego_config(tmp / "ego.yaml", names, endpoint, tmp, load.forecaster, load.budget_ms)
    ego, notify = spawn_notified([sys.executable, "-m", "ego.daemon", "--config", str(tmp / "ego.yaml")],
                                 tmp / "ego.log")
    result = RunResult(agents, load.tracks, duration)
    forecasts: list[tuple[float, int, float, int, str, list[list[object]]]] = []
    lock = threading.Lock()

    def on_forecast(sample: object) -> None:
        d = _SEEN.decode(sample.payload.to_bytes())  # type: ignore[attr-defined]
        with lock:
            forecasts.append((time.time(), d.tick, d.sent_at, len(d.forecasts), d.model,
                              [[i.agent, i.seq] for i in d.inputs]))

    try:
        _wait_ready(notify, ego, 120.0)
        n_pub = max(1, min(load.publishers, agents))
        per = math.ceil(agents / n_pub)
        pubs = []
        end_at = time.time() + PUBLISHERS_START_S + WARMUP_S + duration  # one last tick for every publisher
        for k in range(n_pub):
            first, count = k * per, min(per, agents - k * per)
            out = tmp / f"sent-{k}.json"
            code = ("import sys; from pathlib import Path; from ego.bench.load import publish_agents; "
                    f"publish_agents({endpoint!r}, {first}, {count}, {load.tracks}, {WARMUP_S + duration}, "
                    f"Path({str(out)!r}), end_at={end_at!r})")
            pubs.append((subprocess.Popen([sys.executable, "-c", code], cwd=PROJECT_ROOT, stdout=subprocess.PIPE), out))
        for p, _ in pubs:
            assert p.stdout is not None
            p.stdout.readline()  # "up"
        measure_from = time.time() + WARMUP_S
        flooder = None
        with open_session(BusConfig(connect=[endpoint])) as session:
            session.declare_subscriber(keys.forecasts(SITE, "ego1"), on_forecast)
            time.sleep(WARMUP_S)
            if load.flood > 0:
                who = names[-1] if load.impersonate else None
                code = ("import json; from ego.bench.load import flood; "
                        f"print(json.dumps(flood({endpoint!r}, {load.flood}, {duration}, impersonate={who!r})))")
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
    published = [json.loads(out.read_text()) for _, out in pubs]
    sent = [tuple(x) for p in published for x in p["sent"]]
    spread = [x for p in published for x in p["spread_ms"]]
    result.publish_delay_ms = {"p50": float(np.percentile(spread, 50)), "p99": float(np.percentile(spread, 99))}
    sent_ticks = sorted({t for _, _, t in sent})
    recorded = set()
    files = sorted(tmp.glob(f"{SITE}-ego1-*.mcap"))
    result.mcap_mb_per_min = sum(f.stat().st_size for f in files) / 1e6 / ((WARMUP_S + duration) / 60.0)
    stopped = [line for line in (tmp / "ego.log").read_text(errors="replace").splitlines() if "ego stopped: {" in line]
    if stopped:
        result.unrecorded_at_stop = int(json.loads(stopped[-1].split("ego stopped: ", 1)[1]).get("unrecorded_at_stop", 0))
    for path in files:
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
    victim = names[-1] if load.flood > 0 and load.impersonate else None  # its key is flooded: judged apart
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
