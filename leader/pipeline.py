"""The leader's work per haptic tick, as a step function with no I/O.

device state + newest received message → rendered force for the device and a motion message for
the follower. NIMA renders the newest impedance model against the device's own motion now;
DFR renders the newest measured force. Messages come in as encoded bytes through
``on_impedance`` / ``on_force`` (validated, out-of-order ones dropped); staleness is measured on
the leader's own clock from the moment a message arrived. The Zenoh service and the lab run
this same object.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shared import protocol
from shared.motion import MotionConfig, MotionTracker
from shared.nima import FeedbackMethod, ForceRenderer, ImpedanceModel, RenderConfig, leader_basis


@dataclass(frozen=True)
class LeaderConfig:
    method: FeedbackMethod = FeedbackMethod.NIMA
    render: RenderConfig = field(default_factory=RenderConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)

    def __post_init__(self) -> None:
        object.__setattr__(self, "method", FeedbackMethod(self.method))


class LeaderPipeline:
    def __init__(self, config: LeaderConfig, stamp_ns=None) -> None:
        """``stamp_ns(t_s) -> int`` stamps outgoing messages (default: t_s in ns)."""
        self.config = config
        self._stamp_ns = stamp_ns or (lambda t: max(int(round(t * 1e9)), 0))
        self.model_stamp_ns: int | None = None
        """Sender's stamp of the model in use (for publish → apply latency)."""
        self.renderer = ForceRenderer(config.render)
        self.tracker = MotionTracker(config.motion)
        self.impedance_filter = protocol.SequenceFilter()
        self.force_filter = protocol.SequenceFilter()
        self.model: ImpedanceModel | None = None
        self._model_received_s = -np.inf
        self._measured: np.ndarray | None = None
        self._measured_received_s = -np.inf
        self._seq = 0
        self.force_n = np.zeros(3)

    def on_impedance(self, t_s: float, data: bytes) -> None:
        msg = self.impedance_filter.receive(data, protocol.ImpedanceMsg)
        if msg is not None:
            self.model, self._model_received_s = protocol.impedance_model(msg), t_s
            self.model_stamp_ns = msg.stamp_ns

    def on_force(self, t_s: float, data: bytes) -> None:
        msg = self.force_filter.receive(data, protocol.ForceMsg)
        if msg is not None:
            self._measured, self._measured_received_s = np.array(msg.force_n), t_s

    def on_follower_lost(self, t_s: float) -> None:
        """The follower's liveliness token is gone: what was received counts as stale from now,
        so the force starts its smooth fade at once instead of after ``stale_s``."""
        stale_from = t_s - self.config.render.stale_s
        self._model_received_s = min(self._model_received_s, stale_from)
        self._measured_received_s = min(self._measured_received_s, stale_from)

    def on_follower_back(self) -> None:
        """A (restarted) follower appeared: it counts its messages from 0 again."""
        self.impedance_filter.reset()
        self.force_filter.reset()

    def step(self, t_s: float, state) -> tuple[np.ndarray, bytes]:
        """READ (state) → COMPUTE → the force to WRITE to the device, and the motion message.

        A handle that is not held sends its motion with the clutch engaged: the arm holds, so a
        released handle drifting or pushed by a force never drags the tool.
        """
        kin = self.tracker.update(t_s, state.pos_m)
        speed = float(np.linalg.norm(state.vel_m_s))
        if self.config.method is FeedbackMethod.DFR:
            force = self.renderer.step_direct(t_s, self._measured, t_s - self._measured_received_s)
        elif self.model is None:
            force = self.renderer.step(t_s, None, np.inf, kin, speed, state.held)
        else:
            basis = leader_basis(self.model, kin, self.tracker.increment())
            force = self.renderer.step(t_s, self.model, t_s - self._model_received_s, basis, speed, state.held)
        self.force_n = force
        msg = protocol.MotionMsg(seq=self._seq, stamp_ns=self._stamp_ns(t_s), pos_m=state.pos_m, vel_m_s=state.vel_m_s,
                                 quat_wxyz=state.quat_wxyz, grip=float(np.clip(state.grip, 0.0, 1.0)),
                                 clutch=not state.held, held=bool(state.held))
        self._seq += 1
        return force, protocol.encode(msg)
