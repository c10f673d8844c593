"""Exports resume: a rerun writes nothing new, a deleted or damaged scenario is rewritten,
an interrupted export leaves no half-written scenario and finishes on the next run."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from pemn_datagen.export import ExportError, export_dataset
from pemn_datagen.io import is_temp, temp_path


def _files(out: Path) -> dict[str, tuple[int, int]]:
    """Relative path -> (bytes, mtime_ns) of every file but the marker (rewritten by every
    run: it says the run finished)."""
    return {p.relative_to(out).as_posix(): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(out.rglob("*")) if p.is_file() and p.name != "export.json"}  # fmt: skip


def _contents(out: Path) -> dict[str, bytes]:
    return {p.relative_to(out).as_posix(): p.read_bytes()
            for p in sorted(out.rglob("*")) if p.is_file() and p.name != "export.json"}  # fmt: skip


def test_a_rerun_writes_nothing_new(built, tmp_path):
    out = tmp_path / "sn"
    first = export_dataset(built, "scenarionet", out)
    before = _files(out)
    again = export_dataset(built, "scenarionet", out)
    assert (again.written, again.skipped, again.bytes_written) == (0, first.scenarios, 0)
    assert (again.shards_read, again.shards_skipped) == (0, first.shards_read)
    assert _files(out) == before


def test_a_deleted_or_damaged_scenario_is_rewritten(built, tmp_path, short):
    out = tmp_path / "av2"
    first = export_dataset(built, "av2", out, window=short)
    original = _contents(out)
    before = _files(out)
    dirs = sorted(p.parent for p in out.glob("*/*/scenario_*.parquet"))
    gone, damaged = dirs[3], dirs[-2]
    shutil.rmtree(gone)
    (damaged / f"log_map_archive_{damaged.name}.json").write_text("{}")
    again = export_dataset(built, "av2", out, window=short)
    assert (again.written, again.skipped) == (2, first.scenarios - 2)
    assert _contents(out) == original  # the same bytes again
    after = _files(out)
    untouched = [k for k in before if gone.name not in k and damaged.name not in k
                 and not k.startswith("shards/")]  # fmt: skip
    assert all(after[k] == before[k] for k in untouched if k != "tracks.parquet")


def test_an_interrupted_export_leaves_no_half_scenario_and_resumes(built, tmp_path, short,
                                                                    monkeypatch):  # fmt: skip
    from pemn_datagen.export import av2

    fresh = tmp_path / "fresh"
    export_dataset(built, "av2", fresh, window=short)
    out = tmp_path / "av2"
    real, calls = av2.Av2Format.table, {"n": 0}

    def table(self, *args, **kwargs):  # the 40th scenario is cut off half-way
        calls["n"] += 1
        if calls["n"] == 40:
            raise KeyboardInterrupt
        return real(self, *args, **kwargs)

    monkeypatch.setattr(av2.Av2Format, "table", table)
    with pytest.raises(KeyboardInterrupt):
        export_dataset(built, "av2", out, window=short)
    monkeypatch.undo()
    done = sorted(p for p in out.glob("*/*") if p.is_dir() and p.parent.name != "shards")
    assert len(done) == 39 and not [p for p in out.rglob("*") if is_temp(p)]
    for d in done:  # every scenario there is whole
        assert {p.name for p in d.iterdir()} == {f"scenario_{d.name}.parquet",
                                                 f"log_map_archive_{d.name}.json"}  # fmt: skip
    # what a killed process (no clean-up) leaves: a temp folder beside a scenario's name
    left = temp_path(done[0].parent / "L1-some-episode-a0-t0")
    left.mkdir()
    (left / "scenario_x.parquet").write_bytes(b"PAR1")
    again = export_dataset(built, "av2", out, window=short)
    assert again.skipped == 39 and again.written == again.scenarios - 39
    assert not left.exists()
    assert _contents(out) == _contents(fresh)


def test_another_export_into_the_same_directory_is_refused(built, tmp_path, short):
    out = tmp_path / "av2"
    export_dataset(built, "av2", out, window=short, where={"level": 1})
    for kwargs, what in (
        ({"format": "av2", "where": {"level": 3}, "window": short}, "--where filter"),
        ({"format": "av2", "where": {"level": 1}}, "window or options"),
        ({"format": "scenarionet", "where": {"level": 1}}, "format"),
    ):
        with pytest.raises(ExportError, match=f"holds an export of another {what}"):
            export_dataset(built, out=out, **kwargs)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(ExportError, match="not empty and not an export"):
        export_dataset(built, "av2", tmp_path / "busy")
    with pytest.raises(ExportError, match="inside the dataset"):
        export_dataset(built, "av2", built / "exports")


def test_a_resumed_scenarionet_export_writes_the_same_index_bytes(built, tmp_path):
    """The summary and mapping pickles of a resumed export (a scenario deleted and
    rewritten) are the bytes of a clean one, not only equal objects."""
    out = tmp_path / "sn"
    export_dataset(built, "scenarionet", out)
    original = _contents(out)
    victim = sorted(out.glob("*/sd_*.pkl"))[2]
    victim.unlink()
    again = export_dataset(built, "scenarionet", out)
    assert again.written == 1
    after = _contents(out)
    index = [k for k in original if k.endswith(("dataset_summary.pkl", "dataset_mapping.pkl"))]
    assert index and all(after[k] == original[k] for k in index)
    assert {k: v for k, v in after.items() if not k.startswith("shards/")} == {
        k: v for k, v in original.items() if not k.startswith("shards/")
    }
