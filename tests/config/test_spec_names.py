"""Packaged specs by name: ``spec_names()``, ``resolve_spec_path`` and a bare name wherever a
spec file is accepted (``load_spec``, the CLI)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import yaml

import pemn_datagen
from pemn_datagen.config import (
    DEFAULT_SPEC_PATH,
    SPECS_DIR,
    SpecError,
    load_spec,
    resolve_spec_path,
    spec_names,
)

ROOT = Path(__file__).resolve().parents[2]


def test_the_specs_ship_inside_the_package():
    assert SPECS_DIR == Path(pemn_datagen.__file__).parent / "specs"
    assert DEFAULT_SPEC_PATH.parent == SPECS_DIR and DEFAULT_SPEC_PATH.is_file()
    names = spec_names()
    assert {"level1-6", "smoke"} <= set(names)
    assert names == sorted(p.stem for p in SPECS_DIR.glob("*.yaml"))


def test_the_checkout_specs_folder_links_to_the_packaged_one():
    link = ROOT / "specs"
    assert link.is_symlink()
    assert not os.path.isabs(os.readlink(link))  # relative: the link works in any clone
    assert link.resolve() == SPECS_DIR.resolve()


def test_every_packaged_name_loads_as_its_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no such files here: the names resolve to the package
    for name in spec_names():
        assert resolve_spec_path(name) == SPECS_DIR / f"{name}.yaml"
        by_name = load_spec(name)
        assert by_name.spec_hash() == load_spec(ROOT / "specs" / f"{name}.yaml").spec_hash()
    assert load_spec("smoke", ["seed=3"]).seed == 3


def test_a_file_in_the_working_directory_comes_first(tmp_path, monkeypatch):
    data = yaml.safe_load((SPECS_DIR / "smoke.yaml").read_text())
    data["name"] = "local-smoke"
    (tmp_path / "smoke").write_text(yaml.safe_dump(data))
    monkeypatch.chdir(tmp_path)
    assert resolve_spec_path("smoke") == Path("smoke")
    assert load_spec("smoke").name == "local-smoke"


@pytest.mark.parametrize("path", ["smoke.yaml", "somewhere/smoke", "./smoke"])
def test_a_path_is_never_taken_for_a_name(tmp_path, monkeypatch, path):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SpecError) as err:
        load_spec(path)
    assert err.value.problems == [
        ("(file)", f"no such spec file (packaged specs, by name: {', '.join(spec_names())})")
    ]


def test_an_unknown_name_lists_the_packaged_ones_in_one_line(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SpecError) as err:
        load_spec("level7")
    message = str(err.value)
    assert len(message.splitlines()) == 1
    assert message.startswith("level7: (file): no such spec file, nor a packaged spec")
    assert all(name in message for name in spec_names())


def test_the_cli_takes_a_name(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from pemn_datagen.cli import app

    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(app, ["validate", "smoke"])
    assert r.exit_code == 0, r.output
    want = load_spec(ROOT / "specs" / "smoke.yaml").spec_hash()
    assert r.stdout.startswith("smoke: ok") and f"spec hash {want}" in r.stdout
    r = CliRunner().invoke(app, ["validate", "level7"])
    assert r.exit_code == 2 and "Traceback" not in r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and all(name in lines[0] for name in spec_names())


def test_a_directory_of_that_name_does_not_hide_the_packaged_spec(tmp_path, monkeypatch):
    """A dataset directory called like its spec (``quick/``) in the working directory."""
    from pemn_datagen.config import load_spec

    monkeypatch.chdir(tmp_path)
    (tmp_path / "quick").mkdir()
    assert load_spec("quick").name == "quick"
