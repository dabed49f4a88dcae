"""Cost of NIMA on this machine: identification updates and the rendering tick.

    python bench/bench_nima.py [--updates 400] [--ticks 20000]

1. One identification update for 3 axes × 5 orders — add the newest sample(s), drop the
   oldest, solve every order, score and choose — with the sliding sufficient statistics,
   against a naive refit that builds the window's features from scratch and solves each
   (axis, order) with ``numpy.linalg.lstsq``, the same selection (BIC) on top. Both run
   interleaved in the same process on the same samples; the ratio is what to read, the
   microseconds are for this machine.
   Measured per sample (identification at the sensor's rate) and per 10 ms burst of 20
   samples (a model at 100 Hz, as the follower publishes).
2. One 100 Hz model of each ``IdentifyConfig.model`` (20 new samples, then the model), the
   long-memory layers against the window alone, interleaved: the ratio is the layer's cost;
   beside it the change rule and the message's encoding, which the follower's identification
   process runs for every window too. Then what the compiled kernels cost a process that
   imports them: compiling into an empty cache, and loading from it.
3. One rendering tick of the leader (motion basis, model evaluation, gate, fade, limits),
   against the 1 ms period of a 1 kHz haptic loop, for the window alone and with the law.

Timings are printed, never asserted: these machines are noisy.
"""

from __future__ import annotations

import shared  # noqa: F401  (one BLAS thread, as in the services)
import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from follower.world import synthesize
from shared import protocol
from shared.motion import increment_basis, kinematics
from shared.nima import MAX_ORDER, N_QUANTITIES, ForceRenderer, IdentifyConfig, Identifier, ModelKind, Selection, augmented_state, leader_basis, perceptibly_different
from shared.nima.layers import ContactModelIdentifier


def naive_identify(motion: np.ndarray, force: np.ndarray, reference: np.ndarray, config: IdentifyConfig, n_holdout: int) -> list[int]:
    """Per-update refit from scratch: features of the whole window, lstsq per axis and order,
    the configured selection on top."""
    basis = motion.copy()
    basis[:, 0, :] -= reference
    scaled = np.swapaxes(basis / np.asarray(config.feature_scale)[None, :, None], 1, 2)  # (n, axes, q)
    phi = augmented_state(scaled, MAX_ORDER)
    n = len(phi)
    train, hold = slice(0, n - n_holdout), slice(n - n_holdout, n)
    chosen = []
    for i in range(3):
        scores = []
        for order in config.orders:
            k = N_QUANTITIES * order
            m_full = np.linalg.lstsq(phi[:, i, :k], force[:, i], rcond=None)[0]  # the model to send
            if config.selection is Selection.HOLDOUT:
                m_train = np.linalg.lstsq(phi[train, i, :k], force[train, i], rcond=None)[0]
                scores.append(float(np.sum((phi[hold, i, :k] @ m_train - force[hold, i]) ** 2)))
            else:
                rss = float(np.sum((phi[:, i, :k] @ m_full - force[:, i]) ** 2))
                scores.append(n * np.log(rss / n + 1e-300) + k * np.log(n))
        best = min(scores)
        chosen.append(config.orders[scores.index(best)])
    return chosen


