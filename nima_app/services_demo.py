"""``nima demo``: follower and leader as two processes over Zenoh on loopback.

Starts ``nima follower`` (listening on a free loopback port) and ``nima leader`` (connecting to
it) as separate OS processes, lets the leader run the peg-transfer task, stops both, and sums up
from their statistics and recordings: messages and bytes per second on each key, the rendering
error per phase (rendered at the leader against the follower's measured force at the same
instant; both processes stamp with the machine's monotonic clock), the leader loop's period and
the publish → apply latency of impedance messages.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

from nima_app.metrics import phase_stats
from shared.realtime import LATE_FRACTION
from nima_app.scenario import PHASES, PegTransfer


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _command(*args: str) -> list[str]:
    return [sys.executable, "-m", "nima_app.cli", *args]


def start_relay(listen_port: int, target_port: int, round_trip_s: float) -> subprocess.Popen:
    relay = subprocess.Popen(_command("relay", "--listen", f"127.0.0.1:{listen_port}", "--target", f"127.0.0.1:{target_port}",
                                      "--round-trip-ms", repr(round_trip_s * 1e3)), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = relay.stdout.readline()  # printed once listening
    if not line.startswith("relaying"):
        relay.kill()
        raise RuntimeError(f"relay did not start: {relay.stderr.read().strip()[-500:]}")
    return relay


def run_services(out_dir: Path, duration_s: float, method: str, seed: int, port: int | None = None,
                 follower_extra: tuple[str, ...] = (), leader_extra: tuple[str, ...] = (), timeout_s: float = 120.0,
                 round_trip_s: float = 0.0) -> dict:
    """Run one arm's follower and leader to completion (through a relay that delays each
    direction by half of ``round_trip_s``, if > 0); returns their statistics and record paths."""
    return run_arms(out_dir, ("left",), duration_s, method, seed, follower_extra, leader_extra, timeout_s, round_trip_s,
                    ports={"left": port} if port else None)["left"]


FOLLOWER_AFTER_LEADER_S = 0.5
"""How long the followers go on after the last leader ended (plus half the round trip, the
newest command still on its way) before they are stopped: their records then cover every
leader sample they are compared with, and nobody waits out the rest of their duration."""
FOLLOWER_MARGIN_S = 6.0
"""A follower's duration beyond its leader's: longer than the leader's start (its session, a
relay, finding the follower: about 2 s), half a round trip and ``FOLLOWER_AFTER_LEADER_S``
together, so that the follower is still running when it is stopped and never ends first (with
3 s, a follower behind a 600 ms relay ran 12.5-13.0 s of its 13, and ended by itself)."""


def run_arms(out_dir: Path, arms: tuple[str, ...], duration_s: float, method: str, seed: int,
             follower_extra: tuple[str, ...] = (), leader_extra: tuple[str, ...] = (), timeout_s: float = 120.0,
             round_trip_s: float = 0.0, ports: dict[str, int] | None = None, monitor: bool = False, record: bool = True,
             on_running: Callable[[dict[str, subprocess.Popen]], None] | None = None) -> dict[str, dict]:
    """A follower and a leader per arm, all in one zenoh network, run to completion.

    Follower i listens on its own port and connects to the followers before it; leader i
    connects to its follower (through a relay that delays each direction by half of
    ``round_trip_s``, if > 0). Every process can
    reach every key, so only the arm's name in the keys keeps the arms apart. Arm i's world uses
    seed ``seed + i``. With one arm the records go to ``out_dir``, otherwise to ``out_dir/<arm>``.
    ``monitor`` adds a ``nima monitor`` per arm (rerun file and counters beside the records);
    ``on_running(processes by name)`` is called once everything is started, while it runs.
    ``record=False`` leaves out the force series the services keep in memory until they exit
    (``--record``, for the summaries), as a long run should: the statistics are still written.
    """
    if not arms or len(set(arms)) != len(arms):
        raise ValueError(f"arms must be distinct names, got {arms!r}")
    out_dir.mkdir(parents=True, exist_ok=True)
    ports = ports or {arm: free_port() for arm in arms}
    endpoint = {arm: f"tcp/127.0.0.1:{ports[arm]}" for arm in arms}
    procs: list[subprocess.Popen] = []
    leaders, followers, monitors, paths = {}, {}, {}, {}
    try:
        for i, arm in enumerate(arms):
            folder = out_dir if len(arms) == 1 else out_dir / arm
            folder.mkdir(parents=True, exist_ok=True)
            paths[arm] = {name: folder / name for name in ("follower.npz", "leader.npz", "follower.json", "leader.json")}
            leader_endpoint = endpoint[arm]
            if round_trip_s > 0:
                relay_port = free_port()
                procs.append(start_relay(relay_port, ports[arm], round_trip_s))
                leader_endpoint = f"tcp/127.0.0.1:{relay_port}"
            peers = [arg for other in arms[:i] for arg in ("--connect", endpoint[other])]
            followers[arm] = subprocess.Popen(
                _command("follower", "--arm", arm, "--listen", endpoint[arm], *peers, "--method", method, "--seed", str(seed + i),
                         "--duration-s", str(duration_s + FOLLOWER_MARGIN_S), *(("--record", str(paths[arm]["follower.npz"])) if record else ()),
                         "--stats", str(paths[arm]["follower.json"]), *follower_extra),
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            procs.append(followers[arm])
            leaders[arm] = subprocess.Popen(
                _command("leader", "--arm", arm, "--connect", leader_endpoint, "--method", method, "--duration-s", str(duration_s),
                         *(("--record", str(paths[arm]["leader.npz"])) if record else ()),
                         "--stats", str(paths[arm]["leader.json"]), *leader_extra),
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            procs.append(leaders[arm])
            if monitor:
                paths[arm]["monitor.json"] = folder / "monitor.json"
                monitors[arm] = subprocess.Popen(
                    _command("monitor", "--arm", arm, "--connect", endpoint[arm], "--duration-s", str(duration_s + 2.0),
                             "--rrd", str(folder / "monitor.rrd"), "--stats", str(paths[arm]["monitor.json"])),
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                procs.append(monitors[arm])
        if on_running is not None:
            on_running({f"{role} {arm}": proc for role, group in (("follower", followers), ("leader", leaders),
                                                                  ("monitor", monitors)) for arm, proc in group.items()})
        for role, group in (("leader", leaders), ("follower", followers), ("monitor", monitors)):
            if role == "follower":  # the leaders are done: what the followers did after them is not summarised
                time.sleep(round_trip_s / 2 + FOLLOWER_AFTER_LEADER_S)
                for proc in group.values():
                    if proc.poll() is None:
                        proc.send_signal(signal.SIGINT)  # ends the loop as its duration would: records and --stats written
            for arm, proc in group.items():
                _, err = proc.communicate(timeout=timeout_s)
                if proc.returncode != 0:
                    raise RuntimeError(f"{role} {arm} failed ({proc.returncode}): {err.strip()[-2000:]}")
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return {arm: {"follower": json.loads(paths[arm]["follower.json"].read_text()),
                  "leader": json.loads(paths[arm]["leader.json"].read_text()),
                  **({"monitor": json.loads(paths[arm]["monitor.json"].read_text())} if monitor else {}),
                  "paths": {k: str(v) for k, v in paths[arm].items()}} for arm in arms}


def crosstalk(results: dict[str, dict]) -> dict[str, dict]:
    """Per arm, the messages each side sent and the other received on the arm's keys. Had
    another arm's messages leaked onto them, a side would receive more than its peer sent."""
    report = {}
    for arm, result in results.items():
        leader, follower = result["leader"], result["follower"]
        impedance, motion = f"nima/{arm}/impedance", f"nima/{arm}/motion"
        counts = {"impedance_sent": follower["sent"][impedance][0], "impedance_received": leader["received"][impedance][0],
                  "motion_sent": leader["sent"][motion][0], "motion_received": follower["motion_received"]}
        counts["apart"] = (counts["impedance_received"] <= counts["impedance_sent"]
                           and counts["motion_received"] <= counts["motion_sent"])
        report[arm] = counts
    return report


