"""Episodes spread over worker processes (`--workers N`), with outcomes that do not depend on N.

A simulated evaluation is a list of independent episodes (scenario, scene, repeat), each seeded
by its scene and repeat alone (`episode.evaluate_scenarios`). With N workers the episodes still to
play are dealt round-robin in their fixed order (episode k to worker k mod N); each worker is a
forked child of the evaluating process (it inherits the model and planner without pickling them)
that runs torch on its share of the cores (`torch.set_num_threads(cores // N)`), plays its
episodes in order and sends each finished outcome record back. The parent journals every outcome
as it arrives, so a stopped evaluation resumes with any N, and assembles the result in the fixed
order, so the per-object outcomes and the aggregates are those of N = 1 (`tests/test_workers.py`).

A worker that dies (a crash, a kill, the OOM killer) ends the evaluation with one line naming
the episode it was playing; the outcomes that arrived before are in the journal, nothing else is
written, and `--resume` plays the rest.

On the machines this was measured on (2 cores), the policy's small networks use a second thread
at about 1.5x, so two 1-thread workers play ~1.35x the episodes per hour of one 2-thread process
(`make bench`, policy.md "workers"); `auto` therefore runs one worker per usable core.
"""

from __future__ import annotations

import multiprocessing as mp
import multiprocessing.connection
import os
import traceback
from collections.abc import Callable, Sequence
from typing import Any

from shared.base.errors import UserError

AUTO = "auto"


def usable_cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def resolve_workers(workers: int | str, episodes: int) -> int:
    """The worker count for `--workers` (an integer >= 1, or `auto`: one per usable core), never more
    than there are episodes to play (at least 1)."""
    if workers == AUTO:
        n = usable_cores()
    elif isinstance(workers, int) and not isinstance(workers, bool) and workers >= 1:
        n = workers
    else:
        raise UserError(f"--workers must be an integer >= 1 or 'auto', got {workers!r}")
    return max(1, min(n, episodes))


def describe(workers: int) -> str:
    cores = usable_cores()
    return f"{workers} worker process(es), {max(1, cores // workers)} torch thread(s) each, on {cores} usable core(s)"


class WorkerDied(UserError):
    """A worker ended before it had sent all of its episodes' outcomes."""


def play_spread(
    todo: Sequence[Any],
    play: Callable[[Any], dict],
    workers: int,
    on_done: Callable[[Any, dict], None],
    name: Callable[[Any], str] = str,
) -> None:
    """Play every item of `todo` (`play(item)` -> a JSON-able record) in `workers` forked processes
    and hand each record to `on_done(item, record)` in this process as it arrives (order of arrival).
    With workers = 1 the items are played here, in order, and nothing is forked."""
    if workers <= 1 or len(todo) <= 1:
        for item in todo:
            on_done(item, play(item))
        return
    ctx = mp.get_context("fork")  # the children inherit the model and the planner; nothing is pickled
    threads = max(1, usable_cores() // workers)
    conns, procs = [], []
    for w in range(workers):
        share = list(range(w, len(todo), workers))
        parent_end, child_end = ctx.Pipe(duplex=False)
        proc = ctx.Process(
            target=_worker, args=(child_end, [todo[i] for i in share], share, play, threads), daemon=True
        )
        proc.start()
        child_end.close()
        conns.append(parent_end)
        procs.append(proc)
    try:
        _collect(conns, procs, todo, on_done, name)
    finally:
        for proc in procs:
            if proc.is_alive():
                proc.kill()
            proc.join()
        for conn in conns:
            conn.close()


def _collect(conns, procs, todo, on_done, name) -> None:
    """Receive the workers' messages until every pipe is closed; a worker gone with an episode
    unfinished (or a non-zero exit) raises `WorkerDied`."""
    workers = len(procs)
    playing: dict[int, int | None] = {w: None for w in range(workers)}
    open_conns = dict(enumerate(conns))
    while open_conns:
        for ready in multiprocessing.connection.wait(list(open_conns.values())):
            w = next(k for k, c in open_conns.items() if c is ready)
            try:
                kind, index, payload = open_conns[w].recv()
            except EOFError:
                del open_conns[w]
                procs[w].join()
                current = playing[w]
                if current is not None or procs[w].exitcode != 0:
                    where = name(todo[current]) if current is not None else "between episodes"
                    raise WorkerDied(
                        f"evaluation worker {w + 1} of {workers} died (exit code {procs[w].exitcode}) while playing "
                        f"{where}; the episodes finished before it are kept: run again with --resume to play the rest"
                    ) from None
                continue
            if kind == "start":
                playing[w] = index
            elif kind == "done":
                playing[w] = None
                on_done(todo[index], payload)
            else:  # "error": the episode raised; the same error as N = 1 would give, in one line
                raise UserError(f"evaluation worker {w + 1}: {name(todo[index])}: {payload}")


def _worker(conn, items: list, indices: list[int], play: Callable[[Any], dict], threads: int) -> None:
    import torch

    torch.set_num_threads(threads)
    try:
        for index, item in zip(indices, items, strict=True):
            conn.send(("start", index, None))
            try:
                record = play(item)
            except Exception as e:  # noqa: BLE001 - reported to the parent, which stops the evaluation
                detail = str(e).splitlines()[0] if str(e) else type(e).__name__
                if not isinstance(e, UserError):
                    traceback.print_exc()
                conn.send(("error", index, detail))
                return
            conn.send(("done", index, record))
    finally:
        conn.close()
