"""One site, several egos, two Zenoh routers: does an ego's load follow its neighbourhood or the site?
(`coop bench-load --egos N`)

`run_site` starts two redundant routers (`coop router` with deploy/zenoh/router-a.json5 and router-b.json5,
each dialling the other, on loopback), `egos` coop-ego processes in client mode (client-redundant.json5,
both routers listed), ego k forecasting for agents k * per .. (k + 1) * per - 1, and publisher processes
that simulate all agents as `coop bench-load` does (ego/bench/load.py), also as clients of both routers.
Each ego subscribes as its config says: `subscribe: agents` (its own agents' tracks only: the routers bring it
its neighbourhood) or `subscribe: site` (everything under coop/<site>/**: it drops the other egos' agents
in its Zenoh callback, counted as unknown senders). Measured per ego, side by side: CPU (% of one core),
peak RSS, tick latency p50/p99, ticks without a forecast, messages the bus delivered to it, its agents'
batches used and recorded; and the routers' CPU.
"""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ego.bench.load import (
    SITE,
    WARMUP_S,
    ZENOH_DIR,
    _health,
    _proc_cpu_s,
    _proc_rss_mb,
    _wait_ready,
    agent_names,
    agent_offset,
    spawn_notified,
)
from shared import keys
from shared.bus import free_loopback_port, open_session
from shared.config import BusConfig
from shared.paths import PROJECT_ROOT
from shared.recording import read_records
from shared.run_folder import run_folder
from shared.timegrid import time_of


@dataclass
class EgoFigures:
    """What one ego of a run measured (module docstring)."""

    name: str
    agents: int
    cpu_pct: float = 0.0
    rss_mb: float = 0.0
    latency_ms: dict[str, float] = field(default_factory=dict)
    ticks: int = 0
    ticks_missing: int = 0
    forecasts_per_tick: float = 0.0
    delivered: int = 0  # messages its Zenoh callback was handed (its own agents' and, with `site`, others')
    unknown_dropped: int = 0  # of those, tracks of agents not its own and outputs of egos not its peers (unread)
    sent: int = 0  # its agents' batches sent in the window
    used: int = 0
    recorded: int = 0


@dataclass
class SiteRun:
    egos: list[EgoFigures]
    subscribe: str
    tracks: int
    duration_s: float
    router_cpu_pct: list[float] = field(default_factory=list)
    kept: Path | None = None  # where the run's files were kept (None: removed with their temporary folder)


def _spawn_router(tmp: Path, name: str, listen: str, peer: str) -> tuple[subprocess.Popen[bytes], socket.socket]:
    proc, notify = spawn_notified([sys.executable, "-m", "shared.cli", "router", "--config",
                                   str(ZENOH_DIR / f"{name}.json5"), "--listen", listen, "--connect", peer],
                                  tmp / f"{name}.log")
    _wait_ready(notify, proc, 60.0, name)
    return proc, notify


def _ego_config(path: Path, k: int, names: list[str], routers: list[str], record_dir: Path, subscribe: str,
                forecaster: dict[str, object]) -> None:
    cfg = {
        "site": SITE, "name": f"ego{k}", "camera": names[0], "agents": names, "subscribe": subscribe,
        "poses": {n: {"rpy_deg": [0, 0, 0], "t": list(agent_offset(i))} for i, n in enumerate(names) if i},
        "bus": {"mode": "client", "zenoh_config": str(ZENOH_DIR / "client-redundant.json5"), "connect": routers},
        "forecaster": forecaster, "pose_recovery": {"enabled": False},
        "recording": {"dir": str(record_dir)}, "state_dir": str(record_dir / "state"),
    }
    path.write_text(json.dumps(cfg))


def _counters(session: object, ego: str) -> dict[str, int]:
    counters = _health(session, SITE, ego).get("counters", {})
    return dict(counters) if isinstance(counters, dict) else {}


