"""Is the reported uncertainty calibrated? Errors against the truth in units of the reported sigma.

For each result with a covariance: the rotation error angle over `rotation_sigma_deg`, the direction
error of t over `translation_dir_sigma_deg` and (metric scale) the error of t over `translation_sigma_m`,
and the normalized estimation error squared (NEES) e^T C^-1 e / dim of the full error vector e in the
covariance's parameters, which is 1 on average when the covariance is right. The sigmas are RMS values
(sqrt of the trace), so between 61 % (isotropic 3-D error) and 68 % (1-D) of the errors lie within
1 sigma and 95-99 % within 2; `expected_within` gives the share the covariance itself predicts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ego.pose.base import (
    UNCERTAIN_ROTATION,
    UNCERTAIN_TRANSLATION,
    PoseResult,
    rotation_vector,
    tangent_basis,
)
from ego.pose.metrics import rotation_error_deg, translation_direction_error_deg

WITHIN = (1.0, 2.0, 3.0)


@dataclass(frozen=True)
class NormalizedError:
    """One result against its truth: errors (deg, deg, m), the same over their sigmas, the NEES per
    dimension, and the share of errors within 1, 2, 3 sigma that its covariance predicts for each."""

    name: str
    method: str
    accepted: bool
    rot_err_deg: float
    dir_err_deg: float
    t_err_m: float
    rot_z: float
    dir_z: float
    t_z: float
    nees: float
    expected: dict[str, tuple[float, ...]]


def _expected_within(cov: np.ndarray, draws: int = 4000, seed: int = 0) -> tuple[float, ...]:
    """Share of |e| <= k sqrt(trace cov), k in WITHIN, for e ~ N(0, cov)."""
    lam = np.clip(np.linalg.eigvalsh(0.5 * (cov + cov.T)), 0.0, None)
    total = float(lam.sum())
    if total <= 0:
        return tuple(math.nan for _ in WITHIN)
    z = np.random.default_rng(seed).normal(0.0, 1.0, (draws, len(lam)))
    r = np.sqrt(z**2 @ (lam / total))
    return tuple(float(np.mean(r <= k)) for k in WITHIN)


def normalized_error(name: str, result: PoseResult, R_gt: np.ndarray, t_gt: np.ndarray) -> NormalizedError | None:
    """The errors of `result`'s estimate (accepted, or refused for its uncertainty only: its candidate) in
    units of its sigmas; None when it has no covariance (refused before one was computed, the paper's
    method) or was refused for wrong geometry (a rival minimum: its local covariance does not hold)."""
    cov = result.covariance
    R, t = result.candidate_R, result.candidate_t
    if cov is None or R is None or t is None:
        return None
    if not result.ok and result.reason not in (UNCERTAIN_ROTATION, UNCERTAIN_TRANSLATION):
        return None
    w = rotation_vector(R_gt @ R.T)  # R_gt = exp(w) R: the covariance's rotation parameters
    rot = rotation_error_deg(R, R_gt)
    dire = translation_direction_error_deg(t, t_gt)
    expected = {"rot": _expected_within(cov[:3, :3])}
    if len(cov) == 6:  # metric t
        e = np.concatenate((w, t_gt - t))
        terr = float(np.linalg.norm(t_gt - t))
        t_z = terr / result.translation_sigma_m
        expected["t"] = _expected_within(cov[3:, 3:])
        B = tangent_basis(t / np.linalg.norm(t))
        cd = B.T @ cov[3:, 3:] @ B / float(t @ t)
    else:
        tu = t / np.linalg.norm(t)
        gu = t_gt / np.linalg.norm(t_gt)
        B = tangent_basis(tu)
        e = np.concatenate((w, B.T @ (gu - tu)))
        terr, t_z = math.nan, math.nan
        cd = cov[3:5, 3:5]
    expected["dir"] = _expected_within(cd)
    try:
        nees = float(e @ np.linalg.solve(cov, e)) / len(e)
    except np.linalg.LinAlgError:
        nees = math.nan
    return NormalizedError(
        name, result.method, result.ok, rot, dire, terr,
        rot / result.rotation_sigma_deg, dire / result.translation_dir_sigma_deg, t_z, nees, expected,
    )  # fmt: skip


def calibration_table(errors: list[NormalizedError]) -> dict[str, dict[str, Any]]:
    """Per quantity ('rot', 'dir', 't'): count, observed shares within 1/2/3 sigma, the shares the
    covariances predict (mean over the results), the median error / sigma; and 'nees': mean and median."""
    out: dict[str, dict[str, Any]] = {}
    for key, attr in (("rot", "rot_z"), ("dir", "dir_z"), ("t", "t_z")):
        rows = [(getattr(e, attr), e.expected[key]) for e in errors if key in e.expected]
        rows = [(z, x) for z, x in rows if math.isfinite(z)]
        if not rows:
            continue
        z = np.array([r[0] for r in rows])
        exp = np.array([r[1] for r in rows])
        out[key] = {
            "n": len(rows),
            "within": [float(np.mean(z <= k)) for k in WITHIN],
            "expected": [float(v) for v in np.nanmean(exp, axis=0)],
            "median_z": float(np.median(z)),
        }
    nees = np.array([e.nees for e in errors if math.isfinite(e.nees)])
    if len(nees):
        out["nees"] = {"n": len(nees), "mean": float(nees.mean()), "median": float(np.median(nees))}
    return out


def format_calibration(title: str, table: dict[str, dict[str, Any]]) -> list[str]:
    """The calibration table as text lines (what `coop pose-eval` prints)."""
    names = {"rot": "rotation", "dir": "t direction", "t": "metric t"}
    lines = [f"calibration: {title} (error / reported sigma; 'model' = share the covariances predict)"]
    lines.append(f"{'quantity':12s} {'n':>5s} {'<=1s':>6s} {'<=2s':>6s} {'<=3s':>6s}   {'model 1s':>8s} {'2s':>6s} {'3s':>6s}  {'median z':>8s}")
    for key in ("rot", "dir", "t"):
        if key in table:
            r = table[key]
            w, x = r["within"], r["expected"]
            lines.append(
                f"{names[key]:12s} {r['n']:5d} {100 * w[0]:5.0f}% {100 * w[1]:5.0f}% {100 * w[2]:5.0f}%   "
                f"{100 * x[0]:7.0f}% {100 * x[1]:5.0f}% {100 * x[2]:5.0f}%  {r['median_z']:8.2f}"
            )
    if "nees" in table:
        nees = table["nees"]
        lines.append(f"NEES per dimension (1 if calibrated): mean {nees['mean']:.2f}, median {nees['median']:.2f} (chi2/dof median ~0.8-0.9) over {nees['n']}")
    return lines


def format_calibration_by_dataset(tables: dict[str, dict[str, dict[str, dict[str, Any]]]]) -> list[str]:
    """`calibration_table`s by data set and method ({dataset: {method: table}}) as text lines, one per data set
    and method: the shares of rotation and metric t errors within 1/2/3 sigma, their median error / sigma, the
    same median for the direction of t, and the median NEES per dimension."""

    def part(r: dict[str, Any] | None) -> str:
        if r is None:
            return f"{'-':>4s} {'-':>4s} {'-':>4s} {'-':>5s}"
        w = r["within"]
        return f"{100 * w[0]:3.0f}% {100 * w[1]:3.0f}% {100 * w[2]:3.0f}% {r['median_z']:5.2f}"

    lines = [
        "calibration per data set (estimates accepted or refused as uncertain; share of errors within 1/2/3 "
        "reported sigma, median error / sigma; calibrated: about 63/98/100 %, median z ~0.8-1, NEES ~0.8-1)",
        f"{'data set':22s} {'method':9s} {'n':>3s}  {'rotation <=1s  2s   3s  med z':30s} {'dir z':>5s}  "
        f"{'metric t <=1s  2s   3s  med z':30s} {'NEES':>6s}",
    ]
    for ds, by_method in tables.items():
        for m, t in by_method.items():
            n = t.get("rot", {}).get("n", 0)
            d = t.get("dir")
            nees = t.get("nees")
            lines.append(
                f"{ds:22s} {m:9s} {n:3d}  {'':9s}{part(t.get('rot')):21s} {d['median_z'] if d else math.nan:5.2f}  "
                f"{'':9s}{part(t.get('t')):21s} {nees['median'] if nees else math.nan:6.2f}"
            )
    return lines
