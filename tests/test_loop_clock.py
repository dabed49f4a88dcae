"""The loop clock's health figures: achieved rate, lateness and the degraded verdict."""

from __future__ import annotations

import pytest

from shared import realtime
from shared.realtime import LoopClock, loop_health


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
