"""The ``pemn-datagen`` command line. The only place that configures logging and output;
every command is a thin call into the library."""

from __future__ import annotations

import inspect
import logging
import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from typer.core import TyperGroup

from .config import OVERRIDE_HELP, Spec, SpecError, load_spec
from .layout import Layout
from .pipeline.verdict import RuleThresholds, verdict

if TYPE_CHECKING:
    from .pipeline.checks import RuleCheck

# paragraphs on one line each (the help wraps them to the terminal); the flow's lines as they
# are, each within 80 columns
HELP = (
    "Generate diverse, labeled driving data: cars of different personalities (PeMN) meeting "
    "on narrow roads with obstacles, written as Parquet and MCAP shards.\n\n"
    "Typical flow (SPEC a packaged spec, level1-6, quick or smoke, or a YAML file; "
    "datasets/NAME is its dataset, NAME the spec's name):\n\n"
    "  pemn-datagen validate level1-6             every problem of the spec at once\n"
    "  pemn-datagen build level1-6                train, then write the dataset\n"
    "  pemn-datagen verify datasets/level1-6      files, sizes and checksums\n"
    "  pemn-datagen report datasets/level1-6      figures and report/index.html\n"
    "  pemn-datagen show datasets/level1-6 ID     one episode, in the browser\n"
    "  pemn-datagen ego train datasets/level1-6   an ego policy against the traffic\n"
    "  pemn-datagen ego eval datasets/level1-6    the paper's Table 1\n\n"
    "Real data in minutes: pemn-datagen build quick (rule drivers of every personality, all "
    "six levels, about 3 minutes, nothing trained); smoke is a one-minute pipeline check. "
    "Run pemn-datagen COMMAND -h for a command's options and an example."
)

# what an option's value is, where its type's name says less ("N" for an int, "X" for a float)
METAVARS = {"--set": "PATH=VALUE", "--eval-set": "PATH=VALUE", "--level": "L", "--out": "DIR",
            "--address": "HOST:PORT", "--executor": "local|ray", "--where": "KEY=VALUE",
            "--json": "FILE", "--format": "av2|scenarionet", "--pair": "A,B"}  # fmt: skip


def _paragraphs(text: str | None) -> str | None:
    """A docstring's paragraphs each on one line, so that the help wraps them to the terminal
    (the docstring's own line breaks would leave orphan words at 80 columns)."""
    if not text:
        return text
    parts = inspect.cleandoc(text).split("\n\n")
    return "\n\n".join(" ".join(line.strip() for line in p.splitlines()) for p in parts)


# what an option's value is called, by its type's name, where METAVARS names none
TYPE_METAVARS = (("int", "N"), ("float", "X"), ("path", "PATH"))


def _tidy(cmd: Any) -> Any:
    """A command's help as its users read it: paragraphs that wrap, and each option's value
    named (``--jobs N``) instead of its type and range (``<int range> [x>=1]``); a range
    still holds, and the option's help says it where it matters."""
    if not getattr(cmd, "_tidy", False):
        cmd.help = _paragraphs(cmd.help)
        for p in cmd.params:  # typer's own click parameters: told apart by their kind's name
            if p.param_type_name == "option" and p.metavar is None:
                name = next((o for o in p.opts if o.startswith("--")), "")
                kind = (p.bare_type() if hasattr(p, "bare_type") else p.type.name).lower()
                value = next((m for t, m in TYPE_METAVARS if t in kind), "TEXT")
                p.metavar = "" if getattr(p, "is_flag", False) else METAVARS.get(name, value)
            elif p.param_type_name == "argument" and p.metavar is None:
                p.metavar = p.name.upper()
                p.display_type_rich = lambda ctx: None  # the name says it: SPEC, DIR, ...
            if hasattr(p, "min") and hasattr(p, "max"):
                p.min = p.max = None  # shown only; the type (click's IntRange) checks it
        cmd._tidy = True
    return cmd


class _Group(TyperGroup):
    """The command group whose commands' help :func:`_tidy` writes."""

    def get_command(self, ctx: Any, name: str) -> Any:
        cmd = super().get_command(ctx, name)
        return cmd if cmd is None or hasattr(cmd, "commands") else _tidy(cmd)


app = typer.Typer(
    cls=_Group,
    add_completion=False,
    no_args_is_help=True,
    help=HELP,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool) -> None:
    if value:
        from . import __version__

        typer.echo(f"pemn-datagen {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="Print the version."),
    ] = False,
) -> None:
    pass  # the options that come before any command; the help is HELP


def _fail(message: str, code: int = 2) -> None:
    typer.echo(message, err=True)
    raise typer.Exit(code)


def _user_file(option: str, path: Path | None, *suffixes: str) -> Path | None:
    """``path``, a file a command writes at the user's request (replaced if it exists, as
    each option's help says), unless it is a folder or one of a dataset's own files (its
    tables, records, population, manifest or card), which no such option writes over.
    ``suffixes``: the other files written beside it (``.md`` beside a CSV)."""
    from .data.manifest import dataset_file_at

    if path is None:
        return None
    if path.is_dir():
        _fail(f"{option}: {path} is a directory; give a file path")
    for p in (path, *(path.with_suffix(s) for s in suffixes)):
        if (root := dataset_file_at(p)) is not None:
            _fail(f"{option}: {p} is a file of the dataset {root} (its tables, records, "
                  "population, manifest or card); write it somewhere else")  # fmt: skip
    return path


def _spec(path: Path, overrides: list[str] | None = None) -> Spec:
    """The spec of a spec file or of a packaged spec's bare name (``level1-6``, ``smoke``)."""
    try:
        return load_spec(path, overrides)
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


SpecArg = Annotated[
    Path, typer.Argument(help="A spec file, or a packaged spec by name: level1-6, quick, smoke")
]
LevelOpt = Annotated[list[int] | None, typer.Option("--level", "-l", help="Level(s); default all")]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help=f"Override a spec value, repeatable: {OVERRIDE_HELP}."),
]
OutOpt = Annotated[
    Path | None,
    typer.Option(help="Dataset directory (default datasets/NAME, NAME the spec's name)"),
]
ExecutorOpt = Annotated[
    str, typer.Option(help="local (this machine) or ray (a Ray cluster, see --address)")
]
AddressOpt = Annotated[
    str | None,
    typer.Option(help="Ray cluster address HOST:PORT (default: a Ray instance on this machine)"),
]
# two side by side: on a 2-core machine faster than one at a time with training.threads 2,
# the same checkpoints either way (docs/design.md, "Training")
JobsOpt = Annotated[
    int,
    typer.Option(min=1, help="Population jobs side by side on this machine (local executor)"),
]


ForceResourcesOpt = Annotated[
    bool,
    typer.Option(
        "--force-resources",
        help="Go ahead even when the memory estimated from the spec exceeds what this machine "
        "has available (refused before training otherwise)",
    ),
]


