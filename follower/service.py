"""``nima follower``: the follower as a long-running Zenoh service.

Every 1 ms: take the motion commands that arrived, give the arm its target, sample the sensor
(2 kHz: two samples a tick, more if a tick was late, so sensor time keeps up with wall time),
run ``FollowerPipeline`` and publish what it produced. A liveliness token marks the follower
present; without fresh commands, or once the leader's token is gone, the arm holds. A leader
that comes back (a restarted console) is obeyed from its first command on, followed from where
the arm is at the bounded speed.

The rig is chosen by ``rig``: ``sim`` (the default) is the simulated world, paced by the wall
clock as above; ``hardware`` is the real arm, sensor and instrument (``follower.hardware``),
where the sensor paces the loop: one sample per iteration, each ``step`` waiting for its frame.
A rig that fails stops the service: its publishers and liveliness token go, so the leader
fades its force out, and the error propagates to the caller.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from follower.hardware import HardwareConfig
from follower.pipeline import FollowerPipeline, follower_config_for
from follower.rig import Rig
from follower.tip_force import NominalCompensation
from follower.world import SurgicalWorld, WorldConfig
from follower.zeroing import OffsetZeroing, ZeroingConfig, with_zeroing
from shared import keys, protocol
from shared.files import save_npz
from shared.nima import IdentifyConfig
from shared.console import loop_view
from shared.presence import Presence
from shared.realtime import Inbox, LoopClock, RealtimeConfig, RealtimeLoop, TickBudget, freeze_startup_objects, warn_refused
from shared.recording import open_recorder
from shared.status import RateMeter, SeqGaps, link_counts, loop_figures, refused, status_message
from shared.status import warm_up as warm_up_status
from shared.transport import DRAIN_KEEP, REAL_TIME, RingSubscriber


@dataclass(frozen=True)
class FollowerServiceConfig:
    arm: str = "left"
    method: str = "nima"
    seed: int = 0
    duration_s: float | None = None
    """Stop after this long (None: until stopped)."""
    loop_spin_s: float = 0.0
    """The last part of each loop period spent polling the clock instead of asleep
    (``LoopClock.spin_s``; ``bench/bench_loop.py`` measures it)."""
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    """How the loop thread is kept on time (``shared.realtime.RealtimeConfig``): SCHED_FIFO
    priority 40 where the kernel permits it (``--set realtime.priority=0``: the ordinary
    scheduler), a 0.2 ms GIL switch interval, the collector frozen. Identification runs in a
    process of its own beside it (``identification``)."""
    give_way_s: float = 1.0
    """While identification (in its own process) falls behind, the loop runs under the ordinary
    scheduler, sharing the CPU with it, until it has kept up for this long; 0: the loop keeps
    SCHED_FIFO whatever identification gets (``_share_with_identification``)."""
    identification: str = "process"
    """``process``: identification, the change rule and encoding run in a process of their own
    beside the loop (``follower.model_worker``); ``inline``: within the loop's sample that
    completes a window, as the lab does (about 2 ms every 10 ms: late ticks)."""
    record: str | None = None
    """Write the measured and true tip forces and the arm's targets to this .npz file at exit
    (the arrays the summaries compare)."""
    session_record: str | None = None
    """Record every message sent and received, the tip force and the arm's targets to this file
    as they happen (``shared/recording.py``): readable up to ~50 ms before a crash; ``nima
    replay`` shows it."""
    record_sensor: bool = False
    """With ``session_record``: every sensor sample too, the raw reading (sensor frame), the
    orientation, the tip's velocity and position and, where the rig knows it, the reference tip
    force (the simulated world's own; a real rig has none unless a reference sensor is read
    beside it): what ``nima tfe-data`` turns into a training set for ``nima train-tfe --data``.
    Five records a sample, so a recording grows by about 1 MB a second."""
    publish: str = "change"
    """``fixed``: every model at 100 Hz; ``change``: only perceptible changes, plus a keep-alive."""
    extractor: str = "auto"
    """``auto`` (the default: on the simulated rig the shipped temporal TFE, trained across rig
    draws; on hardware ``nominal``), ``nominal`` (tare, nominal weight and friction),
    ``gravity`` (a fitted gravity model in ``gravity_model``, nominal friction) or ``tfe`` (a
    file from ``nima train-tfe`` in ``tfe_model``: the temporal or the thesis network, or the
    physics baseline; on the simulated rig, without ``tfe_model``, the shipped one). A real rig
    refuses a TFE made on the simulated one."""
    gravity_model: str | None = None
    tfe_model: str | None = None
    zeroing: ZeroingConfig = field(default_factory=ZeroingConfig)
    """The sensor's offset re-estimated while the tool is free (``follower.zeroing``)."""
    identify: IdentifyConfig = field(default_factory=IdentifyConfig)
    rig: str = "sim"
    """``sim`` (the simulated world in ``world``) or ``hardware`` (the devices in ``hardware``)."""
    world: WorldConfig = field(default_factory=WorldConfig)
    """The simulated world; its tool mass and trocar friction are also the nominal values the
    ``nominal`` and ``gravity`` extractors compensate with, on either rig."""
    hardware: HardwareConfig = field(default_factory=HardwareConfig)

    def __post_init__(self) -> None:
        if not (self.give_way_s >= 0 and math.isfinite(self.give_way_s)):
            raise ValueError(f"give_way_s must be >= 0, got {self.give_way_s}")
        if self.identification not in ("process", "inline"):
            raise ValueError(f"identification must be process or inline, got {self.identification!r}")
        if self.rig not in RIGS:
            raise ValueError(f"rig must be one of {', '.join(sorted(RIGS))}, got {self.rig!r}")


