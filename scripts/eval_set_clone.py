"""The warm start (clone) and two trained rows on the ordinary and on a harder evaluation
(``ego eval --eval-set``) of a smoke-derived build, the same jobs for both.

    python scripts/eval_set_clone.py DIR [EPISODES] [--set PATH=VALUE ...] \
        [--eval-set PATH=VALUE ...]

Builds the smoke spec (with its rule traffic recorded) at DIR if there is no dataset there,
then runs the study on levels 1 and 3 (reactive mode, the grid traffic, training seeds 0
and 1, the erratic held-out partner) twice: on the dataset's levels and with the
``--eval-set`` overrides (default: free width 2.8 - 2.9 m and gaps of 30 - 32 m on both
levels). ``--set`` overrides the training (the smoke spec's clone is too weak to pass
anything: give it more samples, epochs and width). Prints per evaluation, level and row
the success over the personalities (mean over seeds, and per seed); writes each table
beside DIR (``table-ordinary.csv``, ``table-eval-set.csv``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from pemn_datagen import ego as G
from pemn_datagen.config import apply_overrides, load_spec, parse_spec
from pemn_datagen.ego.table import seed_means
from pemn_datagen.pipeline.build import build

HARDER = [f"levels[{i}].obstacles.{k}={v}" for i in (0, 1)
          for k, v in (("free_width_m", "[2.8, 2.9]"), ("gap_m", "[30, 32]"))]  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dir", type=Path)
    ap.add_argument("episodes", type=int, nargs="?", default=60)
    ap.add_argument("--set", dest="sets", action="append", default=[])
    ap.add_argument("--eval-set", dest="eval_set", action="append", default=None)
    a = ap.parse_args()
    root: Path = a.dir
    if not (root / "manifest.json").is_file():
        spec = load_spec("smoke")
        gen = spec.generation.model_copy(update={"rule": True})
        build(spec.model_copy(update={"generation": gen}), root, workers=2, report=False)
    pop = G.population_spec(root)
    spec = parse_spec(apply_overrides(pop.model_dump(mode="json"), a.sets, "--set"), "--set")
    kw = dict(levels=[1, 3], modes=("reactive",), traffics=["grid"], seeds=(0, 1),
              episodes=a.episodes, held_out=("erratic",), jobs=2)  # fmt: skip
    print("evaluation | level | row | success (personalities) | per seed | study seconds")
    for name, ev in (("ordinary", []), ("eval-set", a.eval_set or HARDER)):
        rows, rec = G.ego_study(root, spec, eval_set=ev, **kw)
        G.write_table(rows, root.parent / f"table-{name}.csv", rec)
        for lv in kw["levels"]:
            for m in ("clone", "ours", "mappo"):
                per = seed_means([r for r in rows if r["level"] == lv and r["method"] == m])
                each = " ".join(f"{x:.3f}" for x in per)
                seconds = rec["seconds"]["total"]
                print(f"{name} | {lv} | {m} | {np.mean(per):.3f} | {each} | {seconds:.0f}")
        print(f"({name}: {rec['evaluation']['name']})", flush=True)


if __name__ == "__main__":
    main()