def _dataset_root(spec: Spec, out: Path | None) -> Path:
    """The dataset directory of a command that takes a spec: ``--out``, or else
    ``datasets/<spec name>`` (where ``build`` writes it)."""
    return out if out is not None else Path("datasets") / spec.name


@app.command()
def validate(spec: SpecArg, set_: SetOpt = None) -> None:
    """Check a spec and print every problem with its dotted path (exit 2 if any).

    Example:

    [bold]pemn-datagen validate level1-6 --set levels.0.horizon_steps=300[/bold]
    """
    s = _spec(spec, set_)
    typer.echo(
        f"{spec}: ok ({len(s.levels)} levels, {len(s.personality.alphas) ** 2} personality "
        f"pairs per level, spec hash {s.spec_hash()})"
    )


@app.command()
def maps(
    spec: SpecArg,
    out: Annotated[Path, typer.Option(help="PNG to write (replaced if it exists)")] = Path(
        "datasets/maps.png"
    ),
    seed: Annotated[int, typer.Option(help="Map seed (the same seed for every level)")] = 0,
) -> None:
    """Draw one sampled map of every level to a PNG.

    Example:

    [bold]pemn-datagen maps level1-6 --seed 3 --out maps.png[/bold]
    """
    from .pipeline.plot import map_title, save_level_maps
    from .scenario import sample_map

    s = _spec(spec)
    _user_file("--out", out)
    drawn = [sample_map(lv, s.engine, seed) for lv in s.levels]
    titles = [map_title(lv.level, m, seed) for lv, m in zip(s.levels, drawn, strict=True)]
    path = save_level_maps(drawn, out, titles)
    typer.echo(f"wrote {path}")


def _outcome_table(
    spec: Spec, levels: list[int], n: int, seed: int, threads: int | None
) -> list[RuleCheck]:
    """Print the rule driver's outcome rates per level; returns the checks."""
    from .pipeline.checks import rule_check

    typer.echo(
        f"rule drivers on {n} held-out (test split) maps per level, seed {seed}\n"
        "level | lone: goal  coll  off   | pair: both-goal  goal  coll  off   dead  tout | "
        "mean steps | s"
    )
    checks = []
    for lv in levels:
        r = rule_check(spec, lv, n, seed, threads)
        checks.append(r)
        lone, pair = r.lone, r.pair
        typer.echo(
            f"{lv:5d} |       {lone.rate('goal'):.3f} {lone.rate('collision'):.3f} "
            f"{lone.rate('offroad'):.3f} |       {pair.episode_success:.3f}     "
            f"{pair.rate('goal'):.3f} {pair.rate('collision'):.3f} {pair.rate('offroad'):.3f} "
            f"{pair.rate('deadlock'):.3f} {pair.rate('timeout'):.3f} | {pair.mean_steps:10.0f} | "
            f"{r.seconds:.1f}"
        )
    return checks


def _prior_table(spec: Spec, levels: list[int], n: int, seed: int, threads: int | None) -> None:
    """Rule drivers with the spec's personality prior (``training.bc_prior``): collision and
    both-goal rates of each diagonal pair and of the two most mixed ones."""
    from .pipeline.checks import prior_check, prior_pairs

    pairs = prior_pairs(spec)
    typer.echo(f"\nwith the personality prior {spec.training.bc_prior.model_dump()}")
    typer.echo("level | " + " ".join(f"({a:.1f},{b:.1f})" for a, b in pairs) + "   collision")
    for lv in levels:
        res = prior_check(spec, lv, n, seed, threads)
        typer.echo(f"{lv:5d} | " + " ".join(f"{r.rate('collision'):9.3f}" for r in res))
        typer.echo("      | " + " ".join(f"{r.episode_success:9.3f}" for r in res) + "   both-goal")


MapsOpt = Annotated[int, typer.Option("--maps", min=1, help="Held-out maps per level")]
MapSeedOpt = Annotated[int, typer.Option(min=0, help="Seed of the held-out (test split) maps")]
_LIMITS = RuleThresholds()


@app.command("rule-check")
def rule_check(
    spec: SpecArg,
    level: LevelOpt = None,
    maps_per_level: MapsOpt = 500,
    seed: MapSeedOpt = 0,
    threads: Annotated[
        int | None, typer.Option(min=1, help="Engine threads (default: the spec's engine.threads)")
    ] = None,
    min_lone_goal: Annotated[
        float,
        typer.Option(min=0.0, max=1.0, help="PASS needs at least this share of lone cars at goal"),
    ] = _LIMITS.min_lone_goal,
    min_both_goal: Annotated[
        float,
        typer.Option(
            min=0.0,
            max=1.0,
            help="PASS needs at least this share of two-car episodes in which both cars reach "
            "their goal (a timeout or a deadlock counts against it)",
        ),
    ] = _LIMITS.min_both_goal,
    max_collision: Annotated[
        float,
        typer.Option(
            min=0.0,
            max=1.0,
            help="PASS allows at most this share of the cars of two-car episodes to collide",
        ),
    ] = _LIMITS.max_collision,
    prior: Annotated[
        bool,
        typer.Option("--prior", help="Also drive pairs with the personality prior (no verdict)"),
    ] = False,
    set_: SetOpt = None,
) -> None:
    """Prove each level solvable: a lone rule driver, then two, on held-out maps.

    Prints the outcome rates of each level, then a PASS or FAIL line per level against the
    thresholds below; exits 1 when any level fails.

    Example:

    [bold]pemn-datagen rule-check level1-6 --level 6 --maps 200[/bold]
    """
    s = _spec(spec, set_)
    levels = _levels(s, level)
    checks = _outcome_table(s, levels, maps_per_level, seed, threads)
    if prior:
        _prior_table(s, levels, maps_per_level, seed, threads)
    limits = RuleThresholds(min_lone_goal, min_both_goal, max_collision)
    typer.echo("")
    failed = []
    for check in checks:
        ok, line = verdict(check, limits)
        typer.echo(line)
        if not ok:
            failed.append(str(check.level))
    if failed:
        _fail(f"rule-check: level(s) {', '.join(failed)} FAIL", 1)
    typer.echo(f"rule-check: all {len(checks)} level(s) PASS")


@app.command()
def demo(
    spec: SpecArg,
    level: LevelOpt = None,
    maps_per_level: MapsOpt = 100,
    seed: MapSeedOpt = 0,
) -> None:
    """Validate the spec, then a short rollout demo: outcome rates of rule-driven traffic.

    Example:

    [bold]pemn-datagen demo smoke --maps 20[/bold]
    """
    s = _spec(spec)
    typer.echo(f"{spec}: ok (spec hash {s.spec_hash()})")
    _outcome_table(s, _levels(s, level), maps_per_level, seed, None)


def _pair(text: str) -> tuple[float, float]:
    try:
        a, b = (float(x) for x in text.split(","))
    except ValueError:
        _fail(f"--pair: expected two numbers like 0.2,0.8, got {text!r}")
        raise
    if not (0 <= a <= 1 and 0 <= b <= 1):
        _fail(f"--pair: personality must lie in [0, 1], got {text!r}")
    return a, b


