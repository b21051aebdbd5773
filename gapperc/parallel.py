"""Where pure tasks run: in this process, on a local process pool, or on a Ray cluster.

Episodes, trials and sweep points are pure functions of (shared inputs, item), so the backend
decides only where and how fast they run, never what they return. The shared, heavy inputs
(worlds, checkpoints, configs) go to ``init(*init_args)``, which runs once in every process that
runs tasks: they travel once per worker (fork) or once per cluster (Ray's object store), never
once per task. Results stream back as tasks finish; callers that write files write them in the
driver, so a cluster needs no storage shared with it.
"""
from __future__ import annotations

import logging
import os
import signal
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

from gapperc.choices import BackendKind
from gapperc.errors import ConfigError, GapperError

BACKENDS = tuple(k.value for k in BackendKind)
RAY_RETRIES = 3
"""Times Ray re-runs a task whose worker process died (killed, out of memory, node lost)."""
POLL_S = 0.02
"""How often the driver looks for finished Ray tasks."""
INSTALL_RAY = "--backend ray needs Ray: pip install 'gapperc[ray]'"


class ClusterError(GapperError):
    """A task that the cluster could not run to its end."""


@dataclass(frozen=True)
class Backend:
    """``kind`` "local": ``workers`` processes forked from this one (1: this process itself).
    ``kind`` "ray": Ray tasks on the cluster at ``address`` ("auto": the one running on this
    machine) or, without one, on a local Ray cluster of ``workers`` CPUs that lives as long as the
    run."""

    kind: str = "local"
    """Where the tasks run: local processes, or Ray tasks (pip install 'gapperc[ray]'); the same bytes either
    way."""
    workers: int = field(default=1, metadata={"min": 1})
    """Processes running the tasks (with --backend ray and no --address: the local Ray cluster's CPUs)."""
    address: str | None = None
    """--backend ray: the cluster's address (host:port of `ray start --head`, or 'auto') [default: a local Ray
    cluster for this run]."""

    def __post_init__(self):
        if self.kind not in BACKENDS:
            raise ConfigError(f"unknown backend {self.kind!r}; known: {', '.join(BACKENDS)}")
        if self.workers < 1:
            raise ConfigError(f"workers must be >= 1, got {self.workers}")
        if self.address is not None and self.kind != "ray":
            raise ConfigError("--address is the address of a Ray cluster; it needs --backend ray")


@contextmanager
def run_tasks(fn: Callable[[Any], Any], items: Iterable, backend: Backend, *,
              init: Callable[..., None] | None = None, init_args: tuple = ()) -> Iterator[Iterator[tuple[int, Any]]]:
    """``with run_tasks(...) as results``: ``results`` yields ``(position, fn(item))`` for every
    item, in the order tasks finish. ``fn`` and ``init`` are module-level functions (a cluster
    imports them by name). Leaving the block, however (an error, Ctrl-C, SIGTERM), stops the
    tasks still running, there and then."""
    results = _results(fn, list(items), backend, init, init_args)
    try:
        yield results
    finally:
        results.close()


def _results(fn, items, backend, init, init_args):
    if not items:
        return
    if backend.kind == "ray":
        yield from _run_ray(fn, items, backend, init, init_args)
    elif backend.workers == 1 or len(items) == 1:
        if init is not None:
            init(*init_args)
        yield from enumerate(map(fn, items))
    else:
        yield from _run_pool(fn, items, min(backend.workers, len(items)), init, init_args)


def _pool_worker(conn, fn, init, init_args) -> None:
    """A forked worker: runs ``init`` once, then ``fn`` on each ``(position, item)`` it is sent,
    and sends back ``(position, ok, result or exception)``. The kernel kills it when the driver
    dies, however it dies (``kill -9`` included), so no worker outlives its run; Ctrl-C and
    SIGTERM are the driver's to handle."""
    from gapperc.workers import worker_setup

    worker_setup()
    if init is not None:
        init(*init_args)
    while True:
        try:
            i, item = conn.recv()
        except EOFError:
            return
        try:
            conn.send((i, True, fn(item)))
        except Exception as err:  # noqa: BLE001 - the driver re-raises it
            conn.send((i, False, err))


