"""Follower and leader on two hosts: two network namespaces joined by a veth pair.

Each service runs in its own namespace and talks over that host's own address (10.77.0.0/16,
used only inside the namespaces this test makes and deletes). Skipped, saying why, where
namespaces cannot be made (not root, or no iproute2).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import uuid

import pytest

FOLLOWER_IP, LEADER_IP = "10.77.0.1", "10.77.0.2"


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True)


@pytest.fixture
def two_hosts():
    if shutil.which("ip") is None:
        pytest.skip("iproute2's `ip` is not installed: cannot make network namespaces")
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    tag = uuid.uuid4().hex[:6]
    ns_f, ns_l = f"nimaf{tag}", f"nimal{tag}"
    veth_f, veth_l = f"vf{tag}", f"vl{tag}"
    made = []
    try:
        for ns in (ns_f, ns_l):
            result = _ip("netns", "add", ns)
            if result.returncode != 0:
                pytest.skip(f"cannot make a network namespace: {result.stderr.strip()}")
            made.append(ns)
        steps = [
            ("link", "add", veth_f, "type", "veth", "peer", "name", veth_l),
            ("link", "set", veth_f, "netns", ns_f),
            ("link", "set", veth_l, "netns", ns_l),
            ("-n", ns_f, "addr", "add", f"{FOLLOWER_IP}/24", "dev", veth_f),
            ("-n", ns_l, "addr", "add", f"{LEADER_IP}/24", "dev", veth_l),
            ("-n", ns_f, "link", "set", veth_f, "up"),
            ("-n", ns_l, "link", "set", veth_l, "up"),
            ("-n", ns_f, "link", "set", "lo", "up"),
            ("-n", ns_l, "link", "set", "lo", "up"),
        ]
        for step in steps:
            result = _ip(*step)
            assert result.returncode == 0, f"ip {' '.join(step)}: {result.stderr}"
        yield ns_f, ns_l
    finally:
        for ns in made:
            _ip("netns", "delete", ns)


def _in_ns(ns: str, *args: str) -> list[str]:
    return ["ip", "netns", "exec", ns, sys.executable, "-m", "nima_app.cli", *args]


def test_services_on_two_hosts_over_their_own_addresses(two_hosts, tmp_path) -> None:
    ns_f, ns_l = two_hosts
    follower = subprocess.Popen(_in_ns(ns_f, "follower", "--listen", f"tcp/{FOLLOWER_IP}:7447", "--duration-s", "12",
                                       "--stats", str(tmp_path / "f.json")), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        leader = subprocess.run(_in_ns(ns_l, "leader", "--connect", f"tcp/{FOLLOWER_IP}:7447", "--duration-s", "4",
                                       "--stats", str(tmp_path / "l.json")), capture_output=True, text=True, timeout=90)
        assert leader.returncode == 0, leader.stderr
        follower.send_signal(signal.SIGINT)  # the leader is done: the follower ends as at its duration, --stats written
        assert follower.wait(timeout=60) == 0, follower.stderr.read()
    finally:
        if follower.poll() is None:
            follower.kill()
            follower.wait()
    f_stats = json.loads((tmp_path / "f.json").read_text())
    l_stats = json.loads((tmp_path / "l.json").read_text())
    sent = l_stats["sent"]["nima/left/motion"][0]
    assert sent > 400  # 4 s of the leader's loop, at whatever rate the host runs it
    assert f_stats["motion_received"] >= 0.99 * sent  # and its commands crossed the veth
    assert l_stats["received"]["nima/left/impedance"][0] > 50  # and the models came back (2.5 s of 50 ms keep-alives)
    assert l_stats["invalid"] == 0


def test_a_leader_without_a_route_to_the_follower_gives_up_cleanly(two_hosts) -> None:
    _, ns_l = two_hosts
    proc = subprocess.run(_in_ns(ns_l, "leader", "--connect", "tcp/10.77.0.9:7447", "--wait-follower-s", "1", "--duration-s", "1"),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1 and "no follower" in proc.stderr