@app.command()
def train(
    spec: SpecArg,
    level: LevelOpt = None,
    pair: Annotated[
        list[str] | None, typer.Option(help="Personality pair(s) alpha_left,alpha_right")
    ] = None,
    algo: Annotated[
        list[str] | None, typer.Option(help="pemn, ippo, mappo, mfpo (default: the spec's)")
    ] = None,
    out: OutOpt = None,
    set_: SetOpt = None,
    executor: ExecutorOpt = "local",
    jobs: JobsOpt = 2,
    address: AddressOpt = None,
    force_resources: ForceResourcesOpt = False,
) -> None:
    """Train the population only, reusing finished jobs (build does this first).

    Per level: a personality-conditioned PeMN base, a fine-tune per personality pair, and
    the baselines, written under the dataset's population/ folder. A job starts as soon as
    what it starts from exists: --jobs N side by side on this machine, or as Ray tasks with
    --executor ray [--address HOST:PORT] (every node must see the output directory). The
    memory the jobs need is estimated first, as build does (--force-resources goes ahead).

    Example:

    [bold]pemn-datagen train smoke --level 1 --pair 0,1 --algo pemn[/bold]
    """
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
    )

    from .pipeline.outdir import BuildError, claim, locked, owner, write_marker
    from .rl.checkpoints import CheckpointError
    from .rl.jobs import plan
    from .rl.population import train_population
    from .rl.workers import RayUnavailable

    s = _spec(spec, set_)
    out = _dataset_root(s, out)
    levels = _levels(s, level)
    for a in algo or []:
        if a not in ("pemn", "ippo", "mappo", "mfpo"):
            _fail(f"--algo: unknown algorithm {a!r}; use pemn, ippo, mappo or mfpo")
    pairs = [_pair(p) for p in pair] if pair else None
    if executor not in ("local", "ray"):
        _fail(f"--executor: unknown executor {executor!r}; use local or ray")
    planned = plan(s, levels, pairs, algo)
    cols = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
            TimeElapsedColumn(), TextColumn("eta {task.fields[eta]}"))  # fmt: skip
    with Progress(*cols) as progress:
        task = progress.add_task(f"{len(planned)} jobs", total=None, eta="?")
        state = {"job": ""}

        def on_progress(p):
            progress.update(task, completed=p.done, total=p.total,
                            eta="?" if p.eta_s is None else f"{p.eta_s:,.0f} s",
                            description=f"{p.running} running, {p.waiting} waiting")  # fmt: skip
            if p.node.job is not None and p.status != "started":
                progress.console.print(f"level {p.node.level} {p.node.job.name}: {p.status}")
            elif p.node.job is not None:
                state["job"] = f"level {p.node.level} {p.node.job.name}"

        def on_iter(st):  # one job at a time in this process: its iterations
            progress.update(task, description=(
                f"{state['job']}: {st.agent_steps:,} steps succ {st.rate('goal'):.2f} "
                f"coll {st.rate('collision'):.2f} {st.sps:,.0f} sps"))  # fmt: skip

        t0 = time.perf_counter()
        try:
            owner(out)  # a foreign directory is refused before anything is written into it
            if not force_resources and not (executor == "ray" and address):
                from .pipeline.resources import check_memory

                check_memory(s, [], levels, jobs, 1, out.absolute(), planned=planned)
            out.mkdir(parents=True, exist_ok=True)
            with locked(out):
                if claim(out, None, False) is None:
                    write_marker(out, None)
                train_population(
                    s, out, planned, None, on_iter, executor=executor, workers=jobs,
                    address=address, on_progress=on_progress,
                )  # fmt: skip
        except (BuildError, CheckpointError, RayUnavailable) as err:
            _fail(f"error: {err}", 1)
    typer.echo(f"population: {len(planned)} jobs in {time.perf_counter() - t0:.0f} s -> {out}")


@app.command()
def grid(
    spec: SpecArg,
    level: LevelOpt = None,
    episodes: Annotated[
        int, typer.Option(min=2, help="Held-out episodes per pair (standard errors need 2)")
    ] = 100,
    out: OutOpt = None,
    json_: Annotated[
        Path | None,
        typer.Option("--json", help="Also write the tables here (JSON; replaced if it exists)"),
    ] = None,
    set_: SetOpt = None,
) -> None:
    """Evaluate the trained population over the personality grid, on held-out maps.

    Per level: the success and collision tables over the (alpha left, alpha right) pairs, the
    collision rate by alpha with standard errors, and its trend in alpha.

    Example:

    [bold]pemn-datagen grid smoke --episodes 20 --json grid.json[/bold]
    """
    import json

    from .io import atomic_write_text
    from .pipeline.checks import grid_report

    s = _spec(spec, set_)
    out = _dataset_root(s, out)
    _user_file("--json", json_)
    report = {}
    for lv in _levels(s, level):
        try:
            with _progress(every=6) as progress:
                g = grid_report(out, s, lv, episodes,
                                on_progress=lambda d, n, t: progress("grid", d, n, t))  # fmt: skip
        except FileNotFoundError as err:
            _fail(str(err))
        alphas, rate, se = g["alphas"], g["collision_by_alpha"], g["collision_by_alpha_se"]
        n_ft = sum(1 for x in g["sources"] if not x.startswith("pemn-base"))
        n_pairs = len(g["sources"])
        typer.echo(f"level {lv}: {episodes} held-out episodes per pair; {n_ft} of {n_pairs} "
                   "pairs fine-tuned, the rest the conditioned base")  # fmt: skip
        for title in ("success", "collision"):
            typer.echo(f"{title:9} (rows alpha_left, columns alpha_right)")
            typer.echo("        " + " ".join(f"{a:5.1f}" for a in alphas))
            for a, row in zip(alphas, g[title], strict=True):
                typer.echo(f"  {a:4.1f}  " + " ".join(f"{x:5.2f}" for x in row))
        pairs = " ".join(f"{a:.1f}:{c:.3f}" for a, c in zip(alphas, rate, strict=True))
        typer.echo(f"collision of the pairs with each alpha (its row and column): {pairs}")
        errs = " ".join(f"{a:.1f}:{e:.3f}" for a, e in zip(alphas, se, strict=True))
        typer.echo(f"  standard error (episodes as the unit): {errs}")
        rises = sum(b > a for a, b in zip(rate, rate[1:], strict=False))
        cells = len(alphas) ** 2
        slope, slope_se = g["collision_slope"], g["collision_slope_se"]
        typer.echo(f"  trend: {slope:+.4f} +- {slope_se:.4f} per unit of the pair's mean alpha "
                   f"(least squares over the {cells} pairs, +- one standard error); {rises} of "
                   f"{len(rate) - 1} steps in alpha rise")  # fmt: skip
        report[str(lv)] = g
    if json_ is not None:
        json_.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(json_, json.dumps({"spec": s.name, "levels": report}, indent=1))
        typer.echo(f"wrote {json_}")


