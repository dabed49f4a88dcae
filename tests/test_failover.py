"""SIGKILL of the follower mid-contact: the leader fades out smoothly, and resumes after a restart."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
from nimaproc import MEMORYLESS_TROCAR, spawn, stop_all, wait_for_rendered_force

from nima_app.services_demo import free_port
from shared.nima import RenderConfig
from shared.recording import read_session

PRESSING_FROM_S = 3.5  # scenario time: pressing on the first pad (see nima_app/scenario.py)
RESTART_AFTER_S = 0.7


def test_follower_killed_mid_contact_then_restarted(tmp_path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    follower = spawn("follower", *MEMORYLESS_TROCAR, "--listen", endpoint, "--duration-s", "60")
    leader = spawn("leader", "--connect", endpoint, "--duration-s", "8.5", "--record", str(tmp_path / "leader.npz"),
                   "--session-record", str(tmp_path / "leader.rec"))
    restarted = None
    try:
        line = leader.stdout.readline()
        assert line.startswith("nima leader: follower found"), leader.stderr.read()
        start = time.monotonic()
        time.sleep(max(PRESSING_FROM_S - (time.monotonic() - start), 0.0))
        wait_for_rendered_force(tmp_path / "leader.rec", above_n=0.4)  # pressing on the first pad
        killed_at = time.monotonic()
        os.kill(follower.pid, signal.SIGKILL)
        follower.wait()
        time.sleep(RESTART_AFTER_S)
        restarted_at = time.monotonic()
        restarted = spawn("follower", *MEMORYLESS_TROCAR, "--listen", endpoint, "--duration-s", "60")
        assert leader.wait(timeout=60) == 0, leader.stderr.read()
    finally:
        stop_all(follower, leader, restarted)
    rec = np.load(tmp_path / "leader.npz")
    t, force = rec["t_monotonic_s"], np.linalg.norm(rec["rendered_n"], axis=1)
    # Each force is stamped with its tick's own time, the one the fade ran on: a tick delayed
    # after rendering must not shorten the interval it is judged over.
    session_rendered = read_session(tmp_path / "leader.rec").rendered["force_n"]
    assert len(session_rendered.t_s) and np.all(np.isin(session_rendered.t_s, t))  # a slow disk may drop records, never move them
    render = RenderConfig()
    # The fade starts from the newest model the leader got from the killed follower: on a busy
    # host that can be some ticks before or after the kill itself.
    models_t = read_session(tmp_path / "leader.rec").received["nima/left/impedance"].t_s
    last_model_s = models_t[models_t < restarted_at][-1]  # sent before the kill, possibly received after it
    # Mid-contact: a force rendered in the half second before the follower died. The force when
    # the fade starts is what the fade scales down (the host may kill a moment of light contact).
    pressed = force[(t > last_model_s - 0.5) & (t <= last_model_s)].max()
    assert pressed > 0.2, f"the kill should come while a force is rendered, got {pressed:.3f} N"
    at_kill = force[np.searchsorted(t, last_model_s) - 1]
    # Zero within stale_s + fade_s of the last message.
    gone = (t > last_model_s + render.stale_s + render.fade_s + 0.02) & (t < restarted_at)
    assert np.all(force[gone] == 0.0)
    # No step on the way down: the force falls over many ticks, each fall at most the smooth
    # fade's steepest slope (1.5 f / fade_s) over the time the tick took (2 ms at least: a busy
    # host delays ticks, and the fade runs on time) plus what the hand's own motion changes in a
    # tick (the model is still rendered against it while it fades): at least 0.1 N, and no more
    # than the largest fall of the half second before, in this run (a late tick lets the
    # simulated hand move further in one step).
    before = (t > last_model_s - 0.5) & (t < last_model_s)
    motion_fall = max(0.1, float(np.max(-np.diff(force[before]))))
    fading = (t >= last_model_s) & (t < restarted_at)
    falls = -np.diff(force[fading])
    steps = np.abs(np.diff(force[fading]))
    tick_s = np.maximum(np.diff(t[fading]), 2e-3)
    assert np.all(falls <= 1.5 * at_kill / render.fade_s * tick_s + motion_fall), (falls.max(), motion_fall)
    assert np.count_nonzero(force[fading] > 0) >= 10  # not cut in one tick
    # Rendering resumes once the restarted follower has tared and identified again.
    after = t > restarted_at + 1.0
    print(f"force at kill {at_kill:.2f} N, largest step while fading {steps.max():.3f} N (before it {motion_fall:.3f} N), "
          f"zero {t[fading][np.argmax(force[fading] == 0)] - last_model_s:.3f} s after the last model ({1e3 * (killed_at - last_model_s):.0f} ms before the kill), after restart up to {force[after].max():.2f} N")
    assert np.max(force[after]) > 0.2
