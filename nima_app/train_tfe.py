"""``nima train-tfe``: train the tip-force extractors and report every one on the same data.

Data: the simulated experiment (2) of §3.3.4 (160 000 samples; ``--quick``: 5 000 and at most
40 epochs), half of its segments fine manipulation (``FINE_SHARE``), or a real recording
(``--data``, layout in ``follower/tfe/dataset.py``).

Three extractors, each fitted twice, once on each split of the same samples:

* ``temporal`` — the temporal TFE: the current sample, a tapped 40 ms history and play-operator
  hysteresis states (``follower.tfe.features``) → 3 × 64 ReLU → 3, four such networks from
  different starting weights averaged (one with ``--quick``). It needs the recording at the
  sensor's rate with the tip position (every simulated experiment has it);
* ``thesis``   — the thesis' network: 7 inputs (sensor force, quaternion; ``--with-velocity``
  adds the tip velocity) → 11 × 64 ReLU → 3, the reference row;
* ``physics``  — the physics baseline: offset, weight, Coulomb + viscous trocar friction by
  least squares.

The splits: ``block`` keeps ``--split-block`` consecutive samples together (the test error then
approaches the error on a new path), ``random`` is the thesis' per-sample split (test samples lie
between training samples a few milliseconds away). For simulated data every extractor is also
evaluated on another contact path (the workspace's segments alone), on a path of the training's
kind (``fine_path``: half of it fine manipulation) and on a no-contact path of the same rig (true
tip force zero), none of which it was trained on.

Files: ``--out`` is the block-split temporal TFE (the thesis network when the data has no
stream), beside it ``<out>.thesis.npz`` and ``<out>.physics.npz`` (the other two, block split;
any of them is a ``--tfe-model`` for the follower and ``nima eval``), ``<out>.loss.png`` (the
training curves) and ``<out>.paths.png`` (the tip force on the new path, truth and extractors).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.pool import available_cpus

SPLITS = ("block", "random")
TEMPORAL_MEMBERS = 4
"""Networks averaged in the temporal TFE (``TFEConfig.members``); ``--quick`` trains one. Networks
trained alike err alike only in part: end to end in the lab (NIMA+memory, no delay) one rig's
TFE of two networks gave 0.077 N, and of four 0.063 N."""
EXTRACTORS = ("temporal", "thesis", "physics")
SAMPLES, QUICK_SAMPLES = 160_000, 5_000
"""The simulated experiment's samples (2 kHz / 16: 1280 s of motion), and with ``--quick``. End to
end in the lab (NIMA+memory, no delay, the mean of noise draws 0–7 on the rigs of seeds 0, 1 and
2), the temporal TFE trained on 40 000 samples gave 1.51, 1.80 and 1.54 × the true force's
contact error, on 80 000 1.44, 1.66 and 1.39 ×, on 160 000 1.34, 1.40 and 1.34 ×."""
FINE_SHARE = 0.5
"""The simulated experiment's share of fine-manipulation segments (``dataset.simulate``): without
them the seal's breakaway range is visited only as segments start and stop, and the temporal
TFE underestimates its grip by 0.1 N across the shaft wherever the tip moves slower than
3 mm/s in the lab's scenario."""
EVAL_SETS = ("new_path", "fine_path", "no_contact")
TARE_S = 0.2
"""With ``--rigs``, each rig's tare at rest before its path (the follower's ``tare_s``)."""


def error_metrics(pred: np.ndarray, truth: np.ndarray) -> dict:
    err = pred - truth
    return {"mae_n": np.mean(np.abs(err), axis=0).tolist(), "maxae_n": np.max(np.abs(err), axis=0).tolist(),
            "rmse_n": np.sqrt(np.mean(err ** 2, axis=0)).tolist()}


