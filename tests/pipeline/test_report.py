"""The HTML report: rendered from a small synthetic dataset in the documented layout, its
figures are referenced and valid PNGs, its tables match rates computed here, and the page
renders with all images in headless Chromium."""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
from collections import defaultdict
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pytest
from PIL import Image

from pemn_datagen.pipeline.report import render_report, report_main

OUTCOMES = ("goal", "collision", "offroad", "deadlock", "timeout")
ROAD_LEN, HALF_W, DT, STEPS = 150.0, 3.6, 0.2, 100

# (policy_left, alpha_left, policy_right, alpha_right, episodes, split) per level
LEVELS: dict[int, list[tuple[str, float | None, str, float | None, int, str]]] = {
    1: [
        ("pemn", 0.0, "pemn", 0.0, 4, "train"),
        ("pemn", 0.0, "pemn", 1.0, 3, "train"),
        ("pemn", 1.0, "pemn", 0.0, 3, "train"),
        ("pemn", 1.0, "pemn", 1.0, 4, "train"),
        ("pemn", 0.5, "pemn", 0.5, 2, "test"),
        ("pemn", 0.5, "rule", None, 2, "train"),
        ("ippo", None, "mappo", None, 3, "test"),
    ],
    2: [
        ("pemn", 0.0, "pemn", 0.0, 3, "train"),
        ("pemn", 1.0, "pemn", 1.0, 3, "train"),
        ("pemn", 0.0, "pemn", 1.0, 2, "test"),
        ("rule", None, "rule", None, 2, "train"),
    ],
}


def _box(cx: float, cy: float, hl: float, hw: float) -> tuple[list[float], list[float]]:
    return [cx + hl, cx + hl, cx - hl, cx - hl], [cy - hw, cy + hw, cy + hw, cy - hw]


def _episode(
    rng: np.random.Generator, level: int, eid: str, spec: tuple, absent_right: bool
) -> tuple[dict, list[dict], list[dict], list[dict]]:
    """One synthetic episode: its episode row, agent rows, step rows and map rows."""
    pol_l, a_l, pol_r, a_r, _, split = spec
    # cars drive towards each other along a straight road, lateral random walk
    x = {0: 5.0, 1: ROAD_LEN - 5.0}
    y = {0: -1.8, 1: 1.8}
    heading = {0: 1.0, 1: -1.0}
    agents = [0] if absent_right else [0, 1]
    tracks: dict[int, list[tuple[float, float, float, float]]] = {a: [] for a in agents}
    for _ in range(STEPS + 1):
        for a in agents:
            v = 8.0 + rng.normal(0, 0.5)
            dy = rng.normal(0, 0.06)
            y[a] = float(np.clip(y[a] + dy, -HALF_W + 1, HALF_W - 1))
            x[a] += heading[a] * v * DT
            yaw = math.atan2(dy, heading[a] * v * DT)
            tracks[a].append((x[a], y[a], yaw, v))
    alphas = [a_l, a_r]
    collide = False
    if len(agents) == 2:
        p = 0.15 + 0.35 * (sum(a for a in alphas if a is not None) / 2)
        collide = bool(rng.random() < p)
    if absent_right:
        d = np.full(STEPS + 1, np.inf)
    else:
        d = np.hypot(*(np.array(tracks[0])[:, :2] - np.array(tracks[1])[:, :2]).T)
    meet = int(np.argmin(d))
    outcome, ostep = {}, {}
    for a in (0, 1):
        if a not in agents:
            outcome[a], ostep[a] = None, -1
        elif collide:
            outcome[a], ostep[a] = "collision", meet
        else:
            o = rng.choice(["goal"] * 6 + ["offroad", "deadlock", "timeout"])
            outcome[a], ostep[a] = str(o), STEPS if o != "goal" else STEPS - 5
    ep = {
        "episode_id": eid,
        "level": level,
        "split": split,
        "num_agents": len(agents),
        "num_steps": STEPS + 1,
        "collision": collide,
        "alpha_left": a_l,
        "alpha_right": None if absent_right else a_r,
        "policy_left": pol_l,
        "policy_right": pol_r,
        "outcome_left": outcome[0],
        "outcome_right": outcome[1],
        "min_distance_m": float(d.min()) if not absent_right else None,
        "time_to_pass_s": None if collide or absent_right else meet * DT,
    }
    ag = [
        {
            "episode_id": eid,
            "level": level,
            "agent_id": a,
            "role": role,
            "alpha": alphas[a],
            "beta": None if alphas[a] is None else 0.5,
            "policy": [pol_l, pol_r][a],
            "outcome": outcome[a],
            "outcome_step": ostep[a],
            "split": split,
        }
        for a, role in ((0, "left"), (1, "right"))
    ]
    st = []
    for a in agents:
        for t, (px, py, yaw, v) in enumerate(tracks[a]):
            if collide and t > meet:  # a crashed car stays where it was
                px, py, yaw, v = tracks[a][meet][0], tracks[a][meet][1], tracks[a][meet][2], 0.0
            valid = outcome[a] != "goal" or t <= ostep[a]
            st.append(
                {
                    "episode_id": eid,
                    "level": level,
                    "step": t,
                    "agent_id": a,
                    "x": px,
                    "y": py,
                    "yaw": yaw,
                    "speed": v,
                    "valid": valid,
                    "accel": 0.0,
                }
            )
    xs = list(np.linspace(0, ROAD_LEN, 7))
    mp = [
        {"episode_id": eid, "kind": "road_edge", "feature_id": 0, "xs": xs, "ys": [-HALF_W] * 7},
        {"episode_id": eid, "kind": "road_edge", "feature_id": 1, "xs": xs, "ys": [HALF_W] * 7},
        {"episode_id": eid, "kind": "centerline", "feature_id": 0, "xs": xs, "ys": [0.0] * 7},
    ]
    for k, (cx, cy) in enumerate(((60.0, -HALF_W + 0.8), (95.0, HALF_W - 0.8))):
        bx, by = _box(cx + rng.normal(0, 2), cy, 2.5, 0.8)
        mp.append({"episode_id": eid, "kind": "obstacle", "feature_id": k, "xs": bx, "ys": by})
    mp = [{"level": level} | m for m in mp]  # every table stores its level
    return ep, ag, st, mp


