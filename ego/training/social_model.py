"""The paper's LSTM encoder-decoder with a social context: attention over the neighbours, as a TorchScript module.

Per pedestrian, in its canonical frame (origin at its last observed position, +x along its observed
displacement, as `lstm_model`): each neighbour's 8 observed steps become 8 x {dx, dy, du, dv} (its position
and velocity minus the pedestrian's at the same step, rotated by the pedestrian's heading; zero where the
step is not observed) plus the 8 step-validity bits, one small MLP maps that to a key and a value, and the
encoded vector z of the ego LSTM asks (query) once, after the last observed step. The softmax runs over the
neighbours within `radius` (m, smallest distance over their valid steps) and a learned "nobody" slot of value
zero, so the model can ignore every neighbour; the context enters as z + sigmoid(gate) * W c with the gate
started near 0 ("no neighbours"). Decoder, head, output parameterisation (constant velocity + offset,
Cholesky covariance) and variational MC dropout are the LSTM's, with one more mask on the context.

Two ways in: `forward`/`deterministic`/`predictive(obs (P, 8, 4), ...)` take ONE SCENE AT ONE TIME (each row
is every other row's neighbour; the nearest `max_neighbours` within `radius` count), the runtime contract of
`LstmForecaster`; `scene_samples(obs, neighbours, mask, n)` takes explicit padded neighbours (W, K, 8, 4) in
the same frame as `obs`, for training and evaluation on scene windows.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from ego.training.lstm_model import aggregate, params_from_canonical, rotate, to_canonical
from shared.timegrid import PRED_STEPS, STEP_S

NEIGHBOUR_FEATURES = 8 * 4 + 8  # per neighbour: 8 steps x {dx, dy, du, dv} and 8 validity bits
FUTURE_FEATURES = 5  # per neighbour and forecast step: {dx, dy, du, dv, distance}, constant velocity
FAR_M = 1e6  # distance of an absent neighbour


def neighbour_features(x: torch.Tensor, nb: torch.Tensor, nb_mask: torch.Tensor, radius: float
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """Features (B, K, 40) and usable flags (B, K) bool of canonical neighbours.

    `x` (B, 8, 4) the pedestrians' canonical states; `nb` (B, K, 8, 4) their neighbours in the same
    per-row canonical frame; `nb_mask` (B, K, 8) bool, True where a step is observed. A neighbour is usable
    when some observed step lies within `radius` m of the pedestrian at that step."""
    m = nb_mask.to(x.dtype)
    rel = (nb - x.unsqueeze(1)) * m.unsqueeze(-1)  # (B, K, 8, 4)
    d = torch.sqrt((rel[..., 0:2] ** 2).sum(-1))
    d = torch.where(nb_mask, d, torch.full_like(d, 1e6)).min(-1)[0]  # FAR_M
    usable = d <= radius
    feat = torch.cat([rel.flatten(2), m], dim=-1) * usable.unsqueeze(-1).to(x.dtype)
    return feat, usable


def batch_neighbours(obs: torch.Tensor, origin: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor,
                     k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The other rows of one scene as neighbours: (P, K', 8, 4) in each row's canonical frame and their masks
    (P, K', 8), the K' = min(k, P - 1) nearest (smallest distance over the 8 steps) first."""
    p = obs.shape[0]
    kk = min(k, p - 1)
    if kk <= 0:
        return torch.zeros(p, 0, obs.shape[1], 4, dtype=obs.dtype), torch.zeros(p, 0, obs.shape[1],
                                                                               dtype=torch.bool)
    others = obs.unsqueeze(0).expand(p, p, obs.shape[1], 4)  # [i, j] = row j seen from row i
    pos = rotate(others[..., 0:2] - origin.reshape(p, 1, 1, 2), cos, sin)
    vel = rotate(others[..., 2:4], cos, sin)
    d = torch.sqrt(((obs[:, None, :, 0:2] - obs[None, :, :, 0:2]) ** 2).sum(-1)).min(-1)[0]
    d = d + torch.eye(p, dtype=obs.dtype) * 1e6  # FAR_M (TorchScript reads no globals): not its own neighbour
    idx = torch.argsort(d, dim=1)[:, :kk]
    states = torch.cat([pos, vel], dim=-1)
    chosen = torch.gather(states, 1, idx.reshape(p, kk, 1, 1).expand(p, kk, obs.shape[1], 4))
    return chosen, torch.ones(p, kk, obs.shape[1], dtype=torch.bool)


