"""A fixed-rate loop clock with measured periods, and newest-only mailboxes for network input.

Service loops are READ → UPDATE → WRITE at a fixed period. ``LoopClock`` sleeps to each deadline
(never blocking on the network), measures every actual period and counts overruns, ticks that
started more than one period late. ``Latest`` keeps only the newest payload a subscriber
delivered (a ring of one), so a slow tick never works through a backlog of stale parameters.
Both count what they let go: a payload replaced or pushed out before the loop took it is
``dropped``, one still waiting when the service stops is ``pending``, so every payload a
callback put is accounted for: ``received == dropped + taken + pending``.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np


class LoopClock:
    def __init__(self, period_s: float, history: int = 120_000, spin_s: float = 0.0) -> None:
        """``history``: how many of the latest periods the statistics cover (2 min at 1 kHz),
        kept in a preallocated ring so that a loop's memory stays flat however long it runs.
        ``spin_s``: the last part of each wait spent polling the clock instead of asleep (the
        kernel wakes a sleeper late by tens of µs, more on a busy host); 0 sleeps throughout."""
        self.period_s = period_s
        self.spin_s = spin_s
        self._start = time.monotonic()
        self._next = self._start
        self._last: float | None = None
        self._first = self._start
        self._periods_s = np.empty(history)
        self._count = 0
        self.overruns = 0
        self.ticks = 0
        self.late_ticks = 0
        """Periods longer than ``LATE_FRACTION`` over the target, since start."""

    @property
    def start_monotonic_s(self) -> float:
        """``time.monotonic()`` when the loop started: tick times plus this are monotonic times."""
        return self._start

    def now_s(self) -> float:
        """Seconds since the loop started."""
        return time.monotonic() - self._start

    def wait(self) -> float:
        """Sleep until the next tick; returns its time (seconds since start)."""
        self._next += self.period_s
        delay = self._next - time.monotonic()
        if delay > 0:
            if delay > self.spin_s:
                time.sleep(delay - self.spin_s)
            while self.spin_s and time.monotonic() < self._next:
                pass
        elif -delay > self.period_s:
            self.overruns += 1
            self._next = time.monotonic()  # do not try to catch up with a burst of ticks
        return self.mark()

    def mark(self) -> float:
        """Count a tick paced by something else (a device that blocks until its next sample) and
        return its time: the period statistics then describe that pacing."""
        now = time.monotonic()
        if self._last is None:
            self._first = now
        else:
            period = now - self._last
            self._periods_s[self._count % len(self._periods_s)] = period
            self._count += 1
            self.late_ticks += period > (1.0 + LATE_FRACTION) * self.period_s
        self._last = now
        self.ticks += 1
        return now - self._start

    @property
    def periods_s(self) -> np.ndarray:
        """The latest periods (at most ``history``), oldest first."""
        n = len(self._periods_s)
        if self._count <= n:
            return self._periods_s[:self._count].copy()
        i = self._count % n
        return np.concatenate([self._periods_s[i:], self._periods_s[:i]])

    def stats(self) -> dict:
        """The loop's health: achieved rate against the target, period percentiles and maximum
        [ms] over the history, late ticks and overruns since start, and whether it was
        ``degraded`` (``loop_health``), with the reasons."""
        periods = self.periods_s * 1e3
        elapsed = (self._last - self._first) if self._last is not None else 0.0  # from the first tick
        out = {"target_hz": 1.0 / self.period_s, "rate_hz": (self.ticks - 1) / elapsed if elapsed > 0 else None,
               "period_p50_ms": None, "period_p99_ms": None, "period_max_ms": None,
               "late_ticks": self.late_ticks, "overruns": self.overruns, "ticks": self.ticks}
        if periods.size:
            out.update(period_p50_ms=float(np.percentile(periods, 50)), period_p99_ms=float(np.percentile(periods, 99)),
                       period_max_ms=float(periods.max()))
        reasons = loop_health(out)
        out["degraded"], out["degraded_reasons"] = bool(reasons), reasons
        return out


LATE_FRACTION = 0.1
"""A tick is late when its period exceeds the target by more than this fraction."""
MIN_RATE_FRACTION = 0.95
"""A loop that achieves less than this fraction of its target rate is degraded."""
MAX_P99_PERIODS = 2.0
"""A loop whose period p99 exceeds this many target periods is degraded."""


def loop_health(stats: dict) -> list[str]:
    """Why a loop's figures do not stand for what it should achieve: an achieved rate below
    ``MIN_RATE_FRACTION`` of the target, or a period p99 over ``MAX_P99_PERIODS`` periods. Empty
    for a healthy loop (and for one too short to judge)."""
    reasons = []
    target, rate, p99 = stats["target_hz"], stats.get("rate_hz"), stats.get("period_p99_ms")
    if rate is not None and rate < MIN_RATE_FRACTION * target:
        reasons.append(f"achieved {rate:.0f} Hz, {100 * rate / target:.0f} % of its {target:.0f} Hz target")
    if p99 is not None and p99 > MAX_P99_PERIODS * 1e3 / target:
        reasons.append(f"period p99 {p99:.2f} ms, over {MAX_P99_PERIODS:g} periods of {1e3 / target:.2f} ms")
    return reasons


class _Mailbox:
    """The counters both mailboxes keep, read together under their lock."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.received = 0
        self.bytes = 0
        self.dropped = 0
        """Put, then replaced or pushed out by newer payloads before the loop took it."""
        self.taken = 0

    def _pending(self) -> int:
        raise NotImplementedError

    def counts(self) -> dict[str, int]:
        """``received == dropped + taken + pending``, read at one instant."""
        with self._lock:
            return {"received": self.received, "dropped": self.dropped, "taken": self.taken, "pending": self._pending()}


