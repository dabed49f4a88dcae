"""The follower's work per sensor sample, as a step function with no I/O.

sensor sample → offset/gravity/friction removal → tip force → NIMA identification → impedance
message (every 1/``publish_hz``); motion messages from the leader → the arm's target. The Zenoh
service and the in-process lab run this same object: what the lab measures is what the
service does. Messages go out as (kind, encoded bytes) pairs for the caller to publish.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Callable

import numpy as np

from follower.model_stream import ModelStream, StreamCounts, pipeline_clock_ns
from follower.model_worker import ModelWorker
from follower.safety import TipLimits, bounded_target
from shared import protocol
from shared.motion import MotionConfig, MotionTracker
from shared.nima import FeedbackMethod, IdentifyConfig, ImpedanceModel, ModelKind


class MotionSource(str, Enum):
    """What the force is identified against.

    ``command`` (default, the thesis' wording): the leader's motion commands as they arrive.
    The model then maps the leader's own motion to the force it will meet, the arm's tracking
    lag included, which is exactly what the leader renders it against: in the lab (peg transfer,
    no delay) NIMA's contact MAE is 0.087 N this way against 0.144 N with ``robot``, where the
    arm's ~40 ms lag separates the identified motion from the rendered one.
    ``robot``: the arm's measured tip motion, expressed in the leader frame.
    """

    ROBOT = "robot"
    COMMAND = "command"


@dataclass(frozen=True)
class FollowerConfig:
    method: FeedbackMethod = FeedbackMethod.NIMA
    identify: IdentifyConfig = field(default_factory=IdentifyConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    motion_source: MotionSource = MotionSource.COMMAND
    publish_hz: float = 100.0
    """Rate at which models are identified (and, with ``publish="fixed"``, published)."""
    publish: str = "change"
    """``fixed``: every model; ``change``: only a model the leader would feel as different from
    the last one sent (``perceptibly_different``), or after ``keepalive_s`` without one."""
    jnd_fraction: float = 0.08
    jnd_floor_n: float = 0.05
    keepalive_s: float = 0.05
    """Below the leader's 0.1 s staleness limit, so a quiet link never fades the force."""
    law_refresh_s: float = 0.1
    """With ``publish="change"``, a model whose long-memory law the leader would not feel as
    different from the last law sent in full names that one (``law_seq``) instead of carrying
    its own; a law goes out in full again at least this often, so a lost one is replaced before
    the leader's staleness limit. 0: every model carries its law."""
    force_hz: float = 1000.0
    """Rate of the measured-force stream (DFR)."""
    stale_command_s: float = 0.1
    """Motion commands older than this make the arm hold where it is."""
    tare_s: float = 0.2
    """Start-up time at rest, out of contact, used to tare the sensor."""
    home_tip_m: tuple[float, float, float] = (0.0, 0.0, 0.010)
    """Tip position for the leader's workspace centre: tip = home + leader position."""
    limits: TipLimits = field(default_factory=TipLimits)
    """Workspace box (around the home tip) and speed bound applied to every target the arm is
    given."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "method", FeedbackMethod(self.method))
        object.__setattr__(self, "motion_source", MotionSource(self.motion_source))
        if self.publish not in ("fixed", "change"):
            raise ValueError(f"publish must be fixed or change, got {self.publish!r}")
        if not (self.law_refresh_s >= 0 and math.isfinite(self.law_refresh_s)):
            raise ValueError(f"law_refresh_s must be >= 0, got {self.law_refresh_s}")
        for name in ("publish_hz", "force_hz", "stale_command_s", "tare_s", "keepalive_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")


def follower_config_for(method: str, identify: IdentifyConfig | None = None, **kwargs) -> FollowerConfig:
    """The follower's configuration for 'nima', 'ima' (NIMA with orders (1,) and no long-memory
    layer, the thesis' linear form) or 'dfr'."""
    if method not in ("nima", "ima", "dfr"):
        raise ValueError(f"method must be nima, ima or dfr, got {method!r}")
    identify = identify or IdentifyConfig()
    if method == "ima":
        identify = replace(identify, orders=(1,), model=ModelKind.NIMA)
    feedback = FeedbackMethod.DFR if method == "dfr" else FeedbackMethod.NIMA
    return FollowerConfig(method=feedback, identify=identify, **kwargs)


@dataclass
class FollowerCounters:
    samples: int = 0
    forces: int = 0
    clamped: int = 0
    """Targets moved by the workspace box or the speed bound (a jump, or a command outside)."""
    from_lost_leader: int = 0
    """Motion messages that arrived while no leader's token was present, left unused."""


class FollowerPipeline:
    def __init__(self, config: FollowerConfig, extractor, stamp_ns: Callable[[float], int] | None = None,
                 background: bool = False) -> None:
        """``stamp_ns`` turns the pipeline's time into message stamps (default: the same clock in
        ns; a service passes the wall clock so that receivers can measure latency).
        ``background``: identify in a process of its own (``follower.model_worker``), so that
        ``step`` returns at once and a model goes out at a later step, when it is ready (the
        service's real-time loop; ``stamp_ns`` must then be a module-level function, such as
        ``protocol.WallStamps``); otherwise within the step that completes its window
        (``follower.model_stream``), which keeps a lab run deterministic. ``close`` stops the
        process. Identification and the change rule's counts are in ``stream_counts``."""
        self.config = config
        self._stamp_ns = stamp_ns or pipeline_clock_ns
        self.extractor = extractor
        self.home_tip_m = np.array(config.home_tip_m, dtype=float)
        self._robot_motion = MotionTracker(config.motion)
        self._command_motion = MotionTracker(config.motion)
        self._motion_filter = protocol.SequenceFilter()
        self._command: protocol.MotionMsg | None = None
        self._command_t_s = -np.inf
        self._leader_gone = False
        """Set while the leader's token is gone; a leader that never declared one is obeyed."""
        self._t0: float | None = None
        self._pending: list[tuple[float, np.ndarray, np.ndarray]] = []
        self._next_model_s = 0.0
        self._next_force_s = 0.0
        self._force_seq = 0
        self.tip_force_n = np.zeros(3)
        self._robot_tip_m: np.ndarray | None = None
        self._target_m: np.ndarray | None = None
        """The last target given to the arm, None while holding: where the speed bound starts."""
        self._target_t_s = -np.inf
        self.estopped = False
        """Latched by ``estop``: the arm holds until the follower is restarted."""
        self.counters = FollowerCounters()
        models = config.method is not FeedbackMethod.DFR
        self._stream = ModelStream(config, self._stamp_ns) if models and not background else None
        self.worker = ModelWorker(config, self._stamp_ns) if models and background else None

    @property
    def stream_counts(self) -> StreamCounts:
        """Models identified, sent and refused, and the orders sent, wherever they are identified."""
        source = self._stream or self.worker
        return source.counts if source is not None else StreamCounts()

    @property
    def order_histogram(self) -> list[int]:
        return self.stream_counts.order_histogram

    @property
    def last_model(self) -> ImpedanceModel | None:
        """The newest model identified, when identified here (not in the background)."""
        return self._stream.last_model if self._stream is not None else None

    def close(self) -> None:
        """Stop the identification process, if any (models still being identified are not sent)."""
        if self.worker is not None:
            self.worker.close()

    # -- inputs

    def on_motion(self, t_s: float, data: bytes) -> None:
        """A motion message that arrived at ``t_s``."""
        if self._leader_gone:  # its sender's token went: nothing it still sends is acted on
            self.counters.from_lost_leader += 1
            return
        # While the arm holds for want of fresh commands, a leader that restarted (its seq back
        # at 0, its stamps newer) is obeyed even when no new liveliness token announced it.
        holding = self._command is None or t_s - self._command_t_s > self.config.stale_command_s
        msg = self._motion_filter.receive(data, protocol.MotionMsg, accept_restart=holding, now_s=t_s)
        if msg is None:
            return
        if holding:  # the end of a hold: no derivative across the gap, or across two handles
            self._command_motion = MotionTracker(self.config.motion)
        self._command, self._command_t_s = msg, t_s
        # Derivatives from the leader's own sampling times: arrival times bunch up on a network.
        self._command_motion.update(msg.stamp_ns * 1e-9, np.array(msg.pos_m))

    def on_leader_lost(self) -> None:
        """The leader's liveliness token is gone: hold now, not ``stale_command_s`` later, and
        act on no motion until a leader's token is back (``shared/presence.py``)."""
        self._command, self._command_t_s = None, -np.inf
        self._leader_gone = True

    def on_leader_back(self) -> None:
        """A (restarted) leader appeared: it counts from 0 again. Its token's loss made the arm
        hold, so its first command is the end of a hold: followed from where the arm is, at the
        bounded speed."""
        self._motion_filter.reset()
        self._leader_gone = False

    @property
    def motion_filter(self) -> protocol.SequenceFilter:
        return self._motion_filter

    def estop(self) -> None:
        """Emergency stop: hold the arm from now on, whatever the leader sends."""
        self.estopped = True

    def requested_target(self, t_s: float) -> np.ndarray | None:
        """The tip position the leader asks for (world frame), or None: hold (emergency stop,
        still taring, no command yet, stale, or clutched)."""
        cmd = self._command
        if self.estopped or not self.extractor.tared:  # the sensor tares at rest: do not move before it has
            return None
        if cmd is None or cmd.clutch or t_s - self._command_t_s > self.config.stale_command_s:
            return None
        return self.home_tip_m + np.array(cmd.pos_m)

    def robot_target(self, t_s: float) -> np.ndarray | None:
        """The target to give the arm now: the requested one inside the workspace box, reached
        no faster than the speed bound from the previous target (or, after a hold, from where
        the arm is), so a jump in the commands is followed at the bounded speed, not executed.
        None: hold."""
        requested = self.requested_target(t_s)
        if requested is None or (self._target_m is None and self._robot_tip_m is None):
            self._target_m = None
            return None
        start = self._robot_tip_m if self._target_m is None else self._target_m
        dt = 0.0 if self._target_m is None else max(t_s - self._target_t_s, 0.0)
        offset, clamped = bounded_target(start - self.home_tip_m, requested - self.home_tip_m, dt, self.config.limits)
        self.counters.clamped += int(clamped)
        self._target_m, self._target_t_s = self.home_tip_m + offset, t_s
        return self._target_m.copy()

    @property
    def grip(self) -> float:
        return 0.0 if self._command is None else self._command.grip

    # -- the sample

    def step(self, t_s: float, raw_force_n: np.ndarray, robot) -> list[tuple[str, bytes]]:
        """One sensor sample with the arm's state; returns the messages to publish."""
        cfg = self.config
        if self._t0 is None:
            self._t0 = t_s
            self._next_model_s = self._next_force_s = t_s
        self.counters.samples += 1
        self._robot_tip_m = np.array(robot.tip_pos_m, dtype=float)
        if not self.extractor.tared:
            self.extractor.add_tare_sample(raw_force_n, robot.quat_wxyz)
            if t_s - self._t0 >= cfg.tare_s:
                self.extractor.finish_tare()
            return []
        self.tip_force_n = self.extractor.extract(raw_force_n, robot.quat_wxyz, robot.tip_vel_m_s, robot.tip_pos_m)
        self._robot_motion.update(t_s, robot.tip_pos_m - self.home_tip_m)
        out: list[tuple[str, bytes]] = []
        if cfg.method is FeedbackMethod.DFR:
            if t_s >= self._next_force_s:
                self._next_force_s += 1.0 / cfg.force_hz * max(1, int((t_s - self._next_force_s) * cfg.force_hz) + 1)
                msg = protocol.ForceMsg(seq=self._force_seq, stamp_ns=self._stamp_ns(t_s), force_n=np.clip(self.tip_force_n, -protocol.MAX_FORCE_N, protocol.MAX_FORCE_N))
                self._force_seq += 1
                self.counters.forces += 1
                out.append(("force", protocol.encode(msg)))
            return out
        tracker = self._robot_motion if cfg.motion_source is MotionSource.ROBOT else self._command_motion
        self._pending.append((t_s, tracker.unanchored_basis(), self.tip_force_n.copy()))
        if self.worker is not None:
            out.extend(self.worker.take())
        if t_s >= self._next_model_s:
            self._next_model_s += 1.0 / cfg.publish_hz * max(1, int((t_s - self._next_model_s) * cfg.publish_hz) + 1)
            if self.worker is None:
                out.extend(self._stream.models(t_s, [_batch(self._pending)]))
                self._pending = []
            elif self.worker.submit(t_s, _batch(self._pending)):  # else: still busy, the samples wait for the next window
                self._pending = []
        return out


def _batch(samples: list[tuple[float, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t, motion, force = zip(*samples)
    return np.array(t), np.array(motion), np.array(force)
