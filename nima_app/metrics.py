"""Figures of merit for rendered force: errors against a reference, per phase, and kick-back.

An error is the Euclidean norm of the 3-D difference between the rendered and the reference
force at a sample; MAE is its mean, SD its standard deviation.

The reference is what the leader should have rendered. While the surgeon holds the handle that
is the force measured for the same motion (or the noise-free tip force); once the handle is
released it is zero, whatever the tool still presses on: a released handle must not be pushed.
So released samples are scored against zero (``scored_against``), and a phase's entry names its
reference. "all" is every sample against its own reference: the mean over the phases weighted
by their samples.
"""

from __future__ import annotations

import numpy as np

KICKBACK_LEVEL_N = 0.05
"""Force below which a released handle counts as unloaded."""

RELEASED_REFERENCE = "zero"
"""The reference of a released sample."""


def error_norm(rendered_n: np.ndarray, reference_n: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.asarray(rendered_n) - np.asarray(reference_n), axis=-1)


def scored_against(reference_n: np.ndarray, released: np.ndarray | None) -> np.ndarray:
    """The reference per sample: ``reference_n`` while held, zero where ``released``."""
    reference_n = np.array(reference_n, dtype=float)
    if released is not None:
        reference_n[np.asarray(released, dtype=bool)] = 0.0
    return reference_n


def error_stats(rendered_n: np.ndarray, reference_n: np.ndarray, mask: np.ndarray | None = None) -> dict:
    """MAE and SD over the samples in ``mask`` (all by default); None for both when there are none."""
    err = error_norm(rendered_n, reference_n)
    if mask is not None:
        err = err[np.asarray(mask, dtype=bool)]
    if err.size == 0:
        return {"mae_n": None, "sd_n": None, "samples": 0}
    return {"mae_n": float(err.mean()), "sd_n": float(err.std()), "samples": int(err.size)}


def axis_mae(estimate_n: np.ndarray, reference_n: np.ndarray, mask: np.ndarray | None = None) -> list[float] | None:
    """MAE of each axis of ``estimate_n`` against ``reference_n`` over the samples in ``mask``
    (all by default); None when there are none."""
    err = np.abs(np.asarray(estimate_n, dtype=float) - np.asarray(reference_n, dtype=float))
    if mask is not None:
        err = err[np.asarray(mask, dtype=bool)]
    return [float(v) for v in err.mean(axis=0)] if len(err) else None


def first_touch_unknown(t_s: np.ndarray, reference_n: np.ndarray, round_trip_s: float, on_n: float = 0.3) -> tuple[float | None, np.ndarray]:
    """When the hand first touched (the first sample whose reference force reaches ``on_n``)
    and the samples of the round trip after it: news of a contact reaches the leader one round
    trip after the hand made it, so over that interval no method that learns the tissue from
    the follower can know there is one. (None, all False) when nothing was touched."""
    t_s = np.asarray(t_s, dtype=float)
    touching = np.flatnonzero(np.linalg.norm(np.asarray(reference_n, dtype=float), axis=1) >= on_n)
    if touching.size == 0:
        return None, np.zeros(len(t_s), dtype=bool)
    t_touch = float(t_s[touching[0]])
    return t_touch, (t_s >= t_touch) & (t_s < t_touch + round_trip_s)


def _reference_name(released: np.ndarray, held_reference: str) -> str:
    if not released.any():
        return held_reference
    return RELEASED_REFERENCE if released.all() else f"{held_reference} while held, {RELEASED_REFERENCE} where released"


def phase_stats(rendered_n: np.ndarray, reference_n: np.ndarray, phase: np.ndarray, released: np.ndarray | None = None,
                reference: str = "measured", labels: tuple[str, ...] | None = None) -> dict[str, dict]:
    """Error statistics for each phase label and for all, each with the name of its reference.

    Samples where ``released`` is True are scored against zero, the others against
    ``reference_n`` (named ``reference``). Phases come in ``labels`` order, or in order of first
    appearance; "all" is every sample against its own reference.
    """
    phase = np.asarray(phase)
    released = np.zeros(len(phase), dtype=bool) if released is None else np.asarray(released, dtype=bool)
    target = scored_against(reference_n, released)
    names = labels if labels is not None else tuple(str(p) for p in dict.fromkeys(phase.tolist()))
    out = {}
    for name in (*names, "all"):
        mask = np.ones(len(phase), dtype=bool) if name == "all" else phase == name
        out[name] = {**error_stats(rendered_n, target, mask), "reference": _reference_name(released[mask], reference)}
    return out


def kickback(t_s: np.ndarray, rendered_n: np.ndarray, held: np.ndarray) -> dict | None:
    """After each release (held 1 → 0): the peak rendered force, the time until it stays below
    ``KICKBACK_LEVEL_N`` and the largest change in one tick (counting the drop at the release
    itself, from the last held sample), worst over releases; None when the hand never lets go.

    A force that has not settled by the next grasp (or the end of the recording) counts the
    whole released interval, a lower bound, and ``settled`` is False.
    """
    held = np.asarray(held, dtype=bool)
    rendered_n = np.asarray(rendered_n, dtype=float)
    releases = np.flatnonzero(held[:-1] & ~held[1:]) + 1
    if releases.size == 0:
        return None
    magnitude = np.linalg.norm(rendered_n, axis=1)
    peak, settle, step, settled = 0.0, 0.0, 0.0, True
    for start in releases:
        regrab = np.flatnonzero(held[start:])
        stop = start + (regrab[0] if regrab.size else len(held) - start)
        seg = magnitude[start:stop]
        peak = max(peak, float(seg.max()))
        step = max(step, float(np.max(np.linalg.norm(np.diff(rendered_n[start - 1 : stop], axis=0), axis=1))))
        above = np.flatnonzero(seg >= KICKBACK_LEVEL_N)
        if above.size == 0:
            continue
        last = start + above[-1]
        if last + 1 < stop:
            settle = max(settle, float(t_s[last + 1] - t_s[start]))
        else:
            settled = False
            settle = max(settle, float(t_s[stop - 1] - t_s[start]))
    return {"releases": int(releases.size), "peak_after_release_n": peak, "time_to_below_0_05_n_s": settle,
            "settled": settled, "max_step_after_release_n": step}


def kickback_ms_text(kick: dict | None) -> str:
    """A kick-back time for a table, in ms: ``≥ T`` when the force had not settled (T is then
    the whole released interval), ``-`` without a release."""
    if kick is None:
        return "-"
    ms = 1e3 * kick["time_to_below_0_05_n_s"]
    return f"{ms:.0f}" if kick["settled"] else f"≥ {ms:.0f}"
