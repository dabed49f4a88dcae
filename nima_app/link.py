"""A simulated network link for the in-process lab: one-way delay, jitter and loss.

Messages keep their order (Zenoh runs over TCP here), so jitter delays a message and those
behind it rather than reordering them. Deterministic for a seed.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LinkConfig:
    delay_s: float = 0.0
    jitter_s: float = 0.0
    """Extra delay drawn uniformly from [0, jitter_s] per message."""
    loss: float = 0.0
    """Probability that a message is dropped."""

    def __post_init__(self) -> None:
        if not (self.delay_s >= 0 and self.jitter_s >= 0 and 0 <= self.loss < 1):
            raise ValueError(f"invalid link: {self}")


class SimLink:
    def __init__(self, config: LinkConfig, seed: int = 0) -> None:
        self.config = config
        self._rng = np.random.default_rng(seed)
        self._queue: deque[tuple[float, str, bytes]] = deque()
        self._last_due = -np.inf
        self.sent = 0
        self.lost = 0
        self.bytes_sent = 0

    def send(self, t_s: float, key: str, payload: bytes) -> None:
        self.sent += 1
        self.bytes_sent += len(payload)
        if self.config.loss and self._rng.random() < self.config.loss:
            self.lost += 1
            return
        due = t_s + self.config.delay_s + (self._rng.uniform(0, self.config.jitter_s) if self.config.jitter_s else 0.0)
        due = max(due, self._last_due)
        self._last_due = due
        self._queue.append((due, key, payload))

    def receive(self, t_s: float) -> list[tuple[str, bytes]]:
        """Messages due by t_s, in order."""
        out = []
        while self._queue and self._queue[0][0] <= t_s:
            _, key, payload = self._queue.popleft()
            out.append((key, payload))
        return out
