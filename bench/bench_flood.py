"""What a flood of motion commands costs the follower's 1 kHz loop, beside the same loop unflooded
in the same run.

    python bench/bench_flood.py [--rate-hz 20000] [--flood-s 3] [--garbage-kb 60] [--plain]

First, in one process, the follower's intake for one tick (``follower.service``'s: drain the
motion ring, count every sample, hand the newest on, decode and apply them) with 1 to 500
commands waiting, each timed beside the intake of a single command: a flood's rate must not set
the cost of a tick.

Then the services: a follower and a leader over mutual TLS, flooded by a peer holding the
leader's certificate. Phases of one run, each ``--flood-s`` long: ``quiet``; ``valid``: well-formed motion commands at
``--rate-hz`` (new seq numbers, current stamps: each one the follower would obey); ``after``;
``garbage``: random payloads of ``--garbage-kb`` KiB on the motion key at a tenth of the rate;
``after garbage``. A watcher holding a monitor's certificate reads the follower's and the
leader's status (every 0.5 s: loop rate, period p99 and max over the newest 500 ticks); the
follower's resident memory is read from /proc. Printed per phase: each loop's lowest rate, its
worst p99 and its longest tick, the follower's memory, and the flood phases' ratios to
``quiet``, with this host's rendering tick (``bench/bench_nima.py``) for scale. Nothing is
asserted: ``tests/test_rogue.py`` holds the bounds.
"""

from __future__ import annotations

import shared  # noqa: F401  (one BLAS thread, as in the services)
import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from nima_app.services_demo import free_port
from shared import keys, protocol
from shared.transport import ZenohOptions, open_session

REPO = Path(__file__).resolve().parents[1]
OPEN = {"enabled": True, "default_permission": "allow", "rules": [], "subjects": [], "policies": []}
"""The flooder's and the watcher's own sessions obey no rules of their own."""


def _nima(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "nima_app.cli", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=REPO)


def _tls(certs: Path | None, name: str) -> tuple[str, ...]:
    if certs is None:
        return ()
    return ("--tls-ca", str(certs / "ca.crt"), "--tls-cert", str(certs / f"{name}.crt"), "--tls-key", str(certs / f"{name}.key"))


def _options(certs: Path | None, name: str, endpoints: tuple[str, ...]) -> ZenohOptions:
    """A session of the bench's own, linked to ``endpoints`` only, obeying no rules."""
    no_gossip = ("listen/endpoints:[]", "scouting/gossip/enabled:false")
    if certs is None:
        return ZenohOptions(connect=endpoints, cfg=no_gossip)
    return ZenohOptions(connect=endpoints, tls_ca=str(certs / "ca.crt"), tls_cert=str(certs / f"{name}.crt"),
                        tls_key=str(certs / f"{name}.key"), access_control=OPEN,
                        cfg=(*no_gossip, "transport/link/tls/verify_name_on_connect:false"))


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