@dataclass
class _Inputs:
    """What each extractor reads, for one data set."""

    thesis: np.ndarray
    temporal: np.ndarray | None
    rotations: np.ndarray | None
    """World ← sensor per sample: the temporal TFE works in the sensor frame."""
    x: np.ndarray
    vel: np.ndarray
    y: np.ndarray


def _inputs(d, with_velocity: bool, spec) -> _Inputs:
    thesis = np.hstack([d.x, d.tip_vel_m_s]) if with_velocity else d.x
    temporal, rotations = d.temporal_inputs(spec) if spec is not None else (None, None)
    return _Inputs(thesis, temporal, rotations, d.x, d.tip_vel_m_s, d.y)


def _predict(name: str, model, data: _Inputs) -> np.ndarray:
    """An extractor's tip force [N], world frame, for every sample of ``data``."""
    if name == "physics":
        return model.predict(data.x, data.vel)
    if name == "temporal":
        return np.einsum("nij,nj->ni", data.rotations, model.predict(data.temporal))
    return model.predict(data.thesis)


def _concat(parts: list[_Inputs]) -> _Inputs:
    """Several rigs' inputs as one data set (each part's history was made from its own stream)."""
    join = lambda name: np.concatenate([getattr(p, name) for p in parts])  # noqa: E731
    return _Inputs(join("thesis"), join("temporal"), join("rotations"), join("x"), join("vel"), join("y"))


def code_version() -> str:
    """The package's version and, in a git checkout, its commit (``+dirty`` with local changes)."""
    import subprocess
    from importlib.metadata import PackageNotFoundError, version

    try:
        text = version("nima-teleop")
    except PackageNotFoundError:
        text = "unknown"
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return text
    if commit.returncode != 0:
        return text
    return f"{text}+git.{commit.stdout.strip()}" + ("+dirty" if dirty.returncode == 0 and dirty.stdout.strip() else "")


def _subset(data: _Inputs, rows: np.ndarray) -> _Inputs:
    pick = lambda a: None if a is None else a[rows]  # noqa: E731
    return _Inputs(data.thesis[rows], pick(data.temporal), pick(data.rotations), data.x[rows], data.vel[rows], data.y[rows])


