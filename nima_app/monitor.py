"""``nima monitor``: a third process that watches an arm's keys and logs them to rerun.

It subscribes to the arm's motion, impedance and force keys (never touching either service's
loop), decodes what arrives, and at most ``rate_hz`` times a second logs: the measured force
(when the follower streams it), the force the newest model predicts for the newest motion, the
model's order and fit error per axis, message rates per key, and the 3-D scene — the tool shaft
through the trocar, the tip, the tissue surface and a force arrow. Output goes to an ``.rrd``
file or a spawned viewer; rerun is imported only here.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np
import zenoh

from shared import keys, protocol
from shared.nima import evaluate, leader_basis
from shared.realtime import Inbox
from shared.status import SeqGaps

RCM_M = np.array([0.0, 0.0, 0.12])
HOME_TIP_M = np.array([0.0, 0.0, 0.010])


M_ARENA_MAX = -8
"""glibc's ``mallopt`` parameter for the most malloc arenas a process may create."""
MONITOR_MALLOC_ARENAS = 2


def limit_malloc_arenas(count: int = MONITOR_MALLOC_ARENAS) -> bool:
    """Let glibc's malloc create at most ``count`` arenas from now on; False where that cannot be
    set (another C library). Call it before any thread starts.

    Why: zenoh's and rerun's native threads each allocate in an arena of their own, and with
    glibc's default (8 per core) the monitor's resident memory crept up by about 0.15 MB/s in a
    60 s load run as the arenas fragmented, and stayed flat with two (``tests/test_load.py``).
    The services allocate little outside their loop and are flat either way."""
    import ctypes

    try:
        return bool(ctypes.CDLL("libc.so.6").mallopt(M_ARENA_MAX, int(count)))
    except (OSError, AttributeError):
        return False


SAMPLES_QUEUED = 4096
"""Per key, between two logging frames: 1 kHz motion fills 20 of them at the default 50 Hz."""


@dataclass(frozen=True)
class MonitorConfig:
    arm: str = "left"
    rate_hz: float = 50.0
    duration_s: float | None = None
    rrd: str | None = None
    """Write to this file; without it a viewer is spawned."""


def _blueprint(rr):
    bp = rr.blueprint
    return bp.Blueprint(bp.Horizontal(
        bp.Spatial3DView(origin="scene", name="scene"),
        bp.Vertical(bp.TimeSeriesView(origin="force", name="force [N]"), bp.TimeSeriesView(origin="model", name="model"),
                    bp.TimeSeriesView(origin="rates", name="messages / s"), bp.TimeSeriesView(origin="health", name="loop health")),
    ))


