"""Per-key message counters and the periodic ``StatusMsg`` each service publishes."""

from __future__ import annotations


import numpy as np

from shared import protocol


class RateMeter:
    """Messages and bytes per named stream, turned into rates over each reporting interval."""

    def __init__(self) -> None:
        self.counts: dict[str, list[int]] = {}
        self._last: dict[str, list[int]] = {}
        self._last_t: float | None = None

    def count(self, name: str, nbytes: int) -> None:
        c = self.counts.setdefault(name, [0, 0])
        c[0] += 1
        c[1] += nbytes

    def set_total(self, name: str, messages: int, nbytes: int | None = None) -> None:
        """``nbytes`` None: a count without bytes (ticks), reported as ``<name>`` alone."""
        self.counts[name] = [messages, nbytes]

    def rates(self, t_s: float) -> dict[str, float]:
        """Messages/s and bytes/s per stream since the last call (``<name>`` and ``<name>_bytes``)."""
        dt = None if self._last_t is None else t_s - self._last_t
        out = {}
        for name, (n, b) in self.counts.items():
            n0, b0 = self._last.get(name, [0, 0])
            if dt and dt > 0:
                out[name[:50]] = (n - n0) / dt
                if b is not None:
                    out[f"{name[:50]}_bytes"] = (b - (b0 or 0)) / dt
        self._last = {k: list(v) for k, v in self.counts.items()}
        self._last_t = t_s
        return dict(list(out.items())[: protocol.MAX_RATES])


STATUS_PERIODS = 500
"""The loop figures in status describe this many of the newest periods (0.5 s at 1 kHz)."""


def loop_figures(meter: RateMeter, clock, realtime: dict) -> dict[str, float]:
    """The loop's health for a status message: its tick rate and the rate of ticks late by over
    10 % of a period (through ``meter``), and, returned, the period p50/p99/max [ms] over the
    newest ``STATUS_PERIODS`` periods and the SCHED_FIFO priority it runs at (0: the ordinary
    scheduler, ``shared.realtime.RealtimeLoop``)."""
    meter.set_total("loop", clock.ticks)
    meter.set_total("loop_late", clock.late_ticks)
    periods = clock.recent_periods_ms(STATUS_PERIODS)
    figures = {"loop_fifo_priority": float(realtime.get("priority", 0))}
    if periods.size:
        p50, p99 = np.percentile(periods, (50, 99))
        figures.update(loop_p50_ms=float(p50), loop_p99_ms=float(p99), loop_max_ms=float(periods.max()))
    return figures


def warm_up() -> None:
    """Run the status path once before a loop starts: the first percentile numpy computes in a
    process imports its machinery (about 8 ms), which must not fall in a tick."""
    np.percentile(np.arange(4.0), (50, 99))
    status_message(0, 0, "leader", "ok", {"loop": 1.0})


def status_message(seq: int, stamp_ns: int, role: str, state: str, rates_hz: dict[str, float],
                   order_histogram=(0, 0, 0, 0, 0), dropped: int = 0, invalid: int = 0) -> bytes:
    """``rates_hz``: the first ``protocol.MAX_RATES`` entries are sent."""
    clean = {k: min(max(float(v), 0.0), protocol.MAX_RATE_HZ) for k, v in list(rates_hz.items())[:protocol.MAX_RATES]}
    return protocol.encode(protocol.StatusMsg(seq=seq, stamp_ns=stamp_ns, role=role, state=state, rates_hz=clean,
                                              order_histogram=tuple(int(x) for x in order_histogram), dropped=dropped, invalid=invalid))


class SeqGaps:
    """The ``seq`` numbers seen on one key, streamed: how many were skipped between the first and
    the newest (messages the link lost, or that the sender never sent) and how many did not
    increase, and the first and newest ``seq``: with the sender's count of messages sent (seq 0
    on), those say how many it sent before this receiver's first sample (before the route was
    up) and after its newest (after it stopped listening). Only the header is looked at, so any
    message type counts, valid or not. Samples a drain superseded unread (``superseded``) after
    the first one read are holes too, ``seq_superseded`` of the missing; those before it are
    ``superseded_before_first``, among the seq numbers below the first."""

    def __init__(self) -> None:
        self.received = 0
        self.unreadable = 0
        """Payloads without a readable message header (``protocol.peek``)."""
        self.missing = 0
        self.superseded_unread = 0
        self.superseded_before_first = 0
        self.not_increasing = 0
        self.first: int | None = None
        self.last: int | None = None
        self.highest: int | None = None
        self.types: dict[str, int] = {}
        self.gaps_at: list[int] = []
        """Where the first gaps were: the count of samples received before each (at most 10)."""

    def observe(self, payload: bytes) -> None:
        self.received += 1
        try:
            tag, seq = protocol.peek(payload)
        except protocol.ProtocolError:  # not msgpack, not a message, no seq: all the same here
            self.unreadable += 1
            return
        self.types[str(tag)] = self.types.get(str(tag), 0) + 1
        if self.first is None:
            self.first = seq
        if self.highest is None or seq > self.highest:
            self.highest = seq
        if self.last is not None:
            step = seq - self.last  # Python ints: a uint64 seq is exact
            if step > 1:
                self.missing += step - 1
                if len(self.gaps_at) < 10:
                    self.gaps_at.append(self.received - 1)
            elif step <= 0:
                self.not_increasing += 1
        self.last = seq

    def superseded(self, count: int) -> None:
        """``count`` samples arrived that a drain left unread (newer ones superseded them)."""
        if self.first is None:
            self.superseded_before_first += count
        else:
            self.superseded_unread += count

    def summary(self) -> dict:
        return {"received": self.received, "unreadable": self.unreadable, "seq_missing": self.missing,
                "seq_superseded": self.superseded_unread, "superseded_before_first": self.superseded_before_first,
                "seq_not_increasing": self.not_increasing, "seq_first": self.first, "seq_last": self.last, "seq_highest": self.highest,
                "types": dict(self.types), "gaps_at": list(self.gaps_at)}


def refused(seq_filter: protocol.SequenceFilter) -> int:
    """Valid messages a key's filter refused: out of order, replayed or implausibly far ahead
    (a status message's ``dropped``)."""
    return seq_filter.dropped_out_of_order + seq_filter.implausible


def link_counts(ring, mailbox, seq_filter: protocol.SequenceFilter, unheeded: int = 0) -> dict[str, int]:
    """Where every payload a subscriber received on one key went, whoever sent it: ``received
    (taken from the ring) == superseded (left unread by a drain, newer ones taken instead) +
    dropped (by the mailbox) + pending (still in it at the end) + unheeded + invalid +
    out_of_order + implausible + accepted``. ``unheeded``: taken while the sender's liveliness
    token was gone, so left unread (``shared/presence.py``); the last four are counted by the
    key's ``SequenceFilter``, which sees every other payload taken. ``ring_full_drains``: drains
    that found zenoh's ring full, before which it may have dropped samples uncounted
    (``shared.transport.RingSubscriber``)."""
    counts, ring_counts = mailbox.counts(), ring.counts()
    return {"received": ring_counts["taken"], "superseded": ring_counts["superseded"], "dropped": counts["dropped"],
            "pending": counts["pending"], "unheeded": unheeded, "invalid": seq_filter.invalid,
            "out_of_order": seq_filter.dropped_out_of_order, "implausible": seq_filter.implausible,
            "accepted": seq_filter.accepted, "ring_full_drains": ring_counts["full_drains"]}
