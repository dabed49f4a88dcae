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

import gc
import os
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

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
        self._wake_late_s = np.empty(history)
        """How long after its deadline each tick woke (``wait`` only)."""
        self._wakes = 0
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
        deadline = self._next
        if -delay > self.period_s:
            self.overruns += 1
            self._next = time.monotonic()  # do not try to catch up with a burst of ticks
        t = self.mark()
        self._wake_late_s[self._wakes % len(self._wake_late_s)] = max(self._last - deadline, 0.0)
        self._wakes += 1
        return t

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

    def recent_periods_ms(self, n: int) -> np.ndarray:
        """The newest ``n`` periods [ms] (fewer at the start), without copying the whole history:
        cheap enough to summarise inside the loop."""
        size, count = len(self._periods_s), self._count
        n = min(n, count, size)
        idx = (np.arange(count - n, count)) % size
        return self._periods_s[idx] * 1e3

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
        if self._wakes:
            late = self._wake_late_s[:min(self._wakes, len(self._wake_late_s))] * 1e3
            out.update(wake_late_p50_ms=float(np.percentile(late, 50)), wake_late_p99_ms=float(np.percentile(late, 99)),
                       wake_late_max_ms=float(late.max()))
        reasons = loop_health(out)
        out["degraded"], out["degraded_reasons"] = bool(reasons), reasons
        return out


class TickBudget:
    """Where a loop's ticks spend their time: the wall time of each named section, from one
    ``lap`` to the next, summed and its maximum kept, and each tick's total work (``start`` to its
    last ``lap``; the rest of the period is the wait). A few hundred ns per lap, so a loop can
    keep it on always; ``summary`` is the profile of one tick's budget."""

    def __init__(self, sections: tuple[str, ...], history: int = 120_000) -> None:
        self.sections = sections
        self._sum_s = [0.0] * len(sections)
        self._max_s = [0.0] * len(sections)
        self._work_s = np.empty(history)
        self._t: float | None = None
        self._tick_start = 0.0
        self.ticks = 0

    def start(self) -> None:
        """A tick begins (after its wait): the previous tick's work is closed."""
        now = time.perf_counter()
        if self._t is not None:
            self._work_s[(self.ticks - 1) % len(self._work_s)] = self._t - self._tick_start
        self._t = self._tick_start = now
        self.ticks += 1

    def lap(self, section: int) -> None:
        """Section number ``section`` (an index into ``sections``) ends now."""
        now = time.perf_counter()
        d = now - self._t
        self._sum_s[section] += d
        if d > self._max_s[section]:
            self._max_s[section] = d
        self._t = now

    def summary(self, period_s: float) -> dict:
        """Per section: mean [µs per tick], share of the period [%], maximum [ms]; and the work
        per tick, mean/p99/max."""
        n = max(self.ticks, 1)
        done = min(self.ticks - 1, len(self._work_s))
        work = self._work_s[:max(done, 0)] * 1e3
        out = {"sections": {name: {"mean_us": 1e6 * total / n, "period_pct": 100 * total / n / period_s, "max_ms": 1e3 * peak}
                            for name, total, peak in zip(self.sections, self._sum_s, self._max_s)},
               "ticks": self.ticks}
        if work.size:
            out.update(work_mean_ms=float(work.mean()), work_p99_ms=float(np.percentile(work, 99)), work_max_ms=float(work.max()))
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


