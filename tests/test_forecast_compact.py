"""The LSTM's compact shapes (`layers=1`, decoder `stride`): the same function as a plain per-cell reading,
masks laid out as documented, files that keep their shape through export, re-export and training."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from ego.bench.forecast import script
from ego.forecast.lstm_runtime import load_torchscript
from ego.training.lstm_model import LstmEncoderDecoder, to_canonical, windows_per_block
from ego.training.train import eager_from_torchscript, export_torchscript, reexport_torchscript
from tests.test_forecast_model import walks

torch.set_num_threads(1)


def cell_of(lstm: nn.LSTM) -> nn.LSTMCell:
    """An LSTMCell with the weights of the one-layer `lstm`."""
    cell = nn.LSTMCell(lstm.input_size, lstm.hidden_size)
    cell.load_state_dict({k.removesuffix("_l0"): v for k, v in lstm.state_dict().items()})
    return cell


def reference_core(m: LstmEncoderDecoder, x: torch.Tensor, n: int, u: torch.Tensor | None) -> torch.Tensor:
    """A plain reading of a 1-layer model: LSTM cells step by step, each row its own masks cut from the one
    uniform draw `u` as `dropout_masks` documents (embedding, then the encoded vector, then decoder 1);
    None: dropout off. Returns (B * n, 12, 5) canonical."""
    b = x.shape[0]
    rows = b * n
    e_size, h_size, k = m.embed_size, m.hidden, m.stride
    keep = 1.0 / (1.0 - m.p)
    if u is None:
        e_mask = torch.ones(rows, e_size)
        z_mask = d_mask = torch.ones(rows, h_size)
    else:
        kept = (u >= m.p).float() * keep
        e_mask = kept[: rows * e_size].view(rows, e_size)
        z_mask = kept[rows * e_size: rows * (e_size + h_size)].view(rows, h_size)
        d_mask = kept[rows * (e_size + h_size):].view(rows, h_size)
    enc, dec = cell_of(m.enc1), cell_of(m.dec1)
    out = torch.zeros(rows, 12, 5)
    for r in range(rows):
        w = r // n
        h = c = torch.zeros(1, h_size)
        for t in range(8):
            e = F.relu(m.embed(x[w : w + 1, t])) * e_mask[r]
            h, c = enc(e, (h, c))
        z = F.relu(h) * z_mask[r]
        for j in range(12 // k):
            h, c = dec(z, (h, c))
            o = m.head(F.relu(h) * d_mask[r]).view(k, 5)
            for i in range(k):
                step = j * k + i
                la, lc = torch.exp(o[i, 2].clamp(-7.0, 4.0)), torch.exp(o[i, 4].clamp(-7.0, 4.0))
                lb = o[i, 3]
                out[r, step, 0:2] = o[i, 0:2] + x[w, -1, 2:4] * (step + 1) * 0.4
                out[r, step, 2:5] = torch.stack([la * la + 1e-4, la * lb, lb * lb + lc * lc + 1e-4])
    return out


@torch.no_grad()
@pytest.mark.parametrize("stride", [1, 2, 3])
def test_one_layer_model_is_the_plain_cell_by_cell_reading(stride: int) -> None:
    torch.manual_seed(stride)
    m = LstmEncoderDecoder(hidden=8, embed=6, dropout=0.3, chunk_rows=4, layers=1, stride=stride).eval()
    s = script(m)
    x, _, _, _ = to_canonical(torch.as_tensor(walks(3, seed=stride)))
    torch.testing.assert_close(s.core(x, 1, False), reference_core(m, x, 1, None), rtol=1e-5, atol=1e-5)
    n = 3  # 9 rows in blocks of 4: the masks are cut from one draw whatever the blocks
    torch.manual_seed(21)
    sampled = s.core(x, n, True)
    torch.manual_seed(21)
    u = torch.rand(3 * n * (6 + 2 * 8))
    torch.testing.assert_close(sampled, reference_core(m, x, n, u), rtol=1e-5, atol=1e-5)
    # the reference can disagree: the masks of another draw give other samples
    assert float((reference_core(m, x, n, torch.rand_like(u)) - sampled).abs().max()) > 1e-3


def test_shapes_are_checked_and_a_one_layer_file_holds_only_its_weights(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="layers"):
        LstmEncoderDecoder(8, 8, layers=3)
    for bad in (0, 5, 7):
        with pytest.raises(ValueError, match="stride"):
            LstmEncoderDecoder(8, 8, stride=bad)
    torch.manual_seed(0)
    compact = LstmEncoderDecoder(8, 8, 0.2, layers=1, stride=2)
    keys = set(compact.state_dict())
    assert not any(k.startswith(("enc2.", "dec2.")) for k in keys)
    assert compact.state_dict()["head.weight"].shape == (10, 8)
    path = tmp_path / "compact.pt"
    export_torchscript(compact, path)
    loaded = load_torchscript(path)
    assert (int(loaded.layers), int(loaded.stride)) == (1, 2)
    eager = eager_from_torchscript(path)
    assert (eager.layers, eager.stride) == (1, 2)
    obs = torch.as_tensor(walks(4, seed=5))
    with torch.no_grad():
        torch.manual_seed(3)
        before = loaded.predictive(obs, 5, False)
        reexport_torchscript(path)
        torch.manual_seed(3)
        after = load_torchscript(path).predictive(obs, 5, False)
    assert torch.equal(before, after)


@pytest.mark.parametrize("name", ["obs_noise/default.pt", "default.pt"])
def test_shipped_files_old_and_new_load_as_the_paper_shape(name: str) -> None:
    # obs_noise/default.pt was written before `layers`, `stride` and `tasks` existed (it was not re-exported):
    # its shape is read as the paper's; default.pt was re-exported and names its shape
    path = Path(__file__).resolve().parents[1] / "ego" / "models" / name
    shipped = load_torchscript(path)
    assert hasattr(shipped, "layers") == (name == "default.pt")
    eager = eager_from_torchscript(path)
    assert (eager.layers, eager.stride) == (2, 1)
    obs = torch.as_tensor(walks(6, seed=9))
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.manual_seed(4)
        a = shipped.predictive(obs, 7, False)
        torch.manual_seed(4)
        b = torch.jit.script(eager).predictive(obs, 7, False)
    assert torch.equal(a, b)
    np.testing.assert_array_equal(a.numpy(), b.numpy())


def test_blocks_are_even_multiples_of_the_tasks_and_cover_every_window() -> None:
    assert windows_per_block(1000, 20, 2048, 2) == 100  # 20000 rows: 10 blocks of 100 windows
    assert windows_per_block(32, 100, 2048, 2) == 16  # 3200 rows: 2 blocks (one would hold 1152 rows more)
    assert windows_per_block(32, 100, 2048, 1) == 16  # one task: as many blocks as 2048-row ones, evened out
    assert windows_per_block(1, 100, 2048, 2) == 1  # one window cannot be split
    assert windows_per_block(3, 1, 2048, 2) == 2  # 3 windows in 2 blocks (2 + 1)
    for windows in range(1, 60):
        for n, chunk, tasks in ((1, 8, 2), (7, 16, 3), (20, 2048, 2), (5, 3, 1)):
            per = windows_per_block(windows, n, chunk, tasks)
            least = -(-windows * n // chunk)  # blocks of chunk rows at most
            assert 1 <= per <= -(-windows // min(windows, least))  # split at least as finely as the chunks ask
            assert per <= -(-windows // min(windows, tasks))  # split at least as finely as the tasks ask
            assert (per - 1) * n < chunk or per == 1  # one window fewer would fit in a chunk


@torch.no_grad()
@pytest.mark.parametrize("layers,stride", [(2, 1), (1, 2)])
def test_parallel_blocks_give_the_samples_of_one_task(layers: int, stride: int) -> None:
    # the blocks of a call, run as 1, 2 or 3 TorchScript tasks, cut the same masks from the same draw: the
    # same samples, bit for bit
    torch.manual_seed(0)
    m = script(LstmEncoderDecoder(hidden=8, embed=6, dropout=0.3, chunk_rows=10, layers=layers, stride=stride).eval())
    obs = torch.as_tensor(walks(7, seed=1))
    outs = []
    for tasks in (1, 2, 3):
        m.tasks = tasks
        torch.manual_seed(5)
        outs.append(m.predictive(obs, 4, False))
    assert torch.equal(outs[0], outs[1]) and torch.equal(outs[0], outs[2])
    torch.manual_seed(6)
    assert not torch.equal(m.predictive(obs, 4, False), outs[0])
