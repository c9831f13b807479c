"""The chi-square distribution the pose code gates and tests with, from scipy.special's incomplete gamma
functions (scipy.stats is not needed, nor loaded at the ego's start-up).

`dof` may be fractional where a test's degrees of freedom are shrunk (ego/pose/track_monitor.py); the
cached forms round it to 0.01 and are what per-tick code calls.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.special import gammainc, gammainccinv, gammaincinv


def chi2_cdf(x: np.ndarray | float, dof: float) -> np.ndarray:
    """P(chi2_dof < x), elementwise."""
    return np.asarray(gammainc(0.5 * dof, 0.5 * np.maximum(np.asarray(x, float), 0.0)))


def chi2_quantile(p: float, dof: float) -> float:
    """x with P(chi2_dof < x) = p."""
    return float(2.0 * gammaincinv(0.5 * dof, p))


def chi2_isf(p: float, dof: float) -> float:
    """x with P(chi2_dof > x) = p: the upper tail, exact where 1 - p would round (p = 1e-12)."""
    return float(2.0 * gammainccinv(0.5 * dof, p))


@lru_cache(maxsize=4096)
def _isf_cached(p: float, dof: float) -> float:
    return chi2_isf(p, dof)


def chi2_isf_cached(p: float, dof: float) -> float:
    """`chi2_isf` at `dof` rounded to 0.01 (cached: the monitor asks every tick)."""
    return _isf_cached(p, round(dof, 2))


def chi2_quantile_cached(p: float, dof: float) -> float:
    """`chi2_quantile` at `dof` rounded to 0.01, cached."""
    return _isf_cached(1.0 - p, round(dof, 2))


@lru_cache(maxsize=64)
def _table(p: float, n: int) -> np.ndarray:
    return np.concatenate([[0.0], 2.0 * gammaincinv(0.5 * np.arange(1, n + 1), p)])


def chi2_quantile_int(p: float, dof: np.ndarray) -> np.ndarray:
    """`chi2_quantile(p, dof)` for an integer array of dof (0 -> 0), from a cached table."""
    dof = np.asarray(dof, dtype=int)
    n = int(dof.max(initial=0))
    return _table(p, max(64, 1 << max(n, 1).bit_length()))[dof]
