"""The shared 0.4 s grid and the (optionally accelerated) clock all processes agree on.

Tick k is the instant k * STEP_S (0.4 s) since the Unix epoch; forecasters look OBS_STEPS ticks back and
PRED_STEPS ticks ahead. A simulated run may go faster than real time:
processes given the same `epoch` and `speed` compute the same simulated time, so ticks still line up.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

STEP_S = 0.4  # s between grid ticks
OBS_STEPS = 8  # ticks of history a forecaster sees
PRED_STEPS = 12  # ticks a forecast covers


def tick_of(t: float) -> int:
    """The last grid tick at or before time t (seconds since the epoch)."""
    return math.floor(t / STEP_S + 1e-9)


def time_of(tick: int) -> float:
    """Seconds since the epoch of grid tick `tick`."""
    return tick * STEP_S


@dataclass(frozen=True)
class Clock:
    """Simulated time = epoch + speed * (wall - epoch); speed 1 is the wall clock itself."""

    speed: float = 1.0
    epoch: float = 0.0

    def now(self) -> float:
        return self.epoch + self.speed * (time.time() - self.epoch)

    def wall_of(self, t: float) -> float:
        """Wall-clock time at which simulated time t occurs."""
        return self.epoch + (t - self.epoch) / self.speed

    def sleep_until(self, t: float) -> None:
        delay = self.wall_of(t) - time.time()
        if delay > 0:
            time.sleep(delay)
