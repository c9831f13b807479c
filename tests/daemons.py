"""Starting the real daemons as processes on loopback, for integration tests."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


class Site:
    """An ego and its agents as child processes, on one free port, with a shared simulated clock."""

    def __init__(self, port: int, record_dir: Path, speed: float = 3.0, epoch: float | None = None) -> None:
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.record_dir = record_dir
        self.speed = speed
        self.epoch = time.time() if epoch is None else epoch
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.logs: dict[str, Path] = {}

    def _clock(self) -> list[str]:
        return ["--clock-speed", str(self.speed), "--clock-epoch", repr(self.epoch)]

    def _spawn(self, name: str, args: list[str]) -> subprocess.Popen[bytes]:
        log = self.record_dir / f"{name}.log"
        self.logs[name] = log
        p = subprocess.Popen([sys.executable, *args], cwd=ROOT, stdout=log.open("wb"), stderr=subprocess.STDOUT)
        self.procs[name] = p
        return p

    def start_ego(self, *extra: str) -> subprocess.Popen[bytes]:
        return self._spawn("ego", ["-m", "ego.daemon", "--listen", self.endpoint, "--record-dir",
                                   str(self.record_dir), "--state-dir", str(self.record_dir / "state"),
                                   *self._clock(), *extra])

    def start_agent(self, camera: str, *extra: str) -> subprocess.Popen[bytes]:
        return self._spawn(camera, ["-m", "agent.daemon", "--camera", camera, "--connect", self.endpoint,
                                    *self._clock(), *extra])

    def stop(self, timeout: float = 20.0) -> dict[str, int]:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        codes = {}
        for name, p in self.procs.items():
            try:
                codes[name] = p.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                codes[name] = -9
        return codes

    def log(self, name: str) -> str:
        return self.logs[name].read_text(errors="replace")

    def recordings(self) -> list[Path]:
        return sorted(self.record_dir.glob("demo-ego1-*.mcap"))
