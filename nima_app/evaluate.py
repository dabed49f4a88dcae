"""``nima eval``: NIMA, IMA and DFR through the same scenario at each round-trip delay, in the lab.

Errors compare the force rendered at the leader at time t with what it should have been. While
the hand holds the handle (the scenario's ``free`` and ``contact`` phases) that is the force
measured at the follower for the same motion, i.e. when the command sent at t has arrived
(t + half the round trip): the thesis' DFR ground truth; the errors are also given against the
world's noise-free tip force at that time. Once the hand has let go (``released``) it is zero,
though the tool still rests on the tissue: a released handle must not be pushed. "all" is every
sample against its own phase's reference (``nima_app/metrics.py``). Delays are round trips; each
direction of the link gets half.

``stable`` means the rendered force stayed within 1.2 × the largest true tip force of the run
and spent less than 50 ms at the device's force limit: a loop that rings or runs away does
neither. Kick-back (``nima_app/metrics.py``): the time from letting go until the rendered force
stays below 0.05 N; ``settled`` is False, and the time a lower bound, when it never does.

``extraction`` is the extractor's own error, per phase: the follower's tip-force estimate against
the world's noise-free tip force, MAE per axis at the sensor's rate. Every feedback method feeds
on that estimate, so it tells how much of a method's error the extractor brought in.

Runs go to a pool of processes (``shared.pool``); each reports how far it has simulated, so a
``progress`` object sees the runs advance, not only finish.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Protocol

import numpy as np

from follower.world import WorldConfig
from follower.zeroing import ZeroingConfig
from nima_app.lab import LabConfig, LabRun, run_lab
from nima_app.metrics import axis_mae, error_stats, first_touch_unknown, kickback, kickback_ms_text, phase_stats
from nima_app.scenario import PHASES, SCENARIOS
from shared.pool import run_jobs

METHODS = ("nima", "memory", "nima+memory", "ima", "dfr")
"""The thesis' window (nima), the long-memory law alone and with the window on its residual,
IMA (the window with N = 1) and direct force reflection (``nima_app.lab.LAB_METHODS``)."""
SATURATION_LIMIT_S = 0.05
STABLE_FORCE_RATIO = 1.2
RELEASED = PHASES.index("released")


class Progress(Protocol):
    """What ``run_eval`` tells while it runs."""

    def advance(self, runs: float) -> None:
        """Another ``runs`` (a fraction of one run, in simulated time) have been simulated."""

    def finished(self, summary: dict) -> None:
        """A run has finished; ``summary`` is its entry in the report."""


def aligned(run: LabRun, series: np.ndarray, one_way_s: float) -> np.ndarray:
    """A follower series (2 kHz) at each leader time + the one-way delay."""
    t = run.leader_t_s + one_way_s
    return np.column_stack([np.interp(t, run.follower_t_s, series[:, i]) for i in range(series.shape[1])])


def phase_errors(run: LabRun, reference_n: np.ndarray, phase: np.ndarray, reference: str) -> dict:
    """Errors per scenario phase against ``reference_n`` (named ``reference``), the released
    phase against zero, and "all" (each sample against its phase's reference)."""
    return phase_stats(run.rendered_n, reference_n, np.array(PHASES)[phase], released=phase == RELEASED,
                       reference=reference, labels=PHASES)


def summarize_run(run: LabRun, scenario, round_trip_s: float) -> dict:
    cfg = run.config
    phase = scenario.phase_index(run.leader_t_s)
    measured = aligned(run, run.measured_n, round_trip_s / 2)
    true = aligned(run, run.true_n, round_trip_s / 2)
    rendered_mag = np.linalg.norm(run.rendered_n, axis=1)
    max_true = float(np.max(np.linalg.norm(run.true_n, axis=1)))
    saturated_s = float(np.sum(rendered_mag >= 0.99 * cfg.render.max_force_n)) / cfg.device.rate_hz
    max_force = float(rendered_mag.max())
    t_touch, unknown = first_touch_unknown(run.leader_t_s, true, round_trip_s)
    contact = phase == PHASES.index("contact")
    follower_phase = scenario.phase_index(run.follower_t_s)
    return {
        "method": cfg.method,
        "round_trip_s": round_trip_s,
        "phases": phase_errors(run, measured, phase, "measured"),
        "phases_vs_true": phase_errors(run, true, phase, "true"),
        "first_touch": {"t_s": t_touch, "unknown_s": round_trip_s,
                        "contact_after": error_stats(run.rendered_n, measured, contact & ~unknown)},
        "extraction": {name: axis_mae(run.measured_n, run.true_n, follower_phase == k) for k, name in enumerate(PHASES)},
        "max_force_n": max_force,
        "max_true_force_n": max_true,
        "saturated_s": saturated_s,
        "nonlinear_fraction": float(np.mean(run.window_orders > 1)) if run.window_orders.size else 0.0,
        "kickback": kickback(run.leader_t_s, run.rendered_n, run.held),
        "stable": bool(max_force <= STABLE_FORCE_RATIO * max_true and saturated_s < SATURATION_LIMIT_S),
        "messages": run.counters,
    }


def _job(index: int, args: tuple, report=None) -> tuple[dict, dict]:
    """One run of ``run_eval``'s work list; ``report(fraction)`` hears how far it has simulated."""
    (scenario_name, seed, method, round_trip_s, keep, noise_n, jitter_s, loss, extractor, tfe_model, trocar_law, zeroing,
     noise_draw) = args
    scenario = SCENARIOS[scenario_name]()
    config = LabConfig(method=method, one_way_s=round_trip_s / 2, jitter_s=jitter_s, loss=loss, seed=seed,
                       world=replace(WorldConfig(), noise_n=noise_n, noise_draw=noise_draw, trocar_law=trocar_law), extractor=extractor,
                       tfe_model=tfe_model, zeroing=ZeroingConfig(enabled=zeroing))
    run = run_lab(config, scenario, progress=report)
    series = {}
    if keep:
        series = {"t_s": run.leader_t_s, "rendered_n": run.rendered_n,
                  "measured_n": aligned(run, run.measured_n, round_trip_s / 2),
                  "true_n": aligned(run, run.true_n, round_trip_s / 2), "orders_t_s": run.window_t_s,
                  "orders": run.window_orders}
    return summarize_run(run, scenario, round_trip_s), series


class _Tally:
    """Per run, the share simulated so far; passes the increments on to a ``Progress``."""

    def __init__(self, runs: int, progress: Progress | None) -> None:
        self.done = [0.0] * runs
        self.progress = progress

    def reached(self, index: int, fraction: float) -> None:
        gain = max(0.0, min(fraction, 1.0) - self.done[index])
        if gain > 0:
            self.done[index] += gain
            if self.progress is not None:
                self.progress.advance(gain)

    def finished(self, index: int, summary: dict) -> None:
        self.reached(index, 1.0)
        if self.progress is not None:
            self.progress.finished(summary)


def run_eval(scenario: str = "peg-transfer", seed: int = 0, round_trips_s: tuple[float, ...] = (0.0, 0.05, 0.3, 1.0),
             methods: tuple[str, ...] = METHODS, jobs: int = 2, keep_series: bool = False,
             progress: Progress | None = None, noise_n: float | None = None,
             jitter_s: float = 0.0, loss: float = 0.0, extractor: str = "tfe",
             tfe_model: str | None = None, trocar_law: str = "seal", zeroing: bool = True,
             noise_draw: int = 0) -> tuple[dict, dict]:
    """Every method at every round trip; returns (report, series keyed by (method, round trip)).
    ``trocar_law`` is the world's (``follower.trocar``), ``zeroing`` the follower's offset
    tracking (``follower.zeroing``), ``noise_draw`` the draw of the sensor's noise on the rig of
    ``seed`` (``WorldConfig.noise_draw``; 0: the rig's own)."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; known: {', '.join(SCENARIOS)}")
    noise_n = WorldConfig().noise_n if noise_n is None else float(noise_n)
    if extractor == "tfe":
        from follower.tfe.extractor import load_extractor

        load_extractor(tfe_model or None)  # a bad or missing file fails here, before any run starts
    replace(WorldConfig(), trocar_law=trocar_law, noise_draw=noise_draw)  # bad values fail here, before any run starts
    work = [(scenario, seed, m, d, keep_series, noise_n, jitter_s, loss, extractor, tfe_model, trocar_law, zeroing, noise_draw)
            for d in round_trips_s for m in methods]
    tally = _Tally(len(work), progress)
    outcomes = run_jobs(_job, work, jobs, on_report=tally.reached, on_result=lambda i, out: tally.finished(i, out[0]))
    results = [summary for summary, _ in outcomes]
    series = {(w[2], w[3]): kept for w, (_, kept) in zip(work, outcomes)}
    report = {
        "scenario": scenario,
        "seed": seed,
        "noise_n": noise_n,
        "noise_draw": noise_draw,
        "noise_floor_mae_n": noise_n * math.sqrt(8.0 / math.pi),
        "round_trips_s": list(round_trips_s),
        "link": {"each_direction": "half the round trip", "jitter_s": jitter_s, "loss": loss},
        "extractor": extractor,
        **({"tfe_model": str(tfe_model) if tfe_model else SHIPPED} if extractor == "tfe" else {}),
        "trocar": trocar_law,
        "zeroing": zeroing,
        "results": results,
    }
    return report, series


def _mae_text(stats: dict, width: int) -> str:
    return f"{stats['mae_n']:{width}.3f}" if stats["mae_n"] is not None else f"{'-':>{width}s}"


SHIPPED = "shipped"
"""The report's ``tfe_model`` for the package's own simulated-rig TFE."""
ORACLES = ("true", "true+noise")
"""Extractors that read the world's tip force: nothing to zero."""


def format_table(report: dict) -> str:
    extractor = report.get("extractor", "nominal")
    if extractor == "tfe":
        model = report.get("tfe_model")
        extractor = "the shipped temporal TFE (trained across simulated rigs)" if model == SHIPPED else f"tfe {model}"
    draw = report.get("noise_draw", 0)
    lines = [f"scenario {report['scenario']}, seed {report['seed']}{f', noise draw {draw}' if draw else ''}; MAE of |rendered − reference| [N] per phase "
             f"(sensor noise floor {report['noise_floor_mae_n']:.3f} N)",
             f"tip force: {extractor}; trocar: {report.get('trocar', 'seal')}; zeroing "
             f"{'— (an oracle)' if extractor in ORACLES else 'on' if report.get('zeroing', True) else 'off'}",
             "reference: the force measured for the same motion; released: zero, the right force for a handle let go; "
             "all: every sample against its phase's",
             "contact*: against the noise-free force; after 1st: contact without the round trip after the first touch, "
             "when no news of the tissue can have reached the leader yet"]
    head = (f"{'method':12s}{'round trip s':>13s}" + "".join(f"{p:>10s}" for p in PHASES)
            + f"{'all':>8s}{'contact*':>10s}{'after 1st':>10s}{'max N':>8s}{'N>1':>6s}{'kick ms':>9s}{'stable':>8s}")
    lines.append(head)
    for r in report["results"]:
        ph = r["phases"]
        lines.append(f"{r['method']:12s}{r['round_trip_s']:13.2f}" + "".join(_mae_text(ph[p], 10) for p in PHASES)
                     + _mae_text(ph["all"], 8) + _mae_text(r["phases_vs_true"]["contact"], 10)
                     + _mae_text(r["first_touch"]["contact_after"], 10)
                     + f"{r['max_force_n']:8.2f}{r['nonlinear_fraction']:6.0%}{kickback_ms_text(r['kickback']):>9s}"
                     + f"{'yes' if r['stable'] else 'NO':>8s}")
    lines.append("kick ms: time after the hand lets go until the rendered force stays below 0.05 N "
                 "(≥: not before the run ends)")
    lines.append(_extraction_text(report["results"]))
    return "\n".join(lines)


def _extraction_text(results: list[dict]) -> str:
    """One line: the extractor's own error per phase, axis by axis, averaged over the runs that
    have samples in that phase."""
    parts = []
    for name in PHASES:
        per_run = [r["extraction"][name] for r in results if r["extraction"][name] is not None]
        if per_run:
            parts.append(f"{name} " + "/".join(f"{v:.3f}" for v in np.mean(per_run, axis=0)))
    return ("tip force extracted in the follower against the noise-free one, MAE x/y/z [N], mean of the runs: "
            + ", ".join(parts))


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
    round_trips = sorted({d for _, d in series})
    methods = [m for m in METHODS if any(k[0] == m for k in series)]
    colors = {"nima": "tab:blue", "memory": "tab:green", "nima+memory": "tab:purple", "ima": "tab:orange", "dfr": "tab:red"}
    shade = {"free": "#ffffff", "contact": "#e8f0ff", "released": "#f3e6ff"}
    written = []

    # Each method against its own run's measured force: the runs are closed loops, so each
    # method's hand, and so its contact, follows its own trajectory.
    fig, axes = plt.subplots(len(round_trips), len(methods), figsize=(4.2 * len(methods), 2.4 * len(round_trips)),
                             sharex=True, sharey="row", squeeze=False)
    for row, round_trip in zip(axes, round_trips):
        for ax, method in zip(row, methods):
            s = series.get((method, round_trip))
            if not s:
                ax.set_visible(False)
                continue
            t = s["t_s"]
            for k, name in enumerate(PHASES):
                sel = t[scenario.phase_index(t) == k]
                if sel.size:
                    ax.axvspan(sel[0], sel[-1], color=shade[name], zorder=0)
            ax.plot(t, np.linalg.norm(s["measured_n"], axis=1), color="0.55", lw=0.8, label="measured, same run")
            ax.plot(t, np.linalg.norm(s["rendered_n"], axis=1), lw=0.9, color=colors[method], label=f"{method} rendered")
            ax.set_title(f"{method}, round trip {round_trip:g} s", fontsize=9)
            ax.legend(loc="upper left", fontsize=6)
        row[0].set_ylabel("|f| [N]")
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    fig.suptitle("rendered vs measured force of the same run, phases shaded: free / contact / released "
                 "(cf. thesis Fig. 3.18)", fontsize=10)
    fig.tight_layout()
    path = out_dir / "forces.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    written.append(path)

    fig, axes = plt.subplots(1, len(round_trips), figsize=(3.2 * len(round_trips), 3.0), squeeze=False)
    for ax, round_trip in zip(axes[0], round_trips):
        for method in ("nima", "ima"):
            s = series.get((method, round_trip))
            if not s:
                continue
            contact = scenario.phase_index(s["t_s"]) == 1
            err = (np.linalg.norm(s["rendered_n"], axis=1) - np.linalg.norm(s["measured_n"], axis=1))[contact]
            mu, sd = float(np.mean(err)), float(np.std(err)) or 1e-9
            ax.hist(err, bins=60, density=True, alpha=0.45, color=colors[method], label=f"{method} μ={mu:.3f} σ={sd:.3f}")
            x = np.linspace(err.min(), err.max(), 200)
            ax.plot(x, np.exp(-0.5 * ((x - mu) / sd) ** 2) / (sd * math.sqrt(2 * math.pi)), color=colors[method], lw=1)
        ax.set_title(f"round trip {round_trip:g} s, contact", fontsize=9)
        ax.set_xlabel("|f| rendered − measured [N]")
        ax.legend(fontsize=6)
    fig.suptitle("error distributions with a normal fit (cf. thesis Fig. 2.4)", fontsize=10)
    fig.tight_layout()
    path = out_dir / "error_histograms.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    written.append(path)

    s = series.get(("nima", round_trips[0]))
    if s and len(s["orders"]):
        fig, ax = plt.subplots(figsize=(11, 2.6))
        for i, axis in enumerate("xyz"):
            ax.step(s["orders_t_s"], s["orders"][:, i] + 0.06 * (i - 1), where="post", lw=0.8, label=axis)
        ax.set_yticks(range(1, 6))
        ax.set_xlabel("time [s]")
        ax.set_ylabel("chosen N")
        ax.set_title(f"NIMA: order chosen per window and axis (round trip {round_trips[0]:g} s)", fontsize=9)
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = out_dir / "orders.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written