@app.command()
def build(
    spec: SpecArg,
    out: OutOpt = None,
    executor: ExecutorOpt = "local",
    workers: Annotated[
        int | None, typer.Option(min=1, help="Rollout worker processes / local Ray CPUs")
    ] = None,
    address: AddressOpt = None,
    jobs: JobsOpt = 2,
    overwrite: Annotated[
        bool,
        typer.Option(
            "--overwrite", help="Replace a dataset of another spec (removes only its own files)"
        ),
    ] = False,
    level: LevelOpt = None,
    set_: SetOpt = None,
    force_resources: ForceResourcesOpt = False,
) -> None:
    """The main job: train the population and write its dataset; resumes where it stopped.

    Trains the population, rolls it out over randomized maps into Parquet and MCAP shards,
    writes the manifest and renders the report. A rerun reuses every finished part. The
    memory the spec needs is estimated first and the build refused, with both figures,
    when this machine cannot hold it (--force-resources builds anyway).

    Example:

    [bold]pemn-datagen build smoke --jobs 2[/bold]
    """
    from rich.console import Console
    from rich.table import Table

    from .pipeline.build import BuildError, build, summary_rows

    s = _spec(spec, set_)
    levels = _levels(s, level) if level else None
    root = _dataset_root(s, out)
    with _progress() as progress:
        try:
            summary = build(s, root, executor, workers, overwrite, address, levels, progress,
                            jobs=jobs, force_resources=force_resources)  # fmt: skip
        except BuildError as err:
            _fail(f"error: {err}", 1)
    table = Table(title=f"{root} (spec {s.spec_hash()})")
    table.add_column("")
    table.add_column("", justify="right")
    for k, v in summary_rows(summary):
        table.add_row(k, v)
    Console().print(table)


