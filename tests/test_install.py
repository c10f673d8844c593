"""The package as a user gets it: the wheel, installed into a fresh virtual environment and used
from a directory that is not the checkout (the command, the packaged specs by name, both
environments and a loader), and an import that leaves the process environment alone.

The new environment sees this environment's third-party packages through a ``.pth`` file that
lists their folders. Such a line only adds a folder to ``sys.path``; the ``.pth`` files inside it
(the editable install's finder of the checkout among them) are not run, so ``pemn_datagen`` can
only come from the wheel, which the tests check. Nothing is downloaded.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from dataclasses import dataclass
from pathlib import Path

import pytest

import pemn_datagen
from pemn_datagen.config import load_spec, spec_names

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT = 300  # [s] per subprocess: a bound for a hung one, not a speed check


@dataclass(frozen=True)
class Installed:
    wheel: Path
    venv: Path
    python: Path
    command: Path
    cwd: Path  # a directory outside the checkout, with no spec files
    env: dict[str, str]
    site: Path  # the new environment's site-packages

    def run(self, *args: str | Path) -> subprocess.CompletedProcess:
        return subprocess.run(
            [str(a) for a in args],
            capture_output=True,
            text=True,
            cwd=self.cwd,
            env=self.env,
            timeout=TIMEOUT,
        )


def _share_compiled_kernels(installed: Path, cache: Path) -> None:
    """Copy the checkout's numba cache of every module that the wheel installed unchanged to
    where the installed package keeps its kernels (``cache``, a user cache folder: numba's
    sub-folder of it for each source folder), and give the installed file the checkout file's
    mtime (numba keys its cache by the source's mtime and size): the kernels then load instead
    of compiling, which takes a minute or more on two cores. A module that differs, or a cold
    cache, compiles as on a user's first run."""
    from numba.core import caching

    names = vars(caching)  # the locator lost its underscore in a numba release
    locator = names.get("UserProvidedCacheLocator") or names["_UserProvidedCacheLocator"]
    package = ROOT / "pemn_datagen"
    same: dict[Path, bool] = {}
    for cached in sorted(package.rglob("__pycache__/*.nb[ic]")):
        module = cached.parent.parent.relative_to(package) / f"{cached.name.split('.')[0]}.py"
        if module not in same:
            ours, theirs = package / module, installed / module
            same[module] = theirs.is_file() and ours.read_bytes() == theirs.read_bytes()
            if same[module]:
                st = ours.stat()
                os.utime(theirs, ns=(st.st_atime_ns, st.st_mtime_ns))
        if same[module]:
            target = cache / locator.get_suitable_cache_subpath(str(installed / module))
            target.mkdir(parents=True, exist_ok=True)
            shutil.copy2(cached, target / cached.name)


def _checked(cmd: list[str | Path], **kwargs) -> subprocess.CompletedProcess:
    r = subprocess.run(
        [str(c) for c in cmd], capture_output=True, text=True, timeout=TIMEOUT, **kwargs
    )
    assert r.returncode == 0, f"{cmd}:\n{r.stdout}\n{r.stderr}"
    return r


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Installed:
    tmp = tmp_path_factory.mktemp("install")
    # pip builds in the source folder (build/, *.egg-info): build from a copy of what the
    # wheel is made of, so that the checkout stays as it is
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy2(ROOT / name, src / name)
    shutil.copytree(
        ROOT / "pemn_datagen",
        src / "pemn_datagen",
        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"),
    )
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("PYTHON", "VIRTUAL_ENV", "NUMBA_CACHE_DIR"))}  # fmt: skip
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    env["XDG_CACHE_HOME"] = str(tmp / "cache")  # the user's cache folder, numba's in it
    pip = [sys.executable, "-m", "pip"]
    _checked([*pip, "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-w", tmp / "dist",
              src], env=env)  # fmt: skip
    (wheel,) = (tmp / "dist").glob("pemn_datagen-*.whl")

    venv = tmp / "venv"
    _checked([sys.executable, "-m", "venv", "--without-pip", venv], env=env)
    python = venv / "bin" / "python"
    # installed before the .pth below exists: pip sees an empty environment and touches
    # nothing outside it
    _checked([*pip, "--python", python, "install", "--no-deps", "--no-index", wheel], env=env)
    code = "import sysconfig; print(sysconfig.get_path('purelib'))"
    site = Path(_checked([python, "-c", code], env=env).stdout.strip())
    ours = sorted({sysconfig.get_path("purelib"), sysconfig.get_path("platlib")})
    (site / "_third_party.pth").write_text("".join(f"{p}\n" for p in ours))
    _share_compiled_kernels(site / "pemn_datagen", tmp / "cache" / "pemn-datagen" / "numba")

    cwd = tmp / "elsewhere"
    cwd.mkdir()
    return Installed(wheel, venv, python, venv / "bin" / "pemn-datagen", cwd, env, site)


def test_the_wheel_holds_every_file_of_the_package_and_the_license(installed: Installed):
    """Every file of the package folder, modules and the files they read (the packaged specs,
    templates, ...), is in the wheel: a data file missing from ``package-data`` fails here."""
    with zipfile.ZipFile(installed.wheel) as whl:
        names = set(whl.namelist())
        info = f"pemn_datagen-{pemn_datagen.__version__}.dist-info"
        metadata = whl.read(f"{info}/METADATA").decode()
    package = ROOT / "pemn_datagen"
    ours = {
        p.relative_to(ROOT).as_posix()
        for p in package.rglob("*")
        if p.is_file() and "__pycache__" not in p.parts
    }
    assert ours - names == set()
    assert {f"pemn_datagen/specs/{name}.yaml" for name in spec_names()} <= names
    assert f"{info}/licenses/LICENSE" in names
    assert "License-Expression: MIT" in metadata.splitlines()
    assert f"Version: {pemn_datagen.__version__}" in metadata.splitlines()