def run_train_tfe(out_model: str, json_path: str | None = None, data: str | None = None, quick: bool = False,
                  seed: int = 0, with_velocity: bool = False, split_block: int = 100, rate_hz: float = 2000.0,
                  play_widths_m: tuple[float, ...] | None = None, jobs: int | None = None,
                  rigs: tuple[int, ...] | None = None, command: str | None = None) -> int:
    """``jobs``: networks trained at once, one process each (None: every core this process may
    use); the results do not depend on it. ``rigs``: train the temporal TFE alone, on the block
    split, across these simulated rigs' draws (each tared at rest first, ``TARE_S``), and
    evaluate it on the rig of ``seed``, which must not be one of them: the rig-independent
    extractor the package ships (``follower/tfe/models/``). ``command``: the command line, for
    the file's provenance."""
    from follower.tfe.baseline import PhysicsBaseline
    from follower.tfe.dataset import load_csv, simulate
    from follower.tfe.features import HistorySpec
    from follower.tfe.inference import NumpyTFE, save_model
    from follower.tfe.network import TFEConfig, TrainTask, plot_loss_curve, split_indices, train_many

    def fail(message: str) -> int:
        print(f"nima train-tfe: error: {message}", file=sys.stderr)
        return 2

    jobs = available_cpus() if jobs is None else jobs
    if not isinstance(jobs, int) or isinstance(jobs, bool) or jobs < 1:
        return fail(f"--jobs must be a positive whole number, got {jobs!r}")

    out = Path(out_model)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return fail(f"--out {out}: cannot write: {exc.strerror or exc}")
    if out.is_dir():
        return fail(f"--out {out}: cannot write: it is a folder")
    version = code_version()  # the code as it is when training starts
    if rigs is not None and data:
        return fail("--rigs trains on simulated rigs: it does not take --data")
    if rigs is not None and seed in rigs:
        return fail(f"--seed {seed} is the rig the extractor is evaluated on: it must not be one of --rigs")
    tare_s = TARE_S if rigs is not None else 0.0
    try:
        if data:
            dataset = load_csv(data, rate_hz=rate_hz)
        elif rigs is not None:
            per_rig = (QUICK_SAMPLES if quick else SAMPLES) // len(rigs)
            print(f"nima train-tfe: simulating {len(rigs)} rigs, {per_rig} samples each", file=sys.stderr, flush=True)
            parts = [simulate(samples=per_rig, seed=r, fine_share=FINE_SHARE, tare_s=tare_s) for r in rigs]
            dataset = parts[0]
        else:
            dataset = simulate(samples=QUICK_SAMPLES if quick else SAMPLES, seed=seed, fine_share=FINE_SHARE)
    except ValueError as exc:
        return fail(str(exc))
    has_velocity = bool(np.all(np.isfinite(dataset.tip_vel_m_s)))
    if with_velocity and not has_velocity:
        return fail("--with-velocity needs the vx_m_s,vy_m_s,vz_m_s columns")
    widths = tuple(play_widths_m) if play_widths_m is not None else HistorySpec.play_widths_m
    spec = HistorySpec(rate_hz=dataset.stream.rate_hz, play_widths_m=widths) if dataset.stream is not None else None
    if spec is None:
        print("nima train-tfe: the data has no tip position (px_m,py_m,pz_m): the temporal TFE is not trained", file=sys.stderr)

    if rigs is not None:
        sets = {"data": _concat([_inputs(part, with_velocity, spec) for part in parts])}
    else:
        sets = {"data": _inputs(dataset, with_velocity, spec)}
    if not data:
        # Other paths on the same simulated rig (with --rigs, on a rig outside them): generalisation.
        n_other = 1_200 if quick else 5_000
        sets["new_path"] = _inputs(simulate(samples=n_other, seed=seed, contact=True, path_seed=seed + 98, tare_s=tare_s),
                                   with_velocity, spec)
        sets["fine_path"] = _inputs(simulate(samples=n_other, seed=seed, contact=True, path_seed=seed + 97,
                                             fine_share=FINE_SHARE, tare_s=tare_s), with_velocity, spec)
        sets["no_contact"] = _inputs(simulate(samples=n_other, seed=seed, contact=False, path_seed=seed + 99, tare_s=tare_s),
                                     with_velocity, spec)
    n_samples = len(sets["data"].y)

    def config_for(name: str, block: int) -> TFEConfig:
        shape = dict(hidden_layers=3, linear_skip=True, members=1 if quick else TEMPORAL_MEMBERS) if name == "temporal" else {}
        return TFEConfig(seed=seed, max_epochs=40 if quick else 1000, patience=10 if quick else 30, split_block=block, **shape)

    def task_for(name: str, block: int) -> TrainTask:
        full = sets["data"]
        x = full.temporal if name == "temporal" else full.thesis
        y = np.einsum("nji,nj->ni", full.rotations, full.y) if name == "temporal" else full.y  # sensor frame
        return TrainTask(x, y, config_for(name, block), spec if name == "temporal" else None)

    report: dict = {"samples": n_samples, "split_block": split_block,
                    "inputs": {"thesis": "force, quaternion" + (", tip velocity" if with_velocity else ""),
                               "temporal": spec.to_dict() if spec is not None else None},
                    "extractors": {}}
    saved: dict[str, object] = {}
    curves = {}
    names = [n for n in EXTRACTORS if n != "temporal" or spec is not None]
    if "physics" in names and not has_velocity:
        names.remove("physics")
    splits = (("block", split_block), ("random", 1))
    if rigs is not None:  # the rig-independent extractor alone
        names, splits = ["temporal"], (("block", split_block),)
        report["rigs"] = list(rigs)
        report["evaluated_on_rig"] = seed
    # The thesis' deep network on the random split runs longest: started first, it does not keep
    # one core busy alone at the end.
    fits = [(name, split, block) for split, block in reversed(splits) for name in reversed(names) if name != "physics"]
    start = time.perf_counter()
    trained = dict(zip(((name, split) for name, split, _ in fits),
                       _train_networks([task_for(name, block) for name, _, block in fits], [f"{n}, {s} split" for n, s, _ in fits],
                                       jobs, train_many)))
    report["wall_time_s"] = time.perf_counter() - start
    report["jobs"] = jobs
    for split, block in splits:
        for name in names:
            if name == "physics":
                part = split_indices(n_samples, TFEConfig().split, seed, block)
                model = PhysicsBaseline.fit(dataset.x[part.train], dataset.y[part.train], dataset.tip_vel_m_s[part.train])
                entry = {"mass_kg": model.mass_kg}
            else:
                result = trained[(name, split)]
                part = result.split
                model = NumpyTFE(result.params)
                entry = {"epochs": int(result.epochs_run), "best_epoch": int(result.best_epoch),
                         "train_time_s": float(result.train_time_s)}
                if len(result.member_epochs) > 1:
                    entry["member_epochs"] = [int(e) for e in result.member_epochs]
                if split == "block":
                    curves[name] = result
            test_set = _subset(sets["data"], part.test)
            entry["test"] = error_metrics(_predict(name, model, test_set), test_set.y)
            for other in EVAL_SETS:
                if other in sets:
                    entry[other] = error_metrics(_predict(name, model, sets[other]), sets[other].y)
            report["extractors"].setdefault(name, {})[split] = entry
            if split == "block":
                saved[name] = model

    main = "temporal" if "temporal" in saved else "thesis"
    paths = {main: out, **{n: out.with_suffix(f".{n}.npz") for n in saved if n != main}}
    try:
        for name, path in paths.items():
            if name == "physics":
                saved[name].save(path)
            else:
                save_model(path, _with_provenance(curves[name].params, rigs, data, seed, quick, split_block, command, version))
    except OSError as exc:
        return fail(f"cannot write {exc.filename or out}: {exc.strerror or exc}")
    # The keys the report had before: the saved network's block-split figures and the baseline's.
    legacy = report["extractors"][main]["block"]
    report.update({k: legacy[k] for k in ("test", *EVAL_SETS, "epochs", "best_epoch") if k in legacy})
    report["model"] = main
    if "physics" in report["extractors"]:
        report["baseline"] = report["extractors"]["physics"]["block"]
    plot = out.with_suffix(".loss.png")
    plot_loss_curve(curves[main].history, plot, title=f"TFE training ({main})")
    figures = [plot]
    if "new_path" in sets:
        figures.append(out.with_suffix(".paths.png"))
        _plot_new_path(figures[-1], sets["new_path"], {n: saved[n] for n in saved})
    if json_path:
        from shared.files import write_json

        write_json(json_path, report)
    _print_report(report)
    print(f"wrote {', '.join(str(p) for p in paths.values())}, {', '.join(str(f) for f in figures)}"
          + (f" and {json_path}" if json_path else ""))
    return 0