AGENT_SCHEMA = {
    "episode_id": pl.String, "level": pl.Int32, "agent_id": pl.Int32, "role": pl.String,
    "alpha": pl.Float32, "beta": pl.Float32, "policy": pl.String, "outcome": pl.String,
    "outcome_step": pl.Int32, "split": pl.String,
}  # fmt: skip
EPISODE_SCHEMA = {
    "episode_id": pl.String, "level": pl.Int32, "split": pl.String, "num_agents": pl.Int32,
    "num_steps": pl.Int32, "collision": pl.Boolean, "alpha_left": pl.Float32,
    "alpha_right": pl.Float32, "policy_left": pl.String, "policy_right": pl.String,
    "outcome_left": pl.String, "outcome_right": pl.String, "min_distance_m": pl.Float32,
    "time_to_pass_s": pl.Float32,
}  # fmt: skip
STEP_SCHEMA = {
    "episode_id": pl.String, "level": pl.Int32, "step": pl.Int32, "agent_id": pl.Int32,
    "x": pl.Float32, "y": pl.Float32, "yaw": pl.Float32, "speed": pl.Float32,
    "valid": pl.Boolean, "accel": pl.Float32,
}  # fmt: skip
MAP_SCHEMA = {
    "episode_id": pl.String, "level": pl.Int32, "kind": pl.String, "feature_id": pl.Int32,
    "xs": pl.List(pl.Float32), "ys": pl.List(pl.Float32),
}  # fmt: skip


