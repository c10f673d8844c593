"""Batches: dataclasses of tensors on one buffer (one shared-memory segment per batch
from a DataLoader worker), with ``.to(device)``, and their collate functions."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import get_worker_info

# (field, shape, dtype name, byte offset of its dtype group, element offset in the group)
Plan = tuple[tuple[str, tuple[int, ...], str, int, int], ...]
_TORCH_DTYPES = {"float32": torch.float32, "int64": torch.int64, "bool": torch.bool}
_PLANS: dict[tuple, tuple[Plan, int]] = {}


def _plan(layout: Mapping[str, tuple[tuple[int, ...], np.dtype]]) -> tuple[Plan, int]:
    """Where the fields of ``layout`` (field -> (shape, dtype)) lie in one byte buffer:
    grouped by dtype (each group 8-aligned, so that it views as its dtype), and the
    buffer's size in bytes. Cached by layout."""
    key = tuple((k, tuple(shape), np.dtype(dt).name) for k, (shape, dt) in layout.items())
    hit = _PLANS.get(key)
    if hit is not None:
        return hit
    out, off = [], 0
    for group in _TORCH_DTYPES:
        n = 0
        for k, shape, dt in key:
            if dt == group:
                out.append((k, shape, dt, off, n))
                n += math.prod(shape)
        off += -(-n * np.dtype(group).itemsize // 8) * 8
    bad = [k for k, _, dt in key if dt not in _TORCH_DTYPES]
    if bad:
        raise TypeError(f"unsupported dtypes for {bad}; use {list(_TORCH_DTYPES)}")
    order = {k: i for i, (k, _, _) in enumerate(key)}
    _PLANS[key] = hit = (tuple(sorted(out, key=lambda e: order[e[0]])), off)
    return hit


def _buffer(nbytes: int) -> torch.Tensor:
    """A zeroed byte buffer; in a DataLoader worker, in shared memory from the start (as
    torch's default collate does), so that sending the batch copies nothing. A new
    shared-memory segment is a new file extended with ftruncate, which reads as zeros:
    zeroing it again would only fault in every page."""
    if get_worker_info() is None:
        return torch.zeros(nbytes, dtype=torch.uint8)
    like = torch.empty(0, dtype=torch.uint8)
    storage = like._typed_storage()._new_shared(nbytes, device=like.device)
    return like.new(storage).resize_(nbytes)


def _numpy_views(buf: torch.Tensor, plan: Plan) -> dict[str, np.ndarray]:
    raw = buf.numpy()
    groups: dict[int, np.ndarray] = {}
    out = {}
    for k, shape, dt, goff, off in plan:
        g = groups.get(goff)
        if g is None:
            g = groups[goff] = raw[goff : goff + (len(raw) - goff) // 8 * 8].view(np.dtype(dt))
        out[k] = g[off : off + math.prod(shape)].reshape(shape)
    return out


def _tensor_views(buf: torch.Tensor, plan: Plan) -> dict[str, torch.Tensor]:
    groups: dict[int, torch.Tensor] = {}
    out = {}
    for k, shape, dt, goff, off in plan:
        g = groups.get(goff)
        if g is None:
            g = groups[goff] = buf[goff : goff + (len(buf) - goff) // 8 * 8].view(_TORCH_DTYPES[dt])
        out[k] = g[off : off + math.prod(shape)].view(shape)
    return out


def _pack(arrays: Mapping[str, np.ndarray]) -> tuple[torch.Tensor, Plan]:
    """The arrays copied into one buffer (one shared-memory segment when a DataLoader
    worker sends the batch, instead of one per field): (buffer, plan)."""
    plan, nbytes = _plan({k: (v.shape, v.dtype) for k, v in arrays.items()})
    buf = _buffer(nbytes)
    for k, v in _numpy_views(buf, plan).items():
        v[...] = arrays[k]
    return buf, plan


def _rebuild(cls: type, buf: torch.Tensor, plan: Plan, extra: dict[str, Any]):
    """A batch on ``buf`` whose tensor fields are made (as views) when first read: a
    DataLoader worker pickles the batch it collates without ever making them."""
    out = cls.__new__(cls)
    out.__dict__.update(extra)
    out.__dict__["_packed"] = (buf, plan)
    return out


def _restore(cls: type, state: dict[str, Any]):
    out = cls.__new__(cls)
    out.__dict__.update(state)
    return out


class _TensorBatch:
    """``.to(device)`` and ``.pin_memory()`` for dataclasses of tensors (other fields kept)."""

    def _map(self, fn):
        changes = {
            f.name: fn(getattr(self, f.name))
            for f in dataclasses.fields(self)  # type: ignore[arg-type]
            if isinstance(getattr(self, f.name), torch.Tensor)
        }
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]

    def to(self, device: torch.device | str, non_blocking: bool = False):
        """The same batch with every tensor on ``device``."""
        return self._map(lambda t: t.to(device, non_blocking=non_blocking))

    def pin_memory(self):
        return self._map(lambda t: t.pin_memory())

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], **extra: Any):
        """A batch of these arrays (copied into one buffer) and the non-tensor fields."""
        buf, plan = _pack(arrays)
        return _rebuild(cls, buf, plan, extra)

    def __getattr__(self, name: str) -> Any:
        # only for attributes not found: the tensor fields of a packed batch, made once
        packed = self.__dict__.get("_packed")
        if packed is None or name.startswith("__"):
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        views = _tensor_views(*packed)
        if name not in views:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        self.__dict__.update(views)
        self.__dict__["_views"] = views
        return views[name]

    def __reduce__(self):
        # a batch on one buffer pickles as that buffer (one shared-memory segment from a
        # DataLoader worker, not one per field), unless a field was replaced since
        packed = self.__dict__.get("_packed")
        views = self.__dict__.get("_views", {})
        names = [f.name for f in dataclasses.fields(self)]  # type: ignore[arg-type]
        if packed is None or any(self.__dict__.get(k) is not v for k, v in views.items()):
            return (_restore, (type(self), {k: getattr(self, k) for k in names}))
        tensors = {k for k, *_ in packed[1]}
        extra = {k: getattr(self, k) for k in names if k not in tensors}
        return (_rebuild, (type(self), packed[0], packed[1], extra))