def _with_provenance(params, rigs: tuple[int, ...] | None, data: str | None, seed: int, quick: bool, split_block: int,
                     command: str | None, version: str):
    """A network with how it was made; the network of ``--rigs`` with its tare too."""
    from dataclasses import replace

    from follower.tfe.features import FEATURE_LAYOUT
    from follower.world import WorldConfig

    world = WorldConfig()
    provenance = {
        "command": command or "nima train-tfe" + (f" --rigs {','.join(str(r) for r in rigs)}" if rigs else "")
                              + (f" --data {data}" if data else "") + f" --seed {seed}" + (" --quick" if quick else "")
                              + f" --split-block {split_block}",
        "rig": "recording" if data else "simulated",
        "training": dict(params.config),
        "history": params.history,
        "code_version": version,
    }
    if params.history is not None:
        provenance["feature_layout"] = FEATURE_LAYOUT
    if data:
        provenance["data"] = str(data)
    else:
        samples = QUICK_SAMPLES if quick else SAMPLES
        provenance.update({
            "rig_seeds": list(rigs) if rigs else [seed],
            "path_seeds": [r + 1000 for r in rigs] if rigs else [seed + 1000],
            "samples_per_rig": samples // len(rigs) if rigs else samples,
            "fine_share": FINE_SHARE,
            "world": {"tool_mass_kg": world.tool_mass_kg, "spread": world.spread, "bias_max_n": world.bias_max_n,
                      "trocar_law": world.trocar_law},
        })
    if rigs is None:
        return replace(params, provenance=provenance)
    provenance.update({"evaluated_on_rig": seed, "tare_s": TARE_S})
    return replace(params, tare={"kind": "nominal-weight", "tool_mass_kg": world.tool_mass_kg}, provenance=provenance)


