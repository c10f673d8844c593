"""The population on every executor gives the same bytes: jobs side by side on this machine
(``--jobs 2``) as one at a time, and a build on a real two-node Ray cluster (``ray start``,
one CPU a node, with token authentication) as a local build."""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

import ray

from pemn_datagen.rl.jobs import plan
from pemn_datagen.rl.population import train_population

ROOT = Path(__file__).resolve().parents[2]
SMOKE = ROOT / "specs" / "smoke.yaml"
RAY = Path(sys.executable).with_name("ray")


def data_hashes(root: Path) -> dict[str, str]:
    """sha256 of every checkpoint, clone record and shard file (tables, MCAP, shard records)
    by relative path; training curves, job.json and the manifest hold wall-clock timings."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        top = rel.split("/")[0]
        keep = top in ("steps", "agents", "episodes", "maps", "mcap", "shards") or (
            top == "population" and (p.suffix == ".pt" or p.name == "bc.json")
        )
        if p.is_file() and keep:
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def test_jobs_side_by_side_equal_one_at_a_time(smoke, tmp_path):
    jobs = plan(smoke, [1])
    seen: list[tuple[int, int]] = []  # (running, waiting) at every change
    one = train_population(smoke, tmp_path / "one", jobs)
    two = train_population(smoke, tmp_path / "two", jobs, workers=2,
                           on_progress=lambda p: seen.append((p.running, p.waiting)))  # fmt: skip
    assert one.keys() == two.keys() and len(one) == len(jobs)
    assert data_hashes(tmp_path / "one") == data_hashes(tmp_path / "two")
    assert len(data_hashes(tmp_path / "one")) == len(jobs) + 4  # and 2 clones: .pt + bc.json
    assert max(r for r, _ in seen) == 2  # the two clones, then the base beside a baseline
    assert seen[-1] == (0, 0)


def test_a_killed_side_by_side_build_resumes_to_the_same_bytes(built, tmp_path):
    """SIGKILL a ``build --jobs 2`` (its processes and workers) once jobs have finished,
    rerun it: the same files as the uninterrupted one-at-a-time build."""
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "pemn_datagen.cli", "build", str(SMOKE), "--level", "1",
           "--jobs", "2", "--workers", "2", "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
    try:
        while proc.poll() is None and len(list(out.glob("population/level=1/*/job.json"))) < 3:
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL  # killed, not finished
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    want = {k: v for k, v in data_hashes(built).items() if "level=1/" in k or "level-1/" in k}
    assert data_hashes(out) == want


def _free_ports(n: int) -> list[int]:
    with ExitStack() as stack:
        socks = [stack.enter_context(socket.socket()) for _ in range(n)]
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]


def _ray_start(temp: Path, ports: list[int], head: int | None) -> list[str]:
    """``ray start`` of a one-CPU node with every port fixed: the head (``head`` None) or a
    node joining the head at port ``head``."""
    node_mgr, obj_mgr, agent_http, agent_grpc, metrics, renv, gcs, *workers = ports
    cmd = [str(RAY), "start", "--num-cpus=1", f"--temp-dir={temp}", "--disable-usage-stats",
           f"--node-manager-port={node_mgr}", f"--object-manager-port={obj_mgr}",
           f"--dashboard-agent-listen-port={agent_http}",
           f"--dashboard-agent-grpc-port={agent_grpc}", f"--metrics-export-port={metrics}",
           f"--runtime-env-agent-port={renv}",
           "--worker-port-list=" + ",".join(map(str, workers))]  # fmt: skip
    if head is None:
        return cmd + ["--head", "--node-ip-address=127.0.0.1", f"--port={gcs}",
                      "--include-dashboard=false"]  # fmt: skip
    return cmd + [f"--address=127.0.0.1:{head}"]


def _wait_for_nodes(head: int, n: int, env: dict, nodes: list[subprocess.Popen], temp: Path):
    """Until ``n`` nodes are alive at ``head``; a node that exits, or a cluster that is not
    up within two minutes, fails with the Ray version and the nodes' own logs."""
    code = (f"import ray, time; ray.init(address='127.0.0.1:{head}', log_to_driver=False)\n"
            "for _ in range(120):\n"
            f"    if sum(x['Alive'] for x in ray.nodes()) >= {n}: break\n"
            "    time.sleep(0.5)\n"
            "else: raise SystemExit('the nodes did not join')\n")  # fmt: skip
    probe = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True, env=env)  # fmt: skip
    deadline = time.monotonic() + 120
    while probe.poll() is None:
        dead = [i for i, p in enumerate(nodes) if p.poll() is not None]
        if dead or time.monotonic() > deadline:
            probe.kill()
            probe.wait()
            why = f"node {dead[0]} exited" if dead else "not up within 120 s"
            raise AssertionError(f"Ray {ray.__version__} could not start a cluster ({why}):\n"
                                 + _logs(temp, probe.stdout.read()))  # fmt: skip
        time.sleep(0.2)
    if probe.returncode != 0:
        raise AssertionError(f"Ray {ray.__version__}: no client could join the cluster:\n"
                             + _logs(temp, probe.stdout.read()))  # fmt: skip


