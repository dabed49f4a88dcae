"""Fault injection on the real services: emergency stop, a cut link.

(The rest of the suite: SIGKILL of either side in test_failover.py, a rogue peer in
test_rogue.py, safety bounds in test_safety.py.)
"""

from __future__ import annotations

import json
import time

import numpy as np
from nimaproc import MEMORYLESS_TROCAR, finish_then_interrupt, run_nima, spawn, stop_all, wait_for_rendered_force

from nima_app.services_demo import free_port
from shared import protocol
from shared.recording import read_session

ESTOP_AT_S = 3.8  # scenario time: pressing on the first pad; then once a force is rendered


def test_estop_stops_the_arm_and_zeroes_the_force(tmp_path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # The services outlast the stop by seconds: the force may come late on a busy host, and
    # `nima estop` is a new process that starts python and a zenoh session before it sends.
    follower = spawn("follower", *MEMORYLESS_TROCAR, "--listen", endpoint, "--duration-s", "14", "--stats", str(tmp_path / "f.json"))
    leader = spawn("leader", "--connect", endpoint, "--duration-s", "12", "--stats", str(tmp_path / "l.json"),
                   "--session-record", str(tmp_path / "l.rec"))
    try:
        line = leader.stdout.readline()
        assert line.startswith("nima leader: follower found"), leader.stderr.read()
        start = time.monotonic()
        time.sleep(max(ESTOP_AT_S - (time.monotonic() - start), 0.0))
        wait_for_rendered_force(tmp_path / "l.rec", above_n=0.4)
        sent_at = time.monotonic()
        estop = run_nima("estop", "--connect", endpoint)
        assert estop.returncode == 0, estop.stderr
        assert leader.wait(timeout=60) == 0, leader.stderr.read()
        assert follower.wait(timeout=60) == 0, follower.stderr.read()
    finally:
        stop_all(follower, leader)
    assert json.loads((tmp_path / "l.json").read_text())["estopped"]
    assert json.loads((tmp_path / "f.json").read_text())["estopped"]
    # The leader's session recording: its rendered force and the tick it latched the stop (a
    # force that is zero for a moment before, when a stalled host lets a model go stale, is not it).
    lead = read_session(tmp_path / "l.rec")
    rendered = lead.rendered["force_n"]
    t, force = rendered.t_s, np.linalg.norm(rendered.values, axis=1)
    (stopped_at,) = lead.events["estop"].t_s
    before = force[(t > sent_at - 0.5) & (t < sent_at)]
    assert before.max() > 0.2, f"the stop should come while a force is rendered, got {before.max():.3f} N"
    # The CLI's own start-up (a python process opening a zenoh session) comes first.
    print(f"force {before[-1]:.2f} N before the stop; zero {1e3 * (stopped_at - sent_at):.0f} ms after `nima estop` began")
    assert np.all(force[t >= stopped_at] == 0.0) and np.count_nonzero(t >= stopped_at) > 100  # from that tick on, to the end
    assert sent_at < stopped_at < sent_at + 3.0


OUTAGE_AT_S, OUTAGE_S = 3.0, 2.0  # scenario time: in contact, pressing on the first pad; then once a force is rendered


class _RelayThread:
    """The latency relay in a thread of the test, so the test can pull its cable."""

    def __init__(self, target_port: int) -> None:
        import asyncio
        import threading

        from nima_app.relay import Relay, RelayConfig

        self.relay = Relay(RelayConfig("127.0.0.1", 0, "127.0.0.1", target_port))
        self.loop = asyncio.new_event_loop()
        ready = threading.Event()

        def run() -> None:
            asyncio.set_event_loop(self.loop)
            self.loop.run_until_complete(self.relay.start())
            ready.set()
            self.loop.run_forever()

        self.thread = threading.Thread(target=run, daemon=True)
        self.thread.start()
        assert ready.wait(5.0)

    def outage(self, duration_s: float) -> None:
        self.loop.call_soon_threadsafe(self.relay.outage, duration_s)

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5.0)


def test_link_cut_for_two_seconds_recovers_by_itself(tmp_path) -> None:
    from shared.nima import RenderConfig

    port = free_port()
    relay = _RelayThread(port)
    follower = spawn("follower", *MEMORYLESS_TROCAR, "--listen", f"tcp/127.0.0.1:{port}", "--duration-s", "13", "--stats", str(tmp_path / "f.json"))
    leader = spawn("leader", "--connect", f"tcp/127.0.0.1:{relay.relay.port}", "--duration-s", "9",
                   "--record", str(tmp_path / "leader.npz"), "--stats", str(tmp_path / "l.json"),
                   "--session-record", str(tmp_path / "l.rec"))
    try:
        line = leader.stdout.readline()
        assert line.startswith("nima leader: follower found"), leader.stderr.read()
        start = time.monotonic()
        time.sleep(max(OUTAGE_AT_S - (time.monotonic() - start), 0.0))
        wait_for_rendered_force(tmp_path / "l.rec", above_n=0.3)
        cut_at = time.monotonic()
        relay.outage(OUTAGE_S)
        finish_then_interrupt(leader, follower)
    finally:
        stop_all(follower, leader)
        relay.close()
    f, lead = json.loads((tmp_path / "f.json").read_text()), json.loads((tmp_path / "l.json").read_text())
    motion_sent, motion_lost = lead["sent"]["nima/left/motion"][0], lead["sent"]["nima/left/motion"][0] - f["motion_received"]
    models_sent = f["sent"]["nima/left/impedance"][0]
    models_received = lead["received"]["nima/left/impedance"][0]
    rec = np.load(tmp_path / "leader.npz")
    t, force = rec["t_monotonic_s"], np.linalg.norm(rec["rendered_n"], axis=1)
    render = RenderConfig()
    restored_at = cut_at + OUTAGE_S
    down = (t > cut_at + render.stale_s + render.fade_s + 0.05) & (t < restored_at)
    back = t > restored_at + 1.5
    print(f"relay: {relay.relay.connections} connections, {relay.relay.refused} refused during the outage; "
          f"motion lost {motion_lost} of {motion_sent}; impedance received {models_received} of {models_sent}; "
          f"force {force[t < cut_at][-1]:.2f} N at the cut, max {force[down].max():.3f} N while down, "
          f"max {force[back].max():.2f} N after")
    assert relay.relay.connections >= 2  # the leader's session came back through the relay by itself
    assert force[t < cut_at][-100:].max() > 0.2
    assert np.all(force[down] == 0.0)  # faded out while the follower was unreachable
    assert force[back].max() > 0.2  # and renders again once it is back
    assert np.all(np.isfinite(force)) and force.max() <= render.max_force_n
    assert 0.5 * OUTAGE_S * 20 < motion_lost < motion_sent  # motion lost while down (at least the deadband's 20 Hz keep-alive), counted
    assert models_received < models_sent
    assert lead["invalid"] == 0 and f["motion_invalid"] == 0


