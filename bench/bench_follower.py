"""The follower pipeline's cost per 2 kHz sensor sample, against its 500 µs budget.

    python bench/bench_follower.py [--tfe MODEL.npz] [--seconds 6]

Drives the simulated arm into the tissue and back (commands as the leader would send them) and
times ``FollowerPipeline.step`` alone — tip-force extraction, the sample's motion basis, and
every 20th sample the identification, change rule and encoding of a model, within the sample
as in the lab — with the simulated rig's default extractor (the shipped temporal TFE with the
offset's zeroing, as the follower builds it), beside the nominal compensation in the same run
(the ratio is the extractor's cost) and, given a model, that file's network. Printed, never
asserted.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from follower.pipeline import FollowerPipeline, follower_config_for
from follower.service import FollowerServiceConfig, make_extractor
from follower.tip_force import NominalCompensation
from follower.world import SurgicalWorld, WorldConfig
from follower.zeroing import ZeroingConfig, with_zeroing
from shared import protocol

BUDGET_US = 500.0


def run(extractor_name: str, extractor, seconds: float) -> np.ndarray:
    cfg = WorldConfig()
    world = SurgicalWorld(cfg, seed=0)
    pipe = FollowerPipeline(follower_config_for("nima", home_tip_m=cfg.home_tip_m), extractor)
    costs = []
    n = int(seconds * cfg.rate_hz)
    for k in range(n):
        t = (k + 1) / cfg.rate_hz
        if k % 2 == 0:  # a 1 kHz motion command: press 0..6 mm at 0.5 Hz
            depth = 0.003 * (1 - np.cos(np.pi * t))
            msg = protocol.MotionMsg(seq=k // 2, stamp_ns=int(t * 1e9), pos_m=(0.0, 0.0, -0.010 - depth), vel_m_s=(0.0, 0.0, 0.0),
                                     quat_wxyz=(1.0, 0.0, 0.0, 0.0), grip=0.0, clutch=False, held=True)
            pipe.on_motion(t, protocol.encode(msg))
        world.command_tip(pipe.robot_target(t))
        world.step()
        raw, robot = world.read_sensor()
        t0 = time.perf_counter_ns()
        pipe.step(world.t_s, raw, robot)
        costs.append((time.perf_counter_ns() - t0) / 1e3)
    c = np.array(costs[int(0.5 * cfg.rate_hz):])  # after the tare
    print(f"{extractor_name:8s} per sample: mean {c.mean():6.1f} µs, median {np.median(c):6.1f} µs, p99 {np.percentile(c, 99):7.1f} µs, "
          f"max {c.max():7.1f} µs; mean is {c.mean() / BUDGET_US:.0%} of the {BUDGET_US:.0f} µs budget")
    return c


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tfe", help="a file from nima train-tfe (the temporal TFE, the thesis' network or the physics baseline)")
    parser.add_argument("--seconds", type=float, default=6.0)
    args = parser.parse_args()
    cfg = WorldConfig()
    default = run("default", with_zeroing(make_extractor(FollowerServiceConfig()), ZeroingConfig(), 1.0 / cfg.rate_hz), args.seconds)
    nominal = run("nominal", NominalCompensation(cfg.tool_mass_kg, cfg.trocar), args.seconds)
    print(f"default / nominal: mean {default.mean() / nominal.mean():.2f} x, median {np.median(default) / np.median(nominal):.2f} x")
    if args.tfe:
        from follower.tfe.extractor import load_extractor

        run("tfe", load_extractor(args.tfe), args.seconds)


if __name__ == "__main__":
    main()
