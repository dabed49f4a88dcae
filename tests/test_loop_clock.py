"""The loop clock's health figures: achieved rate, lateness and the degraded verdict."""

from __future__ import annotations

import gc
import os
import sys
import threading

import numpy as np
import pytest

from shared import realtime
from shared.realtime import LoopClock, RealtimeConfig, RealtimeLoop, TickBudget, loop_health, make_thread_ordinary


class FakeTime:
    def __init__(self) -> None:
        self.now = 100.0

    def monotonic(self) -> float:
        return self.now


@pytest.fixture
def fake_time(monkeypatch) -> FakeTime:
    clock = FakeTime()
    monkeypatch.setattr(realtime.time, "monotonic", clock.monotonic)
    return clock


def _run(fake_time: FakeTime, periods_s: list[float]) -> dict:
    clock = LoopClock(1e-3)
    for period in [0.0, *periods_s]:
        fake_time.now += period
        clock.mark()
    return clock.stats()


def test_a_steady_loop_is_healthy(fake_time: FakeTime) -> None:
    stats = _run(fake_time, [1e-3] * 1000)
    assert stats["rate_hz"] == pytest.approx(1000.0) and stats["target_hz"] == pytest.approx(1000.0)
    assert stats["late_ticks"] == 0 and stats["period_max_ms"] == pytest.approx(1.0)
    assert not stats["degraded"] and stats["degraded_reasons"] == []


def test_late_ticks_are_those_over_a_tenth_of_a_period_late(fake_time: FakeTime) -> None:
    stats = _run(fake_time, [1e-3] * 500 + [1.09e-3, 1.11e-3, 3e-3] + [1e-3] * 497)
    assert stats["late_ticks"] == 2 and stats["period_max_ms"] == pytest.approx(3.0)
    assert not stats["degraded"], "three slow ticks in a thousand: the rate and p99 hold"


def test_a_starved_loop_is_degraded_by_its_rate(fake_time: FakeTime) -> None:
    stats = _run(fake_time, [2.3e-3] * 400)  # 437 Hz, as a run on a loaded host once achieved
    assert stats["degraded"]
    assert any(r.startswith("achieved 435 Hz, 43 % of its 1000 Hz target") for r in stats["degraded_reasons"])


def test_a_jittery_loop_is_degraded_by_its_p99(fake_time: FakeTime) -> None:
    # The mean period is right, but one tick in twenty waits 4 ms: p99 far over two periods.
    periods = ([0.85e-3] * 19 + [3.85e-3]) * 100
    stats = _run(fake_time, periods)
    assert stats["rate_hz"] == pytest.approx(1000.0, rel=0.01)
    assert stats["degraded"] and stats["degraded_reasons"] == ["period p99 3.85 ms, over 2 periods of 1.00 ms"]


def test_too_short_a_loop_is_not_judged() -> None:
    assert loop_health({"target_hz": 1000.0, "rate_hz": None, "period_p99_ms": None}) == []
    assert LoopClock(1e-3).stats()["degraded"] is False


# --------------------------------------------------------------------------- real-time requests


def _policy() -> tuple[int, int]:
    return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority


def test_the_loop_thread_gets_what_it_asks_for_and_gives_it_back() -> None:
    before, switch = _policy(), sys.getswitchinterval()
    config = RealtimeConfig(priority=10, switch_interval_s=0.0003, freeze_gc=True, cpu_latency_us=None)
    with RealtimeLoop(config) as granted:
        if granted["scheduler"] == "fifo":  # root, CAP_SYS_NICE or an RLIMIT_RTPRIO of 10
            assert _policy() == (os.SCHED_FIFO, 10) and granted["refused"] == []
        else:
            assert granted["refused"] and "SCHED_FIFO priority 10" in granted["refused"][0]
        assert sys.getswitchinterval() == pytest.approx(0.0003) and granted["switch_interval_s"] == pytest.approx(0.0003)
        assert gc.get_freeze_count() > 0
        helper = {}
        thread = threading.Thread(target=lambda: (make_thread_ordinary(), helper.update(policy=_policy())))
        thread.start()
        thread.join()
        assert helper["policy"][0] == os.SCHED_OTHER  # a helper started by the loop does not compete with it
    assert _policy() == before and sys.getswitchinterval() == switch and gc.get_freeze_count() == 0


