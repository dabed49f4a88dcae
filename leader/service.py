"""``nima leader``: the console as a long-running Zenoh service with a 1 kHz haptic loop.

Every 1 ms, READ → COMPUTE → WRITE: take the newest impedance (or force) message that arrived
(a ring of one: never a backlog, never a wait on the network), advance and read the device,
render with ``LeaderPipeline``, command the force, publish the motion. The follower's liveliness
token is watched: when it goes, the force fades out at once (smoothly); when it comes back, the
sequence filters reset for the restarted follower. ``finally`` zeroes the device's force.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from leader.devices.omega import OmegaConfig
from leader.mapping import HandEyeConfig
from leader.motion_deadband import DeadbandConfig
from leader.pipeline import LeaderConfig, LeaderPipeline
from shared import keys, protocol
from shared.files import save_npz
from shared.nima import FeedbackMethod, RenderConfig
from shared.console import loop_view
from shared.presence import Presence
from shared.realtime import Latest, LoopClock, RealtimeConfig, RealtimeLoop, TickBudget, freeze_startup_objects, warn_refused
from shared.recording import open_recorder
from shared.status import RateMeter, SeqGaps, link_counts, loop_figures, refused, status_message
from shared.status import warm_up as warm_up_status
from shared.transport import DRAIN_KEEP, REAL_TIME, RingSubscriber


TICK_SECTIONS = ("inputs", "device", "render", "output", "status")
"""The loop's tick budget (``shared.realtime.TickBudget``): taking and decoding what arrived,
the handle's read and force command, rendering (with the motion message), publishing and
recording, status."""
INPUTS, DEVICE, RENDER, OUTPUT, STATUS = range(len(TICK_SECTIONS))


@dataclass(frozen=True)
class LeaderServiceConfig:
    arm: str = "left"
    method: str = "nima"
    duration_s: float | None = None
    record: str | None = None
    """Write the rendered force and handle state to this .npz file at exit."""
    session_record: str | None = None
    """Record every message sent and received, the handle's position and the rendered force to
    this file as they happen (``shared/recording.py``): readable up to ~50 ms before a crash;
    ``nima replay`` shows it."""
    wait_follower_s: float = 20.0
    """How long to wait for the follower's liveliness token before starting."""
    loop_spin_s: float = 0.0
    """The last part of each loop period spent polling the clock instead of asleep
    (``LoopClock.spin_s``; ``bench/bench_loop.py`` measures it)."""
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    """How the haptic loop's thread is kept on time (``shared.realtime.RealtimeConfig``):
    SCHED_FIFO priority 40 where the kernel permits it (``--set realtime.priority=0``: the
    ordinary scheduler), a 0.2 ms GIL switch interval, the collector frozen."""
    render: RenderConfig = field(default_factory=RenderConfig)
    deadband: DeadbandConfig = field(default_factory=DeadbandConfig)
    """Which motion samples are sent (``leader.motion_deadband``): by default a sample when the
    hand moved 0.1 mm, while the model in use carries a long-memory law, and every tick otherwise;
    ``--set deadband.position_m=0`` sends every tick always."""
    scenario: str = "peg-transfer"
    """What the simulated operator does with the ``sim`` handle (``nima_app.scenario.SCENARIOS``):
    ``peg-transfer`` (the thesis' task) or ``press-and-hold`` (press on the tissue, then hold
    still in contact)."""
    device: str = "sim"
    """The haptic handle: ``sim`` (a simulated Omega.7 held by a scripted operator) or
    ``omega`` (a Force Dimension omega.7 through its SDK, settings in ``omega``)."""
    omega: OmegaConfig = field(default_factory=OmegaConfig)
    hand_eye: HandEyeConfig | None = None
    """Hand–eye coordination (motion scale, force gain, console orientation); see
    ``leader.pipeline.LeaderConfig``. Off by default: the simulated console needs none."""
    camera_quat_wxyz: tuple[float, float, float, float] | None = None