@dataclass(frozen=True)
class RealtimeConfig:
    """How a service's loop thread asks the kernel and the interpreter to keep it on time.

    ``priority``: SCHED_FIFO priority (1–99) for the loop thread, so that it runs the moment its
    sleep ends instead of waiting behind other threads and processes for a core; 0 leaves it
    under the ordinary scheduler. Below the kernel's own interrupt threads (50) by default.
    ``cpus``: pin the loop thread to these cores (None: wherever the kernel puts it).
    ``switch_interval_s``: ``sys.setswitchinterval`` for the process, how long another thread may
    hold the GIL while the loop waits for it (Python's default is 5 ms, five ticks).
    ``freeze_gc``: move everything allocated before the loop to the collector's permanent
    generation, so that a collection during the loop walks only what the loop itself made.
    ``cpu_latency_us``: while the loop runs, ask the kernel's power management (PM QoS,
    ``/dev/cpu_dma_latency``, as cyclictest does) to keep the cores out of idle states slower to
    leave than this; 0 keeps them in the shallowest. A core woken from a deep idle state starts
    the loop's tick tens to hundreds of µs late (``bench/bench_loop.py`` measures the
    difference). It costs power, not CPU time. None leaves the idle states alone.
    """

    priority: int = 40
    cpus: tuple[int, ...] | None = None
    switch_interval_s: float | None = 0.0002
    freeze_gc: bool = True
    cpu_latency_us: int | None = 0

    def __post_init__(self) -> None:
        if not 0 <= self.priority <= 99:
            raise ValueError(f"priority must be 0 (off) or 1-99, got {self.priority}")
        if self.switch_interval_s is not None and not self.switch_interval_s > 0:
            raise ValueError(f"switch_interval_s must be > 0 or None, got {self.switch_interval_s}")
        if self.cpus is not None and (not self.cpus or min(self.cpus) < 0):
            raise ValueError(f"cpus must name at least one core (0, 1, ...), got {self.cpus}")
        if self.cpu_latency_us is not None and not 0 <= self.cpu_latency_us <= 2_000_000:
            raise ValueError(f"cpu_latency_us must be 0 ... 2000000 or None, got {self.cpu_latency_us}")


PM_QOS_CPU_LATENCY = "/dev/cpu_dma_latency"


