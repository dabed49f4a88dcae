"""Cost of one tip-force extractor prediction: numpy (what the follower runs) vs torch eager.

    python bench/bench_tfe.py [--samples 20000] [--layers 11] [--units 64]

The thesis' network (7 → 11 × 64 ReLU → 3), random weights, exported once to the numpy
format; both forward passes run interleaved in the same process on the same inputs, one
sample per call (as in the follower's 2 kHz loop, a 500 µs period). Torch runs eager, single
threaded, under ``torch.inference_mode`` with the input tensor made per call (as a loop would
have to). The ratio is what to read; the microseconds are for this machine. Timings are
printed, never asserted.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=10_000, help="predictions per backend and round")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--layers", type=int, default=11)
    ap.add_argument("--units", type=int, default=64)
    args = ap.parse_args(argv)

    import torch

    from follower.tfe.inference import NumpyTFE
    from follower.tfe.network import TFEConfig, TFEModule, build_mlp, export_params

    torch.set_num_threads(1)
    torch.manual_seed(0)
    config = TFEConfig(hidden_layers=args.layers, hidden_units=args.units)
    rng = np.random.default_rng(0)
    x = np.hstack([rng.normal(0, 2, (args.samples, 3)), rng.normal(size=(args.samples, 4))])
    x[:, 3:] /= np.linalg.norm(x[:, 3:], axis=1, keepdims=True)
    model = TFEModule(build_mlp(config), x.mean(0), x.std(0), np.zeros(3), np.ones(3)).eval()
    tfe = NumpyTFE(export_params(model, config))

    def run_numpy() -> float:
        t0 = time.perf_counter()
        for xi in x:
            tfe.predict(xi)
        return (time.perf_counter() - t0) / len(x) * 1e6

    def run_torch() -> float:
        t0 = time.perf_counter()
        with torch.inference_mode():
            for xi in x:
                model(torch.from_numpy(xi).float()).numpy()
        return (time.perf_counter() - t0) / len(x) * 1e6

    # Same answers first (float32 torch vs float64 numpy).
    with torch.inference_mode():
        ref = model(torch.from_numpy(x[:200]).float()).double().numpy()
    got = np.array([tfe.predict(xi) for xi in x[:200]])
    rel = float(np.max(np.abs(got - ref)) / np.max(np.abs(ref)))

    run_numpy(), run_torch()  # warm-up
    t_np, t_torch = [], []
    for _ in range(args.rounds):
        t_np.append(run_numpy())
        t_torch.append(run_torch())
    med_np, med_torch = statistics.median(t_np), statistics.median(t_torch)
    print(f"TFE 7 → {args.layers} × {args.units} ReLU → 3, {args.samples} single-sample predictions × {args.rounds} rounds")
    print(f"  numpy / torch max relative difference: {rel:.2e}")
    print(f"  numpy  (NumpyTFE.predict):  median {med_np:7.2f} µs/sample  (rounds {', '.join(f'{t:.1f}' for t in t_np)})")
    print(f"  torch  eager, 1 thread:     median {med_torch:7.2f} µs/sample  (rounds {', '.join(f'{t:.1f}' for t in t_torch)})")
    print(f"  torch / numpy: {med_torch / med_np:.1f}×; numpy uses {med_np / 500 * 100:.1f} % of a 2 kHz period")


if __name__ == "__main__":
    main()
