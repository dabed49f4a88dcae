"""``nima demo``: the method on the simulated tissue, NIMA against IMA, gate against gate.

Runs everything in one process on a synthesised recording (the Zenoh services are a separate
deployment); prints a table of errors per phase and writes CSVs, a JSON summary and a plot.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from follower.world import PHASES, synthesize

VARIANTS = {
    "nima": [],
    "ima": ["--orders", "1"],
    "nima-velocity-gate": ["--gate", "velocity"],
    "ima-velocity-gate": ["--orders", "1", "--gate", "velocity"],
    "nima-increment-u": ["--motion-def", "increment"],
    "ima-increment-u": ["--orders", "1", "--motion-def", "increment"],
}


def method_args(options: list[str]) -> argparse.Namespace:
    """The method options of ``nima identify``, with its defaults, from a list of flags."""
    from nima_app.cli import _add_method_options

    parser = argparse.ArgumentParser(add_help=False)
    _add_method_options(parser)
    return parser.parse_args(options)


def run_demo(out_dir: Path, seed: int = 0, delay_s: float = 0.0) -> int:
    from nima_app.cli import _run_with_progress, offline_config, summarize
    from nima_app.recording_csv import CsvRecording, write_atomically, write_recording, write_rendered

    out_dir.mkdir(parents=True, exist_ok=True)
    sim = synthesize(seed=seed)
    labels = np.array(PHASES)[sim.phase]
    rec = CsvRecording(sim.t_s, sim.pos_m, sim.force_n, sim.held.astype(bool), labels)
    write_recording(out_dir / "recording.csv", sim.t_s, sim.pos_m, sim.force_n, sim.held, labels,
                    {f"true_f{a}_n": sim.true_force_n[:, i] for i, a in enumerate("xyz")})
    summaries, rendered = {}, {}
    for name, options in VARIANTS.items():
        args = method_args(options + ["--delay-s", str(delay_s)])
        result = _run_with_progress(rec, offline_config(args), name)
        summary = summarize(rec, result, args)
        summary["vs_true"] = summarize(rec, result, args, reference_n=sim.true_force_n)["phases"]
        summaries[name] = summary
        rendered[name] = result
        write_rendered(out_dir / f"{name}.csv", sim.t_s, result.force_n, result.orders)
    noise_floor = float(np.mean(np.linalg.norm(sim.force_n - sim.true_force_n, axis=1)))
    report = {"seed": seed, "delay_s": delay_s, "noise_floor_mae_n": noise_floor, "variants": summaries}
    write_atomically(out_dir / "summary.json", lambda h: json.dump(report, h, indent=2))
    _print_table(summaries, noise_floor)
    plot = out_dir / "forces.png"
    try:
        _plot(sim, rendered, plot)
        print(f"\nwrote {out_dir}/: recording.csv, <variant>.csv, summary.json, {plot.name}")
    except ImportError:
        print(f"\nwrote {out_dir}/: recording.csv, <variant>.csv, summary.json (matplotlib missing: no plot)")
    return 0


def _print_table(summaries: dict, noise_floor: float) -> None:
    cols = list(PHASES) + ["all"]
    print(f"MAE of |rendered - measured| [N] per phase (sensor noise alone: {noise_floor:.3f} N)")
    print(f"{'variant':20s}" + "".join(f"{c:>10s}" for c in cols) + f"{'N>1':>7s}{'release':>10s}")
    for name, s in summaries.items():
        kick = s.get("kickback") or {}
        print(f"{name:20s}" + "".join(f"{s['phases'][c]['mae_n']:10.3f}" for c in cols)
              + f"{s['nonlinear_fraction']:7.0%}{1e3 * kick.get('time_to_below_0_05_n_s', 0.0):8.1f}ms")
    print("release: time from letting go of the handle until the rendered force stays below 0.05 N")


def _plot(sim, rendered: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(11, 7.5), sharex=True)
    colors = {"free": "#ffffff", "contact": "#e8f0ff", "hold": "#fff3d6", "released": "#f3e6ff"}
    measured = np.linalg.norm(sim.force_n, axis=1)
    for ax, names in zip(axes[:2], (("nima", "ima"), ("nima", "nima-velocity-gate"))):
        for k, phase in enumerate(PHASES):
            t = sim.t_s[sim.phase == k]
            if t.size:
                ax.axvspan(t[0], t[-1], color=colors[phase], zorder=0)
                ax.text(t[0] + 0.05, 0.95, phase, transform=ax.get_xaxis_transform(), va="top", fontsize=8)
        ax.plot(sim.t_s, measured, color="0.6", lw=0.8, label="measured (DFR)")
        for name in names:
            ax.plot(sim.t_s, np.linalg.norm(rendered[name].force_n, axis=1), lw=1.0, label=name)
        ax.set_ylabel("|f| [N]")
        ax.legend(loc="upper right", fontsize=8)
    axes[2].plot(sim.t_s, rendered["nima"].orders[:, 0], lw=0.8, label="x")
    axes[2].plot(sim.t_s, rendered["nima"].orders[:, 1], lw=0.8, label="y")
    axes[2].plot(sim.t_s, rendered["nima"].orders[:, 2], lw=0.8, label="z")
    axes[2].set_ylabel("chosen N")
    axes[2].set_xlabel("time [s]")
    axes[2].legend(loc="upper right", fontsize=8)
    fig.suptitle("NIMA on the simulated tissue: rendered vs measured force")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