class _Batch(_TensorBatch):
    @property
    def batch_size(self) -> int:
        """B, the first dimension of the first field."""
        first = dataclasses.fields(self)[0]  # type: ignore[arg-type]
        return int(getattr(self, first.name).shape[0])


@dataclass
class WindowBatch(_Batch):
    """A batch of B trajectory windows (from :func:`collate_windows`).

    H = history steps (the last is the current step t), F = future steps (t+1 .. t+F),
    C = channels (``TrajectoryWindows.features``, default :data:`STATE_FEATURES`),
    N = neighbours, M = map polylines, P = points per polyline, K = obstacles.
    Positions, headings and velocities are in the window's frame: ``"agent"`` (the agent at
    the current step at the origin facing +x) or ``"world"`` (the map frame); ``origin`` is
    the agent's pose at the current step in the map frame either way. Entries whose mask
    is false are zero (padding, steps outside the episode, a car not on the road).
    Codes: ``role`` indexes :data:`ROLES`, ``outcome`` :data:`.schema.OUTCOMES` (-1 none).
    ``.to(device)`` moves every tensor. All tensors are views of one buffer (made on
    first access), so a DataLoader worker sends a batch as one shared-memory segment.
    """

    history: torch.Tensor  # (B, H, C) float32
    history_valid: torch.Tensor  # (B, H) bool
    future: torch.Tensor  # (B, F, C) float32
    future_valid: torch.Tensor  # (B, F) bool
    neighbours: torch.Tensor  # (B, N, H, C) float32 (H + F steps with neighbour_future)
    neighbours_valid: torch.Tensor  # (B, N, H) bool (H + F with neighbour_future)
    neighbours_mask: torch.Tensor  # (B, N) bool: the slot holds an agent of the episode
    neighbours_agent_id: torch.Tensor  # (B, N) int64, -1 for an empty slot
    map_polylines: torch.Tensor  # (B, M, P, 2) float32 road-edge pieces, nearest first
    map_polylines_valid: torch.Tensor  # (B, M, P) bool
    obstacles: torch.Tensor  # (B, K, 4, 2) float32 obstacle corners (CCW), nearest first
    obstacles_valid: torch.Tensor  # (B, K) bool
    origin: torch.Tensor  # (B, 3) float32 x [m], y [m], yaw [rad] at the current step, map frame
    alpha: torch.Tensor  # (B,) float32 the agent's personality, NaN for none
    neighbours_alpha: torch.Tensor  # (B, N) float32, NaN for none or an empty slot
    role: torch.Tensor  # (B,) int64
    neighbours_role: torch.Tensor  # (B, N) int64
    outcome: torch.Tensor  # (B,) int64 the agent's outcome
    neighbours_outcome: torch.Tensor  # (B, N) int64
    level: torch.Tensor  # (B,) int64
    episode: torch.Tensor  # (B,) int64 index into ``TrajectoryWindows.episode_ids``
    agent_id: torch.Tensor  # (B,) int64
    step: torch.Tensor  # (B,) int64 the current step t
    episode_id: list[str]  # (B,) for debugging


