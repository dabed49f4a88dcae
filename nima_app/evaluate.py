"""``nima eval``: NIMA, IMA and DFR through the same scenario at each delay, in the lab.

Errors compare the force rendered at the leader at time t with the force measured at the
follower for the same motion, i.e. when the command sent at t has arrived (t + one-way delay):
the thesis' DFR ground truth. They are also given against the world's noise-free tip force at
that time. Delays are round trips; each direction gets half.

``stable`` means the rendered force stayed within 1.2 × the largest true tip force of the run
and spent less than 50 ms at the device's force limit: a loop that rings or runs away does
neither.
"""

from __future__ import annotations

import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np

from follower.world import WorldConfig
from nima_app.lab import LabConfig, LabRun, run_lab
from nima_app.metrics import KICKBACK_LEVEL_N
from nima_app.scenario import PHASES, SCENARIOS

METHODS = ("nima", "ima", "dfr")
SATURATION_LIMIT_S = 0.05
STABLE_FORCE_RATIO = 1.2


def aligned(run: LabRun, series: np.ndarray, one_way_s: float) -> np.ndarray:
    """A follower series (2 kHz) at each leader time + the one-way delay."""
    t = run.leader_t_s + one_way_s
    return np.column_stack([np.interp(t, run.follower_t_s, series[:, i]) for i in range(series.shape[1])])


def _stats(err: np.ndarray) -> dict:
    if err.size == 0:
        return {"mae_n": None, "sd_n": None}
    return {"mae_n": float(np.mean(err)), "sd_n": float(np.std(err))}


def phase_errors(run: LabRun, reference: np.ndarray, phase: np.ndarray) -> dict:
    err = np.linalg.norm(run.rendered_n - reference, axis=1)
    out = {name: _stats(err[phase == i]) for i, name in enumerate(PHASES)}
    out["all"] = _stats(err)
    return out


def kickback_after(run: LabRun, release_s: float) -> dict:
    """Rendered force after the hand lets go: peak, time until it stays below 0.05 N, and the
    largest change in one tick (including the drop at the release itself: the presence gate
    removes the force within a tick on purpose, a bounded fall of at most 8000 N/s)."""
    after = run.leader_t_s >= release_s
    magnitude = np.linalg.norm(run.rendered_n[after], axis=1)
    t = run.leader_t_s[after]
    if magnitude.size == 0:
        return {"peak_after_release_n": 0.0, "time_to_below_0_05_n_s": 0.0, "max_step_after_release_n": 0.0}
    above = np.flatnonzero(magnitude >= KICKBACK_LEVEL_N)
    settle = 0.0 if above.size == 0 else float(t[min(above[-1] + 1, len(t) - 1)] - release_s)
    before = np.flatnonzero(~after)
    prev = run.rendered_n[before[-1]] if before.size else np.zeros(3)
    steps = np.linalg.norm(np.diff(np.vstack([prev, run.rendered_n[after]]), axis=0), axis=1)
    return {"peak_after_release_n": float(magnitude.max()), "time_to_below_0_05_n_s": settle,
            "max_step_after_release_n": float(steps.max())}


def summarize_run(run: LabRun, scenario, round_trip_s: float) -> dict:
    cfg = run.config
    phase = scenario.phase_index(run.leader_t_s)
    measured = aligned(run, run.measured_n, round_trip_s / 2)
    true = aligned(run, run.true_n, round_trip_s / 2)
    rendered_mag = np.linalg.norm(run.rendered_n, axis=1)
    max_true = float(np.max(np.linalg.norm(run.true_n, axis=1)))
    saturated_s = float(np.sum(rendered_mag >= 0.99 * cfg.render.max_force_n)) / cfg.device.rate_hz
    max_force = float(rendered_mag.max())
    return {
        "method": cfg.method,
        "delay_s": round_trip_s,
        "phases": phase_errors(run, measured, phase),
        "phases_vs_true": phase_errors(run, true, phase),
        "max_force_n": max_force,
        "max_true_force_n": max_true,
        "saturated_s": saturated_s,
        "nonlinear_fraction": float(np.mean(run.window_orders > 1)) if run.window_orders.size else 0.0,
        "kickback": kickback_after(run, scenario.release_s),
        "stable": bool(max_force <= STABLE_FORCE_RATIO * max_true and saturated_s < SATURATION_LIMIT_S),
        "messages": run.counters,
    }


