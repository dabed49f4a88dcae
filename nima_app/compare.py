"""``nima compare``: the method on the simulated tissue, offline, NIMA against IMA, gate against gate.

Runs everything in one process on a synthesised recording (the Zenoh services are a separate
deployment); prints a table of errors per phase and writes CSVs, a JSON summary and a plot.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from follower.world import PHASES, synthesize
from nima_app.metrics import kickback_ms_text
from nima_app.offline_cli import add_method_options, offline_config, run_reporting, summarize
from shared.motion import MotionDefinition
from shared.pool import run_jobs

VARIANTS = {
    "nima": ["--model", "nima"],
    "memory": ["--model", "memory"],
    "nima+memory": ["--model", "nima+memory"],
    "ima": ["--model", "nima", "--orders", "1"],
    "nima-velocity-gate": ["--model", "nima", "--gate", "velocity"],
    "ima-velocity-gate": ["--model", "nima", "--orders", "1", "--gate", "velocity"],
    "nima-increment-u": ["--model", "nima", "--motion-def", "increment"],
    "ima-increment-u": ["--model", "nima", "--orders", "1", "--motion-def", "increment"],
    "dfr": ["--dfr"],
}
"""Flags of ``nima identify`` per variant: the three models, and the thesis' window for IMA,
the velocity gate and the increment definition (the long-memory law is a function of the
indentation since contact onset)."""


def method_args(options: list[str]) -> argparse.Namespace:
    """The method options of ``nima identify``, with its defaults, from a list of flags."""
    parser = argparse.ArgumentParser(add_help=False)
    add_method_options(parser)
    return parser.parse_args(options)


def _job(index: int, item: tuple, report):
    """A job of ``shared.pool``: ("variant", …) or ("release", …)."""
    return (_variant if item[0] == "variant" else _release_models)(index, item[1:], report)


def _variant(index: int, item: tuple, report) -> tuple[dict, object]:
    """One variant of ``VARIANTS`` on the recording (a job of ``shared.pool``): its summary
    against the measured and the true force, and what it rendered; ``report(samples)`` as it goes."""
    name, options, round_trip_s, rec, true_force_n = item
    args = method_args(options + ["--round-trip-s", repr(round_trip_s)])
    result = run_reporting(rec, offline_config(args), report)
    summary = summarize(rec, result, args)
    summary["vs_true"] = summarize(rec, result, args, reference_n=true_force_n, reference="true")["phases"]
    return summary, result


def run_compare(out_dir: Path, seed: int = 0, round_trip_s: float = 0.0,
                durations_s: tuple[float, float, float, float] = (2.0, 6.0, 2.0, 2.0), jobs: int = 2) -> int:
    """The variants run ``jobs`` at a time, each in a process of its own (``shared.pool``): the
    same numbers as one after the other."""
    from tqdm import tqdm

    from nima_app.recording_csv import CsvRecording, write_recording, write_rendered
    from shared.files import write_json

    out_dir.mkdir(parents=True, exist_ok=True)
    sim = synthesize(seed=seed, durations_s=durations_s)
    labels = np.array(PHASES)[sim.phase]
    rec = CsvRecording(sim.t_s, sim.pos_m, sim.force_n, sim.held.astype(bool), labels)
    write_recording(out_dir / "recording.csv", sim.t_s, sim.pos_m, sim.force_n, sim.held, labels,
                    {f"true_f{a}_n": sim.true_force_n[:, i] for i, a in enumerate("xyz")})
    summaries, rendered = {}, {}
    instants = release_instants(sim)
    work = [("variant", name, options, round_trip_s, rec, sim.true_force_n) for name, options in VARIANTS.items()]
    work += [("release", definition, sim, instants) for definition in MotionDefinition]
    total = len(VARIANTS) * len(rec.t_s) + len(MotionDefinition) * (max(instants.values(), default=-1) + 1)
    with tqdm(total=total, desc="variants", unit="sample", disable=None, leave=False, mininterval=0.5) as bar:
        outcomes = run_jobs(_job, work, jobs, on_report=lambda _i, samples: bar.update(samples))
    for (_, name, *_), (summary, result) in zip(work, outcomes[: len(VARIANTS)]):  # in VARIANTS' order
        summaries[name] = summary
        rendered[name] = result
        write_rendered(out_dir / f"{name}.csv", sim.t_s, result.force_n, result.orders)
    releases = release_study(sim, dict(zip(MotionDefinition, outcomes[len(VARIANTS):])))
    noise_floor = float(np.mean(np.linalg.norm(sim.force_n - sim.true_force_n, axis=1)))
    report = {"seed": seed, "round_trip_s": round_trip_s, "noise_floor_mae_n": noise_floor, "variants": summaries, "release": releases}
    write_json(out_dir / "summary.json", report)
    _print_table(summaries, noise_floor)
    _print_release(releases)
    plot = out_dir / "forces.png"
    try:
        _plot(sim, rendered, plot)
        print(f"\nwrote {out_dir}/: recording.csv, <variant>.csv, summary.json, {plot.name}")
    except ImportError:
        print(f"\nwrote {out_dir}/: recording.csv, <variant>.csv, summary.json (matplotlib missing: no plot)")
    return 0


def _print_table(summaries: dict, noise_floor: float) -> None:
    cols = list(PHASES) + ["all"]
    print(f"MAE of |rendered - reference| [N] per phase (sensor noise alone: {noise_floor:.3f} N)")
    print("reference: the measured force; released: zero, the right force for a handle let go; "
          "all: every sample against its own; contact*: against the noise-free force")
    print(f"{'variant':20s}" + "".join(f"{c:>10s}" for c in cols) + f"{'contact*':>10s}{'N>1':>7s}{'release ms':>12s}")
    for name, s in summaries.items():
        print(f"{name:20s}" + "".join(f"{s['phases'][c]['mae_n']:10.3f}" for c in cols)
              + f"{s['vs_true']['contact']['mae_n']:10.3f}"
              + f"{s['nonlinear_fraction']:7.0%}{kickback_ms_text(s.get('kickback')):>12s}")
    print("release ms: time from letting go of the handle until the rendered force stays below 0.05 N "
          "(≥: not by the end of the recording)")


def release_instants(sim) -> dict[str, int]:
    """Two moments to let go in contact: holding still, and moving at the largest force."""
    kin_speed = np.linalg.norm(np.gradient(sim.pos_m, sim.t_s, axis=0), axis=1)
    force = np.linalg.norm(sim.true_force_n, axis=1)
    hold = np.flatnonzero(sim.phase == PHASES.index("hold"))
    moving = np.flatnonzero((sim.phase == PHASES.index("contact")) & (kin_speed > 5e-3))
    out = {}
    if hold.size:
        out["still"] = int(hold[-1])
    if moving.size:
        out["moving"] = int(moving[np.argmax(force[moving])])
    return out


def _release_models(index: int, item: tuple, report) -> dict[str, object]:
    """For one motion definition, the window's model at each instant of ``release_instants``,
    as a fresh ``Identifier`` fed every sample up to it gives it: one pass up to the last
    instant, the earlier ones identified on a copy (identifying changes the next one's ridge)."""
    import copy

    from shared.motion import MotionDefinition, increment_basis, kinematics
    from shared.nima import Identifier

    definition, sim, instants = item
    kin = kinematics(sim.t_s, sim.pos_m, 30.0)
    source = increment_basis(sim.t_s, kin, 0.3) if definition is MotionDefinition.INCREMENT else kin
    idf = Identifier(motion_def=definition)
    models, j = {}, 0
    for name, k in sorted(instants.items(), key=lambda item: item[1]):
        while j <= k:
            idf.add(sim.t_s[j], source[j], sim.force_n[j])
            j += 1
            if j % 500 == 0:
                report(500)
        models[name] = copy.deepcopy(idf).identify()[0]
    report(j % 500)
    return models


def release_study(sim, models: dict | None = None) -> dict:
    """Kick-back when the hand lets go in contact, per motion definition and gate. ``models``:
    per definition, ``_release_models``' result (made here when not given)."""
    from nima_app.release import simulate_release
    from shared.motion import kinematics

    instants = release_instants(sim)
    if models is None:
        models = {d: _release_models(0, (d, sim, instants), lambda _n: None) for d in MotionDefinition}
    kin = kinematics(sim.t_s, sim.pos_m, 30.0)
    out: dict = {}
    for name, k in instants.items():
        out[name] = {"t_s": float(sim.t_s[k]), "force_n": float(np.linalg.norm(sim.true_force_n[k])),
                     "speed_m_s": float(np.linalg.norm(kin[k, 1]))}
        for definition in MotionDefinition:
            model = models[definition][name]
            for mode in ("deadman", "inferred", "velocity"):
                r = simulate_release(model, kin[k, 0], kin[k, 1], mode)
                out[name][f"{definition.value}/{mode}"] = {"peak_force_n": r.peak_force_n, "travel_m": r.travel_m,
                                                          "time_to_below_0_05_n_s": r.time_to_below_0_05_n_s,
                                                          "settled": r.settled}
    return out


def _print_release(releases: dict) -> None:
    print("\nletting go of the handle in contact (a free 0.3 kg handle, 0.5 s after release):")
    print(f"{'when':28s}{'u / gate':44s}{'peak N':>8s}{'travel mm':>11s}{'settle ms':>11s}")
    labels = {"deadman": "presence (deadman)", "inferred": "presence (inferred release)", "velocity": "velocity"}
    for when, r in releases.items():
        head = f"{when}: {r['force_n']:.1f} N, {1e3 * r['speed_m_s']:.0f} mm/s"
        for key, v in r.items():
            if "/" not in key:
                continue
            definition, mode = key.split("/")
            print(f"{head:28s}{definition + ' / ' + labels[mode]:44s}{v['peak_force_n']:8.2f}{1e3 * v['travel_m']:11.1f}"
                  f"{kickback_ms_text(v):>11s}")
            head = ""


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