def run_leader(session, config: LeaderServiceConfig, device, grip=None, stop: threading.Event | None = None,
               on_start=None, on_status=None) -> dict:
    """Run the haptic loop on ``device`` (connected here, closed at the end) until
    ``duration_s`` passes or ``stop`` is set. ``grip(t_s)``, if given, replaces the device's
    gripper reading (a simulated operator's grasp). ``on_status(snapshot)``, if given, gets the
    loop's health at the status cadence (``shared.console.LiveView.update``). Returns counters
    and loop statistics."""
    stop = stop or threading.Event()
    if config.method not in ("nima", "ima", "dfr"):
        raise ValueError(f"method must be nima, ima or dfr, got {config.method!r}")
    method = FeedbackMethod.DFR if config.method == "dfr" else FeedbackMethod.NIMA
    clock = LoopClock(1e-3, spin_s=config.loop_spin_s)
    pipeline = LeaderPipeline(LeaderConfig(method=method, render=config.render, hand_eye=config.hand_eye, deadband=config.deadband,
                                           camera_quat_wxyz=config.camera_quat_wxyz), stamp_ns=protocol.WallStamps())
    # Newest only, but a model carrying a law is kept until taken: later ones may only name it.
    impedance, force = Latest(keep=protocol.carries_law), Latest()
    impedance_seq = SeqGaps()  # every sample as it arrives: the loop keeps only the newest

    def on_impedance(payload: bytes) -> None:
        impedance_seq.observe(payload)
        impedance.put(clock.now_s(), payload)

    def on_force(payload: bytes) -> None:
        force.put(clock.now_s(), payload)

    freeze_startup_objects(config.realtime)  # before the first subscription: its samples wait for no collection
    # Drained by the loop at each tick: no Python runs in zenoh's threads for the control streams.
    impedance_ring, force_ring = RingSubscriber(session, keys.impedance(config.arm)), RingSubscriber(session, keys.force(config.arm))
    rings = [(impedance_ring, on_impedance, impedance_seq.superseded), (force_ring, on_force, None)]
    subs = [ring for ring, _, _ in rings]
    estop = threading.Event()
    subs.append(session.declare_subscriber(keys.ESTOP, lambda _sample: estop.set()))  # any payload: fail safe
    presence = Presence()
    subs.append(session.liveliness().declare_subscriber(keys.alive(config.arm, "follower"), presence.on_sample, history=True))
    publisher = session.declare_publisher(keys.motion(config.arm), **REAL_TIME)
    status_key = keys.status(config.arm, "leader")
    status_pub = session.declare_publisher(status_key)
    meter = RateMeter()
    next_status, status_seq = 0.0, 0
    status_sent = [0, 0]  # messages, bytes
    token = session.liveliness().declare_token(keys.alive(config.arm, "leader"))
    deadline = time.monotonic() + config.wait_follower_s
    while not presence.alive.wait(0.05) and time.monotonic() < deadline and not stop.is_set():
        pass  # waiting for the follower, but a stop (Ctrl-C) ends the wait too
    if not presence.alive.is_set():
        for s in subs:
            s.undeclare()
        token.undeclare()
        raise TimeoutError(f"no follower on {keys.alive(config.arm, 'follower')} within {config.wait_follower_s} s")
    rec_t, rec_force, rec_held = [], [], []
    latency_ms: deque[float] = deque(maxlen=100_000)  # the latest ~17 min of models: memory stays flat
    sent = [0, 0]
    device.connect()
    rec = open_recorder(config.session_record, "leader", config.arm, {"method": config.method, "device": config.device})
    impedance_key, force_key, motion_key = keys.impedance(config.arm), keys.force(config.arm), keys.motion(config.arm)
    start = clock.now_s()
    if on_start is not None:
        on_start()
    last = start
    realtime = RealtimeLoop(config.realtime)
    budget = TickBudget(TICK_SECTIONS)
    try:
        warm_up_status()
        granted = realtime.apply()  # after every helper thread started: they keep the ordinary scheduler
        warn_refused("leader", granted)
        while not stop.is_set():
            t_loop = clock.wait()
            budget.start()
            t = t_loop - start  # scenario time
            if config.duration_s is not None and t >= config.duration_s:
                break
            now = clock.start_monotonic_s + t_loop  # the tick's own time: what the renderer's rate limit runs on
            if estop.is_set() and not pipeline.estopped:
                pipeline.estop()
                rec.event(now, "estop")
            if presence.take_lost():
                pipeline.on_follower_lost(t)
                rec.event(now, "follower_lost")
            if presence.take_back():
                pipeline.on_follower_back()
                rec.event(now, "follower_back")
            for ring, on_payload, on_superseded in rings:
                ring.drain(on_payload, DRAIN_KEEP, on_superseded)
            items = impedance.take_all()
            for item in items:
                rec.received(now, impedance_key, item[1])
                pipeline.on_impedance(item[0] - start, item[1])  # its age counts from its arrival
            if items and pipeline.model_stamp_ns is not None:
                latency_ms.append((time.time_ns() - pipeline.model_stamp_ns) / 1e6)
            item = force.take()
            if item is not None:
                rec.received(now, force_key, item[1])
                pipeline.on_force(item[0] - start, item[1])
            budget.lap(INPUTS)
            if hasattr(device, "step"):  # a simulated device: its physics advance with the loop
                device.step(max(t_loop - last, 0.0))
            last = t_loop
            state = device.read()
            if grip is not None:
                state = replace(state, grip=grip(t))
            budget.lap(DEVICE)
            rendered, motion = pipeline.step(t, state)
            budget.lap(RENDER)
            device.command(rendered)
            budget.lap(DEVICE)
            rec.measured(now, "handle_pos_m", state.pos_m)
            rec.rendered(now, pipeline.force_n)
            if motion is not None:  # None: inside the motion deadband
                publisher.put(motion)
                rec.sent(now, motion_key, motion)
                sent[0] += 1
                sent[1] += len(motion)
            budget.lap(OUTPUT)
            if t >= next_status:  # health at 2 Hz
                next_status = t + 0.5
                meter.set_total("motion", *sent)
                meter.set_total("impedance_in", impedance.received, impedance.bytes)
                meter.set_total("force_in", force.received, force.bytes)
                rates = loop_figures(meter, clock, granted) | meter.rates(t)
                fresh = pipeline.model is not None or method is FeedbackMethod.DFR
                health = "estop" if pipeline.estopped else "ok" if fresh and presence.alive.is_set() else "stale"
                status = status_message(status_seq, time.time_ns(), "leader", health, rates, pipeline.order_histogram,
                                        dropped=refused(pipeline.impedance_filter) + refused(pipeline.force_filter),
                                        invalid=pipeline.impedance_filter.invalid + pipeline.force_filter.invalid)
                status_pub.put(status)
                rec.sent(now, status_key, status)
                status_seq += 1
                status_sent[0] += 1
                status_sent[1] += len(status)
                if on_status is not None:
                    on_status(_snapshot(config, health, rates, pipeline, t, presence.alive.is_set()))
            budget.lap(STATUS)
            if config.record:
                rec_t.append(now)  # the tick's own time, which the renderer's fade and limits ran on
                rec_force.append(pipeline.force_n)  # follower frame, comparable with the follower's record
                rec_held.append(state.held)
            budget.lap(OUTPUT)
    finally:
        realtime.restore()
        for ring, on_payload, _ in rings:  # what arrived after the last tick is received, and pending
            ring.drain(on_payload, ring.capacity)
        device.close()
        rec.close()
        token.undeclare()
        publisher.undeclare()
        status_pub.undeclare()
        for s in subs:
            s.undeclare()
    if config.record:
        save_npz(config.record, t_monotonic_s=np.array(rec_t), rendered_n=np.array(rec_force).reshape(-1, 3),
                 held=np.array(rec_held), scenario_start_monotonic_s=rec_t[0] if rec_t else 0.0)
    lat = np.array(latency_ms)
    return {
        "elapsed_s": clock.now_s() - start,
        "loop": clock.stats(),
        "realtime": realtime.granted,
        "tick_budget": budget.summary(clock.period_s),
        "sent": {keys.motion(config.arm): sent, status_key: status_sent},
        "received": {keys.impedance(config.arm): [impedance.received, impedance.bytes], keys.force(config.arm): [force.received, force.bytes]},
        "invalid": pipeline.impedance_filter.invalid + pipeline.force_filter.invalid,
        "law_missing": pipeline.laws.missing,
        "dropped": refused(pipeline.impedance_filter) + refused(pipeline.force_filter),
        "accepted": {keys.impedance(config.arm): pipeline.impedance_filter.accepted, keys.force(config.arm): pipeline.force_filter.accepted},
        "latency_ms": {"p50": float(np.percentile(lat, 50)) if lat.size else None, "p99": float(np.percentile(lat, 99)) if lat.size else None},
        "estopped": pipeline.estopped,
        "impedance_seq": impedance_seq.summary(),
        "accounting": {impedance_key: link_counts(impedance_ring, impedance, pipeline.impedance_filter,
                                                  pipeline.from_lost_follower["impedance"]),
                       force_key: link_counts(force_ring, force, pipeline.force_filter, pipeline.from_lost_follower["force"])},
    }


def _snapshot(config: LeaderServiceConfig, state: str, rates: dict, pipeline: LeaderPipeline, t_s: float,
              follower_present: bool) -> dict:
    """The loop's health for the live view (``shared.console``)."""
    age = pipeline.model_age_s(t_s)
    model = pipeline.model
    return {"role": "leader", "arm": config.arm, "state": state, "loop": loop_view(rates, 1000.0),
            **({} if config.method == "dfr" else {"model": {"age_ms": None if age is None else 1e3 * age,
                                                          "orders": None if model is None else model.orders,
                                                          "law": model is not None and model.memory is not None}}),
            "force": {"rendered": pipeline.force_n.tolist()},
            "link": {"in/s": round(rates.get("impedance_in", 0.0) + rates.get("force_in", 0.0), 1),
                     "out/s": round(rates.get("motion", 0.0), 1),
                     "invalid": pipeline.impedance_filter.invalid + pipeline.force_filter.invalid,
                     "out of order": refused(pipeline.impedance_filter) + refused(pipeline.force_filter),
                     "law missing": pipeline.laws.missing},
            "peer": {"name": "follower", "present": follower_present}}
