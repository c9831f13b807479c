"""`coop bench-forecast --floor`: the forecaster's matrix products alone (ego/bench/floor.py) count and run
exactly the products the model does."""

from __future__ import annotations

import pytest

from ego.bench.floor import ProductsAlone, block_rows, call_flops, part_blocks, pass_products
from ego.forecast.registry import MODELS_DIR
from shared.cli import main as coop


def lstm_flops(steps: int, inputs: int, hidden: int) -> int:
    """One LSTM over `steps` steps, by hand: 4 gates, each an input and a recurrent product per step."""
    return steps * 2 * 4 * hidden * (inputs + hidden)


def test_the_products_of_a_pass_are_the_models_counted_by_hand() -> None:
    # the default shape: 2 layers per side, hidden 32, embedding 32, 8 observed and 12 forecast steps
    by_hand = (lstm_flops(8, 32, 32) + lstm_flops(8, 32, 32) + lstm_flops(12, 32, 32) + lstm_flops(12, 32, 32)
               + 12 * 2 * 32 * 5)
    assert call_flops(pass_products(32, 32), 1) == by_hand
    assert call_flops(pass_products(32, 32), 1000 * 20) == 20000 * by_hand
    # a shape like the compact one: 1 layer per side, decoder stride 2 (6 decoder steps, each giving 2 forecast steps)
    compact = lstm_flops(8, 64, 64) + lstm_flops(6, 64, 64) + 6 * 2 * 64 * 10
    assert call_flops(pass_products(64, 64, layers=1, stride=2), 1) == compact
    # decoder 1 projected once: its 12 input products become one
    hoisted = by_hand - 11 * 2 * 32 * 4 * 32
    assert call_flops(pass_products(32, 32, hoisted=True), 1) == hoisted


@pytest.mark.parametrize(("windows", "samples", "chunk"), [(1000, 20, 2048), (7, 3, 4), (100, 100, 2048), (1, 5, 2)])
def test_the_blocks_cover_every_pass_once_and_the_timed_work_is_the_counted_work(windows: int, samples: int,
                                                                                   chunk: int) -> None:
    blocks = block_rows(windows, samples, chunk)
    assert sum(blocks) == windows * samples and all(b % samples == 0 for b in blocks)
    assert all(b <= chunk + samples for b in blocks) or len(blocks) == windows  # whole windows per block
    parts = part_blocks(windows, samples, chunk, 2)
    assert sum(map(sum, parts)) == windows * samples and len(parts) == min(2, windows)
    products = pass_products(16, 8)
    alone = ProductsAlone(products, blocks)
    done = sum(times * 2 * a.shape[0] * a.shape[1] * w.shape[1] for times, a, w, _, _ in alone.work)
    assert done == call_flops(products, windows * samples)


def test_bench_forecast_prints_the_floor_table(capsys: pytest.CaptureFixture[str]) -> None:
    assert coop(["bench-forecast", "--model", str(MODELS_DIR / "default.pt"), "--peds", "1", "--samples", "2",
                 "--reps", "1", "--threads", "2", "--compare", "--no-steps", "--naive-max-passes", "0",
                 "--split-cells", "--floor", "6x3"]) == 0
    out = capsys.readouterr().out
    assert "GFLOP/s on 2 thread(s)" in out
    rows = [line.split("|")[1:-1] for line in out.splitlines() if line.startswith("| 6 | 3 |")]
    assert len(rows) == 1 and len(rows[0]) == 8
    gflop = float(rows[0][2].split("(")[0])
    assert gflop == pytest.approx(call_flops(pass_products(32, 32), 18) / 1e9, abs=0.005)
    assert coop(["bench-forecast", "--floor", "6"]) == 2  # a cell is P x N
