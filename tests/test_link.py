"""The lab's simulated network link: delay, jitter without reordering, loss, counters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nima_app.link import LinkConfig, SimLink


def _payload(i: int) -> bytes:
    return i.to_bytes(4, "big")


def _index(payload: bytes) -> int:
    return int.from_bytes(payload, "big")


def _run(link: SimLink, n: int, send_dt: float = 1e-3, poll_dt: float = 1e-4, extra_s: float = 0.5):
    """Send n messages at send_dt intervals, poll every poll_dt; returns {index: arrival time}."""
    arrivals: dict[int, float] = {}
    order: list[int] = []
    steps = int(round((n * send_dt + extra_s) / poll_dt))
    ratio = int(round(send_dt / poll_dt))
    sent = 0
    for k in range(steps + 1):
        t = k * poll_dt
        if k % ratio == 0 and sent < n:
            link.send(t, "key", _payload(sent))
            sent += 1
        for key, payload in link.receive(t):
            assert key == "key"
            i = _index(payload)
            assert i not in arrivals
            arrivals[i] = t
            order.append(i)
    return arrivals, order


def test_delay_is_exact_without_jitter() -> None:
    for delay in (0.0, 0.013, 0.15, 0.5):
        link = SimLink(LinkConfig(delay_s=delay), seed=1)
        for i, t in enumerate((0.0, 0.25, 0.2501, 1.7)):
            link.send(t, "k", _payload(i))
            assert link.receive(t + delay - 1e-9) == []
            assert link.receive(t + delay) == [("k", _payload(i))]
            assert link.receive(t + delay + 1.0) == []


def test_messages_queue_in_order_and_arrive_together_when_due() -> None:
    link = SimLink(LinkConfig(delay_s=0.1), seed=0)
    for i in range(5):
        link.send(0.01 * i, "k", _payload(i))
    assert [_index(p) for _, p in link.receive(0.1 + 0.025)] == [0, 1, 2]
    assert [_index(p) for _, p in link.receive(1.0)] == [3, 4]


def test_jitter_delays_but_never_reorders() -> None:
    delay, jitter = 0.01, 0.05
    link = SimLink(LinkConfig(delay_s=delay, jitter_s=jitter), seed=4)
    n = 1000
    arrivals, order = _run(link, n)
    assert order == list(range(n))
    latency = np.array([arrivals[i] - i * 1e-3 for i in range(n)])
    assert np.all(latency >= delay - 1e-9)
    assert np.all(latency <= delay + jitter + 1e-4 + 1e-9)  # poll resolution 0.1 ms
    assert latency.max() - latency.min() > 0.02  # the jitter is there
    assert link.sent == n and link.lost == 0


def test_jitter_is_uniform_when_messages_are_sparse() -> None:
    # Sent further apart than the jitter, no message waits for an earlier one: the extra delay
    # is the uniform draw on [0, jitter_s] itself.
    delay, jitter = 0.02, 0.01
    link = SimLink(LinkConfig(delay_s=delay, jitter_s=jitter), seed=9)
    n = 400
    arrivals, order = _run(link, n, send_dt=0.02, poll_dt=1e-4)
    assert order == list(range(n))
    extra = np.array([arrivals[i] - i * 0.02 - delay for i in range(n)])
    assert np.all(extra >= -1e-9) and np.all(extra <= jitter + 1e-4 + 1e-9)
    assert abs(extra.mean() - jitter / 2) < 0.001
    assert extra.std() == pytest.approx(jitter / math.sqrt(12), rel=0.15)


def test_loss_fraction_and_determinism() -> None:
    n = 20000
    payloads = [_payload(i) for i in range(n)]

    def survivors(seed: int, loss: float) -> tuple[list[int], SimLink]:
        link = SimLink(LinkConfig(loss=loss), seed=seed)
        got = []
        for i, p in enumerate(payloads):
            link.send(i * 1e-3, "k", p)
            got += [_index(q) for _, q in link.receive(i * 1e-3)]
        return got, link

    for loss in (0.05, 0.2, 0.5):
        got, link = survivors(7, loss)
        sd = math.sqrt(loss * (1 - loss) / n)
        assert abs(link.lost / n - loss) < 5 * sd, (loss, link.lost)
        assert link.sent == n
        assert len(got) == n - link.lost
        assert got == sorted(got)  # order kept among survivors
    a, _ = survivors(7, 0.2)
    b, _ = survivors(7, 0.2)
    c, _ = survivors(8, 0.2)
    assert a == b
    assert a != c


def test_counters_count_sent_lost_and_bytes() -> None:
    link = SimLink(LinkConfig(delay_s=0.01), seed=0)
    sizes = [1, 10, 100, 1000]
    for i, size in enumerate(sizes):
        link.send(0.001 * i, "k", b"x" * size)
    assert (link.sent, link.lost, link.bytes_sent) == (4, 0, sum(sizes))

    lossy = SimLink(LinkConfig(loss=0.5), seed=3)
    for i in range(400):
        lossy.send(0.001 * i, "k", b"abc")
    received = lossy.receive(10.0)
    assert lossy.sent == 400
    assert 100 < lossy.lost < 300
    assert len(received) == lossy.sent - lossy.lost
    assert lossy.bytes_sent == 3 * 400  # bytes handed to the link, lost ones included


@pytest.mark.parametrize("kwargs", [
    {"delay_s": -0.001},
    {"jitter_s": -0.01},
    {"loss": -0.1},
    {"loss": 1.0},
    {"loss": 1.5},
    {"delay_s": float("nan")},
    {"jitter_s": float("nan")},
    {"loss": float("nan")},
])
def test_link_config_rejects_invalid(kwargs) -> None:
    with pytest.raises(ValueError):
        LinkConfig(**kwargs)


def test_link_config_accepts_valid() -> None:
    cfg = LinkConfig(delay_s=0.5, jitter_s=0.01, loss=0.999)
    assert cfg.loss == 0.999
    LinkConfig()  # the defaults: a perfect link