def run_site(egos: int, agents_per_ego: int, tracks: int, duration: float, subscribe: str = "agents",
             forecaster: dict[str, object] | None = None, publishers: int = 2, keep: Path | None = None) -> SiteRun:
    """One run: two routers, `egos` egos of `agents_per_ego` agents each, `tracks` pedestrians per agent,
    `duration` s measured after WARMUP_S; the egos' `subscribe` setting and `forecaster` section. The run's
    files (configs, logs, recordings) go to `keep` if given, else to a temporary folder removed afterwards."""
    with run_folder("coop-bench-egos-", keep) as tmp:
        run = _run_in(tmp, egos, agents_per_ego, tracks, duration, subscribe, forecaster or {"kind": "constant_velocity"},
                      publishers)
    run.kept = keep
    return run


def _run_in(tmp: Path, egos: int, agents_per_ego: int, tracks: int, duration: float, subscribe: str,
            forecaster: dict[str, object], publishers: int) -> SiteRun:
    """run_site in the folder `tmp`."""
    routers = [f"tcp/127.0.0.1:{free_loopback_port()}", f"tcp/127.0.0.1:{free_loopback_port()}"]
    all_names = agent_names(egos * agents_per_ego)
    groups = [all_names[k * agents_per_ego:(k + 1) * agents_per_ego] for k in range(egos)]
    run = SiteRun([EgoFigures(f"ego{k}", agents_per_ego) for k in range(egos)], subscribe, tracks, duration)
    forecasts: dict[str, list[tuple[int, float, int, list[tuple[str, int]]]]] = {f.name: [] for f in run.egos}
    lock = threading.Lock()

    def on_forecast(sample: object) -> None:
        d = json.loads(sample.payload.to_bytes())  # type: ignore[attr-defined]
        with lock:
            forecasts[d["sender"]].append((d["tick"], d["sent_at"], len(d["forecasts"]),
                                           [(i["agent"], i["seq"]) for i in d["inputs"]]))

    with ExitStack() as stack:
        procs: list[subprocess.Popen[bytes]] = []

        def cleanup() -> None:
            for p in procs:
                if p.poll() is None:
                    p.terminate()
            for p in procs:
                try:
                    p.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    p.kill()

        stack.callback(cleanup)
        ra, na = _spawn_router(tmp, "router-a", routers[0], routers[1])
        procs.append(ra)
        rb, nb = _spawn_router(tmp, "router-b", routers[1], routers[0])
        procs.append(rb)
        stack.callback(na.close)
        stack.callback(nb.close)
        ego_procs = []
        for k, names in enumerate(groups):
            d = tmp / f"ego{k}"
            d.mkdir()
            _ego_config(d / "ego.yaml", k, names, routers, d, subscribe, forecaster)
            p, notify = spawn_notified([sys.executable, "-m", "ego.daemon", "--config", str(d / "ego.yaml")],
                                       d / "ego.log")
            stack.callback(notify.close)
            procs.append(p)
            ego_procs.append((p, notify))
        for p, notify in ego_procs:
            _wait_ready(notify, p, 120.0)
        n_pub = max(1, min(publishers, len(all_names)))
        per = math.ceil(len(all_names) / n_pub)
        pubs = []
        for j in range(n_pub):
            first, count = j * per, min(per, len(all_names) - j * per)
            out = tmp / f"sent-{j}.json"
            code = ("from pathlib import Path; from ego.bench.load import publish_agents; "
                    f"publish_agents({routers!r}, {first}, {count}, {tracks}, {WARMUP_S + duration}, "
                    f"Path({str(out)!r}), mode='client')")
            pp = subprocess.Popen([sys.executable, "-c", code], cwd=PROJECT_ROOT, stdout=subprocess.PIPE)
            procs.append(pp)
            pubs.append((pp, out))
        for pp, _ in pubs:
            assert pp.stdout is not None
            pp.stdout.readline()  # "up"
        measure_from = time.time() + WARMUP_S
        bus = BusConfig(mode="client", zenoh_config=str(ZENOH_DIR / "client-redundant.json5"), connect=routers)
        with open_session(bus) as session:
            session.declare_subscriber(keys.ego_key(SITE, "*", "forecasts"), on_forecast)
            time.sleep(WARMUP_S)
            before = [_counters(session, f.name) for f in run.egos]
            watched = [p for p, _ in ego_procs] + [ra, rb]
            cpu0, t0 = [_proc_cpu_s(p.pid) for p in watched], time.monotonic()
            rss = [0.0] * len(ego_procs)
            while any(pp.poll() is None for pp, _ in pubs):
                time.sleep(1.0)
                rss = [max(r, _proc_rss_mb(p.pid)) for r, (p, _) in zip(rss, ego_procs)]
            elapsed = time.monotonic() - t0
            cpu = [100.0 * (_proc_cpu_s(p.pid) - c) / elapsed for p, c in zip(watched, cpu0)]
            time.sleep(1.0)
            after = [_counters(session, f.name) for f in run.egos]
        for f, c, r, b, a in zip(run.egos, cpu, rss, before, after):
            f.cpu_pct, f.rss_mb = c, r
            delta = {k: v - b.get(k, 0) for k, v in a.items()}
            f.delivered = delta.get("queued", 0) + delta.get("rejected_unknown_sender", 0)
            f.unknown_dropped = delta.get("rejected_unknown_sender", 0)
        run.router_cpu_pct = cpu[len(ego_procs):]
    sent = [tuple(x) for _, out in pubs for x in json.loads(out.read_text())["sent"]]
    sent_ticks = sorted({t for _, _, t in sent})
    window = {t for t in sent_ticks[:-1] if time_of(t) >= measure_from}
    for f, names in zip(run.egos, groups):
        mine = {(a, s) for a, s, t in sent if t in window and a in set(names)}
        fc = [x for x in forecasts[f.name] if x[0] in window]
        f.ticks, f.ticks_missing = len(window), len(window - {x[0] for x in fc})
        lat = np.array([(x[1] - time_of(x[0])) * 1e3 for x in fc]) if fc else np.array([np.nan])
        f.latency_ms = {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99))}
        f.forecasts_per_tick = float(np.mean([x[2] for x in fc])) if fc else 0.0
        f.sent = len(mine)
        f.used = len(mine & {tuple(i) for x in fc for i in x[3]})
        recorded = set()
        for path in sorted((tmp / f.name).glob(f"{SITE}-{f.name}-*.mcap")):
            for rec in read_records(path, recover=True):
                if rec.topic.endswith("/tracks"):
                    d = json.loads(rec.data)
                    recorded.add((d["sender"], d["seq"]))
        f.recorded = len(mine & recorded)
    return run


