"""Where the points run: in this process, in a local process pool, or on a Dask cluster.

Each executor takes the pending jobs and a callback for each result, and returns
whether a Ctrl-C stopped it (the points that finished before are kept).
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import signal
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from canconsensus.errors import CanConsensusError, first_line
from canconsensus.studies.sweep.point import run_point

DASK_CONNECT_TIMEOUT = "10s"


def default_jobs() -> int:
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cores = os.cpu_count() or 1
    return max(1, min(2, cores))


def _ignore_sigint() -> None:  # pragma: no cover - runs in pool workers
    # Ctrl-C reaches the whole process group: the parent alone handles it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _pool_context() -> Any:
    methods = multiprocessing.get_all_start_methods()
    if "forkserver" not in methods:
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    # The fork server imports what a point runs once; each worker forked from it then
    # starts with python-can, cantools, numpy and scipy loaded instead of importing them
    # itself (about a second per worker, while the other worker already runs points).
    context.set_forkserver_preload(
        ["canconsensus.sim.lockstep", "canconsensus.report.run_folder", "scipy.linalg"]
    )
    return context


def _terminate_pool(executor: cf.ProcessPoolExecutor) -> None:
    terminate = getattr(executor, "terminate_workers", None)  # Python >= 3.14
    if terminate is not None:
        terminate()
        return
    for proc in list((getattr(executor, "_processes", None) or {}).values()):
        if proc.is_alive():
            proc.terminate()


Job = tuple[str, Mapping[str, Any], str, str]  # (point id, scenario data, source, bus)
OnResult = Callable[[str, dict[str, Any] | None, BaseException | None], None]


def run_serial(jobs: Sequence[Job], on_result: OnResult) -> bool:
    for pid, data, source, bus in jobs:
        row: dict[str, Any] | None = None
        error: BaseException | None = None
        try:
            row = run_point(data, source, bus)
        except KeyboardInterrupt:
            return True
        except Exception as exc:
            error = exc
        try:
            on_result(pid, row, error)
        except KeyboardInterrupt:
            # a point that finished is filed whole (on_result may be called again) and kept
            on_result(pid, row, error)
            return True
    return False


def run_pool(jobs: Sequence[Job], n_workers: int, on_result: OnResult) -> bool:
    executor = cf.ProcessPoolExecutor(
        max_workers=n_workers, mp_context=_pool_context(), initializer=_ignore_sigint
    )
    futures: dict[cf.Future[dict[str, Any]], str] = {}
    handled: set[cf.Future[dict[str, Any]]] = set()

    def handle(fut: cf.Future[dict[str, Any]]) -> None:
        exc = fut.exception()
        on_result(futures[fut], None if exc else fut.result(), exc)
        # only now: a Ctrl-C while it was filed leaves it to be filed again (on_result
        # may be called twice for a point), so a finished point is never half kept
        handled.add(fut)

    try:
        for pid, data, source, bus in jobs:
            futures[executor.submit(run_point, data, source, bus)] = pid
        for fut in cf.as_completed(futures):
            handle(fut)
    except KeyboardInterrupt:
        for fut in futures:
            fut.cancel()
        for fut in futures:  # keep what finished while we were told to stop
            if fut not in handled and fut.done() and not fut.cancelled():
                exc = fut.exception()
                if exc is None or not isinstance(exc, BrokenProcessPool):
                    handle(fut)
        _terminate_pool(executor)
        executor.shutdown(wait=True, cancel_futures=True)
        return True
    executor.shutdown(wait=True)
    return False


def dask_client(address: str) -> tuple[Any, Any]:
    """(client, the distributed module); one-line errors without Dask or a cluster."""
    try:
        import distributed  # optional extra
    except ImportError:
        raise CanConsensusError(
            f"--scheduler {address}: Dask is not installed: pip install 'canconsensus[dask]'"
        ) from None
    try:
        return distributed.Client(address, timeout=DASK_CONNECT_TIMEOUT), distributed
    except (OSError, TimeoutError, ValueError) as exc:
        message = first_line(exc)
        raise CanConsensusError(f"--scheduler {address}: cannot connect: {message}") from None


def run_dask(jobs: Sequence[Job], dask: tuple[Any, Any], on_result: OnResult) -> bool:
    client, distributed = dask
    futures: dict[Any, str] = {}
    try:
        for pid, data, source, bus in jobs:
            key = f"canconsensus-{pid}-{os.getpid()}-{time.monotonic_ns()}"
            futures[client.submit(run_point, dict(data), source, bus, key=key,
                                  pure=False)] = pid
        for fut in distributed.as_completed(list(futures)):
            exc = fut.exception()
            on_result(futures[fut], None if exc else fut.result(), exc)
    except KeyboardInterrupt:
        client.cancel([f for f in futures if not f.done()])
        return True
    finally:
        client.close()
    return False