def test_a_refused_priority_is_reported_not_raised(monkeypatch) -> None:
    def refuse(*_args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(realtime.os, "sched_setscheduler", refuse)
    with RealtimeLoop(RealtimeConfig(priority=40, cpus=(0,), cpu_latency_us=None)) as granted:
        assert granted["scheduler"] == "other" and granted["priority"] == 0
        assert granted["refused"] == ["SCHED_FIFO priority 40: Operation not permitted"]
        assert granted["cpus"] == [0]


def test_the_idle_latency_request_is_held_while_the_loop_runs(tmp_path, monkeypatch) -> None:
    request = tmp_path / "cpu_dma_latency"
    request.write_bytes(b"")
    monkeypatch.setattr(realtime, "PM_QOS_CPU_LATENCY", str(request))
    loop = RealtimeLoop(RealtimeConfig(priority=0, cpu_latency_us=5))
    with loop as granted:
        assert granted["cpu_latency_us"] == 5 and request.read_bytes() == (5).to_bytes(4, sys.byteorder)
        assert loop._latency_fd is not None
    assert loop._latency_fd is None  # closed: the kernel drops the request
    monkeypatch.setattr(realtime, "PM_QOS_CPU_LATENCY", str(tmp_path / "absent" / "cpu_dma_latency"))
    with RealtimeLoop(RealtimeConfig(priority=0, cpu_latency_us=0)) as granted:
        assert granted["cpu_latency_us"] is None and "CPU idle latency 0 us" in granted["refused"][0]


@pytest.mark.parametrize("bad", [{"priority": 100}, {"priority": -1}, {"switch_interval_s": 0.0}, {"cpus": ()},
                                 {"cpu_latency_us": -1}])
def test_bad_realtime_settings_are_refused(bad: dict) -> None:
    with pytest.raises(ValueError):
        RealtimeConfig(**bad)


def test_the_tick_budget_accounts_for_each_section(monkeypatch) -> None:
    now = [0.0]
    monkeypatch.setattr(realtime.time, "perf_counter", lambda: now[0])
    budget = TickBudget(("read", "render"))
    for k in range(100):
        budget.start()
        now[0] += 100e-6
        budget.lap(0)
        now[0] += 300e-6 if k < 99 else 2e-3
        budget.lap(1)
        now[0] += 0.5e-3  # the wait
    budget.start()
    summary = budget.summary(1e-3)
    assert summary["sections"]["read"]["mean_us"] == pytest.approx(100.0 * 101 / 101, rel=0.02)
    assert summary["sections"]["render"]["max_ms"] == pytest.approx(2.0)
    assert summary["work_mean_ms"] == pytest.approx((99 * 0.4 + 2.1) / 100)
    assert summary["work_max_ms"] == pytest.approx(2.1) and summary["ticks"] == 101


def test_recent_periods_and_wake_lateness(fake_time: FakeTime, monkeypatch) -> None:
    clock = LoopClock(1e-3, history=8)
    monkeypatch.setattr(realtime.time, "sleep", lambda s: setattr(fake_time, "now", fake_time.now + s + 0.0002))
    for _ in range(20):
        clock.wait()
    assert np.allclose(clock.recent_periods_ms(5), 1.0) and len(clock.recent_periods_ms(50)) == 8
    stats = clock.stats()
    assert stats["wake_late_p99_ms"] == pytest.approx(0.2) and stats["late_ticks"] == 0


def test_the_loop_gives_way_and_takes_its_priority_back() -> None:
    realtime = RealtimeLoop(RealtimeConfig(priority=10, cpu_latency_us=None, freeze_gc=False))
    with realtime as granted:
        if granted["scheduler"] != "fifo":
            realtime.give_way(0.0)  # nothing to give: an ordinary thread stays one
            assert not realtime.giving_way and "gave_way" not in granted
            return
        realtime.give_way(1.0)
        assert realtime.giving_way and _policy()[0] == os.SCHED_OTHER and granted["priority"] == 0
        realtime.give_way(1.5)  # already giving way: counted once
        realtime.take_back(3.0)
        assert not realtime.giving_way and _policy() == (os.SCHED_FIFO, 10) and granted["priority"] == 10
        assert granted["gave_way"] == 1 and granted["gave_way_s"] == pytest.approx(2.0)


def test_startup_objects_are_frozen_before_the_services_subscribe_only_when_asked() -> None:
    """``freeze_startup_objects`` freezes what start-up allocated (the collection before the loop
    then walks only what came after); with ``freeze_gc`` off it leaves the collector alone."""
    import subprocess

    code = ("import gc; from shared.realtime import RealtimeConfig, freeze_startup_objects; "
            "freeze_startup_objects(RealtimeConfig(freeze_gc={on})); print(gc.get_freeze_count() > 0)")
    for on, frozen in ((True, "True"), (False, "False")):
        done = subprocess.run([sys.executable, "-c", code.format(on=on)], capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        assert done.stdout.strip() == frozen
