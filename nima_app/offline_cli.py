"""The offline commands' shared part (``nima identify`` and ``nima compare``): the method
options, the ``OfflineConfig`` they make, a run with a progress bar, and the run's summary.
"""

from __future__ import annotations

import argparse

import numpy as np

from nima_app.arg_types import non_negative, parse_orders, positive
from nima_app.round_trip_flags import retire_one_way


def add_method_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("method")
    g.add_argument("--round-trip-s", type=non_negative, default=0.0,
                   help="round-trip delay between leader and follower [s] (default 0). Offline the recording is both "
                        "sides' motion, so only the way back is delayed: a model reaches the leader half the round trip "
                        "after the last sample it was identified from")
    retire_one_way(g, "--delay-s", "--round-trip-s", "s")
    g.add_argument("--window-s", type=positive, default=0.3, help="identification window [s] (default 0.3, the thesis' δt)")
    g.add_argument("--orders", type=parse_orders, default=(1, 2, 3, 4, 5), help="polynomial orders to choose from, e.g. 1-5 (NIMA, default) or 1 (IMA)")
    g.add_argument("--gate", choices=("presence", "velocity"), default="presence",
                   help="presence: force while the handle is held (the 'held' column; without it the handle counts as held). "
                        "velocity: the thesis' rule, no force below 1 mm/s, made smooth (default presence)")
    from shared.nima.window import IdentifyConfig, ModelKind

    g.add_argument("--model", choices=[k.value for k in ModelKind], default=IdentifyConfig().model.value,
                   help="what the follower identifies: the window's polynomial (nima, the thesis), the long-memory law "
                        f"(memory) or both (nima+memory); see shared/nima/layers.py (default {IdentifyConfig().model.value})")
    g.add_argument("--motion-def", choices=("contact_onset", "increment"), default="contact_onset",
                   help="motion variable u: displacement since contact onset (default) or the thesis' literal increment over --increment-s")
    g.add_argument("--increment-s", type=positive, default=0.3, help="lag of the increment definition [s] (default 0.3)")
    g.add_argument("--selection", choices=("bic", "holdout"), default="bic",
                   help="order selection: Bayesian information criterion (default) or error on the newest 60 ms held out of the fit")
    g.add_argument("--update-hz", type=positive, default=100.0, help="rate at which the follower publishes a model [Hz] (default 100)")
    g.add_argument("--max-force-n", type=positive, default=8.0, help="largest rendered force [N] (default 8)")
    g.add_argument("--dfr", action="store_true",
                   help="direct force reflection instead of NIMA, the baseline: render the measured force itself, delayed by half the round trip")


def offline_config(args: argparse.Namespace):
    """The ``OfflineConfig`` of the method options; ValueError (one line) for a combination that cannot run."""
    from nima_app.offline import OfflineConfig
    from shared.motion import MotionConfig
    from shared.nima import IdentifyConfig, RenderConfig

    if args.model != "nima" and args.motion_def == "increment" and not args.dfr:
        raise ValueError(f"--motion-def increment needs --model nima (not {args.model}): the long-memory law is a "
                         "function of the indentation since contact onset")
    holdout = min(0.06, 0.2 * args.window_s)
    return OfflineConfig(
        identify=IdentifyConfig(window_s=args.window_s, orders=args.orders, selection=args.selection, holdout_s=holdout,
                                model=args.model),
        motion=MotionConfig(definition=args.motion_def, increment_s=args.increment_s),
        render=RenderConfig(gate=args.gate, max_force_n=args.max_force_n),
        one_way_s=args.round_trip_s / 2,
        update_hz=args.update_hz,
        direct=args.dfr,
    )


def run_reporting(rec, config, advance):
    """``run_offline`` on a recording, calling ``advance(samples)`` about 200 times on the way."""
    from nima_app.offline import run_offline

    step = max(len(rec.t_s) // 200, 1)
    return run_offline(rec.t_s, rec.pos_m, rec.force_n, rec.held, config,
                       progress=lambda j: advance(step) if j % step == step - 1 else None)


def run_with_progress(rec, config, label: str):
    from tqdm import tqdm

    with tqdm(total=len(rec.t_s), desc=label, unit="sample", disable=None, leave=False, mininterval=0.5) as bar:
        return run_reporting(rec, config, bar.update)


def summarize(rec, result, args: argparse.Namespace, reference_n: np.ndarray | None = None,
              reference: str = "measured") -> dict:
    """Order statistics, errors and kick-back of an offline run.

    Errors are against ``reference_n`` (the recording's own force by default; ``reference``
    names it) while the handle is held, and against zero where the ``held`` column is 0: the right
    force for a released handle (``nima_app/metrics.py``). Without a ``held`` column every row
    counts as held, as for the presence gate. ``mae_n``, ``mae_axis_n`` and the phases' "all"
    are every row against its own reference; the ``phase`` column only groups rows.
    """
    from nima_app.metrics import kickback, phase_stats, scored_against

    reference_n = rec.force_n if reference_n is None else reference_n
    released = None if rec.held is None else ~np.asarray(rec.held, dtype=bool)
    phase = rec.phase if rec.phase is not None else np.full(len(rec.t_s), "all")
    stats = phase_stats(result.force_n, reference_n, phase, released, reference)
    target = scored_against(reference_n, released)
    summary = {
        "rows": int(len(rec.t_s)),
        "duration_s": float(rec.t_s[-1] - rec.t_s[0]),
        "method": {"name": "dfr" if args.dfr else ("ima" if args.orders == (1,) else "nima"), "orders": list(args.orders),
                   "model": args.model, "window_s": args.window_s, "round_trip_s": args.round_trip_s, "gate": args.gate,
                   "motion_def": args.motion_def, "selection": args.selection, "update_hz": args.update_hz},
        "windows": int(len(result.window_orders)),
        "order_histogram": result.order_histogram(),
        "nonlinear_fraction": result.nonlinear_fraction,
        "reference": stats["all"]["reference"],
        "mae_n": stats["all"]["mae_n"],
        "mae_axis_n": [float(x) for x in np.mean(np.abs(result.force_n - target), axis=0)],
    }
    if rec.phase is not None:
        summary["phases"] = stats
    if rec.held is not None:
        summary["kickback"] = kickback(rec.t_s, result.force_n, rec.held)
    return summary
