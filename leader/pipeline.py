"""The leader's work per haptic tick, as a step function with no I/O.

device state + newest received message → rendered force for the device and a motion message for
the follower. NIMA renders the newest impedance model against the device's own motion now;
DFR renders the newest measured force. With hand–eye coordination on (``hand_eye``), the handle's
motion is scaled and turned into the follower's base frame as the laparoscope shows it before it
is sent and rendered against, and the rendered force is turned back into the handle's frame
(``leader/mapping.py``). Messages come in as encoded bytes through
``on_impedance`` / ``on_force`` (validated, out-of-order ones dropped); staleness is measured on
the leader's own clock from the moment a message arrived. The Zenoh service and the lab run
this same object.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from leader.mapping import VIEW_TO_CAMERA, HandEyeConfig, HandEyeMapping
from leader.motion_deadband import DeadbandConfig, MotionDeadband
from shared import protocol
from shared.geometry import matrix_from_quat
from shared.motion import MotionConfig, MotionDefinition, MotionTracker
from shared.nima import MAX_ORDER, FeedbackMethod, ForceRenderer, ImpedanceModel, RenderConfig, leader_basis
from shared.small import norm


@dataclass(frozen=True)
class LeaderConfig:
    method: FeedbackMethod = FeedbackMethod.NIMA
    render: RenderConfig = field(default_factory=RenderConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    hand_eye: HandEyeConfig | None = None
    """Map the handle into the laparoscope's view: motion scaled and turned into the follower's
    base frame, forces turned back and multiplied by the adjustable gain. None: the handle's
    frame is the follower's base frame, at scale 1 (the simulated console)."""
    deadband: DeadbandConfig = field(default_factory=DeadbandConfig)
    """Which motion samples are sent (``leader.motion_deadband``): by default 0.1 mm, while the
    model in use carries a long-memory law; every tick otherwise."""
    camera_quat_wxyz: tuple[float, float, float, float] | None = None
    """The laparoscope's orientation in the follower's base frame (camera axes: x right, y down
    in the image, z along the optical axis). None: the neutral camera, whose view is the device
    frame itself."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "method", FeedbackMethod(self.method))
        if self.camera_quat_wxyz is not None:
            quat = np.asarray(self.camera_quat_wxyz, dtype=float)
            if quat.shape != (4,) or not np.all(np.isfinite(quat)) or abs(np.linalg.norm(quat) - 1.0) > 1e-6:
                raise ValueError(f"camera_quat_wxyz must be a unit quaternion (w, x, y, z), got {self.camera_quat_wxyz}")


def neutral_camera_rotation(config: HandEyeConfig) -> np.ndarray:
    """R_BC of the camera whose view is the device frame: the mapping then only scales."""
    return (VIEW_TO_CAMERA @ np.asarray(config.device_to_view, dtype=float)).T


class LeaderPipeline:
    def __init__(self, config: LeaderConfig, stamp_ns=None) -> None:
        """``stamp_ns(t_s) -> int`` stamps outgoing messages, strictly increasing (default: t_s
        in ns; a service passes ``protocol.WallStamps``)."""
        self.config = config
        self._stamp_ns = stamp_ns or (lambda t: max(int(round(t * 1e9)), 0))
        self.model_stamp_ns: int | None = None
        """Sender's stamp of the model in use (for publish → apply latency)."""
        self.deadband = MotionDeadband(config.deadband)
        self.order_histogram = [0] * MAX_ORDER
        """How often each order N = 1 … 5 was in an accepted model, per axis (the status')."""
        self.renderer = ForceRenderer(config.render)
        self.tracker = MotionTracker(config.motion, keep_history=True)  # a model may name either definition
        self.impedance_filter = protocol.SequenceFilter()
        self.laws = protocol.LawBook()
        """The last long-memory law received in full, for models that name it (``law_seq``)."""
        self.force_filter = protocol.SequenceFilter()
        self.model: ImpedanceModel | None = None
        self._model_received_s = -np.inf
        self._measured: np.ndarray | None = None
        self._measured_received_s = -np.inf
        self._follower_gone = False
        self.from_lost_follower = {"impedance": 0, "force": 0}
        """Messages of each kind that arrived while no follower's token was present, left unused."""
        self._seq = 0
        self.force_n = np.zeros(3)
        """The rendered force in the follower's base frame (what the tissue pushes, as rendered)."""
        self.device_force_n = np.zeros(3)
        """The force for the handle, in the device's frame."""
        self.mapping = HandEyeMapping(config.hand_eye) if config.hand_eye is not None else None
        if self.mapping is not None:
            self.camera_rot = (matrix_from_quat(np.asarray(config.camera_quat_wxyz, dtype=float))
                               if config.camera_quat_wxyz is not None else neutral_camera_rotation(config.hand_eye))
        self.estopped = False
        """Latched by ``estop``: no force from then on, until the leader is restarted."""
        self._tool_m = np.zeros(3)
        """The tool position sent last (follower frame, from home): where a re-anchor starts."""

    def on_impedance(self, t_s: float, data: bytes) -> None:
        """An impedance message that arrived at ``t_s``."""
        if self._follower_gone:  # its sender's token went: a late model would undo the fade
            self.from_lost_follower["impedance"] += 1
            return
        restarts = self.impedance_filter.restarts
        # While the model in use is stale (the force fading), a follower that restarted (its seq
        # back at 0, its stamps newer) is taken even when no new liveliness token announced it.
        stale = t_s - self._model_received_s > self.config.render.stale_s
        msg = self.impedance_filter.receive(data, protocol.ImpedanceMsg, accept_restart=stale, now_s=t_s)
        if self.impedance_filter.restarts != restarts:
            self.laws.reset()  # a restarted follower's seq numbers name other messages
        if msg is not None:
            msg = self.laws.complete(msg)
        if msg is not None:  # None: not newer, invalid, or naming a law whose message was lost
            self.model, self._model_received_s = protocol.impedance_model(msg), t_s
            self.model_stamp_ns = msg.stamp_ns
            for n in self.model.orders:
                self.order_histogram[n - 1] += 1

    def model_age_s(self, t_s: float) -> float | None:
        """How long ago the model in use arrived (None: none yet)."""
        return None if self.model is None else t_s - self._model_received_s

    def on_force(self, t_s: float, data: bytes) -> None:
        """A force message that arrived at ``t_s``."""
        if self._follower_gone:
            self.from_lost_follower["force"] += 1
            return
        stale = t_s - self._measured_received_s > self.config.render.stale_s
        msg = self.force_filter.receive(data, protocol.ForceMsg, accept_restart=stale, now_s=t_s)
        if msg is not None:
            self._measured, self._measured_received_s = np.array(msg.force_n), t_s

    def on_follower_lost(self, t_s: float) -> None:
        """The follower's liveliness token is gone: what was received counts as stale from now,
        so the force starts its smooth fade at once instead of after ``stale_s``, and nothing
        more is taken until a follower's token is back (``shared/presence.py``)."""
        stale_from = t_s - self.config.render.stale_s
        self._model_received_s = min(self._model_received_s, stale_from)
        self._measured_received_s = min(self._measured_received_s, stale_from)
        self._follower_gone = True

    def on_follower_back(self) -> None:
        """A (restarted) follower appeared: it counts its messages from 0 again."""
        self.impedance_filter.reset()
        self.force_filter.reset()
        self._follower_gone = False

    def estop(self) -> None:
        """Emergency stop: the force goes to zero now and stays there."""
        self.estopped = True
        self.renderer.reset()

    def step(self, t_s: float, state) -> tuple[np.ndarray, bytes | None]:
        """READ (state) → COMPUTE → the force to WRITE to the device, and the motion message
        (None: inside the motion deadband, nothing to send this tick).

        A handle that is not held sends its motion with the clutch engaged: the arm holds, so a
        released handle drifting or pushed by a force never drags the tool.
        """
        pos_m, vel_m_s = self._follower_frame(state)
        kin = self.tracker.update(t_s, pos_m)
        speed = norm(vel_m_s)
        if self.estopped:
            force = np.zeros(3)
        elif self.config.method is FeedbackMethod.DFR:
            force = self.renderer.step_direct(t_s, self._measured, t_s - self._measured_received_s)
        elif self.model is None:
            force = self.renderer.step(t_s, None, np.inf, kin, speed, state.held)
        else:
            increment = self.tracker.increment() if self.model.motion_def is MotionDefinition.INCREMENT else None
            basis = leader_basis(self.model, kin, increment)
            force = self.renderer.step(t_s, self.model, t_s - self._model_received_s, basis, speed, state.held)
        self.force_n = force
        self.device_force_n = force if self.mapping is None else self.mapping.map_force(force, self.camera_rot)
        grip = min(max(float(state.grip), 0.0), 1.0)
        law = self.model is not None and self.model.memory is not None
        if not self.deadband.should_send(t_s, pos_m, vel_m_s, state.quat_wxyz, grip, not state.held, bool(state.held), law):
            return self.device_force_n, None
        msg = protocol.MotionMsg(seq=self._seq, stamp_ns=self._stamp_ns(t_s), pos_m=pos_m, vel_m_s=vel_m_s,
                                 quat_wxyz=state.quat_wxyz, grip=grip, clutch=not state.held, held=bool(state.held))
        self._seq += 1
        return self.device_force_n, protocol.encode(msg)

    def _follower_frame(self, state) -> tuple[np.ndarray, np.ndarray]:
        """The handle's position and velocity as tool motion in the follower's base frame."""
        if self.mapping is None:
            return state.pos_m, state.vel_m_s
        # Releasing the handle presses the clutch: the tool holds, the hand may be repositioned,
        # and motion resumes from the new hand position without a jump.
        self.mapping.clutch(not state.held, state.pos_m, self._tool_m)
        self._tool_m = self.mapping.tool_target(state.pos_m, self.camera_rot)
        return self._tool_m, self.mapping.map_motion(state.vel_m_s, self.camera_rot)  # linear: zero while clutched
