"""Figures of merit for rendered force: errors against a reference, per phase, and kick-back.

An error is the Euclidean norm of the 3-D difference between the rendered and the reference
force at a sample; MAE is its mean, SD its standard deviation.
"""

from __future__ import annotations

import numpy as np

KICKBACK_LEVEL_N = 0.05
"""Force below which a released handle counts as unloaded."""


def error_norm(rendered_n: np.ndarray, reference_n: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.asarray(rendered_n) - np.asarray(reference_n), axis=-1)


def error_stats(rendered_n: np.ndarray, reference_n: np.ndarray, mask: np.ndarray | None = None) -> dict[str, float]:
    err = error_norm(rendered_n, reference_n)
    if mask is not None:
        err = err[np.asarray(mask, dtype=bool)]
    if err.size == 0:
        return {"mae_n": float("nan"), "sd_n": float("nan"), "samples": 0}
    return {"mae_n": float(err.mean()), "sd_n": float(err.std()), "samples": int(err.size)}


def phase_stats(rendered_n: np.ndarray, reference_n: np.ndarray, phase: np.ndarray) -> dict[str, dict[str, float]]:
    """Error statistics for each phase label (in order of first appearance) and for all."""
    labels = list(dict.fromkeys(phase.tolist()))
    out = {str(p): error_stats(rendered_n, reference_n, phase == p) for p in labels}
    out["all"] = error_stats(rendered_n, reference_n)
    return out


def kickback(t_s: np.ndarray, rendered_n: np.ndarray, held: np.ndarray) -> dict[str, float] | None:
    """After each release (held 1 → 0): the peak rendered force and the time until it stays
    below ``KICKBACK_LEVEL_N``, worst over releases; None when the hand never lets go.

    A force that has not settled by the next grasp (or the end of the recording) counts the
    whole released interval, and ``settled`` is False.
    """
    held = np.asarray(held, dtype=bool)
    releases = np.flatnonzero(held[:-1] & ~held[1:]) + 1
    if releases.size == 0:
        return None
    magnitude = np.linalg.norm(rendered_n, axis=1)
    peak, settle, settled = 0.0, 0.0, True
    for start in releases:
        regrab = np.flatnonzero(held[start:])
        stop = start + (regrab[0] if regrab.size else len(held) - start)
        seg = magnitude[start:stop]
        peak = max(peak, float(seg.max()))
        above = np.flatnonzero(seg >= KICKBACK_LEVEL_N)
        if above.size == 0:
            continue
        last = start + above[-1]
        if last + 1 < stop:
            settle = max(settle, float(t_s[last + 1] - t_s[start]))
        else:
            settled = False
            settle = max(settle, float(t_s[stop - 1] - t_s[start]))
    return {"releases": int(releases.size), "peak_after_release_n": peak, "time_to_below_0_05_n_s": settle, "settled": settled}