def build_dataset(root: Path, levels: dict[int, list[tuple]], seed: int = 7) -> dict[int, list]:
    """Write the four tables (hive-partitioned by level); returns the agent rows per level."""
    rng = np.random.default_rng(seed)
    agents_by_level: dict[int, list[dict]] = {}
    for level, specs in levels.items():
        eps, ags, sts, mps = [], [], [], []
        for si, spec in enumerate(specs):
            for k in range(spec[4]):
                absent = spec[2] == "rule" and k == 1  # one single-car baseline episode
                e, a, s, m = _episode(rng, level, f"L{level}-s{si}-e{k:02d}", spec, absent)
                eps.append(e)
                ags += a
                sts += s
                mps += m
        agents_by_level[level] = ags
        for table, rows, schema in (
            ("agents", ags, AGENT_SCHEMA),
            ("episodes", eps, EPISODE_SCHEMA),
            ("maps", mps, MAP_SCHEMA),
        ):
            d = root / table / f"level-{level}"
            d.mkdir(parents=True)
            pl.DataFrame(rows, schema=schema).write_parquet(d / "part-00000.parquet")
        d = root / "steps" / f"level-{level}"
        d.mkdir(parents=True)
        steps = pl.DataFrame(sts, schema=STEP_SCHEMA)
        half = steps.height // 2
        steps[:half].write_parquet(d / "part-00000.parquet")
        steps[half:].write_parquet(d / "part-00001.parquet")
    list_files(root)
    return agents_by_level


def list_files(root: Path, **fields: Any) -> None:
    """A manifest listing every table file of ``root`` (the report reads only those), and
    an empty diversity measurement of them for the report to reuse (these tables have only
    the columns the report's own sections read)."""
    from pemn_datagen.data.diversity import data_key
    from pemn_datagen.data.manifest import file_entry

    files = [file_entry(root, p) for p in sorted(root.glob("*/level-*/*.parquet"))]
    (root / "manifest.json").write_text(json.dumps({**fields, "files": files}))
    (root / "report").mkdir(exist_ok=True)
    kept = {"data_key": data_key(root), "levels": {}, "car_features": []}
    (root / "report" / "diversity.json").write_text(json.dumps(kept))


class _Tables(HTMLParser):
    """Collects the img sources and the text of every table cell by table id."""

    def __init__(self) -> None:
        super().__init__()
        self.imgs: list[dict[str, Any]] = []
        self.tables: dict[str, list[list[str]]] = {}
        self._table: str | None = None
        self._cell: list[str] | None = None

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        if tag == "img":
            self.imgs.append(a)
        elif tag == "table":
            self._table = a.get("id") or f"table-{len(self.tables)}"
            self.tables[self._table] = []
        elif tag == "tr" and self._table:
            self.tables[self._table].append([])
        elif tag in ("td", "th") and self._table:
            self._cell = []

    def handle_endtag(self, tag: str) -> None:
        if tag in ("td", "th") and self._table and self._cell is not None:
            self.tables[self._table][-1].append("".join(self._cell).strip())
            self._cell = None
        elif tag == "table":
            self._table = None

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell.append(data)


def _pct(k: int, n: int) -> str:
    return f"{100 * (k / n):.1f}%"


def _parse(index: Path) -> _Tables:
    p = _Tables()
    p.feed(index.read_text(encoding="utf-8"))
    return p


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[int, list], Path]:
    root = tmp_path_factory.mktemp("ds")
    agents = build_dataset(root, LEVELS)
    list_files(root, spec_hash="abc123", version="0.1.0", totals={"episodes": 42})
    return root, agents, render_report(root)


def test_figures_referenced_and_valid(dataset: tuple[Path, dict[int, list], Path]) -> None:
    root, _, index = dataset
    assert index == root / "report" / "index.html"
    page = _parse(index)
    srcs = [im["src"] for im in page.imgs]
    pngs = sorted(p.name for p in (root / "report").glob("*.png"))
    assert sorted(srcs) == pngs and len(srcs) == len(set(srcs))
    # per level: two heatmaps, the alpha curves and both examples
    assert len(pngs) == 5 * len(LEVELS)
    for im in page.imgs:
        assert im.get("alt"), im
        with Image.open(root / "report" / im["src"]) as img:
            assert img.format == "PNG"
            img.verify()
    text = index.read_text(encoding="utf-8")
    assert "abc123" in text and "aggressive pair" in text.lower()
    assert not list((root / "report").glob(".*tmp"))  # no temp files left behind


