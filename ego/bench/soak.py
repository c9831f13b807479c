"""Days of running in an hour: the demo site plus a load of simulated agents at N x clock speed (`coop soak`).

`run_soak` starts the demo's coop-ego (configs/ego.yaml, its recording rotated every `rotate_s` wall
seconds, without the scene channels) and its two coop-agents with a shared simulated clock running `speed` times faster than the wall,
plus `load_agents` simulated agents of `load_tracks` pedestrians each (ego/bench/load.py's publisher, on the
same clock), all on loopback. Every `sample_s` it reads, for each process, the resident memory, open file
descriptors, open sockets (the Zenoh links among them) and threads from /proc, and the ego's health
counters. At the end it stops everything and opens every rotated recording strictly (a file that needs
recovery counts as unreadable). Growth is the last tenth of the samples against the first tenth after the
warm-up, so a start-up cost is not mistaken for a leak.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from ego.bench.load import _health, agent_names, agent_offset
from shared.bus import free_loopback_port, open_session
from shared.config import BusConfig
from shared.paths import PROJECT_ROOT
from shared.programs import program_argv
from shared.recording import read_records
from shared.run_folder import run_folder

SITE = "demo"
PROCESSES = ("ego", "cam1", "cam2", "load")
WARMUP_SAMPLES = 2  # not compared: the forecaster's first calls, the first recording chunk


@dataclass
class Sample:
    wall_s: float  # since the start
    sim_h: float  # simulated hours since the start
    rss_mb: dict[str, float]
    fds: dict[str, int]
    sockets: dict[str, int]
    threads: dict[str, int]
    counters: dict[str, int]


@dataclass
class SoakResult:
    speed: float
    samples: list[Sample] = field(default_factory=list)
    files: list[tuple[str, int, bool]] = field(default_factory=list)  # (name, messages, readable strictly)
    exit_codes: dict[str, int] = field(default_factory=dict)
    final_counters: dict[str, int] = field(default_factory=dict)  # the ego's last log line ("ego stopped: {...}")

    def growth(self, what: str, proc: str) -> tuple[float, float]:
        """(early, late) median of `what` ("rss_mb", "fds", "sockets", "threads") of `proc`: the first and
        the last tenth of the samples after the warm-up."""
        s = self.samples[WARMUP_SAMPLES:] or self.samples
        k = max(1, len(s) // 10)
        values = [float(getattr(x, what)[proc]) for x in s]
        return float(np.median(values[:k])), float(np.median(values[-k:]))


def _proc_figures(pid: int) -> tuple[float, int, int, int]:
    """RSS (MB), open fds, open sockets, threads of process `pid`."""
    rss = threads = 0.0
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            rss = int(line.split()[1]) / 1024
        elif line.startswith("Threads:"):
            threads = int(line.split()[1])
    fds = sockets = 0
    for fd in os.listdir(f"/proc/{pid}/fd"):
        fds += 1
        try:
            sockets += os.readlink(f"/proc/{pid}/fd/{fd}").startswith("socket:")
        except OSError:  # closed meanwhile
            pass
    return rss, fds, sockets, int(threads)


def soak_ego_config(path: Path, names: list[str], record_dir: Path, rotate_s: float,
                    forecaster: str | None = None) -> None:
    """configs/ego.yaml with the load's agents added (surveyed poses: each agent's walkers in a square of its
    own, away from the demo's), its recording in `record_dir`, rotated every `rotate_s` s, and `forecaster`
    as forecaster.kind (None: the file's)."""
    cfg = yaml.safe_load((PROJECT_ROOT / "configs" / "ego.yaml").read_text())
    if forecaster:
        cfg["forecaster"]["kind"] = forecaster
    cfg["agents"] = [*cfg["agents"], *names]
    cfg["poses"] = {n: {"rpy_deg": [0, 0, 0], "t": list(agent_offset(i + 1))} for i, n in enumerate(names)}
    # without the Foxglove scene channels: building them costs tens of ms a tick at 100 pedestrians (README,
    # "Viewing a recording"), more than a tick lasts at 10x; `coop export-scene` adds them afterwards
    cfg["recording"].update(dir=str(record_dir), rotate_s=rotate_s, scene=False)
    cfg["state_dir"] = str(record_dir / "state")
    path.write_text(yaml.safe_dump(cfg))


def run_soak(duration_s: float, speed: float, load_agents: int, load_tracks: int, rotate_s: float,
             sample_s: float, out_dir: Path | None = None, on_sample: object = None,
             forecaster: str | None = None) -> SoakResult:
    """One soak of `duration_s` wall seconds (module docstring); `on_sample(sample)` is called as each comes.
    Its files (configs, logs, recordings) go to `out_dir` if given, else to a temporary folder removed after."""
    with run_folder("coop-soak-", out_dir) as tmp:
        return _soak_in(tmp, duration_s, speed, load_agents, load_tracks, rotate_s, sample_s, on_sample, forecaster)


def _soak_in(tmp: Path, duration_s: float, speed: float, load_agents: int, load_tracks: int, rotate_s: float,
             sample_s: float, on_sample: object, forecaster: str | None) -> SoakResult:
    """run_soak in the folder `tmp`."""
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    epoch = time.time()
    names = [f"load{n}" for n in agent_names(load_agents)]  # as publish_agents names them with prefix "load"
    soak_ego_config(tmp / "ego.yaml", names, tmp / "rec", rotate_s, forecaster)
    clock = ["--clock-speed", str(speed), "--clock-epoch", repr(epoch)]
    logs = {p: (tmp / f"{p}.log").open("wb") for p in PROCESSES}
    procs: dict[str, subprocess.Popen[bytes]] = {}
    result = SoakResult(speed)
    try:
        procs["ego"] = subprocess.Popen([*program_argv("coop-ego"), "--config", str(tmp / "ego.yaml"), "--listen",
                                         endpoint, *clock], stdout=logs["ego"], stderr=subprocess.STDOUT)
        with open_session(BusConfig(connect=[endpoint])) as session:  # the agents start once the ego is up
            deadline = time.time() + 180.0
            while not _health(session, SITE, "ego1") and time.time() < deadline and procs["ego"].poll() is None:
                time.sleep(0.5)
        for cam in ("cam1", "cam2"):
            procs[cam] = subprocess.Popen([*program_argv("coop-agent"), "--camera", cam, "--connect", endpoint,
                                           *clock], stdout=logs[cam], stderr=subprocess.STDOUT)
        code = ("from pathlib import Path; from ego.bench.load import publish_agents; "
                f"publish_agents({endpoint!r}, 0, {load_agents}, {load_tracks}, {duration_s + 60}, "
                f"Path({str(tmp / 'sent.json')!r}), speed={speed}, epoch={epoch!r}, site={SITE!r}, "
                f"prefix='load')")
        procs["load"] = subprocess.Popen([sys.executable, "-c", code], cwd=PROJECT_ROOT, stdout=logs["load"],
                                         stderr=subprocess.STDOUT)
        start = time.time()
        with open_session(BusConfig(connect=[endpoint])) as session:
            while (now := time.time()) - start < duration_s:
                time.sleep(min(sample_s, max(0.0, start + duration_s - now)))
                if any(p.poll() is not None for p in procs.values()):
                    break
                figs = {name: _proc_figures(p.pid) for name, p in procs.items()}
                counters = _health(session, SITE, "ego1").get("counters", {})
                assert isinstance(counters, dict)
                s = Sample(time.time() - start, (time.time() - start) * speed / 3600,
                           {k: v[0] for k, v in figs.items()}, {k: v[1] for k, v in figs.items()},
                           {k: v[2] for k, v in figs.items()}, {k: v[3] for k, v in figs.items()}, dict(counters))
                result.samples.append(s)
                if callable(on_sample):
                    on_sample(s)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
        for name, p in procs.items():
            try:
                status = p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
                status = -9
            if name != "load":  # the load runs until it is terminated; the daemons must exit cleanly
                result.exit_codes[name] = status
        for f in logs.values():
            f.close()
    stopped = [x for x in (tmp / "ego.log").read_text(errors="replace").splitlines() if "ego stopped: {" in x]
    if stopped:
        result.final_counters = json.loads(stopped[-1].split("ego stopped: ", 1)[1])
    for path in sorted((tmp / "rec").glob("*.mcap")):
        try:
            n = sum(1 for _ in read_records(path))
            result.files.append((path.name, n, True))
        except Exception:  # noqa: BLE001 - any failure to read the file strictly is what is reported
            result.files.append((path.name, sum(1 for _ in read_records(path, recover=True)), False))
    return result


def sample_line(s: Sample) -> str:
    c = s.counters
    return (f"{s.wall_s:7.0f} s ({s.sim_h:5.2f} h simulated)  ego RSS {s.rss_mb['ego']:6.1f} MB, fds "
            f"{s.fds['ego']}, sockets {s.sockets['ego']}, threads {s.threads['ego']}; ticks {c.get('ticks', 0)}, "
            f"skipped {c.get('ticks_skipped', 0)}, late {c.get('late', 0)}, degraded "
            f"{c.get('budget_degraded_ticks', 0)}, forecasts {c.get('forecasts', 0)}")


def report(r: SoakResult) -> None:
    """The growth table, the missed ticks and the recordings."""
    print(f"\nsoak at {r.speed:g}x: {len(r.samples)} samples over {r.samples[-1].wall_s:.0f} s wall "
          f"({r.samples[-1].sim_h:.2f} h simulated); exit codes {r.exit_codes}")
    print("  process  RSS MB early -> late   fds   sockets   threads")
    for proc in PROCESSES:
        cells = []
        for what, fmt in (("rss_mb", "{:.1f}"), ("fds", "{:.0f}"), ("sockets", "{:.0f}"), ("threads", "{:.0f}")):
            a, b = r.growth(what, proc)
            cells.append(f"{fmt.format(a)} -> {fmt.format(b)}")
        print(f"  {proc:7s}  " + "   ".join(cells))
    first, last = r.samples[min(WARMUP_SAMPLES, len(r.samples) - 1)].counters, r.samples[-1].counters
    d = {k: last.get(k, 0) - first.get(k, 0) for k in ("ticks", "ticks_skipped", "late", "budget_degraded_ticks",
                                                       "forecasts", "dropped_queue_full")}
    print("  after the warm-up: " + ", ".join(f"{k} {v}" for k, v in d.items()))
    print(f"  at stop: recorded {r.final_counters.get('recorded', 0)} messages, "
          f"{r.final_counters.get('unrecorded_at_stop', 0)} received but not recorded")
    bad = [f for f in r.files if not f[2]]
    print(f"  recordings: {len(r.files)} files, {sum(f[1] for f in r.files)} messages, "
          f"{len(r.files) - len(bad)} readable strictly" + (f"; NOT: {', '.join(f[0] for f in bad)}" if bad else ""))
