"""`coop demo`: two simulated agents and the ego on loopback, with a live terminal view."""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from shared import keys
from shared.bus import free_loopback_port, open_session
from shared.config import CONFIG_DIR, BusConfig
from shared.errors import CoopError, MessageError
from shared.path_args import folder
from shared.programs import program_argv
from shared.timegrid import STEP_S
from shared.wire import FORECAST_BATCH, TRACK_BATCH, ForecastBatch, TrackBatch, decode


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=30.0, help="wall seconds to run (default 30; 0 = until Ctrl-C)")
    p.add_argument("--speed", type=float, default=1.0, help="simulated time runs this many times faster")
    p.add_argument("--record-dir", default="recordings",
                   help="where the ego writes its MCAP files; each run keeps its pose state in runs/<time>/ there")
    p.add_argument("--port", type=int, default=0, help="ego's TCP port on 127.0.0.1 (default: a free one)")
    p.add_argument("--forecaster", choices=["constant_velocity", "lstm"], default=None,
                   help="override the ego's forecaster (default: the built-in config's)")
    p.add_argument("--images", action="store_true",
                   help="agents render RGB-D frames and run the image pipeline (configs/agent-cam1-images.yaml)")
    p.add_argument("--no-view", action="store_true", help="print one line per second instead of a live table")


WAITING = "waiting for forecasts (8 observed steps = 3.2 s of history)"


def new_run_dir(record_dir: Path) -> Path:
    """A folder of its own for this run's pose state, `<record_dir>/runs/<UTC time>[-n]`, created here: a
    demo never picks up poses an earlier run left behind."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    for n in range(1000):
        run_dir = record_dir / "runs" / (stamp if n == 0 else f"{stamp}-{n}")
        try:
            run_dir.mkdir(parents=True)
            return run_dir
        except FileExistsError:
            continue
    raise CoopError(f"{record_dir / 'runs'}: no free run folder for {stamp}")


class View:
    """Keeps the latest tracks per camera and the latest forecasts, and renders them as text."""

    def __init__(self, site: str, ego_camera: str) -> None:
        self.site = site
        self.ego_camera = ego_camera
        self.tracks: dict[str, TrackBatch] = {}
        self.forecasts: ForecastBatch | None = None
        self.lock = threading.Lock()
        self.rejected = 0

    def on_sample(self, sample: object) -> None:
        key = str(sample.key_expr)  # type: ignore[attr-defined]
        data = sample.payload.to_bytes()  # type: ignore[attr-defined]
        try:
            if keys.leaf_of(key) == TRACK_BATCH.leaf:
                b = decode(data, TrackBatch)
                with self.lock:
                    self.tracks[b.header.sender] = b
            elif keys.leaf_of(key) == FORECAST_BATCH.leaf:
                f = decode(data, ForecastBatch)
                with self.lock:
                    self.forecasts = f
        except MessageError:
            self.rejected += 1

    def status_line(self, elapsed: float) -> str:
        """One line of the view without a terminal: what it waits for, or the forecasts' count."""
        with self.lock:
            f = self.forecasts
            cameras = ", ".join(sorted(self.tracks)) or "no camera yet"
        if f is None or not f.forecasts:
            return f"{elapsed:5.1f} s: {WAITING}; tracks from {cameras}"
        hidden = sum(not x.ego_sees for x in f.forecasts)
        return f"{elapsed:5.1f} s: {len(f.forecasts)} forecasts, {hidden} hidden from the ego"

    def render(self, elapsed: float) -> str:
        with self.lock:
            lines = [f"coop demo   site {self.site}   {elapsed:5.1f} s   (Ctrl-C to stop)", ""]
            for cam in sorted(self.tracks):
                b = self.tracks[cam]
                vis = sum(t.visible for t in b.tracks)
                role = " (ego)" if cam == self.ego_camera else ""
                lines.append(f"  {cam}{role:6s} tick {b.header.tick}: {len(b.tracks)} tracks, {vis} visible")
            f = self.forecasts
            if f is None:
                lines.append(f"\n  {WAITING}...")
                return "\n".join(lines)
            hidden = sum(not x.ego_sees for x in f.forecasts)
            lines += ["", f"  forecasts at tick {f.header.tick} ({f.model}): {len(f.forecasts)} pedestrians, "
                      f"{hidden} not seen by the ego camera", ""]
            lines.append("   gid  sources      ego sees   now (x, z) m      +4.8 s (x, z) m   rms error radius at +4.8 s")
            for x in f.forecasts:
                now = x.state[:2]
                end = x.means[-1]
                sig = float((x.covs[-1][0, 0] + x.covs[-1][1, 1]) ** 0.5)
                sees = "yes" if x.ego_sees else "HIDDEN"
                lines.append(f"  {x.gid:4d}  {','.join(x.sources):11s}  {sees:8s}  ({now[0]:6.2f},{now[1]:6.2f})"
                             f"   ({end[0]:6.2f},{end[1]:6.2f})   {sig:5.2f} m")
            return "\n".join(lines)


