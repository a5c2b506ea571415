"""Running independent rollouts in parallel: worker processes on this machine, or a Ray cluster.

``parallel_map(fn, jobs, workers, backend)`` yields ``fn(job)`` in job order. ``fn`` must be a module-level
function (picklable); workers cache environments and policies between jobs.

* ``process`` (default): ``workers`` <= 1 runs in this process; otherwise a ``ProcessPoolExecutor``.
* ``ray``: tasks on a Ray cluster — the one in ``RAY_ADDRESS`` if set, else a local instance with
  ``workers`` CPUs (``pip install terdagger[ray]``). Each task asks for one CPU.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor

BACKENDS = ("process", "ray")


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
    with ProcessPoolExecutor(max_workers=workers) as pool:
        yield from pool.map(fn, jobs)


def _ray_map(fn: Callable, jobs: list, workers: int) -> Iterator:
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise RuntimeError("the ray backend needs Ray: pip install 'terdagger[ray]'") from exc
    if not ray.is_initialized():
        address = os.environ.get("RAY_ADDRESS")
        if address:
            ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
        else:
            ray.init(num_cpus=max(1, workers), ignore_reinit_error=True, log_to_driver=False,
                     include_dashboard=False)
    remote = ray.remote(num_cpus=1)(fn)
    refs = [remote.remote(j) for j in jobs]
    for ref in refs:
        yield ray.get(ref)
