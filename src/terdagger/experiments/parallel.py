"""Running independent rollouts in parallel: worker processes on this machine, or a Ray cluster.

``parallel_map(fn, jobs, workers, backend)`` yields ``fn(job)`` in job order. ``fn`` must be a module-level
function (picklable); workers cache environments and policies between jobs (``worker_cache``).

* ``process`` (default): ``workers`` <= 1 runs in this process; otherwise a pool of worker processes started
  through a *forkserver*, never forked from the caller. A caller that has rendered holds an EGL context and
  llvmpipe threads; a child forked from it inherits locks whose holders do not exist there and blocks in its
  first render. The forkserver is a fresh interpreter that has imported the rollout code but made no GL
  context, and each worker builds its own environments and renderers. The pool is kept for the process's
  life, so its workers' caches serve every later call with the same number of workers. As with Python's
  spawn start method, a script that asks for workers must do so under ``if __name__ == "__main__":``: each
  worker imports the script's module.
* ``ray``: tasks on a Ray cluster — the one in ``RAY_ADDRESS`` if set, else a local instance with
  ``workers`` CPUs (``pip install terdagger[ray]``). Each task asks for one CPU.
"""

from __future__ import annotations

import faulthandler
import multiprocessing
import multiprocessing.util
import os
import signal
import sys
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

BACKENDS = ("process", "ray")
# imported once in the forkserver, so each worker starts with them loaded; none of them makes a GL context
PRELOAD = ("numpy", "torch", "mujoco", "terdagger.experiments.evaluate", "terdagger.experiments.detection")

_POOLS: dict[int, ProcessPoolExecutor] = {}


def parallel_map(fn: Callable, jobs: Iterable, workers: int = 1, backend: str = "process") -> Iterator:
    jobs = list(jobs)
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
    if backend == "ray":
        yield from _ray_map(fn, jobs, workers)
        return
    if workers <= 1 or len(jobs) <= 1:
        for j in jobs:
            yield fn(j)
        return
    try:
        yield from worker_pool(workers).map(fn, jobs)
    except BrokenProcessPool:
        shutdown_pools()  # a worker died (killed, out of memory): the next call starts a fresh pool
        raise


def worker_pool(workers: int) -> ProcessPoolExecutor:
    """The kept pool of ``workers`` processes, started on first use from a forkserver."""
    pool = _POOLS.get(workers)
    if pool is None:
        if not _POOLS:
            # A process started by multiprocessing (a `reproduce --jobs 2` stage worker) joins its child processes
            # when it exits, before the interpreter shuts the pools down: the kept pool's idle workers would be
            # waited for forever. Finalizers run first, so this one shuts the pools down in time.
            multiprocessing.util.Finalize(None, shutdown_pools, exitpriority=100)  # before the pools' own queues close
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(list(PRELOAD))
        pool = _POOLS[workers] = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=stacks_on_signal)
    return pool


def stacks_on_signal() -> None:
    """``kill -USR1 PID`` prints every thread's Python stack of this process to its stderr and lets it go on:
    where a run that stopped making progress waits. Registered by the CLI and in every worker process."""
    if not hasattr(signal, "SIGUSR1"):
        return
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):  # a captured stderr (tests, notebooks): the process's own
        fd = 2
    faulthandler.register(signal.SIGUSR1, file=fd, all_threads=True)


def shutdown_pools() -> None:
    """Stop every kept worker pool (their caches go with them)."""
    while _POOLS:
        _, pool = _POOLS.popitem()
        pool.shutdown(wait=True, cancel_futures=True)


def file_fingerprint(path: str | Path) -> tuple[str, int, int]:
    """``(path, size, mtime_ns)``: what a cache keyed by a checkpoint file sees change when it is rewritten."""
    st = os.stat(path)
    return str(path), st.st_size, st.st_mtime_ns


def ray_init(num_cpus: int):
    """Ray, connected (once per process): to the cluster in ``RAY_ADDRESS`` if set, else to a local instance with
    ``num_cpus`` CPUs; a connection made before (``ray.init`` by the caller) is kept. Returns the ``ray`` module."""
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise RuntimeError("the ray backend needs Ray: pip install 'terdagger[ray]'") from exc
    if not ray.is_initialized():
        address = os.environ.get("RAY_ADDRESS")
        if address:
            ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
        else:
            ray.init(num_cpus=max(1, num_cpus), ignore_reinit_error=True, log_to_driver=False, include_dashboard=False)
    return ray


def _ray_map(fn: Callable, jobs: list, workers: int) -> Iterator:
    ray = ray_init(workers)
    remote = ray.remote(num_cpus=1)(fn)
    refs = [remote.remote(j) for j in jobs]
    for ref in refs:
        yield ray.get(ref)
