"""Pages that replay a dataset's driving in any browser, with nothing installed: the road,
its obstacles, the cars as oriented boxes labelled with their policy and alpha, their
trails, a time slider, play/pause, the time, the outcome and who yielded. An episode page
shows one episode; a scene page shows one counterfactual scene (one map and start state)
as driven by several policy pairs, a panel per pair, all on the one time slider.

A page is one self-contained HTML file (the template ``viewer.html`` beside this module,
with the episodes' data inline as JSON: no network, no external script or style). Its URL
fragment picks the moment shown, ``#t=<step>`` (``#t=<step>&play`` starts playing); the
page keeps the fragment up to date, so a link points at a moment.

``pemn-datagen show DIR EPISODE_ID`` writes an episode page (:func:`write_episode_page`),
``pemn-datagen show DIR --scene SCENE_ID`` a scene page (:func:`write_scene_page`); the
report writes one per level and outcome into ``report/episodes/`` and one scene per level
into ``report/scenes/`` (:func:`viewer_section`). Episodes are read from the dataset's
tables as the report reads them (only the needed columns, filtered to the episodes' rows).
"""

from __future__ import annotations

import difflib
import html
import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import polars as pl

from ...io import atomic_write_text
from ...sim.codes import OUTCOMES
from .figures import _fmt_alpha
from .scenes import (
    DEFAULT_MAX_PANELS,
    PanelChoice,
    choose_report_scene,
    choose_scene_pairs,
    scene_pairs,
)
from .tables import CAR_SIZE, MAP_COLUMNS, STEP_COLUMNS, _project, _scan

__all__ = [
    "PAGES_DIR",
    "ViewerError",
    "choose_viewer_episodes",
    "episode_index",
    "episode_page",
    "load_views",
    "scene_page",
    "viewer_section",
    "write_episode_page",
    "write_scene_page",
]

PAGES_DIR = "episodes"  # the report's viewer pages: report/episodes/<episode id>.html
SCENES_DIR = "scenes"  # the report's scene pages: report/scenes/<scene id>.html
PAGE_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*\.html$")
TEMPLATE = Path(__file__).with_name("viewer.html")
DEFAULT_DT_S = 0.1  # step length [s] when the episodes table has no dt column

VIEW_EPISODE_COLUMNS: dict[str, Any] = {
    "episode_id": pl.String,
    "level": pl.Int32,
    "split": pl.String,
    "map_seed": pl.Int64,
    "num_steps": pl.Int32,
    "dt": pl.Float64,
    "geometry": pl.String,
    "road_length_m": pl.Float64,
    "min_distance_m": pl.Float64,
    "min_ttc_s": pl.Float64,
    "time_to_pass_s": pl.Float64,
    "pass_step": pl.Int32,
    "first_collision_step": pl.Int32,
    "yielder": pl.Int32,
    "yield_step": pl.Int32,
    "yield_s": pl.Float64,
    "yield_x": pl.Float64,
    "yield_y": pl.Float64,
}
VIEW_AGENT_COLUMNS: dict[str, Any] = {
    "episode_id": pl.String,
    "agent_id": pl.Int32,
    "role": pl.String,
    "policy": pl.String,
    "alpha": pl.Float64,
    "outcome": pl.String,
    "outcome_step": pl.Int32,
    "present": pl.Boolean,
    "length": pl.Float64,
    "width": pl.Float64,
}
VIEW_STEP_COLUMNS: dict[str, Any] = {
    **STEP_COLUMNS,  # the report's: pose, speed, valid
    "collided": pl.Boolean,
    "offroad": pl.Boolean,
}


class ViewerError(Exception):
    """An episode that cannot be shown; the message names the dataset and the episode."""


# ----------------------------------------------------------------------------- reading


