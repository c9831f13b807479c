"""PNG figures of the experiments report. Positions are ego ground frame (x right, y forward), metres."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.patches import Ellipse  # noqa: E402

from ego.experiments.occlusion import Example  # noqa: E402
from ego.experiments.transform_accuracy import PedComparison  # noqa: E402
from ego.training.figures import ellipse_axes  # noqa: E402

DPI = 80


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def transform_figure(path: Path, title: str, peds: list[PedComparison]) -> Path:
    """Q1: camera 1's tracks in its own frame, transformed into the ego's (recovered pose), the ego's own."""
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.4))
    colours = plt.cm.tab10(np.linspace(0, 1, 10))
    for i, p in enumerate(peds):
        col = colours[i % 10]
        axes[0].plot(p.other_in_own_frame[:, 0], p.other_in_own_frame[:, 1], ".-", color=col, ms=3, lw=1)
        for ax in axes[1:]:
            ax.plot(p.truth[:, 0], p.truth[:, 1], "-", color="0.75", lw=3, zorder=0)
        if p.other_recovered is not None:
            axes[1].plot(p.other_recovered[:, 0], p.other_recovered[:, 1], ".-", color=col, ms=3, lw=1)
        axes[2].plot(p.own[:, 0], p.own[:, 1], ".-", color=col, ms=3, lw=1)
    for ax, t in zip(axes, ("camera 1's tracks, camera 1 frame", "transformed into camera 2 (recovered pose)",
                            "camera 2's own tracks")):
        ax.set_title(t, fontsize=9)
        ax.set_xlabel("x [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("forward [m]")
    axes[1].plot([], [], "-", color="0.75", lw=3, label="truth")
    axes[1].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def error_by_step_figure(path: Path, curves: dict[str, np.ndarray]) -> Path:
    """Q1: mean distance between camera 1's transformed track and camera 2's own, per step since appearance."""
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    for label, y in curves.items():
        ax.plot(np.arange(len(y)), y, ".-", label=label)
    ax.axhline(1.0, color="k", ls=":", lw=1)
    ax.set_xlabel("step since the pedestrian appeared (0.4 s)")
    ax.set_ylabel("|T(track 1) - track 2| [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return _save(fig, path)


KL_OVER_H_MIN_H = 0.5  # nats: below it the ratio only shows that H(p) crosses 0 (ellipses of a few cm)


def kl_figure(path: Path, kl: list[float], h: list[float], ratio: list[float]) -> Path:
    """Q2: KL(p||q), H(p) and KL/H against the future step (the ratio only where mean H(p) > 0.5 nats)."""
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    steps = np.arange(1, len(kl) + 1)
    shown = np.where(np.asarray(h) > KL_OVER_H_MIN_H, np.asarray(ratio, dtype=float), np.nan)
    for ax, y, label in zip(axes, (kl, h, shown), ("KL(p || q) [nats], mean", "H(p) [nats], mean",
                                                   f"mean KL / mean H (where H > {KL_OVER_H_MIN_H} nats)")):
        ax.plot(steps, y, "o-")
        ax.set_xlabel("future step (0.4 s)")
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3)
    axes[1].axhline(0.0, color="k", lw=0.8)
    return _save(fig, path)


def noise_ade_figure(path: Path, sweeps: list[dict[str, object]], paper_ade: float = 0.23) -> Path:
    """Q3: ADE of the transformed trajectory (mean +- std over draws) against the relative noise level."""
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for sw in sweeps:
        x = 100 * np.asarray(sw["levels"], dtype=float)
        m, s = np.asarray(sw["ade_mean_m"], dtype=float), np.asarray(sw["ade_std_m"], dtype=float)
        ax.errorbar(x, m, yerr=s, fmt="o-", capsize=3, label=f"noise on {sw['kind']}")
    ax.axhline(paper_ade, color="k", ls=":", lw=1, label=f"paper: ADE {paper_ade} up to 5 %")
    ax.set_xlabel("sigma [% of the nominal value]")
    ax.set_ylabel("ADE of the transformed track [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def noise_examples_figure(path: Path, truth: np.ndarray, draws: dict[float, np.ndarray], kind: str) -> Path:
    """Q3: one pedestrian's transformed trajectory under the noisy poses of two noise levels."""
    fig, axes = plt.subplots(1, len(draws), figsize=(5 * len(draws), 4.2), squeeze=False)
    for ax, (level, tracks) in zip(axes[0], sorted(draws.items())):
        for tr in tracks:
            ax.plot(tr[:, 0], tr[:, 1], "-", color="tab:red", alpha=0.35, lw=1)
        ax.plot(truth[:, 0], truth[:, 1], "g.-", label="truth")
        ax.plot([], [], "-", color="tab:red", label=f"{len(tracks)} noisy-pose transforms")
        ax.set_title(f"{kind} noise sigma = {100 * level:g} %", fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.set_xlabel("x [m]")
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("forward [m]")
    return _save(fig, path)


def coverage_figure(path: Path, sweeps: list[dict[str, object]], nominal: float) -> Path:
    """Q3: 2-sigma coverage of forecasts through a noisy pose, without and with pose-uncertainty propagation."""
    fig, axes = plt.subplots(1, len(sweeps), figsize=(6 * len(sweeps), 3.8), squeeze=False)
    for ax, sw in zip(axes[0], sweeps):
        x = 100 * np.asarray(sw["levels"], dtype=float)
        ax.plot(x, sw["cov2_without"], "o-", color="tab:red", label="forecast, without propagation")
        ax.plot(x, sw["cov2_with"], "o-", color="tab:blue", label="forecast, with propagation")
        ax.plot(x, sw["state_cov2_without"], "s:", color="tab:red", alpha=0.6, label="state, without")
        ax.plot(x, sw["state_cov2_with"], "s:", color="tab:blue", alpha=0.6, label="state, with")
        ax.axhline(nominal, color="k", ls="--", lw=1, label=f"nominal {100 * nominal:.1f} %")
        ax.set_ylim(0, 1.02)
        ax.set_xlabel(f"sigma of {sw['kind']} noise [% of nominal]")
        ax.set_ylabel("share of truths inside 2 sigma")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return _save(fig, path)


def _forecast(ax: Axes, rec: object, colour: str, label: str) -> None:
    f = rec.forecast  # type: ignore[attr-defined]
    for step in range(len(f.means)):
        for radius, alpha in ((2.0, 0.10), (1.0, 0.22)):
            w, h, ang = ellipse_axes(np.asarray(f.covs[step]), radius)
            ax.add_patch(Ellipse(tuple(f.means[step]), w, h, angle=ang, color=colour, alpha=alpha, lw=0))
    ax.plot(f.means[:, 0], f.means[:, 1], ".-", color=colour, label=label)


def occlusion_figure(path: Path, title: str, examples: list[Example], ego: str) -> Path:
    """Q4, as in the paper: observed (fused input, by camera), truth, forecast mean and 1/2-sigma ellipses,
    the ego's own partial observations."""
    k = max(len(examples), 1)
    fig, axes = plt.subplots(1, k, figsize=(4.2 * k, 4.4), squeeze=False)
    for ax, ex in zip(axes[0], examples):
        ax.plot(ex.truth[:, 0], ex.truth[:, 1], "-", color="tab:green", lw=1.5, label="truth")
        if ex.coop is not None:
            _forecast(ax, ex.coop, "tab:blue", "cooperative forecast (1/2 sigma)")
            h = ex.coop.history
            own = np.array([s == ego for s in ex.coop.sources])
            other = np.array([s not in ("", ego) for s in ex.coop.sources])
            ax.plot(h[:, 0], h[:, 1], "k-", lw=0.8)
            ax.plot(h[own, 0], h[own, 1], "ko", ms=4, label="observed: ego's own")
            ax.plot(h[other, 0], h[other, 1], "o", mfc="none", mec="k", ms=5, label="observed: other camera")
        if ex.alone is not None:
            _forecast(ax, ex.alone, "tab:red", "ego-alone forecast")
        if len(ex.own_seen):
            ax.plot(ex.own_seen[:, 0], ex.own_seen[:, 1], "x", color="tab:orange", ms=5, label="ego's own detections")
        ax.set_title(f"pedestrian {ex.pid}" + ("" if ex.alone is not None else " (ego alone: no forecast)"), fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.set_xlabel("x [m]")
    axes[0][0].set_ylabel("forward [m]")
    axes[0][0].legend(fontsize=6, loc="best")
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def cooperation_figure(path: Path, layouts: list[str], alone: list[float], coop: list[float], ylabel: str,
                       title: str) -> Path:
    """Q5: one bar pair per layout."""
    fig, ax = plt.subplots(figsize=(1.8 * len(layouts) + 3, 3.6))
    x = np.arange(len(layouts))
    ax.bar(x - 0.2, [np.nan if v is None else v for v in alone], 0.4, label="ego alone", color="tab:red")
    ax.bar(x + 0.2, [np.nan if v is None else v for v in coop], 0.4, label="ego + other cameras", color="tab:blue")
    ax.set_xticks(x, layouts)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8)
    return _save(fig, path)


def tracks_pose_figure(path: Path, worlds: list[dict[str, object]]) -> Path:
    """Pose from pedestrians: per world (row) and turn of camera B (column), the accepted pose's rotation error
    and its 1-sigma (degrees, log scale) and translation error (m, right axis) over time; the turn, the tick the
    monitor noticed it and the re-acceptance marked."""
    runs_of = [list(w["runs"]) for w in worlds]  # type: ignore[call-overload]
    cols = max(len(r) for r in runs_of)
    fig, axes = plt.subplots(len(worlds), cols, figsize=(4.4 * cols, 3.0 * len(worlds)), squeeze=False)
    for row, (w, runs) in enumerate(zip(worlds, runs_of)):
        for col, r in enumerate(runs):
            ax = axes[row][col]
            tr = r["trace"]
            t = np.asarray(tr["t_s"], dtype=float)
            err = np.asarray(tr["rot_err_deg"], dtype=float)
            sig = np.asarray(tr["rot_sigma_deg"], dtype=float)
            ax.semilogy(t, err, "-", color="tab:blue", lw=1.2, label="rotation error")
            ax.semilogy(t, sig, "--", color="tab:blue", lw=1, alpha=0.7, label="rotation 1-sigma")
            ax2 = ax.twinx()
            ax2.plot(t, np.asarray(tr["trans_err_m"], dtype=float), "-", color="tab:green", lw=0.9, alpha=0.7,
                     label="translation error")
            ax2.set_ylim(bottom=0)
            ax2.tick_params(labelsize=7)
            if col == cols - 1:
                ax2.set_ylabel("translation error [m]", fontsize=8)
            changed = np.array([s == "changed" for s in tr["state"]])
            if changed.any():
                ax.fill_between(t, 1e-3, 1e2, where=changed, color="tab:red", alpha=0.15, step="post", label="changed")
            for key, colour, label in (("turn_at_s", "k", "turn"), ("noticed_s", "tab:red", "noticed"),
                                       ("reaccepted_s", "tab:green", "re-accepted")):
                if r.get(key) is not None:
                    ax.axvline(float(r[key]), color=colour, ls=":", lw=1.2, label=label)
            ax.set_ylim(1e-2, 20)
            ax.set_xlabel("time [s]", fontsize=8)
            if col == 0:
                ax.set_ylabel(f"{w['name']}: rotation [deg]", fontsize=8)
            turn = float(r["turn_deg"])
            ax.set_title(f"{w['name']} ({w['true_rotation_deg']:.0f} deg apart), camera B "
                         + (f"turned {turn:g} deg" if turn else "steady"), fontsize=9)
            ax.grid(alpha=0.3, which="both")
            ax.tick_params(labelsize=7)
            if row == 0 and col == cols - 1:
                h1, l1 = ax.get_legend_handles_labels()
                h2, l2 = ax2.get_legend_handles_labels()
                ax.legend(h1 + h2, l1 + l2, fontsize=6, loc="upper left")
    return _save(fig, path)
