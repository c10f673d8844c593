"""Rendering ``report/index.html``: a section per level, the overall tables, Table 1."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path

import matplotlib
import polars as pl

matplotlib.use("Agg")
from matplotlib.figure import Figure  # noqa: E402

from ...data.schema import naming_unreadable  # noqa: E402
from ...layout import Layout  # noqa: E402
from .diversity import DIVERSITY_JSON, diversity_section  # noqa: E402
from .figures import (  # noqa: E402
    _fmt_alpha,
    _save,
    _tracks,
    _write_text,
    alpha_curve_figure,
    choose_examples,
    chosen_moment,
    example_figure,
    heatmap_figure,
)
from .html import CSS, _e, _img, _manifest_html, _outcome_html, _table, fmt_rate  # noqa: E402
from .predict import predict_section  # noqa: E402
from .table1 import _ego_section  # noqa: E402
from .tables import (  # noqa: E402
    EPISODE_COLUMNS,
    MAP_COLUMNS,
    OUTCOMES,
    SIZE_COLUMNS,
    STEP_COLUMNS,
    TAIL_STEPS,
    _agent_columns,
    _part_files,
    _project,
    _scan,
    level_table,
    outcome_table,
    pair_agents,
    pair_grid,
)
from .viewer import viewer_section  # noqa: E402

# ----------------------------------------------------------------------------- main


def _level_section(
    root: Path,
    out: Path,
    level: int,
    agents: pl.DataFrame,
    episodes: pl.DataFrame,
    pa: pl.DataFrame,
    size_cols: tuple[str, str] | None,
    written: set[str],
) -> str:
    """HTML of one level; writes its figures into ``out``."""
    la = agents.filter(pl.col("level") == level)
    le = episodes.filter(pl.col("level") == level)
    lp = pa.filter(pl.col("level") == level)
    parts = [f'<section id="level-{level}"><h2>Level {level}</h2>']
    n_pair_eps = lp["episode_id"].n_unique()
    who = "rule-driver" if lp.height and lp["policy"][0] == "rule" else "PeMN"
    parts.append(
        f'<p class="lead">{le.height} episodes, '
        f"{la.filter(pl.col('outcome').is_not_null()).height} agents with an outcome, "
        f"{n_pair_eps} {who}-personality episodes ({lp.height} agents).</p>"
    )

    def fig(name: str, figure: Figure) -> str:
        _save(figure, out / name)
        written.add(name)
        return name

    if lp.height:
        parts.append('<h3>Outcomes over the personality grid</h3><div class="row">')
        for outcome, cmap, word in (
            ("goal", "RdYlGn", "success"),
            ("collision", "RdYlGn_r", "collision"),
        ):
            grid = pair_grid(lp, outcome)
            name = fig(
                f"level{level}_{word}_heatmap.png",
                heatmap_figure(grid, f"Level {level}: {word} rate", cmap, f"{word} rate"),
            )
            parts.append(
                _img(
                    name,
                    f"Level {level} heatmap of the agent {word} rate over the personality pairs, "
                    f"rows alpha of the left car, columns alpha of the right car",
                    f"Agent-level {word} rate (outcome “{outcome}”) of the {who}-personality "
                    "episodes per (α left, α right) pair; n = agents in the cell.",
                    out,
                )
            )
        parts.append("</div><h3>Collision rate against α</h3>")
        name = fig(f"level{level}_collision_vs_alpha.png", alpha_curve_figure(lp, level))
        parts.append(
            _img(
                name,
                f"Level {level} collision rate of the agents against their own alpha and "
                "against the mean alpha of the pair, with 95% Wilson intervals",
                "Left: each agent's collision rate against its own α; right: against the "
                "pair's mean α. Bars and band: 95% Wilson intervals; n = agents.",
                out,
            )
        )
    else:
        parts.append(
            '<p class="note">No PeMN-personality pairs at this level (no episode where both '
            "cars are PeMN agents with a personality): the grid and α figures are omitted.</p>"
        )

    examples = choose_examples(lp, le)
    steps_lf, maps_lf = _scan(root, "steps"), _scan(root, "maps")
    if examples and steps_lf is not None:
        ids = [ex.episode_id for ex in examples]
        steps = _project(
            steps_lf.filter((pl.col("level") == level) & pl.col("episode_id").is_in(ids)),
            STEP_COLUMNS,
        ).collect()
        maps = (
            _project(
                maps_lf.filter((pl.col("level") == level) & pl.col("episode_id").is_in(ids)),
                MAP_COLUMNS,
            ).collect()
            if maps_lf is not None
            else pl.DataFrame(schema=MAP_COLUMNS)
        )
        parts.append("<h3>Example trajectories</h3>")
        for ex in examples:
            ep_agents = la.filter(pl.col("episode_id") == ex.episode_id)
            tracks = _tracks(
                steps.filter(pl.col("episode_id") == ex.episode_id), ep_agents, size_cols
            )
            if not any(len(t.step) for t in tracks):
                parts.append(f'<p class="note">Episode {_e(ex.episode_id)}: no valid steps.</p>')
                continue
            t_star, why = chosen_moment(tracks)
            pair = f"(α left {_fmt_alpha(ex.alpha_left)}, α right {_fmt_alpha(ex.alpha_right)})"
            what = f"{ex.label} pair {pair}" if ex.label != "example" else "example"
            title = f"Level {level} · {what} · episode {ex.episode_id}"
            sub = (
                f"Zoom at step {t_star} ({why}): path over the last {TAIL_STEPS} steps "
                "(fading with age), car boxes at that step"
            )
            features = maps.filter(pl.col("episode_id") == ex.episode_id)
            name = fig(
                f"level{level}_example_{ex.label}.png",
                example_figure(features, tracks, t_star, title, sub),
            )
            er = le.filter(pl.col("episode_id") == ex.episode_id)
            extra = ""
            if er.height:
                r = er.row(0, named=True)
                md, tp = r["min_distance_m"], r["time_to_pass_s"]
                extra = (
                    f"; minimum distance {'–' if md is None else f'{md:.2f} m'}, "
                    f"time to pass {'–' if tp is None else f'{tp:.1f} s'}"
                )
            outcomes = ", ".join(f"{t.role}: {t.outcome or 'absent'}" for t in tracks)
            parts.append(
                _img(
                    name,
                    f"Level {level} trajectories, {what}, episode "
                    f"{ex.episode_id}, road edges, obstacles and the two cars at step {t_star}",
                    f"{_e(what[0].upper() + what[1:])}, episode "
                    f"<code>{_e(ex.episode_id)}</code>. Outcomes: {_e(outcomes)}{_e(extra)}. "
                    f"Shown at step {t_star} ({_e(why)}); the dotted box on the whole-road "
                    "view marks the zoom.",
                    out,
                )
            )
    watch, pages = viewer_section(root, out, la)  # a replay page per outcome
    parts.append(watch)
    written.update(pages)
    parts.append("<h3>Outcome rates by policy and split</h3>")
    parts.append(
        _outcome_html(
            outcome_table(la),
            f"outcomes-level-{level}",
            f"Level {level}: agent-level outcome rates (agents with an outcome).",
        )
    )
    parts.append("</section>")
    return "\n".join(parts)


Progress = Callable[[int, int, str], None]  # (done, total, what)


def _diversity(root: Path, out: Path, on_progress: Progress | None = None) -> dict:
    """The dataset's diversity measurement (none without a manifest: it lists the files):
    ``out``'s ``diversity.json`` while its ``data_key`` matches the data, else measured."""
    from ...data.diversity import data_key, diversity
    from ...data.manifest import DatasetError

    try:
        key = data_key(root)
    except DatasetError:
        return {}
    try:
        kept = json.loads((out / DIVERSITY_JSON).read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        kept = None
    if isinstance(kept, dict) and kept.get("data_key") == key:
        return kept
    step = on_progress and (lambda d, n, name: on_progress(d, n, f"diversity: {name}"))
    return diversity(root, on_progress=step, workers=None)  # two processes on a large dataset


def render_report(root: Path, on_progress: Progress | None = None) -> Path:
    """Write ``root/report/index.html`` and its PNG figures; returns the HTML path.
    ``on_progress(done, total, what)`` after each level's section, then as the diversity
    measurement reads the steps files. A table file that cannot be read is
    :class:`DatasetError` naming it."""
    root = Path(root)
    tables = ("steps", "agents", "episodes", "maps")
    with naming_unreadable(lambda: sorted(f for t in tables for f in _part_files(root, t))):
        return _render_report(root, on_progress)


def _render_report(root: Path, on_progress: Progress | None) -> Path:
    out = Layout(root).report
    out.mkdir(parents=True, exist_ok=True)
    agents_lf = _scan(root, "agents")
    cols = _agent_columns(agents_lf)
    size_cols = next(((lc, wc) for lc, wc in SIZE_COLUMNS if lc in cols), None)
    agents = _project(agents_lf, cols).collect()
    episodes = _project(_scan(root, "episodes"), EPISODE_COLUMNS).collect()
    pa = pair_agents(agents, episodes)
    if pa.is_empty():  # a dataset of rule drivers only: their personality grid instead
        pa = pair_agents(agents, episodes, "rule")
    levels = sorted(
        set(agents["level"].drop_nulls().to_list()) | set(episodes["level"].drop_nulls().to_list())
    )
    written: set[str] = set()

    lt = level_table(agents, episodes)
    overall_rows = [
        [
            (r["level"], False),
            (str(r["episodes"]), True),
            (str(r["agents"]), True),
            (str(r["pair_episodes"]), True),
        ]
        + [(fmt_rate(r[o]), True) for o in OUTCOMES]
        + [
            (fmt_rate(r["episode_collision"]), True),
            (
                "–"
                if r["median_min_distance_m"] != r["median_min_distance_m"]
                else f"{r['median_min_distance_m']:.2f}",
                True,
            ),
        ]
        for r in lt
    ]
    overall = _table(
        [
            "level",
            "episodes",
            "agents",
            "PeMN-pair episodes",
            *OUTCOMES,
            "episodes with a collision",
            "median min distance [m]",
        ],
        overall_rows,
        "overall-levels",
        "Agent-level outcome rates per level (agents with an outcome), and the last row over "
        "all levels.",
    )
    by_policy = _outcome_html(
        outcome_table(agents),
        "outcomes-all",
        "All levels: agent-level outcome rates by policy kind and split.",
    )
    sections = []
    for i, lv in enumerate(levels, 1):
        sections.append(_level_section(root, out, lv, agents, episodes, pa, size_cols, written))
        if on_progress:
            on_progress(i, len(levels), f"level {lv}: tables, figures, episode pages")
    ego = _ego_section(root, out, written)
    spread = diversity_section(out, _diversity(root, out, on_progress), written)
    nav = " ".join(f'<a href="#level-{lv}">Level {lv}</a>' for lv in levels)
    nav += ' <a href="#diversity">Diversity</a>'
    if ego:
        nav += ' <a href="#ego">Table 1</a>'
    forecast = predict_section(root, out, written)
    if forecast:
        nav += ' <a href="#predict">Prediction</a>'
    body = [
        f"<h1>Dataset report: {_e(root.resolve().name)}</h1>",
        '<p class="lead">Two cars meet on a narrow road with obstacles; α is each car\'s '
        "personality (1 selfish, 0 cooperative). Rates are over agents unless stated.</p>",
        _manifest_html(root),
        f'<nav><a href="#overall">Overall</a> {nav}</nav>',
        '<section id="overall"><h2>Overall</h2>',
        overall if lt else '<p class="note">No episodes.</p>',
        by_policy,
        "</section>",
        *sections,
        spread,
        ego,
        forecast,
    ]
    page = (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>Report: {_e(root.resolve().name)}</title><style>{CSS}</style></head>\n"
        "<body>\n" + "\n".join(p for p in body if p) + "\n</body></html>\n"
    )
    for stale in report_files(out):  # what the last render wrote and this one did not
        rel = stale.relative_to(out).as_posix()
        if rel not in written and rel not in ("index.html", RECORD):
            stale.unlink()
    index = out / "index.html"
    _write_text(index, page)
    record = {"files": sorted(written | {"index.html"})}
    _write_text(out / RECORD, json.dumps(record, indent=1) + "\n")
    return index


RECORD = "files.json"  # the report's record of the files it wrote, its own among them


def report_files(out: Path) -> list[Path]:
    """The files of a report directory that the report wrote, as its record (``RECORD``)
    lists them, and the record itself; anything else there is not the report's (a user's
    own figure or page beside them, whatever its name)."""
    from ...data.manifest import safe_relpath

    try:
        listed = json.loads((out / RECORD).read_text(encoding="utf-8"))["files"]
    except (OSError, ValueError, KeyError, TypeError):
        return []
    if not isinstance(listed, list):
        return []
    files = {out / rel for rel in listed if safe_relpath(rel) is not None}
    return sorted(p for p in files | {out / RECORD} if p.is_file())


def report_main(root: str | Path) -> int:
    """CLI entry: render the report of a dataset directory; returns an exit status."""
    root = Path(root)
    at = Layout(root)
    if not at.table("agents").is_dir() and not at.table("episodes").is_dir():
        print(f"{root}: no agents or episodes tables; not a dataset directory", file=sys.stderr)
        return 2
    print(f"wrote {render_report(root)}")
    return 0