def _peak_n(forces_n: np.ndarray) -> float:
    """The largest magnitude in a series of forces (n, 3) [N]; 0 for an empty one."""
    return float(np.max(np.linalg.norm(forces_n, axis=1))) if len(forces_n) else 0.0


def summarize(result: dict, duration_s: float, round_trip_s: float = 0.0) -> dict:
    """Errors compare the force rendered at t with the follower's measurement when the motion
    sent at t has arrived (t + half the round trip), and with zero once the hand has let go,
    as ``nima eval`` does."""
    leader = np.load(result["paths"]["leader.npz"])
    follower = np.load(result["paths"]["follower.npz"])
    t = leader["t_monotonic_s"] + round_trip_s / 2
    measured = np.column_stack([np.interp(t, follower["t_monotonic_s"], follower["measured_n"][:, i]) for i in range(3)])
    scenario_t = leader["t_monotonic_s"] - leader["scenario_start_monotonic_s"]
    phase = PegTransfer().phase_index(scenario_t)
    render = phase_stats(leader["rendered_n"], measured, np.array(PHASES)[phase], released=phase == PHASES.index("released"),
                         labels=PHASES)
    rates = {}
    for side in ("follower", "leader"):
        elapsed = max(result[side]["elapsed_s"], 1e-9)
        for key, (count, nbytes) in result[side]["sent"].items():
            rates[key] = {"msgs_per_s": count / elapsed, "bytes_per_s": nbytes / elapsed}
    total_kbit_s = sum(r["bytes_per_s"] for r in rates.values()) * 8e-3
    degraded = {f"{side} loop: {reason}" for side in ("leader", "follower") for reason in result[side]["loop"]["degraded_reasons"]}
    degraded |= {f"follower: {reason}" for reason in result["follower"].get("identification", {}).get("degraded_reasons", ())}
    return {"duration_s": duration_s, "keys": rates, "total_kbit_s": total_kbit_s,
            "degraded": bool(degraded), "degraded_reasons": sorted(degraded), "render": render,
            "max_force_n": _peak_n(leader["rendered_n"]), "max_true_force_n": _peak_n(follower["true_n"]),
            "max_measured_force_n": _peak_n(follower["measured_n"]),
            "leader_loop": result["leader"]["loop"], "follower_loop": result["follower"]["loop"],
            "latency_ms": result["leader"]["latency_ms"], "invalid": result["leader"]["invalid"] + result["follower"]["motion_invalid"]}


