"""Running the population graph (``rl.graph``): a node starts as soon as its dependencies
are done, longest remaining chain first, on one of three executors: this process, one
node at a time; a local pool of processes, side by side; or Ray tasks on a cluster. Each
worker starts with ``workers.worker_env`` of ``training.threads`` and runs a node as a pure
function of (spec, node), so the checkpoints do not depend on the executor."""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, wait
from dataclasses import dataclass
from pathlib import Path

from ..config import Spec
from .graph import Node
from .workers import limit_threads, process_pool, ray_env

Runner = Callable[..., dict]  # (spec or its dict, root, node[, on_iter]) -> result


@dataclass(frozen=True)
class Progress:
    """Where the population stands, after ``node`` changed ``status`` (started, trained,
    fitted, skipped (done))."""

    node: Node
    status: str
    done: int
    running: int
    waiting: int
    total: int
    eta_s: float | None  # None until a node of each kind still to run has been timed

    def line(self) -> str:
        """``level 1 pemn-base: trained (2 running, 30 waiting, eta 12m05s)``."""
        level, name = self.node.name.split("/", 1)
        eta = "?" if self.eta_s is None else _duration(self.eta_s)
        return (f"level {level.split('=')[1]} {name}: {self.status} ({self.running} running, "
                f"{self.waiting} waiting, eta {eta})")  # fmt: skip


def _duration(seconds: float) -> str:
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


class InProcess:
    """One node at a time in this process (``on_iter`` sees every PPO iteration)."""

    slots = 1

    def __init__(self, spec: Spec, root: Path, runner: Runner, on_iter=None):
        self.spec, self.root, self.runner, self.on_iter = spec, root, runner, on_iter
        self._todo: dict[int, Node] = {}

    def submit(self, node: Node) -> int:
        self._todo[id(node)] = node
        return id(node)

    def wait(self, handles: list) -> list[tuple[object, dict]]:
        h = handles[0]
        return [(h, self.runner(self.spec, self.root, self._todo.pop(h), self.on_iter))]

    def close(self) -> None:
        pass


class LocalPool:
    """Up to ``jobs`` nodes side by side, each in a process of its own (spawned with
    ``worker_env(threads)``)."""

    def __init__(self, spec: Spec, root: Path, runner: Runner, jobs: int, threads: int):
        self.slots = jobs
        self.spec_dict, self.root, self.runner = spec.model_dump(mode="json"), str(root), runner
        self._pool = process_pool(jobs, threads)  # open until close
        self.pool = self._pool.__enter__()

    def submit(self, node: Node):
        return self.pool.submit(self.runner, self.spec_dict, self.root, node)

    def wait(self, handles: list) -> list[tuple[object, dict]]:
        done, _ = wait(handles, return_when=FIRST_COMPLETED)
        return [(f, f.result()) for f in done]

    def close(self) -> None:
        self._pool.__exit__(None, None, None)


