"""Reference forecasters of the prediction benchmark: constant velocity (one mode, and K
speed-scaled modes), nearest neighbour over the training histories, and a multi-modal MLP
(without the cars' alpha, given it, or inferring it).

Every model sees a :class:`Windows` in the focal car's frame at its current step (the car at
the origin facing +x) and forecasts ``(B, K, F, 2)`` positions with ``(B, K)``
probabilities, the most probable first where K is more than asked for.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

__all__ = [
    "MODELS",
    "AgentMapAttention",
    "ConstantVelocity",
    "MultiModalMLP",
    "NearestNeighbour",
    "Windows",
]

POS_SCALE = 10.0  # [m] positions, distances and speeds are divided by this for the MLP


@dataclass
class Windows:
    """Prediction windows as arrays (from :func:`.task.load_windows`). H history steps (the
    last is the current step), F future steps, C channels (:data:`.task.FEATURES`), N
    neighbours, M map pieces of P points, O obstacles."""

    history: np.ndarray  # (B, H, C) float32
    history_valid: np.ndarray  # (B, H) bool
    future: np.ndarray  # (B, F, 2) float32 x, y [m]
    neighbours: np.ndarray  # (B, N, H, C) float32
    neighbours_valid: np.ndarray  # (B, N, H) bool
    map_polylines: np.ndarray  # (B, M, P, 2) float32
    map_polylines_valid: np.ndarray  # (B, M, P) bool
    obstacles: np.ndarray  # (B, O, 4, 2) float32
    obstacles_valid: np.ndarray  # (B, O) bool
    alpha: np.ndarray  # (B,) float32, NaN for none
    neighbours_alpha: np.ndarray  # (B, N) float32, NaN for none or an empty slot
    level: np.ndarray  # (B,) int64
    episode: np.ndarray  # (B,) int64: one id per episode (the intervals' cluster)
    step: np.ndarray  # (B,) int64 the current step
    outcome: np.ndarray  # (B,) int64 the focal car's outcome (data.schema.OUTCOMES), -1 none
    yield_step: np.ndarray  # (B,) float64 the episode's give-way step, NaN where none
    dt: float  # [s] between steps
    episode_ids: list[str] = field(default_factory=list)  # episode -> its id

    def __len__(self) -> int:
        return len(self.history)

    def take(self, index: np.ndarray) -> Windows:
        """The windows at ``index`` (the episode ids kept whole)."""
        arrays = {k: v[index] for k, v in vars(self).items() if isinstance(v, np.ndarray)}
        return Windows(**arrays, dt=self.dt, episode_ids=self.episode_ids)


def _velocity(w: Windows) -> np.ndarray:
    """(B, 2) the current velocity vx, vy [m/s] in the car's frame."""
    return w.history[:, -1, 4:6].astype(np.float64)


class ConstantVelocity:
    """The current velocity held over the future; with ``modes`` > 1, that velocity scaled
    by each of :attr:`SCALES` (from stopping to speeding up), each mode's probability its
    share of the training windows it forecasts best (add-one smoothed)."""

    SCALES = (1.0, 0.0, 0.5, 0.75, 1.25, 1.5)

    def __init__(self, modes: int = 1):
        self.modes = modes
        self.name = "cv" if modes == 1 else f"cv-{modes}"
        self.prob = np.full(modes, 1.0 / modes)
        self.parameters = modes - 1  # the probabilities

    def _forecast(self, w: Windows) -> np.ndarray:
        steps = np.arange(1, w.future.shape[1] + 1) * w.dt  # (F,)
        scales = np.asarray(self.SCALES[: self.modes])
        v = _velocity(w)[:, None, None, :] * scales[None, :, None, None]  # (B, K, 1, 2)
        return v * steps[None, None, :, None]

    def fit(self, train: Windows, seed: int = 0) -> None:
        if self.modes == 1:
            return
        err = np.linalg.norm(self._forecast(train)[:, :, -1] - train.future[:, None, -1], axis=-1)
        wins = np.bincount(err.argmin(axis=1), minlength=self.modes)
        self.prob = (wins + 1.0) / (wins.sum() + self.modes)

    def predict(self, w: Windows) -> tuple[np.ndarray, np.ndarray]:
        return self._forecast(w), np.broadcast_to(self.prob, (len(w), self.modes)).copy()


