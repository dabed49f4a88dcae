"""The services' 1 kHz loops with and without their isolation, on a quiet host and beside a busy
process, run in turn on this machine.

    python bench/bench_isolation.py [--seconds 8] [--arms left] [--repeat 1]

Each case is one ``nima demo``-style run (``nima_app.services_demo.run_arms``: a follower and a
leader per arm, processes over zenoh on loopback, the peg-transfer task):

* ``isolated``, the services' defaults: each loop thread under SCHED_FIFO (where the kernel
  permits it), a 0.2 ms GIL switch interval, the collector frozen, the cores kept out of deep
  idle states while the loops run, and the follower's identification in a process of its own
  (``follower.model_worker``);
* ``plain``: the ordinary scheduler, Python's 5 ms switch interval, the collector as it is, the
  idle states left alone, and identification inside the follower's loop
  (``--set identification=inline``).

Both receive the control streams through zenoh's ring channels (``RingSubscriber``), which have
no switch. Loads: ``quiet``, and ``busy``: a process spinning on core 1 all through the run.
Printed per loop: achieved rate, period p99 and max, the share of ticks late by over 10 % of a
period, the mean work per tick (``TickBudget``), and NIMA's contact error; then, per load, the
isolated run's p99 and late share as ratios to the plain run's. Timings are printed, never
asserted: these machines are noisy, so compare the ratios of one run.
"""

from __future__ import annotations

import shared  # noqa: F401  (one BLAS thread, as in the services)
import argparse
import multiprocessing
import os
import tempfile
from pathlib import Path

from nima_app.services_demo import run_arms, summarize

PLAIN_REALTIME = ("--set", "realtime.priority=0", "--set", "realtime.switch_interval_s=0.005", "--set", "realtime.freeze_gc=false",
                  "--set", "realtime.cpu_latency_us=2000000")  # 2 s: no idle state is ruled out
CASES = {
    "isolated": ((), ()),
    "plain": ((*PLAIN_REALTIME, "--set", "identification=inline"), PLAIN_REALTIME),
}


def _busy(stop) -> None:
    try:
        os.sched_setaffinity(0, {1 % os.cpu_count()})
    except (AttributeError, OSError):
        pass
    while not stop.is_set():
        pass


def run_case(case: str, load: str, arms: tuple[str, ...], seconds: float) -> dict:
    follower_extra, leader_extra = CASES[case]
    stop = multiprocessing.Event()
    busy = multiprocessing.Process(target=_busy, args=(stop,), daemon=True) if load == "busy" else None
    if busy is not None:
        busy.start()
    try:
        results = run_arms(Path(tempfile.mkdtemp(prefix="bench_isolation_")), arms, seconds, "nima", 0,
                           follower_extra=follower_extra, leader_extra=leader_extra, timeout_s=seconds + 120)
    finally:
        stop.set()
        if busy is not None:
            busy.join()
    out = {}
    for arm, result in results.items():
        summary = summarize(result, seconds)
        for side in ("leader", "follower"):
            loop, budget = result[side]["loop"], result[side].get("tick_budget", {})
            out[f"{arm} {side}"] = {"rate_hz": loop["rate_hz"], "p99_ms": loop["period_p99_ms"], "max_ms": loop["period_max_ms"],
                                    "late_pct": 100.0 * loop["late_ticks"] / max(loop["ticks"], 1),
                                    "work_ms": budget.get("work_mean_ms", float("nan")),
                                    "contact_n": summary["render"]["contact"]["mae_n"] if side == "leader" else None,
                                    "scheduler": result[side].get("realtime", {}).get("scheduler", "?")}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=8.0, help="task seconds per case (default 8)")
    parser.add_argument("--arms", default="left", help="comma-separated arm names (default left)")
    parser.add_argument("--repeat", type=int, default=1, help="rounds of all cases, interleaved (default 1)")
    args = parser.parse_args()
    arms = tuple(a for a in args.arms.split(",") if a)
    print(f"{len(arms)} arm(s), {args.seconds:g} s of peg transfer per case, this machine ({os.cpu_count()} cores)")
    print(f"{'load':6s} {'case':9s} {'loop':15s} {'sched':6s} {'Hz':>6s} {'p99 ms':>7s} {'max ms':>7s} {'late %':>7s} "
          f"{'work ms':>8s} {'contact N':>10s}")
    rows: dict[tuple[str, str], list[dict]] = {}
    for _ in range(args.repeat):
        for load in ("quiet", "busy"):
            for case in CASES:
                result = run_case(case, load, arms, args.seconds)
                rows.setdefault((load, case), []).append(result)
                for loop, r in result.items():
                    contact = f"{r['contact_n']:10.3f}" if r["contact_n"] is not None else f"{'':10s}"
                    print(f"{load:6s} {case:9s} {loop:15s} {r['scheduler']:6s} {r['rate_hz']:6.0f} {r['p99_ms']:7.3f} "
                          f"{r['max_ms']:7.1f} {r['late_pct']:7.2f} {r['work_ms']:8.3f} {contact}", flush=True)
    print("\nisolated / plain, same load (mean over rounds):")
    for load in ("quiet", "busy"):
        iso, plain = rows[(load, "isolated")], rows[(load, "plain")]
        for loop in iso[0]:
            p99 = sum(r[loop]["p99_ms"] for r in iso) / sum(r[loop]["p99_ms"] for r in plain)
            late_iso, late_plain = (sum(r[loop]["late_pct"] for r in rs) / len(rs) for rs in (iso, plain))
            late = f"{late_iso / late_plain:.2f}" if late_plain > 0 else "-"
            print(f"  {load:6s} {loop:15s} p99 {p99:5.2f} x   late ticks {late} x  ({late_iso:.2f} % vs {late_plain:.2f} %)")


if __name__ == "__main__":
    main()