def run_services_demo(duration_s: float = 10.0, method: str = "nima", seed: int = 0, json_path: str | None = None,
                      out_dir: Path = Path("out/demo"), round_trip_s: float = 0.0, publish: str = "change",
                      arms: tuple[str, ...] = ("left",)) -> int:
    try:
        results = run_arms(out_dir, arms, duration_s, method, seed, round_trip_s=round_trip_s, follower_extra=("--publish", publish))
    except (RuntimeError, subprocess.TimeoutExpired, ValueError) as exc:
        print(f"nima demo: error: {exc}", file=sys.stderr)
        return 1
    from nima_app.pingpong import measure

    floor = measure(f"tcp/127.0.0.1:{free_port()}")
    summaries = {arm: summarize(result, duration_s, round_trip_s) for arm, result in results.items()}
    apart = crosstalk(results)
    print(f"{method} over zenoh on loopback, {duration_s:g} s of peg transfer, {round_trip_s * 1e3:g} ms round trip, "
          f"{len(arms)} arm{'s' if len(arms) > 1 else ''}")
    for arm, summary in summaries.items():
        if len(arms) > 1:
            c = apart[arm]
            print(f"{arm}: impedance {c['impedance_received']}/{c['impedance_sent']} received/sent, motion "
                  f"{c['motion_received']}/{c['motion_sent']}: {'no crosstalk' if c['apart'] else 'CROSSTALK'}")
        for key, r in summary["keys"].items():
            print(f"  {key:26s} {r['msgs_per_s']:8.1f} msg/s {r['bytes_per_s'] / 1e3:8.1f} kB/s")
        print(f"  both directions, payloads: {summary['total_kbit_s']:.0f} kbit/s")
        print("  rendering MAE [N] (released: against zero): " + ", ".join(f"{p} {v['mae_n']:.3f}" for p, v in summary["render"].items() if v["mae_n"] is not None))
        for side in ("leader", "follower"):
            loop = summary[f"{side}_loop"]
            print(f"  {side} loop: {loop['rate_hz']:.0f} Hz of {loop['target_hz']:.0f}, period p50 {loop['period_p50_ms']:.3f} ms, "
                  f"p99 {loop['period_p99_ms']:.3f} ms, max {loop['period_max_ms']:.1f} ms, {loop['late_ticks']} ticks late "
                  f"by over {LATE_FRACTION:.0%}")
        if summary["degraded"]:
            print(f"nima demo: warning: {arm}: degraded run ({'; '.join(summary['degraded_reasons'])}): its figures do "
                  "not stand for this setup", file=sys.stderr)
        lat = summary["latency_ms"]
        if lat["p50"] is not None:
            print(f"  impedance publish -> apply: p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms "
                  f"(bare zenoh ping-pong, one way, same run: p50 {floor['p50']:.3f} ms, p99 {floor['p99']:.3f} ms)")
        summary["zenoh_pingpong_ms"] = floor
    if json_path:
        from shared.files import write_json

        if len(arms) == 1:
            write_json(json_path, summaries[arms[0]])
        else:
            write_json(json_path, {"arms": summaries, "crosstalk": apart, "zenoh_pingpong_ms": floor})
    return 0 if all(c["apart"] for c in apart.values()) else 1