def episode_index(root: Path) -> pl.DataFrame:
    """Every episode of the dataset at ``root``: id, level, split and the first left and
    right car's outcome, ordered by level and id."""
    lf = _scan(Path(root), "episodes")
    if lf is None:
        raise ViewerError(f"{root}: no episodes table; not a dataset directory (run build first)")
    cols = {c: VIEW_EPISODE_COLUMNS.get(c, pl.String) for c in ("episode_id", "level", "split")}
    cols |= {"outcome_left": pl.String, "outcome_right": pl.String}
    return _project(lf, cols).sort("level", "episode_id").collect()


def _unknown(root: Path, episode_id: str, known: list[str]) -> ViewerError:
    close = difflib.get_close_matches(episode_id, known, n=1)
    hint = f"did you mean {close[0]!r}? " if close else ""
    return ViewerError(
        f"{root}: no episode {episode_id!r} in the dataset ({hint}list the ids with: "
        f"pemn-datagen show {root} --list)"
    )


def load_views(root: Path, episode_ids: Sequence[str]) -> dict[str, dict]:
    """What the viewer page draws, for each of ``episode_ids`` (see :func:`episode_page`):
    read from the dataset's episodes, agents, steps and maps tables, one scan of each.
    Raises :class:`ViewerError` for an id that is not in the dataset."""
    root = Path(root)
    ids = list(dict.fromkeys(str(i) for i in episode_ids))
    if not ids:
        return {}
    want = pl.col("episode_id").is_in(ids)
    ep_lf = _scan(root, "episodes")
    if ep_lf is None:
        raise ViewerError(f"{root}: no episodes table; not a dataset directory (run build first)")
    try:
        eps = _project(ep_lf.filter(want), VIEW_EPISODE_COLUMNS).collect()
        missing = [i for i in ids if i not in set(eps["episode_id"].to_list())]
        if missing:
            raise _unknown(root, missing[0], episode_index(root)["episode_id"].to_list())
        levels = pl.col("level").is_in(sorted(set(eps["level"].drop_nulls().to_list())))

        def rows(table: str, columns: dict[str, Any]) -> pl.DataFrame:
            lf = _scan(root, table)
            if lf is not None:  # the level partitions first: only those files are opened
                lf = lf.filter(levels & want) if "level" in lf.collect_schema() else lf.filter(want)
            return _project(lf, columns).collect()

        agents = rows("agents", VIEW_AGENT_COLUMNS)
        steps = rows("steps", VIEW_STEP_COLUMNS)
        maps = rows("maps", MAP_COLUMNS)
    except pl.exceptions.PolarsError as exc:
        raise ViewerError(f"{root}: cannot read the episodes' tables ({exc})") from exc
    by_ep = {r["episode_id"]: r for r in eps.iter_rows(named=True)}
    parts = {
        name: df.partition_by("episode_id", as_dict=True)
        for name, df in (("agents", agents), ("steps", steps), ("maps", maps))
    }

    def of(name: str, eid: str, columns: dict[str, Any]) -> pl.DataFrame:
        return parts[name].get((eid,), pl.DataFrame(schema=columns))

    return {
        eid: _view(
            by_ep[eid],
            of("agents", eid, VIEW_AGENT_COLUMNS),
            of("steps", eid, VIEW_STEP_COLUMNS),
            of("maps", eid, MAP_COLUMNS),
        )
        for eid in ids
    }


def _num(v: Any, digits: int) -> float | None:
    """A finite number rounded for the page, None for null or NaN."""
    if v is None or not math.isfinite(v):
        return None
    return round(float(v), digits)


def _points(xs: Sequence[float] | None, ys: Sequence[float] | None) -> list[list[float]]:
    if xs is None or ys is None:
        return []
    return [[round(float(x), 3), round(float(y), 3)] for x, y in zip(xs, ys, strict=True)]


def episode_outcome(outcomes: Sequence[str | None]) -> str | None:
    """One word for an episode: "goal" when every car with an outcome reached its goal, else
    the first of collision, offroad, deadlock, timeout that a car had (None: no outcomes)."""
    got = [o for o in outcomes if o]
    if not got:
        return None
    if all(o == "goal" for o in got):
        return "goal"
    return next(o for o in OUTCOMES if o != "goal" and o in got)


