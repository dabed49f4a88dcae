"""The control streams' subscribers (``shared.transport.RingSubscriber``): zenoh keeps their
samples in a ring of its own, the loop drains it, in order, a bounded number at a time, and a
ring that overflowed shows as seq numbers missing."""

from __future__ import annotations

import time

from nima_app.services_demo import free_port
from shared import protocol
from shared.status import SeqGaps
from shared.transport import RingSubscriber, ZenohOptions, open_session


def _force(seq: int) -> bytes:
    return protocol.encode(protocol.ForceMsg(seq=seq, stamp_ns=seq + 1, force_n=(0.0, 0.0, 0.1)))


def test_a_ring_is_drained_in_order_a_bounded_number_at_a_time_and_overflow_is_seen_as_gaps() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(ZenohOptions(listen=(endpoint,))) as sub_session, open_session(ZenohOptions(connect=(endpoint,))) as pub_session:
        ring = RingSubscriber(sub_session, "test/ring", capacity=32)
        publisher = pub_session.declare_publisher("test/ring")
        time.sleep(0.5)  # the route is up
        for seq in range(20):
            publisher.put(_force(seq))
        got: list[bytes] = []
        deadline = time.monotonic() + 10
        while len(got) < 20 and time.monotonic() < deadline:
            assert ring.drain(got.append, limit=8) <= 8
            time.sleep(0.01)
        assert [protocol.peek(p)[1] for p in got] == list(range(20))
        for seq in range(20, 120):  # 100 samples while the loop looks away: the ring keeps the newest 32
            publisher.put(_force(seq))
        time.sleep(0.5)
        gaps = SeqGaps()
        for payload in got:
            gaps.observe(payload)
        later: list[bytes] = []
        while ring.drain(later.append):
            pass
        for payload in later:
            gaps.observe(payload)
        assert len(later) == 32 and protocol.peek(later[-1])[1] == 119
        assert gaps.missing == 100 - 32 and gaps.not_increasing == 0
        ring.undeclare()
