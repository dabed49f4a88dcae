"""A rogue peer floods every key for 10 s with random bytes, truncated messages, NaN/inf, huge
values, replayed and out-of-order sequence numbers. None is lost on the way and none accepted;
every payload a service received is counted where it went (dropped by its mailbox, still in it,
rejected or accepted); the rendered force stays within max_force_n and the arm's targets inside
the workspace."""

from __future__ import annotations

import json
import random
import signal
import time

import msgpack
import numpy as np
import zenoh
from nimaproc import assert_mailbox_accounted, finish_then_interrupt, spawn, stop_all

from follower.safety import TipLimits
from nima_app.services_demo import free_port
from shared import keys, protocol
from shared.nima import RenderConfig
from shared.recording import read_session
from shared.transport import ZenohOptions, open_session

FLOOD_S = 10.0


def _valid(kind: str, seq: int) -> bytes:
    """A well-formed message that the receiver would apply were its seq new."""
    if kind == "motion":
        return protocol.encode(protocol.MotionMsg(seq=seq, stamp_ns=1, pos_m=(0.05, 0.05, -0.05), vel_m_s=(0, 0, 0),
                                                  quat_wxyz=(1, 0, 0, 0), grip=1.0, clutch=False, held=True))
    return protocol.encode(protocol.StatusMsg(seq=seq, stamp_ns=1, role="leader", state="ok", rates_hz={}, order_histogram=(0,) * 5,
                                              dropped=0, invalid=0))


def _garbage(rng: random.Random, kind: str, step: int) -> bytes:
    choice = step % 6
    if choice == 0:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
    if choice == 1:
        whole = _valid(kind, 5)
        return whole[: rng.randrange(1, len(whole))]  # truncated
    if choice == 2:  # a well-formed map with NaN/inf and a huge value where numbers go
        return msgpack.packb({"v": 1, "type": kind, "seq": 10**12, "stamp_ns": 1, "pos_m": [float("nan"), 0.0, 0.0],
                              "vel_m_s": [0.0, 0.0, 0.0], "force_n": [float("inf"), 1e300, 0.0]})
    if choice == 3 and kind == "motion":
        return _valid(kind, rng.randrange(0, 50))  # replayed: older than what the leader has sent
    if choice == 4 and kind == "motion":
        return _valid(kind, 60 - step % 50)  # out of order: counting down
    if choice == 5:
        return msgpack.packb({"v": 1, "type": kind, "seq": 1, "stamp_ns": 1, "pos_m": [1e9, 0.0, 0.0]})  # huge
    return msgpack.packb([1, 2, 3])


