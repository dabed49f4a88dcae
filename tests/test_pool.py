"""``shared.pool.run_jobs``: jobs on worker processes, their reports handed on before their results."""

from __future__ import annotations

import os

import pytest

from shared.pool import available_cpus, run_jobs


def _count(index: int, item: tuple[int, int], report) -> tuple[int, int]:
    """Reports 0..n-1, then returns (its item's tag, the worker's pid)."""
    tag, n = item
    for k in range(n):
        report(k, tag)
    return tag, os.getpid()


def _fail_on_three(index: int, item: int, report) -> int:
    if item == 3:
        raise ValueError("item three is bad")
    return item


@pytest.mark.parametrize("start_method", [None, "spawn"])
def test_every_report_arrives_before_its_result_and_results_keep_their_order(start_method) -> None:
    items = [(tag, n) for tag, n in zip(range(6), (0, 1, 500, 3, 2000, 7))]
    heard: dict[int, list] = {i: [] for i in range(len(items))}
    finished: list[int] = []

    def on_report(index: int, k: int, tag: int) -> None:
        assert index not in finished, "a report came after its job's result"
        assert tag == items[index][0]
        heard[index].append(k)

    def on_result(index: int, result) -> None:
        assert heard[index] == list(range(items[index][1])), "a job's result came before all its reports"
        finished.append(index)

    results = run_jobs(_count, items, 2, on_report=on_report, on_result=on_result, start_method=start_method)
    assert [tag for tag, _ in results] == [tag for tag, _ in items]
    assert sorted(finished) == list(range(len(items)))
    assert os.getpid() not in {pid for _, pid in results}, "with two workers no job runs in the caller"


def test_one_worker_runs_the_jobs_here_in_order() -> None:
    order: list = []
    results = run_jobs(_count, [(7, 2), (8, 1)], 1, on_report=lambda i, k, tag: order.append((i, k)),
                       on_result=lambda i, r: order.append(("done", i)))
    assert results == [(7, os.getpid()), (8, os.getpid())]
    assert order == [(0, 0), (0, 1), ("done", 0), (1, 0), ("done", 1)]


@pytest.mark.parametrize("workers", [1, 2])
def test_a_failing_job_raises_here(workers) -> None:
    with pytest.raises(ValueError, match="item three is bad"):
        run_jobs(_fail_on_three, list(range(8)), workers)


def test_available_cpus_is_the_affinity_mask() -> None:
    assert available_cpus() == len(os.sched_getaffinity(0)) >= 1
