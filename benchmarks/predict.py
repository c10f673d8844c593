"""Cost of the prediction benchmark (``pemn-datagen predict``) on a built dataset.

    python benchmarks/predict.py DATA [--level L ...] [--max-train 50000] [--max-test 20000]
                                 [--epochs 20] [--seeds 1] [--model NAME ...] [--json PATH]
                                 [--mlp THREADS:BATCH[:LR] ...] [--threads 1]

Loads the train and test windows once (from ``DATA/predict/windows`` where ``pemn-datagen
predict`` kept them, else from the shards, then kept there), then fits and scores each
reference model in turn, and prints a table: parameters, fit and predict seconds, training
windows per second (the networks), minFDE at K = 1 and 6 on the test windows, and the
process's peak memory. The models train on ``--threads`` torch threads (default 1, as
``pemn-datagen predict --threads 1``; the command's default is 2), on the CPU kernels
torch reports (``cpu capability``; force AVX2 with ``ATEN_CPU_CAPABILITY=avx2``).
``--mlp 1:256 2:1024`` also trains the plain MLP with each torch thread count and batch
size, side by side in the one run (the step size scaled with the batch, lr x batch / 256,
unless given: ``2:1024:0.002``).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from pemn_datagen.layout import Layout  # noqa: E402
from pemn_datagen.predict import MODELS, Task, forecast_metrics  # noqa: E402
from pemn_datagen.predict.cache import WindowCache, windows_key  # noqa: E402
from pemn_datagen.predict.task import load_windows, where_of  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--level", type=int, nargs="*", default=None)
    ap.add_argument("--max-train", type=int, default=50_000)
    ap.add_argument("--max-test", type=int, default=20_000)
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--model", nargs="*", default=list(MODELS), choices=list(MODELS))
    ap.add_argument("--mlp", nargs="*", default=[], metavar="THREADS:BATCH[:LR]")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of --model's networks")
    args = ap.parse_args()
    torch.set_num_threads(1)
    task = Task()
    t0 = time.perf_counter()
    kept = WindowCache(Layout(args.data).predict_windows, windows_key(args.data))  # predict's
    train = load_windows(args.data, task, where_of("train", args.level, None), args.max_train, 0,
                         cache=kept)  # fmt: skip
    test = load_windows(args.data, task, where_of("test", args.level, None), args.max_test, 1,
                        cache=kept)  # fmt: skip
    load_s = time.perf_counter() - t0
    rows = []
    runs = [(name, None) for name in args.model] + [("mlp", v) for v in args.mlp]
    for name, setting in runs:
        for seed in range(args.seeds if name.startswith("mlp") else 1):
            model = MODELS[name](6)
            if hasattr(model, "epochs"):
                model.epochs = args.epochs
            threads, label = args.threads, name
            if setting is not None:
                parts = setting.split(":")
                threads, batch = int(parts[0]), int(parts[1])
                model.lr = float(parts[2]) if len(parts) > 2 else model.lr * batch / model.batch
                model.batch = batch
                label = f"mlp {threads}t b{batch} {model.lr:g}"
            torch.set_num_threads(threads)
            t1 = time.perf_counter()
            model.fit(train, seed)
            torch.set_num_threads(1)
            t2 = time.perf_counter()
            pred, prob = model.predict(test)
            t3 = time.perf_counter()
            fde = {k: forecast_metrics(pred, prob, test.future, k)["min_fde"].mean()
                   for k in (1, 6) if k <= pred.shape[1]}  # fmt: skip
            rows.append({"model": label, "seed": seed, "parameters": model.parameters,
                         "fit_s": t2 - t1, "predict_s": t3 - t2,
                         "train_windows_per_s": getattr(model, "windows_per_s", float("nan")),
                         "min_fde_k1": fde.get(1, float("nan")),
                         "min_fde_k6": fde.get(6, float("nan"))})  # fmt: skip
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"{args.data}: {len(train):,} train and {len(test):,} test windows, loaded in "
        f"{load_s:.1f} s; torch {torch.__version__}, cpu capability "
        f"{torch.backends.cpu.get_cpu_capability()}, {args.threads} thread(s) unless --mlp "
        f"says; peak RSS {peak_mb:,.0f} MB"
    )
    print(
        f"{'model':<20} {'seed':>4} {'params':>9} {'fit s':>7} {'pred s':>7} "
        f"{'train win/s':>11} {'minFDE K=1':>10} {'minFDE K=6':>10}"
    )
    for r in rows:
        print(
            f"{r['model']:<20} {r['seed']:>4} {r['parameters']:>9,} {r['fit_s']:>7.1f} "
            f"{r['predict_s']:>7.2f} {r['train_windows_per_s']:>11,.0f} "
            f"{r['min_fde_k1']:>10.3f} {r['min_fde_k6']:>10.3f}"
        )
    if args.json:
        doc = {"rows": rows, "load_s": load_s, "peak_mb": peak_mb, "train": len(train),
               "test": len(test)}  # fmt: skip
        args.json.write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