def _view(ep: dict, agents: pl.DataFrame, steps: pl.DataFrame, maps: pl.DataFrame) -> dict:
    """One episode as the page's data: ``cars`` with per-step arrays (null where the car is
    not on the road), ``road`` polylines and obstacle corners, and the episode's labels."""
    T = int(ep["num_steps"] or (steps["step"].max() or 0) + 1)
    dt = float(ep["dt"] or DEFAULT_DT_S)
    cars = []
    for a in agents.sort("agent_id").iter_rows(named=True):
        if a["present"] is False:
            continue
        s = steps.filter(pl.col("agent_id") == a["agent_id"]).sort("step")
        s = s.filter(pl.col("step").is_between(0, T - 1))
        arrays: dict[str, list] = {k: [None] * T for k in ("x", "y", "yaw", "speed")}
        crash_step = None
        for r in s.iter_rows(named=True):
            t = int(r["step"])
            if (r["collided"] or r["offroad"]) and crash_step is None:
                crash_step = t
            if not r["valid"]:
                continue
            for k, digits in (("x", 3), ("y", 3), ("yaw", 4), ("speed", 2)):
                arrays[k][t] = _num(r[k], digits)
        if crash_step is None and a["outcome"] in ("collision", "offroad"):
            crash_step = a["outcome_step"]  # tables without the collided/offroad columns
        alpha = a["alpha"] if a["alpha"] is not None else math.nan
        cars.append(
            {
                "id": int(a["agent_id"]),
                "role": a["role"] or "?",
                "policy": a["policy"] or "unknown",
                "alpha": _num(alpha, 4),
                "label": car_text(a["policy"] or "unknown", alpha),
                "outcome": a["outcome"],
                "outcome_step": a["outcome_step"],
                "crash_step": crash_step,
                "length": float(a["length"] or CAR_SIZE[0]),
                "width": float(a["width"] or CAR_SIZE[1]),
                **arrays,
            }
        )
    road: dict[str, list] = {"edges": [], "centerline": [], "obstacles": []}
    for r in maps.sort("kind", "feature_id").iter_rows(named=True):
        pts = _points(r["xs"], r["ys"])
        if r["kind"] == "road_edge":
            road["edges"].append(pts)
        elif r["kind"] == "centerline":
            road["centerline"] = pts
        elif r["kind"] == "obstacle":
            road["obstacles"].append(pts)
    # the page opens where the first car is on the road, not on an empty road at step 0
    first_step = min((t for c in cars for t, x in enumerate(c["x"]) if x is not None), default=0)
    labels = {k: ep[k] for k in ("pass_step", "first_collision_step", "yielder", "yield_step")}
    for k in ("min_distance_m", "min_ttc_s", "time_to_pass_s", "yield_s", "yield_x", "yield_y"):
        labels[k] = _num(ep[k], 3)
    if labels["yielder"] is not None and labels["yielder"] < 0:
        labels["yielder"] = None
    return {
        "episode_id": ep["episode_id"],
        "level": ep["level"],
        "split": ep["split"],
        # a string: JavaScript's numbers hold integers up to 2^53 only, seeds go to 2^63
        "map_seed": None if ep["map_seed"] is None else str(ep["map_seed"]),
        "geometry": ep["geometry"],
        "road_length_m": _num(ep["road_length_m"], 1),
        "num_steps": T,
        "first_step": first_step,
        "dt": dt,
        "outcome": episode_outcome([c["outcome"] for c in cars]),
        "labels": labels,
        "road": road,
        "cars": cars,
    }


def car_text(policy: str, alpha: float) -> str:
    """A car's policy and alpha as the page and the report write them (``pemn α=0.2``)."""
    return policy if alpha != alpha else f"{policy} α={_fmt_alpha(alpha)}"


# ----------------------------------------------------------------------------- pages