def test_services_survive_a_rogue_peer_on_every_key(tmp_path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # Both services outlive the flood (1 s + FLOOD_S after the leader starts) by seconds, so that
    # each has taken in every sample the rogue sent before its counters are written.
    follower = spawn("follower", "--listen", endpoint, "--duration-s", "21", "--stats", str(tmp_path / "f.json"),
                     "--record", str(tmp_path / "f.npz"))
    leader = spawn("leader", "--connect", endpoint, "--duration-s", "16", "--record", str(tmp_path / "l.npz"),
                   "--stats", str(tmp_path / "l.json"))
    rng = random.Random(7)
    sent = {"motion": 0, "impedance": 0, "force": 0, "status": 0}
    try:
        assert leader.stdout.readline().startswith("nima leader: follower found"), leader.stderr.read()
        with open_session(ZenohOptions(connect=(endpoint,))) as rogue:
            # BLOCK: the rogue waits rather than drop its own samples on a busy host, so that every
            # one it counts as sent reaches the follower and can be counted there.
            pubs = {kind: rogue.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK) for kind, key in
                    (("motion", keys.motion("left")), ("impedance", keys.impedance("left")), ("force", keys.force("left")),
                     ("status", keys.status("left", "leader")))}
            time.sleep(1.0)  # the leader's motion seq is well past the replayed ones by now
            end, step = time.monotonic() + FLOOD_S, 0
            while time.monotonic() < end:
                for kind, pub in pubs.items():
                    pub.put(_garbage(rng, kind, step))
                    sent[kind] += 1
                step += 1
                time.sleep(0.002)
        finish_then_interrupt(leader, follower)
    finally:
        stop_all(follower, leader)
    f = json.loads((tmp_path / "f.json").read_text())
    lead = json.loads((tmp_path / "l.json").read_text())
    motion, impedance, force = keys.motion("left"), keys.impedance("left"), keys.force("left")
    print(f"rogue sent {sent}; follower {f['accounting']}; leader {lead['accounting']}")
    assert sent["motion"] > 0
    for counts in (f["accounting"][motion], lead["accounting"][impedance], lead["accounting"][force]):
        assert_mailbox_accounted(counts)
    # The rogue publishes with BLOCK over a reliable loopback link: none of its samples may be
    # lost on the way. NIMA's follower sends no force, so the leader's force subscriber received
    # the rogue's samples and nothing else: all of them, and none was accepted.
    assert f["sent"][force][0] == 0
    assert lead["accounting"][force]["received"] == sent["force"]
    assert lead["accounting"][force]["accepted"] == 0 and lead["accounting"][force]["invalid"] > 0
    # The follower's motion subscriber received the rogue's samples and the leader's. The leader's
    # come in order and are all accepted, none of the rogue's is (its valid ones replay seqs the
    # leader passed long ago), so the rejected are the rogue's, but for those of either that a
    # drain superseded, that the inbox dropped or still held at the end, or that came while the
    # leader's token was gone (the follower outlives the leader), which may be of either sender.
    m = f["accounting"][motion]
    assert m["accepted"] <= lead["sent"][motion][0]
    unattributed = m["superseded"] + m["dropped"] + m["pending"] + m["unheeded"]
    rejected = m["invalid"] + m["out_of_order"] + m["implausible"]
    assert rejected <= sent["motion"] <= rejected + unattributed
    assert m["received"] - sent["motion"] <= lead["sent"][motion][0]
    # The leader keeps only the newest sample per tick (a ring of one): a model it never looked at
    # was replaced, not lost. None of the rogue's was accepted: no more models than the follower sent.
    assert lead["accounting"][impedance]["invalid"] > 0
    assert lead["accounting"][impedance]["accepted"] <= f["sent"][impedance][0]
    rendered = np.load(tmp_path / "l.npz")["rendered_n"]
    assert np.all(np.isfinite(rendered)) and np.max(np.linalg.norm(rendered, axis=1)) <= RenderConfig().max_force_n + 1e-9
    targets = np.load(tmp_path / "f.npz")["target_m"]
    moving = targets[np.all(np.isfinite(targets), axis=1)] - np.array(f["home_tip_m"])
    limits = TipLimits()
    assert len(moving) > 0  # the arm followed the leader through the flood, however slowly the host ran
    assert np.all(moving >= np.array(limits.low_m) - 1e-12) and np.all(moving <= np.array(limits.high_m) + 1e-12)


