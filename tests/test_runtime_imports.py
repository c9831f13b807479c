"""The live ego loads only what it runs: `import ego.daemon` and its default forecaster (the shipped
TorchScript LSTM) bring in no training code, no tools and no plotting library."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Everything above the runtime: training (its nn model, data, evaluation, figures), tools, and matplotlib.
NOT_LIVE = ("ego.training", "ego.cli", "ego.bench", "ego.experiments", "ego.pose.datasets", "ego.pose.evaluation",
            "matplotlib")

PROBE = f"""
import json, sys
import ego.daemon
from ego.config import EgoConfig
from ego.forecast.registry import default_model_path, make_forecaster
fc = EgoConfig().forecaster
forecaster = make_forecaster(fc.kind, fc.model, fc.n_samples, 1)
means, _ = forecaster.forecast(__import__("numpy").zeros((1, 8, 4), "float32"), seed=1)

def loaded():
    return sorted(m for m in sys.modules if m.startswith({NOT_LIVE!r}))

live = loaded()
import ego.training.train  # the probe must see training code once it is loaded
print(json.dumps({{"kind": fc.kind, "model": str(default_model_path(fc.kind)), "type": type(forecaster).__name__,
                  "shape": list(means.shape), "live": live, "after_training": loaded()}}))
"""


def test_live_ego_loads_no_training_code() -> None:
    r = subprocess.run([sys.executable, "-c", PROBE], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["kind"] == "lstm" and out["type"] == "LstmForecaster" and out["model"].endswith("ego/models/default.pt")
    assert out["shape"] == [1, 12, 2]
    assert out["live"] == [], f"the live ego loaded {out['live']}"
    # the same check sees the training modules (and their nn model definition) when they are imported
    assert {"ego.training.train", "ego.training.lstm_model"} <= set(out["after_training"])