def _page(title: str, views: list[dict], scene: dict | None = None) -> str:
    """The template filled in: ``views`` (:func:`load_views`) drawn as one episode (one
    view, ``scene`` None) or as the panels of a scene page (``scene``: scene_id, columns,
    note)."""
    payload = {"scene": scene, "episodes": views}
    data = json.dumps(payload, ensure_ascii=False, separators=(",", ":"), allow_nan=False)
    data = data.replace("<", "\\u003c")  # no "</script>" inside the data block
    page = TEMPLATE.read_text(encoding="utf-8")
    return page.replace("{{TITLE}}", html.escape(title)).replace("{{VIEWS_JSON}}", data)


def episode_page(view: dict) -> str:
    """The self-contained HTML page of one episode's :func:`load_views` data."""
    title = f"Episode {view['episode_id']} (level {view['level']}, {view['split']})"
    return _page(title, [view])


def scene_page(
    root: Path,
    scene_id: str,
    policies: Sequence[str] | None = None,
    max_panels: int = DEFAULT_MAX_PANELS,
) -> str:
    """The self-contained HTML page of one counterfactual scene: a panel for each of the
    pairs :func:`~.scenes.choose_scene_pairs` picks (``policies``, ``max_panels``), each
    titled with its cars' policy and alpha, its outcome and who gave way."""
    return _scene_page(root, scene_id, policies, max_panels)[0]


def _scene_page(
    root: Path, scene_id: str, policies: Sequence[str] | None, max_panels: int
) -> tuple[str, PanelChoice]:
    pairs = scene_pairs(root, scene_id)
    choice = choose_scene_pairs(pairs, policies, max_panels)
    views = load_views(root, choice.episode_ids)
    first = pairs.row(0, named=True)
    title = f"Scene {scene_id} (level {first['level']}, {first['split']})"
    scene = {"scene_id": scene_id, "columns": choice.columns, "note": choice.note}
    return _page(title, [views[e] for e in choice.episode_ids], scene), choice


def default_page_name(episode_id: str) -> str:
    """``<episode id>.html``, with any character unsafe in a file name replaced by ``_``."""
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", episode_id).lstrip(".") or "episode"
    return f"{name}.html"


def _write_page(page: str, out: Path | None, default_name: str) -> Path:
    """``page`` written to ``out``, default ``datasets/pages/<default_name>`` under the
    current directory (beside the datasets that ``build`` writes there)."""
    path = Path(out) if out is not None else Path.cwd() / "datasets" / "pages" / default_name
    if path.is_dir():
        raise ViewerError(f"--out: {path} is a directory; give a file path")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, page, durable=False)
    return path


def write_episode_page(root: Path, episode_id: str, out: Path | None = None) -> Path:
    """Write the viewer page of one episode to ``out`` (default
    ``datasets/pages/<episode id>.html`` under the current directory); returns its path."""
    view = load_views(root, [episode_id])[episode_id]
    return _write_page(episode_page(view), out, default_page_name(episode_id))


def write_scene_page(
    root: Path,
    scene_id: str,
    out: Path | None = None,
    policies: Sequence[str] | None = None,
    max_panels: int = DEFAULT_MAX_PANELS,
) -> Path:
    """Write the page of one counterfactual scene (:func:`scene_page`) to ``out`` (default
    ``datasets/pages/<scene id>.html`` under the current directory); returns its path."""
    page = scene_page(root, scene_id, policies, max_panels)
    return _write_page(page, out, default_page_name(scene_id))


# ----------------------------------------------------------------------------- report


