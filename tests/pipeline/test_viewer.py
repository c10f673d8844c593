"""The viewer. Episode pages: the report links one page per level and outcome, a page is
self-contained and plays in headless Chromium (the cars move between two moments, the
console stays clean), ``pemn-datagen show`` writes one and names an unknown id, and the
report's pages are its own files (re-rendering and ``--overwrite`` remove them, nothing
else). Scene pages (a counterfactual scene as small multiples, a panel per policy pair on
one time slider): the report links one per level, the page draws every panel and one slider
(or the ``#t=`` fragment, or play) moves them all, ``pemn-datagen show --scene`` writes one,
thins a large alpha grid and names bad input in one line."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from PIL import Image
from typer.testing import CliRunner

from pemn_datagen.cli import app
from pemn_datagen.data.manifest import read_manifest
from pemn_datagen.pipeline.outdir import own_files, remove_dataset
from pemn_datagen.pipeline.report import render_report, report_files
from pemn_datagen.pipeline.report.scenes import choose_scene_pairs
from pemn_datagen.pipeline.report.viewer import choose_viewer_episodes

ROOT = Path(__file__).resolve().parents[2]
OUTCOMES = ("goal", "collision", "offroad", "deadlock", "timeout")


def _table(root: Path, name: str, *columns: str) -> pl.DataFrame:
    """Columns of one table, from the files the manifest lists."""
    files = [e["path"] for e in read_manifest(root)["files"] if e["path"].startswith(f"{name}/")]
    return pl.concat([pl.read_parquet(root / f, columns=list(columns)) for f in files])


def _agents(root: Path) -> pl.DataFrame:
    """episode_id, split, outcome of every agent, and the level of its episode."""
    levels = _table(root, "episodes", "episode_id", "level")
    agents = _table(root, "agents", "episode_id", "split", "outcome")
    return agents.join(levels, on="episode_id", how="left")


def page_data(page: Path) -> dict:
    """The data inline in a viewer page: ``scene`` (None on an episode page) and
    ``episodes``, each episode's view."""
    m = re.search(r'<script type="application/json" id="views">(.*?)</script>', page.read_text())
    assert m, page
    return json.loads(m.group(1))


def _data(page: Path) -> dict:
    """The episode data inline in an episode page."""
    data = page_data(page)
    assert data["scene"] is None and len(data["episodes"]) == 1, page
    return data["episodes"][0]


class _Root(HTMLParser):
    """The attributes of the <html> element."""

    attrs: dict[str, str | None] = {}

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        if tag == "html":
            self.attrs = dict(attrs)


def _dom(flags: list[str], url: str, *extra: str) -> dict[str, str | None]:
    dom = subprocess.run(
        [*flags, *extra, "--dump-dom", url], check=True, capture_output=True, text=True,
        timeout=90,
    ).stdout  # fmt: skip
    p = _Root()
    p.feed(dom)
    return p.attrs


def test_report_links_one_page_per_level_and_outcome(built: Path) -> None:
    out = built / "report"
    found = re.findall(
        r'<li><b>(\w+)</b>: <a href="episodes/([^"]+)\.html">', (out / "index.html").read_text()
    )
    agents = _agents(built).filter(pl.col("outcome").is_not_null())
    episodes = agents.group_by("episode_id").agg("level", "split", "outcome")
    want = []
    for level in sorted(set(agents["level"].to_list())):
        for o in OUTCOMES:
            keys = []
            for r in episodes.filter(pl.col("level").list.first() == level).iter_rows(named=True):
                outs = set(r["outcome"])
                if o not in outs:
                    continue
                worst = "goal" if outs == {"goal"} else next(x for x in OUTCOMES[1:] if x in outs)
                keys.append((worst != o, "test" not in r["split"], r["episode_id"]))
            if keys:
                want.append((o, min(keys)[2]))
    assert sorted(found) == sorted(want)
    assert len(want) >= len(set(agents["level"].to_list())) >= 2  # a page for every level
    pages = sorted((out / "episodes").iterdir())
    assert [p.name for p in pages] == sorted({f"{e}.html" for _, e in want})
    assert set(pages) <= set(report_files(out))
    for p in pages:
        data = _data(p)
        assert data["episode_id"] == p.stem
        assert {c["role"] for c in data["cars"]} == {"left", "right"}


