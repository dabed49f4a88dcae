"""The services' mailboxes and sequence counters account for every payload a callback put."""

from __future__ import annotations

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


def _motion(seq: int) -> bytes:
    return protocol.encode(protocol.MotionMsg(seq=seq, stamp_ns=1, pos_m=(0, 0, 0), vel_m_s=(0, 0, 0), quat_wxyz=(1, 0, 0, 0),
                                              grip=1.0, clutch=False, held=True))


def test_link_counts_split_what_was_taken_by_the_filters_verdict() -> None:
    inbox, seq_filter = Inbox(maxlen=4), protocol.SequenceFilter()
    for payload in (_motion(0), _motion(1), b"garbage", _motion(3), _motion(1)):
        inbox.put(0.0, payload)  # the first is pushed out
    for _, payload in inbox.take_all():
        seq_filter.receive(payload, protocol.MotionMsg)
    inbox.put(0.0, _motion(4))  # still there at the end
    assert link_counts(inbox, seq_filter) == {"received": 6, "dropped": 1, "pending": 1, "unheeded": 0, "invalid": 1,
                                              "out_of_order": 1, "accepted": 2}


def test_seq_gaps_report_the_first_and_newest_seq_seen() -> None:
    gaps = SeqGaps()
    assert gaps.summary()["seq_first"] is None
    for seq in (4, 5, 8, 9):
        gaps.observe(_seq(seq))
    summary = gaps.summary()
    assert (summary["seq_first"], summary["seq_last"], summary["seq_missing"], summary["received"]) == (4, 9, 2, 4)
