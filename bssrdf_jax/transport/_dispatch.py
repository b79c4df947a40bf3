"""Where the walks run: every walk is cut into independent tasks (pixel chunks x extinction nodes x
channels), each a call of a serial, GIL-free numba kernel, and handed to a
:class:`concurrent.futures.Executor`.

The default is a thread pool over this machine's cores (the kernels release the GIL); any other
executor works unchanged, e.g. ``dask.distributed.Client(...).get_executor()`` to spread a trace
over a cluster.  Each pixel's random numbers depend only on (seed, pixel, sample index), and each
task's sums land in their own slice of the result, so a table is the same bit for bit whatever
the executor and however the pixels are chunked.
"""

from __future__ import annotations

import concurrent.futures
import os
from collections.abc import Callable, Iterable, Iterator

import numpy as np

__all__ = ["default_workers", "pixel_chunks", "run_tasks"]


def default_workers() -> int:
    """The cores this process may use (its CPU affinity where the OS reports one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _workers(executor) -> int:
    if executor is None:
        return default_workers()
    # ThreadPoolExecutor / ProcessPoolExecutor keep it here; dask's ClientExecutor does not
    return int(getattr(executor, "_max_workers", None) or 8)


def pixel_chunks(n_pixels: int, other_tasks: int, executor=None, min_pixels: int = 8) -> list[np.ndarray]:
    """Index chunks of ``n_pixels`` rows so that ``other_tasks`` x chunks gives every worker about
    four tasks (load balance: pixels differ in cost) without chunks below ``min_pixels``."""
    wanted = -(-4 * _workers(executor) // max(1, other_tasks))
    n = int(np.clip(wanted, 1, max(1, n_pixels // min_pixels)))
    return np.array_split(np.arange(n_pixels), n)


def run_tasks(
    function: Callable, tasks: Iterable[tuple], executor=None, *, stop: np.ndarray | None = None
) -> Iterator[tuple[int, object]]:
    """``(i, function(*tasks[i]))`` as each task finishes (any order; the caller adds each
    result into its own slice, so the order does not change the sums).

    Args:
        function: a picklable callable (a module-level function or a bound method of a
            picklable object) for a process or cluster executor.
        executor: a :class:`concurrent.futures.Executor`; None: a thread pool over
            :func:`default_workers` cores for the duration of the call.
        stop: a (1,) integer array the kernels poll: cleared here, set when the caller stops
            early (an error, Ctrl-C), so tasks running in this process's threads return within
            one path instead of finishing their chunk.  (A process or cluster executor gets a
            copy; there the not-yet-started tasks are cancelled.)
    """
    tasks = list(tasks)
    if stop is not None:
        stop[0] = 0
    own = executor is None
    if own:
        # always a worker thread, even for one task: the main thread stays in Python, where
        # Ctrl-C is seen at once, not after a GIL-free kernel returns
        executor = concurrent.futures.ThreadPoolExecutor(
            max_workers=max(1, min(default_workers(), len(tasks)))
        )
    futures = {}
    finished = False
    try:  # (the submissions too: a Ctrl-C between two of them still stops those already running)
        for i, task in enumerate(tasks):
            futures[executor.submit(function, *task)] = i
        for future in concurrent.futures.as_completed(futures):
            yield futures[future], future.result()
        finished = True
    finally:
        if not finished:  # an error or Ctrl-C in the caller: stop the running, drop the rest
            if stop is not None:
                stop[0] = 1
            for future in futures:
                future.cancel()
        if own:
            executor.shutdown(wait=True, cancel_futures=True)