def _logs(temp: Path, client: str) -> str:
    starts = "".join(f"--- {p.name}\n{p.read_text()[-1500:]}" for p in sorted(temp.glob("*.log")))
    return f"{starts}--- client\n{client[-1500:]}"


def _token(temp: Path) -> Path:
    """A token of the cluster's own, made by Ray as the README tells a user to (``ray
    get-auth-token --generate``, with this test's folder as its home rather than the user's),
    readable by its owner only."""
    r = subprocess.run([str(RAY), "get-auth-token", "--generate"], capture_output=True,
                       text=True, env=os.environ | {"HOME": str(temp), "RAY_AUTH_MODE": "token"},
                       timeout=60)  # fmt: skip
    assert r.returncode == 0, f"Ray {ray.__version__}: {r.stderr[-2000:]}"
    path = temp / ".ray" / "auth_token"
    path.chmod(0o600)  # Ray 2.61 writes it so; 2.52 leaves it readable by all
    assert len(path.read_text().strip()) >= 32
    return path


def _stop(nodes: list[subprocess.Popen], temp: Path) -> None:
    """End the nodes this test started, and nothing else: each ``ray start --block`` and its
    process group, then any process of theirs that left it (named by the nodes' temp dir)."""
    for proc in nodes:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(proc.pid, sig)
                proc.wait(timeout=20)
                break
            except (ProcessLookupError, subprocess.TimeoutExpired):
                continue
    for d in Path("/proc").iterdir():
        try:
            if d.name.isdigit() and str(temp) in (d / "cmdline").read_bytes().decode(
                errors="replace"
            ):
                os.kill(int(d.name), signal.SIGKILL)
        except (OSError, ProcessLookupError):
            pass


def test_build_on_a_two_node_ray_cluster_equals_a_local_build(built, tmp_path):
    # Ray's socket paths lie below its temp dir and must stay under the 107 characters of a
    # Unix socket address: pytest's tmp path is too deep, so the nodes' dirs are short ones
    # of this test's own, removed after it
    temp = Path(tempfile.mkdtemp(prefix="rt", dir="/tmp"))
    base = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH")}
    base["RAY_USAGE_STATS_ENABLED"] = "0"
    # every node and the build's client: token authentication on, with the cluster's token
    env = base | {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(_token(temp))}
    head_ports, node_ports = _free_ports(15), _free_ports(15)
    head = head_ports[6]
    nodes: list[subprocess.Popen] = []
    try:
        for cmd in (_ray_start(temp / "h", head_ports, None),
                    _ray_start(temp / "n", node_ports, head)):  # fmt: skip
            log = open(temp / f"start-{len(nodes)}.log", "w")  # noqa: SIM115 (closed by exit)
            nodes.append(subprocess.Popen(cmd + ["--block"], stdout=log, stderr=log, env=env,
                                          start_new_session=True))  # fmt: skip
            if len(nodes) == 1:
                _wait_for_nodes(head, 1, env, nodes, temp)
        _wait_for_nodes(head, 2, env, nodes, temp)
        out = tmp_path / "ds"
        # one level: its ten jobs and shards cross both nodes as the whole spec's would
        cmd = [sys.executable, "-m", "pemn_datagen.cli", "build", str(SMOKE), "--out", str(out),
               "--level", "1", "--executor", "ray", "--address", f"127.0.0.1:{head}"]  # fmt: skip
        # a client without the token is refused in one line that says how to get it, and
        # writes nothing
        bare = base | {"RAY_AUTH_MODE": "token", "HOME": str(temp / "stranger")}
        r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=bare, timeout=300)
        assert r.returncode != 0 and "Traceback" not in r.stderr, r.stderr[-3000:]
        assert "authentication token" in r.stderr and "RAY_AUTH_TOKEN_PATH" in r.stderr
        assert not any(p.name.endswith(".pt") for p in out.rglob("*"))
        r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)
        assert r.returncode == 0, r.stderr[-3000:]
        want = {k: v for k, v in data_hashes(built).items() if "level=1/" in k or "level-1/" in k}
        assert len([k for k in want if k.endswith(".pt")]) == 10
        assert data_hashes(out) == want
        # a rerun on the cluster trains nothing and rebuilds no shard
        r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
        assert r.returncode == 0, r.stderr[-3000:]
        assert "started" not in r.stderr and "rebuilding" not in r.stderr, r.stderr[-3000:]
        assert data_hashes(out) == want
    finally:
        _stop(nodes, temp)
        shutil.rmtree(temp, ignore_errors=True)
