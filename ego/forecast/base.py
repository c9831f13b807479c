"""The interface coop-ego calls every tick; every forecaster implements it."""

from __future__ import annotations

from typing import Protocol

import numpy as np


class Forecaster(Protocol):
    """Maps observed states to per-step Gaussians, in the frame of the input.

    `obs`: (P, 8, 4) float, {x, y, u, v} in metres and metres per second, oldest first, any 2-D frame;
    velocities are backward differences on the 0.4 s grid.
    `seed`: makes sampling forecasters repeatable (the ego derives it from its config seed and the tick).
    Returns `means` (P, 12, 2) metres and `covs` (P, 12, 2, 2) square metres, same frame as `obs`.
    """

    name: str

    def forecast(self, obs: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]: ...
