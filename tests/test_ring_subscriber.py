"""The control streams' subscribers (``shared.transport.RingSubscriber``): zenoh keeps their
samples in a ring of its own; a drain takes every waiting sample, hands on the newest few in
order and counts the others as superseded; a ring that overflowed shows as a full drain and as
seq numbers missing."""

from __future__ import annotations

import time

from nima_app.services_demo import free_port
from shared import protocol
from shared.status import SeqGaps
from shared.transport import RingSubscriber, ZenohOptions, open_session


def _force(seq: int) -> bytes:
    return protocol.encode(protocol.ForceMsg(seq=seq, stamp_ns=seq + 1, force_n=(0.0, 0.0, 0.1)))


def test_a_drain_hands_on_the_newest_in_order_and_counts_every_sample_it_took() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(ZenohOptions(listen=(endpoint,))) as sub_session, open_session(ZenohOptions(connect=(endpoint,))) as pub_session:
        ring = RingSubscriber(sub_session, "test/ring", capacity=32)
        publisher = pub_session.declare_publisher("test/ring")
        time.sleep(0.5)  # the route is up
        got: list[bytes] = []
        gaps = SeqGaps()

        def into(taken: list[bytes]):
            return lambda payload: (taken.append(payload), gaps.observe(payload))

        for seq in range(20):  # one at a time, as a loop drains a 1 kHz stream: each is handed on
            publisher.put(_force(seq))
            deadline = time.monotonic() + 5
            while ring.drain(into(got), 8, gaps.superseded) == 0 and time.monotonic() < deadline:
                time.sleep(0.005)
        assert [protocol.peek(p)[1] for p in got] == list(range(20)) and ring.superseded == 0
        for seq in range(20, 40):  # a backlog of 20: the newest 8 are handed on, 12 superseded
            publisher.put(_force(seq))
        time.sleep(0.5)
        backlog: list[bytes] = []
        assert ring.drain(into(backlog), 8, gaps.superseded) == 8
        assert [protocol.peek(p)[1] for p in backlog] == list(range(32, 40))
        assert ring.counts() == {"taken": 40, "superseded": 12, "full_drains": 0}
        for seq in range(40, 140):  # 100 while the loop looks away: the ring keeps the newest 32
            publisher.put(_force(seq))
        time.sleep(0.5)
        later: list[bytes] = []
        assert ring.drain(into(later), 32, gaps.superseded) == 32
        assert protocol.peek(later[-1])[1] == 139 and ring.counts() == {"taken": 72, "superseded": 12, "full_drains": 1}
        summary = gaps.summary()
        # Holes: 12 superseded unread, 68 that zenoh's full ring dropped before the drain.
        assert summary["seq_missing"] == 12 + 68 and summary["seq_superseded"] == 12 and gaps.not_increasing == 0
        ring.undeclare()
