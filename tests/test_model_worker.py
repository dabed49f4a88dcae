"""Identification in a process of its own (``follower.model_worker``): it sends what the
in-step identification sends, never blocks the loop, joins windows when it falls behind, and a
worker that dies stops the follower instead of leaving it sending nothing."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from follower.model_stream import pipeline_clock_ns
from follower.model_worker import MAX_IN_FLIGHT, WorkerFailed
from follower.pipeline import FollowerConfig, FollowerPipeline
from follower.tip_force import NominalCompensation
from follower.world import SurgicalWorld, WorldConfig
from shared import protocol


def _pipeline(background: bool) -> tuple[SurgicalWorld, FollowerPipeline]:
    cfg = WorldConfig()
    return SurgicalWorld(cfg, seed=3), FollowerPipeline(FollowerConfig(), NominalCompensation(cfg.tool_mass_kg, cfg.trocar),
                                                        stamp_ns=pipeline_clock_ns, background=background)


def _press(t_s: float) -> tuple[float, float, float]:
    """Down onto the tissue and a slow rub: contact, so the models change and are sent."""
    depth = min(max(t_s - 0.3, 0.0), 0.4) * 0.03
    return (0.004 * np.sin(3.0 * t_s), 0.0, -depth)


def _drive(world: SurgicalWorld, pipe: FollowerPipeline, seconds: float, wait_for_worker: bool) -> list[bytes]:
    out, seq = [], 0
    for k in range(int(seconds * world.config.rate_hz)):
        world.step()
        t = world.t_s
        if k % 2 == 0:
            pipe.on_motion(t, protocol.encode(protocol.MotionMsg(seq=seq, stamp_ns=int(t * 1e9), pos_m=_press(t), vel_m_s=(0.0, 0.0, 0.0),
                                                                 quat_wxyz=(1.0, 0.0, 0.0, 0.0), grip=0.0, clutch=False, held=True)))
            seq += 1
        world.command_tip(pipe.robot_target(t))
        raw, robot = world.read_sensor()
        out += [payload for _, payload in pipe.step(t, raw, robot)]
        if wait_for_worker and pipe.worker is not None:
            out += _wait(pipe)  # the worker keeps up: each window on its own, as in the step
    if pipe.worker is not None:
        out += _wait(pipe)
    return out


def _wait(pipe: FollowerPipeline) -> list[bytes]:
    out, deadline = [], time.monotonic() + 30.0
    while pipe.worker.busy and time.monotonic() < deadline:
        time.sleep(0.0002)
        out += [payload for _, payload in pipe.worker.take()]
    return out


def _without_age(payload: bytes) -> protocol.ImpedanceMsg:
    msg = protocol.decode(payload, protocol.ImpedanceMsg)
    return msg.__class__(**{**msg.__dict__, "window_end_ns": msg.stamp_ns})


def test_the_worker_sends_what_the_step_sends() -> None:
    inline = _drive(*_pipeline(False), 1.5, wait_for_worker=False)
    world, pipe = _pipeline(True)
    try:
        background = _drive(world, pipe, 1.5, wait_for_worker=True)
        assert pipe.worker.coalesced == 0 and pipe.worker.held_back == 0
        counts = pipe.stream_counts
    finally:
        pipe.close()
    assert len(inline) > 20 and len(background) == len(inline)
    # The same models, seq by seq; only the window's age differs (the worker's wait is added to it).
    assert [_without_age(p) for p in background] == [_without_age(p) for p in inline]
    ages = [(m.stamp_ns - m.window_end_ns) for m in map(lambda p: protocol.decode(p, protocol.ImpedanceMsg), background)]
    inline_ages = [(m.stamp_ns - m.window_end_ns) for m in map(lambda p: protocol.decode(p, protocol.ImpedanceMsg), inline)]
    assert all(a >= b for a, b in zip(ages, inline_ages))
    assert counts.published == len(background) and sum(counts.order_histogram) == 3 * len(background)


def test_a_busy_worker_never_blocks_the_loop_and_joins_the_windows_it_missed() -> None:
    world, pipe = _pipeline(True)
    try:
        _drive(world, pipe, 0.3, wait_for_worker=True)  # tared, identifying
        os.kill(pipe.worker.pid, signal.SIGSTOP)  # a host that keeps the worker off the CPU
        try:
            start = time.perf_counter()
            _drive_some = [pipe.step(*_sample(world, pipe)) for _ in range(400)]  # 0.2 s: 20 windows
            assert time.perf_counter() - start < 5.0
            assert pipe.worker.submitted - pipe.worker.answered == MAX_IN_FLIGHT
            assert pipe.worker.held_back >= 20 - MAX_IN_FLIGHT - 1
            assert all(out == [] for out in _drive_some[50:])  # nothing answered while stopped
        finally:
            os.kill(pipe.worker.pid, signal.SIGCONT)
        models_before = pipe.stream_counts.models
        sent = _drive(world, pipe, 0.1, wait_for_worker=False)
        assert pipe.worker.coalesced >= 1  # the windows that waited were identified together
        assert pipe.stream_counts.models > models_before and sent
    finally:
        pipe.close()


def _sample(world: SurgicalWorld, pipe: FollowerPipeline):
    world.step()
    world.command_tip(pipe.robot_target(world.t_s))
    raw, robot = world.read_sensor()
    return world.t_s, raw, robot


def test_a_worker_that_dies_stops_the_follower() -> None:
    world, pipe = _pipeline(True)
    try:
        _drive(world, pipe, 0.3, wait_for_worker=True)
        os.kill(pipe.worker.pid, signal.SIGKILL)
        with pytest.raises(WorkerFailed, match="went away"):
            for _ in range(2000):
                pipe.step(*_sample(world, pipe))
                time.sleep(0.0005)
    finally:
        pipe.close()


def test_identification_that_falls_behind_is_reported_degraded() -> None:
    from follower.service import identification_health

    assert identification_health({"identified_fraction": 0.95, "windows": 1000, "held_back": 20}) == []
    assert identification_health({"identified_fraction": None}) == []
    (reason,) = identification_health({"identified_fraction": 0.7, "windows": 1080, "held_back": 308})
    assert reason == "identification kept up with 70 % of its 1080 windows (308 held back while it was busy)"


class _Loop:
    """The part of ``RealtimeLoop`` the follower's policy uses, recorded."""

    def __init__(self) -> None:
        self.giving_way, self.calls = False, []

    def give_way(self, now_s: float) -> None:
        self.giving_way = True
        self.calls.append(("give_way", now_s))

    def take_back(self, now_s: float) -> None:
        self.giving_way = False
        self.calls.append(("take_back", now_s))


class _Worker:
    held_back = 0


def test_the_follower_loop_gives_way_while_identification_falls_behind() -> None:
    from follower.service import _share_with_identification

    loop, worker = _Loop(), _Worker()
    seen = _share_with_identification(loop, worker, 0.0, None, 1.0)  # the first look: nothing to compare
    for t in (0.1, 0.2):
        seen = _share_with_identification(loop, worker, t, seen, 1.0)
    assert loop.calls == []
    worker.held_back = 1  # a window held back: share the CPU
    seen = _share_with_identification(loop, worker, 0.3, seen, 1.0)
    worker.held_back = 2
    seen = _share_with_identification(loop, worker, 0.9, seen, 1.0)  # behind again: the second wait starts here
    seen = _share_with_identification(loop, worker, 1.8, seen, 1.0)
    assert loop.calls == [("give_way", 0.3), ("give_way", 0.9)] and loop.giving_way
    seen = _share_with_identification(loop, worker, 2.0, seen, 1.0)  # kept up for 1 s: FIFO again
    assert loop.calls[-1] == ("take_back", 2.0) and not loop.giving_way
    never = _Loop()
    worker.held_back = 3
    _share_with_identification(never, worker, 2.1, seen, 0.0)
    assert never.calls == []