class RayTasks:
    """Every ready node as a Ray task of ``num_cpus = threads`` with ``worker_env(threads)``:
    the cluster decides how many run at once. Every node must see ``root``."""

    slots = None

    def __init__(self, ray, spec: Spec, root: Path, runner: Runner, threads: int):
        self.ray = ray
        opts = {"num_cpus": threads, "runtime_env": {"env_vars": ray_env(threads)},
                "max_retries": 0}  # fmt: skip
        self.task = ray.remote(**opts)(_ray_node)
        self.spec_dict, self.root, self.runner, self.threads = (
            spec.model_dump(mode="json"), str(root), runner, threads)  # fmt: skip
        cpus = int(ray.cluster_resources().get("CPU", threads))
        self.parallel = max(1, cpus // threads)

    def submit(self, node: Node):
        return self.task.remote(self.runner, self.spec_dict, self.root, node, self.threads)

    def wait(self, handles: list) -> list[tuple[object, dict]]:
        done, _ = self.ray.wait(handles, num_returns=1)
        return [(r, self.ray.get(r)) for r in done]

    def close(self) -> None:
        pass


def _ray_node(runner: Runner, spec_dict: dict, root: str, node: Node, threads: int) -> dict:
    limit_threads(threads)  # the environment is worker_env's, set when the worker started
    return runner(spec_dict, root, node)


def run_graph(
    nodes: list[Node], root: Path, executor, on_progress: Callable[[Progress], None] | None = None
) -> dict[str, dict]:
    """Run every node not yet done (finished jobs are skipped, and a clone whose jobs are all
    finished is not needed), each once its dependencies are; returns name -> result
    (``rl.population.run_node``'s). The first node that fails stops the run (what is
    running is let finish, nothing new starts) and its error is raised."""
    results: dict[str, dict] = {}
    finished = {n.name for n in nodes if n.done(root)}
    needed = {d for n in nodes if n.name not in finished for d in n.deps}
    order = _critical_first(nodes)
    waiting = [n for n in order if n.name not in finished and (not n.is_clone or n.name in needed)]
    clock = _Clock(nodes, getattr(executor, "slots", None) or getattr(executor, "parallel", 1))
    running: dict[object, Node] = {}

    def report(node: Node, status: str) -> None:
        if on_progress:
            on_progress(Progress(node, status, len(results), len(running), len(waiting),
                                 len(nodes), clock.eta(waiting, running.values())))  # fmt: skip

    for n in order:
        if n.name in finished:
            results[n.name] = {"name": n.name, "status": "skipped (done)",
                               "dir": str(n.dir(root)), "seconds": 0.0}  # fmt: skip
            report(n, "skipped (done)")
        elif n.is_clone and n.name not in needed:
            results[n.name] = {"name": n.name, "status": "not needed", "dir": None,
                               "seconds": 0.0}  # fmt: skip
    try:
        while waiting or running:
            for n in [n for n in waiting if all(d in results for d in n.deps)]:
                if executor.slots is not None and len(running) >= executor.slots:
                    break
                waiting.remove(n)
                running[executor.submit(n)] = n
                clock.started(n)
                report(n, "started")
            if not running:  # cannot happen for a graph from rl.graph.population_graph
                raise RuntimeError(f"population: {waiting[0].name} waits on an unplanned node")
            for h, res in executor.wait(list(running)):
                n = running.pop(h)
                results[n.name] = res
                clock.finished(n, res)
                report(n, res["status"])
    finally:
        executor.close()
    return results


def _critical_first(nodes: list[Node]) -> list[Node]:
    """The nodes, those heading the heaviest remaining chain first (ties: plan order)."""
    children: dict[str, list[Node]] = {n.name: [] for n in nodes}
    for n in nodes:
        for d in n.deps:
            children[d].append(n)
    chain: dict[str, float] = {}
    for n in reversed(nodes):  # a node comes after its dependencies
        chain[n.name] = n.weight + max((chain[c.name] for c in children[n.name]), default=0.0)
    index = {n.name: i for i, n in enumerate(nodes)}
    return sorted(nodes, key=lambda n: (-chain[n.name], index[n.name]))


class _Clock:
    """The ETA: the seconds per unit of weight measured so far, per kind (clone fits, jobs),
    applied to what is left; the larger of the work divided among the parallel slots and
    the longest chain left."""

    def __init__(self, nodes: list[Node], parallel: int):
        self.parallel = max(1, parallel)
        self.by_name = {n.name: n for n in nodes}
        self.rate: dict[bool, list[float]] = {True: [0.0, 0.0], False: [0.0, 0.0]}
        self.t0: dict[str, float] = {}

    def started(self, node: Node) -> None:
        self.t0[node.name] = time.perf_counter()

    def finished(self, node: Node, res: dict) -> None:
        if res["status"] in ("trained", "fitted"):
            r = self.rate[node.is_clone]
            r[0] += time.perf_counter() - self.t0[node.name]
            r[1] += node.weight

    def _seconds(self, node: Node) -> float | None:
        secs, weight = self.rate[node.is_clone]
        if weight == 0:
            secs, weight = self.rate[not node.is_clone]
        return None if weight == 0 else node.weight * secs / weight

    def eta(self, waiting: list[Node], running) -> float | None:
        now = time.perf_counter()
        left: dict[str, float] = {}
        for n in list(running) + list(waiting):
            s = self._seconds(n)
            if s is None:
                return None
            if n.name in self.t0:
                s = max(0.0, s - (now - self.t0[n.name]))
            left[n.name] = s
        chain: dict[str, float] = {}
        for name, s in left.items():  # running first, then waiting in dependency order
            deps = [chain[d] for d in self.by_name[name].deps if d in chain]
            chain[name] = s + max(deps, default=0.0)
        return max(sum(left.values()) / self.parallel, max(chain.values(), default=0.0))
