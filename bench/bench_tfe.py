"""Cost of one tip-force extraction per sensor sample: the temporal TFE, the thesis' network as
the follower runs it (one compiled call), by numpy's products layer by layer, and in torch eager.

    python bench/bench_tfe.py [--samples 10000] [--rounds 5]

* thesis, numpy steps: 7 → 11 × 64 ReLU → 3, random weights exported to the numpy format, the
  input written and ``NumpyTFE.predict_input_numpy`` per sample (a numpy product per layer);
* thesis, compiled: the same network, one ``NumpyTFE.predict`` per sample (the compiled
  forward pass, ``follower.tfe.kernels.forward``);
* thesis, torch: the same network in torch eager, single threaded, under ``inference_mode``, the
  input tensor made per call (as a loop would have to);
* temporal: ``TFEExtractor.extract`` of a temporal TFE as ``nima train-tfe`` makes it (its
  members, 3 × 64 ReLU with a linear path each, random weights, averaged in one network): the
  feature vector from the sample and its history (``follower.tfe.features``), the forward pass
  and the turn into the world frame — all of what the follower pays per sample;
* shipped: the same for the shipped TFE (``follower/tfe/models/sim_temporal.npz``), with its
  tare subtracted and its weight tracking (the random samples here are rarely "free").

All run interleaved in the same process on the same samples, one call per sample, as in the
follower's 2 kHz loop (a 500 µs period). The ratios to the thesis' numpy steps are what to read;
the microseconds are for this machine. Timings are printed, never asserted.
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
    args = ap.parse_args(argv)

    import torch

    from follower.tfe.extractor import TFEExtractor
    from follower.tfe.features import HistorySpec
    from follower.tfe.inference import NumpyTFE, ensemble_params
    from follower.tfe.network import SkipMLP, TFEConfig, TFEModule, build_mlp, export_params
    from nima_app.train_tfe import TEMPORAL_MEMBERS

    torch.set_num_threads(1)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    n = args.samples
    raw = rng.normal(0, 2, (n, 3))
    quat = rng.normal(size=(n, 4)) * 0.05 + np.array([1.0, 0.0, 0.0, 0.0])
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    vel = rng.normal(0, 0.01, (n, 3))
    pos = np.cumsum(vel, axis=0) / 2000.0
    x = np.hstack([raw, quat])

    thesis_cfg = TFEConfig()
    thesis = TFEModule(build_mlp(thesis_cfg), x.mean(0), x.std(0), np.zeros(3), np.ones(3)).eval()
    thesis_np = NumpyTFE(export_params(thesis, thesis_cfg))
    spec = HistorySpec()
    temporal_cfg = TFEConfig(hidden_layers=3, linear_skip=True, members=TEMPORAL_MEMBERS)
    members = [TFEModule(SkipMLP(build_mlp(temporal_cfg, spec.width), torch.nn.Linear(spec.width, 3, bias=False)),
                         np.zeros(spec.width), np.ones(spec.width), np.zeros(3), np.ones(3)).eval()
               for _ in range(temporal_cfg.members)]
    temporal_extractor = TFEExtractor(NumpyTFE(ensemble_params([export_params(m, temporal_cfg, spec) for m in members])))
    from follower.tfe.extractor import load_extractor

    shipped = load_extractor()  # the simulated rig's default: tared, and its weight learnt while free
    for k in range(400):
        shipped.add_tare_sample(raw[k], quat[k])
    shipped.finish_tare()

    def run_thesis_steps() -> float:
        buffer, steps = thesis_np.input, thesis_np.predict_input_numpy
        t0 = time.perf_counter()
        for xi in x:
            buffer[:] = xi
            steps()
        return (time.perf_counter() - t0) / n * 1e6

    def run_thesis_compiled() -> float:
        t0 = time.perf_counter()
        for xi in x:
            thesis_np.predict(xi)
        return (time.perf_counter() - t0) / n * 1e6

    def run_thesis_torch() -> float:
        t0 = time.perf_counter()
        with torch.inference_mode():
            for xi in x:
                thesis(torch.from_numpy(xi).float()).numpy()
        return (time.perf_counter() - t0) / n * 1e6

    def per_sample_us(extractor) -> float:
        extract = extractor.extract
        t0 = time.perf_counter()
        for k in range(n):
            extract(raw[k], quat[k], vel[k], pos[k])
        return (time.perf_counter() - t0) / n * 1e6

    def run_temporal() -> float:
        return per_sample_us(temporal_extractor)

    # Same answers first (float32 torch vs float64 numpy).
    with torch.inference_mode():
        ref = thesis(torch.from_numpy(x[:200]).float()).double().numpy()
    got = np.array([thesis_np.predict(xi) for xi in x[:200]])
    rel = float(np.max(np.abs(got - ref)) / np.max(np.abs(ref)))

    def run_shipped() -> float:
        return per_sample_us(shipped)

    runs = {"thesis, numpy steps": run_thesis_steps, "thesis, compiled": run_thesis_compiled,
            "thesis, torch eager": run_thesis_torch, "temporal, extract": run_temporal, "shipped, extract": run_shipped}
    for run in runs.values():  # warm-up
        run()
    times: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(args.rounds):
        for name, run in runs.items():
            times[name].append(run())
    medians = {name: statistics.median(t) for name, t in times.items()}
    base = medians["thesis, numpy steps"]
    print(f"{n} single-sample extractions × {args.rounds} rounds; thesis numpy / torch max relative difference {rel:.2e}")
    print(f"temporal TFE: {spec.width} features ({len(spec.lags_s)} windows, {len(spec.play_widths_m)} play widths) "
          f"→ {temporal_cfg.members} × ({temporal_cfg.hidden_layers} × {temporal_cfg.hidden_units} ReLU + linear path), "
          f"averaged → 3")
    for name, value in medians.items():
        rounds = ", ".join(f"{t:.1f}" for t in times[name])
        print(f"  {name:<20} median {value:7.2f} µs/sample  {value / base:5.2f} × thesis numpy steps  "
              f"{value / 500 * 100:4.1f} % of a 2 kHz period  (rounds {rounds})")


if __name__ == "__main__":
    main()