class SocialEncoderDecoder(nn.Module):
    """`core(x, feat, usable, n_samples, sample)` maps canonical states (B, 8, 4) and neighbour features
    (B, K, 40) / usable flags (B, K) to canonical per-step Gaussians (B * N, 12, 5) {x, y, sxx, sxy, syy}.

    `social`: size of the attention's keys and values; `radius` m; `max_neighbours`: the K nearest the
    runtime entry points take from a scene; `gate_init`: the gate's initial logit (sigmoid(-4) = 0.018).

    `future` adds attention at every decoder step: each neighbour seen at the last observed step is
    extrapolated, as the pedestrian is, by constant velocity, and its relative position, velocity and distance
    at forecast step k are what decoder 1 attends to at step k (query from the encoded vector, a "nobody" slot
    of its own, its own gate started at `gate_init` and its own MC-dropout mask); the context enters decoder
    1's input at that step. No recurrence is added: the extrapolations are known before decoding."""

    __constants__ = ["future"]

    def __init__(self, hidden: int = 32, embed: int = 32, dropout: float = 0.1, social: int = 16,
                 radius: float = 4.0, max_neighbours: int = 16, gate_init: float = -4.0,
                 future: bool = False) -> None:
        super().__init__()
        self.future = future
        self.hidden = hidden
        self.embed_size = embed
        self.social = social
        self.p = dropout
        self.radius = radius
        self.max_neighbours = max_neighbours
        self.step_s = STEP_S
        self.embed = nn.Linear(4, embed)
        self.enc1 = nn.LSTM(embed, hidden)
        self.enc2 = nn.LSTM(hidden, hidden)
        self.nb_mlp = nn.Linear(NEIGHBOUR_FEATURES, social)
        self.key = nn.Linear(social, social)
        self.value = nn.Linear(social, social)
        self.query = nn.Linear(hidden, social)
        self.nobody = nn.Parameter(torch.zeros(1))  # score of the "no neighbour" slot
        self.out = nn.Linear(social, hidden)
        self.gate = nn.Parameter(torch.full((1,), gate_init))
        if future:  # only then in the state dict: files without it load unchanged
            self.f_mlp = nn.Linear(FUTURE_FEATURES, social)
            self.f_key = nn.Linear(social, social)
            self.f_value = nn.Linear(social, social)
            self.f_query = nn.Linear(hidden, social)
            self.f_nobody = nn.Parameter(torch.zeros(1))
            self.f_out = nn.Linear(social, hidden)
            self.f_gate = nn.Parameter(torch.full((1,), gate_init))
        self.dec1 = nn.LSTM(hidden, hidden)
        self.dec2 = nn.LSTM(hidden, hidden)
        self.head = nn.Linear(hidden, 5)
        self.register_buffer("cov_scale", torch.ones(PRED_STEPS))

    def _mask(self, rows: int, size: int, drop: bool, x: torch.Tensor) -> torch.Tensor:
        """A variational dropout mask (rows, size) scaled by 1 / (1 - p), or ones without dropout."""
        if not drop:
            return torch.ones(rows, size, dtype=x.dtype)
        return (torch.rand(rows, size, dtype=x.dtype) >= self.p) * (1.0 / (1.0 - self.p))

    def core(self, x: torch.Tensor, feat: torch.Tensor, usable: torch.Tensor, n_samples: int,
             sample: bool) -> torch.Tensor:
        """`x` (B, 8, 4) canonical; `feat` (B, K, 40), `usable` (B, K) from `neighbour_features`; `n_samples`
        passes per row, dropout on with `sample`. Returns (B * N, 12, 5) canonical, row b * N + i = pass i."""
        b = x.shape[0]
        n = n_samples
        rows = b * n
        drop = sample and self.p > 0.0
        e = F.relu(self.embed(x.transpose(0, 1)))  # (8, B, E)
        xin = e.unsqueeze(2).expand(8, b, n, self.embed_size).reshape(8, rows, self.embed_size)
        xin = xin * self._mask(rows, self.embed_size, drop, x)
        o1, (h1, c1) = self.enc1(xin)
        o1 = F.relu(o1) * self._mask(rows, self.hidden, drop, x)
        _, (h2, c2) = self.enc2(o1)
        z = F.relu(h2[0])  # (rows, H)
        # attention once, after the last observed step: keys/values per window, queries per pass
        hid = F.relu(self.nb_mlp(feat))  # (B, K, S)
        q = self.query(z).view(b, n, self.social)
        ctx = attend(q, self.key(hid), self.value(hid), usable, self.nobody).reshape(rows, self.social)
        ctx = ctx * self._mask(rows, self.social, drop, x)
        z = z + torch.sigmoid(self.gate) * self.out(ctx)
        z = z * self._mask(rows, self.hidden, drop, x)
        dec_in = z.expand(12, rows, self.hidden)
        if self.future:
            dec_in = dec_in + self._future_context(z, feat, usable, b, n, drop, x)
        d1, _ = self.dec1(dec_in, (h1, c1))
        d1 = F.relu(d1) * self._mask(rows, self.hidden, drop, x)
        d2, _ = self.dec2(d1, (h2, c2))
        d2 = F.relu(d2) * self._mask(rows, self.hidden, drop, x)
        out = self.head(d2)  # (12, rows, 5)
        steps = torch.arange(1, 13, dtype=x.dtype).reshape(12, 1, 1)
        cv = (x[:, -1, 2:4].unsqueeze(0) * (steps * self.step_s))  # (12, B, 2)
        mean = (out[..., 0:2].view(12, b, n, 2) + cv.unsqueeze(2)).view(12, rows, 2)
        la = torch.exp(out[..., 2].clamp(-7.0, 4.0))
        lc = torch.exp(out[..., 4].clamp(-7.0, 4.0))
        lb = out[..., 3]
        sxx = la * la + 1e-4
        sxy = la * lb
        syy = lb * lb + lc * lc + 1e-4
        return torch.cat([mean, torch.stack([sxx, sxy, syy], dim=-1)], dim=-1).transpose(0, 1)

    def _future_context(self, z: torch.Tensor, feat: torch.Tensor, usable: torch.Tensor, b: int, n: int,
                        drop: bool, x: torch.Tensor) -> torch.Tensor:
        """Decoder 1's per-step social input (12, B * N, H): attention at each forecast step over the
        neighbours extrapolated by constant velocity (`future_features`), queried by the encoded vector `z`
        (B * N, H)."""
        rows = b * n
        ff, seen = future_features(feat, usable, self.step_s)  # (12, B, K, 5), (B, K)
        if ff.shape[2] == 0:  # no neighbour slots: zero, where refused neighbours give f_out(0) (as trained)
            return torch.zeros(12, rows, self.hidden, dtype=x.dtype)
        hid = F.relu(self.f_mlp(ff))  # (12, B, K, S)
        q = self.f_query(z).view(b, n, self.social)
        ctx = attend(q, self.f_key(hid), self.f_value(hid), seen, self.f_nobody).reshape(12, rows, self.social)
        ctx = ctx * self._mask(rows, self.social, drop, x)
        return torch.sigmoid(self.f_gate) * self.f_out(ctx)

    def _scene_inputs(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor,
                                                         torch.Tensor, torch.Tensor]:
        x, origin, cos, sin = to_canonical(obs)
        nb, nb_mask = batch_neighbours(obs, origin, cos, sin, self.max_neighbours)
        feat, usable = neighbour_features(x, nb, nb_mask, self.radius)
        return x, feat, usable, origin, cos, sin

    def forward(self, obs: torch.Tensor, n_samples: int) -> torch.Tensor:
        """MC-dropout samples of one scene: `obs` (P, 8, 4) float32 {x, y, u, v} m and m/s, any frame, every
        row a neighbour of every other. Returns (P, N, 12, 5) {x, y, sxx, sxy, syy} in the input frame."""
        x, feat, usable, origin, cos, sin = self._scene_inputs(obs)
        out = self.core(x, feat, usable, n_samples, True).reshape(x.shape[0], n_samples, 12, 5)
        return params_from_canonical(out, origin, cos, sin)

    @torch.jit.export
    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """Dropout off, one scene: (P, 8, 4) -> (P, 1, 12, 5) in the input frame."""
        x, feat, usable, origin, cos, sin = self._scene_inputs(obs)
        out = self.core(x, feat, usable, 1, False).unsqueeze(1)
        return params_from_canonical(out, origin, cos, sin)

    @torch.jit.export
    def predictive(self, obs: torch.Tensor, n_samples: int, spread_only: bool = False) -> torch.Tensor:
        """MC-dropout predictive Gaussian (P, 12, 5) of one scene, `cov_scale` applied (as the LSTM's)."""
        x, feat, usable, origin, cos, sin = self._scene_inputs(obs)
        s = self.core(x, feat, usable, n_samples, True).reshape(x.shape[0], n_samples, 12, 5)
        scale = self.cov_scale
        return params_from_canonical(aggregate(s, spread_only, scale), origin, cos, sin)  # type: ignore[arg-type]

    @torch.jit.export
    def scene_samples(self, obs: torch.Tensor, neighbours: torch.Tensor, mask: torch.Tensor, n_samples: int,
                      sample: bool = True) -> torch.Tensor:
        """Samples (W, N, 12, 5) in the input frame for windows `obs` (W, 8, 4) with explicit neighbours
        (W, K, 8, 4) in the same frame and their step masks (W, K, 8) bool (scene windows)."""
        x, origin, cos, sin = to_canonical(obs)
        nb = canonical_neighbours(neighbours, origin, cos, sin)
        feat, usable = neighbour_features(x, nb, mask, self.radius)
        out = self.core(x, feat, usable, n_samples, sample).reshape(x.shape[0], n_samples, 12, 5)
        return params_from_canonical(out, origin, cos, sin)