def _cv(w: Windows) -> np.ndarray:
    """(B, F, 2) float32 the constant-velocity forecast [m]."""
    steps = np.arange(1, w.future.shape[1] + 1, dtype=np.float32) * w.dt
    return (_velocity(w)[:, None, :] * steps[None, :, None]).astype(np.float32)


def _history_features(w: Windows) -> np.ndarray:
    """(B, H * 4) the car's own history: x, y, vx, vy [m, m/s], zero where not valid."""
    h = w.history[:, :, [0, 1, 4, 5]] * w.history_valid[:, :, None]
    return h.reshape(len(w), -1).astype(np.float32)


class NearestNeighbour:
    """The futures of the ``modes`` training windows whose own histories (positions and
    velocities in the car's frame) are nearest, each with probability inversely
    proportional to its distance."""

    def __init__(self, modes: int = 6):
        self.modes = modes
        self.name = f"nn-{modes}"
        self.parameters = 0

    def fit(self, train: Windows, seed: int = 0) -> None:
        self.keys = torch.from_numpy(_history_features(train))
        self.futures = train.future.astype(np.float64)
        self.parameters = int(self.keys.numel() + self.futures.size)  # what it keeps

    def predict(self, w: Windows) -> tuple[np.ndarray, np.ndarray]:
        q = torch.from_numpy(_history_features(w))
        k = min(self.modes, len(self.keys))
        dist, idx = [], []
        for s in range(0, len(q), 2048):
            d = torch.cdist(q[s : s + 2048], self.keys)
            top = torch.topk(d, k, dim=1, largest=False)
            dist.append(top.values.numpy())
            idx.append(top.indices.numpy())
        d, i = np.concatenate(dist), np.concatenate(idx)
        weight = 1.0 / (d + 1e-3)
        return self.futures[i], weight / weight.sum(axis=1, keepdims=True)


def mlp_inputs(w: Windows, personality: bool) -> np.ndarray:
    """(B, D) the MLP's input: the car's history, its neighbours' histories and validity,
    the map pieces and obstacles with their validity, scaled by :data:`POS_SCALE`; then the
    car's own alpha and its neighbours' with a known flag (zeros unless ``personality``, so
    that both variants have one input size)."""
    B = len(w)
    n = w.neighbours[..., [0, 1, 4, 5]] * w.neighbours_valid[..., None]
    parts = [
        _history_features(w) / POS_SCALE,
        n.reshape(B, -1) / POS_SCALE,
        w.neighbours_valid.reshape(B, -1),
        (w.map_polylines * w.map_polylines_valid[..., None]).reshape(B, -1) / POS_SCALE,
        w.map_polylines_valid.reshape(B, -1),
        (w.obstacles * w.obstacles_valid[:, :, None, None]).reshape(B, -1) / POS_SCALE,
        w.obstacles_valid.reshape(B, -1),
    ]
    alphas = np.concatenate([w.alpha[:, None], w.neighbours_alpha], axis=1)  # (B, 1 + N)
    known = ~np.isnan(alphas)
    if not personality:
        known = np.zeros_like(known)
    parts += [np.where(known, alphas, 0.0), known]
    return np.concatenate([p.astype(np.float32) for p in parts], axis=1)