def wait_until_up(session: object, proc: subprocess.Popen[bytes], health_key: str, timeout_s: float) -> bool:
    """True once the daemon's health queryable answers; False if it exits or `timeout_s` passes first."""
    deadline = time.time() + timeout_s
    while time.time() < deadline and proc.poll() is None:
        if any(r.ok is not None for r in session.get(health_key, timeout=1.0)):  # type: ignore[attr-defined]
            return True
        time.sleep(0.2)
    return False


def say(text: str) -> None:
    """A line about what the demo is doing (before the view takes the screen)."""
    print(text, flush=True)


def run(args: argparse.Namespace) -> int:
    endpoint = f"tcp/127.0.0.1:{args.port or free_loopback_port()}"
    view_endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    epoch = time.time()
    record_dir = Path(args.record_dir).resolve()
    folder(record_dir, "--record-dir")
    run_dir = new_run_dir(record_dir)
    clock = ["--clock-speed", str(args.speed), "--clock-epoch", repr(epoch)]
    view = View("demo", "cam2")
    stopping = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stopping.set())
    signal.signal(signal.SIGTERM, lambda *_: stopping.set())
    tty = sys.stdout.isatty() and not args.no_view
    # Zenoh peers do not forward for each other: the view connects to the ego for the forecasts, and each
    # agent connects to the ego and to the view, so the view sees its tracks on a link of its own.
    with open_session(BusConfig(listen=[view_endpoint], connect=[endpoint])) as session:
        sub = session.declare_subscriber(keys.everything("demo"), view.on_sample)
        # configs/ego.yaml: the built-in ego with the Foxglove scene channels recorded
        ego_cmd = [*program_argv("coop-ego"), "--config", str(CONFIG_DIR / "ego.yaml"), "--listen", endpoint,
                   "--record-dir", str(record_dir), "--state-dir", str(run_dir / "state"), *clock]
        if args.forecaster:
            ego_cmd += ["--forecaster", args.forecaster]
        say(f"coop demo: starting the ego (recording into {record_dir}, pose state of this run in "
            f"{run_dir / 'state'})")
        procs = [subprocess.Popen(ego_cmd)]
        # the agents start once the ego answers its health query, i.e. once it has subscribed: what the
        # view shows is then also in the ego's recording (loading the model takes seconds on a slow node)
        if not wait_until_up(session, procs[0], keys.health("demo", "ego1"), timeout_s=120.0):
            print("the ego did not come up; stopping the demo", file=sys.stderr)
        else:
            say("coop demo: the ego is up; starting the agents cam1 and cam2")
        for cam in ("cam1", "cam2"):
            extra = ["--config", str(CONFIG_DIR / "agent-cam1-images.yaml")] if args.images else []
            procs.append(subprocess.Popen([*program_argv("coop-agent"), *extra, "--camera", cam,
                                           "--connect", endpoint, "--connect", view_endpoint, *clock]))
        start = time.time()
        while not stopping.is_set():
            elapsed = time.time() - start
            if args.duration and elapsed >= args.duration:
                break
            if any(p.poll() is not None for p in procs):
                print("a daemon exited early; stopping the demo", file=sys.stderr)
                break
            text = view.render(elapsed)
            if tty:
                sys.stdout.write("\x1b[H\x1b[2J" + text + "\n")
                sys.stdout.flush()
                time.sleep(STEP_S / args.speed)
            else:
                print(view.status_line(elapsed), flush=True)
                time.sleep(1.0)
        sub.undeclare()
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        codes = []
        cpu = {}
        deadline = time.time() + 20
        for name, p in zip(("ego", "cam1", "cam2"), procs):
            # wait4 reports the child's own CPU time (user + system), the honest figure for "CPU use"
            try:
                while True:
                    pid, status, usage = os.wait4(p.pid, os.WNOHANG)
                    if pid:
                        codes.append(os.waitstatus_to_exitcode(status))
                        cpu[name] = usage.ru_utime + usage.ru_stime
                        break
                    if time.time() > deadline:
                        p.kill()
                    time.sleep(0.05)
            except ChildProcessError:  # already reaped by poll() after an early exit
                codes.append(p.returncode or 0)
    wall = time.time() - start
    if cpu:
        print(f"CPU use over {wall:.0f} s: " + ", ".join(f"{n} {c / wall * 100:.1f} %" for n, c in cpu.items()))
    files = sorted(record_dir.glob("demo-ego1-*.mcap"), key=os.path.getmtime)
    if files:
        print(f"\nrecording: {files[-1]}\n  inspect it:  coop inspect {files[-1]}\n"
              f"  replay it:   coop-ego --replay {files[-1]} --out replayed.mcap")
    return 0 if all(c == 0 for c in codes) else 1
