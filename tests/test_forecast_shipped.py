"""The shipped TorchScript models in ego/models/: they load, and they beat constant velocity on test windows."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import torch

from ego.forecast.constant_velocity import constant_velocity_means
from ego.forecast.eth_ucy import FOLDS, load_split
from ego.forecast.factory import MODELS_DIR, make_forecaster
from ego.forecast.metrics import ade_fde

torch.set_num_threads(1)


def test_shipped_fold_models_beat_constant_velocity_on_a_test_subset(eth_ucy_dir: Path) -> None:
    # every 10th test window of each held-out scene, each scored by the model trained without that scene
    lstm, cv = [], []
    for fold in FOLDS:
        test = load_split(eth_ucy_dir, fold, "test").subset(slice(0, None, 10))
        fc = make_forecaster("lstm", str(MODELS_DIR / f"{fold}.pt"), n_samples=20, threads=1)
        means, covs = fc.forecast(test.obs, seed=0)
        assert np.all(np.isfinite(covs)) and np.all(np.linalg.eigvalsh(covs) > 0)
        lstm.append(ade_fde(means, test.future))
        cv.append(ade_fde(constant_velocity_means(test.obs), test.future))
    lstm_avg, cv_avg = np.mean(lstm, axis=0), np.mean(cv, axis=0)
    assert lstm_avg[0] < cv_avg[0], (lstm, cv)  # average ADE over the five scenes
    assert lstm_avg[1] < cv_avg[1], (lstm, cv)  # average FDE


def test_shipped_files_load_without_this_project(tmp_path: Path) -> None:
    # isolated interpreter (-I: no project on sys.path), only torch: the files must carry everything
    script = textwrap.dedent(f"""
        import torch
        for name in {["default", *FOLDS]!r}:
            m = torch.jit.load({str(MODELS_DIR)!r} + "/" + name + ".pt")
            obs = torch.zeros(2, 8, 4)
            obs[:, :, 0] = torch.arange(8) * 0.5
            obs[:, :, 2] = 1.25
            with torch.no_grad():
                assert m(obs, 3).shape == (2, 3, 12, 5)
                assert m.deterministic(obs).shape == (2, 1, 12, 5)
                pred = m.predictive(obs, 10, False)
            assert pred.shape == (2, 12, 5)
            # walking along +x at 1.25 m/s: the forecast keeps going forward
            assert float(pred[0, -1, 0]) > 3.5 + 2.0, (name, pred[0, -1])
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-I", "-W", "ignore", "-c", script], cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
