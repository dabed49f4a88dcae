"""Per-key message counters and the periodic ``StatusMsg`` each service publishes."""

from __future__ import annotations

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

    def set_total(self, name: str, messages: int, nbytes: int) -> None:
        self.counts[name] = [messages, nbytes]

    def rates(self, t_s: float) -> dict[str, float]:
        """Messages/s and bytes/s per stream since the last call (``<name>`` and ``<name>_bytes``)."""
        dt = None if self._last_t is None else t_s - self._last_t
        out = {}
        for name, (n, b) in self.counts.items():
            n0, b0 = self._last.get(name, [0, 0])
            if dt and dt > 0:
                out[name[:50]] = (n - n0) / dt
                out[f"{name[:50]}_bytes"] = (b - b0) / dt
        self._last = {k: list(v) for k, v in self.counts.items()}
        self._last_t = t_s
        return dict(list(out.items())[: protocol.MAX_RATES])


def status_message(seq: int, stamp_ns: int, role: str, state: str, rates_hz: dict[str, float],
                   order_histogram=(0, 0, 0, 0, 0), dropped: int = 0, invalid: int = 0) -> bytes:
    clean = {k: min(max(float(v), 0.0), protocol.MAX_RATE_HZ) for k, v in rates_hz.items()}
    return protocol.encode(protocol.StatusMsg(seq=seq, stamp_ns=stamp_ns, role=role, state=state, rates_hz=clean,
                                              order_histogram=tuple(int(x) for x in order_histogram), dropped=dropped, invalid=invalid))