def test_tables_match_data(dataset: tuple[Path, dict[int, list], Path]) -> None:
    _, agents, index = dataset
    tables = _parse(index).tables
    everyone: list[dict] = []
    overall = {r[0]: r for r in tables["overall-levels"][1:]}
    for level, rows in agents.items():
        live = [r for r in rows if r["outcome"] is not None]
        everyone += live
        groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
        for r in live:
            groups[(r["policy"], r["split"])].append(r)
        got = {(r[0], r[1]): r[2:] for r in tables[f"outcomes-level-{level}"][1:]}
        assert set(got) == set(groups)
        for key, g in groups.items():
            want = [_pct(sum(r["outcome"] == o for r in g), len(g)) for o in OUTCOMES]
            want += [str(len({r["episode_id"] for r in g})), str(len(g))]
            assert got[key] == want, key
        row = overall[str(level)]
        assert row[2] == str(len(live))
        assert row[4:9] == [_pct(sum(r["outcome"] == o for r in live), len(live)) for o in OUTCOMES]
    row = overall["all"]
    assert row[2] == str(len(everyone))
    assert row[4:9] == [
        _pct(sum(r["outcome"] == o for r in everyone), len(everyone)) for o in OUTCOMES
    ]


def test_level_without_pairs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    levels = {3: [("rule", None, "ippo", None, 2, "train")]}
    build_dataset(tmp_path, levels)
    shutil.rmtree(tmp_path / "maps")  # a missing table is tolerated too
    list_files(tmp_path)
    assert report_main(tmp_path) == 0
    assert "index.html" in capsys.readouterr().out
    text = (tmp_path / "report" / "index.html").read_text(encoding="utf-8")
    assert "No PeMN-personality pairs" in text
    assert [p.name for p in (tmp_path / "report").glob("*.png")] == ["level3_example_example.png"]
    assert report_main(tmp_path / "nothing-here") == 2


def test_the_prediction_examples_are_the_reports_files(tmp_path: Path) -> None:
    """The prediction section's example figures are written beside the others and listed
    in the report's record; a rerun from a table without examples removes them."""
    build_dataset(tmp_path, {3: [("rule", None, "ippo", None, 2, "train")]})
    list_files(tmp_path)
    line = [[0.5 * s, 0.0] for s in range(1, 31)]
    example = {
        "episode_id": "L3-s0-e00", "step": 40, "yield_step": 45.0, "from_yield_s": -1.0,
        "level": 3, "alpha": 0.0, "other_alpha": 1.0, "chosen_as": "give-way fork",
        "fork": True, "interacting": True, "reference": {"model": "mlp", "seed": 0},
        "spread_m": 1.25, "history": [[0.5 * s, 0.0] for s in range(-19, 1)], "future": line,
        "neighbours": [{"alpha": 1.0, "history": [[30.0 - 0.4 * s, 1.8] for s in range(20)]}],
        "map_polylines": [[[-20.0, -3.6], [40.0, -3.6]], [[-20.0, 3.6], [40.0, 3.6]]],
        "obstacles": [[[10.0, 2.0], [14.0, 2.0], [14.0, 3.6], [10.0, 3.6]]],
        "forecasts": [{"model": "mlp", "seed": 0, "prob": [0.7, 0.3],
                       "modes": [line, [[x, 0.05 * x] for x, _ in line]]}],
    }  # fmt: skip
    table = tmp_path / "predict" / "table.json"
    table.parent.mkdir()
    table.write_text(json.dumps({"rows": [], "record": {"examples": [example]}}))
    index = render_report(tmp_path)
    srcs = [im["src"] for im in _parse(index).imgs]
    assert (
        "predict_example_1.png" in srcs
        and (tmp_path / "report" / "predict_example_1.png").is_file()
    )
    files = json.loads((tmp_path / "report" / "files.json").read_text())["files"]
    assert "predict_example_1.png" in files
    assert "L3-s0-e00" in index.read_text(encoding="utf-8")
    table.write_text(json.dumps({"rows": [], "record": {}}))  # an older table
    index = render_report(tmp_path)
    assert "predict_example_1.png" not in [im["src"] for im in _parse(index).imgs]
    assert not (tmp_path / "report" / "predict_example_1.png").exists()
    assert 'id="predict"' in index.read_text(encoding="utf-8")