TICK_SECTIONS = ("inputs", "status", "rig", "pipeline", "output")
"""The loop's tick budget (``shared.realtime.TickBudget``): taking commands, status, the rig's
step and sensor read, the pipeline's sample (without identification when it runs in the
background), publishing and recording."""
INPUTS, STATUS, RIG, PIPELINE, OUTPUT = range(len(TICK_SECTIONS))

INPUTS_EVERY_SAMPLES = 20
"""While a late tick catches up on sensor samples, the commands are taken again every this many
samples (10 ms at 2 kHz): a host that kept the loop off the CPU for seconds would otherwise fill
the bounded inbox, drop commands and let the newest go stale before the loop looked at them."""


def _sim_rig(config: FollowerServiceConfig) -> Rig:
    return SurgicalWorld(config.world, seed=config.seed)


def _hardware_rig(config: FollowerServiceConfig) -> Rig:
    from follower.hardware import HardwareRig

    rig = HardwareRig(config.hardware)
    rig.connect()
    return rig


RIGS = {"sim": _sim_rig, "hardware": _hardware_rig}


def make_rig(config: FollowerServiceConfig) -> Rig:
    """The rig the configuration names, ready to step."""
    return RIGS[config.rig](config)


EXTRACTORS = ("auto", "nominal", "gravity", "tfe")


def make_extractor(config: FollowerServiceConfig):
    """The tip-force extractor the configuration names; ValueError if its file is missing, or
    if a real rig is given a TFE made on the simulated one."""
    kind = config.extractor
    if kind == "auto":
        kind = "tfe" if config.rig == "sim" else "nominal"
    if kind == "nominal":
        return NominalCompensation(config.world.tool_mass_kg, config.world.trocar)
    if kind == "gravity":
        from follower.gravity import GravityCompensation, GravityModel

        if not config.gravity_model:
            raise ValueError("extractor 'gravity' needs gravity_model (a file written by GravityModel.save)")
        return GravityCompensation(GravityModel.load(config.gravity_model), config.world.trocar)
    if kind == "tfe":
        from follower.tfe.extractor import load_extractor, trained_on_simulated_rig

        if not config.tfe_model and config.rig != "sim":
            raise ValueError("extractor 'tfe' on a real rig needs tfe_model, a network trained on that rig's recordings "
                             "(nima train-tfe --data; README, Tip-force extraction)")
        extractor = load_extractor(config.tfe_model or None)
        if config.rig != "sim" and trained_on_simulated_rig(extractor):
            raise ValueError(f"tfe_model {config.tfe_model}: trained on the simulated rig, it cannot serve a real one: "
                             "train one on this rig's recordings (nima train-tfe --data)")
        return extractor
    raise ValueError(f"extractor must be one of {', '.join(EXTRACTORS)}, got {config.extractor!r}")


def run_follower(session, config: FollowerServiceConfig, stop: threading.Event | None = None, on_status=None) -> dict:
    """Run until ``duration_s`` passes or ``stop`` is set; returns counters. A failing rig raises
    ``follower.rig.RigError`` after everything has been closed and undeclared. ``on_status
    (snapshot)``, if given, gets the loop's health at the status cadence
    (``shared.console.LiveView.update``)."""
    extractor = make_extractor(config)  # a missing model file fails before any device moves
    rig = make_rig(config)
    try:
        return _serve(session, config, rig, extractor, stop or threading.Event(), on_status)
    finally:
        rig.close()