def bench_identification(updates: int, blocks: int = 5, burst: int = 1, window_s: float = 0.3) -> None:
    """``burst`` samples enter (and as many leave) the window per update."""
    rec = synthesize(seed=0)
    kin = kinematics(rec.t_s, rec.pos_m, 30.0)
    config = IdentifyConfig(window_s=window_s)
    start = int(np.searchsorted(rec.t_s, 2.5))  # inside the contact phase
    idf = Identifier(config)
    warm = int(window_s * 2000) + 200
    idf.add_batch(rec.t_s[start - warm : start], kin[start - warm : start], rec.force_n[start - warm : start])
    n_window = int(round(config.window_s * 2000))
    n_holdout = int(round(config.holdout_s * 2000))
    sliding_us: list[float] = []
    naive_us: list[float] = []
    add_us: list[float] = []
    k = start
    per_block = max(updates // blocks, 1)
    for _ in range(blocks):
        first = k
        for _ in range(per_block):
            t0 = time.perf_counter_ns()
            idf.add_batch(rec.t_s[k : k + burst], kin[k : k + burst], rec.force_n[k : k + burst])
            t1 = time.perf_counter_ns()
            idf.identify()
            t2 = time.perf_counter_ns()
            add_us.append((t1 - t0) / 1e3)
            sliding_us.append((t2 - t0) / 1e3)
            k += burst
        for j in range(per_block):
            end = first + (j + 1) * burst
            window = slice(end - n_window, end)
            t0 = time.perf_counter_ns()
            naive_identify(kin[window], rec.force_n[window], idf.reference_pos_m, config, n_holdout)
            naive_us.append((time.perf_counter_ns() - t0) / 1e3)
    s, n, a = statistics.median(sliding_us), statistics.median(naive_us), statistics.median(add_us)
    print(f"identification update, 3 axes x 5 orders, {n_window}-sample window, {burst} new sample(s) per update "
          f"({len(sliding_us)} updates each, interleaved):")
    print(f"  sliding statistics   median {s:9.1f} us   (of which the statistics update: {a:.1f} us)")
    print(f"  naive refit (lstsq)  median {n:9.1f} us")
    print(f"  ratio naive/sliding  {n / s:9.1f} x")
    print(f"  statistics update alone vs naive refit: {n / a:.0f} x")


def bench_layers(updates: int) -> None:
    rec = synthesize(seed=0)
    kin = kinematics(rec.t_s, rec.pos_m, 30.0)
    kinds = [k.value for k in ModelKind]
    identifiers = {k: ContactModelIdentifier(IdentifyConfig(model=k)) for k in kinds}
    start = int(np.searchsorted(rec.t_s, 2.5))  # in contact
    for k, idf in identifiers.items():
        idf.add_batch(rec.t_s[:start], kin[:start], rec.force_n[:start])
    times: dict[str, list[float]] = {k: [] for k in kinds}
    change: dict[str, list[float]] = {k: [] for k in kinds}
    encode: dict[str, list[float]] = {k: [] for k in kinds}
    last: dict[str, object] = {k: None for k in kinds}
    for u in range(updates):
        sl = slice(start + 20 * u, start + 20 * (u + 1))
        for k, idf in identifiers.items():  # interleaved: the same load on each
            t0 = time.perf_counter()
            idf.add_batch(rec.t_s[sl], kin[sl], rec.force_n[sl])
            model, _ = idf.identify()
            t1 = time.perf_counter()
            perceptibly_different(model, last[k] or model)  # publish="change": is it worth sending?
            t2 = time.perf_counter()
            protocol.encode(protocol.impedance_msg(model, seq=u, stamp_ns=u + 1, window_end_ns=u))  # the message, in full
            times[k].append(t1 - t0)
            change[k].append(t2 - t1)
            encode[k].append(time.perf_counter() - t2)
            last[k] = model
    base = statistics.median(times["nima"])
    print(f"one 100 Hz model (20 new samples, then identify), {updates} updates in contact:")
    for k in kinds:
        med = statistics.median(times[k])
        whole = statistics.median([a + b + c for a, b, c in zip(times[k], change[k], encode[k])])
        print(f"  {k:12s} median {1e6 * med:9.1f} us   ratio to nima {med / base:5.1f} x   "
              f"change rule (publish=change) {1e6 * statistics.median(change[k]):7.1f} us   "
              f"encoding {1e6 * statistics.median(encode[k]):6.1f} us   all three {1e6 * whole:7.1f} us")


def bench_kernel_loading() -> None:
    """The compiled kernels' cost to a process that imports them: compiling them into an
    empty cache, then loading them from it, each in a fresh process (numba's import included,
    beside a process that imports numpy alone)."""
    code = "import time; t = time.perf_counter(); import {module}; print(time.perf_counter() - t)"

    def seconds(module: str, env: dict) -> float:
        done = subprocess.run([sys.executable, "-c", code.format(module=module)], env=env, capture_output=True,
                              text=True, check=True, cwd=Path(__file__).resolve().parents[1])
        return float(done.stdout.split()[-1])

    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        compiling = seconds("shared.nima.kernels", env)
        loading = statistics.median(seconds("shared.nima.kernels", env) for _ in range(3))
        numpy_alone = statistics.median(seconds("numpy", env) for _ in range(3))
    print(f"compiled kernels (shared.nima.kernels), imported in a fresh process: compiling {compiling:.2f} s, "
          f"from the cache {loading:.2f} s (numpy alone {numpy_alone:.2f} s)")


def render_tick_samples(ticks: int, kind: str = "nima") -> tuple[tuple[int, int, int], list[float]]:
    """The orders of the model rendered and each rendering tick [µs], sorted."""
    rec = synthesize(seed=0)
    kin = kinematics(rec.t_s, rec.pos_m, 30.0)
    inc = increment_basis(rec.t_s, kin, 0.3)
    idf = ContactModelIdentifier(IdentifyConfig(model=kind))
    stop = int(np.searchsorted(rec.t_s, 3.5))
    idf.add_batch(rec.t_s[:stop], kin[:stop], rec.force_n[:stop])
    model, _ = idf.identify()
    renderer = ForceRenderer()
    samples: list[float] = []
    for j in range(ticks):
        k = stop + (j % 2000)
        t0 = time.perf_counter_ns()
        basis = leader_basis(model, kin[k], inc[k])
        renderer.step(j * 1e-3, model, 0.01, basis, float(np.linalg.norm(kin[k, 1])), True)
        samples.append((time.perf_counter_ns() - t0) / 1e3)
    samples.sort()
    return model.orders, samples


def render_tick_median_us(ticks: int = 20000, kind: str = "nima+memory") -> float:
    """This host's median rendering tick [µs]: the scale other benches give their timings in."""
    _, samples = render_tick_samples(ticks, kind)
    return samples[len(samples) // 2]


def bench_render(ticks: int, kind: str = "nima") -> None:
    orders, samples = render_tick_samples(ticks, kind)
    med, p99 = samples[len(samples) // 2], samples[int(0.99 * len(samples))]
    print(f"rendering tick, {kind} (orders {orders}, {ticks} ticks):")
    print(f"  median {med:.1f} us, p99 {p99:.1f} us; share of a 1 kHz period: median {med / 1000:.1%}, p99 {p99 / 1000:.1%}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--updates", type=int, default=400, help="identification updates per method")
    parser.add_argument("--ticks", type=int, default=20000, help="rendering ticks")
    args = parser.parse_args(argv)
    bench_identification(args.updates, burst=1)
    bench_identification(args.updates, burst=20)  # 10 ms of 2 kHz samples per 100 Hz model
    bench_identification(args.updates, burst=20, window_s=1.0)  # the refit grows with the window
    bench_layers(max(args.updates // 4, 50))
    bench_kernel_loading()
    bench_render(args.ticks)
    bench_render(args.ticks, "nima+memory")


if __name__ == "__main__":
    main()
