"""Training and scoring inputs with the agents' observation noise.

In the ego, the forecaster's 8 observed states come from the window smoother (ego/window_smoother.py) run
over tracked positions that carry the agents' noise. A model trained on clean annotated positions with
backward-difference velocities meets another input distribution than the one it learned, and its covariance
does not know about the noise. Here the observed positions of a set of windows get N(0, noise_m^2) per axis
and go through the same smoother with the ego's default noises (`FusionConfig`), each position measured with
that noise: the observed states as the ego would feed them. The future stays clean: it is what the forecast
is scored against.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ego.config import FusionConfig
from ego.training.eth_ucy import Windows
from ego.training.window_fit import smoothed_positions


def noisy_states(positions: np.ndarray, noise_m: float | np.ndarray, rng: np.random.Generator,
                 fusion: FusionConfig | None = None) -> np.ndarray:
    """Smoothed observed states (W, H, 4) {x, y, u, v} float32 of observed positions (W, H, 2) with independent
    N(0, noise_m^2) noise per axis added (`noise_m` one value, or one per window (W,)), the smoother's noises
    those of `fusion` (default: the ego's defaults). ValueError for a noise that is not > 0."""
    return noisy_states_and_cov(positions, noise_m, rng, fusion)[0]


def noisy_states_and_cov(positions: np.ndarray, noise_m: float | np.ndarray, rng: np.random.Generator,
                         fusion: FusionConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """`noisy_states` and the covariance (W, 4, 4) of each window's last state, as the ego's smoother gives it."""
    sigma = np.broadcast_to(np.asarray(noise_m, np.float64), positions.shape[:1])
    if not np.all(sigma > 0.0):
        raise ValueError(f"noisy_states: noise_m must be > 0 m, got {float(sigma.min())}")
    fusion = fusion or FusionConfig()
    noisy = positions.astype(np.float64) + rng.normal(0.0, 1.0, size=(*positions.shape[:2], 2)) * sigma[:, None, None]
    states, last_cov = smoothed_positions(noisy, sigma, fusion.window_accel_std, fusion.window_maneuver_accel_std)
    return states.astype(np.float32), last_cov


def epoch_seed(seed: int, epoch: int) -> int:
    """The noise stream of training epoch `epoch` (0-based) of a run seeded `seed`: fixed, so a resumed run
    draws what an uninterrupted one would."""
    return 1_000_003 * (seed + 1) + epoch


VAL_STREAM = -1  # the "epoch" of the validation windows' one fixed draw
MIN_NOISE_M = 0.005  # m: the smallest noise of a uniform draw (the smoother needs a measurement covariance)


def with_noise(w: Windows, noise_m: float, seed: int, uniform: bool = False) -> Windows:
    """Windows `w` with their observed states replaced by smoothed noisy ones (one draw seeded `seed`), the
    future unchanged; with `uniform`, each window's noise drawn uniformly from [MIN_NOISE_M, noise_m] first;
    `w` itself when noise_m is 0."""
    if noise_m == 0.0:
        return w
    rng = np.random.default_rng(seed)
    sigma = rng.uniform(MIN_NOISE_M, max(noise_m, MIN_NOISE_M), len(w)) if uniform else noise_m
    return Windows(noisy_states(w.obs[:, :, 0:2], sigma, rng), w.future, w.source)


def trained_obs_noise(model_path: Path) -> tuple[float, bool]:
    """The observation noise (m) the model at `model_path` was trained with and whether it was drawn uniformly
    up to that per window, from its card beside it (`<name>.card.json`, config.obs_noise and
    config.obs_noise_uniform); (0, False) when the card does not say (clean training)."""
    card = model_path.with_suffix(".card.json")
    if not card.is_file():
        return 0.0, False
    cfg = json.loads(card.read_text()).get("config", {})
    return float(cfg.get("obs_noise", 0.0)), bool(cfg.get("obs_noise_uniform", False))