KILL_LEADER_AT_S = 4.0  # scenario time: moving in contact


def test_leader_killed_mid_motion_the_follower_holds_and_both_recordings_survive(tmp_path) -> None:
    import os
    import signal

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    follower = spawn("follower", *MEMORYLESS_TROCAR, "--listen", endpoint, "--duration-s", "9", "--session-record", str(tmp_path / "f.rec"))
    leader = spawn("leader", "--connect", endpoint, "--duration-s", "30", "--session-record", str(tmp_path / "l.rec"))
    try:
        line = leader.stdout.readline()
        assert line.startswith("nima leader: follower found"), leader.stderr.read()
        start = time.monotonic()
        time.sleep(max(KILL_LEADER_AT_S - (time.monotonic() - start), 0.0))
        killed_at = time.monotonic()
        os.kill(leader.pid, signal.SIGKILL)
        leader.wait()
        assert follower.wait(timeout=60) == 0, follower.stderr.read()
    finally:
        stop_all(follower, leader)
    # The killed leader's recording: no footer, and data up to at most 100 ms before the kill.
    lead = read_session(tmp_path / "l.rec")
    assert lead.crashed
    newest = max(series.t_s[-1] for series in lead.measured.values())
    assert newest <= killed_at
    motion = lead.sent["nima/left/motion"]
    # Every motion the leader sent, in order and without a hole, over the seconds before the kill
    # (at whatever rate the host ran its loop).
    seqs = np.array([protocol.decode(payload, protocol.MotionMsg).seq for payload in motion.data])
    assert np.all(np.diff(seqs) == 1)
    assert motion.t_s[-1] - motion.t_s[0] > 3.0
    # The follower, closed normally, holds the arm from the tick it learnt the leader's token went
    # (at the latest once the last command is stale_command_s old): it records targets only while
    # it obeys.
    fol = read_session(tmp_path / "f.rec")
    assert not fol.crashed
    # What the killed leader demonstrably did last: the newest motion the follower got from it,
    # stamped with the leader's wall clock when it was sent. Its recording holds data to within
    # 100 ms of that (a host that stopped running the leader before the kill loses nothing).
    last_sent_wall_s = protocol.decode(fol.received["nima/left/motion"].data[-1], protocol.MotionMsg).stamp_ns * 1e-9
    newest_wall_s = newest - lead.header["monotonic_s"] + lead.header["wall_s"]
    assert newest_wall_s >= last_sent_wall_s - 0.1, (newest_wall_s, last_sent_wall_s)
    last_motion = fol.received["nima/left/motion"].t_s[-1]
    targets = fol.measured["target_m"].t_s
    print(f"leader record ends {1e3 * (killed_at - newest):.0f} ms before the kill, "
          f"{1e3 * (last_sent_wall_s - newest_wall_s):.0f} ms before its last motion the follower got; follower's last target "
          f"{1e3 * (targets[-1] - last_motion):.0f} ms after the last command")
    # Nothing new after the kill: what was in flight arrives (late, on a busy host), then no more.
    assert last_motion <= killed_at + 0.25
    (lost_s,) = fol.events["leader_lost"].t_s
    assert targets[-1] <= lost_s
    assert np.count_nonzero(targets > killed_at - 0.5) > 0  # it obeyed up to then


def test_sigterm_stops_a_service_cleanly(tmp_path) -> None:
    """``docker stop`` or Ctrl-C: the loop ends as if its time were up, so the statistics are
    written and the session recording is closed with its footer."""
    import signal


    follower = spawn("follower", *MEMORYLESS_TROCAR, "--listen", f"tcp/127.0.0.1:{free_port()}", "--stats", str(tmp_path / "f.json"),
                     "--session-record", str(tmp_path / "f.rec"))
    try:
        time.sleep(2.5)
        follower.send_signal(signal.SIGTERM)
        assert follower.wait(timeout=20) == 0, follower.stderr.read()
    finally:
        stop_all(follower)
    stats = json.loads((tmp_path / "f.json").read_text())
    assert stats["samples"] > 1000
    assert not read_session(tmp_path / "f.rec").crashed
