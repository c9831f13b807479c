"""The paper's LSTM encoder-decoder with explicit (MC-switchable) dropout, as a TorchScript-able module.

Encoder: Linear embedding of {x, y, u, v} -> LSTM -> LSTM (8 steps). Decoder: LSTM -> LSTM (12 steps) fed the
encoded vector, started from the encoder's states, then a Linear head giving per step a mean offset from
constant velocity and a Cholesky factor of the 2x2 covariance. `layers=1` keeps one LSTM on each side;
`stride=k` lets each decoder step emit k forecast steps (12 / k decoder steps, a head k times as wide): the
cost of a call is nearly proportional to the LSTM steps it runs, 40 for the paper's shape, 14 for 1 layer
with stride 2. ReLU and dropout follow every layer. Dropout
is explicit, one mask per sequence shared over its time steps (variational RNN dropout), and switchable
by a flag so it stays on at inference (MC dropout), unlike `nn.LSTM(dropout=)`. The module canonicalises its input (origin at the last observed position, +x along
the observed displacement) and maps its outputs back, so callers use any 2-D frame. `predictive_drawn` takes a
call's dropout draw from the caller, so that the runtime can run a call's pedestrians as parts in parallel
threads with the one call's masks (`uniform_rows` cuts each part's share).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from shared.timegrid import PRED_STEPS, STEP_S

MIN_DISPLACEMENT_M = 1e-3
VAR_FLOOR_M2 = 1e-4


def canonical_pose(obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Origin (P, 2), cos and sin (P,) of the heading, from `obs` (P, T, >=2) metres; c = R (p - origin)
    with R = [[cos, sin], [-sin, cos]]. Same rule as ego.forecast.canonical (numpy)."""
    origin = obs[:, -1, 0:2]
    d = origin - obs[:, 0, 0:2]
    norm = torch.sqrt((d * d).sum(-1))
    moving = norm > 1e-3  # MIN_DISPLACEMENT_M (TorchScript cannot read module floats)
    safe = torch.where(moving, norm, torch.ones_like(norm))
    cos = torch.where(moving, d[:, 0] / safe, torch.ones_like(norm))
    sin = torch.where(moving, d[:, 1] / safe, torch.zeros_like(norm))
    return origin, cos, sin