def _serve(session, config: FollowerServiceConfig, rig: Rig, extractor, stop: threading.Event, on_status) -> dict:
    # Identification's process starts before the follower announces itself: present means ready.
    extractor = with_zeroing(extractor, config.zeroing, 1.0 / rig.rate_hz)
    pipeline = FollowerPipeline(follower_config_for(config.method, config.identify, home_tip_m=tuple(rig.home_tip_m),
                                                    publish=config.publish),
                                extractor,
                                stamp_ns=protocol.WallStamps(), background=config.identification == "process")
    try:
        return _loop(session, config, rig, pipeline, stop, on_status)
    finally:
        pipeline.close()


def _loop(session, config: FollowerServiceConfig, rig: Rig, pipeline: FollowerPipeline, stop: threading.Event, on_status) -> dict:
    freeze_startup_objects(config.realtime)  # before the first subscription: its samples wait for no collection
    # A paced rig's loop runs at its sensor's rate, which its health is judged against.
    paced_hz = rig.rate_hz if rig.paced and math.isfinite(rig.rate_hz) and rig.rate_hz > 0 else None
    clock = LoopClock(1.0 / paced_hz if paced_hz else 1e-3, spin_s=0.0 if paced_hz else config.loop_spin_s)
    # Commands are stamped on arrival in the rig's time base, so staleness compares like with like.
    arrival_s = time.monotonic if rig.paced else clock.now_s
    inbox = Inbox()
    motion_seq = SeqGaps()  # every sample as it arrives: loss on the link, not the inbox's

    def on_motion(payload: bytes) -> None:
        motion_seq.observe(payload)
        inbox.put(arrival_s(), payload)

    # Drained by the loop (take_inputs): no Python runs in zenoh's threads for the motion stream.
    subscriber = RingSubscriber(session, keys.motion(config.arm))
    # Any sample on nima/estop stops the arm, whatever its payload (docs/protocol.md): fail safe.
    estop = threading.Event()
    estop_subscriber = session.declare_subscriber(keys.ESTOP, lambda _sample: estop.set())
    # The leader's token: gone, the arm holds at once; back (a restarted console), its commands
    # count from 0 again and its first one is followed like the end of a hold.
    leader = Presence()
    leader_subscriber = session.liveliness().declare_subscriber(keys.alive(config.arm, "leader"), leader.on_sample, history=True)
    publishers = {kind: session.declare_publisher(key, **REAL_TIME) for kind, key in
                  (("impedance", keys.impedance(config.arm)), ("force", keys.force(config.arm)))}
    status_key = keys.status(config.arm, "follower")
    status_pub = session.declare_publisher(status_key)
    meter = RateMeter()
    next_status, status_seq = 0.0, 0
    status_sent = [0, 0]  # messages, bytes
    sent = {kind: [0, 0] for kind in publishers}
    token = session.liveliness().declare_token(keys.alive(config.arm, "follower"))
    record_t, record_measured, record_true, record_target = [], [], [], []
    knows_truth = rig.true_tip_force_n is not None
    samples = 0
    rec = open_recorder(config.session_record, "follower", config.arm, {"method": config.method, "rig": config.rig,
                                                                         "extractor": config.extractor, "seed": config.seed,
                                                                         "sensor_rate_hz": rig.rate_hz})
    record_sensor = config.record_sensor and config.session_record is not None
    keys_out = {"impedance": keys.impedance(config.arm), "force": keys.force(config.arm)}
    motion_key = keys.motion(config.arm)

    def take_inputs() -> None:
        """The leader's presence, then the commands that arrived since the last call."""
        subscriber.drain(on_motion, DRAIN_KEEP, motion_seq.superseded)
        if leader.take_lost():
            pipeline.on_leader_lost()
            rec.event(time.monotonic(), "leader_lost")
        if leader.take_back():
            pipeline.on_leader_back()
            rec.event(time.monotonic(), "leader_back")
        for arrival, payload in inbox.take_all():
            rec.received(time.monotonic(), motion_key, payload)
            pipeline.on_motion(arrival, payload)
            meter.count("motion_in", len(payload))

    realtime = RealtimeLoop(config.realtime)
    budget = TickBudget(TICK_SECTIONS)
    behind_at: tuple[int, float] | None = None  # identification's held-back count and when it last grew
    try:
        warm_up_status()
        granted = realtime.apply()  # after every helper thread started: they keep the ordinary scheduler
        warn_refused("follower", granted)
        while not stop.is_set():
            t = clock.mark() if rig.paced else clock.wait()
            budget.start()
            if config.duration_s is not None and t >= config.duration_s:
                break
            take_inputs()
            budget.lap(INPUTS)
            if t >= next_status:  # health at 2 Hz, outside the sample loop
                next_status = t + 0.5
                rates = loop_figures(meter, clock, granted) | meter.rates(t)
                state = "estop" if pipeline.estopped else "holding" if pipeline.requested_target(rig.t_s) is None else "ok"
                status = status_message(status_seq, time.time_ns(), "follower", state, rates, pipeline.order_histogram,
                                        refused(pipeline.motion_filter), pipeline.motion_filter.invalid)
                status_pub.put(status)
                rec.sent(time.monotonic(), status_key, status)
                status_seq += 1
                status_sent[0] += 1
                status_sent[1] += len(status)
                if on_status is not None:
                    on_status(_snapshot(config, state, rates, pipeline, clock.period_s, leader.alive.is_set()))
            budget.lap(STATUS)
            # A paced rig's step waits for the sensor: one sample per pass keeps commands fresh.
            due = samples + 1 if rig.paced else int(t * rig.rate_hz)
            while samples < due:
                if samples % INPUTS_EVERY_SAMPLES == 0:
                    take_inputs()  # a late tick's catch-up is long: commands keep arriving meanwhile
                    budget.lap(INPUTS)
                if estop.is_set() and not pipeline.estopped:
                    pipeline.estop()  # checked every sample: the arm holds from the next command on
                    rec.event(time.monotonic(), "estop")
                target = pipeline.robot_target(rig.t_s)
                rig.command_tip(target)
                rig.set_grip(pipeline.grip)
                rig.step()
                samples += 1
                raw, robot = rig.read_sensor()
                budget.lap(RIG)
                out = pipeline.step(rig.t_s, raw, robot)
                budget.lap(PIPELINE)
                now = time.monotonic()
                if pipeline.worker is not None:
                    behind_at = _share_with_identification(realtime, pipeline.worker, now, behind_at, config.give_way_s)
                rec.measured(now, "tip_force_n", pipeline.tip_force_n)
                if target is not None:
                    rec.measured(now, "target_m", target)
                if record_sensor:
                    _record_sensor(rec, now, raw, robot, rig.true_tip_force_n if knows_truth else None)
                for kind, payload in out:
                    publishers[kind].put(payload)
                    rec.sent(now, keys_out[kind], payload)
                    sent[kind][0] += 1
                    sent[kind][1] += len(payload)
                    meter.count(kind, len(payload))
                if config.record:
                    record_t.append(time.monotonic())
                    record_measured.append(pipeline.tip_force_n.copy())
                    record_target.append(target if target is not None else np.full(3, np.nan))
                    if knows_truth:
                        record_true.append(rig.true_tip_force_n)
                budget.lap(OUTPUT)
    finally:
        realtime.restore()
        # The model stream and the token go first: the leader fades out while the rig closes.
        token.undeclare()
        subscriber.drain(on_motion, subscriber.capacity)  # what arrived after the last tick: received, pending
        subscriber.undeclare()
        estop_subscriber.undeclare()
        leader_subscriber.undeclare()
        status_pub.undeclare()
        for p in publishers.values():
            p.undeclare()
        try:
            rig.command_tip(None)
        finally:
            rec.close()
            if config.record:  # written on failure too: a recording up to the fault
                _save_recording(config.record, record_t, record_measured, record_true if knows_truth else None, record_target)
    return {"elapsed_s": clock.now_s(), "samples": samples, "sent": {keys.impedance(config.arm): sent["impedance"], keys.force(config.arm): sent["force"],
                                                                  status_key: status_sent},
            "motion_received": inbox.received, "motion_invalid": pipeline.motion_filter.invalid,
            "motion_dropped": pipeline.motion_filter.dropped_out_of_order, "motion_implausible": pipeline.motion_filter.implausible,
            "motion_accepted": pipeline.motion_filter.accepted,
            "leader_restarts": pipeline.motion_filter.restarts,
            "motion_seq": motion_seq.summary(),
            "accounting": {motion_key: link_counts(subscriber, inbox, pipeline.motion_filter,
                                                   unheeded=pipeline.counters.from_lost_leader)},
            "home_tip_m": list(rig.home_tip_m), "loop": clock.stats(), "realtime": realtime.granted,
            "identification": _identification_counts(pipeline), "tick_budget": budget.summary(clock.period_s),
            "estopped": pipeline.estopped, "clamped": pipeline.counters.clamped,
            **({"zeroing": pipeline.extractor.stats()} if isinstance(pipeline.extractor, OffsetZeroing) else {})}