class Latest(_Mailbox):
    """The newest (arrival time, payload) a callback put, taken at most once."""

    def __init__(self, keep: Callable[[bytes], bool] | None = None) -> None:
        """``keep``: payloads that a newer one must not push out before the loop took them; the
        newest such is kept beside the newest payload (an impedance message that carries a
        long-memory law which later ones only name)."""
        super().__init__()
        self._item: tuple[float, bytes] | None = None
        self._kept: tuple[float, bytes] | None = None
        self._keep = keep

    def _pending(self) -> int:
        return int(self._item is not None) + int(self._kept is not None)

    def put(self, arrival_s: float, payload: bytes) -> None:
        with self._lock:
            if self._item is not None:
                if self._keep is not None and self._keep(self._item[1]):
                    self.dropped += self._kept is not None
                    self._kept = self._item
                else:
                    self.dropped += 1
            self._item = (arrival_s, payload)
            self.received += 1
            self.bytes += len(payload)

    def take(self) -> tuple[float, bytes] | None:
        """The newest payload (a kept one is left for ``take_all``)."""
        with self._lock:
            item, self._item = self._item, None
            self.taken += item is not None
            return item

    def take_all(self) -> list[tuple[float, bytes]]:
        """The kept payload, if any, then the newest: in arrival order."""
        with self._lock:
            items = [x for x in (self._kept, self._item) if x is not None]
            self._kept = self._item = None
            self.taken += len(items)
            return items


class Inbox(_Mailbox):
    """Every payload a callback put, bounded (the oldest are dropped first), taken in order."""

    def __init__(self, maxlen: int = 256) -> None:
        super().__init__()
        self._items: deque[tuple[float, bytes]] = deque(maxlen=maxlen)

    def _pending(self) -> int:
        return len(self._items)

    def put(self, arrival_s: float, payload: bytes) -> None:
        with self._lock:
            self.dropped += len(self._items) == self._items.maxlen  # the deque pushes the oldest out
            self._items.append((arrival_s, payload))
            self.received += 1
            self.bytes += len(payload)

    def take_all(self) -> list[tuple[float, bytes]]:
        with self._lock:
            items = list(self._items)
            self._items.clear()
            self.taken += len(items)
            return items