def report(run: SiteRun) -> None:
    """Prints one run's figures, one row per ego."""
    n = sum(f.agents for f in run.egos)
    print(f"{len(run.egos)} ego(s) x {run.egos[0].agents} agents x {run.tracks} tracks ({n} agents, "
          f"{n * 2.5:.0f} batches/s on the site) for {run.duration_s:.0f} s, subscribe: {run.subscribe}, "
          f"through 2 routers (CPU {', '.join(f'{c:.0f} %' for c in run.router_cpu_pct)} of a core)")
    print("  ego    agents  CPU %  RSS MB  latency p50/p99 ms  ticks missing  forecasts/tick  delivered/s  "
          "unknown dropped/s  used  recorded")
    for f in run.egos:
        print(f"  {f.name:5s}  {f.agents:6d}  {f.cpu_pct:5.0f}  {f.rss_mb:6.0f}  {f.latency_ms['p50']:8.0f} / "
              f"{f.latency_ms['p99']:<6.0f}  {f.ticks_missing:5d} of {f.ticks:<4d}  {f.forecasts_per_tick:14.0f}  "
              f"{f.delivered / run.duration_s:11.0f}  {f.unknown_dropped / run.duration_s:17.0f}  "
              f"{f.used / max(f.sent, 1):.4f}  {f.recorded / max(f.sent, 1):.4f}")

