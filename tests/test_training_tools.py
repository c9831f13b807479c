"""The forecaster's tools through the coop CLI on real ETH/UCY data: `coop fit-cv`, `coop train` and
`coop eval` in a chain (tiny settings), and `coop bench-forecast` on the shipped model."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ego.forecast.constant_velocity import ConstantVelocityForecaster
from ego.forecast.registry import MODELS_DIR, make_forecaster
from ego.training.eth_ucy import load_split
from ego.training.fit_cv import fit_canonical_covariance
from shared.cli import main as coop


@pytest.mark.slow
def test_fit_cv_train_eval_chain(eth_ucy_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert coop(["fit-cv", "--data", str(eth_ucy_dir), "--fold", "zara1", "--out-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    train = load_split(eth_ucy_dir, "zara1", "train")
    assert f"cv_zara1.json: {len(train)} windows, sd along/across step 1" in out
    fitted = ConstantVelocityForecaster.load(tmp_path / "cv_zara1.json").canonical_covs
    np.testing.assert_allclose(fitted, fit_canonical_covariance(train.obs, train.future), atol=1e-6)

    assert coop(["train", "--data", str(eth_ucy_dir), "--fold", "zara1", "--epochs", "1", "--max-windows", "300",
                 "--hidden", "16", "--embed", "16", "--calibration-samples", "5", "--out-dir", str(tmp_path),
                 "--checkpoint-dir", str(tmp_path / "ck")]) == 0
    out = capsys.readouterr().out
    assert "[zara1] 300 train / 300 val windows (zara1/train, zara1/val)" in out and "[zara1] wrote " in out
    card = json.loads((tmp_path / "zara1.card.json").read_text())
    assert card["epochs_run"] == 1 and card["train_windows"] == 300 and card["config"]["hidden"] == 16
    assert len(card["cov_scale"]) == 12 and card["calibration_samples"] == 5
    fc = make_forecaster("lstm", str(tmp_path / "zara1.pt"), 4, 1)  # the runtime reads what training wrote
    means, covs = fc.forecast(load_split(eth_ucy_dir, "zara1", "test").obs[:3], seed=0)
    assert means.shape == (3, 12, 2) and np.all(np.linalg.eigvalsh(covs) > 0)

    assert coop(["eval", "--data", str(eth_ucy_dir), "--fold", "zara1", "--models-dir", str(tmp_path),
                 "--samples", "5", "--best-of", "3", "--max-windows", "50", "--threads", "1",
                 "--out-dir", str(tmp_path / "eval")]) == 0
    out = capsys.readouterr().out
    assert "zara1: 50 windows in" in out and "| zara1 | 50 |" in out
    scores = json.loads((tmp_path / "eval" / "EVAL.json").read_text())["zara1"]["scores"]
    assert {"calibrated", "constant_velocity", "raw", "spread_only", "best_of"} <= set(scores)
    assert scores["constant_velocity"]["ade"] > 0 and (tmp_path / "eval" / "figures" / "zara1.png").stat().st_size > 0

    # a compact shape trained the same way, scored beside the first by --versus: the same figures as its own run
    compact = tmp_path / "compact"
    assert coop(["train", "--data", str(eth_ucy_dir), "--fold", "zara1", "--epochs", "1", "--max-windows", "300",
                 "--hidden", "16", "--embed", "16", "--layers", "1", "--decoder-stride", "2",
                 "--calibration-samples", "5", "--out-dir", str(compact), "--checkpoint-dir", str(tmp_path / "ck2")]) == 0
    card = json.loads((compact / "zara1.card.json").read_text())
    assert (card["config"]["layers"], card["config"]["stride"]) == (1, 2)
    common = ["--data", str(eth_ucy_dir), "--fold", "zara1", "--samples", "5", "--best-of", "0", "--max-windows", "50",
              "--threads", "1"]
    assert coop(["eval", *common, "--models-dir", str(tmp_path), "--versus", str(compact),
                 "--out-dir", str(tmp_path / "versus")]) == 0
    out = capsys.readouterr().out
    assert f"| scene | {tmp_path} ADE/FDE" in out and f"| {compact} ADE/FDE" in out
    assert coop(["eval", *common, "--models-dir", str(compact), "--out-dir", str(tmp_path / "alone")]) == 0
    beside = json.loads((tmp_path / "versus" / "EVAL.json").read_text())["zara1"]
    alone = json.loads((tmp_path / "alone" / "EVAL.json").read_text())["zara1"]["scores"]
    assert beside["versus"][str(compact)]["calibrated"] == alone["calibrated"]
    ade = alone["calibrated"]["ade"]
    assert f"| zara1 | {beside['scores']['calibrated']['ade']:.3f}/" in out and f"| {ade:.3f}/" in out


def test_bench_forecast_times_shipped_and_naive(capsys: pytest.CaptureFixture[str]) -> None:
    assert coop(["bench-forecast", "--model", str(MODELS_DIR / "default.pt"), "--peds", "1", "3", "--samples", "2",
                 "--reps", "1", "--threads", "1", "--steps-at", "2", "2", "--naive-max-passes", "4",
                 "--compare", "5x2"]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| 1 | 2 |") or line.startswith("| 3 | 2 |")]
    assert len(rows) == 2 and rows[0].endswith("x |") and "(skipped)" in rows[1]  # 3 x 2 passes > 4: skipped
    compared = [line for line in out.splitlines() if line.startswith("| 5 | 2 |")]
    assert len(compared) == 1 and len(compared[0].split("|")) == 9 and compared[0].endswith("x |")
    assert "| shipped, 1 thread(s) |" in out and "(shipped before)" in out
    assert "rows through the whole network (shipped)" in out and "tried: eager, int8" in out
    assert coop(["bench-forecast", "--compare", "1000"]) == 2  # a cell is P x N


def test_bench_forecast_times_other_model_files_beside_the_shipped_one(capsys: pytest.CaptureFixture[str]) -> None:
    assert coop(["bench-forecast", "--peds", "1", "--samples", "2", "--reps", "1", "--threads", "1", "--compare",
                 "--no-steps", "--versus", str(MODELS_DIR / "eth.pt"), str(MODELS_DIR / "zara1.pt"),
                 "--versus-cells", "4x3", "2x2"]) == 0
    out = capsys.readouterr().out
    header = next(line for line in out.splitlines() if line.startswith("| P | N | models/default.pt"))
    assert "models/eth.pt (hidden" in header and "models/zara1.pt / models/default.pt" in header.replace(
        " (hidden 16)", "").replace(" (hidden 32)", "")
    rows = [line.split("|")[1:-1] for line in out.splitlines() if line.startswith(("| 4 | 3 |", "| 2 | 2 |"))]
    assert len(rows) == 2 and all(len(r) == 2 + 3 + 2 and r[-1].strip().endswith("x") for r in rows)
    assert coop(["bench-forecast", "--versus", "missing.pt"]) == 2
    assert coop(["bench-forecast", "--versus-cells", "7"]) == 2


def test_bench_forecast_times_the_parts_beside_one_call(capsys: pytest.CaptureFixture[str]) -> None:
    assert coop(["bench-forecast", "--peds", "1", "--samples", "2", "--reps", "1", "--threads", "2", "--compare",
                 "--no-steps", "--naive-max-passes", "0", "--split-cells", "6x3"]) == 0
    out = capsys.readouterr().out
    assert "| P | N | one call ms/tick (median) | one call min | parts ms/tick (median) |" in out
    rows = [line.split("|")[1:-1] for line in out.splitlines() if line.startswith("| 6 | 3 |")]
    assert len(rows) == 1 and len(rows[0]) == 7 and rows[0][-1].strip().endswith("x")
    assert coop(["bench-forecast", "--split-cells", "6"]) == 2