def test_a_replay_across_a_leader_restart_and_a_jump_ahead_are_refused(tmp_path) -> None:
    """A peer that can publish motion (a leader's certificate, or plain TCP as here) replays the
    first leader's commands after it was replaced by a second, and then sends one message with
    seq 2^64-1 and a stamp in 2262. The follower takes none of them, and nothing of the second
    leader's is lost for them: every refused message is the attacker's, every real one taken."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    follower = spawn("follower", "--listen", endpoint, "--duration-s", "40", "--stats", str(tmp_path / "f.json"))
    first = spawn("leader", "--connect", endpoint, "--duration-s", "3", "--session-record", str(tmp_path / "l1.rec"),
                  "--stats", str(tmp_path / "l1.json"))
    second = None
    try:
        assert first.wait(timeout=60) == 0, first.stderr.read()
        recorded = read_session(tmp_path / "l1.rec").sent[keys.motion("left")].data
        second = spawn("leader", "--connect", endpoint, "--duration-s", "6", "--stats", str(tmp_path / "l2.json"))
        assert second.stdout.readline().startswith("nima leader: follower found"), second.stderr.read()
        with open_session(ZenohOptions(connect=(endpoint,), cfg=("listen/endpoints:[]",))) as attacker:
            pub = attacker.declare_publisher(keys.motion("left"), congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(1.0)
            replayed = recorded[len(recorded) // 2:][:400]
            for payload in replayed:
                pub.put(payload)
                time.sleep(0.002)
            pub.put(protocol.encode(protocol.MotionMsg(seq=protocol.MAX_SEQ, stamp_ns=2**63 - 1, pos_m=(0.04, 0.04, 0.0),
                                                       vel_m_s=(0.0, 0.0, 0.0), quat_wxyz=(1.0, 0.0, 0.0, 0.0), grip=0.0,
                                                       clutch=False, held=True)))
            time.sleep(0.5)
        assert second.wait(timeout=60) == 0, second.stderr.read()
        follower.send_signal(signal.SIGINT)
        assert follower.wait(timeout=60) == 0, follower.stderr.read()
    finally:
        stop_all(follower, first, second)
    f = json.loads((tmp_path / "f.json").read_text())
    sent = [json.loads((tmp_path / f"l{i}.json").read_text())["sent"][keys.motion("left")][0] for i in (1, 2)]
    m = f["accounting"][keys.motion("left")]
    refused = m["out_of_order"] + m["implausible"]
    print(f"leaders sent {sent}; the attacker replayed {len(replayed)} and sent 1 jump; the follower {m}")
    assert_mailbox_accounted(m)
    assert len(replayed) >= 300 and m["dropped"] == m["pending"] == m["invalid"] == 0
    attacks = len(replayed) + 1
    assert m["received"] == sum(sent) + attacks  # loopback, BLOCK: nothing lost on the way
    # Every attack message refused, but for any a drain superseded unread (a tick that found more
    # than a few waiting; of either sender); of the real ones, none was refused: all were taken
    # but for those superseded or sent while the first leader's token was gone (its last few).
    assert attacks - m["superseded"] <= refused <= attacks, m
    assert m["accepted"] >= sum(sent) - m["unheeded"] - m["superseded"], m


def test_a_flood_costs_each_drain_its_newest_few_and_oversized_payloads_never_arrive(tmp_path) -> None:
    """A peer floods the motion key as fast as it can with well-formed commands and payloads of
    100 KiB and 2 MiB. The follower's intake takes every sample out of its ring and counts it,
    reads only the newest few of each drain (the rest superseded, unread), and never receives a
    payload larger than a message can be (zenoh's size filter drops them as they arrive, and a
    message of megabytes is not even reassembled); the arm stays inside its workspace and speed
    bound throughout."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    follower = spawn("follower", "--listen", endpoint, "--duration-s", "14", "--stats", str(tmp_path / "f.json"),
                     "--record", str(tmp_path / "f.npz"))
    leader = spawn("leader", "--connect", endpoint, "--duration-s", "9", "--stats", str(tmp_path / "l.json"))
    sent = {"valid": 0, "100 KiB": 0, "2 MiB": 0}
    try:
        assert leader.stdout.readline().startswith("nima leader: follower found"), leader.stderr.read()
        blobs = {"100 KiB": b"\x00" * (100 << 10), "2 MiB": b"\x00" * (2 << 20)}
        with open_session(ZenohOptions(connect=(endpoint,), cfg=("listen/endpoints:[]",))) as rogue:
            pub = rogue.declare_publisher(keys.motion("left"), congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(1.0)
            end, seq = time.monotonic() + 3.0, 10**6
            while time.monotonic() < end:
                for _ in range(50):
                    pub.put(protocol.encode(protocol.MotionMsg(seq=seq, stamp_ns=time.time_ns(), pos_m=(0.05, 0.05, -0.05),
                                                               vel_m_s=(0, 0, 0), quat_wxyz=(1, 0, 0, 0), grip=1.0, clutch=False,
                                                               held=True)))
                    seq += 1
                    sent["valid"] += 1
                for name, blob in blobs.items():
                    if sent["valid"] % (500 if name == "2 MiB" else 100) == 0:
                        pub.put(blob)
                        sent[name] += 1
                time.sleep(0.001)
        finish_then_interrupt(leader, follower)
    finally:
        stop_all(follower, leader)
    f = json.loads((tmp_path / "f.json").read_text())
    lead_sent = json.loads((tmp_path / "l.json").read_text())["sent"][keys.motion("left")][0]
    m = f["accounting"][keys.motion("left")]
    print(f"the rogue sent {sent}, the leader {lead_sent}; the follower {m}; its motion seq {f['motion_seq']}")
    assert_mailbox_accounted(m)
    assert sent["100 KiB"] > 0 and sent["2 MiB"] > 0
    # BLOCK over loopback: every sample sent arrives, but for the oversized ones, which none does.
    assert m["received"] == sent["valid"] + lead_sent
    assert f["motion_seq"]["unreadable"] == 0
    # Each drain reads its newest few: the flood is mostly superseded, and what was read is what
    # the seq counter saw, what was superseded it counts as holes.
    assert m["superseded"] > sent["valid"] / 2
    assert f["motion_seq"]["received"] == m["received"] - m["superseded"]
    assert f["motion_seq"]["seq_superseded"] + f["motion_seq"]["superseded_before_first"] == m["superseded"]
    targets = np.load(tmp_path / "f.npz")["target_m"]
    moving = targets[np.all(np.isfinite(targets), axis=1)] - np.array(f["home_tip_m"])
    limits = TipLimits()
    assert np.all(moving >= np.array(limits.low_m) - 1e-12) and np.all(moving <= np.array(limits.high_m) + 1e-12)
    steps = np.linalg.norm(np.diff(targets, axis=0), axis=1)
    assert np.all(steps[np.isfinite(steps)] <= limits.max_speed_m_s / 2000 + 1e-9)  # one sensor sample apart