_WINDOW_TENSORS = tuple(f.name for f in dataclasses.fields(WindowBatch) if f.name != "episode_id")


class WindowItems(Sequence):
    """What ``TrajectoryWindows.__getitems__`` returns: B windows as batched numpy arrays
    (keys and shapes of :class:`WindowBatch`), views into one zeroed buffer.
    :func:`collate_windows` turns it into a :class:`WindowBatch` without copying; item i is
    window i as a dict of tensors (so that torch's default collate also works, window by
    window)."""

    def __init__(self, buffer: torch.Tensor, plan: Plan, episode_id: list[str] | None = None):
        self.buffer = buffer  # (bytes,) uint8
        self.plan = plan
        self.arrays = _numpy_views(buffer, plan)
        self.episode_id: list[str] = episode_id or []

    @classmethod
    def empty(cls, layout: Mapping[str, tuple[tuple[int, ...], np.dtype]]) -> WindowItems:
        """Zeroed arrays of ``layout`` (field -> (shape, dtype))."""
        plan, nbytes = _plan(layout)
        return cls(_buffer(nbytes), plan)

    def __len__(self) -> int:
        return len(self.episode_id)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            raise TypeError("WindowItems: index one window at a time")
        out: dict[str, Any] = {k: torch.from_numpy(np.array(v[i])) for k, v in self.arrays.items()}
        out["episode_id"] = self.episode_id[i]
        return out

    def batch(self) -> WindowBatch:
        """The :class:`WindowBatch` of these windows, sharing their memory."""
        return _rebuild(WindowBatch, self.buffer, self.plan, {"episode_id": self.episode_id})


def collate_windows(items: WindowItems | Sequence[Mapping[str, Any]]) -> WindowBatch:
    """A :class:`WindowBatch` from ``TrajectoryWindows.__getitems__`` output (fast path) or
    from a list of single windows (``dataset[i]`` dicts)."""
    if isinstance(items, WindowItems):
        return items.batch()
    items = list(items)
    if len(items) == 1 and isinstance(items[0], WindowItems):
        return collate_windows(items[0])
    arrays = {k: np.stack([np.asarray(x[k]) for x in items]) for k in _WINDOW_TENSORS}
    return WindowBatch.from_arrays(arrays, episode_id=[str(x["episode_id"]) for x in items])


