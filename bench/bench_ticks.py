"""One 1 kHz tick of each service's work, in one process, beside this host's rendering tick.

    python bench/bench_ticks.py [--ticks 6000] [--repeat 3]

The follower's tick as its service runs it on the simulated rig: the newest motion command
decoded and applied, then two 2 kHz sensor samples, each the arm's bounded target, the
simulated world's step and sensor reading, and ``FollowerPipeline.step`` (tip force, motion
basis; identification in its own process, as in the service). The leader's tick: the models
that arrived decoded, the simulated handle and hand advanced and read, ``LeaderPipeline.step``
(rendering, the motion message) and the force commanded. Printed per run: each tick's mean and
median [µs] and the share of it the simulated parts take (the world; the hand), which a real
rig replaces, so the pipeline's share alone is what the same work costs on hardware; and each
median as a multiple of ``bench/bench_nima.py``'s nima+memory rendering tick on this host, so
that hosts can be compared. Nothing is asserted.
"""

from __future__ import annotations

import shared  # noqa: F401  (one BLAS thread, as in the services)
import argparse
import contextlib
import io
import statistics
import sys
import time
from pathlib import Path

from follower.pipeline import FollowerPipeline, follower_config_for
from follower.tip_force import NominalCompensation
from follower.world import SurgicalWorld, WorldConfig
from follower.zeroing import ZeroingConfig, with_zeroing
from leader.devices.sim import HandConfig, SimDeviceConfig, SimHapticDevice, SimOperatorHand
from leader.pipeline import LeaderConfig, LeaderPipeline
from nima_app.scenario import PegTransfer
from shared import protocol


def run(ticks: int) -> dict[str, list[float]]:
    """Per tick [s]: the follower's work, its world's part, the leader's work, its hand's part."""
    cfg = WorldConfig()
    world = SurgicalWorld(cfg, seed=0)
    extractor = with_zeroing(NominalCompensation(cfg.tool_mass_kg, cfg.trocar), ZeroingConfig(), 1.0 / cfg.rate_hz)
    follower = FollowerPipeline(follower_config_for("nima", home_tip_m=cfg.home_tip_m), extractor,
                                stamp_ns=protocol.WallStamps(), background=True)
    device = SimHapticDevice(SimDeviceConfig(), SimOperatorHand(HandConfig(), PegTransfer().path))
    leader = LeaderPipeline(LeaderConfig(), stamp_ns=protocol.WallStamps())
    device.connect()
    out: dict[str, list[float]] = {"follower": [], "world": [], "leader": [], "hand": []}
    models: list[bytes] = []
    try:
        for tick in range(ticks):
            t = tick * 1e-3
            t0 = time.perf_counter()
            for payload in models:
                leader.on_impedance(t, payload)
            t_hand = time.perf_counter()
            device.step(1e-3)
            state = device.read()
            hand_s = time.perf_counter() - t_hand
            force, motion = leader.step(t, state)
            device.command(force)
            t1 = time.perf_counter()
            if motion is not None:
                follower.on_motion(t, motion)
            models, world_s = [], 0.0
            for _ in range(round(cfg.rate_hz / 1000.0)):
                target = follower.robot_target(world.t_s)
                tw = time.perf_counter()
                world.command_tip(target)
                world.set_grip(follower.grip)
                world.step()
                raw, robot = world.read_sensor()
                world_s += time.perf_counter() - tw
                models += [payload for kind, payload in follower.step(world.t_s, raw, robot) if kind == "impedance"]
            t2 = time.perf_counter()
            if tick >= 1000:  # after the tare and the first models
                out["leader"].append(t1 - t0)
                out["hand"].append(hand_s)
                out["follower"].append(t2 - t1)
                out["world"].append(world_s)
    finally:
        follower.close()
    return out


def render_tick_us() -> float:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import bench_nima

    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        bench_nima.bench_render(20000, "nima+memory")
    return float(text.getvalue().split("median ")[1].split(" us")[0])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ticks", type=int, default=6000, help="ticks per run (default 6000; the first 1000 are not counted)")
    parser.add_argument("--repeat", type=int, default=3, help="runs (default 3)")
    args = parser.parse_args(argv)
    tick_us = render_tick_us()
    print(f"host: nima+memory rendering tick {tick_us:.1f} us (median, bench/bench_nima.py)")
    for _ in range(args.repeat):
        r = run(args.ticks)
        mean = {k: 1e6 * statistics.fmean(v) for k, v in r.items()}
        med = {k: 1e6 * statistics.median(v) for k, v in r.items()}
        print(f"follower tick mean {mean['follower']:6.1f} us, median {med['follower']:6.1f} us ({med['follower'] / tick_us:4.1f} render ticks); "
              f"the world {mean['world'] / mean['follower']:.0%} of it   |   leader tick mean {mean['leader']:6.1f} us, "
              f"median {med['leader']:6.1f} us ({med['leader'] / tick_us:4.1f} render ticks); the hand {mean['hand'] / mean['leader']:.0%} of it")


if __name__ == "__main__":
    main()
