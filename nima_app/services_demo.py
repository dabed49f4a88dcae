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
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np

from nima_app.scenario import PHASES, PegTransfer


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _command(*args: str) -> list[str]:
    return [sys.executable, "-m", "nima_app.cli", *args]


def start_relay(listen_port: int, target_port: int, delay_s: float) -> subprocess.Popen:
    relay = subprocess.Popen(_command("relay", "--listen", f"127.0.0.1:{listen_port}", "--target", f"127.0.0.1:{target_port}",
                                      "--delay-ms", str(delay_s * 1e3)), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = relay.stdout.readline()  # printed once listening
    if not line.startswith("relaying"):
        relay.kill()
        raise RuntimeError(f"relay did not start: {relay.stderr.read().strip()[-500:]}")
    return relay


def run_services(out_dir: Path, duration_s: float, method: str, seed: int, port: int | None = None,
                 follower_extra: tuple[str, ...] = (), leader_extra: tuple[str, ...] = (), timeout_s: float = 120.0,
                 delay_s: float = 0.0) -> dict:
    """Run both services to completion (through a delaying relay if ``delay_s`` > 0); returns
    their statistics and record paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    port = port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    relay = None
    leader_endpoint = endpoint
    if delay_s > 0:
        relay_port = free_port()
        relay = start_relay(relay_port, port, delay_s)
        leader_endpoint = f"tcp/127.0.0.1:{relay_port}"
    paths = {name: out_dir / name for name in ("follower.npz", "leader.npz", "follower.json", "leader.json")}
    follower = subprocess.Popen(_command("follower", "--listen", endpoint, "--method", method, "--seed", str(seed),
                                         "--duration-s", str(duration_s + 3.0), "--record", str(paths["follower.npz"]),
                                         "--stats", str(paths["follower.json"]), *follower_extra),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        leader = subprocess.run(_command("leader", "--connect", leader_endpoint, "--method", method, "--duration-s", str(duration_s),
                                         "--record", str(paths["leader.npz"]), "--stats", str(paths["leader.json"]), *leader_extra),
                                capture_output=True, text=True, timeout=timeout_s)
        if leader.returncode != 0:
            raise RuntimeError(f"leader failed ({leader.returncode}): {leader.stderr.strip()[-2000:]}")
        _, f_err = follower.communicate(timeout=timeout_s)
        if follower.returncode != 0:
            raise RuntimeError(f"follower failed ({follower.returncode}): {f_err.strip()[-2000:]}")
    finally:
        for proc in (follower, relay):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
    return {"follower": json.loads(paths["follower.json"].read_text()), "leader": json.loads(paths["leader.json"].read_text()),
            "paths": {k: str(v) for k, v in paths.items()}}


def summarize(result: dict, duration_s: float, delay_s: float = 0.0) -> dict:
    """Errors compare the force rendered at t with the follower's measurement when the motion
    sent at t has arrived (t + one-way delay), as ``nima eval`` does."""
    leader = np.load(result["paths"]["leader.npz"])
    follower = np.load(result["paths"]["follower.npz"])
    t = leader["t_monotonic_s"] + delay_s
    measured = np.column_stack([np.interp(t, follower["t_monotonic_s"], follower["measured_n"][:, i]) for i in range(3)])
    scenario_t = leader["t_monotonic_s"] - leader["scenario_start_monotonic_s"]
    phase = PegTransfer().phase_index(scenario_t)
    err = np.linalg.norm(leader["rendered_n"] - measured, axis=1)
    render = {name: {"mae_n": float(err[phase == i].mean()) if np.any(phase == i) else None} for i, name in enumerate(PHASES)}
    render["all"] = {"mae_n": float(err.mean())}
    rates = {}
    for side in ("follower", "leader"):
        elapsed = max(result[side]["elapsed_s"], 1e-9)
        for key, (count, nbytes) in result[side]["sent"].items():
            rates[key] = {"msgs_per_s": count / elapsed, "bytes_per_s": nbytes / elapsed}
    return {"duration_s": duration_s, "keys": rates, "render": render,
            "max_force_n": float(np.max(np.linalg.norm(leader["rendered_n"], axis=1))) if len(t) else 0.0,
            "max_true_force_n": float(np.max(np.linalg.norm(follower["true_n"], axis=1))) if len(follower["true_n"]) else 0.0,
            "leader_loop": result["leader"]["loop"],
            "latency_ms": result["leader"]["latency_ms"], "invalid": result["leader"]["invalid"] + result["follower"]["motion_invalid"]}


def run_services_demo(duration_s: float = 10.0, method: str = "nima", seed: int = 0, json_path: str | None = None,
                      out_dir: Path = Path("out/demo"), delay_s: float = 0.0, publish: str = "fixed") -> int:
    try:
        result = run_services(out_dir, duration_s, method, seed, delay_s=delay_s, follower_extra=("--publish", publish))
    except (RuntimeError, subprocess.TimeoutExpired) as exc:
        print(f"nima demo: error: {exc}", file=sys.stderr)
        return 1
    summary = summarize(result, duration_s, delay_s)
    from nima_app.pingpong import measure

    summary["zenoh_pingpong_ms"] = measure(f"tcp/127.0.0.1:{free_port()}")
    print(f"{method} over zenoh on loopback, {duration_s:g} s of peg transfer, {delay_s * 1e3:g} ms one way")
    for key, r in summary["keys"].items():
        print(f"  {key:24s} {r['msgs_per_s']:8.1f} msg/s {r['bytes_per_s'] / 1e3:8.1f} kB/s")
    print("  rendering MAE [N]: " + ", ".join(f"{p} {v['mae_n']:.3f}" for p, v in summary["render"].items() if v["mae_n"] is not None))
    loop = summary["leader_loop"]
    print(f"  leader loop: period p50 {loop['period_p50_ms']:.3f} ms, p99 {loop['period_p99_ms']:.3f} ms, overruns {loop['overruns']}")
    lat = summary["latency_ms"]
    if lat["p50"] is not None:
        floor = summary["zenoh_pingpong_ms"]
        print(f"  impedance publish -> apply: p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms "
              f"(bare zenoh ping-pong, one way, same run: p50 {floor['p50']:.3f} ms, p99 {floor['p99']:.3f} ms)")
    if json_path:
        from shared.files import write_json

        write_json(json_path, summary)
    return 0