def test_choice_prefers_an_episode_of_that_outcome_then_the_test_split() -> None:
    rows = [  # episode, split, outcomes of its cars
        ("A", "train", ["goal", "goal"]),
        ("B", "test", ["goal", "collision"]),
        ("C", "test", ["goal", "goal"]),
        ("D", "train", ["offroad", "offroad"]),
        ("E", "test", ["timeout", "deadlock"]),
        ("F", "train", ["timeout", "timeout"]),
        ("G", "val", ["timeout", None]),
    ]
    agents = pl.DataFrame(
        [{"episode_id": e, "split": sp, "outcome": o} for e, sp, outs in rows for o in outs]
    )
    assert choose_viewer_episodes(agents) == [
        ("goal", "C"), ("collision", "B"), ("offroad", "D"), ("deadlock", "E"), ("timeout", "F"),
    ]  # fmt: skip
    assert choose_viewer_episodes(agents.filter(pl.col("episode_id") == "G")) == [("timeout", "G")]


def test_page_is_self_contained(built: Path) -> None:
    page = sorted((built / "report" / "episodes").iterdir())[0]
    text = page.read_text(encoding="utf-8")
    assert not re.search(r"https?://|<link\b|\bsrc=|url\(|@import", text), "an external resource"
    data = _data(page)
    car = data["cars"][0]
    assert len(car["x"]) == len(car["yaw"]) == data["num_steps"]
    assert data["road"]["edges"] and data["road"]["obstacles"]
    assert all(c["label"].startswith(c["policy"]) for c in data["cars"])


