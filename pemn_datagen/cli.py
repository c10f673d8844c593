"""The ``pemn-datagen`` command line. The only place that configures logging and output;
every command is a thin call into the library."""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path
from typing import Annotated

import typer

from .spec import Spec, SpecError, load_spec

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__)


def _fail(message: str, code: int = 2) -> None:
    typer.echo(message, err=True)
    raise typer.Exit(code)


def _spec(path: Path) -> Spec:
    try:
        return load_spec(path)
    except SpecError as err:
        _fail(str(err))
        raise  # unreachable


def _levels(spec: Spec, level: list[int] | None) -> list[int]:
    if not level:
        return [lv.level for lv in spec.levels]
    for lv in level:
        try:
            spec.level(lv)
        except ValueError as err:
            _fail(f"--level: {err}")
    return level


SpecArg = Annotated[Path, typer.Argument(help="A spec file, e.g. specs/level1-6.yaml")]
LevelOpt = Annotated[list[int] | None, typer.Option("--level", "-l", help="Level(s); default all")]


@app.command()
def validate(spec: SpecArg) -> None:
    """Check a spec and print every problem with its dotted path (exit 2 if any)."""
    s = _spec(spec)
    typer.echo(
        f"{spec}: ok ({len(s.levels)} levels, {len(s.personality.alphas) ** 2} personality "
        f"pairs per level, spec hash {s.spec_hash()})"
    )


@app.command()
def maps(
    spec: SpecArg,
    out: Annotated[Path, typer.Option(help="PNG to write")] = Path("datasets/maps.png"),
    seed: Annotated[int, typer.Option(help="Map seed (the same seed for every level)")] = 0,
) -> None:
    """Draw one sampled map of every level to a PNG."""
    from .plot import save_level_maps
    from .scenario import sample_map

    s = _spec(spec)
    drawn, titles = [], []
    for lv in s.levels:
        m = sample_map(lv, s.engine, seed)
        drawn.append(m)
        p = m.params
        titles.append(
            f"level {lv.level}: {p['geometry']}, {p['length_m']:.0f} m, width "
            f"{p['width_m']:.1f} m, {p['num_obstacles']} obstacles, turn {p['turn_deg']:.0f} deg, "
            f"bottleneck {p['bottleneck_depth_m']:.2f} m (seed {seed})"
        )
    path = save_level_maps(drawn, out, titles)
    typer.echo(f"wrote {path}")


def _outcome_table(spec: Spec, levels: list[int], n: int, seed: int, threads: int | None) -> None:
    from .sim.rollout import held_out_maps, run_episodes, solo
    from .sim.rule import RuleDriver

    driver = RuleDriver()
    typer.echo(
        f"rule drivers on {n} held-out (test split) maps per level, seed {seed}\n"
        "level | lone: goal  coll  off   | pair: both-goal  goal  coll  off   dead  tout | "
        "mean steps | s"
    )
    for lv in levels:
        t0 = time.perf_counter()
        maps_ = held_out_maps(spec, lv, n, seed=seed)
        lone = run_episodes(spec, lv, solo(maps_), driver, threads=threads)
        pair = run_episodes(spec, lv, maps_, driver, threads=threads)
        typer.echo(
            f"{lv:5d} |       {lone.rate('goal'):.3f} {lone.rate('collision'):.3f} "
            f"{lone.rate('offroad'):.3f} |       {pair.episode_success:.3f}     "
            f"{pair.rate('goal'):.3f} {pair.rate('collision'):.3f} {pair.rate('offroad'):.3f} "
            f"{pair.rate('deadlock'):.3f} {pair.rate('timeout'):.3f} | {pair.mean_steps:10.0f} | "
            f"{time.perf_counter() - t0:.1f}"
        )


@app.command("rule-check")
def rule_check(
    spec: SpecArg,
    level: LevelOpt = None,
    maps_per_level: Annotated[int, typer.Option("--maps", min=1)] = 500,
    seed: Annotated[int, typer.Option(min=0)] = 0,
    threads: Annotated[int | None, typer.Option(min=1)] = None,
) -> None:
    """Prove each level solvable: a lone rule driver, then two, on held-out maps."""
    s = _spec(spec)
    _outcome_table(s, _levels(s, level), maps_per_level, seed, threads)


@app.command()
def demo(
    spec: SpecArg,
    level: LevelOpt = None,
    maps_per_level: Annotated[int, typer.Option("--maps", min=1)] = 100,
    seed: Annotated[int, typer.Option(min=0)] = 0,
) -> None:
    """Validate the spec, then a short rollout demo: outcome rates of rule-driven traffic."""
    s = _spec(spec)
    typer.echo(f"{spec}: ok (spec hash {s.spec_hash()})")
    _outcome_table(s, _levels(s, level), maps_per_level, seed, None)


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        app()
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
