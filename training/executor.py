"""Run independent jobs side by side: Ray tasks of one CPU each, or local processes.

:func:`map_jobs` calls a module-level function on every item and returns the results in
the items' order. Where it runs:

- ``ray=ADDRESS`` (``auto``, ``HOST:PORT``, ``ray://HOST:10001``, or ``local`` to start a
  Ray instance in this process with ``workers`` CPUs): each item is one Ray task of
  ``num_cpus=1``, so the cluster's scheduler runs as many at once as it has CPUs. If Ray is
  already initialized (``ray.init`` by the caller) that instance is used. Without Ray
  installed it warns and falls back to local processes.
- otherwise ``workers`` local processes (``ProcessPoolExecutor`` with the ``spawn``
  context; default one per core this process may use); ``workers=1`` runs the items one
  after the other in this process.

Each job sees one torch thread: ``OMP_NUM_THREADS=1`` in the local workers (Ray sets it
for one-CPU tasks), and the job functions set ``torch.set_num_threads(1)``.
"""
from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
import sys
from collections.abc import Callable, Sequence

from llnn_sym.errors import UserError

#: ``on_done(index, result)``, called in the caller's process as each job finishes
DoneCallback = Callable[[int, object], None]


def available_cores() -> int:
    """The number of cores this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def check_workers(workers: int | None) -> None:
    """Raise :class:`UserError` unless ``workers`` is None or at least 1."""
    if workers is not None and workers < 1:
        raise UserError(f"--workers must be at least 1, got {workers}")


def map_jobs(fn: Callable, items: Sequence, *, workers: int | None = None, ray: str | None = None,
             on_done: DoneCallback | None = None) -> list:
    """``[fn(item) for item in items]``, the calls run side by side.

    Parameters
    ----------
    fn : callable
        A module-level function (it is pickled by reference to the workers).
    items : sequence
        Picklable arguments, one job each.
    workers : int, optional
        Local processes (default :func:`available_cores`), or the CPUs of ``ray="local"``.
    ray : str, optional
        A Ray address, ``auto`` or ``local`` (see the module docstring); None: local processes.
    on_done : DoneCallback, optional

    Raises
    ------
    UserError
        ``workers`` < 1, or Ray cannot connect to ``ray``.
    """
    check_workers(workers)
    items = list(items)
    on_done = on_done or (lambda index, result: None)
    if ray is not None:
        client = _connect(ray, workers)
        if client is not None:
            return _on_ray(client, fn, items, on_done)
    workers = min(workers or available_cores(), max(len(items), 1))
    if workers == 1:
        results = []
        for index, item in enumerate(items):
            results.append(fn(item))
            on_done(index, results[-1])
        return results
    return _on_processes(fn, items, workers, on_done)


def _one_thread() -> None:
    os.environ["OMP_NUM_THREADS"] = "1"


def _on_processes(fn, items, workers, on_done) -> list:
    results = [None] * len(items)
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context, initializer=_one_thread) as pool:
        futures = {pool.submit(fn, item): index for index, item in enumerate(items)}
        try:
            for future in concurrent.futures.as_completed(futures):
                index = futures[future]
                results[index] = future.result()
                on_done(index, results[index])
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    return results


def _connect(address: str, workers: int | None):
    """The ``ray`` module, initialized at ``address``; None (with a warning) without Ray."""
    try:
        import ray
    except ImportError:
        print("warning: --ray needs Ray (pip install 'llnn-sym[ray]'); running on local processes",
              file=sys.stderr)
        return None
    if not ray.is_initialized():
        try:
            ray.init(address=address, num_cpus=workers if address == "local" else None,
                     include_dashboard=False, log_to_driver=False, logging_level="WARNING")
        except (ConnectionError, ValueError, RuntimeError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise UserError(f"--ray {address}: cannot connect to a Ray cluster ({first}); start one "
                            "with `ray start --head`, or use --ray local") from None
    return ray


def _on_ray(ray, fn, items, on_done) -> list:
    task = ray.remote(num_cpus=1)(fn)
    refs = [task.remote(item) for item in items]
    index_of = {ref: index for index, ref in enumerate(refs)}
    results = [None] * len(items)
    pending = list(refs)
    try:
        while pending:
            (done,), pending = ray.wait(pending, num_returns=1)
            index = index_of[done]
            results[index] = ray.get(done)
            on_done(index, results[index])
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    return results