def test_page_renders_in_chromium(
    dataset: tuple[Path, dict[int, list], Path], tmp_path: Path, chromium: list[str]
) -> None:
    root, _, index = dataset
    n_img = len(_parse(index).imgs)
    flags = chromium

    shot = root / "report-screenshot.png"
    subprocess.run(
        [*flags, f"--screenshot={shot}", "--window-size=1280,2000", index.as_uri()],
        check=True,
        capture_output=True,
        timeout=90,
    )
    assert shot.is_file()
    with Image.open(shot) as img:
        px = np.asarray(img.convert("L"), dtype=np.float64)
    assert px.shape == (2000, 1280) and px.std() > 10, px.std()

    # how many images actually decoded, counted by the page itself after the load event
    probe = index.with_name("_probe.html")
    script = (
        "<script>window.addEventListener('load',function(){var n=0,im=document.images;"
        "for(var i=0;i<im.length;i++){if(im[i].complete&&im[i].naturalWidth>0)n++;}"
        "document.title='loaded '+n+' of '+im.length;});</script>"
    )
    probe.write_text(index.read_text(encoding="utf-8").replace("</body>", script + "</body>"))
    try:
        dom = subprocess.run(
            [*flags, "--dump-dom", probe.as_uri()],
            check=True,
            capture_output=True,
            text=True,
            timeout=90,
        ).stdout
    finally:
        probe.unlink()
    m = re.search(r"<title>loaded (\d+) of (\d+)</title>", dom)
    assert m, dom[:500]
    assert int(m.group(1)) == int(m.group(2)) == n_img > 0


def _cli(*args: str | Path) -> subprocess.CompletedProcess:
    import sys

    cmd = [sys.executable, "-m", "pemn_datagen.cli", *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300)


def test_readers_name_a_damaged_file_and_read_no_unlisted_one(built: Path, tmp_path: Path):
    """report, show, card and diversity read a dataset through its manifest: a file that
    changed since (one flipped byte) stops each with one line naming it; a file it does not
    list (a shard's tables copied under another name) is not read; a manifest whose counts
    were edited is not put into the card."""
    root = tmp_path / "ds"
    shutil.copytree(built, root, ignore=shutil.ignore_patterns("population"))
    eid = sorted(p.name for p in (root / "report" / "episodes").iterdir())[0][: -len(".html")]
    manifest = json.loads((root / "manifest.json").read_text())
    # unlisted copies of one shard's tables: the report still counts the listed episodes
    for table in ("agents", "episodes", "steps", "maps"):
        src = sorted((root / table).rglob("*.parquet"))[0]
        shutil.copy(src, src.with_name(src.stem + "-001.parquet"))
    assert report_main(root) == 0
    overall = _parse(root / "report" / "index.html").tables["overall-levels"]
    assert int(overall[-1][1]) == manifest["counts"]["episodes"], overall

    steps = sorted((root / "steps").rglob("*.parquet"))[-1]
    data = bytearray(steps.read_bytes())
    data[len(data) // 2] ^= 0x01
    steps.write_bytes(bytes(data))
    for args in (["report", root], ["show", root, eid], ["card", root], ["diversity", root]):
        r = _cli(*args)
        assert r.returncode == 1, (args, r.stdout, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in r.stderr, (args, r.stderr)
        assert steps.name in lines[0] and "altered" in lines[0], (args, lines)

    shutil.copytree(built, tmp_path / "counts", ignore=shutil.ignore_patterns("population"))
    path = tmp_path / "counts" / "manifest.json"
    path.write_text(json.dumps({**manifest, "counts": {**manifest["counts"], "episodes": 999}}))
    r = _cli("card", tmp_path / "counts")
    assert r.returncode == 1 and "counts.episodes is 999" in r.stderr, r.stderr
    assert "999" not in (tmp_path / "counts" / "README.md").read_text()
