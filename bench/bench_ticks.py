"""One 1 kHz tick of each service's work, in one process, beside this host's rendering tick.

    python bench/bench_ticks.py [--ticks 6000] [--repeat 3]

The follower's tick as its service runs it on the simulated rig: the newest motion command
decoded and applied, then two 2 kHz sensor samples, each the arm's bounded target, the
simulated world's step and sensor reading, and ``FollowerPipeline.step`` (tip force from the
default extractor, the shipped temporal TFE; motion basis; identification in its own process,
as in the service). The leader's tick: the models
that arrived decoded, the simulated handle and hand advanced and read, ``LeaderPipeline.step``
(rendering, the motion message) and the force commanded. Printed per run: each tick's mean and
median [µs] and the share of it the simulated parts take (the world; the hand), which a real
rig replaces, so the pipeline's share alone is what the same work costs on hardware; each
median as a multiple of ``bench/bench_nima.py``'s nima+memory rendering tick on this host, so
that hosts can be compared; and where each tick goes, section by section (``SECTIONS``, means).
Nothing is asserted.
"""

from __future__ import annotations

import shared  # noqa: F401  (one BLAS thread, as in the services)
import argparse
import statistics
import sys
import time
from pathlib import Path

from follower.pipeline import FollowerPipeline, follower_config_for
from follower.service import FollowerServiceConfig, make_extractor
from follower.world import SurgicalWorld, WorldConfig
from follower.zeroing import ZeroingConfig, with_zeroing
from leader.devices.sim import HandConfig, SimDeviceConfig, SimHapticDevice, SimOperatorHand
from leader.pipeline import LeaderConfig, LeaderPipeline
from nima_app.scenario import PegTransfer
from shared import protocol


SECTIONS = {
    "leader": ("models in (decode, apply)", "the simulated handle and hand", "rendering and the motion message"),
    "follower": ("the newest command in", "the arm's bounded target", "the simulated world and sensor",
                 "the pipeline (identification in its own process)"),
}
"""Where each service's tick goes, in the order the tick runs them; the simulated parts are what
a real rig replaces."""
SIMULATED = ("the simulated handle and hand", "the simulated world and sensor")


def run(ticks: int) -> dict[str, list[float]]:
    """Per tick [s], after the first 1000 (the tare and the first models): each of ``SECTIONS``."""
    cfg = WorldConfig()
    world = SurgicalWorld(cfg, seed=0)
    extractor = with_zeroing(make_extractor(FollowerServiceConfig()), ZeroingConfig(), 1.0 / cfg.rate_hz)  # the default
    follower = FollowerPipeline(follower_config_for("nima", home_tip_m=cfg.home_tip_m), extractor,
                                stamp_ns=protocol.WallStamps(), background=True)
    device = SimHapticDevice(SimDeviceConfig(), SimOperatorHand(HandConfig(), PegTransfer().path))
    leader = LeaderPipeline(LeaderConfig(), stamp_ns=protocol.WallStamps())
    device.connect()
    names = SECTIONS["leader"] + SECTIONS["follower"]
    out: dict[str, list[float]] = {name: [] for name in names}
    models: list[bytes] = []
    clock = time.perf_counter
    try:
        for tick in range(ticks):
            t = tick * 1e-3
            t0 = clock()
            for payload in models:
                leader.on_impedance(t, payload)
            t1 = clock()
            device.step(1e-3)
            state = device.read()
            t2 = clock()
            force, motion = leader.step(t, state)
            device.command(force)
            t3 = clock()
            if motion is not None:
                follower.on_motion(t, motion)
            t4 = clock()
            models, target_s, world_s, pipeline_s = [], 0.0, 0.0, 0.0
            for _ in range(round(cfg.rate_hz / 1000.0)):
                s0 = clock()
                target = follower.robot_target(world.t_s)
                s1 = clock()
                world.command_tip(target)
                world.set_grip(follower.grip)
                world.step()
                raw, robot = world.read_sensor()
                s2 = clock()
                models += [payload for kind, payload in follower.step(world.t_s, raw, robot) if kind == "impedance"]
                s3 = clock()
                target_s, world_s, pipeline_s = target_s + s1 - s0, world_s + s2 - s1, pipeline_s + s3 - s2
            if tick >= 1000:
                for name, value in zip(names, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, target_s, world_s, pipeline_s)):
                    out[name].append(value)
    finally:
        follower.close()
    return out


def tick_totals(sections: dict[str, list[float]], service: str) -> list[float]:
    """Each tick's whole work [s] for ``service`` ("leader" or "follower")."""
    return [sum(parts) for parts in zip(*(sections[name] for name in SECTIONS[service]))]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ticks", type=int, default=6000, help="ticks per run (default 6000; the first 1000 are not counted)")
    parser.add_argument("--repeat", type=int, default=3, help="runs (default 3)")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import bench_nima

    tick_us = bench_nima.render_tick_median_us(20000)
    print(f"host: nima+memory rendering tick {tick_us:.1f} us (median, bench/bench_nima.py)")
    for _ in range(args.repeat):
        r = run(args.ticks)
        line = []
        for service in ("follower", "leader"):
            total = tick_totals(r, service)
            mean, med = 1e6 * statistics.fmean(total), 1e6 * statistics.median(total)
            sim = sum(statistics.fmean(r[name]) for name in SECTIONS[service] if name in SIMULATED)
            line.append(f"{service} tick mean {mean:6.1f} us, median {med:6.1f} us ({med / tick_us:4.1f} render ticks); "
                        f"the simulated part {1e6 * sim / mean:.0%} of it")
        print("   |   ".join(line))
        for service in ("follower", "leader"):
            for name in SECTIONS[service]:
                print(f"    {service:8s} {name:50s} mean {1e6 * statistics.fmean(r[name]):6.1f} us")


if __name__ == "__main__":
    main()