@dataclass
class Episode(_TensorBatch):
    """One episode, all A agent slots, all T = ``num_steps`` steps, map frame.

    ``states`` hold the recorded values on every row, valid or not (a car waiting to enter
    stands at its spawn; read ``valid``). Map polylines are the road edges cut into Q pieces
    of P points (``EpisodeDataset(map_points=P)``); obstacles are K boxes.
    """

    states: torch.Tensor  # (T, A, C) float32
    valid: torch.Tensor  # (T, A) bool
    present: torch.Tensor  # (A,) bool
    alpha: torch.Tensor  # (A,) float32, NaN for none
    role: torch.Tensor  # (A,) int64 index into ROLES, -1 none
    outcome: torch.Tensor  # (A,) int64 index into OUTCOMES, -1 none
    outcome_step: torch.Tensor  # (A,) int64, -1 none
    map_polylines: torch.Tensor  # (Q, P, 2) float32
    map_polylines_valid: torch.Tensor  # (Q, P) bool
    obstacles: torch.Tensor  # (K, 4, 2) float32
    obstacles_valid: torch.Tensor  # (K,) bool
    episode: int  # index into ``EpisodeDataset.episode_ids``
    level: int
    episode_id: str
    split: str
    scene_id: str | None = None  # the counterfactual scene (None: an ordinary episode)

    @property
    def num_steps(self) -> int:
        return int(self.states.shape[0])


@dataclass
class Episodes(_Batch):
    """B episodes padded to the longest (T), the most agent slots (A), map pieces (Q) and
    obstacles (K) of the batch (from :func:`collate_episodes`); padding is masked."""

    states: torch.Tensor  # (B, T, A, C) float32
    valid: torch.Tensor  # (B, T, A) bool
    num_steps: torch.Tensor  # (B,) int64
    present: torch.Tensor  # (B, A) bool
    alpha: torch.Tensor  # (B, A) float32
    role: torch.Tensor  # (B, A) int64
    outcome: torch.Tensor  # (B, A) int64
    outcome_step: torch.Tensor  # (B, A) int64
    map_polylines: torch.Tensor  # (B, Q, P, 2) float32
    map_polylines_valid: torch.Tensor  # (B, Q, P) bool
    obstacles: torch.Tensor  # (B, K, 4, 2) float32
    obstacles_valid: torch.Tensor  # (B, K) bool
    episode: torch.Tensor  # (B,) int64
    level: torch.Tensor  # (B,) int64
    episode_id: list[str]
    split: list[str]
    scene_id: list[str | None]


def _pad_stack(xs: Sequence[torch.Tensor], fill: float | int | bool = 0) -> torch.Tensor:
    shape = [len(xs), *(max(x.shape[d] for x in xs) for d in range(xs[0].dim()))]
    out = torch.full(shape, fill, dtype=xs[0].dtype)
    for i, x in enumerate(xs):
        out[(i, *(slice(0, n) for n in x.shape))] = x
    return out


def collate_episodes(items: Sequence[Episode]) -> Episodes:
    """Pad and stack episodes (for ``DataLoader(EpisodeDataset(...), collate_fn=...)``)."""
    if not items:
        raise ValueError("collate_episodes: empty batch")
    fills = {"alpha": float("nan"), "role": -1, "outcome": -1, "outcome_step": -1}
    tensors = {
        f.name: _pad_stack([getattr(x, f.name) for x in items], fills.get(f.name, 0))
        for f in dataclasses.fields(Episode)
        if isinstance(getattr(items[0], f.name), torch.Tensor)
    }
    return Episodes(
        **tensors,
        num_steps=torch.tensor([x.num_steps for x in items], dtype=torch.int64),
        episode=torch.tensor([x.episode for x in items], dtype=torch.int64),
        level=torch.tensor([x.level for x in items], dtype=torch.int64),
        episode_id=[x.episode_id for x in items],
        split=[x.split for x in items],
        scene_id=[x.scene_id for x in items],
    )


@dataclass
class StepBatch(_Batch):
    """B step rows (one per episode, step, agent) from :class:`StepStream`, map frame."""

    states: torch.Tensor  # (B, C) float32, channels ``StepStream.features``
    valid: torch.Tensor  # (B,) bool: on the road on this step
    episode: torch.Tensor  # (B,) int64 index into ``StepStream.episode_ids``
    step: torch.Tensor  # (B,) int64
    agent_id: torch.Tensor  # (B,) int64
    level: torch.Tensor  # (B,) int64
    alpha: torch.Tensor  # (B,) float32, NaN for none
    role: torch.Tensor  # (B,) int64
    outcome: torch.Tensor  # (B,) int64
    episode_id: list[str]