def _snapshot(config: FollowerServiceConfig, state: str, rates: dict, pipeline: FollowerPipeline, period_s: float,
              leader_present: bool) -> dict:
    """The loop's health for the live view (``shared.console``)."""
    worker = pipeline.worker
    return {"role": "follower", "arm": config.arm, "state": state, "loop": loop_view(rates, 1.0 / period_s),
            "force": {"tip": pipeline.tip_force_n.tolist()},
            **({"identification": {"models": pipeline.stream_counts.models, "sent/s": round(rates.get("impedance", 0.0), 1),
                                   "joined": worker.coalesced, "held back": worker.held_back}} if worker is not None else {}),
            "link": {"commands/s": round(rates.get("motion_in", 0.0), 1), "invalid": pipeline.motion_filter.invalid,
                     "out of order": refused(pipeline.motion_filter)},
            "peer": {"name": "leader", "present": leader_present}}


def _share_with_identification(realtime: RealtimeLoop, worker, now_s: float, behind_at: tuple[int, float] | None,
                               give_way_s: float) -> tuple[int, float]:
    """The follower's loop gives way to its identification while that falls behind.

    Under SCHED_FIFO the loop takes a core first whenever it is due; on a host short of CPU
    (two arms on two cores) identification, under the ordinary scheduler, then gets only what
    the loops leave, and the models go stale. The follower's loop can afford to wait: it catches
    up on the sensor's samples when late, and the arm follows commands that arrive every few
    ms. The leader's haptic loop, which cannot, keeps its priority. So when identification holds
    a window back, the follower's loop shares the CPU with it (``RealtimeLoop.give_way``) until
    it has kept up for ``give_way_s`` (0: never). Returns the held-back count seen and when it
    last grew."""
    held = worker.held_back
    if behind_at is None or held != behind_at[0]:
        if behind_at is not None and give_way_s > 0:
            realtime.give_way(now_s)
        return held, now_s
    if realtime.giving_way and now_s - behind_at[1] >= give_way_s:
        realtime.take_back(now_s)
    return behind_at


