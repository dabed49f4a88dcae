"""The in-process lab: follower and leader pipelines on the simulated world, joined by links.

One process, one clock. Every 0.5 ms the world advances and the sensor is sampled (2 kHz);
every 1 ms the leader reads its device, renders and sends a motion message (1 kHz), and the
device's physics advance. Messages cross ``SimLink``s in both directions as encoded bytes, so
the lab runs exactly the objects and the wire the Zenoh services run. The hand that holds the
handle is a mass–spring–damper following the scenario's intended path: rendered force pushes
it, the loop is closed, and stability is measured, not assumed.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from follower.pipeline import FollowerConfig, FollowerPipeline, follower_config_for
from follower.tip_force import NominalCompensation
from follower.world import SurgicalWorld, WorldConfig
from follower.zeroing import ZeroingConfig, with_zeroing
from leader.devices.sim import HandConfig, SimDeviceConfig, SimHapticDevice, SimOperatorHand
from leader.motion_deadband import DeadbandConfig
from leader.pipeline import LeaderConfig, LeaderPipeline
from nima_app.link import LinkConfig, SimLink
from nima_app.scenario import PegTransfer
from shared.nima import FeedbackMethod, IdentifyConfig, ModelKind, RenderConfig
from shared.status import refused


MODEL_METHODS = tuple(kind.value for kind in ModelKind)
"""The impedance methods by model (``IdentifyConfig.model``): nima, memory, nima+memory."""
LAB_METHODS = MODEL_METHODS + ("ima", "dfr")


@dataclass(frozen=True)
class LabConfig:
    method: str = "nima"
    """'nima' (the thesis' window alone), 'memory' (the long-memory law alone), 'nima+memory'
    (the law and the window on its residual), 'ima' (the window with N = 1) or 'dfr'."""
    one_way_s: float = 0.0
    """Delay of each link, leader → follower and follower → leader: half the round trip."""
    jitter_s: float = 0.0
    loss: float = 0.0
    seed: int = 0
    publish: str = "change"
    """The follower's publication: every model (``fixed``) or perceptible changes (``change``)."""
    extractor: str = "tfe"
    """Tip force from the sensor: ``tfe`` (the network in ``tfe_model``; by default the shipped
    temporal TFE, trained across simulated rigs), ``nominal`` (offset, weight and friction
    removed with nominal parameters), ``true`` (the world's noise-free tip force, to measure
    what extraction costs) or ``true+noise`` (that force plus the sensor's white noise: what the
    best extractor for this sensor would give)."""
    tfe_model: str | None = None
    """For ``tfe``: a file from ``nima train-tfe``; None: the shipped one
    (``follower.tfe.extractor.SHIPPED_SIM_MODEL``)."""
    zeroing: ZeroingConfig = field(default_factory=ZeroingConfig)
    """The sensor's offset re-estimated while the tool is free (not for ``true``)."""
    world: WorldConfig = field(default_factory=WorldConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    deadband: DeadbandConfig = field(default_factory=DeadbandConfig)
    """Which motion samples the leader sends: by default 0.1 mm while the model has a long-memory
    law (``nima+memory``, ``memory``), every tick otherwise."""
    identify: IdentifyConfig = field(default_factory=IdentifyConfig)
    device: SimDeviceConfig = field(default_factory=SimDeviceConfig)
    hand: HandConfig = field(default_factory=HandConfig)

    def __post_init__(self) -> None:
        if self.method not in LAB_METHODS:
            raise ValueError(f"method must be one of {', '.join(LAB_METHODS)}, got {self.method!r}")


@dataclass(frozen=True)
class LabRun:
    """Time series of one run. Leader series at 1 kHz, follower series at 2 kHz."""

    config: LabConfig
    leader_t_s: np.ndarray
    rendered_n: np.ndarray
    handle_pos_m: np.ndarray
    held: np.ndarray
    follower_t_s: np.ndarray
    measured_n: np.ndarray
    """The follower's tip-force estimate (what DFR sends: the thesis' ground truth)."""
    true_n: np.ndarray
    """The noise-free tip force of the world."""
    tip_pos_m: np.ndarray
    window_t_s: np.ndarray
    window_orders: np.ndarray
    counters: dict


def follower_config(config: LabConfig) -> FollowerConfig:
    method, identify = config.method, config.identify
    if method in MODEL_METHODS:  # NIMA feedback with that model
        method, identify = "nima", replace(identify, model=ModelKind(method))
    return follower_config_for(method, identify, home_tip_m=config.world.home_tip_m, publish=config.publish)


class _TrueTipForce:
    """An oracle extractor for the lab: the world's noise-free tip force, or with ``noise_n``
    the tip force plus white noise of that SD per axis — the sensor's own noise, the best any
    extractor could do with this sensor — drawn from a stream of its own (the world's draws are
    the same as without it)."""

    tared = True

    def __init__(self, world: SurgicalWorld, noise_n: float = 0.0, seed: int = 0, draw: int = 0) -> None:
        self.world = world
        self.noise_n = noise_n
        self._rng = np.random.default_rng([seed, 16] if draw == 0 else [seed, 16, draw])

    def add_tare_sample(self, raw_n, quat_wxyz) -> None:
        pass

    def finish_tare(self) -> None:
        pass

    def extract(self, raw_n, quat_wxyz, tip_vel_m_s, tip_pos_m=None):
        if self.noise_n > 0.0:
            return self.world.tip_force_n + self._rng.normal(0.0, self.noise_n, 3)
        return self.world.tip_force_n.copy()


def _extractor(config: LabConfig, world: SurgicalWorld):
    if config.extractor == "true":
        return _TrueTipForce(world)
    if config.extractor == "true+noise":
        return _TrueTipForce(world, config.world.noise_n, config.seed, config.world.noise_draw)
    if config.extractor == "nominal":
        extractor = NominalCompensation(config.world.tool_mass_kg, config.world.trocar)
    elif config.extractor == "tfe":
        from follower.tfe.extractor import load_extractor

        extractor = load_extractor(config.tfe_model)
    else:
        raise ValueError(f"extractor must be nominal, tfe, true or true+noise, got {config.extractor!r}")
    return with_zeroing(extractor, config.zeroing, 1.0 / world.rate_hz)


def run_lab(config: LabConfig, scenario: PegTransfer | None = None,
            progress: Callable[[float], None] | None = None) -> LabRun:
    scenario = scenario or PegTransfer()
    world = SurgicalWorld(config.world, seed=config.seed)
    follower = FollowerPipeline(follower_config(config), _extractor(config, world))
    method = FeedbackMethod.DFR if config.method == "dfr" else FeedbackMethod.NIMA
    leader = LeaderPipeline(LeaderConfig(method=method, render=config.render, deadband=config.deadband))
    device = SimHapticDevice(config.device, SimOperatorHand(config.hand, scenario.path))
    link = LinkConfig(config.one_way_s, config.jitter_s, config.loss)
    to_leader, to_follower = SimLink(link, seed=config.seed + 1), SimLink(link, seed=config.seed + 2)

    n_world = int(round(scenario.duration_s * config.world.rate_hz))
    per_leader_tick = int(round(config.world.rate_hz / config.device.rate_hz))
    leader_dt = 1.0 / config.device.rate_hz
    lt, rendered, handle, held = [], [], [], []
    ft = np.empty(n_world)
    measured = np.empty((n_world, 3))
    true = np.empty((n_world, 3))
    tip = np.empty((n_world, 3))
    orders: list[tuple[int, int, int]] = []
    order_t: list[float] = []
    device.connect()
    try:
        for k in range(n_world):
            world.step()
            t = world.t_s
            for _, payload in to_follower.receive(t):
                follower.on_motion(t, payload)
            world.command_tip(follower.robot_target(t))
            world.grasped = follower.grip > 0.5
            raw, robot = world.read_sensor()
            for kind, payload in follower.step(t, raw, robot):
                to_leader.send(t, kind, payload)
                if kind == "impedance":
                    orders.append(follower.last_model.orders)
                    order_t.append(t)
            ft[k], measured[k], true[k], tip[k] = t, follower.tip_force_n, world.tip_force_n, robot.tip_pos_m
            if k % per_leader_tick == per_leader_tick - 1:
                for kind, payload in to_leader.receive(t):
                    (leader.on_impedance if kind == "impedance" else leader.on_force)(t, payload)
                device.step(leader_dt)  # the handle's physics up to now, under the last force
                state = replace(device.read(), grip=scenario.grip(t))
                force, motion = leader.step(t, state)
                device.command(force)
                if motion is not None:  # None: inside the motion deadband
                    to_follower.send(t, "motion", motion)
                lt.append(t)
                rendered.append(force)
                handle.append(device.true_pos_m)
                held.append(state.held)
                if progress is not None and len(lt) % 500 == 0:
                    progress(t / scenario.duration_s)
    finally:
        device.close()
    counters = {
        "to_leader": {"sent": to_leader.sent, "lost": to_leader.lost, "bytes": to_leader.bytes_sent},
        "to_follower": {"sent": to_follower.sent, "lost": to_follower.lost, "bytes": to_follower.bytes_sent},
        "leader_invalid": leader.impedance_filter.invalid + leader.force_filter.invalid,
        "leader_dropped": refused(leader.impedance_filter) + refused(leader.force_filter),
        "follower_invalid": follower.motion_filter.invalid,
    }
    return LabRun(config, np.array(lt), np.array(rendered), np.array(handle), np.array(held), ft, measured, true, tip,
                  np.array(order_t), np.array(orders, dtype=int).reshape(-1, 3), counters)