def run_monitor(session, config: MonitorConfig, stop: threading.Event | None = None) -> dict:
    import rerun as rr

    stop = stop or threading.Event()
    rec = rr.RecordingStream(f"nima-monitor-{config.arm}")
    if config.rrd:
        rec.save(config.rrd)
    else:
        rec.spawn()
    rec.send_blueprint(_blueprint(rr))
    names = ("motion", "impedance", "force")
    key_of = {"motion": keys.motion(config.arm), "impedance": keys.impedance(config.arm), "force": keys.force(config.arm)}
    # zenoh's own FIFO channels, drained by the logging loop: receiving needs no Python (and no
    # GIL) in zenoh's thread, so a busy monitor never slows the link for the services' samples.
    channels = {name: session.declare_subscriber(key_of[name], zenoh.handlers.FifoChannel(SAMPLES_QUEUED)) for name in names}
    gaps = {name: SeqGaps() for name in names}
    received = dict.fromkeys(names, 0)
    statuses = Inbox()
    subs = [*channels.values(),
            session.declare_subscriber(keys.every_status(config.arm), lambda s: statuses.put(time.monotonic(), s.payload.to_bytes()))]
    start = time.monotonic()
    period = 1.0 / config.rate_hz
    motion = model = measured = None
    last_counts = dict.fromkeys(names, 0)
    logged = 0
    first_sample_s = None
    """When the first sample arrived (time.monotonic(), shared by the host's processes)."""
    laws = protocol.LawBook()
    rec.log("scene/tissue", rr.Boxes3D(centers=[[0.0, 0.0, -0.01]], half_sizes=[[0.06, 0.06, 0.01]], colors=[[200, 120, 120]]), static=True)
    rec.log("scene/trocar", rr.Points3D([RCM_M], radii=0.004, colors=[[80, 80, 80]]), static=True)
    try:
        while not stop.is_set():
            now = time.monotonic() - start
            if config.duration_s is not None and now >= config.duration_s:
                break
            for name, channel in channels.items():
                newest = None
                while (sample := channel.try_recv()) is not None:
                    newest = sample.payload.to_bytes()
                    gaps[name].observe(newest)  # every sample counted; only the newest logged
                    received[name] += 1
                    if first_sample_s is None:
                        first_sample_s = time.monotonic()
                    if name == "impedance":  # every model read: a later one may name this one's law
                        try:
                            completed = laws.complete(protocol.decode(newest, protocol.ImpedanceMsg))
                        except protocol.ProtocolError:
                            continue
                        if completed is not None:
                            model = protocol.impedance_model(completed)
                if newest is None or name == "impedance":
                    continue
                try:
                    if name == "motion":
                        motion = protocol.decode(newest, protocol.MotionMsg)
                    else:
                        measured = protocol.decode(newest, protocol.ForceMsg)
                except protocol.ProtocolError:
                    continue
            rec.set_time("time", duration=now)
            if measured is not None:
                rec.log("force/measured", rr.Scalars(list(measured.force_n)))
            if motion is not None and model is not None:
                kin = np.stack([np.array(motion.pos_m), np.array(motion.vel_m_s), np.zeros(3)])
                predicted = evaluate(model, leader_basis(model, kin, np.zeros((3, 3))))
                rec.log("force/predicted", rr.Scalars(list(predicted)))
                for i, axis in enumerate("xyz"):
                    rec.log(f"model/order/{axis}", rr.Scalars(float(model.axes[i].order)))
                    rec.log(f"model/fit_rmse_n/{axis}", rr.Scalars(model.axes[i].fit_rmse_n))
            if motion is not None:
                tip = HOME_TIP_M + np.array(motion.pos_m)
                rec.log("scene/shaft", rr.LineStrips3D([[RCM_M + 2.0 * (RCM_M - tip) * 0.25, tip]], radii=0.0015))
                rec.log("scene/tip", rr.Points3D([tip], radii=0.002, colors=[[40, 160, 40]]))
                force = np.array(measured.force_n) if measured is not None else (predicted if model is not None else np.zeros(3))
                rec.log("scene/force", rr.Arrows3D(origins=[tip], vectors=[0.005 * force], colors=[[220, 60, 60]]))
            for name in names:
                rec.log(f"rates/{name}", rr.Scalars((received[name] - last_counts[name]) * config.rate_hz))
                last_counts[name] = received[name]
            for _, payload in statuses.take_all():  # each side's own health report
                try:
                    status = protocol.decode(payload, protocol.StatusMsg)
                except protocol.ProtocolError:
                    continue
                for name, value in status.rates_hz.items():
                    if not name.endswith("_bytes"):
                        rec.log(f"health/{status.role}/{name}_hz", rr.Scalars(value))
                rec.log(f"health/{status.role}/invalid", rr.Scalars(float(status.invalid)))
            logged += 1
            time.sleep(max(period - ((time.monotonic() - start) - now), 0.0))
    finally:
        for s in subs:
            s.undeclare()
        rec.flush()
    return {"logged": logged, "received": {key_of[n]: received[n] for n in names},
            "seq": {key_of[n]: g.summary() for n, g in gaps.items()}, "first_sample_monotonic_s": first_sample_s}
