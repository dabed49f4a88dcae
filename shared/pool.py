"""Jobs spread over worker processes, each able to report on its way, not only when it ends.

``run_jobs(fn, items, workers, on_report, on_result)`` calls ``fn(index, item, report)`` for every
item. Inside the job, ``report(*args)`` reaches ``on_report(index, *args)`` in the calling process
(through a queue when the job runs in a worker); ``on_result(index, result)`` follows once the job
has returned and every report it made has been handed on. With one worker, or one item, the jobs
run here, in order, and nothing is pickled.

A job that raises stops the rest: the jobs not started are cancelled and the error is raised here.
"""

from __future__ import annotations

import multiprocessing
import os
import queue
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from functools import partial
from typing import Any, Callable, Sequence

POLL_S = 0.25
"""How often the calling process hands on the reports that have come in."""
LAST_REPORTS_S = 10.0
"""How long, once every job has returned, to wait for reports still in the queue."""

_reports = None
"""In a worker: the queue its jobs report to."""


def available_cpus() -> int:
    """The cores this process may run on (its affinity mask), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # no affinity masks on this platform
        return max(1, os.cpu_count() or 1)


def _init_worker(reports) -> None:
    global _reports
    _reports = reports


def _put(index: int, *args) -> None:
    _reports.put((index, args))


def _run(fn: Callable, index: int, item: Any) -> Any:
    result = fn(index, item, partial(_put, index))
    _reports.put((index, None))  # the job's last word, behind all its reports in the same queue
    return result


def run_jobs(fn: Callable[[int, Any, Callable[..., None]], Any], items: Sequence, workers: int,
             on_report: Callable[..., None] | None = None, on_result: Callable[[int, Any], None] | None = None,
             start_method: str | None = None) -> list:
    """Run ``fn(index, item, report)`` for every item on up to ``workers`` processes (``fn`` must be
    a module-level function, items and results picklable); returns the results in item order.
    ``start_method`` is multiprocessing's (None: the platform's default); "spawn" gives workers a
    fresh interpreter, for work (torch) that must not inherit the caller's threads."""
    on_report = on_report or (lambda index, *args: None)
    results: list = [None] * len(items)

    def finished(index: int, result: Any) -> None:
        results[index] = result
        if on_result is not None:
            on_result(index, result)

    if workers <= 1 or len(items) <= 1:
        for i, item in enumerate(items):
            finished(i, fn(i, item, partial(on_report, i)))
        return results
    context = multiprocessing.get_context(start_method)
    reports = context.Queue()
    returned: dict[int, Any] = {}
    said_all: set[int] = set()

    def hand_on(timeout_s: float | None) -> None:
        """Pass on what the queue holds; with a timeout, wait that long for the first item."""
        while True:
            try:
                index, args = reports.get(timeout=timeout_s) if timeout_s else reports.get_nowait()
            except queue.Empty:
                return
            timeout_s = None
            if args is None:
                said_all.add(index)
            else:
                on_report(index, *args)

    try:
        with ProcessPoolExecutor(max_workers=min(workers, len(items)), mp_context=context, initializer=_init_worker,
                                 initargs=(reports,)) as pool:
            index_of = {pool.submit(_run, fn, i, item): i for i, item in enumerate(items)}
            pending = set(index_of)
            try:
                while pending:
                    done, pending = wait(pending, timeout=POLL_S, return_when=FIRST_COMPLETED)
                    for future in done:
                        returned[index_of[future]] = future.result()
                    hand_on(None)
                    for index in sorted(set(returned) & said_all):
                        finished(index, returned.pop(index))
                deadline = time.monotonic() + LAST_REPORTS_S
                while not set(returned) <= said_all and time.monotonic() < deadline:
                    hand_on(POLL_S)
            except BaseException:
                pool.shutdown(wait=False, cancel_futures=True)
                raise
        for index in sorted(returned):
            finished(index, returned.pop(index))
    finally:
        reports.close()
    return results