def _train_networks(tasks: list, labels: list[str], jobs: int, train_many) -> list:
    """``train_many`` with its progress on stderr (``nima_app.train_progress``)."""
    from nima_app.train_progress import TrainProgress

    with TrainProgress([(label, t.config.members, t.config.max_epochs) for t, label in zip(tasks, labels)], jobs) as shown:
        return train_many(tasks, workers=jobs, progress=shown.epoch, member_done=shown.member_done)


def _print_report(report: dict) -> None:
    fmt = lambda v: "/".join(f"{x:.3f}" for x in v)  # noqa: E731
    print(f"TFE: {report['samples']} samples; MAE per axis x/y/z [N]; block split of {report['split_block']} samples, "
          "random = the thesis' per-sample split")
    columns = [(key, key.replace("_", " ")) for key in ("test", *EVAL_SETS)]
    print(f"  {'extractor':<10} {'split':<7} " + " ".join(f"{title:>17}" for _, title in columns))
    for name, splits in report["extractors"].items():
        for split, entry in splits.items():
            cells = [fmt(entry[key]["mae_n"]) if key in entry else "—" for key, _ in columns]
            epochs = entry.get("member_epochs", [entry["epochs"]] if "epochs" in entry else [])
            extra = f"  ({' + '.join(str(e) for e in epochs)} epochs)" if epochs else ""
            print(f"  {name:<10} {split:<7} " + " ".join(f"{c:>17}" for c in cells) + extra)
    if "jobs" in report:
        one_core = sum(e.get("train_time_s", 0.0) for splits in report["extractors"].values() for e in splits.values())
        print(f"  networks trained in {report['wall_time_s'] / 60:.1f} min on {report['jobs']} "
              f"process{'es' if report['jobs'] > 1 else ''} ({one_core / 60:.1f} min of training, one core each)")


def _plot_new_path(path: Path, data: _Inputs, models: dict) -> None:
    """The tip force along z on the first seconds of the new path: truth and each extractor."""
    from matplotlib.figure import Figure

    n = min(len(data.y), 1000)
    t = np.arange(n) * 16 / 2000.0
    fig = Figure(figsize=(9, 6), dpi=110)
    axes = [fig.add_subplot(3, 1, i + 1) for i in range(3)]
    for axis, ax in enumerate(axes):
        ax.plot(t, data.y[:n, axis], color="black", lw=1.4, label="true tip force")
        first = _subset(data, np.arange(n))
        for name, model in models.items():
            pred = _predict(name, model, first)
            ax.plot(t, pred[:, axis], lw=0.9, label=name)
        ax.set_ylabel(f"f_{'xyz'[axis]} [N]")
        ax.grid(True, alpha=0.3)
    axes[0].set_title("A path the extractors never saw")
    axes[0].legend(ncol=4, fontsize=8)
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(path)