class MultiModalMLP:
    """K trajectories and their probabilities from :func:`mlp_inputs`: two hidden layers
    whose K trajectories are offsets from the constant-velocity forecast, trained by
    winner-takes-all regression (the mode of the lowest mean displacement is pulled toward
    the recorded future) plus cross-entropy on that mode's logit, the step size decayed
    from ``lr`` to zero over the run (a cosine). ``personality``: the cars' alpha among the
    inputs (the oracle variant). ``infer``: no alpha among the inputs, but a second head on
    the last hidden layer regresses every car's alpha (the focal car's and its
    neighbours', where the label is known) beside the forecast, so that the network learns
    to read the personality from the driving; at test time it is given no alpha."""

    def __init__(self, modes: int = 6, personality: bool = False, hidden: int = 256,
                 epochs: int = 20, batch: int = 256, lr: float = 1e-3, infer: bool = False,
                 alpha_weight: float = 1.0):  # fmt: skip
        if personality and infer:
            raise ValueError("personality and infer: the alpha is either given or inferred")
        self.modes, self.personality, self.hidden = modes, personality, hidden
        self.epochs, self.batch, self.lr = epochs, batch, lr
        self.infer, self.alpha_weight = infer, alpha_weight
        self.name = f"mlp-{modes}" + ("+alpha" if personality else "+infer" if infer else "")
        self.parameters = 0
        self.windows_per_s = math.nan

    def fit(self, train: Windows, seed: int = 0) -> None:
        x = torch.from_numpy(mlp_inputs(train, self.personality))
        base = torch.from_numpy(_cv(train) / POS_SCALE)  # (B, F, 2)
        y = torch.from_numpy(train.future.astype(np.float32) / POS_SCALE)  # (B, F, 2)
        labels = torch.from_numpy(_alpha_labels(train))  # (B, 1 + N), NaN: unknown
        F = y.shape[1]
        torch.manual_seed(seed)
        self._make_net(x.shape[1], F, labels.shape[1], **self._sizes(train))
        opt = torch.optim.Adam(self._modules().parameters(), lr=self.lr, fused=True)
        gen = torch.Generator().manual_seed(seed)
        trunk, head = self.net[:-1], self.net[-1]
        steps = self.epochs * -(-len(x) // self.batch)
        step = 0
        rows = torch.arange(self.batch)
        t0 = time.perf_counter()
        for _ in range(self.epochs):
            # the epoch's order gathered once: each batch is then a slice of it
            perm = torch.randperm(len(x), generator=gen)
            xs, ys, bs, ls = (t.index_select(0, perm) for t in (x, y, base, labels))
            for lo in range(0, len(x), self.batch):
                for g in opt.param_groups:
                    g["lr"] = 0.5 * self.lr * (1.0 + math.cos(math.pi * step / steps))
                step += 1
                yb = ys[lo : lo + self.batch]
                hid = trunk(xs[lo : lo + self.batch])
                traj, logits = self._heads(head(hid), F)
                traj = traj + bs[lo : lo + self.batch, None]
                win = _closest_mode(traj, yb)
                loss = nn.functional.smooth_l1_loss(traj[rows[: len(yb)], win], yb, beta=0.1)
                loss = loss + 0.1 * nn.functional.cross_entropy(logits, win)
                if self.infer:
                    lab = ls[lo : lo + self.batch]
                    known = ~torch.isnan(lab)
                    if known.any():
                        guess = torch.sigmoid(self.alpha_head(hid))
                        err = (guess - torch.nan_to_num(lab)) ** 2
                        loss = loss + self.alpha_weight * err[known].mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
        self.windows_per_s = self.epochs * len(x) / (time.perf_counter() - t0)

    def _make_net(self, inputs: int, F: int, cars: int = 0, **sizes: int) -> None:
        self.shape = {"inputs": int(inputs), "future": int(F), "cars": int(cars), **sizes}
        self.net = nn.Sequential(*self._trunk(inputs, **sizes),
                                 nn.Linear(self.hidden, self.modes * (F * 2 + 1)))  # fmt: skip
        # made after the forecaster, so that its weights are those of the same seed's mlp
        self.alpha_head = nn.Linear(self.hidden, cars) if self.infer else None
        self.parameters = sum(p.numel() for p in self._modules().parameters())

    def _trunk(self, inputs: int, **sizes: int) -> list[nn.Module]:
        """The layers from :func:`mlp_inputs` to the last hidden layer (``hidden`` wide)."""
        return [nn.Linear(inputs, self.hidden), nn.ReLU(),
                nn.Linear(self.hidden, self.hidden), nn.ReLU()]  # fmt: skip

    def _modules(self) -> nn.Module:
        """What is trained and saved: the forecaster, and the alpha head where it infers."""
        if self.alpha_head is None:
            return self.net
        return nn.ModuleDict({"net": self.net, "alpha": self.alpha_head})

    def save(self, folder: Path) -> None:
        """The fitted network (``model.pt``, a state dict) and what rebuilds it
        (``model.json``: its input and output sizes, its training rate) into ``folder``."""
        torch.save(self._modules().state_dict(), folder / "model.pt")
        meta = {**self.shape, "windows_per_s": self.windows_per_s, "name": self.name}
        (folder / "model.json").write_text(json.dumps(meta) + "\n")

    def load(self, folder: Path) -> None:
        """The network :meth:`save` wrote (loaded with ``weights_only``)."""
        meta = json.loads((folder / "model.json").read_text())
        sizes = {k: int(meta[k]) for k in ("history", "map_points", "map_polylines", "obstacles")
                 if k in meta}  # fmt: skip
        self._make_net(meta["inputs"], meta["future"], meta.get("cars", 0), **sizes)
        state = torch.load(folder / "model.pt", weights_only=True)
        self._modules().load_state_dict(state)
        self.windows_per_s = float(meta["windows_per_s"])

    def _sizes(self, w: Windows) -> dict[str, int]:
        """What the trunk needs of the windows' shapes beyond the input width (none)."""
        return {}

    def _heads(self, out: torch.Tensor, F: int) -> tuple[torch.Tensor, torch.Tensor]:
        out = out.view(len(out), self.modes, F * 2 + 1)
        return out[..., :-1].reshape(len(out), self.modes, F, 2), out[..., -1]

    @torch.no_grad()
    def predict(self, w: Windows) -> tuple[np.ndarray, np.ndarray]:
        x = torch.from_numpy(mlp_inputs(w, self.personality))
        F = w.future.shape[1]
        traj, logits = self._heads(self.net(x), F)
        traj = traj.double().numpy() * POS_SCALE + _cv(w)[:, None].astype(np.float64)
        return traj, torch.softmax(logits, 1).double().numpy()

    @torch.no_grad()
    def alpha_of(self, w: Windows) -> np.ndarray:
        """(B, 1 + N) the alphas the network infers for the focal car and its neighbours
        (``infer`` only), in the order of :func:`_alpha_labels`."""
        if self.alpha_head is None:
            raise ValueError(f"{self.name}: infers no alpha")
        x = torch.from_numpy(mlp_inputs(w, self.personality))
        return torch.sigmoid(self.alpha_head(self.net[:-1](x))).double().numpy()


class AgentMapAttention(MultiModalMLP):
    """The MLP's forecaster (the same inputs, heads, loss and schedule) with another trunk:
    every car, map piece and obstacle is one token (each kind encoded by its own two-layer
    network, plus a learned type vector), the focal car's token attends over all the
    present ones (:class:`~torch.nn.MultiheadAttention`, ``heads`` heads, empty slots
    masked), and the focal token with what it gathered goes through one ``hidden``-wide
    layer to the heads. A car's token reads its history (positions and velocities), which
    steps are present, and its alpha with its known flag (zero unless ``personality``)."""

    def __init__(self, modes: int = 6, personality: bool = False, width: int = 64,
                 heads: int = 4, **kw):  # fmt: skip
        super().__init__(modes, personality, **kw)
        self.width, self.heads = width, heads
        self.name = self.name.replace("mlp", "attn", 1)

    def _sizes(self, w: Windows) -> dict[str, int]:
        return {"history": int(w.history.shape[1]), "map_polylines": int(w.map_polylines.shape[1]),
                "map_points": int(w.map_polylines.shape[2]),
                "obstacles": int(w.obstacles.shape[1])}  # fmt: skip

    def _trunk(self, inputs: int, **sizes: int) -> list[nn.Module]:
        return [_TokenTrunk(inputs=inputs, width=self.width, heads=self.heads,
                            hidden=self.hidden, **sizes), nn.ReLU()]  # fmt: skip


class _TokenTrunk(nn.Module):
    """:class:`AgentMapAttention`'s trunk, reading the flat :func:`mlp_inputs` vector."""

    def __init__(self, inputs: int, history: int, map_polylines: int, map_points: int,
                 obstacles: int, width: int, heads: int, hidden: int):  # fmt: skip
        super().__init__()
        H, M, P, O = history, map_polylines, map_points, obstacles
        # mlp_inputs' layout: own history (H*4); neighbours' (N*H*4) and their steps (N*H);
        # map pieces (M*P*2) and their points (M*P); obstacles (O*8) and which (O); then
        # the 1 + N alphas and their known flags
        N = (inputs - H * 4 - M * P * 3 - O * 9 - 2) // (H * 5 + 2)
        if H * 4 + N * H * 5 + M * P * 3 + O * 9 + 2 * (1 + N) != inputs:
            raise ValueError(f"{inputs} inputs do not split into history {H}, map {M}x{P}, "
                             f"obstacles {O}")  # fmt: skip
        self.sizes = (H, N, M, P, O)

        def enc(n: int) -> nn.Module:
            return nn.Sequential(nn.Linear(n, width), nn.ReLU(), nn.Linear(width, width))

        self.car, self.piece, self.box = enc(H * 5 + 2), enc(P * 3), enc(9)
        self.kind = nn.Parameter(torch.zeros(4, width))  # focal, other car, map, obstacle
        self.attend = nn.MultiheadAttention(width, heads, batch_first=True)
        self.out = nn.Linear(2 * width, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        H, N, M, P, O = self.sizes
        B = len(x)
        parts = torch.split(x, [H * 4, N * H * 4, N * H, M * P * 2, M * P, O * 8, O, 1 + N, 1 + N],
                            dim=1)  # fmt: skip
        own, others, others_ok, pieces, points_ok, boxes, boxes_ok, alpha, known = parts
        hist = torch.cat([own.view(B, 1, H * 4), others.view(B, N, H * 4)], 1)  # (B, 1+N, 4H)
        ok = torch.cat([torch.ones(B, 1, H, dtype=x.dtype), others_ok.view(B, N, H)], 1)
        cars = self.car(torch.cat([hist, ok, alpha[..., None], known[..., None]], -1))
        pts = points_ok.view(B, M, P)
        maps = self.piece(torch.cat([pieces.view(B, M, P * 2), pts], -1))
        obs = self.box(torch.cat([boxes.view(B, O, 8), boxes_ok[..., None]], -1))
        kinds = torch.cat([self.kind[:1], self.kind[1:2].expand(N, -1),
                           self.kind[2:3].expand(M, -1), self.kind[3:4].expand(O, -1)])  # fmt: skip
        tokens = torch.cat([cars, maps, obs], 1) + kinds  # (B, T, width)
        present = torch.cat([ok.amax(-1), pts.amax(-1), boxes_ok], 1) > 0  # (B, T)
        gathered, _ = self.attend(tokens[:, :1], tokens, tokens, key_padding_mask=~present,
                                  need_weights=False)  # fmt: skip
        return self.out(torch.cat([tokens[:, 0], gathered[:, 0]], -1))


@torch.no_grad()
def _closest_mode(traj: torch.Tensor, future: torch.Tensor) -> torch.Tensor:
    """(b,) the mode of ``traj`` (b, K, F, 2) whose mean displacement from ``future`` (b, F, 2)
    is lowest: the winner the loss trains. Outside autograd (the choice has no gradient),
    and the displacement's length as one fused multiply-add and a square root, a fifth of
    the time ``torch.linalg.norm`` takes over a last axis of two."""
    d = traj - future[:, None]
    dx, dy = d[..., 0], d[..., 1]
    return torch.addcmul(dx * dx, dy, dy).sqrt_().mean(-1).argmin(dim=1)


def _alpha_labels(w: Windows) -> np.ndarray:
    """(B, 1 + N) float32: the focal car's alpha, then each neighbour slot's; NaN where a car
    has none (a baseline policy) or the slot is empty."""
    return np.concatenate([w.alpha[:, None], w.neighbours_alpha], axis=1).astype(np.float32)


MODELS = {
    "cv": lambda k: ConstantVelocity(1),
    "cv-k": ConstantVelocity,
    "nn": NearestNeighbour,
    "mlp": lambda k: MultiModalMLP(k, personality=False),
    "mlp+alpha": lambda k: MultiModalMLP(k, personality=True),
    "mlp+infer": lambda k: MultiModalMLP(k, infer=True),
    "attn": lambda k: AgentMapAttention(k),
}
"""Each model's name as ``predict --model`` takes it, and how it is made for K modes."""