class Watcher:
    """The services' status messages, kept with the time they arrived."""

    def __init__(self, session) -> None:
        self.rows: list[tuple[float, str, dict]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(keys.every_status("left"), self._on)

    def _on(self, sample) -> None:
        try:
            status = protocol.decode(sample.payload.to_bytes(), protocol.StatusMsg)
        except protocol.ProtocolError:
            return
        with self._lock:
            self.rows.append((time.monotonic(), status.role, dict(status.rates_hz)))

    def phase(self, role: str, start: float, end: float) -> dict:
        """The loop's lowest rate, worst p99 and longest tick among the status messages of the
        phase (each describes the half second before it)."""
        with self._lock:
            rows = [r for t, who, r in self.rows if who == role and start + 0.5 <= t <= end + 0.25]
        if not rows:
            return {}
        return {"rate_hz": min(r.get("loop", 0.0) for r in rows), "p99_ms": max(r.get("loop_p99_ms", 0.0) for r in rows),
                "max_ms": max(r.get("loop_max_ms", 0.0) for r in rows)}


def _flood(session, rate_hz: float, seconds: float, payload) -> int:
    """Publish ``payload(i)`` at ``rate_hz``, a burst each millisecond, for ``seconds``."""
    pub = session.declare_publisher(keys.motion("left"), congestion_control=zenoh.CongestionControl.DROP)
    per_ms = max(int(round(rate_hz / 1000)), 1)
    sent, start = 0, time.monotonic()
    while time.monotonic() - start < seconds:
        for _ in range(per_ms):
            pub.put(payload(sent))
            sent += 1
        time.sleep(max(0.0, (sent / per_ms) * 1e-3 - (time.monotonic() - start)))
    pub.undeclare()
    return sent


def _valid(base_seq: int):
    return lambda i: protocol.encode(protocol.MotionMsg(seq=base_seq + i, stamp_ns=time.time_ns(), pos_m=(0.0, 0.0, 0.0),
                                                        vel_m_s=(0.0, 0.0, 0.0), quat_wxyz=(1.0, 0.0, 0.0, 0.0), grip=0.0,
                                                        clutch=False, held=True))


def intake_cost(backlogs=(1, 20, 100, 500), repeats: int = 200) -> dict[int, float]:
    """The median time [µs] of one tick's intake of motion with ``backlog`` commands waiting in
    the ring: the follower's drain (``DRAIN_KEEP`` handed on, each counted by seq and
    put in the inbox) and the pipeline's decoding and applying of what the inbox holds."""
    import statistics

    from follower.pipeline import FollowerConfig, FollowerPipeline
    from follower.tip_force import NominalCompensation
    from follower.world import WorldConfig
    from shared.realtime import Inbox
    from shared.status import SeqGaps
    from shared.transport import DRAIN_KEEP, RingSubscriber

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    world = WorldConfig()
    out = {}
    with open_session(ZenohOptions(listen=(endpoint,))) as sub_session, \
            open_session(ZenohOptions(connect=(endpoint,), cfg=("listen/endpoints:[]",))) as pub_session:
        ring = RingSubscriber(sub_session, keys.motion("left"))
        pub = pub_session.declare_publisher(keys.motion("left"), congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.5)
        pipeline = FollowerPipeline(FollowerConfig(), NominalCompensation(world.tool_mass_kg, world.trocar))
        inbox, gaps, seq = Inbox(), SeqGaps(), 0

        def on_motion(payload: bytes) -> None:
            gaps.observe(payload)
            inbox.put(time.monotonic(), payload)

        for backlog in backlogs:
            samples = []
            for i in range(repeats):  # a tick every couple of milliseconds, each with ``backlog`` new commands
                for _ in range(backlog):
                    pub.put(_valid(0)(seq))
                    seq += 1
                time.sleep(1e-3 + backlog * 1e-6)  # delivered into the ring meanwhile
                t0 = time.perf_counter()
                ring.drain(on_motion, DRAIN_KEEP, gaps.superseded)
                for arrival, payload in inbox.take_all():
                    pipeline.on_motion(arrival, payload)
                if i >= repeats // 5:  # the first ticks warm the code up
                    samples.append(time.perf_counter() - t0)
            out[backlog] = 1e6 * statistics.median(samples)
        ring.undeclare()
    return out


def render_tick_us() -> float:
    """This host's median nima+memory rendering tick (bench/bench_nima.py), for scale."""
    sys.path.insert(0, str(REPO / "bench"))
    import bench_nima

    return bench_nima.render_tick_median_us(5000)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rate-hz", type=float, default=20000.0, help="the valid flood's rate (default 20000)")
    parser.add_argument("--flood-s", type=float, default=3.0, help="each phase's length (default 3)")
    parser.add_argument("--garbage-kb", type=float, default=60.0, help="each garbage payload's size [KiB] (default 60)")
    parser.add_argument("--plain", action="store_true", help="plain TCP instead of mutual TLS")
    args = parser.parse_args(argv)

    tick_us = render_tick_us()
    intake = intake_cost()
    print(f"host: nima+memory rendering tick {tick_us:.1f} us (median, bench/bench_nima.py)")
    print("one tick's intake of motion, median, with N commands waiting:")
    for backlog, cost in intake.items():
        print(f"  N = {backlog:5d}: {cost:7.1f} us   ratio to N = 1: {cost / intake[1]:5.1f} x")
    with tempfile.TemporaryDirectory() as tmp:
        certs = None
        if not args.plain:
            certs = Path(tmp) / "certs"
            subprocess.run(["bash", str(REPO / "deploy/make-certs.sh"), "--out", str(certs), "monitor"], check=True,
                           capture_output=True)
        port, leader_port = free_port(), free_port()
        scheme = "tcp" if args.plain else "tls"
        endpoint, leader_endpoint = (f"{scheme}/{'127.0.0.1' if args.plain else 'localhost'}:{p}" for p in (port, leader_port))
        phases = ["quiet", "valid", "after", "garbage", "after garbage"]
        total_s = args.flood_s * len(phases) + 4.0
        follower = _nima("follower", "--listen", endpoint, *_tls(certs, "follower"), "--duration-s", str(total_s + 8))
        time.sleep(2.0)
        # The leader listens too, so that the watcher can read its status.
        leader = _nima("leader", "--connect", endpoint, "--listen", leader_endpoint, *_tls(certs, "leader"), "--duration-s", str(total_s),
                       "--wait-follower-s", "30")
        assert leader.stdout.readline().startswith("nima leader: follower found"), leader.stderr.read()
        bounds, rss, sent = {}, {}, {}
        try:
            with open_session(_options(certs, "monitor", (endpoint, leader_endpoint))) as watch_session, \
                    open_session(_options(certs, "leader", (endpoint,))) as flood_session:
                watcher = Watcher(watch_session)
                time.sleep(2.0)
                for name in phases:
                    start = time.monotonic()
                    rss[name] = [_rss_mb(follower.pid)]
                    if name == "valid":
                        sent[name] = _flood(flood_session, args.rate_hz, args.flood_s, _valid(10**7))
                    elif name == "garbage":
                        blob = os.urandom(int(args.garbage_kb * 1024))
                        sent[name] = _flood(flood_session, args.rate_hz / 10, args.flood_s, lambda i: blob)
                    else:
                        time.sleep(args.flood_s)
                    rss[name].append(_rss_mb(follower.pid))
                    bounds[name] = (start, time.monotonic())
                time.sleep(0.8)
                figures = {name: {role: watcher.phase(role, *bounds[name]) for role in ("follower", "leader")} for name in phases}
        finally:
            leader.wait(timeout=120)
            follower.wait(timeout=120)
    print(f"the services over {'plain TCP' if args.plain else 'mutual TLS'}; the flood sent {sent}")
    print(f"{'phase':14s} {'follower: Hz':>12s} {'p99 ms':>7s} {'max ms':>7s} {'MB':>11s}   {'leader: Hz':>10s} {'p99 ms':>7s}")
    for name in phases:
        f, lead = figures[name]["follower"], figures[name]["leader"]
        print(f"{name:14s} {f.get('rate_hz', float('nan')):12.0f} {f.get('p99_ms', float('nan')):7.2f} "
              f"{f.get('max_ms', float('nan')):7.1f} {rss[name][0]:5.0f}->{rss[name][1]:<5.0f}   "
              f"{lead.get('rate_hz', float('nan')):10.0f} {lead.get('p99_ms', float('nan')):7.2f}")
    quiet = figures["quiet"]["follower"]
    for name in ("valid", "garbage"):
        f = figures[name]["follower"]
        if quiet and f:
            print(f"{name} flood vs quiet, follower: rate {f['rate_hz'] / quiet['rate_hz']:.2f} x, "
                  f"p99 {f['p99_ms'] / quiet['p99_ms']:.1f} x, longest tick {f['max_ms'] / quiet['max_ms']:.1f} x")


if __name__ == "__main__":
    main()
