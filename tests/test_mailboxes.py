"""The services' mailboxes and sequence counters account for every payload a callback put."""

from __future__ import annotations

from types import SimpleNamespace

from shared import protocol
from shared.realtime import Inbox, Latest
from shared.status import SeqGaps, link_counts


def _seq(seq: int) -> bytes:
    return _motion(seq)


def test_inbox_counts_the_oldest_it_pushes_out_and_what_is_left() -> None:
    inbox = Inbox(maxlen=3)
    for i in range(5):
        inbox.put(float(i), bytes([i]))
    assert [p for _, p in inbox.take_all()] == [bytes([2]), bytes([3]), bytes([4])]
    inbox.put(5.0, b"\x05")
    assert inbox.counts() == {"received": 6, "dropped": 2, "taken": 3, "pending": 1}


def test_latest_counts_each_payload_replaced_before_the_loop_took_it() -> None:
    latest = Latest()
    for i in range(3):
        latest.put(float(i), bytes([i]))
    assert latest.take() == (2.0, b"\x02") and latest.take() is None
    latest.put(3.0, b"\x03")
    assert latest.counts() == {"received": 4, "dropped": 2, "taken": 1, "pending": 1}


def test_latest_keeps_a_law_until_the_loop_took_it() -> None:
    """Two models between two ticks: the one carrying a law is not pushed out by the one naming it."""
    from dataclasses import replace

    from tests.test_protocol import WITH_LAW

    full = protocol.encode(replace(WITH_LAW, seq=10))
    naming = [protocol.encode(replace(WITH_LAW, seq=s, memory=None, law_seq=10)) for s in (11, 12)]
    assert protocol.carries_law(full) and not protocol.carries_law(naming[0]) and not protocol.carries_law(b"\xc1")
    latest = Latest(keep=protocol.carries_law)
    for i, payload in enumerate((full, *naming)):
        latest.put(float(i), payload)
    assert latest.take_all() == [(0.0, full), (2.0, naming[1])]  # the law, then the newest
    assert latest.counts() == {"received": 3, "dropped": 1, "taken": 2, "pending": 0}
    latest.put(3.0, full)
    latest.put(4.0, protocol.encode(replace(WITH_LAW, seq=13)))  # a newer law replaces the kept one
    latest.put(5.0, naming[0])
    assert [t for t, _ in latest.take_all()] == [4.0, 5.0]
    assert latest.counts() == {"received": 6, "dropped": 2, "taken": 4, "pending": 0}
    assert latest.take_all() == [] and latest.take() is None


def _motion(seq: int) -> bytes:
    return protocol.encode(protocol.MotionMsg(seq=seq, stamp_ns=1 + seq, pos_m=(0, 0, 0), vel_m_s=(0, 0, 0),
                                              quat_wxyz=(1, 0, 0, 0), grip=1.0, clutch=False, held=True))


def test_link_counts_split_what_was_taken_by_the_filters_verdict() -> None:
    inbox, seq_filter = Inbox(maxlen=4), protocol.SequenceFilter()
    # Taken: garbage (invalid), 3 (accepted), 1 again (out of order), 10**6 (far too far ahead).
    for payload in (_motion(0), _motion(1), b"garbage", _motion(3), _motion(1), _motion(10**6)):
        inbox.put(0.0, payload)  # the first two are pushed out
    for _, payload in inbox.take_all():
        seq_filter.receive(payload, protocol.MotionMsg, now_s=0.0)
    inbox.put(0.0, _motion(4))  # still there at the end
    # The ring's own counts: 7 handed to the inbox, 2 more superseded by a drain before them.
    ring = SimpleNamespace(counts=lambda: {"taken": 9, "superseded": 2, "full_drains": 0})
    assert link_counts(ring, inbox, seq_filter) == {"received": 9, "superseded": 2, "dropped": 2, "pending": 1, "unheeded": 0,
                                                    "invalid": 1, "out_of_order": 1, "implausible": 1, "accepted": 1,
                                                    "ring_full_drains": 0}


def test_seq_gaps_report_the_first_and_newest_seq_seen() -> None:
    gaps = SeqGaps()
    assert gaps.summary()["seq_first"] is None
    for seq in (4, 5, 8, 9):
        gaps.observe(_seq(seq))
    summary = gaps.summary()
    assert (summary["seq_first"], summary["seq_last"], summary["seq_missing"], summary["received"]) == (4, 9, 2, 4)
