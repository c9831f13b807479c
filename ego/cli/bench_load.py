"""a site's traffic (50 agents x 20 tracks) into one real coop-ego: latency, CPU, degradation, largest real-time site

`coop bench-load`: `ego.bench.load.run_once` runs a whole site's traffic into one real coop-ego process, in
real time, on loopback, and this prints what it measured: tick latency p50/p99, forecasts per tick, ticks
without a forecast, how often and how far the ego degraded (its budget), ego CPU and peak RSS, batches
recorded vs sent. `--sweep` repeats shorter runs with more agents until one does not keep up, and reports
the largest site that did. `--flood RATE` adds a hostile sender at RATE messages/s during the run.
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

from ego.bench import multi_ego
from ego.bench.load import RunResult, SiteLoad, forecaster_settings, run_once
from ego.forecast.registry import FORECASTERS
from shared.timegrid import STEP_S


def report(r: RunResult, full_tracks: int) -> None:
    """Prints one run's figures; `full_tracks`: pedestrians per agent."""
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
    print(f"  recorder: {r.recorded} of {r.sent} batches sent are in the MCAP ({r.recorded / max(r.sent, 1):.4f}), "
          f"{r.mcap_mb_per_min:.1f} MB/min; not recorded at stop (counted): {r.unrecorded_at_stop}")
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
    if r.kept is not None:
        print(f"  kept the run's files (ego config and log, recording) in {r.kept}")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--agents", type=int, default=50, help="simulated agents of the site (default 50)")
    p.add_argument("--tracks", type=int, default=20, help="pedestrians per agent")
    p.add_argument("--duration", type=float, default=60.0, help="seconds of traffic")
    p.add_argument("--forecaster", choices=["auto", *FORECASTERS], default="auto",
                   help="auto: lstm with ego/models/default.pt when it exists, else constant_velocity")
    p.add_argument("--model", default=None, help="TorchScript file for --forecaster lstm")
    p.add_argument("--samples", type=int, default=50, help="MC samples per pedestrian (lstm)")
    p.add_argument("--threads", type=int, default=2, help="torch threads of the ego (lstm)")
    p.add_argument("--one-call", action="store_true",
                   help="forecaster.parts false: the LSTM's call on --threads torch threads, not in parts")
    p.add_argument("--budget-ms", type=float, default=None, help="budget.tick_budget_ms (default: the config's)")
    p.add_argument("--publishers", type=int, default=1, help="processes the simulated agents are spread over")
    p.add_argument("--flood", type=float, default=0.0, help="hostile messages per second during the run")
    p.add_argument("--impersonate", action="store_true", help="the flood also sends garbage on a real agent's key")
    p.add_argument("--egos", type=int, default=0,
                   help="instead: the --agents split over this many egos behind two routers, against one ego "
                        "with all of them (ego/bench/multi_ego.py)")
    p.add_argument("--sweep", action="store_true", help="then grow the site until the ego stops keeping up")
    p.add_argument("--sweep-duration", type=float, default=20.0, help="with --sweep: seconds of each run (default 20)")
    p.add_argument("--sweep-factor", type=float, default=1.5,
                   help="with --sweep: agents grow by this factor from run to run (default 1.5)")
    p.add_argument("--keep", default=None, metavar="DIR",
                   help="keep each run's files (ego config and log, recording) in a folder of DIR; by default "
                        "they go to a temporary folder that is removed after the run")


def run_egos(args: argparse.Namespace, fc: dict[str, object]) -> int:
    """--egos: one ego with every agent, then the agents split over --egos egos subscribing to their own
    agents, then the same egos subscribing to the whole site; all through two routers, one after the other."""
    per, rest = divmod(args.agents, args.egos)
    if rest or per < 1:
        raise SystemExit(f"--agents {args.agents} must split evenly over --egos {args.egos}")
    for egos, subscribe in ((1, "agents"), (args.egos, "agents"), (args.egos, "site")):
        keep = Path(args.keep) / f"{egos}-egos-{subscribe}" if args.keep else None
        run = multi_ego.run_site(egos, args.agents // egos, args.tracks, args.duration, subscribe, fc,
                                 max(2, args.publishers), keep)
        multi_ego.report(run)
        if run.kept is not None:
            print(f"  kept the run's files in {run.kept}")
    return 0


def run(args: argparse.Namespace) -> int:
    fc = forecaster_settings(args.forecaster, args.model, args.samples, args.threads, not args.one_call)
    if args.egos:
        return run_egos(args, fc)
    load = SiteLoad(args.tracks, fc, args.budget_ms, args.publishers, args.flood, args.impersonate)
    print(f"coop bench-load: forecaster {fc['kind']}" + (f" ({fc['n_samples']} samples, {fc['threads']} threads, "
                                                          + ("in parts)" if fc["parts"] else "one call)")
                                                        if fc["kind"] == "lstm" else "")
          + f", {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    def keep(agents: int) -> Path | None:
        return Path(args.keep) / f"{agents}-agents" if args.keep else None

    first = run_once(load, args.agents, args.duration, keep(args.agents))
    report(first, args.tracks)
    if not args.sweep:
        return 0 if first.keeps_up else 1
    results = [first]
    agents = args.agents
    while results[-1].keeps_up:
        agents = int(math.ceil(agents * args.sweep_factor))
        r = run_once(load, agents, args.sweep_duration, keep(agents))
        report(r, args.tracks)
        results.append(r)
    good = [r.agents for r in results if r.keeps_up]
    full = [r.agents for r in results if r.serves_everyone]
    print(f"largest site kept up in real time: {max(good) if good else 'none'} agents x {args.tracks} tracks "
          f"({(max(good) if good else 0) * args.tracks} pedestrians; {results[-1].agents} agents did not); "
          f"largest served in full: {max(full) if full else 'none (the budget degraded every size tried)'}")
    return 0