def _moments(data: dict) -> tuple[int, int, int]:
    """Two steps at which one car is on the road at different places, and that car."""
    for i, c in enumerate(data["cars"]):
        on = [t for t, x in enumerate(c["x"]) if x is not None]
        if len(on) >= 10:
            t0, t1 = on[len(on) // 4], on[(3 * len(on)) // 4]
            if (c["x"][t0], c["y"][t0]) != (c["x"][t1], c["y"][t1]):
                return t0, t1, i
    pytest.fail("no car moves in the episode")


def test_page_plays_in_chromium(built: Path, tmp_path: Path, chromium: list[str]) -> None:
    page = sorted((built / "report" / "episodes").iterdir())[0]
    data = _data(page)
    t0, t1, car = _moments(data)
    flags = chromium

    seen = []
    for t in (t0, t1):
        attrs = _dom(flags, f"{page.as_uri()}#t={t}")
        assert attrs.get("data-ready") == "1", attrs
        assert json.loads(attrs["data-errors"] or "null") == [], attrs["data-errors"]
        assert attrs["data-step"] == str(t)
        cars = json.loads(attrs["data-cars"] or "null")
        c = data["cars"][car]
        assert cars[car] == [c["x"][t], c["y"][t], c["yaw"][t]]
        seen.append(cars[car])
    assert seen[0][:2] != seen[1][:2]  # the car moved between the two moments

    # playing: from step 0, 1.5 s of (virtual) time later the page has moved on
    attrs = _dom(flags, f"{page.as_uri()}#t=0&play", "--virtual-time-budget=1500")
    assert json.loads(attrs["data-errors"] or "null") == []
    assert 5 <= int(attrs["data-step"] or 0) < data["num_steps"]

    # and the drawing changes with the moment
    shots = []
    for t in (t0, t1):
        shot = tmp_path / f"step{t}.png"
        subprocess.run(
            [*flags, f"--screenshot={shot}", "--window-size=1200,900", f"{page.as_uri()}#t={t}"],
            check=True, capture_output=True, timeout=90,
        )  # fmt: skip
        with Image.open(shot) as img:
            shots.append(np.asarray(img.convert("L"), dtype=np.float64))
    assert shots[0].std() > 10 and shots[1].std() > 10
    assert (np.abs(shots[0] - shots[1]) > 30).sum() > 200, "the picture did not change"


def test_page_opens_on_the_first_car_and_keeps_every_digit_of_the_seed(
    built: Path, chromium: list[str]
) -> None:
    """A page without ``#t=`` opens at the first step a car is on the road, and shows the
    map seed as the episodes table holds it (seeds pass 2^53, where JavaScript's numbers
    round)."""
    page = sorted((built / "report" / "episodes").iterdir())[0]
    data = _data(page)
    on = [t for c in data["cars"] for t, x in enumerate(c["x"]) if x is not None]
    assert data["first_step"] == min(on)
    seeds = _table(built, "episodes", "episode_id", "map_seed")
    seed = seeds.filter(pl.col("episode_id") == data["episode_id"])["map_seed"].item()
    assert seed > 2**53 and data["map_seed"] == str(seed)
    dom = subprocess.run([*chromium, "--dump-dom", page.as_uri()], check=True,
                         capture_output=True, text=True, timeout=90).stdout  # fmt: skip
    p = _Root()
    p.feed(dom)
    assert p.attrs["data-step"] == str(data["first_step"])
    lead = re.search(r'id="lead"[^>]*>([^<]*)<', dom)
    assert lead and f"map seed {seed} " in lead.group(1), lead


def test_show_writes_a_page(built: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    eid = sorted(_agents(built)["episode_id"].unique().to_list())[-1]
    out = tmp_path / "pages" / "one.html"
    r = CliRunner().invoke(app, ["show", str(built), eid, "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert str(out) in r.stdout and _data(out)["episode_id"] == eid
    monkeypatch.chdir(tmp_path)  # the default: datasets/pages/EPISODE_ID.html, not the cwd
    r = CliRunner().invoke(app, ["show", str(built), eid])
    assert r.exit_code == 0, r.output
    assert _data(tmp_path / "datasets" / "pages" / f"{eid}.html")["episode_id"] == eid
    assert not list(tmp_path.glob("*.html"))
    r = CliRunner().invoke(app, ["show", str(built), "--list"])
    assert r.exit_code == 0 and eid in r.stdout.split()


def test_show_names_an_unknown_episode(built: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "pemn_datagen.cli", "show", str(built), "L1-no-such-episode"],
        capture_output=True, text=True, cwd=ROOT, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "'L1-no-such-episode'" in lines[0] and str(built) in lines[0]
    assert "--list" in lines[0]


def test_pages_are_the_reports_own(built: Path, tmp_path: Path) -> None:
    root = tmp_path / "ds"
    shutil.copytree(built, root, ignore=shutil.ignore_patterns("population"))
    pages = root / "report" / "episodes"
    linked = sorted(pages.iterdir())
    # a page an earlier render wrote (its record lists it) and this one no longer links
    stale = pages / "L9-test-gone-000000.html"
    stale.write_text("an old page")
    record = root / "report" / "files.json"
    listed = json.loads(record.read_text())["files"]
    record.write_text(json.dumps({"files": [*listed, "episodes/L9-test-gone-000000.html"]}))
    # the user's own files, named as the report names its figures and pages
    mine = [pages / "notes.txt", root / "report" / "mine.html", pages / "L1-myepisode.html",
            root / "report" / "level1_myplot.png"]  # fmt: skip
    for p in mine:
        p.write_text("the user's")
    render_report(root)  # a page the report no longer links goes; the user's files stay
    assert not stale.exists()
    assert sorted(pages.iterdir()) == sorted([*linked, mine[0], mine[2]])
    owned = set(own_files(root))
    assert set(linked) <= owned and not set(mine) & owned
    remove_dataset(root)  # what --overwrite does
    assert all(not p.exists() for p in linked)
    assert all(p.read_text() == "the user's" for p in mine)


# ----------------------------------------------------------------------------- scenes


def _scene_pages(root: Path) -> dict[str, Path]:
    """The report's scene pages, by the scene id its index links."""
    index = (root / "report" / "index.html").read_text()
    ids = re.findall(r'<a href="scenes/([^"]+)\.html">', index)
    return {sid: root / "report" / "scenes" / f"{sid}.html" for sid in ids}


def _scene_ids(root: Path) -> pl.DataFrame:
    eps = pl.read_parquet(
        root / "episodes" / "**" / "*.parquet", columns=["episode_id", "level", "scene_id"]
    )
    return eps.filter(pl.col("scene_id").is_not_null())


def test_report_links_one_scene_page_per_level(rule_only: Path) -> None:
    scenes = _scene_ids(rule_only)
    pages = _scene_pages(rule_only)
    assert sorted(pages) == sorted(scenes["scene_id"].unique())  # smoke: one scene a level
    assert len(pages) == scenes["level"].n_unique() == 2
    assert set(pages.values()) <= set(report_files(rule_only / "report"))
    for sid, page in pages.items():
        data = page_data(page)
        assert data["scene"]["scene_id"] == sid and data["scene"]["columns"] == 2
        views = data["episodes"]
        want = scenes.filter(pl.col("scene_id") == sid)["episode_id"].sort().to_list()
        assert sorted(v["episode_id"] for v in views) == want and len(want) == 4  # 2 x 2 rule
        assert len({v["map_seed"] for v in views}) == 1  # one map, every pair
        alphas = [tuple(c["alpha"] for c in v["cars"]) for v in views]
        assert alphas == [(0.0, 0.0), (0.0, 1.0), (1.0, 0.0), (1.0, 1.0)]  # rows: left alpha
        assert not re.search(r"https?://|<link\b|\bsrc=|url\(|@import", page.read_text())


# run in the page after it has loaded: how much each canvas has drawn, then the slider moved
# to T1 as a user moves it (an input event), and the same again
PROBE = """<script>
(function () {
  function ink() {
    return Array.prototype.map.call(document.querySelectorAll("figure.panel canvas"), function (c) {
      var px = c.getContext("2d").getImageData(0, 0, c.width, c.height).data, n = 0, sum = 0;
      for (var i = 3; i < px.length; i += 4) {
        if (px[i] > 0) { n++; sum += px[i - 1] + 3 * px[i - 2] + 7 * px[i - 3]; }
      }
      return [n, sum];
    });
  }
  var root = document.documentElement;
  root.setAttribute("data-ink0", JSON.stringify(ink()));
  root.setAttribute("data-panels0", root.getAttribute("data-panels"));
  var s = document.getElementById("slider");
  s.value = "T1";
  s.dispatchEvent(new Event("input"));
  root.setAttribute("data-ink1", JSON.stringify(ink()));
  root.setAttribute("data-hash", location.hash);
  root.setAttribute("data-captions", JSON.stringify(Array.prototype.map.call(
    document.querySelectorAll("figure.panel figcaption"), function (f) { return f.textContent; })));
})();
</script></body>"""


def _at(view: dict, t: int) -> list:
    """Each car's pose at step t as the page reports it (None: not on the road)."""
    return [
        None if t >= len(c["x"]) or c["x"][t] is None else [c["x"][t], c["y"][t], c["yaw"][t]]
        for c in view["cars"]
    ]


def test_scene_page_moves_every_panel_on_one_slider(
    rule_only: Path, tmp_path: Path, chromium: list[str]
) -> None:
    page = next(iter(_scene_pages(rule_only).values()))
    views = page_data(page)["episodes"]
    first = min(v["first_step"] for v in views)
    t0, t1 = first + 40, first + 80  # both cars of every pair on the road, moving
    assert all(p is not None for v in views for t in (t0, t1) for p in _at(v, t))
    probe = tmp_path / "probe.html"
    probe.write_text(page.read_text().replace("</body>", PROBE.replace("T1", str(t1)), 1))

    attrs = _dom(chromium, f"{probe.as_uri()}#t={t0}")
    assert attrs.get("data-ready") == "1", attrs
    assert json.loads(attrs["data-errors"] or "null") == [], attrs["data-errors"]
    # the fragment opened every panel at t0, the slider moved every panel to t1
    assert json.loads(attrs["data-panels0"] or "null") == [_at(v, t0) for v in views]
    assert attrs["data-step"] == str(t1) and attrs["data-hash"] == f"#t={t1}"
    assert json.loads(attrs["data-panels"] or "null") == [_at(v, t1) for v in views]
    ink0, ink1 = (json.loads(attrs[k] or "null") for k in ("data-ink0", "data-ink1"))
    assert len(ink0) == len(ink1) == 2 * len(views)  # a whole-road view and a close-up each
    assert all(n > 1000 for n, _ in ink0), ink0  # every canvas drew its road and cars
    assert all(a != b for a, b in zip(ink0, ink1, strict=True)), "a panel did not change"
    captions = json.loads(attrs["data-captions"] or "null")
    for view, text in zip(views, captions, strict=True):
        assert view["episode_id"] in text and "Outcome: " in text and "Gave way: " in text
        assert all(c["label"] in text for c in view["cars"])

    # playing: 1.5 s of (virtual) time later every panel has moved on together
    attrs = _dom(chromium, f"{page.as_uri()}#t={t0}&play", "--virtual-time-budget=1500")
    assert json.loads(attrs["data-errors"] or "null") == []
    t = int(attrs["data-step"] or 0)
    assert t0 + 5 <= t and json.loads(attrs["data-panels"] or "null") == [_at(v, t) for v in views]


def test_show_writes_a_scene_page(rule_only: Path, tmp_path: Path) -> None:
    sid = sorted(_scene_ids(rule_only)["scene_id"].unique())[-1]
    out = tmp_path / "scene.html"
    run = CliRunner().invoke
    r = run(app, ["show", str(rule_only), "--scene", sid, "--out", str(out)])
    assert r.exit_code == 0, r.output
    data = page_data(out)
    assert data["scene"]["scene_id"] == sid and len(data["episodes"]) == 4
    r = run(app, ["show", str(rule_only), "--scene", sid, "--out", str(out), "--max-panels", "1"])
    assert r.exit_code == 0, r.output
    assert (
        len(page_data(out)["episodes"]) == 1 and "1 of 4 pairs" in page_data(out)["scene"]["note"]
    )
    r = run(app, ["show", str(rule_only), "--list-scenes"])
    assert r.exit_code == 0 and f"{sid}  level 3  test  4 pairs" in r.stdout


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--scene", "L1-test-s00000"], "no scene 'L1-test-s00000' in the dataset (did you mean "
                                        "'L1-test-s000000'? list the ids with: pemn-datagen show"),
        (["L1-test-x", "--scene", "L1-test-s000000"], "not both"),
        ([], "give an EPISODE_ID or --scene SCENE_ID"),
        (["--scene", "L1-test-s000000", "--policy", "pemn"], "its policies: rule; or all"),
        (["L1-test-x", "--max-panels", "4"], "give --scene SCENE_ID"),
    ],
)  # fmt: skip
def test_show_names_bad_scene_input(rule_only: Path, args: list[str], says: str) -> None:
    r = CliRunner().invoke(app, ["show", str(rule_only), *args])
    assert r.exit_code == 2 and isinstance(r.exception, SystemExit), r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and says in lines[0], r.output


def test_bad_scene_is_one_line_without_traceback(rule_only: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "pemn_datagen.cli", "show", str(rule_only), "--scene", "L3-s1"],
        capture_output=True, text=True, cwd=ROOT, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "--list-scenes" in r.stderr


def _grid(policies: dict[str, list[float] | None]) -> pl.DataFrame:
    """A scene's pairs: a left x right alpha grid per policy, one pair for a baseline (None)."""
    rows = []
    for p, grid in policies.items():
        for a, b in [(a, b) for a in grid for b in grid] if grid else [(None, None)]:
            rows.append({"episode_id": f"{p}-{a}-{b}", "policy": p, "policy_left": p,
                         "policy_right": p, "alpha_left": a, "alpha_right": b})  # fmt: skip
    return pl.DataFrame(
        rows, schema_overrides={"alpha_left": pl.Float64, "alpha_right": pl.Float64}
    )


def test_choice_thins_a_grid_to_evenly_spaced_alphas() -> None:
    six = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
    pairs = _grid({"ippo": None, "mappo": None, "pemn": six, "rule": six})
    c = choose_scene_pairs(pairs)  # pemn's, 3 x 3 of alphas 0, the middle and 1
    assert c.episode_ids == [f"pemn-{a}-{b}" for a in (0.0, 0.4, 1.0) for b in (0.0, 0.4, 1.0)]
    assert c.columns == 3 and c.note == "9 of 74 pairs: pemn, α left and right in {0, 0.4, 1}"
    assert len(choose_scene_pairs(pairs, ["rule"], 36).episode_ids) == 36
    assert choose_scene_pairs(pairs, ["rule"], 36).columns == 6
    c = choose_scene_pairs(pairs, ["all"], 10)  # 2 baselines, then 2 x 2 of each grid
    assert sorted(c.episode_ids) == sorted(
        ["ippo-None-None", "mappo-None-None"]
        + [f"{p}-{a}-{b}" for p in ("pemn", "rule") for a in (0.0, 1.0) for b in (0.0, 1.0)]
    )
    assert c.columns is None
    assert choose_scene_pairs(pairs, ["mappo"]).episode_ids == ["mappo-None-None"]
    assert choose_scene_pairs(_grid({"ippo": None}), None).episode_ids == ["ippo-None-None"]
