"""Forked worker processes, one module for all of them: the local task pool
(:mod:`gapperc.parallel`) and the vector env's and the rollout's workers (:mod:`gapperc.sim.vector`,
:mod:`gapperc.learn.rollout`). Every worker dies with its parent, however the parent dies
(``kill -9`` included: ``PR_SET_PDEATHSIG``), and leaves Ctrl-C and SIGTERM to the parent, which
closes its workers."""
from __future__ import annotations

import signal


def worker_setup() -> None:
    """In a freshly forked worker: the kernel kills it when its parent dies; Ctrl-C is ignored (the
    parent handles it and closes the workers) and SIGTERM ends it quietly."""
    import ctypes

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the parent's close still ends the workers
        pass
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _run_worker(target, conn, *args) -> None:
    worker_setup()
    target(conn, *args)


def start_workers(target, args: list[tuple]) -> tuple[list, list]:
    """One forked daemon process per tuple of ``args``, running ``target(conn, *a)`` on its end of a
    pipe; returns the parent's ends and the processes (stop them with :func:`stop_workers`)."""
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    conns, procs = [], []
    for a in args:
        ours, theirs = ctx.Pipe()
        p = ctx.Process(target=_run_worker, args=(target, theirs, *a), daemon=True)
        p.start()
        conns.append(ours)
        procs.append(p)
    return conns, procs


def requests(conn):
    """In a worker: the parent's (command, argument) pairs, until it sends ``close`` or is gone."""
    while True:
        try:
            cmd, arg = conn.recv()
        except EOFError:
            return
        if cmd == "close":
            return
        yield cmd, arg


def stop_workers(conns: list, procs: list) -> None:
    """Tell every worker to close and wait for it; one still busy after 5 s (its result no longer
    wanted, after a Ctrl-C mid-step) is terminated."""
    for c in conns:
        try:
            c.send(("close", None))
        except (BrokenPipeError, OSError):
            pass
    for p in procs:
        p.join(timeout=5)
        if p.is_alive():
            p.terminate()
            p.join()
