"""Where a 1 kHz haptic loop's time goes on this machine, and what keeps it on time.

    python bench/bench_loop.py [--seconds 4]

A loop paced by ``shared.realtime.LoopClock`` at 1 kHz does a tick's work (one leader render,
about 15 µs) while the process also does what the services do beside the loop: a thread that
decodes messages and runs Python for a few ms at a time while holding the GIL (zenoh callbacks,
msgpack, the recorder). Each wait strategy runs under each load, interleaved in one run:

* ``sleep``: sleep to each deadline, nothing else;
* ``spin``: sleep to 0.3 ms before the deadline, then poll the clock;
* ``spin+switch``: the same, with ``sys.setswitchinterval(0.0002)``, so that a thread holding
  the GIL hands it over after 0.2 ms instead of 5 ms;
* ``spin+switch+gc``: the same, with the garbage collector frozen and off during the loop;
* ``fifo``: the services' ``RealtimeLoop`` without its idle-state request: SCHED_FIFO priority
  40 (where the kernel permits it), the 0.2 ms switch interval, the collector frozen; sleeping;
* ``fifo+idle``: the services' default, the same with the cores held out of deep idle states
  (PM QoS, ``/dev/cpu_dma_latency``).

Loads: ``quiet`` (the loop alone), ``gil`` (the Python thread beside it), ``gil+busy`` (and a
busy process spinning on the other core). Printed: period p50/p99/max, the share of ticks late
by over 10 % of a period, and each p99 as a ratio to ``sleep`` under the same load. Timings are
printed, never asserted: these machines are noisy, so compare the ratios of one run.
"""

from __future__ import annotations

import shared  # noqa: F401  (one BLAS thread, as in the services)
import argparse
import gc
import multiprocessing
import sys
import threading
import time

import numpy as np

from shared import protocol
from shared.realtime import LoopClock, RealtimeConfig, RealtimeLoop


def _busy(stop) -> None:
    while not stop.is_set():
        pass


def _gil_holder(stop: threading.Event, chunk_s: float) -> None:
    """Decode and re-encode messages in pure Python for ``chunk_s`` at a time, then sleep 1 ms:
    a callback thread that holds the GIL for a while (what a burst of samples or a recorder
    flush does)."""
    axis = protocol.AxisModel(order=5, params=[0.1] * 15, support_lo=(-1e-3, -1e-2, -0.1), support_hi=(1e-3, 1e-2, 0.1),
                              force_lo_n=-1.0, force_hi_n=1.0, fit_rmse_n=0.01)
    data = protocol.encode(protocol.ImpedanceMsg(seq=1, stamp_ns=10, window_end_ns=5, window_s=0.3, motion_def="increment",
                                                 increment_s=0.3, reference_pos_m=(0.0, 0.0, 0.0),
                                                 feature_scale=(1e-3, 1e-2, 1e-1), axes=(axis, axis, axis)))
    while not stop.is_set():
        end = time.perf_counter() + chunk_s
        while time.perf_counter() < end:
            protocol.encode(protocol.decode(data))
        time.sleep(0.001)


def run(strategy: str, load: str, seconds: float) -> np.ndarray:
    switch = sys.getswitchinterval()
    stop = threading.Event()
    threads, procs = [], []
    if load.startswith("gil"):
        threads.append(threading.Thread(target=_gil_holder, args=(stop, 0.003), daemon=True))
    if load.endswith("busy"):
        pstop = multiprocessing.Event()
        procs.append((multiprocessing.Process(target=_busy, args=(pstop,), daemon=True), pstop))
    for t in threads:
        t.start()
    for p, _ in procs:
        p.start()
    if "switch" in strategy:
        sys.setswitchinterval(0.0002)
    if "gc" in strategy:
        gc.collect()
        gc.freeze()
        gc.disable()
    work = np.random.default_rng(0).normal(size=(3, 15))
    clock = LoopClock(1e-3, spin_s=0.0003 if strategy.startswith("spin") else 0.0)
    realtime = RealtimeLoop(RealtimeConfig(cpu_latency_us=0 if strategy == "fifo+idle" else None)) if strategy.startswith("fifo") else None
    try:
        if realtime is not None:
            granted = realtime.apply()
            if granted["refused"]:
                print(f"  ({strategy}: refused {'; '.join(granted['refused'])})")
        end = seconds
        while clock.wait() < end:
            np.tanh(work @ work.T).sum()  # about a render's worth of numpy
    finally:
        if realtime is not None:
            realtime.restore()
        stop.set()
        for p, pstop in procs:
            pstop.set()
            p.join()
        for t in threads:
            t.join()
        sys.setswitchinterval(switch)
        if "gc" in strategy:
            gc.enable()
            gc.unfreeze()
    return clock.periods_s * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=4.0, help="seconds per strategy and load (default 4)")
    args = parser.parse_args()
    strategies = ("sleep", "spin", "spin+switch", "spin+switch+gc", "fifo", "fifo+idle")
    loads = ("quiet", "gil", "gil+busy")
    print(f"1 kHz loop, {args.seconds:g} s per case, this machine ({multiprocessing.cpu_count()} cores)")
    print(f"{'load':10s} {'strategy':16s} {'p50 ms':>7s} {'p99 ms':>7s} {'max ms':>7s} {'late %':>7s} {'p99 / sleep':>12s}")
    for load in loads:
        base = None
        for strategy in strategies:
            periods = run(strategy, load, args.seconds)
            p50, p99, mx = np.percentile(periods, 50), np.percentile(periods, 99), periods.max()
            late = 100.0 * np.mean(periods > 1.1)
            base = base or p99
            print(f"{load:10s} {strategy:16s} {p50:7.3f} {p99:7.3f} {mx:7.2f} {late:7.2f} {p99 / base:12.2f}")


if __name__ == "__main__":
    main()