class RealtimeLoop:
    """``with RealtimeLoop(config) as granted:`` applies ``config`` to the calling thread (the
    loop's) and its process, and restores the thread's scheduling, the switch interval and the
    collector on exit. What the kernel refuses is reported, never raised: the loop then runs as
    an ordinary thread and says so.

    Threads inherit their creator's policy, so enter after every helper thread (network,
    recorder, identification) has been started. ``granted``: ``{"scheduler": "fifo" | "other",
    "priority", "cpus", "switch_interval_s", "gc_frozen", "cpu_latency_us", "refused":
    [reasons]}``."""

    def __init__(self, config: RealtimeConfig) -> None:
        self.config = config
        self.granted: dict = {}
        self._saved: tuple | None = None
        self._latency_fd: int | None = None
        self._gave_way_at: float | None = None

    def _close_latency(self) -> None:
        if self._latency_fd is not None:
            os.close(self._latency_fd)  # the kernel drops the request with the file
            self._latency_fd = None

    def __enter__(self) -> dict:
        return self.apply()

    def __exit__(self, *exc) -> None:
        self.restore()

    def apply(self) -> dict:
        """What ``with`` does on entry, for a loop whose ``try``/``finally`` already exists:
        ``restore`` in its ``finally``. Returns ``granted``."""
        config, refused = self.config, []
        saved_policy = saved_cpus = None
        try:
            saved_policy = (os.sched_getscheduler(0), os.sched_getparam(0))
            saved_cpus = os.sched_getaffinity(0)
        except (AttributeError, OSError):
            pass
        scheduler, priority = "other", 0
        if config.priority:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(config.priority))  # 0: the calling thread
                scheduler, priority = "fifo", config.priority
            except (AttributeError, OSError) as e:  # not Linux, or no CAP_SYS_NICE / RLIMIT_RTPRIO
                refused.append(f"SCHED_FIFO priority {config.priority}: {getattr(e, 'strerror', None) or e}")
        cpus = sorted(saved_cpus) if saved_cpus else None
        if config.cpus is not None:
            try:
                os.sched_setaffinity(0, config.cpus)
                cpus = sorted(os.sched_getaffinity(0))
            except (AttributeError, OSError) as e:
                refused.append(f"CPU affinity {list(config.cpus)}: {getattr(e, 'strerror', None) or e}")
        latency_us = None
        if config.cpu_latency_us is not None:
            try:
                self._latency_fd = os.open(PM_QOS_CPU_LATENCY, os.O_WRONLY)
                os.write(self._latency_fd, struct.pack("i", config.cpu_latency_us))  # held while the file is open
                latency_us = config.cpu_latency_us
            except OSError as e:
                self._close_latency()
                refused.append(f"CPU idle latency {config.cpu_latency_us} us ({PM_QOS_CPU_LATENCY}): {e.strerror or e}")
        self._saved = (saved_policy, saved_cpus, sys.getswitchinterval())
        if config.switch_interval_s is not None:
            sys.setswitchinterval(config.switch_interval_s)
        if config.freeze_gc:
            gc.collect()
            gc.freeze()
        self.granted = {"scheduler": scheduler, "priority": priority, "cpus": cpus, "switch_interval_s": sys.getswitchinterval(),
                        "gc_frozen": config.freeze_gc, "cpu_latency_us": latency_us, "refused": refused}
        return self.granted

    def give_way(self, now_s: float) -> None:
        """Run the loop thread under the ordinary scheduler for now (called from the loop): a
        helper it depends on (the follower's identification) is falling behind, and under the
        ordinary scheduler the two share the CPU instead of the loop taking it first. Counted in
        ``granted["gave_way"]``; ``take_back`` restores SCHED_FIFO."""
        if self.granted.get("scheduler") != "fifo" or self._gave_way_at is not None:
            return
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            return
        self._gave_way_at = now_s
        self.granted["gave_way"] = self.granted.get("gave_way", 0) + 1
        self.granted["priority"] = 0

    def take_back(self, now_s: float) -> None:
        """SCHED_FIFO again after ``give_way``; the time spent without it is in
        ``granted["gave_way_s"]``."""
        if self._gave_way_at is None:
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.config.priority))
        except OSError:
            return
        self.granted["gave_way_s"] = self.granted.get("gave_way_s", 0.0) + now_s - self._gave_way_at
        self.granted["priority"] = self.config.priority
        self._gave_way_at = None

    @property
    def giving_way(self) -> bool:
        return self._gave_way_at is not None

    def restore(self) -> None:
        """Undo ``apply`` (nothing if it did not run)."""
        if self._saved is None:
            return
        if self._gave_way_at is not None:
            self.granted["gave_way_s"] = self.granted.get("gave_way_s", 0.0) + time.monotonic() - self._gave_way_at
            self._gave_way_at = None
        policy, cpus, switch = self._saved
        self._saved = None
        self._close_latency()
        if self.config.freeze_gc:
            gc.unfreeze()
        sys.setswitchinterval(switch)
        try:
            if cpus is not None:
                os.sched_setaffinity(0, cpus)
            if policy is not None:
                os.sched_setscheduler(0, policy[0], policy[1])
        except (AttributeError, OSError):
            pass  # back to what it was: permitted wherever the change was


def freeze_startup_objects(config: RealtimeConfig) -> None:
    """With ``freeze_gc``: collect, then freeze, what the process allocated to start (its
    imports, compiled kernels, a model's weights: about 10⁵ objects, a collection of tens of
    ms), before the service subscribes and announces itself. The collection that
    ``RealtimeLoop.apply`` makes just before the loop then walks only what came after, so the
    time from the first message in to the first tick that takes it stays short."""
    if config.freeze_gc:
        gc.collect()
        gc.freeze()


def make_thread_ordinary() -> None:
    """Put the calling thread under the ordinary scheduler (a helper thread started by a loop
    thread that runs under SCHED_FIFO would otherwise inherit its priority)."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass  # lowering is always permitted where the call exists; elsewhere there was nothing to lower


def warn_refused(role: str, granted: dict) -> None:
    """One line on stderr for each real-time request the kernel refused."""
    for reason in granted.get("refused", ()):
        print(f"nima {role}: the loop runs without {reason}", file=sys.stderr)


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