MIN_IDENTIFIED_FRACTION = 0.9
"""Identification that keeps up with less than this share of its windows is degraded: the
leader then renders older models, or fades for want of one."""


def _identification_counts(pipeline: FollowerPipeline) -> dict:
    counts, worker = pipeline.stream_counts, pipeline.worker
    out = {"models": counts.models, "published": counts.published, "unsendable": counts.unsendable,
           "process": worker is not None}
    if worker is not None:
        due = worker.submitted + worker.held_back  # every window the loop closed
        out.update(windows=due, handed_over=worker.submitted, coalesced=worker.coalesced, held_back=worker.held_back,
                   identified_fraction=counts.models / due if due else None)
    out["degraded_reasons"] = identification_health(out)
    return out


def identification_health(counts: dict) -> list[str]:
    """Why the follower's models do not stand for what its setup should send: identification
    that kept up with less than ``MIN_IDENTIFIED_FRACTION`` of its windows (a host short of CPU
    for the process beside the loop). Empty when it kept up (and when it runs in the loop)."""
    fraction = counts.get("identified_fraction")
    if fraction is not None and fraction < MIN_IDENTIFIED_FRACTION:
        return [f"identification kept up with {100 * fraction:.0f} % of its {counts['windows']} windows "
                f"({counts['held_back']} held back while it was busy)"]
    return []


SENSOR_SERIES = ("raw_force_n", "quat_wxyz", "tip_vel_m_s", "tip_pos_m")
"""The per-sample series ``record_sensor`` writes, and ``REFERENCE_SERIES`` where the rig has it."""
REFERENCE_SERIES = "reference_tip_force_n"


def _record_sensor(rec, t_s: float, raw, robot, reference) -> None:
    for name, value in zip(SENSOR_SERIES, (raw, robot.quat_wxyz, robot.tip_vel_m_s, robot.tip_pos_m)):
        rec.measured(t_s, name, value)
    if reference is not None:
        rec.measured(t_s, REFERENCE_SERIES, reference)


def _save_recording(path: str, t_s: list, measured: list, true: list | None, target: list) -> None:
    """Measured tip forces and the arm's targets (NaN: holding) with their monotonic times; the
    true forces only from a rig that knows them."""
    arrays = {"t_monotonic_s": np.array(t_s), "measured_n": np.array(measured).reshape(-1, 3),
              "target_m": np.array(target).reshape(-1, 3)}
    if true is not None:
        arrays["true_n"] = np.array(true).reshape(-1, 3)
    save_npz(path, **arrays)
