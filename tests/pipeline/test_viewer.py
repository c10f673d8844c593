"""The episode viewer: the report links one page per level and outcome, a page is
self-contained and plays in headless Chromium (the cars move between two moments, the
console stays clean), ``pemn-datagen show`` writes one and names an unknown id, and the
report's pages are its own files (re-rendering and ``--overwrite`` remove them, nothing
else)."""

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


def _data(page: Path) -> dict:
    """The episode data inline in a viewer page."""
    m = re.search(r'<script type="application/json" id="episode">(.*?)</script>', page.read_text())
    assert m, page
    return json.loads(m.group(1))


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