@contextmanager
def _progress(every: int = 50) -> Iterator[Callable[[str, int, int, str], None]]:
    """``progress(stage, done, total, text)`` on stderr: a bar per stage on a terminal, else a
    line every ``every`` items, at each stage's end and for every population job."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    cols = (TextColumn("{task.description:<12}"), BarColumn(), MofNCompleteColumn(),
            TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(),
            TextColumn("{task.fields[note]}"))  # fmt: skip
    console = Console(stderr=True)
    with Progress(*cols, console=console, transient=False) as bar:
        tasks: dict[str, int] = {}

        def progress(stage: str, done: int, total: int, text: str) -> None:
            if stage not in tasks:
                tasks[stage] = bar.add_task(stage, total=total, note="")
            bar.update(tasks[stage], completed=done, total=total, note=text)
            if not console.is_terminal and (done == total or done % every == 0 or
                                            stage == "population"):  # fmt: skip
                console.print(f"{stage} {done}/{total} {text}")

        yield progress


@app.command()
def verify(root: Annotated[Path, typer.Argument(help="A dataset directory")]) -> None:
    """Re-check a dataset against its manifest: every file present, of its size and sha256.

    Exits 1 and lists each problem when one is found.

    Example:

    [bold]pemn-datagen verify datasets/smoke[/bold]
    """
    from .data.manifest import verify as verify_dataset

    notes: list[str] = []
    problems = verify_dataset(root, notes)
    for n in notes:
        typer.echo(f"note: {n}", err=True)
    if problems:
        for p in problems:
            typer.echo(p, err=True)
        _fail(f"{root}: {len(problems)} problem(s)", 1)
    typer.echo(f"{root}: ok")


@app.command()
def report(root: Annotated[Path, typer.Argument(help="A dataset directory")]) -> None:
    """Render the dataset's HTML report (report/index.html) from its tables.

    Example:

    [bold]pemn-datagen report datasets/smoke[/bold]
    """
    from .pipeline.report import render_report

    if not Layout(root).table("agents").is_dir():
        _fail(f"{root}: no agents tables; not a dataset directory (run build first)")
    with _progress(every=20) as progress:
        page = render_report(root, lambda d, n, what: progress("report", d, n, what))
    typer.echo(f"wrote {page}")


@app.command()
def show(
    root: Annotated[Path, typer.Argument(help="A dataset directory")],
    episode_id: Annotated[str | None, typer.Argument(help="The episode to show")] = None,
    scene: Annotated[
        str | None,
        typer.Option(
            metavar="SCENE_ID",
            help="Show this counterfactual scene instead of an episode: a panel per policy "
            "pair, all on one time slider",
        ),  # fmt: skip
    ] = None,
    policy: Annotated[
        list[str] | None,
        typer.Option(
            metavar="NAME",
            help="With --scene: the pairs of this policy (rule, pemn, mappo, ...; repeat "
            "for several; all: every pair). Default: pemn's pairs where the scene has "
            "them, else rule's",
        ),  # fmt: skip
    ] = None,
    max_panels: Annotated[
        int | None,
        typer.Option(
            min=1,
            help="With --scene: at most this many panels; a larger alpha grid is thinned to "
            "evenly spaced alphas, ends included (default 9: of alphas 0 to 1, the pairs of 0, "
            "the middle one and 1)",
        ),  # fmt: skip
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            help="HTML file to write, replaced if it exists (default: "
            "datasets/pages/EPISODE_ID.html or SCENE_ID.html, under the current directory)"
        ),  # fmt: skip
    ] = None,
    list_: Annotated[
        bool, typer.Option("--list", help="List the dataset's episode ids and outcomes")
    ] = False,
    list_scenes: Annotated[
        bool,
        typer.Option(
            "--list-scenes", help="List the dataset's counterfactual scenes and their pairs"
        ),
    ] = False,
) -> None:
    """Replay one episode, or one scene under several policy pairs, in the browser: a
    self-contained HTML page.

    The page shows the road, obstacles, both cars (policy and alpha), trails, a time slider,
    play/pause, the outcome and who yielded. With --scene it shows one counterfactual scene
    (a map and start state that every policy pair of the build drove) as small multiples: a
    panel per pair, titled with its policy, alphas, outcome and who gave way, all moved by
    one slider. It needs no network; open it, or send it. The report's own pages, one per
    level and outcome, are in DIR/report/episodes/, a scene per level in DIR/report/scenes/.

    Example:

    [bold]pemn-datagen show datasets/smoke L1-test-pemn-0.0-1.0-000001[/bold]

    [bold]pemn-datagen show datasets/quick --scene L1-test-s000003 --max-panels 36[/bold]
    """
    from .pipeline.report.scenes import DEFAULT_MAX_PANELS, SceneError, scene_index
    from .pipeline.report.viewer import (
        ViewerError,
        episode_index,
        write_episode_page,
        write_scene_page,
    )

    try:
        if list_:
            for r in episode_index(root).iter_rows(named=True):
                typer.echo(f"{r['episode_id']}  level {r['level']}  {r['split']}  "
                           f"left {r['outcome_left']}  right {r['outcome_right']}")  # fmt: skip
            return
        if list_scenes:
            scenes = scene_index(root)
            if scenes.is_empty():
                typer.echo(f"{root}: no counterfactual scenes (build with "
                           "generation.counterfactual.scenes > 0)", err=True)  # fmt: skip
            for r in scenes.iter_rows(named=True):
                typer.echo(f"{r['scene_id']}  level {r['level']}  {r['split']}  "
                           f"{r['pairs']} pairs")  # fmt: skip
            return
        if episode_id is not None and scene is not None:
            _fail(f"give an EPISODE_ID or --scene {scene}, not both")
        if scene is None and (policy or max_panels is not None):
            _fail("--policy and --max-panels choose a scene's panels: give --scene SCENE_ID")
        if episode_id is None and scene is None:
            _fail(f"give an EPISODE_ID or --scene SCENE_ID (list them with: pemn-datagen show "
                  f"{root} --list, or --list-scenes)")  # fmt: skip
        _user_file("--out", out)
        if scene is not None:
            path = write_scene_page(
                root, scene, out, policy or None, max_panels or DEFAULT_MAX_PANELS
            )
        else:
            path = write_episode_page(root, episode_id, out)
        typer.echo(f"wrote {path}")
    except (ViewerError, SceneError) as err:
        _fail(str(err))


@app.command()
def card(root: Annotated[Path, typer.Argument(help="A dataset directory")]) -> None:
    """(Re)write the dataset card, DIR/README.md.

    The card (purpose, generation, alpha, counts, schema, outcomes, limitations, license, how
    to load, citation) is made from the manifest and the tables; build writes it too.

    Example:

    [bold]pemn-datagen card datasets/smoke[/bold]
    """
    from .data.manifest import DatasetError
    from .pipeline.card import write_card

    try:
        typer.echo(f"wrote {write_card(root)}")
    except DatasetError as err:
        _fail(f"error: {err}", 1)


@app.command()
def mcap(
    root: Annotated[Path, typer.Argument(help="A dataset directory")],
    part: Annotated[
        str,
        typer.Argument(
            help="The shard: one of its files (steps/level-1/part-....parquet) or "
            "level-<L>/<name> (level-1/part-train-rule-0.0-0.0-000)"
        ),
    ],  # fmt: skip
    out: Annotated[
        Path | None,
        typer.Option("--out", help="The MCAP file to write (default: <name>.mcap here)"),
    ] = None,
) -> None:
    """Write the MCAP file of one shard that has none, for Foxglove.

    A build writes MCAP only for the splits of generation.mcap (default test). This rolls
    one shard of another split out again from the dataset's spec and population (the same
    episodes: its steps table is checked against the dataset's first) and writes its MCAP
    file outside the dataset, which stays as its manifest lists it. For every shard, build
    with --set generation.mcap=all.

    Example:

    [bold]pemn-datagen mcap datasets/quick level-1/part-train-rule-0.0-0.0-000[/bold]
    """
    from .pipeline.build import BuildError, shard_mcap, shard_stem

    target = _user_file("--out", out) or Path(f"{shard_stem(part)}.mcap")
    try:
        path, shard = shard_mcap(root, part, target)
    except BuildError as err:
        _fail(f"error: {err}", 1)
    typer.echo(f"wrote {path} ({shard.count} episodes of level {shard.level}, {shard.split})")


def _paired_table(effects: dict) -> None:
    """The paired effect of personality (``data.paired``) as a text table."""
    from .data.paired import TEXT_HEADERS, TEXT_LEGEND, text_rows

    rows = text_rows(effects)
    if not rows:
        typer.echo(
            "paired effect: no counterfactual scenes of a personality policy in this dataset"
        )
        return
    table = [list(TEXT_HEADERS), *rows]
    widths = [max(len(r[i]) for r in table) for i in range(len(TEXT_HEADERS))]
    typer.echo("")
    for r in table:
        typer.echo("  ".join(c.rjust(w) if i >= 2 else c.ljust(w)
                             for i, (c, w) in enumerate(zip(r, widths, strict=True))))  # fmt: skip
    typer.echo(TEXT_LEGEND)


@app.command()
def diversity(
    root: Annotated[Path, typer.Argument(help="A dataset directory")],
    json_out: Annotated[
        Path | None,
        typer.Option(
            "--json",
            help="Also write every number (histograms, confusion) to this "
            "file, replaced if it exists",
        ),  # fmt: skip
    ] = None,
    level: LevelOpt = None,
) -> None:
    """Measure the personalities' diversity: is alpha recoverable from driving?

    A classifier fitted on the train split's cars predicts each test car's alpha from its
    driving in one episode (accuracy against chance, mean absolute error); the per-alpha
    distributions of speed, acceleration, yaw rate, distances, time-to-collision and edge
    clearance are compared by Jensen-Shannon divergence, beside a noise floor. From the
    counterfactual scenes, the paired effect of changing one car's alpha with the scene held
    fixed, beside the same estimated from ordinary episodes. The report shows the same, with
    figures.

    Example:

    [bold]pemn-datagen diversity datasets/quick --json diversity.json[/bold]
    """
    import json

    from .data.diversity import diversity as measure
    from .io import atomic_write_text
    from .pipeline.report.diversity import summary_rows

    _user_file("--json", json_out)
    with _progress(every=20) as progress:
        report = measure(
            root, level, lambda d, n, name: progress("diversity", d, n, name), workers=None
        )
    rows = summary_rows(report)
    if not rows:
        _fail(f"{root}: no cars with a personality (policies pemn, rule) to measure")
    typer.echo(
        f"{'level':>5} {'policy':<6} {'cars tr/te':>11} {'alpha acc [95% CI]':>22} "
        f"{'chance':>6} {'MAE':>5} {'inter acc':>9} {'JSD ext':>7} {'JSD nbr':>7} {'floor':>6} "
        f"{'coll lo>hi':>11}"
    )
    for r in rows:
        typer.echo(
            f"{r['level']:>5} {r['policy']:<6} {r['cars_train']:>5}/{r['cars_test']:<5} "
            f"{r['accuracy']:>7.3f} [{r['accuracy_lo']:.3f}, {r['accuracy_hi']:.3f}] "
            f"{r['chance']:>6.3f} {r['mae_alpha']:>5.3f} {r['accuracy_interaction']:>9.3f} "
            f"{r['jsd_extremes']:>7.3f} "
            f"{r['jsd_neighbours']:>7.3f} {r['jsd_noise_floor']:>6.3f} "
            f"{r['collision_low']:>5.3f}>{r['collision_high']:.3f}"
        )
    typer.echo(
        "alpha acc: a test car's alpha told from its driving (chance: 1/number of alphas); "
        "MAE: mean absolute error in alpha; inter acc: the same accuracy from the interaction "
        "features alone (no speed, acceleration, jerk or time to finish); JSD ext / JSD nbr: "
        "Jensen-Shannon divergence (0-1) "
        "of the per-step styles between the lowest and the highest alpha / neighbouring "
        "alphas; floor: the same between two halves of one alpha's episodes (noise); "
        "coll lo>hi: collision rate of the lowest alpha > of the highest"
    )
    for lv, d in (report.get("learned_vs_rule") or {}).items():
        if "all" in d:
            a, i = d["all"], d["interaction"]
            typer.echo(
                f"level {lv}: a learned car told from a rule driver of the same alpha with "
                f"balanced accuracy {a['balanced_accuracy']:.3f} [{a['lo']:.3f}, {a['hi']:.3f}], "
                f"{i['balanced_accuracy']:.3f} [{i['lo']:.3f}, {i['hi']:.3f}] from interaction "
                "features alone (chance 0.5)"
            )
    _paired_table(report.get("paired") or {})
    if json_out is not None:
        atomic_write_text(json_out, json.dumps(report, indent=1, sort_keys=True) + "\n")
        typer.echo(f"wrote {json_out}")


@app.command()
def export(
    root: Annotated[Path, typer.Argument(help="A dataset directory")],
    format_: Annotated[str, typer.Option("--format", "-f", help="av2 or scenarionet")],
    out: Annotated[Path, typer.Option(help="The export's directory (new, or a resumed export)")],
    where: Annotated[
        list[str] | None,
        typer.Option(
            help="Keep episodes where KEY=VALUE, VALUE in YAML (repeatable): level, "
            "split, alpha, alpha_left, alpha_right, outcome, policy, episode_id, scene_id, "
            "counterfactual (true: only the counterfactual scenes' episodes, false: the others)"
        ),
    ] = None,
    history: Annotated[int | None, typer.Option(help="av2: observed steps [default 50]")] = None,
    future: Annotated[int | None, typer.Option(help="av2: steps to predict [default 60]")] = None,
    stride: Annotated[
        int | None, typer.Option(help="av2: steps between windows [default history+future]")
    ] = None,
) -> None:
    """Export episodes as Argoverse 2 motion forecasting or ScenarioNet scenarios.

    Streams the dataset shard by shard and resumes where it stopped (a rerun skips finished
    scenarios). Personality, policy and outcome go in the sidecar OUT/tracks.parquet;
    docs/export.md gives the mapping.

    Example:

    [bold]pemn-datagen export datasets/smoke -f av2 --out datasets/exports/l1 --where level=1[/bold]
    """
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )
    from rich.table import Table

    from .data.manifest import DatasetError
    from .export import ExportError, Window, export_dataset, parse_where

    cols = (TextColumn("episodes"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
            TimeRemainingColumn(), TextColumn("{task.fields[note]}"))  # fmt: skip
    console = Console(stderr=True)
    try:
        sizes = {"history": history, "future": future, "stride": stride}
        given = {k: v for k, v in sizes.items() if v is not None}
        window = Window(**given) if given else None
        keep = parse_where(where)
        bar = Progress(*cols, console=console)
        task = bar.add_task("export", total=None, note="")

        def progress(done: int, total: int, note: str) -> None:
            bar.start()  # on the first shard: a refused export shows no bar
            bar.update(task, completed=done, total=total, note=note)

        try:
            s = export_dataset(root, format_, out, keep, window=window, progress=progress)
        finally:
            if bar.live.is_started:
                bar.stop()
    except (ExportError, DatasetError) as err:
        _fail(f"error: {err}")
        raise  # unreachable
    if not s.episodes:
        typer.echo(f"note: no episode of {root} matches --where", err=True)
    table = Table(title=f"{s.out} ({s.format})")
    table.add_column("")
    table.add_column("", justify="right")
    rate = s.written / s.seconds if s.seconds > 0 else 0.0
    per = s.bytes_total / s.scenarios if s.scenarios else 0
    rows = [
        ("episodes kept", f"{s.episodes:,}"),
        ("scenarios", f"{s.scenarios:,}"),
        ("written", f"{s.written:,}"),
        ("skipped (done before)", f"{s.skipped:,}"),
        ("seconds", f"{s.seconds:.1f}"),
        ("written per second", f"{rate:,.0f}"),
        ("bytes written", f"{s.bytes_written:,}"),
        ("bytes in the export", f"{s.bytes_total:,}"),
        ("bytes per scenario", f"{per:,.0f}"),
    ]
    for k, v in rows:
        table.add_row(k, v)
    Console().print(table)


# ---------------------------------------------------------------------------- ego
ego_app = typer.Typer(
    cls=_Group,
    add_completion=False,
    no_args_is_help=True,
    help="""An ego policy against background traffic of diverse personalities (Table 1).