def _run_pool(fn, items, workers, init, init_args):
    """One pipe per forked worker, each sent its next item when it returns one. Not a
    ``multiprocessing.Pool``: its ``terminate()`` sends the workers SIGTERM and joins them, and a
    worker whose exit waits (on a thread of its own, on a lock the signal caught it holding) hangs
    the driver for ever. Here leaving kills the workers outright; tasks are pure, so nothing of
    theirs is lost."""
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("fork")
    todo = iter(enumerate(items))
    procs, busy = {}, {}
    try:
        for _ in range(workers):
            conn, child = ctx.Pipe()
            p = ctx.Process(target=_pool_worker, args=(child, fn, init, init_args), daemon=True)
            p.start()
            child.close()
            procs[conn] = p
        for conn in procs:
            busy[conn] = next(todo)
            conn.send(busy[conn])
        while busy:
            for conn in wait(list(busy)):
                try:
                    i, ok, value = conn.recv()
                except EOFError:
                    procs[conn].join(1)
                    raise ClusterError(f"a worker process died (exit status {procs[conn].exitcode}) while it "
                                       f"ran task {busy[conn][0]}; out of memory?") from None
                del busy[conn]
                if not ok:
                    raise value
                pair = next(todo, None)
                if pair is not None:
                    busy[conn] = pair
                    conn.send(pair)
                yield i, value
    finally:
        for p in procs.values():
            p.kill()
        for conn, p in procs.items():
            p.join()
            conn.close()


_RAY_INIT: dict = {}
"""Per Ray worker process: the token of the run whose ``init`` last ran here."""


def _ray_task(fn, init, token, shared: list, item):
    """``shared`` holds the reference to ``init_args`` inside a list, so Ray does not fetch and
    unpickle them for every task, only where ``init`` has not run yet."""
    if init is not None and _RAY_INIT.get("token") != token:
        import ray

        init(*ray.get(shared[0]))
        _RAY_INIT["token"] = token
    return fn(item)


def _import_ray():
    try:
        import ray
    except ImportError:
        raise ConfigError(INSTALL_RAY) from None
    return ray


def _reachable(address: str) -> None:
    """A cluster address ``[ray://]host:port`` that nothing answers on fails here in seconds;
    ``ray.init`` would retry it for minutes."""
    import socket

    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if address == "auto" or not sep or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=5).close()
    except OSError as err:
        raise ClusterError(f"no Ray cluster answers at {address} ({err.strerror or err}); start one with "
                           f"`ray start --head` there, or leave out --address for a local one") from None


@contextmanager
def _stderr_held():
    """File descriptor 2 held in a temporary file for the block, written back if it succeeds and
    dropped if it raises: Ray's C++ core logs a refused connection (a wrong token) straight to
    stderr before the exception that becomes our one line."""
    sys.stderr.flush()
    saved = os.dup(2)
    ok = False
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        try:
            yield
            ok = True
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            if ok:
                held.seek(0)
                os.write(2, held.read())


def _connect(ray, backend: Backend) -> bool:
    """Join the cluster (or start a local one); True when this call started Ray here."""
    if ray.is_initialized():
        return False
    if backend.address is not None:
        _reachable(backend.address)
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # a cluster of ours reports to nobody unless asked
    logging.getLogger("ray").setLevel(logging.WARNING)  # its "connecting / connected" lines too
    options = dict(include_dashboard=False, logging_level="WARNING")
    main_thread = threading.current_thread() is threading.main_thread()
    on_term = signal.getsignal(signal.SIGTERM) if main_thread else None
    try:
        if backend.address is not None:
            with _stderr_held():
                ray.init(address=backend.address, **options)
        else:
            ray.init(address="local", num_cpus=backend.workers, **options)  # never a cluster found running here
    except (ConnectionError, RuntimeError, ValueError) as err:
        where = f"the Ray cluster at {backend.address}" if backend.address else "a local Ray cluster"
        raise ClusterError(f"cannot start or reach {where}: {str(err).splitlines()[0] if str(err) else err}") \
            from None
    if callable(on_term):  # Ray's crash handler took SIGTERM over; the caller's clean-up gets it back
        signal.signal(signal.SIGTERM, on_term)
    return True


