"""Does knowing the other cars' personality help predict a car's trajectory?

    python examples/train_predictor.py [--data DIR] [--level L ...] [--epochs 6] [--seeds 1]
                                       [--json PATH]

A small MLP predicts an agent's next ``--future`` steps (x, y in its own frame at the
current step) from ``TrajectoryWindows``: its own last ``--history`` steps, its neighbours'
(padded, masked), the nearby road-edge pieces and obstacle boxes, and, in the second
variant, the neighbours' personality alpha. Both variants have the same inputs and size
(in the first the alpha inputs are zeros) and the same seed (same initial weights, same
batches). It trains on the dataset's ``train`` split and reports ADE (mean displacement
over the valid future steps) and FDE (displacement at the last future step, windows whose
last step is valid) in metres on the ``test`` split, whose maps are drawn from a disjoint
seed stream (held-out maps); "interacting" restricts both to windows with another car on
the road within ``--near`` m at the current step. A constant-velocity extrapolation is the
reference row.

Only the episodes of one personality-driven policy are used (``--policy``: ``pemn`` where
the dataset has a PeMN population, else ``rule``, the rule drivers of ``build quick``):
there every agent has an alpha, and the alpha input cannot leak which baseline policy
drives a car.

Without ``--data`` it builds ``specs/smoke.yaml`` with 100 / 10 / 20 episodes per policy
pair (about a minute on 2 cores) into ``--work``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from pemn_datagen.data.loaders import TrajectoryWindows, WindowBatch

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "specs" / "smoke.yaml"
OVERRIDES = [
    "generation.episodes_per_pair.train=100",
    "generation.episodes_per_pair.val=10",
    "generation.episodes_per_pair.test=20",
]
FEATURES = ("x", "y", "yaw", "speed", "vx", "vy")
POS_SCALE = 10.0  # m: inputs and outputs are divided by this


def windows(root: Path, split: str, args: argparse.Namespace) -> TrajectoryWindows:
    return TrajectoryWindows(
        root,
        history=args.history,
        future=args.future,
        frame="agent",
        where={
            "split": split,
            "policy": args.policy,
            **({"level": args.level} if args.level else {}),
        },  # fmt: skip
        neighbours=args.neighbours,
        features=FEATURES,
        stride=args.stride,
        map_polylines=8,
        map_points=8,
        obstacles=4,
    )


def features(b: WindowBatch, personality: bool) -> torch.Tensor:
    """(B, D) network input: own history, neighbours' history, map, and the neighbours'
    alpha with a known flag (zeros unless ``personality``)."""
    B = b.history.shape[0]

    def traj(x: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:  # (..., T, 6) -> (..., T, 8)
        pos = x[..., :2] / POS_SCALE
        yaw = x[..., 2:3]
        vel = x[..., 3:6] / POS_SCALE
        out = torch.cat([pos, torch.cos(yaw), torch.sin(yaw), vel, ok[..., None].float()], -1)
        return out * ok[..., None]

    parts = [
        traj(b.history, b.history_valid).reshape(B, -1),
        traj(b.neighbours, b.neighbours_valid).reshape(B, -1),
        (b.map_polylines / POS_SCALE).reshape(B, -1),
        b.map_polylines_valid.float().reshape(B, -1),
        (b.obstacles / POS_SCALE).reshape(B, -1),
        b.obstacles_valid.float(),
    ]
    known = b.neighbours_mask & ~torch.isnan(b.neighbours_alpha)
    alpha = torch.nan_to_num(b.neighbours_alpha) * known
    if not personality:
        alpha, known = torch.zeros_like(alpha), torch.zeros_like(known)
    parts += [alpha, known.float()]
    return torch.cat(parts, 1)


class Predictor(nn.Module):
    def __init__(self, inputs: int, future: int, hidden: int):
        super().__init__()
        self.future = future
        self.net = nn.Sequential(
            nn.Linear(inputs, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, future * 2),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, D) -> (B, F, 2) metres
        return self.net(x).view(-1, self.future, 2) * POS_SCALE


@dataclass
class Errors:
    """Sums for ADE (per window: mean over valid steps) and FDE (windows with the last
    future step valid), overall and for interacting windows."""

    ade: float = 0.0
    n_ade: int = 0
    fde: float = 0.0
    n_fde: int = 0
    ade_i: float = 0.0
    n_ade_i: int = 0
    fde_i: float = 0.0
    n_fde_i: int = 0

    def add(self, pred: torch.Tensor, b: WindowBatch, near: float) -> None:
        ok = b.future_valid
        dist = torch.linalg.norm(pred - b.future[..., :2], dim=-1)  # (B, F)
        has = ok.any(1)
        per = (dist * ok).sum(1) / ok.sum(1).clamp(min=1)
        last = ok[:, -1]
        inter = interacting(b, near)
        self.ade += float(per[has].sum())
        self.n_ade += int(has.sum())
        self.fde += float(dist[last, -1].sum())
        self.n_fde += int(last.sum())
        self.ade_i += float(per[has & inter].sum())
        self.n_ade_i += int((has & inter).sum())
        self.fde_i += float(dist[last & inter, -1].sum())
        self.n_fde_i += int((last & inter).sum())

    def row(self) -> dict[str, float]:
        def div(a: float, n: int) -> float:
            return a / n if n else math.nan

        return {
            "ade": div(self.ade, self.n_ade),
            "fde": div(self.fde, self.n_fde),
            "ade_interacting": div(self.ade_i, self.n_ade_i),
            "fde_interacting": div(self.fde_i, self.n_fde_i),
            "windows": self.n_ade,
            "windows_interacting": self.n_ade_i,
        }


def interacting(b: WindowBatch, near: float) -> torch.Tensor:
    """(B,) another car on the road within ``near`` m at the current step."""
    cur = b.neighbours_valid[:, :, -1]
    d = torch.linalg.norm(b.neighbours[:, :, -1, :2], dim=-1)
    return (cur & (d <= near)).any(1)


def constant_velocity(b: WindowBatch, dt: float) -> torch.Tensor:
    """(B, F, 2): the current velocity (agent frame) held over the future."""
    v = b.history[:, -1, 4:6]  # vx, vy
    steps = torch.arange(1, b.future.shape[1] + 1, dtype=torch.float32)[None, :, None]
    return v[:, None, :] * steps * dt


def evaluate(model: nn.Module | None, test: TrajectoryWindows, personality: bool,
             args: argparse.Namespace) -> dict[str, float]:  # fmt: skip
    err = Errors()
    loader = test.dataloader(batch_size=1024, shuffle=False, num_workers=args.workers)
    with torch.no_grad():
        for b in loader:
            if model is None:
                pred = constant_velocity(b, args.dt)
            else:
                pred = model(features(b, personality))
            err.add(pred, b, args.near)
    return err.row()


def train(train_ds: TrajectoryWindows, personality: bool, seed: int,
          args: argparse.Namespace) -> tuple[nn.Module, list[float]]:  # fmt: skip
    torch.manual_seed(seed)
    loader = train_ds.dataloader(batch_size=256, shuffle=True, seed=seed,
                                 num_workers=args.workers)  # fmt: skip
    probe = next(iter(train_ds.dataloader(batch_size=2, shuffle=False)))
    model = Predictor(features(probe, personality).shape[1], args.future, args.hidden)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.epochs * len(loader))
    losses = []
    for epoch in range(args.epochs):
        loader.batch_sampler.set_epoch(epoch)
        total, n = 0.0, 0
        for b in loader:
            pred = model(features(b, personality))
            ok = b.future_valid
            err = ((pred - b.future[..., :2]) ** 2).sum(-1)  # (B, F) m^2
            loss = (err * ok).sum() / ok.sum().clamp(min=1) / POS_SCALE**2
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += loss.item() * len(ok)
            n += len(ok)
        losses.append(total / max(n, 1))
        print(f"  {'with' if personality else 'without'} personality, seed {seed}, "
              f"epoch {epoch + 1}/{args.epochs}: loss {losses[-1]:.4f}", flush=True)  # fmt: skip
    return model, losses


def build_data(work: Path) -> Path:
    from pemn_datagen.config import load_spec
    from pemn_datagen.pipeline.build import build

    root = work / "base"
    if not (root / "manifest.json").is_file():
        print(f"building {SMOKE.name} with more episodes into {root} ...", flush=True)
        build(load_spec(SMOKE, OVERRIDES), root, workers=1, report=False)
    return root


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=None, help="dataset (default: build one)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/pemn-loader-bench"))
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--seeds", type=int, default=1, help="seeds per variant (0, 1, ...)")
    ap.add_argument("--history", type=int, default=10)
    ap.add_argument("--future", type=int, default=30)
    ap.add_argument("--neighbours", type=int, default=3)
    ap.add_argument("--stride", type=int, default=2, help="every stride-th current step")
    ap.add_argument("--level", type=int, nargs="*", default=None, help="level(s) only")
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--near", type=float, default=40.0, help="m: interacting (as the reward)")
    ap.add_argument("--workers", type=int, default=0, help="DataLoader workers (<= 2)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument(
        "--policy",
        choices=("pemn", "rule"),
        default=None,
        help="whose episodes (default: pemn if the dataset has them, else rule)",
    )
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    root = args.data if args.data is not None else build_data(args.work)
    for policy in [args.policy] if args.policy else ["pemn", "rule"]:
        args.policy = policy
        train_ds, test_ds = windows(root, "train", args), windows(root, "test", args)
        if len(train_ds) and len(test_ds):
            break
    else:
        msg = (f"{root}: no train and test windows of policy {args.policy!r} (levels "
               f"{args.level or 'all'}); this example needs PeMN or rule-driver episodes in "
               "both splits, as `pemn-datagen build quick` makes")  # fmt: skip
        ap.exit(1, msg + "\n")
    doc = json.loads((root / "manifest.json").read_text())
    args.dt = float(doc["spec"]["engine"]["dt_s"])
    print(f"train: {train_ds}\ntest:  {test_ds}", flush=True)
    t0 = time.perf_counter()
    results: dict[str, list[dict]] = {"constant velocity": [evaluate(None, test_ds, False, args)]}
    for personality in (False, True):
        name = "MLP + neighbours' alpha" if personality else "MLP, no personality"
        for seed in range(args.seeds):
            model, losses = train(train_ds, personality, seed, args)
            row = evaluate(model, test_ds, personality, args) | {"final_train_loss": losses[-1]}
            results.setdefault(name, []).append(row)
    seconds = time.perf_counter() - t0

    keys = ("ade", "fde", "ade_interacting", "fde_interacting")
    heads = ("ADE m", "FDE m", "ADE m (interacting)", "FDE m (interacting)")
    print(f"\nheld-out test maps: {results['constant velocity'][0]['windows']:,} windows, "
          f"{results['constant velocity'][0]['windows_interacting']:,} interacting (a car "
          f"within {args.near:g} m); {args.seeds} seed(s) per model, {args.epochs} epochs, "
          f"{seconds:.0f} s")  # fmt: skip
    print(f"{'model':26s}" + "".join(f"{h:>22s}" for h in heads))
    for name, rows in results.items():
        cells = []
        for k in keys:
            v = np.array([r[k] for r in rows])
            cells.append(f"{v.mean():.3f}" + (f" ± {v.std(ddof=1):.3f}" if len(v) > 1 else ""))
        print(f"{name:26s}" + "".join(f"{c:>22s}" for c in cells))
    if args.json:
        out = {"results": results, "args": {k: str(v) for k, v in vars(args).items()}}
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