Train an ego car on a built dataset, then evaluate it (and the baselines) on held-out maps.

Example:

[bold]pemn-datagen ego train datasets/level1-6 --level 1[/bold]
[bold]pemn-datagen ego eval datasets/level1-6 --level 1[/bold]""",
)
app.add_typer(ego_app, name="ego")


def _table_out(default: str) -> typer.models.OptionInfo:
    """The ``--out`` of a command that writes a table: a CSV with its .md and .json."""
    return typer.Option(help="CSV to write (and .md, .json beside it), replaced if they "
                        f"exist; default {default}")  # fmt: skip


DatasetArg = Annotated[Path, typer.Argument(help="A dataset directory (pemn-datagen build)")]


def _ego_spec(root: Path, overrides: list[str] | None) -> Spec:
    """The dataset's spec (its manifest), with ``--set`` overrides applied."""
    from .config import apply_overrides, parse_spec
    from .ego import EgoError, population_spec

    try:
        pop = population_spec(root)
    except EgoError as err:
        _fail(f"error: {err}", 1)
        raise  # unreachable
    if not overrides:
        return pop
    source = str(root / "manifest.json")
    try:
        return parse_spec(apply_overrides(pop.model_dump(mode="json"), overrides, source), source)
    except SpecError as err:
        _fail(str(err))
        raise  # unreachable


def _mode(mode: str) -> str:
    from .ego import MODES

    if mode not in MODES:
        _fail(f"--mode: unknown mode {mode!r}; use {' or '.join(MODES)}")
    return mode