def choose_viewer_episodes(agents: pl.DataFrame) -> list[tuple[str, str]]:
    """(outcome, episode id) for each outcome some car of ``agents`` had, in the tables'
    outcome order. The episode is the first by id of those with a car of that outcome,
    preferring one whose own outcome (:func:`episode_outcome`) it is, then the test split.
    ``agents`` needs episode_id, split and outcome."""
    eps = (
        agents.filter(pl.col("outcome").is_not_null())
        .group_by("episode_id")
        .agg(pl.col("outcome"), (pl.col("split") != "test").fill_null(True).all().alias("other"))
        .sort("episode_id")
    )
    rows = [(r["episode_id"], r["other"], r["outcome"]) for r in eps.iter_rows(named=True)]
    overall = {eid: episode_outcome(outs) for eid, _, outs in rows}
    out = []
    for o in OUTCOMES:
        keys = [(overall[eid] != o, other, eid) for eid, other, outs in rows if o in outs]
        if keys:
            out.append((o, min(keys)[2]))
    return out


def viewer_section(root: Path, out: Path, agents: pl.DataFrame) -> tuple[str, list[str]]:
    """The "Watch an episode" and "Watch a scene" parts of a level's section: writes a viewer
    page into ``out/episodes/`` for each of :func:`choose_viewer_episodes` of the level's
    ``agents`` and one scene page (:func:`~.scenes.choose_report_scene`) into
    ``out/scenes/``; returns the HTML that links them and the pages' paths relative to
    ``out``. ``agents`` needs level, episode_id, split and outcome."""
    html_e, names_e = _watch_episodes(root, out, agents)
    levels = agents["level"].drop_nulls().unique().to_list() if "level" in agents.columns else []
    html_s, names_s = _watch_scene(root, out, levels[0]) if len(levels) == 1 else ("", [])
    return html_e + html_s, names_e + names_s


def _watch_episodes(root: Path, out: Path, agents: pl.DataFrame) -> tuple[str, list[str]]:
    chosen = [(o, e) for o, e in choose_viewer_episodes(agents) if PAGE_NAME.match(f"{e}.html")]
    if not chosen:
        return "", []
    views = load_views(root, sorted({e for _, e in chosen}))
    (out / PAGES_DIR).mkdir(parents=True, exist_ok=True)
    names, items = [], []
    for eid, view in views.items():
        name = f"{PAGES_DIR}/{eid}.html"
        atomic_write_text(out / name, episode_page(view), durable=False)
        names.append(name)
    for outcome, eid in chosen:
        cars = ", ".join(
            f"{c['role']} {c['label']}: {c['outcome'] or 'absent'}" for c in views[eid]["cars"]
        )
        items.append(
            f'<li><b>{html.escape(outcome)}</b>: <a href="{PAGES_DIR}/{html.escape(eid)}.html">'
            f"{html.escape(eid)}</a> ({html.escape(cars)})</li>"
        )
    return (
        "<h3>Watch an episode</h3><p>Pages that replay one episode in the browser (road, "
        "cars, trails, a time slider; no network needed), one for each outcome that occurs "
        "at this level: an episode with a car of that outcome, where possible one whose "
        "outcome it is (for goal: every car reached its goal; else the worst of its cars') "
        "and one of the test split, the first by id.</p>"
        f'<ul class="watch">{"".join(items)}</ul>',
        names,
    )


def _watch_scene(root: Path, out: Path, level: int) -> tuple[str, list[str]]:
    sid = choose_report_scene(root, level)
    if sid is None or not PAGE_NAME.match(f"{sid}.html"):
        return "", []
    name = f"{SCENES_DIR}/{sid}.html"
    page, choice = _scene_page(root, sid, None, DEFAULT_MAX_PANELS)
    (out / SCENES_DIR).mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / name, page, durable=False)
    return (
        "<h3>Watch a scene</h3><p>One map and start state driven by several policy pairs, a "
        "panel per pair on one time slider: the counterfactual scene of this level whose "
        f'pairs\' outcomes differ most, <a href="{html.escape(name)}">{html.escape(sid)}</a> '
        f"({html.escape(choice.note)}). Any scene, with other pairs: "
        "<code>pemn-datagen show DIR --scene SCENE_ID [--policy P] [--max-panels N]</code>.</p>",
        [name],
    )