def test_the_installed_command_runs_from_any_directory(installed: Installed):
    r = installed.run(installed.command, "--version")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"pemn-datagen {pemn_datagen.__version__}"

    r = installed.run(installed.command, "validate", "level1-6")
    assert r.returncode == 0, r.stderr
    want = load_spec(ROOT / "specs" / "level1-6.yaml").spec_hash()
    assert r.stdout.startswith("level1-6: ok (6 levels") and f"spec hash {want}" in r.stdout

    r = installed.run(installed.command, "validate", "no-such-spec")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "level1-6" in r.stderr and "smoke" in r.stderr and len(r.stderr.splitlines()) == 1


# Run by the new environment's Python with the built dataset as its argument; prints one JSON
# line of what it found.
LIBRARY_USE = """
import json, sys
from importlib import metadata

import gymnasium
import numpy as np

import pemn_datagen
from pemn_datagen.config import DEFAULT_SPEC_PATH
from pemn_datagen.data.loaders import TrajectoryWindows
from pemn_datagen.envs import highway, narrow_road_v0

out = {"file": pemn_datagen.__file__, "default_spec": str(DEFAULT_SPEC_PATH),
       "version": metadata.version("pemn-datagen")}

env = narrow_road_v0.parallel_env(level=1)
obs, infos = env.reset(seed=0)
out["pz_agents"] = list(env.agents)
for _ in range(5):
    obs, rew, term, trunc, infos = env.step(
        {a: env.action_space(a).sample() for a in env.agents})
out["pz_ok"] = all(o.shape == env.observation_space(a).shape and np.isfinite(o).all()
                   for a, o in obs.items()) and len(obs) > 0

genv = gymnasium.make(highway.ENV_ID, config={"level": 1, "seed": 5})
gobs, info = genv.reset(seed=5)
out["hw_map_seed"] = info["map_seed"]
for _ in range(3):
    gobs, reward, terminated, truncated, info = genv.step(genv.action_space.sample())
out["hw_ok"] = bool(gobs.shape == genv.observation_space.shape and np.isfinite(gobs).all())
genv.close()

ds = TrajectoryWindows(sys.argv[1], history=10, future=30)
batch = next(iter(ds.dataloader(batch_size=16, shuffle=False)))
out["windows"] = len(ds)
out["batch"] = [batch.batch_size, *batch.history.shape[1:]]
out["current_valid"] = bool(batch.history_valid[:, -1].all())
print(json.dumps(out))
"""


def test_the_installed_library_runs_the_environments_and_a_loader(installed, built):
    from pemn_datagen.data.loaders import STATE_FEATURES, TrajectoryWindows
    from pemn_datagen.sim.engine import map_seed

    r = installed.run(installed.python, "-c", LIBRARY_USE, built)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    package = (installed.venv / "lib").resolve()
    assert Path(out["file"]).resolve().is_relative_to(package), out["file"]
    assert Path(out["default_spec"]).resolve().is_relative_to(package), out["default_spec"]
    assert out["version"] == pemn_datagen.__version__
    assert out["pz_agents"] == ["left_0", "right_0"] and out["pz_ok"]
    assert out["hw_ok"] and out["hw_map_seed"] == map_seed("train", 5, 0)
    assert out["windows"] == len(TrajectoryWindows(built, history=10, future=30)) > 0
    assert out["batch"] == [16, 10, len(STATE_FEATURES)] and out["current_valid"]


def test_an_uninstall_leaves_nothing_that_shadows_the_next_install(installed, built):
    """The kernels an installed package compiles are cached outside it (the user's cache
    folder), so an uninstall removes the whole package folder: nothing is left to shadow an
    editable install that comes after."""
    pip = [sys.executable, "-m", "pip", "--python", installed.python]
    r = installed.run(installed.python, "-c", LIBRARY_USE, built)  # compiles or loads kernels
    assert r.returncode == 0, r.stderr
    package = installed.site / "pemn_datagen"
    assert sorted(package.rglob("*.nb[ic]")) == []
    cache = Path(installed.env["XDG_CACHE_HOME"]) / "pemn-datagen" / "numba"
    assert any(cache.rglob("*.nbi")) and any(cache.rglob("*.nbc"))
    try:
        _checked([*pip, "uninstall", "--yes", "pemn-datagen"], env=installed.env)
        assert not package.exists(), sorted(package.rglob("*"))[:10]
    finally:
        _checked([*pip, "install", "--no-deps", "--no-index", installed.wheel], env=installed.env)
        _share_compiled_kernels(package, cache)
    r = installed.run(installed.command, "validate", "smoke")
    assert r.returncode == 0, r.stderr


def test_importing_the_package_leaves_the_environment_alone():
    code = (
        "import json, os; before = dict(os.environ)\n"
        "import pemn_datagen, pemn_datagen.cli, pemn_datagen.config\n"
        "print(json.dumps(sorted(set(os.environ.items()) ^ set(before.items()))))"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith(("OMP_", "PYTHON"))}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       cwd=ROOT, timeout=TIMEOUT)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == []
