"""A small scheduler over the stage graph: ready stages run side by side in ``jobs`` worker processes.

Each round it reads the ledger and finds, among the wanted stages and what they read, those not done whose inputs
are all done (``stages.Status``). An input whose files are gone is made again first (``stages.run_stage``
remakes it). Ready stages start by priority: the longest chain of stage costs still behind them, so the
critical path goes first. A stage another process is making (its lock held) is left to it and looked at again
later. With ``jobs=1`` stages run one after another in this process.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait

from terdagger.experiments.ledger import read_ledger
from terdagger.experiments.parallel import stacks_on_signal
from terdagger.experiments.stages import Graph, StageContext, Status, gone, held_elsewhere, run_stage

POLL_S = 2.0  # how often to look again while only other processes' stages are left


def priorities(graph: Graph, names: set[str]) -> dict[str, float]:
    """Per stage of ``names``: its cost plus the longest chain of costs among the stages of ``names`` after it."""
    after: dict[str, float] = {}
    for stage in reversed(list(graph)):
        if stage.name not in names:
            continue
        readers = [after[s.name] for s in graph if s.name in names and stage.name in s.needs and s.name in after]
        after[stage.name] = stage.cost + max(readers, default=0.0)
    return after


def _to_launch(graph: Graph, status: Status, wanted: set[str], busy: set[str]) -> tuple[list[str], bool]:
    """The stages to start now, and whether any wanted stage is left undone."""
    launch: list[str] = []

    def prepare(name: str) -> None:
        """``name`` to make: itself if its inputs are done and here, else the gone inputs to remake first."""
        stage = graph[name]
        if not all(status.done(n) for n in stage.needs):
            return
        lost = [n for n in stage.needs if gone(status.recorded[n])]
        if not lost:
            if name not in launch:
                launch.append(name)
            return
        for n in lost:
            prepare(n)

    left = False
    for name in graph.stages:
        if name in wanted and not status.done(name):
            left = True
            if name not in busy:
                prepare(name)
    return [n for n in launch if n not in busy], left


def progress(graph: Graph, status: Status, wanted: set[str], jobs: int = 1) -> str:
    """``"k/N stages done, ~T left"``: T from the seconds the finished stages took per unit of their declared
    cost, applied to the cost of those left and shared by ``jobs`` (a rough guide: costs are estimates)."""
    names = [n for n in graph.stages if n in wanted]
    done = [n for n in names if status.done(n)]
    text = f"{len(done)}/{len(names)} stages done"
    spent = sum(float(status.recorded[n].get("seconds") or 0.0) for n in done)
    cost_done = sum(graph[n].cost for n in done)
    if spent > 0 and cost_done > 0:
        left_s = spent / cost_done * sum(graph[n].cost for n in names if not status.done(n)) / max(jobs, 1)
        text += f", ~{left_s / 3600:.1f} h left" if left_s >= 3600 else f", ~{left_s / 60:.0f} min left"
    return text


def run_graph(
    graph: Graph,
    ctx: StageContext,
    wanted: Iterable[str] | None = None,
    jobs: int = 1,
    log: Callable[[str], None] = print,
) -> dict[str, str]:
    """Make every stage of ``wanted`` (default: all) and what it reads that is not done. Returns what each
    stage run did (``run_stage``). A stage that raises stops the run once the running ones have finished."""
    wanted = graph.ancestors(wanted if wanted is not None else graph.stages)
    prio = priorities(graph, wanted)
    happened: dict[str, str] = {}
    running: dict[Future, str] = {}
    pool = None
    if jobs > 1:
        import multiprocessing as mp

        pool = ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn"), initializer=stacks_on_signal)
    failure: BaseException | None = None
    try:
        while True:
            status = Status(graph, read_ledger(ctx.ledger)["stages"])
            busy = set(running.values())
            ready, left = _to_launch(graph, status, wanted, busy)
            if not left and not running:
                return happened
            if left and not ready and not running:
                raise RuntimeError(
                    "stages are left that nothing can make: "
                    + ", ".join(n for n in graph.stages if n in wanted and not status.done(n))
                )
            ready = [n for n in ready if not held_elsewhere(ctx, n)]
            ready.sort(key=lambda n: -prio.get(n, graph[n].cost))
            if failure is None:
                for name in ready[: max(0, jobs - len(running))]:
                    log(f"stage {name} ({progress(graph, status, wanted, jobs)})")
                    if pool is None:
                        t0 = time.perf_counter()
                        happened[name] = run_stage(graph[name], ctx)
                        log(f"stage {name}: {happened[name]} ({time.perf_counter() - t0:.0f} s)")
                        break  # look at the ledger again
                    running[pool.submit(run_stage, graph[name], ctx)] = name
            if pool is None:
                if not ready:
                    if not left:
                        return happened
                    time.sleep(POLL_S)  # another process is making what is left
                continue
            if not running:
                if failure is not None:
                    raise failure
                if not ready:
                    time.sleep(POLL_S)
                continue
            finished, _ = wait(list(running), timeout=POLL_S, return_when=FIRST_COMPLETED)
            for fut in finished:
                name = running.pop(fut)
                try:
                    happened[name] = fut.result()
                    log(f"stage {name}: {happened[name]}")
                except BaseException as exc:  # noqa: BLE001 (re-raised once the others finish)
                    log(f"stage {name} failed: {type(exc).__name__}: {exc}")
                    failure = failure or exc
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)


def critical_path(graph: Graph, seconds: dict[str, float]) -> dict:
    """The chain of stages whose summed seconds is longest (each stage starts after all it reads): what two
    cores cannot shorten. ``seconds``: per stage (missing: 0)."""
    finish: dict[str, float] = {}
    via: dict[str, str | None] = {}
    for stage in graph:
        before = max(stage.needs, key=lambda n: finish[n], default=None)
        finish[stage.name] = seconds.get(stage.name, 0.0) + (finish[before] if before else 0.0)
        via[stage.name] = before
    if not finish:
        return {"stages": [], "seconds": 0.0}
    end = max(finish, key=lambda n: finish[n])
    chain: list[str] = []
    n: str | None = end
    while n is not None:
        chain.append(n)
        n = via[n]
    return {"stages": chain[::-1], "seconds": finish[end]}
