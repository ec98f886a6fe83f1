"""Spreading one node's independent pieces of work over the machine's cores (processes).

A node with many independent pieces (tracking 300 clips, aligning 270) calls
:func:`process_map`; the pieces run in worker processes (``spawn``: safe beside the batch
scheduler's threads), one BLAS thread each (with two cores, OpenBLAS's own threads only fight
the other workers; measured: a 30 x 28k product goes from 0.13 ms to 3.5-10 ms on a busy
machine). Tasks take and return small JSON-able things (names, paths); bulky results go
through files the worker writes and the caller reads (``.npz`` with ``allow_pickle=False``,
JSON), so no data is pickled. With one core, or one task, the work runs in this process.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
import threading
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager

_SPAWN_LOCK = threading.Lock()


def cpu_workers(limit=None):
    """The number of cores this process may use (its CPU affinity), at most ``limit``."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n = os.cpu_count() or 1
    if os.environ.get("FACEGRAPH_WORKERS", "").isdigit():
        n = int(os.environ["FACEGRAPH_WORKERS"])
    return max(1, min(n, limit) if limit else n)


def _init_worker():
    # One core per worker, as for a Dask worker (runtime.mapping.WORKER_ENV), set before the
    # task's modules import OpenCV or open a video: with the workers on every core, OpenCV's
    # parallel loops and FFmpeg's decoder threads only spin against the other workers.
    from .mapping import WORKER_ENV
    os.environ.update(WORKER_ENV)
    from threadpoolctl import threadpool_limits
    threadpool_limits(1)
    warnings.simplefilter("default")


def _call(fn, args):
    """Run one task; its warnings come back as strings (the caller reports them once)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = fn(*args)
    return result, [str(w.message) for w in caught]


@contextmanager
def _main_hidden():
    """While workers are spawned, hide the caller's ``__main__`` from ``spawn``: workers run
    only module-level facegraph functions, so re-running the caller's script in every worker
    (multiprocessing's default) is only start-up time, and breaks scripts without an
    ``if __name__ == "__main__"`` guard."""
    main = sys.modules.get("__main__")
    saved = {k: main.__dict__[k] for k in ("__file__", "__spec__") if main and k in main.__dict__}
    with _SPAWN_LOCK:
        try:
            for k in saved:
                setattr(main, k, None)
            yield
        finally:
            for k, v in saved.items():
                setattr(main, k, v)


def task_parts(items, per_task, *, workers=None, smallest=2):
    """``items`` cut into consecutive parts for :func:`process_map`: ``per_task`` items each,
    then smaller and smaller ones (about half of what is left per worker, down to
    ``smallest``), so the workers run out of work together instead of one finishing the last
    full part alone while the others idle (with 27 parts of 10 clips on 2 workers, one core
    idled for a whole part's time at the end).

    Returns
    -------
    list of lists, in item order.
    """
    items, n = list(items), max(1, workers or cpu_workers())
    parts, i = [], 0
    while i < len(items):
        size = min(int(per_task), max(int(smallest), -(-(len(items) - i) // (2 * n))))
        parts.append(items[i:i + size])
        i += size
    return parts


_KEPT = {}   # the value a worker process keeps between tasks (worker_kept), by key


def worker_kept(key, make):
    """``make()``, made once in this process for ``key`` and kept for its next tasks: what a
    :func:`process_map` task uses to keep a loaded model or a started decoder instead of making
    it again for every task of the same call. One value is kept: another key replaces it
    (and frees the old one). ``key`` (hashable) must name everything ``make`` depends on."""
    if key not in _KEPT:
        _KEPT.clear()
        _KEPT[key] = make()
    return _KEPT[key]


def process_map(fn, tasks, *, workers=None, progress=None):
    """``[fn(*args) for args in tasks]``, spread over :func:`cpu_workers` processes.

    Parameters
    ----------
    fn : callable
        A module-level function (workers import it by name).
    tasks : list of tuple
        The arguments of each call: small, JSON-able values.
    workers : int or None
        Processes to use (default: the cores available, at most one per task).
    progress : callable or None
        ``progress(done_tasks, total_tasks)`` as tasks finish.

    Returns
    -------
    (results, warnings)
        Results in task order, and the warning messages the tasks raised (strings, in task
        order), for the caller to summarise instead of printing one per task.
    """
    tasks = [tuple(t) for t in tasks]
    n = min(workers or cpu_workers(), len(tasks))
    results, messages = [None] * len(tasks), [[] for _ in tasks]
    if n <= 1:
        for i, args in enumerate(tasks):
            results[i], messages[i] = _call(fn, args)
            if progress is not None:
                progress(i + 1, len(tasks))
    else:
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(n, mp_context=ctx, initializer=_init_worker) as pool:
            with _main_hidden():  # workers are spawned on submit
                futures = {pool.submit(_call, fn, args): i for i, args in enumerate(tasks)}
            for done, f in enumerate(as_completed(futures), 1):
                i = futures[f]
                results[i], messages[i] = f.result()
                if progress is not None:
                    progress(done, len(tasks))
    return results, [m for ms in messages for m in ms]


__all__ = ["cpu_workers", "process_map", "task_parts", "worker_kept"]
