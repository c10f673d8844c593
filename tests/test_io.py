"""Atomic writes, temp names and content keys (``pemn_datagen.io``)."""

from __future__ import annotations

import hashlib
import json
import os

import pytest

from pemn_datagen.io import (
    atomic_output,
    atomic_write_text,
    content_key,
    is_temp,
    sha256_file,
    temp_path,
)


def test_atomic_write_text_and_sha(tmp_path):
    p = tmp_path / "note.txt"
    atomic_write_text(p, "hello\n")
    atomic_write_text(p, "hello again\n")
    assert p.read_text() == "hello again\n"
    assert [q.name for q in tmp_path.iterdir()] == ["note.txt"]
    assert sha256_file(p) == hashlib.sha256(b"hello again\n").hexdigest()


def test_a_failed_write_leaves_the_old_file_and_no_temp(tmp_path):
    p = tmp_path / "keep.txt"
    p.write_text("old")
    with pytest.raises(RuntimeError), atomic_output(p) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed")
    assert p.read_text() == "old" and [q.name for q in tmp_path.iterdir()] == ["keep.txt"]


def test_temp_names_are_ours_and_nothing_else(tmp_path):
    t = temp_path(tmp_path / "part-x.parquet")
    assert t.name.startswith(f"part-x.parquet.pemn-tmp-{os.getpid()}-") and is_temp(t)
    for name in ("notes.tmp", "a.tmp-1-ab", "a.parquet.tmp-123-abcd", "x.pemn-tmp-1-XYZ01234",
                 "x.pemn-tmp-12-abcd012", "x.pemn-tmp-12-abcd0123.bak"):  # fmt: skip
        assert not is_temp(tmp_path / name), name


def test_content_key_is_the_sorted_json_sha256():
    payload = {"b": [1, 2.5], "a": {"z": None, "y": "s"}}
    blob = json.dumps(payload, sort_keys=True).encode()
    assert content_key(payload) == hashlib.sha256(blob).hexdigest()[:12]
    assert content_key(payload, 16) == hashlib.sha256(blob).hexdigest()[:16]
    assert content_key({"a": {"y": "s", "z": None}, "b": [1, 2.5]}) == content_key(payload)
