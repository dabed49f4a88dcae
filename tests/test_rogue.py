"""A rogue peer floods every key with malformed, non-finite and replayed messages."""

from __future__ import annotations

import json
import random
import subprocess
import sys
import time

import msgpack
import numpy as np

from nima_app.services_demo import free_port
from shared import keys, protocol
from shared.transport import ZenohOptions, open_session


def _spawn(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "nima_app.cli", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _garbage(rng: random.Random, kind: str) -> bytes:
    valid = {
        "motion": protocol.encode(protocol.MotionMsg(seq=0, stamp_ns=1, pos_m=(0, 0, 0), vel_m_s=(0, 0, 0), quat_wxyz=(1, 0, 0, 0),
                                                     grip=0.0, clutch=False, held=True)),
        "force": protocol.encode(protocol.ForceMsg(seq=0, stamp_ns=1, force_n=(0.0, 0.0, 5.0))),
    }.get(kind, b"")
    choice = rng.randrange(5)
    if choice == 0:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
    if choice == 1 and valid:
        return valid[: rng.randrange(1, len(valid))]  # truncated
    if choice == 2:  # a well-formed map with NaN/inf and a huge value where numbers go
        return msgpack.packb({"v": 1, "type": kind, "seq": 10**12, "stamp_ns": 1, "pos_m": [float("nan"), 0.0, 0.0],
                              "force_n": [float("inf"), 1e300, 0.0]})
    if choice == 3 and valid:
        return valid  # seq 0: a replay, older than anything the real sender has sent
    return msgpack.packb([1, 2, 3])


def test_services_survive_a_rogue_peer_on_every_key(tmp_path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    follower = _spawn("follower", "--listen", endpoint, "--duration-s", "12", "--stats", str(tmp_path / "f.json"))
    leader = _spawn("leader", "--connect", endpoint, "--duration-s", "6", "--record", str(tmp_path / "l.npz"),
                    "--stats", str(tmp_path / "l.json"))
    rng = random.Random(7)
    sent = 0
    try:
        assert leader.stdout.readline().startswith("nima leader: follower found"), leader.stderr.read()
        with open_session(ZenohOptions(connect=(endpoint,))) as rogue:
            pubs = {kind: rogue.declare_publisher(key) for kind, key in
                    (("motion", keys.motion("left")), ("impedance", keys.impedance("left")), ("force", keys.force("left")))}
            time.sleep(1.0)  # let the routes form
            end = time.monotonic() + 3.0
            while time.monotonic() < end:
                for kind, pub in pubs.items():
                    pub.put(_garbage(rng, kind))
                    sent += 1
                time.sleep(0.002)
        assert leader.wait(timeout=60) == 0, leader.stderr.read()
        assert follower.wait(timeout=60) == 0, follower.stderr.read()
    finally:
        for proc in (follower, leader):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    f_stats = json.loads((tmp_path / "f.json").read_text())
    l_stats = json.loads((tmp_path / "l.json").read_text())
    assert sent > 1000
    assert f_stats["motion_invalid"] > 100  # the follower rejected the rogue's motion
    assert l_stats["invalid"] > 100 and l_stats["dropped"] > 0  # and the leader its impedance/force
    rendered = np.load(tmp_path / "l.npz")["rendered_n"]
    assert np.all(np.isfinite(rendered)) and np.max(np.linalg.norm(rendered, axis=1)) <= 8.0 + 1e-9
