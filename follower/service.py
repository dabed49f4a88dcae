"""``nima follower``: the follower as a long-running Zenoh service.

Every 1 ms: take the motion commands that arrived, give the arm its target, sample the sensor
(2 kHz: two samples a tick, more if a tick was late, so sensor time keeps up with wall time),
run ``FollowerPipeline`` and publish what it produced. A liveliness token marks the follower
present; without fresh commands the arm holds. The simulated world is the default backend.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from follower.pipeline import FollowerPipeline, follower_config_for
from follower.tip_force import NominalCompensation
from follower.world import SurgicalWorld, WorldConfig
from shared import keys
from shared.nima import IdentifyConfig
from shared.realtime import Inbox, LoopClock
from shared.status import RateMeter, status_message


@dataclass(frozen=True)
class FollowerServiceConfig:
    arm: str = "left"
    method: str = "nima"
    seed: int = 0
    duration_s: float | None = None
    """Stop after this long (None: until stopped)."""
    record: str | None = None
    """Write the measured and true tip forces to this .npz file at exit."""
    publish: str = "fixed"
    """``fixed``: every model at 100 Hz; ``change``: only perceptible changes, plus a keep-alive."""
    extractor: str = "nominal"
    """``nominal`` (tare, nominal weight and friction), ``gravity`` (a fitted gravity model in
    ``gravity_model``, nominal friction) or ``tfe`` (the network in ``tfe_model``)."""
    gravity_model: str | None = None
    tfe_model: str | None = None
    identify: IdentifyConfig = field(default_factory=IdentifyConfig)
    world: WorldConfig = field(default_factory=WorldConfig)


def make_extractor(config: FollowerServiceConfig):
    """The tip-force extractor the configuration names; ValueError if its file is missing."""
    if config.extractor == "nominal":
        return NominalCompensation(config.world.tool_mass_kg, config.world.trocar)
    if config.extractor == "gravity":
        from follower.gravity import GravityCompensation, GravityModel

        if not config.gravity_model:
            raise ValueError("extractor 'gravity' needs gravity_model (a file written by GravityModel.save)")
        return GravityCompensation(GravityModel.load(config.gravity_model), config.world.trocar)
    if config.extractor == "tfe":
        from follower.tfe.extractor import TFEExtractor

        if not config.tfe_model:
            raise ValueError("extractor 'tfe' needs tfe_model (train one with nima train-tfe)")
        return TFEExtractor.load(config.tfe_model)
    raise ValueError(f"extractor must be nominal, gravity or tfe, got {config.extractor!r}")


def run_follower(session, config: FollowerServiceConfig, stop: threading.Event | None = None) -> dict:
    """Run until ``duration_s`` passes or ``stop`` is set; returns counters."""
    stop = stop or threading.Event()
    world = SurgicalWorld(config.world, seed=config.seed)
    pipeline = FollowerPipeline(follower_config_for(config.method, config.identify, home_tip_m=config.world.home_tip_m,
                                                    publish=config.publish),
                                make_extractor(config),
                                stamp_ns=lambda _t: time.time_ns())
    clock = LoopClock(1e-3)
    inbox = Inbox()
    subscriber = session.declare_subscriber(keys.motion(config.arm), lambda s: inbox.put(clock.now_s(), s.payload.to_bytes()))
    publishers = {kind: session.declare_publisher(key, express=True) for kind, key in
                  (("impedance", keys.impedance(config.arm)), ("force", keys.force(config.arm)))}
    status_pub = session.declare_publisher(keys.status(config.arm))
    meter = RateMeter()
    next_status, status_seq, histogram = 0.0, 0, [0] * 5
    sent = {kind: [0, 0] for kind in publishers}
    token = session.liveliness().declare_token(keys.alive(config.arm, "follower"))
    record_t, record_measured, record_true = [], [], []
    samples = 0
    try:
        while not stop.is_set():
            t = clock.wait()
            if config.duration_s is not None and t >= config.duration_s:
                break
            for arrival, payload in inbox.take_all():
                pipeline.on_motion(arrival, payload)
                meter.count("motion_in", len(payload))
            if t >= next_status:  # health at 2 Hz, outside the sample loop
                next_status = t + 0.5
                meter.set_total("loop", clock.ticks, 0)
                state = "holding" if pipeline.robot_target(world.t_s) is None else "ok"
                status_pub.put(status_message(status_seq, time.time_ns(), "follower", state, meter.rates(t), histogram,
                                              pipeline.motion_filter.dropped_out_of_order, pipeline.motion_filter.invalid))
                status_seq += 1
            due = int(t * config.world.rate_hz)
            while samples < due:
                world.command_tip(pipeline.robot_target(world.t_s))
                world.grasped = pipeline.grip > 0.5
                world.step()
                samples += 1
                raw, robot = world.read_sensor()
                for kind, payload in pipeline.step(world.t_s, raw, robot):
                    publishers[kind].put(payload)
                    sent[kind][0] += 1
                    sent[kind][1] += len(payload)
                    meter.count(kind, len(payload))
                    if kind == "impedance":
                        for n in pipeline.last_model.orders:
                            histogram[n - 1] += 1
                if config.record:
                    record_t.append(time.monotonic())
                    record_measured.append(pipeline.tip_force_n.copy())
                    record_true.append(world.tip_force_n.copy())
    finally:
        world.command_tip(None)
        token.undeclare()
        subscriber.undeclare()
        status_pub.undeclare()
        for p in publishers.values():
            p.undeclare()
    if config.record:
        Path(config.record).parent.mkdir(parents=True, exist_ok=True)
        np.savez(config.record, t_monotonic_s=np.array(record_t), measured_n=np.array(record_measured).reshape(-1, 3),
                 true_n=np.array(record_true).reshape(-1, 3))
    return {"elapsed_s": clock.now_s(), "samples": samples, "sent": {keys.impedance(config.arm): sent["impedance"], keys.force(config.arm): sent["force"]},
            "motion_received": inbox.received, "motion_invalid": pipeline.motion_filter.invalid, "loop": clock.stats()}
