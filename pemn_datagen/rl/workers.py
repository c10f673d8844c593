"""The thread settings of a worker (a process of the local pool or a Ray task), and the Ray
connection that the population and the rollouts share."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import contextmanager

from ..io import environ


def limit_threads(n: int) -> None:
    """torch's and numba's thread counts in this process (numba's at most the team it
    started with, ``NUMBA_NUM_THREADS``)."""
    import numba
    import torch

    torch.set_num_threads(n)
    numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))


def start_worker(threads: int) -> None:
    """A local pool worker's start: ``limit_threads``, and exit when the process that
    started it is gone. A pool's workers outlive a parent killed with SIGTERM (or SIGKILL):
    they would go on training and writing into the output directory after the command that
    owns it has ended, and a rerun would race them."""
    import threading
    import time

    parent = os.getppid()  # first: the imports below take seconds

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:  # re-parented: the pool's process has ended
                os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()
    limit_threads(threads)


def worker_env(threads: int) -> dict[str, str]:
    """The environment a worker process must start with. numba launches its OpenMP
    team of NUMBA_NUM_THREADS threads (default: every core) on its first parallel kernel,
    whatever ``set_num_threads`` says later, and the idle team spins after every engine
    step, starving torch's policy inference in the same process: one level-3 shard, 200
    episodes, inference 2.3 s with the default team of 2, 0.37 s with NUMBA_NUM_THREADS=1."""
    n = str(threads)
    return {"NUMBA_NUM_THREADS": n, "OMP_NUM_THREADS": n, "MKL_NUM_THREADS": n}


def ray_env(threads: int) -> dict[str, str]:
    """A Ray task's environment: ``worker_env``'s, and this process's OpenMP wait policy
    (passive unless set: see ``pemn_datagen.cli.main``), which a node started with ``ray
    start`` in another shell would not have."""
    return worker_env(threads) | {"OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "PASSIVE")}


@contextmanager
def process_pool(workers: int, threads: int) -> Iterator[ProcessPoolExecutor]:
    """A pool of ``workers`` spawned processes, each started with ``worker_env(threads)`` and
    ``start_worker(threads)``; shut down (running work let finish, queued work cancelled)
    when the block ends."""
    import multiprocessing as mp

    # the pool starts its processes on the first submit: the environment stays set for the
    # whole block, so that every one of them inherits it
    with environ(worker_env(threads)):
        pool = ProcessPoolExecutor(
            workers, mp_context=mp.get_context("spawn"), initializer=start_worker,
            initargs=(threads,),
        )  # fmt: skip
        try:
            yield pool
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def map_calls(
    pool: ProcessPoolExecutor | None,
    fn: Callable,
    calls: Sequence[tuple],
    on_done: Callable[[int, object], None] | None = None,
) -> list:
    """``fn(*c)`` for each of ``calls`` on ``pool`` (in this process, in order, when None);
    the results in the order of ``calls``, and ``on_done(i, result)`` as each call ends. The
    first failure raises (the pool's owner cancels what is still queued)."""
    results: list = [None] * len(calls)
    if pool is None:
        for i, c in enumerate(calls):
            results[i] = fn(*c)
            if on_done:
                on_done(i, results[i])
        return results
    futures = {pool.submit(fn, *c): i for i, c in enumerate(calls)}
    pending = set(futures)
    while pending:
        done, pending = wait(pending, return_when=FIRST_COMPLETED)
        for f in done:
            i = futures[f]
            results[i] = f.result()
            if on_done:
                on_done(i, results[i])
    return results


class RayUnavailable(RuntimeError):
    """``--executor ray`` without Ray installed, or with a cluster that refuses this client."""


# what a user of a cluster with token authentication (Ray's default from 2.61) must do
TOKEN_HINT = (
    "copy the head node's token (`ray get-auth-token` there) to ~/.ray/auth_token on this "
    "machine, or to a file that RAY_AUTH_TOKEN_PATH names, and start every node and this "
    "build with the same RAY_AUTH_MODE"
)


@contextmanager
def ray_session(cpus: int | None, address: str | None) -> Iterator[object]:
    """The ``ray`` module, connected: to the cluster at ``address`` (``HOST:PORT``), else to a
    local Ray instance with ``cpus`` CPUs; one already connected is used as it is and left
    connected, one started here is shut down after the block. A cluster with token
    authentication is joined with the token Ray finds (``RAY_AUTH_TOKEN``,
    ``RAY_AUTH_TOKEN_PATH`` or ``~/.ray/auth_token``); without it, ``RayUnavailable`` says
    how to give it one."""
    try:
        import ray
    except ImportError:
        raise RayUnavailable("--executor ray: Ray is not installed (pip install 'ray')") from None
    started = False
    if not ray.is_initialized():
        if address:
            try:
                ray.init(address=address, include_dashboard=False, log_to_driver=False)
            except ray.exceptions.AuthenticationError:
                raise RayUnavailable(
                    f"--address {address}: the Ray cluster requires an authentication token "
                    f"and this client has none that it accepts: {TOKEN_HINT}"
                ) from None
            except ConnectionError as err:
                raise RayUnavailable(f"--address {address}: no Ray cluster there ({err})") from None
        else:
            ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False)
        started = True
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()