def attend(q: torch.Tensor, keys: torch.Tensor, vals: torch.Tensor, ok: torch.Tensor,
           nobody: torch.Tensor) -> torch.Tensor:
    """Scaled dot-product attention of the queries `q` (B, N, S) over K keys and values (..., B, K, S) (the
    leading dims: none, or the forecast steps), only where `ok` (B, K), beside a "nobody" slot of score
    `nobody` (1,) and value zero, so that the weights may go to no one: contexts (..., B, N, S), zero when
    K = 0 (as when every neighbour is refused)."""
    if keys.shape[-2] == 0:
        return torch.zeros(keys.shape[:-2] + q.shape, dtype=q.dtype)
    scores = torch.einsum("bns,...bks->...bnk", q, keys) / math.sqrt(q.shape[-1])
    scores = scores.masked_fill(~ok.unsqueeze(1), -1e9)
    scores = torch.cat([nobody.expand(scores[..., :1].shape), scores], dim=-1)
    att = torch.softmax(scores, dim=-1)[..., 1:]  # the nobody slot's value is zero
    return torch.einsum("...bnk,...bks->...bns", att, vals)


def future_features(feat: torch.Tensor, usable: torch.Tensor, step_s: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Each usable neighbour seen at the last observed step, extrapolated with the pedestrian by constant
    velocity: per forecast step k = 1..12 its relative position, relative velocity and distance (12, B, K, 5)
    in the canonical frame, zero for the others, and which neighbours those are (B, K) bool. Read from the
    neighbour features (`neighbour_features`: columns 28..31 the last step's relative state, 39 its
    validity), so the mirror augmentation of those features mirrors these as well."""
    last = feat[..., 28:32]  # (B, K, 4) dx, dy, du, dv at the last observed step
    seen = usable & (feat[..., 39] > 0.5)
    k = torch.arange(1, 13, dtype=feat.dtype).reshape(12, 1, 1, 1) * step_s
    pos = last[..., 0:2].unsqueeze(0) + last[..., 2:4].unsqueeze(0) * k  # (12, B, K, 2)
    dist = torch.sqrt((pos * pos).sum(-1, keepdim=True))
    vel = last[..., 2:4].unsqueeze(0).expand(pos.shape)
    out = torch.cat([pos, vel, dist], dim=-1) * seen.unsqueeze(0).unsqueeze(-1).to(feat.dtype)
    return out, seen


def canonical_neighbours(nb: torch.Tensor, origin: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor
                         ) -> torch.Tensor:
    """Neighbours (W, K, 8, 4) into each window's canonical frame (positions shifted and rotated, velocities
    rotated)."""
    pos = rotate(nb[..., 0:2] - origin.reshape(-1, 1, 1, 2), cos, sin)
    vel = rotate(nb[..., 2:4], cos, sin)
    return torch.cat([pos, vel], dim=-1)