@ego_app.command("train")
def ego_train(
    dataset: DatasetArg,
    level: Annotated[int, typer.Option("--level", "-l", help="The level to train the ego on")],
    mode: Annotated[
        str, typer.Option(help="replay: recorded episodes; reactive: population policies")
    ] = "replay",
    budget: Annotated[
        int | None,
        typer.Option(min=1, help="Ego agent-steps (default: 4M, or a baseline's budget if larger)"),
    ] = None,
    seed: Annotated[int, typer.Option(min=0, help="Training seed (part of the job's key)")] = 0,
    max_logs: Annotated[
        int, typer.Option(min=1, help="Recorded episodes to replay at most (replay mode)")
    ] = 2048,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Retrain a finished ego job")
    ] = False,
    traffic: Annotated[
        str,
        typer.Option(
            help="What it trains against: grid (ours), a personality such as "
            "0.4, rule, or a baseline"
        ),
    ] = "grid",
    set_: SetOpt = None,
) -> None:
    """Train an ego policy with PPO against the dataset's background traffic.

    The ego sees no personality input. Writes DATASET/ego/level=L/ours-MODE-KEY/; a finished
    job is kept unless --overwrite.

    Example:

    [bold]pemn-datagen ego train datasets/level1-6 --level 3 --mode reactive[/bold]
    """
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from .ego import EgoError, default_budget, ego_dir, train_ego

    s = _ego_spec(dataset, set_)
    _levels(s, [level])
    _mode(mode)
    total = budget or default_budget(s)
    try:
        d = ego_dir(dataset, s, level, mode, budget, seed, max_logs, traffic)
    except EgoError as err:
        _fail(f"error: {err}", 1)
    if (d / "job.json").is_file() and not overwrite:
        typer.echo(f"{d}: finished already (pass --overwrite to retrain)")
        return
    cols = (TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed:,.0f}"),
            TimeElapsedColumn())  # fmt: skip
    t0 = time.perf_counter()
    with Progress(*cols) as progress:
        task = progress.add_task(f"ego level {level} ({mode})", total=total)

        def on_iter(st) -> None:
            progress.update(task, completed=min(st.agent_steps, total), description=(
                f"ego level {level} ({mode}): succ {st.rate('goal'):.2f} "
                f"coll {st.rate('collision'):.2f} {st.sps:,.0f} sps"))  # fmt: skip

        try:
            d = train_ego(dataset, s, level, mode, budget, seed, None, max_logs, overwrite,
                          on_iter, traffic)  # fmt: skip
        except EgoError as err:
            _fail(f"error: {err}", 1)
    typer.echo(f"wrote {d} ({time.perf_counter() - t0:.0f} s)")


@ego_app.command("eval")
def ego_eval(
    dataset: DatasetArg,
    level: Annotated[
        list[int] | None,
        typer.Option("--level", "-l", help="Level(s); default the paper's 1, 3, 6 in the spec"),
    ] = None,
    mode: Annotated[
        list[str] | None,
        typer.Option(
            help="Ego training mode(s): replay, reactive (default replay; both with --full)"
        ),
    ] = None,
    full: Annotated[
        bool,
        typer.Option(
            "--full",
            help="The full study: egos of both modes, replay and reactive (twice the egos)",
        ),
    ] = False,
    traffic: Annotated[
        list[str] | None,
        typer.Option(help="What egos train against (default: grid, 0.4, rule, each baseline)"),
    ] = None,
    train_seed: Annotated[
        list[int] | None, typer.Option(min=0, help="Training seeds (default 0 1 2)")
    ] = None,
    budget: Annotated[
        int | None,
        typer.Option(min=1, help="Agent-steps of every row (default: the baselines' budget)"),
    ] = None,
    episodes: Annotated[
        int, typer.Option(min=1, help="Held-out episodes per cell and training seed")
    ] = 100,
    max_logs: Annotated[
        int | None,
        typer.Option(
            min=1,
            help="Recorded episodes a replay ego replays (default: equal, the "
            "fewest any traffic has)",
        ),
    ] = None,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the held-out maps")] = 0,
    jobs: Annotated[int, typer.Option(min=1, help="Worker processes, one thread each")] = 2,
    held_out: Annotated[
        list[str] | None,
        typer.Option(
            help="Held-out partner groups (default: off-grid, mixed, rule-perturbed, "
            "erratic; other-seed also trains a population of another seed; none: Table 1's "
            "partners only)"
        ),
    ] = None,
    eval_set: Annotated[
        list[str] | None,
        typer.Option(
            "--eval-set",
            help="Override an evaluated level's scenario for the evaluation only, repeatable, "
            "as --set does (levels[i].road, .obstacles, .spawn, .horizon_steps, e.g. "
            "levels.0.obstacles.gap_m=[30,32]): the same trained egos on harder maps",
        ),
    ] = None,
    out: Annotated[Path | None, _table_out("DATASET/ego/table.csv")] = None,
    set_: SetOpt = None,
) -> None:
    """The paper's Table 1 at equal budgets, over training seeds, with the traffic ablation
    and the cross-play view on held-out partners.

    Trains what is missing (the self-play baselines of every seed, and an ego per mode,
    training traffic and seed: replay egos, trained on the recorded traffic, unless --mode
    or --full says; finished jobs are reused), then drives each, and each
    seed's warm start untrained (the control), against every personality and baseline
    traffic on held-out maps: success (Wilson interval of the
    pooled episodes, t interval over seeds), safety, efficiency. Then the cross-play view:
    every row against partners that no row trained against (the PeMN base off the grid,
    mixed personalities, perturbed and erratic rule drivers), with ours minus each row
    paired by seed (Holm-corrected p, probability of improvement, the seeds needed for a
    0.05 difference). Written as CSV, Markdown and JSON, and into the report when written
    to DATASET/ego/table.csv. --eval-set draws the evaluation's maps from changed levels
    (the egos are the same jobs); the table's evaluation column and title say so.

    Example:

    [bold]pemn-datagen ego eval datasets/level1-6 --level 1 --train-seed 0 --episodes 50[/bold]
    """
    from .ego import (
        DEFAULT_HELD_OUT,
        HELD_OUT,
        MODES,
        PAPER_LEVELS,
        SEEDS,
        EgoError,
        ego_study,
        evaluation_spec,
        table_markdown,
        write_table,
    )

    if full and mode:
        _fail("--full and --mode: --full trains both modes; give one or the other")
    s = _ego_spec(dataset, set_)
    groups = list(DEFAULT_HELD_OUT) if not held_out else [g for g in held_out if g != "none"]
    for g in groups:
        if g not in HELD_OUT:
            _fail(f"--held-out: unknown partner group {g!r}; use {', '.join(HELD_OUT)} or none")
    _user_file("--out", out, ".md", ".json")  # checked before the study, not after it
    # the default trains against the recorded traffic (the dataset's use); --full adds the
    # population driving reactively
    modes = [_mode(m) for m in mode] if mode else list(MODES) if full else ["replay"]
    if level:
        levels = _levels(s, level)
    else:
        known = [lv.level for lv in s.levels]
        levels = [lv for lv in PAPER_LEVELS if lv in known] or known
    try:
        evaluation_spec(s, eval_set or [], levels)
    except SpecError as err:
        _fail(str(err))
    console_err = sys.stderr

    def progress(text: str) -> None:
        print(f"ego eval: {text}", file=console_err, flush=True)

    try:
        rows, record = ego_study(dataset, s, levels, modes, traffic or None,
                                 train_seed or SEEDS, budget, episodes, max_logs, seed, jobs,
                                 progress, groups, eval_set or [])  # fmt: skip
    except EgoError as err:
        _fail(f"error: {err}", 1)
    csv_path = out or Layout(dataset).ego_table
    csv_path, md_path = write_table(rows, csv_path, record)
    typer.echo(table_markdown(rows, record))
    typer.echo(f"wrote {csv_path} and {md_path} ({len(rows)} rows, "
               f"{record['seconds']['total']:.0f} s)", err=True)  # fmt: skip
    if csv_path.resolve() == Layout(dataset).ego_table.resolve():
        from .pipeline.report import render_report

        typer.echo(f"wrote {render_report(dataset)} (with the Table 1 section)", err=True)