def rotate(xy: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Applies R = [[cos, sin], [-sin, cos]] to (P, ..., 2); cos, sin (P,) broadcast over the middle dims."""
    shape = [cos.shape[0]] + [1] * (xy.dim() - 2)
    c = cos.reshape(shape)
    s = sin.reshape(shape)
    x = xy[..., 0]
    y = xy[..., 1]
    return torch.stack([c * x + s * y, -s * x + c * y], dim=-1)


def to_canonical(obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(P, T, 4) states -> canonical states (P, T, 4), origin (P, 2), cos, sin (P,)."""
    origin, cos, sin = canonical_pose(obs)
    pos = rotate(obs[..., 0:2] - origin.unsqueeze(1), cos, sin)
    vel = rotate(obs[..., 2:4], cos, sin)
    return torch.cat([pos, vel], dim=-1), origin, cos, sin


def params_from_canonical(
    out: torch.Tensor, origin: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor
) -> torch.Tensor:
    """(P, ..., 5) {x, y, sxx, sxy, syy} canonical -> input frame (R^T applied to means and covariances)."""
    mean = rotate(out[..., 0:2], cos, -sin)  # R^T is the rotation by -heading
    shape = [cos.shape[0]] + [1] * (out.dim() - 2)
    origin_b = origin.reshape(shape + [2])
    c = cos.reshape(shape)
    s = sin.reshape(shape)
    a = out[..., 2]
    b = out[..., 3]
    d = out[..., 4]
    # Sigma_in = R^T Sigma R, R^T = [[c, -s], [s, c]]
    sxx = c * c * a - 2.0 * c * s * b + s * s * d
    sxy = c * s * a + (c * c - s * s) * b - c * s * d
    syy = s * s * a + 2.0 * c * s * b + c * c * d
    return torch.cat([mean + origin_b, torch.stack([sxx, sxy, syy], dim=-1)], dim=-1)


class LstmEncoderDecoder(nn.Module):
    """`core` maps canonical states (B, 8, 4) to canonical per-step Gaussians (B, 12, 5) {x, y, sxx, sxy, syy}.

    The LSTMs run time-major (T, rows, F), the layout of the CPU's fused (oneDNN) kernel, so no transposes go
    in or out of them; `chunk_rows` bounds the rows run through the network at once (whole windows, each
    with all its samples), which keeps one block's activations in the CPU's L2 cache. With `tasks` > 1 the
    blocks, a multiple of `tasks` of them, run as parallel TorchScript tasks (`torch.jit.fork`, on torch's
    inter-op threads): off by default (1) and set by no runtime, as its gain did not hold up from run to run
    here and a process that had forked them once aborted at exit (README "Parallel blocks"). None of these is part of the state
    dict: files exported by older code load into this module unchanged.
    """

    __constants__ = ["layers", "stride"]

    def __init__(self, hidden: int = 64, embed: int = 64, dropout: float = 0.1, chunk_rows: int = 2048,
                 layers: int = 2, stride: int = 1, tasks: int = 1) -> None:
        super().__init__()
        if layers not in (1, 2):
            raise ValueError(f"layers must be 1 or 2, got {layers}")
        if stride < 1 or PRED_STEPS % stride:
            raise ValueError(f"stride must divide {PRED_STEPS}, got {stride}")
        self.hidden = hidden
        self.embed_size = embed
        self.p = dropout
        self.chunk_rows = chunk_rows
        self.tasks = tasks
        self.layers = layers
        self.stride = stride
        self.step_s = STEP_S  # s between grid ticks: TorchScript keeps module attributes, not globals
        self.embed = nn.Linear(4, embed)
        self.enc1 = nn.LSTM(embed, hidden)
        # the second layers exist only in the paper's shape (layers=2): a 1-layer file holds no unused weights
        self.enc2 = nn.LSTM(hidden, hidden) if layers == 2 else None
        self.dec1 = nn.LSTM(hidden, hidden)
        self.dec2 = nn.LSTM(hidden, hidden) if layers == 2 else None
        self.head = nn.Linear(hidden, 5 * stride)
        # per-step scale of the predictive covariance, fitted on validation data (1 = uncalibrated)
        self.register_buffer("cov_scale", torch.ones(PRED_STEPS))

    def core(self, x: torch.Tensor, n_samples: int, sample: bool, u: torch.Tensor | None = None) -> torch.Tensor:
        """`x` (B, 8, 4) canonical states; `n_samples` passes per row (dropout masks differ between them);
        `sample` keeps dropout on. Returns (B * n_samples, 12, 5) canonical, row b * n_samples + i being
        pass i of window b. The embedding (deterministic before its dropout) and the constant-velocity
        extrapolation run once per window. Every dropout mask of the call comes from one `torch.rand`
        draw, in the order the layers use them (embedding, encoder 1, encoded vector, decoder 1, decoder 2;
        within a layer row by row): the same random stream as one draw per layer. `u`: that draw, given
        (`uniform_size` long) instead of drawn here."""
        b = x.shape[0]
        rows = b * n_samples
        drop = sample and self.p > 0.0
        e = F.relu(self.embed(x.transpose(0, 1)))  # (8, B, E)
        k = torch.arange(1, 13, dtype=x.dtype, device=x.device).reshape(12, 1, 1)
        cv = x[:, -1, 2:4].unsqueeze(0) * (k * self.step_s)  # (12, B, 2)
        if drop:
            masks = dropout_masks(rows, self.embed_size, self.hidden, self.p, x.dtype, x.device, 2 * self.layers, u)
            e_mask = masks[: rows * self.embed_size].view(rows, self.embed_size)
            h_mask = masks[rows * self.embed_size :].view(2 * self.layers, rows, self.hidden)
        else:
            e_mask = torch.empty(0, dtype=x.dtype, device=x.device)
            h_mask = e_mask
        per = windows_per_block(b, n_samples, self.chunk_rows, self.tasks)
        # with tasks > 1 the blocks run as parallel TorchScript tasks (oneDNN's LSTM uses one core per call here)
        futures: list[torch.jit.Future[torch.Tensor]] = []
        done: list[torch.Tensor] = []
        for w0 in range(0, b, per):
            w1 = min(b, w0 + per)
            r0 = w0 * n_samples
            r1 = w1 * n_samples
            args = (e[:, w0:w1], cv[:, w0:w1], e_mask[r0:r1] if drop else e_mask, h_mask[:, r0:r1] if drop else h_mask)
            if self.tasks > 1:
                futures.append(torch.jit.fork(self.block, args[0], args[1], args[2], args[3], n_samples, drop))
            else:  # one task: no fork at all, so torch's inter-op pool is never started
                done.append(self.block(args[0], args[1], args[2], args[3], n_samples, drop))
        out = done + [torch.jit.wait(f) for f in futures]
        # contiguous as before: the aggregation's sums then add in the same order, to the last bit
        return torch.cat(out, 0) if len(out) > 1 else out[0].contiguous()

    def block(self, e: torch.Tensor, cv: torch.Tensor, e_mask: torch.Tensor, h_mask: torch.Tensor,
              n_samples: int, drop: bool) -> torch.Tensor:
        """One block of W windows: embeddings `e` (8, W, E), constant-velocity means `cv` (12, W, 2), masks
        `e_mask` (W * N, E) and `h_mask` (2 * layers, W * N, H) already scaled by 1 / (1 - p) (unused unless
        `drop`). Returns (W * N, 12, 5) canonical (a transposed view)."""
        z, h1, c1, h2, c2 = self.encode(e, e_mask, h_mask, n_samples, drop)
        d1, _ = self.dec1(z.expand(12 // self.stride, z.shape[0], self.hidden), (h1, c1))
        return self.decode_rest(F.relu(d1), h2, c2, cv, h_mask, n_samples, drop)

    def encode(self, e: torch.Tensor, e_mask: torch.Tensor, h_mask: torch.Tensor, n_samples: int,
               drop: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The encoders of `block`: the encoded vector z (W * N, H) and both encoders' final (h, c) (with one
        layer, the second pair repeats the first: unused)."""
        t, w, f = e.shape
        rows = w * n_samples
        if drop:  # the product broadcasts the window's embedding over its samples: no expanded copy
            xin = (e.unsqueeze(2) * e_mask.view(1, w, n_samples, f)).view(t, rows, f)
        else:
            xin = e.unsqueeze(2).expand(t, w, n_samples, f).reshape(t, rows, f)
        if self.enc2 is None:
            _, (h1, c1) = self.enc1(xin)
            h2, c2 = h1, c1
        else:
            o1, (h1, c1) = self.enc1(xin)
            o1 = F.relu(o1)
            if drop:
                o1 = o1 * h_mask[0]
            _, (h2, c2) = self.enc2(o1)
        z = F.relu(h2[0])
        if drop:
            z = z * h_mask[self.layers - 1]
        return z, h1, c1, h2, c2

    def decode_rest(self, d1: torch.Tensor, h2: torch.Tensor, c2: torch.Tensor, cv: torch.Tensor,
                    h_mask: torch.Tensor, n_samples: int, drop: bool) -> torch.Tensor:
        """`block` after decoder 1: its activated output `d1` (12 / stride, W * N, H) through decoder 2 (two
        layers; started from encoder 2's state) and the head, to (W * N, 12, 5) canonical (a transposed view)."""
        rows = d1.shape[1]
        w = cv.shape[1]
        if self.dec2 is None:
            d2 = d1
        else:
            if drop:
                d1 = d1 * h_mask[2]
            d2, _ = self.dec2(d1, (h2, c2))
            d2 = F.relu(d2)
        if drop:
            d2 = d2 * h_mask[2 * self.layers - 1]
        out = self.head(d2)  # (12 / stride, rows, 5 * stride)
        if self.stride > 1:  # decoder step j emits forecast steps j * stride .. j * stride + stride - 1
            k = out.shape[0]
            out = out.view(k, rows, self.stride, 5).transpose(1, 2).reshape(12, rows, 5)
        # mean = constant-velocity extrapolation + learned offset; covariance from a Cholesky factor
        mean = (out[..., 0:2].view(12, w, n_samples, 2) + cv.unsqueeze(2)).view(12, rows, 2)
        la = torch.exp(out[..., 2].clamp(-7.0, 4.0))
        lc = torch.exp(out[..., 4].clamp(-7.0, 4.0))
        lb = out[..., 3]
        sxx = la * la + 1e-4  # VAR_FLOOR_M2
        sxy = la * lb
        syy = lb * lb + lc * lc + 1e-4
        return torch.cat([mean, torch.stack([sxx, sxy, syy], dim=-1)], dim=-1).transpose(0, 1)

    def forward(self, obs: torch.Tensor, n_samples: int) -> torch.Tensor:
        """MC-dropout samples. `obs` (P, 8, 4) float32 {x, y, u, v} m and m/s, any frame. Returns
        (P, N, 12, 5) {x, y, sxx, sxy, syy} (m, m^2) in the input frame, one row per dropout sample;
        the P x N passes run in blocks of `chunk_rows`. Seed with torch.manual_seed for repeatable samples."""
        x, origin, cos, sin = to_canonical(obs)
        out = self.core(x, n_samples, True).reshape(x.shape[0], n_samples, 12, 5)
        return params_from_canonical(out, origin, cos, sin)

    @torch.jit.export
    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """Dropout off: (P, 8, 4) -> (P, 1, 12, 5) in the input frame, identical on every call."""
        x, origin, cos, sin = to_canonical(obs)
        out = self.core(x, 1, False).unsqueeze(1)
        return params_from_canonical(out, origin, cos, sin)

    @torch.jit.export
    def uniform_size(self, rows: int) -> int:
        """Length of the one uniform draw behind every dropout mask of a call of `rows` passes (P x N); 0
        without dropout (the call then draws nothing)."""
        if self.p <= 0.0:
            return 0
        return rows * (self.embed_size + 2 * self.layers * self.hidden)

    @torch.jit.export
    def uniform_rows(self, u: torch.Tensor, rows: int, r0: int, r1: int) -> torch.Tensor:
        """The part of a call's draw `u` (of `rows` passes) that passes r0 .. r1 - 1 use, laid out as a call of
        r1 - r0 passes draws it: a call split by pedestrians then gives each part the masks the whole call
        gives its rows (`predictive_drawn`)."""
        if self.p <= 0.0:
            return u[:0]
        ne = rows * self.embed_size
        e = u[r0 * self.embed_size : r1 * self.embed_size]
        h = u[ne:].view(2 * self.layers, rows, self.hidden)[:, r0:r1].reshape(-1)
        return torch.cat([e, h])

    @torch.jit.export
    def predictive_drawn(self, obs: torch.Tensor, n_samples: int, spread_only: bool, u: torch.Tensor) -> torch.Tensor:
        """`predictive` with the call's uniform draw `u` given (`uniform_size(P * n_samples)` long, or a part
        cut by `uniform_rows`): the same output as `predictive` after torch.rand drew `u`, so the pedestrians
        of a call can run as parts in parallel threads with the one call's masks (their forecasts equal the one
        call's up to float rounding in the last bits)."""
        x, origin, cos, sin = to_canonical(obs)
        s = self.core(x, n_samples, True, u).reshape(x.shape[0], n_samples, 12, 5)
        scale = self.cov_scale  # a buffer; nn.Module.__getattr__ types it Tensor | Module
        return params_from_canonical(aggregate(s, spread_only, scale), origin, cos, sin)  # type: ignore[arg-type]

    @torch.jit.export
    def predictive(self, obs: torch.Tensor, n_samples: int, spread_only: bool = False) -> torch.Tensor:
        """MC-dropout predictive Gaussian (P, 12, 5) in the input frame, calibration (`cov_scale`) applied.

        Mean = mean of the sample means. Covariance = covariance of the sample means + mean of the sample
        covariances (law of total variance); `spread_only` gives the paper's variant (sample spread only).
        """
        x, origin, cos, sin = to_canonical(obs)
        s = self.core(x, n_samples, True).reshape(x.shape[0], n_samples, 12, 5)
        scale = self.cov_scale  # a buffer; nn.Module.__getattr__ types it Tensor | Module
        return params_from_canonical(aggregate(s, spread_only, scale), origin, cos, sin)  # type: ignore[arg-type]


def windows_per_block(windows: int, n_samples: int, chunk_rows: int, tasks: int) -> int:
    """Windows per block of a call of `windows` x `n_samples` rows: as many blocks as `chunk_rows`-row ones
    would take, rounded up to a multiple of `tasks` (the TorchScript tasks that run them side by side) and
    at most one per window, as even as whole windows allow (so a block may pass `chunk_rows` by less than a
    window)."""
    rows = windows * max(n_samples, 1)
    blocks = max(1, (rows + chunk_rows - 1) // chunk_rows)
    if tasks > 1:
        blocks = min(windows, (blocks + tasks - 1) // tasks * tasks)
    return max(1, (windows + blocks - 1) // blocks)


def dropout_masks(rows: int, embed: int, hidden: int, p: float, dtype: torch.dtype,
                  device: torch.device, hidden_masks: int = 4, u: torch.Tensor | None = None) -> torch.Tensor:
    """Every variational dropout mask of one pass (Gal & Ghahramani 2016, the RNN dropout MC dropout is
    grounded on: one mask per sequence, shared by its time steps), flat: rows x `embed` for the embedding,
    then `hidden_masks` x rows x `hidden` (two layers: encoder 1's output, the encoded vector, decoder 1,
    decoder 2; one layer: the encoded vector, decoder 1). Kept units are 1 / (1 - p), dropped ones 0. One
    `torch.rand` call, the same stream as one call per mask in turn; or `u`, that draw made by the caller."""
    size = rows * (embed + hidden_masks * hidden)
    if u is None:
        u = torch.rand(size, dtype=dtype, device=device)
    elif u.numel() != size:
        raise ValueError(f"the uniform draw of {rows} passes holds {size} values, got {u.numel()}")
    return (u >= p) * (1.0 / (1.0 - p))  # bool x float: the kept units in one pass


def aggregate(samples: torch.Tensor, spread_only: bool, cov_scale: torch.Tensor) -> torch.Tensor:
    """(P, N, 12, 5) samples -> (P, 12, 5) predictive mean and covariance, times `cov_scale` (12,)."""
    mean = samples[..., 0:2].mean(1)
    dev = samples[..., 0:2] - mean.unsqueeze(1)
    n = samples.shape[1]
    denom = float(max(n - 1, 1))
    cxx = (dev[..., 0] * dev[..., 0]).sum(1) / denom
    cxy = (dev[..., 0] * dev[..., 1]).sum(1) / denom
    cyy = (dev[..., 1] * dev[..., 1]).sum(1) / denom
    cov = torch.stack([cxx, cxy, cyy], dim=-1)
    if not spread_only:
        cov = cov + samples[..., 2:5].mean(1)
    return torch.cat([mean, cov * cov_scale.reshape(1, 12, 1)], dim=-1)