def _job(args: tuple) -> tuple[dict, dict]:
    scenario_name, seed, method, round_trip_s, keep, noise_n, jitter_s, loss, extractor, tfe_model = args
    scenario = SCENARIOS[scenario_name]()
    config = LabConfig(method=method, delay_s=round_trip_s / 2, jitter_s=jitter_s, loss=loss, seed=seed,
                       world=replace(WorldConfig(), noise_n=noise_n), extractor=extractor, tfe_model=tfe_model)
    run = run_lab(config, scenario)
    series = {}
    if keep:
        series = {"t_s": run.leader_t_s, "rendered_n": run.rendered_n,
                  "measured_n": aligned(run, run.measured_n, round_trip_s / 2),
                  "true_n": aligned(run, run.true_n, round_trip_s / 2), "orders_t_s": run.window_t_s,
                  "orders": run.window_orders}
    return summarize_run(run, scenario, round_trip_s), series


def run_eval(scenario: str = "peg-transfer", seed: int = 0, delays_s: tuple[float, ...] = (0.0, 0.05, 0.3, 1.0),
             methods: tuple[str, ...] = METHODS, jobs: int = 2, keep_series: bool = False,
             progress: Callable[[int, int], None] | None = None, noise_n: float | None = None,
             jitter_s: float = 0.0, loss: float = 0.0, extractor: str = "nominal",
             tfe_model: str | None = None) -> tuple[dict, dict]:
    """Every method at every delay; returns (report, series keyed by (method, delay))."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; known: {', '.join(SCENARIOS)}")
    noise_n = WorldConfig().noise_n if noise_n is None else float(noise_n)
    if extractor == "tfe" and not tfe_model:
        raise ValueError("extractor 'tfe' needs a model: --tfe-model MODEL.npz (from nima train-tfe)")
    work = [(scenario, seed, m, d, keep_series, noise_n, jitter_s, loss, extractor, tfe_model) for d in delays_s for m in methods]
    results: list[dict] = [None] * len(work)  # type: ignore[list-item]
    series: dict = {}
    if jobs > 1:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = [pool.submit(_job, w) for w in work]
            for i, fut in enumerate(futures):
                results[i], s = fut.result()
                series[(work[i][2], work[i][3])] = s
                if progress:
                    progress(i + 1, len(work))
    else:
        for i, w in enumerate(work):
            results[i], s = _job(w)
            series[(w[2], w[3])] = s
            if progress:
                progress(i + 1, len(work))
    report = {
        "scenario": scenario,
        "seed": seed,
        "noise_n": noise_n,
        "noise_floor_mae_n": noise_n * math.sqrt(8.0 / math.pi),
        "delays": "round trip; each direction gets half",
        "link": {"jitter_s": jitter_s, "loss": loss},
        "extractor": extractor,
        "results": results,
    }
    return report, series


def format_table(report: dict) -> str:
    lines = [f"scenario {report['scenario']}, seed {report['seed']}; MAE of |rendered − measured| [N] per phase "
             f"(sensor noise floor {report['noise_floor_mae_n']:.3f} N); contact*: against the noise-free force"]
    head = f"{'method':7s}{'delay s':>8s}" + "".join(f"{p:>10s}" for p in PHASES) + f"{'all':>8s}{'contact*':>10s}{'max N':>8s}{'N>1':>6s}{'kick ms':>9s}{'stable':>8s}"
    lines.append(head)
    for r in report["results"]:
        ph = r["phases"]
        lines.append(f"{r['method']:7s}{r['delay_s']:8.2f}" + "".join(f"{ph[p]['mae_n']:10.3f}" for p in PHASES)
                     + f"{ph['all']['mae_n']:8.3f}{r['phases_vs_true']['contact']['mae_n']:10.3f}{r['max_force_n']:8.2f}"
                     f"{r['nonlinear_fraction']:6.0%}{1e3 * r['kickback']['time_to_below_0_05_n_s']:9.0f}{'yes' if r['stable'] else 'NO':>8s}")
    lines.append("kick ms: time after the hand lets go until the rendered force stays below 0.05 N")
    return "\n".join(lines)


def write_json(path: str | Path, report: dict) -> None:
    """Write the report, creating its folder (the quick start writes into out/eval/)."""
    from shared.files import write_json as write

    write(path, report)


def write_plots(directory: str | Path, report: dict, series: dict, scenario_name: str) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(directory)
    out_dir.mkdir(parents=True, exist_ok=True)
    scenario = SCENARIOS[scenario_name]()
    delays = sorted({d for _, d in series})
    colors = {"nima": "tab:blue", "ima": "tab:orange", "dfr": "tab:red"}
    shade = {"free": "#ffffff", "contact": "#e8f0ff", "released": "#f3e6ff"}
    written = []

    fig, axes = plt.subplots(len(delays), 1, figsize=(11, 2.6 * len(delays)), sharex=True, squeeze=False)
    for ax, delay in zip(axes[:, 0], delays):
        base = series.get(("nima", delay)) or next(s for (m, d), s in series.items() if d == delay)
        t = base["t_s"]
        for k, name in enumerate(PHASES):
            sel = t[scenario.phase_index(t) == k]
            if sel.size:
                ax.axvspan(sel[0], sel[-1], color=shade[name], zorder=0)
        ax.plot(t, np.linalg.norm(base["measured_n"], axis=1), color="0.55", lw=0.8, label="measured (DFR truth)")
        for method in METHODS:
            s = series.get((method, delay))
            if s:
                ax.plot(s["t_s"], np.linalg.norm(s["rendered_n"], axis=1), lw=0.9, color=colors[method], label=method)
        ax.set_ylabel("|f| [N]")
        ax.set_title(f"round-trip delay {delay:g} s", fontsize=9)
        ax.legend(loc="upper right", fontsize=7, ncol=4)
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle("rendered vs measured force, phases shaded: free / contact / released (cf. thesis Fig. 3.18)")
    fig.tight_layout()
    path = out_dir / "forces.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    written.append(path)

    fig, axes = plt.subplots(1, len(delays), figsize=(3.2 * len(delays), 3.0), squeeze=False)
    for ax, delay in zip(axes[0], delays):
        for method in ("nima", "ima"):
            s = series.get((method, delay))
            if not s:
                continue
            contact = scenario.phase_index(s["t_s"]) == 1
            err = (np.linalg.norm(s["rendered_n"], axis=1) - np.linalg.norm(s["measured_n"], axis=1))[contact]
            mu, sd = float(np.mean(err)), float(np.std(err)) or 1e-9
            ax.hist(err, bins=60, density=True, alpha=0.45, color=colors[method], label=f"{method} μ={mu:.3f} σ={sd:.3f}")
            x = np.linspace(err.min(), err.max(), 200)
            ax.plot(x, np.exp(-0.5 * ((x - mu) / sd) ** 2) / (sd * math.sqrt(2 * math.pi)), color=colors[method], lw=1)
        ax.set_title(f"delay {delay:g} s, contact", fontsize=9)
        ax.set_xlabel("|f| rendered − measured [N]")
        ax.legend(fontsize=6)
    fig.suptitle("error distributions with a normal fit (cf. thesis Fig. 2.4)", fontsize=10)
    fig.tight_layout()
    path = out_dir / "error_histograms.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    written.append(path)

    s = series.get(("nima", delays[0]))
    if s and len(s["orders"]):
        fig, ax = plt.subplots(figsize=(11, 2.6))
        for i, axis in enumerate("xyz"):
            ax.step(s["orders_t_s"], s["orders"][:, i] + 0.06 * (i - 1), where="post", lw=0.8, label=axis)
        ax.set_yticks(range(1, 6))
        ax.set_xlabel("time [s]")
        ax.set_ylabel("chosen N")
        ax.set_title(f"NIMA: order chosen per window and axis (delay {delays[0]:g} s)", fontsize=9)
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = out_dir / "orders.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written