@app.command()
def predict(
    dataset: DatasetArg,
    level: LevelOpt = None,
    model: Annotated[
        list[str] | None,
        typer.Option(
            "--model",
            "-m",
            help="Models (repeatable): cv, cv-k, nn, mlp, mlp+alpha, mlp+infer, attn; default all",
        ),  # fmt: skip
    ] = None,
    seeds: Annotated[
        int, typer.Option(min=1, help="Training seeds of the networks (mlp*, attn): 0, 1, ...")
    ] = 1,
    policy: Annotated[
        str | None,
        typer.Option(help="Only the windows of cars of this policy (pemn, rule, ...); default all"),
    ] = None,
    train_policy: Annotated[
        str | None,
        typer.Option(
            help="Train on this policy's windows instead (cross-traffic); default --policy"
        ),
    ] = None,
    train_traffic: Annotated[
        list[str] | None,
        typer.Option(
            "--train-traffic",
            help="Training traffics (repeatable), each on the same number of windows: all "
            "(the whole grid, default), inner (both extreme alphas left out: the extremes' "
            "windows are unseen personalities), pair (one pair, (0.4, 0.4)); rule, pemn, "
            "baselines (that kind of driver only, whatever --policy says)",
        ),
    ] = None,
    test_policy: Annotated[
        list[str] | None,
        typer.Option(
            "--test-policy",
            help="Test sets (repeatable): all, rule, pemn, baselines or a policy kind; "
            "every model is scored on each (cross-traffic: --train-traffic pemn "
            "--train-traffic rule --test-policy pemn --test-policy rule); default --policy",
        ),
    ] = None,
    future: Annotated[int, typer.Option(min=1, help="Future steps to forecast: 30 (3 s), 60")] = 30,
    epochs: Annotated[int, typer.Option(min=1, help="MLP training epochs")] = 20,
    max_train: Annotated[
        int, typer.Option(min=1, help="Training windows at most (drawn)")
    ] = 50_000,
    max_test: Annotated[int, typer.Option(min=1, help="Test windows at most (drawn)")] = 20_000,
    threads: Annotated[
        int, typer.Option(min=1, help="torch threads while a network trains (2: two cores)")
    ] = 2,
    out: Annotated[Path | None, _table_out("DATASET/predict/table.csv")] = None,
    cache: Annotated[
        bool,
        typer.Option(
            "--cache/--no-cache",
            help="Keep each trained network in DATASET/predict/models, and the windows and "
            "scores in DATASET/predict/windows, and read them on a rerun",
        ),
    ] = True,
) -> None:
    """Motion forecasting on the dataset: train the reference forecasters, score them.

    Windows as Argoverse 2 motion forecasting has them: every car focal in turn, 2 s of
    history, 3 s of future (--future 60: 6 s), in its own frame, the other cars and the map
    as context; trained on the train split, scored on the held-out test maps: minADE,
    minFDE, miss rate (FDE > 2 m) and brier-minFDE at K = 1 and 6, each with a 95 % interval
    clustered by episode, overall and per slice (level, interacting or free, alpha). The
    paired rows "mlp+alpha - mlp" give the effect of the cars' personality as an input
    ("mlp+infer - mlp": of learning to infer it; "attn - mlp": of an attention trunk over
    the cars and map pieces in place of the MLP's) and the smallest effect the run could
    detect (mde); "mlp - mlp" rows, of the training traffic. With counterfactual scenes,
    each model is probed on them: does its forecast move with the other car's alpha as the
    driving does (slope 1: as far; 0: not at all)?

    Example:

    [bold]pemn-datagen predict datasets/quick --level 3 --seeds 3[/bold]
    """
    from .predict import PredictError, Task, benchmark, write_table
    from .predict.bench import table_markdown

    csv_path = _user_file("--out", out, ".md", ".json") or Layout(dataset).predict_table

    def progress(text: str) -> None:
        print(f"predict: {text}", file=sys.stderr, flush=True)

    try:
        rows, record = benchmark(dataset, model or list(_predict_models()),
                                 list(range(seeds)), level or None, policy,
                                 Task(future=future), max_train, max_test, epochs=epochs,
                                 progress=progress, train_policy=train_policy,
                                 traffics=train_traffic or ["all"],
                                 cache="default" if cache else None,
                                 tests=test_policy or (), threads=threads)  # fmt: skip
    except PredictError as err:
        _fail(f"error: {err}", 2)
    paths = write_table(rows, record, csv_path)
    typer.echo(table_markdown(rows))
    if record.get("alpha_inference"):
        from .predict.bench import ALPHA_TITLE, alpha_markdown

        typer.echo(ALPHA_TITLE + "\n\n" + alpha_markdown(record["alpha_inference"]))
    if record.get("probe"):
        from .predict.bench import PROBE_TITLE
        from .predict.probe import probe_markdown

        typer.echo(PROBE_TITLE + "\n\n" + probe_markdown(record["probe"]))
    typer.echo(f"wrote {', '.join(map(str, paths))}")


def _predict_models() -> tuple[str, ...]:
    from .predict import MODELS

    return tuple(MODELS)


def _named_errors() -> tuple[type[Exception], ...]:
    """Errors whose message names the file at fault: shown as one line (imported only when
    an exception reaches main, so that a plain command does not import torch)."""
    from .data.manifest import DatasetError
    from .rl.checkpoints import CheckpointError

    return DatasetError, CheckpointError


def main() -> None:
    # Set for the command's process (and the workers it starts) before any command imports
    # numba or torch (importing this module imports neither); a user's own values are kept.
    # numba's OpenMP workers spin while waiting by default; on a 2-core machine shared with
    # torch or another process that steals a whole core (small batches ran 3x slower).
    # Passive waiting must be chosen before the OpenMP runtime starts.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    # torch's own thread count is set where work starts (training.threads, build workers), but
    # the OpenMP runtime's start-up count still changes its float results: the level-6 ego
    # trained to two different checkpoints with OMP_NUM_THREADS=1 (as scripts/*.sh export) and
    # unset (Table 1 success 0.85 and 0.88). Default it, so a plain command gives the scripts'.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        app()
    except SystemExit:
        raise
    except _named_errors() as err:
        typer.echo(f"error: {err}", err=True)
        sys.exit(1)
    except OSError as err:  # disk full, permission denied, ...: one line naming the path
        where = f"{err.filename}: " if err.filename else ""
        typer.echo(f"error: {where}{err.strerror or err}", err=True)
        sys.exit(1)
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
