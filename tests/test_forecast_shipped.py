"""The shipped TorchScript models in ego/models/: they load, and they beat constant velocity on test windows."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import torch

from ego.bench.forecast import OneBatchModel, script
from ego.forecast.lstm_runtime import load_torchscript
from ego.forecast.registry import MODELS_DIR, make_forecaster
from ego.training.eth_ucy import FOLDS, load_split
from ego.training.metrics import ade_fde, gaussian_nll

torch.set_num_threads(1)


def test_shipped_fold_models_beat_constant_velocity_on_a_test_subset(eth_ucy_dir: Path) -> None:
    # every 10th test window of each held-out scene, each scored by the model trained without that scene,
    # pooled over scenes (3418 windows). Scene-averaged ADE is a tie with CV (see ego/models/EVAL.md); what
    # the model adds is a far better predictive distribution, and a small edge on the pooled mean error.
    lstm_m, lstm_c, cv_m, cv_c, truth = [], [], [], [], []
    for fold in FOLDS:
        test = load_split(eth_ucy_dir, fold, "test").subset(slice(0, None, 10))
        means, covs = make_forecaster("lstm", str(MODELS_DIR / f"{fold}.pt"), n_samples=20, threads=1).forecast(
            test.obs, seed=0)
        assert np.all(np.isfinite(covs)) and np.all(np.linalg.eigvalsh(covs) > 0)
        cm, cc = make_forecaster("constant_velocity", str(MODELS_DIR / f"cv_{fold}.json"), 1, 1).forecast(test.obs)
        lstm_m.append(means), lstm_c.append(covs), cv_m.append(cm), cv_c.append(cc), truth.append(test.future)
    m, c, f = np.concatenate(lstm_m), np.concatenate(lstm_c), np.concatenate(truth)
    cm, cc = np.concatenate(cv_m), np.concatenate(cv_c)
    assert gaussian_nll(m, c, f) < gaussian_nll(cm, cc, f) - 0.2  # measured 0.39 vs 0.66 nats per step
    lstm_ade, lstm_fde = ade_fde(m, f)
    cv_ade, cv_fde = ade_fde(cm, f)
    assert lstm_ade < cv_ade and lstm_fde < cv_fde  # measured 0.472/1.048 vs 0.475/1.061 m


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


def test_shipped_files_sample_as_the_one_batch_formulation_of_their_weights(eth_ucy_dir: Path) -> None:
    # the files were re-exported (coop export-model) with the blocked module code: from each file's own
    # state dict, the formulation shipped before gives the same forecasts, MC-dropout samples included
    obs = torch.as_tensor(load_split(eth_ucy_dir, "zara1", "test").obs[:150])  # x 20 samples: 2 blocks
    for name in ["default", *FOLDS]:
        shipped = load_torchscript(MODELS_DIR / f"{name}.pt")
        assert int(shipped.chunk_rows) < 150 * 20
        old = OneBatchModel(int(shipped.hidden), int(shipped.embed_size), float(shipped.p))
        old.load_state_dict(shipped.state_dict())
        ref = script(old)
        with torch.inference_mode():
            torch.testing.assert_close(shipped.deterministic(obs), ref.deterministic(obs), rtol=1e-5, atol=1e-5)
            torch.manual_seed(3)
            a = shipped.predictive(obs, 20, False)
            torch.manual_seed(3)
            b = ref.predictive(obs, 20, False)
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
