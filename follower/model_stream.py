"""From a window's samples to the impedance messages the follower sends.

Identification (``ContactModelIdentifier``), the change rule (send only what the leader would
feel differ from the last model sent, or a keep-alive), the law reference (name the last law
sent in full instead of carrying an unchanged one) and encoding, as one object with no I/O. The
follower's pipeline runs it within the sample that completes a window (the lab: deterministic),
or a process of its own runs it beside the real-time loop (``follower.model_worker``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from shared import protocol
from shared.nima import ImpedanceModel, change_felt, laws_differ
from shared.nima.layers import ContactModelIdentifier


@dataclass
class StreamCounts:
    models: int = 0
    """Models identified."""
    published: int = 0
    """Models sent."""
    unsendable: int = 0
    """Models the wire's validation refused (never sent; the leader fades them out as stale)."""
    order_histogram: list[int] = field(default_factory=lambda: [0] * protocol.MAX_ORDER)
    """Models sent, by the order of each axis (``order_histogram[k]``: axes of order k + 1)."""


def pipeline_clock_ns(t_s: float) -> int:
    """Message stamps from the pipeline's own time (the lab)."""
    return max(int(round(t_s * 1e9)), 0)


class ModelStream:
    def __init__(self, config, stamp_ns: Callable[[float], int] = pipeline_clock_ns) -> None:
        """``config``: the follower's (``follower.pipeline.FollowerConfig``): what is identified,
        how often, and the change rule's thresholds."""
        import shared.nima.kernels  # noqa: F401  (compiled or loaded now, not at the first window of a loop)

        self.config = config
        self._stamp_ns = stamp_ns
        self.identifier = ContactModelIdentifier(config.identify, config.motion.definition, config.motion.increment_s)
        self.counts = StreamCounts()
        self.last_model: ImpedanceModel | None = None
        self._model_seq = 0
        self._sent_model: ImpedanceModel | None = None
        self._sent_t_s = -np.inf
        self._full_law: tuple[int, float, ImpedanceModel] | None = None
        """The last model sent with its law in full: its seq, its time and the model."""

    def models(self, t_s: float, batches: list[tuple[np.ndarray, np.ndarray, np.ndarray]], waited_s: float = 0.0) -> list[tuple[str, bytes]]:
        """Identify after adding ``batches`` (times, motion bases, tip forces) in order; the model
        as a message if the leader would feel it differ from the last one sent (or one is due).
        ``t_s``: the pipeline time of the newest sample; ``waited_s``: how long after it this runs
        (``follower.model_worker``), added to the window's age."""
        cfg = self.config
        for t, motion, force in batches:
            self.identifier.add_batch(t, motion, force)
        model, _ = self.identifier.identify()
        self.last_model = model
        self.counts.models += 1
        due = cfg.publish == "fixed" or t_s - self._sent_t_s >= cfg.keepalive_s
        felt = None if due else change_felt(model, self._sent_model, cfg.jnd_fraction, cfg.jnd_floor_n)
        if not (due or felt is not None):
            return []
        try:
            return [("impedance", self._encode(t_s, model, law_felt=True if felt == "law" else None, waited_s=waited_s))]
        except protocol.ProtocolError:  # nothing the wire refuses is sent: the leader fades
            self.counts.unsendable += 1
            return []

    def _encode(self, t_s: float, model: ImpedanceModel, law_felt: bool | None, waited_s: float) -> bytes:
        """``law_felt``: the change rule already found the law felt against the last one sent."""
        # One clock reading: the window's end is the model's newest sample, never after the stamp.
        stamp_ns = self._stamp_ns(t_s)
        window_end_ns = max(stamp_ns - max(int(round((t_s - model.window_end_s + waited_s) * 1e9)), 0), 0)
        law_seq, rendered = self._law_reference(t_s, model, law_felt)
        msg = protocol.impedance_msg(model, seq=self._model_seq, stamp_ns=stamp_ns, window_end_ns=window_end_ns, law_seq=law_seq)
        data = protocol.encode(msg)
        if model.memory is not None and law_seq is None:
            self._full_law = (self._model_seq, t_s, model)
        self._model_seq += 1
        self.counts.published += 1
        for n in model.orders:
            self.counts.order_histogram[n - 1] += 1
        self._sent_model, self._sent_t_s = rendered, t_s  # what the leader renders: the change rule's reference
        return data

    def _law_reference(self, t_s: float, model: ImpedanceModel, law_felt: bool | None) -> tuple[int | None, ImpedanceModel]:
        """The seq of the last law sent in full if this model may name it instead of carrying its
        own (the leader would not feel the difference, and it is recent), and the model the leader
        will then render. When the last model sent renders that law, the change rule's verdict on
        the law (``law_felt``), when it reached one, is this comparison's."""
        cfg = self.config
        if model.memory is None or self._full_law is None or cfg.publish != "change" or cfg.law_refresh_s <= 0:
            return None, model
        seq, sent_s, full = self._full_law
        if law_felt is not None and (self._sent_model is None or self._sent_model.memory is not full.memory):
            law_felt = None  # the verdict was against another law
        if t_s - sent_s >= cfg.law_refresh_s or law_felt or (
                law_felt is None and laws_differ(model, full, cfg.jnd_fraction, cfg.jnd_floor_n)):
            return None, model
        return seq, replace(model, memory=full.memory)
