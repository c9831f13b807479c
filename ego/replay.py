"""Offline replay: the ego pipeline run on a recording, deterministically.

If the recording holds the live ego's forecasts, each of their ticks is replayed with exactly the batches
the live ego used (the `inputs` list of each ForecastBatch: (agent, seq) for the batch's tick, among the
batches recorded under their agent's key), so the replay reproduces the live forecasts. Valid batches the
live ego did not use (late, duplicate, from the future) are recorded apart (`keys.unused`) and never replayed.
Otherwise every tick found in the agents' tracks is processed in order with all its batches.
"""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

from ego.budget import BudgetPlan
from ego.config import EgoConfig
from ego.forecast.registry import make_forecaster
from ego.pipeline import EgoPipeline
from ego.pose_registry import PoseEntry, registry_from_config
from shared import keys
from shared.errors import CoopError, MessageError
from shared.recording import Recorder, check_mcap, read_records
from shared.wire import TRACK_BATCH, ForecastBatch, PoseEstimate, TrackBatch, decode, encode


def load_recording(path: Path, cfg: EgoConfig) -> tuple[dict[tuple[str, int, int], TrackBatch], list[ForecastBatch], list[PoseEstimate]]:
    """Valid track batches recorded under their agent's key (not those the live ego marked unused:
    `keys.unused`), by (agent, seq, tick), the first of each in file order as the live ego took the first;
    this ego's forecasts and poses, in file order."""
    batches: dict[tuple[str, int, int], TrackBatch] = {}
    forecasts: list[ForecastBatch] = []
    poses: list[PoseEstimate] = []
    agents = set(cfg.agents)
    for rec in read_records(path, recover=True):
        try:
            k = keys.parse(rec.topic)
            if k is not None and k.publisher == "agent" and k.leaf == TRACK_BATCH.leaf and k.name in agents:
                b = decode(rec.data, TrackBatch, agents)
                batches.setdefault((b.header.sender, b.header.seq, b.header.tick), b)
            elif rec.topic == keys.forecasts(cfg.site, cfg.name):
                forecasts.append(decode(rec.data, ForecastBatch))
            elif rec.topic == keys.poses(cfg.site, cfg.name):
                poses.append(decode(rec.data, PoseEstimate))
        except MessageError:
            continue
    return batches, forecasts, poses


def used_batches(batches: dict[tuple[str, int, int], TrackBatch], fb: ForecastBatch) -> dict[str, TrackBatch]:
    """agent -> the batch a live ForecastBatch `fb` used of it: its (agent, seq) in `fb.inputs`, for the
    tick of `fb` (a batch with the same seq for another tick was not the one used)."""
    tick = fb.header.tick
    return {a: batches[(a, s, tick)] for a, s in fb.inputs if (a, s, tick) in batches}


def check_output(log_path: Path, out_path: Path, force: bool = False) -> None:
    """CoopError if writing `out_path` would destroy a recording: it is `log_path` (the same file, by any name or
    link), or it exists and `force` is not given, or it is a directory."""
    if out_path.is_dir():
        raise CoopError(f"--out {out_path}: is a directory, expected an MCAP file to write")
    if out_path.exists():
        if log_path.exists() and out_path.samefile(log_path):
            raise CoopError(f"--out {out_path}: is the input recording {log_path}; replaying must not overwrite it")
        if not force:
            raise CoopError(f"--out {out_path}: exists; give --force to replace it, or another file")


def replay_file(cfg: EgoConfig, log_path: Path, out_path: Path, force: bool = False) -> int:
    """Run the pipeline over `log_path`, write this ego's forecasts to `out_path` (see `check_output`; the file
    appears once complete); returns ticks processed. CoopError if the input is no MCAP file or holds no track
    batches of this ego's agents, or the output would destroy a file."""
    check_mcap(log_path)
    check_output(log_path, out_path, force)
    batches, live, poses = load_recording(log_path, cfg)
    if not batches:
        raise CoopError(f"{log_path}: no valid track batches of agents {', '.join(cfg.agents)} on site {cfg.site}: "
                        "nothing to replay")
    registry = registry_from_config(cfg)
    # The live ego published a pose after processing the tick in its header: it took effect from the next
    # tick on. Apply each recorded pose at the same point, so replayed ticks see the poses live ticks saw.
    pending_poses = sorted((p for p in poses if p.camera != cfg.camera), key=lambda p: (p.header.tick, p.header.seq))
    if live and live[0].regions is None:
        # the live ego published no regions (calibration.regions off, or a recording older than them): nor
        # does the replay, which reproduces it
        cfg = replace(cfg, calibration=replace(cfg.calibration, regions=False))
    elif live and live[0].regions is not None and live[0].regions.online != cfg.calibration.enabled:
        cfg = replace(cfg, calibration=replace(cfg.calibration, enabled=live[0].regions.online))
    fc = cfg.forecaster
    pipeline = EgoPipeline(cfg, make_forecaster(fc.kind, fc.model, fc.n_samples, fc.threads, fc.parts), registry)
    if live:
        # each tick with exactly the batches and the budget plan (samples, tracks served) the live ego used
        plan: list[tuple[int, dict[str, TrackBatch], BudgetPlan | None]] = [
            (fb.header.tick, used_batches(batches, fb), BudgetPlan.from_batch(fb)) for fb in live
        ]
        pipeline.seq = live[0].header.seq
    else:
        by_tick: dict[int, dict[str, TrackBatch]] = {}
        for (agent, _, tick), b in batches.items():  # file order: the first of an (agent, tick) is kept
            by_tick.setdefault(tick, {}).setdefault(agent, b)
        plan = [(tick, dict(sorted(b.items())), None) for tick, b in sorted(by_tick.items())]
    out_path.parent.mkdir(parents=True, exist_ok=True)
    inf = float("inf")  # one file, renamed to out_path once complete
    rec = Recorder(out_path.parent, prefix=f".{out_path.stem}", rotate_bytes=inf, rotate_s=inf, fsync=False)
    topic = keys.forecasts(cfg.site, cfg.name)
    for tick, tick_batches, budget_plan in plan:
        while pending_poses and pending_poses[0].header.tick < tick:
            p = pending_poses.pop(0)
            registry.set(p.camera, PoseEntry(p.R, p.t, p.source, p.rot_std_deg, p.trans_std_m, p.inliers, p.residual),
                         persist=False)
        result = pipeline.process_tick(tick, tick_batches, plan=budget_plan)
        rec.write(topic, encode(result.batch), log_time_ns=tick * 400_000_000)
    rec.close()
    if rec.path is not None and rec.path != out_path:
        rec.path.replace(out_path)
    return len(plan)


_SENT_AT = re.compile(rb'"sent_at":[-+.0-9eE]+,')


def unstamped(data: bytes) -> bytes:
    """A message's wire bytes with its header's `sent_at` (the wall clock at publish, the one field a replay
    cannot reproduce) set to 0; ValueError if `data` has no header sent_at. The header leads every message,
    so the first `"sent_at":` is its own."""
    out, n = _SENT_AT.subn(b'"sent_at":0,', data, count=1)
    if n != 1:
        raise ValueError(f"no header sent_at in {data[:120]!r}")
    return out


def forecasts_equal(a: ForecastBatch, b: ForecastBatch) -> bool:
    """Every field the same, exactly as on the wire, but the header's `sent_at`: the two batches encode to
    the same bytes once their sent_at agree."""
    return unstamped(encode(a)) == unstamped(encode(b))
