"""re-export TorchScript forecasters with the current module code, same weights

`coop export-model [PATH ...]`: `ego.training.train.reexport_torchscript` on each file (default: every
ego/models/*.pt but the social forecaster's social_*.pt, another module). The weights, the calibration (`cov_scale`) and the sizes are read from the file itself;
only the scripted code changes, so a change of `LstmEncoderDecoder` that keeps its function reaches the
shipped files without retraining. Prints each file's largest deviation of the deterministic forecast on
a few straight walks, new file against old (0 or float rounding when the function is unchanged).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from ego.forecast.lstm_runtime import load_torchscript
from ego.forecast.registry import MODELS_DIR
from ego.training.train import reexport_torchscript
from shared.errors import ConfigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("paths", type=Path, nargs="*", help="TorchScript files (default: ego/models/*.pt but social_*.pt)")


def run(args: argparse.Namespace) -> int:
    # the social files (social_*.pt) hold another module: this re-export is the LSTM's
    paths = args.paths or sorted(p for p in MODELS_DIR.glob("*.pt") if not p.name.startswith("social_"))
    obs = torch.zeros(4, 8, 4)
    obs[:, :, 0] = torch.arange(8) * 0.5
    obs[:, :, 2] = 1.25
    obs[1:, :, 1] = torch.arange(3).reshape(3, 1) * 0.3
    for path in paths:
        if not path.is_file():
            raise ConfigError(f"{path}: no such TorchScript file")
        with torch.inference_mode():
            before = load_torchscript(path).deterministic(obs)
            model = reexport_torchscript(path)
            after = load_torchscript(path).deterministic(obs)
        dev = float((after - before).abs().max())
        print(f"{path}: hidden {model.hidden}, embed {model.embed_size}, p {model.p}, layers {model.layers}, stride "
              f"{model.stride}; deterministic max |new - old| "
              f"{dev:.2e}")
    return 0