@contextmanager
def connected(backend: Backend):
    """Join (or start) the Ray cluster of ``backend`` for the block, so that a cluster that is not
    there fails before the caller writes anything; for a local backend, nothing."""
    if backend.kind != "ray":
        yield
        return
    ray = _import_ray()
    started = _connect(ray, backend)
    try:
        yield
    finally:
        if started:
            ray.shutdown()


@contextmanager
def _signals_held():
    """SIGTERM and Ctrl-C recorded, not raised, while the driver is inside a Ray call, and delivered
    to the handlers in place before it once the call returns. Ray checks signals inside its
    blocking calls (``ray.get``, ``ray.wait``) and turns an exception raised by a handler there
    into SystemExit(1), which loses the caller's clean-up and exit status."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held = []
    before = {s: signal.signal(s, lambda signum, frame: held.append(signum)) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for s, handler in before.items():
            signal.signal(s, handler)
        if held:
            signal.raise_signal(held[0])


def _run_ray(fn, items, backend, init, init_args):
    ray = _import_ray()
    with connected(backend):
        task = ray.remote(num_cpus=1, max_retries=RAY_RETRIES, retry_exceptions=False)(_ray_task).options(
            name=f"gapperc.{fn.__name__}")  # the worker's process title while it runs: ray::gapperc._episode_task
        token = f"{os.getpid()}-{uuid.uuid4().hex}"
        with _signals_held():
            shared = [ray.put(init_args)]
            where = {task.remote(fn, init, token, shared, item): i for i, item in enumerate(items)}
        pending = list(where)
        try:
            while pending:
                with _signals_held():  # poll rather than block, so that a signal is not held for long
                    ready, pending = ray.wait(pending, num_returns=len(pending), timeout=0)
                if not ready:
                    time.sleep(POLL_S)
                    continue
                ref, pending = ready[0], ready[1:] + pending
                yield where[ref], _ray_get(ray, ref, f"task {where[ref]}",
                                           f"could not finish on the cluster after {RAY_RETRIES} retries")
        finally:
            if ray.is_initialized():
                with _signals_held():
                    for ref in pending:
                        ray.cancel(ref, force=True)


@contextmanager
def ray_actors(cls: type, args: list[tuple], backend: Backend) -> Iterator[list]:
    """One Ray actor of ``cls`` (1 CPU) per tuple of constructor ``args`` on ``backend``'s cluster,
    for the block; every one is killed when the block ends, however it ends."""
    ray = _import_ray()
    with connected(backend):
        remote = ray.remote(num_cpus=1, max_restarts=0)(cls)
        with _signals_held():
            actors = [remote.remote(*a) for a in args]
        try:
            yield actors
        finally:
            if ray.is_initialized():
                for actor in actors:
                    ray.kill(actor)


def ray_results(refs: list) -> list:
    """The values of ``refs``, in order (:func:`_ray_get`), polled for rather than blocked on, so that
    a signal is never held for long."""
    ray = _import_ray()
    pending = list(refs)
    while pending:
        with _signals_held():
            _, pending = ray.wait(pending, num_returns=len(pending), timeout=0)
        if pending:
            time.sleep(POLL_S)
    return _ray_get(ray, refs, "an actor", "was lost on the cluster")


def _ray_get(ray, refs, what: str, lost: str):
    """``ray.get(refs)`` with signals held: an exception raised on the cluster is raised here as it
    was; a failure of the cluster itself (a lost actor, node or task) is one :class:`ClusterError`."""
    try:
        with _signals_held():
            return ray.get(refs)
    except ray.exceptions.RayTaskError as err:
        cause = getattr(err, "cause", None)
        if isinstance(cause, Exception):
            raise cause from None
        raise ClusterError(f"{what} failed on the cluster: {err}") from None
    except ray.exceptions.RayError as err:
        raise ClusterError(f"{what} {lost} ({type(err).__name__}); the Ray logs are in "
                           f"/tmp/ray/session_latest/logs") from None
