"""Every table directory opens in the readers people use (pandas, pyarrow datasets, polars,
DuckDB, Hugging Face ``datasets``), each sees every row the manifest lists, and each reads
``level`` (int32), ``split`` and the cars' policy from the files with the right values: the
values the episode id and the file name were made from, not just columns that exist."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path

import polars as pl
import pytest

TABLES = ("steps", "agents", "episodes", "maps")
# L<level>-<split>-[scene-]<policy tag>-<index>, the tag "pemn-0.0-1.0" or a baseline's name
# ("scene-": a counterfactual scene's episode, its index the scene's)
EPISODE_ID = re.compile(
    r"^L(?P<level>\d+)-(?P<split>[a-z]+)-(?:scene-)?(?P<algo>[a-z]+)(-[\d.]+-[\d.]+)?-\d+$"
)
FILE = re.compile(
    r"^(?P<table>[a-z]+)/level-(?P<level>\d+)/part-(?P<split>[a-z]+)-(?:scene-)?(?P<algo>[a-z]+)"
)


def _pandas(d: Path) -> tuple[pl.DataFrame, str]:
    import pandas as pd

    df = pd.read_parquet(d)
    return pl.from_pandas(df), str(df["level"].dtype)


def _pyarrow(partitioning: str | None) -> Callable[[Path], tuple[pl.DataFrame, str]]:
    def read(d: Path) -> tuple[pl.DataFrame, str]:
        import pyarrow.dataset as ds

        kw = {} if partitioning is None else {"partitioning": partitioning}
        t = ds.dataset(d, format="parquet", **kw).to_table()
        return pl.from_arrow(t), str(t.schema.field("level").type)

    return read


def _polars(lazy: bool) -> Callable[[Path], tuple[pl.DataFrame, str]]:
    def read(d: Path) -> tuple[pl.DataFrame, str]:
        glob = f"{d}/**/*.parquet"
        df = pl.scan_parquet(glob).collect() if lazy else pl.read_parquet(glob)
        return df, str(df.schema["level"])

    return read


def _duckdb(hive: bool) -> Callable[[Path], tuple[pl.DataFrame, str]]:
    def read(d: Path) -> tuple[pl.DataFrame, str]:
        import duckdb

        con = duckdb.connect()
        flag = "true" if hive else "false"
        rel = con.sql(f"SELECT * FROM read_parquet('{d}/**/*.parquet', hive_partitioning = {flag})")
        types = dict(zip(rel.columns, (str(t) for t in rel.types), strict=True))
        return pl.from_arrow(rel.arrow()), types["level"]

    return read


def _hf(d: Path, cache: Path) -> tuple[pl.DataFrame, str]:
    from datasets import load_dataset

    files = sorted(str(p) for p in d.rglob("*.parquet"))
    ds = load_dataset("parquet", data_files=files, split="train", cache_dir=str(cache))
    return pl.from_arrow(ds.data.table), str(ds.features["level"])


READERS: dict[str, tuple[Callable, str]] = {
    "pandas": (_pandas, "int32"),
    "pyarrow-hive": (_pyarrow("hive"), "int32"),
    "pyarrow-plain": (_pyarrow(None), "int32"),
    "polars-read": (_polars(False), "Int32"),
    "polars-scan": (_polars(True), "Int32"),
    "duckdb": (_duckdb(False), "INTEGER"),
    "duckdb-hive": (_duckdb(True), "INTEGER"),
    "hf-datasets": (_hf, "Value('int32')"),
}


@pytest.fixture(scope="module")
def manifest(built: Path) -> dict:
    return json.loads((built / "manifest.json").read_text())


def _expected_rows(manifest: dict, table: str) -> int:
    return sum(e["rows"] for e in manifest["files"] if e["path"].startswith(f"{table}/"))


@pytest.fixture(scope="module")
def hf_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("hf-cache")


@pytest.mark.parametrize("table", TABLES)
@pytest.mark.parametrize("reader", list(READERS))
def test_every_reader_sees_every_row_with_its_partition_keys(
    built: Path, manifest: dict, hf_cache: Path, monkeypatch, reader: str, table: str
):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    read, level_type = READERS[reader]
    df, got_type = read(built / table, hf_cache) if reader == "hf-datasets" else read(built / table)
    assert df.height == _expected_rows(manifest, table) > 0
    assert got_type == level_type  # int32 in every reader's own type system
    assert df.schema["level"] == pl.Int32 and df.schema["split"] == pl.String
    assert df.columns.count("level") == 1  # no second level from the folder name
    want = df.select(
        pl.col("episode_id").str.extract(EPISODE_ID.pattern, 1).cast(pl.Int32).alias("level"),
        pl.col("episode_id").str.extract(EPISODE_ID.pattern, 2).alias("split"),
        pl.col("episode_id").str.extract(EPISODE_ID.pattern, 3).alias("algo"),
    )
    assert want.null_count().sum_horizontal().item() == 0
    assert (df["level"] == want["level"]).all() and (df["split"] == want["split"]).all()
    # every car of a shard drives the shard's policy: steps and agents per car, episodes per role
    policy = {
        "steps": ["policy"],
        "agents": ["policy"],
        "episodes": ["policy_left", "policy_right"],
    }
    for col in policy.get(table, []):
        assert (df[col] == want["algo"]).all(), col
    # the levels and splits are those of the files the manifest lists
    listed = {(int(m["level"]), m["split"]) for e in manifest["files"]
              if (m := FILE.match(e["path"])) and m["table"] == table}  # fmt: skip
    assert set(df.select("level", "split").unique().iter_rows()) == listed


def test_no_folder_is_a_hive_key(built: Path):
    """A ``key=value`` folder would make hive-aware readers add a second, differently typed
    ``level``: the table folders are ``level-<L>``."""
    for table in (*TABLES, "mcap"):
        names = {p.name for p in (built / table).iterdir()}
        assert names and all(re.fullmatch(r"level-\d+", n) for n in names), (table, names)


def test_pyarrow_hive_and_plain_agree_on_the_schema(built: Path):
    import pyarrow.dataset as ds

    for table in TABLES:
        hive = ds.dataset(built / table, format="parquet", partitioning="hive").schema
        plain = ds.dataset(built / table, format="parquet").schema
        assert hive.equals(plain), table
