"""Figures of merit: error statistics and kick-back after release."""

from __future__ import annotations

import numpy as np
import pytest

from nima_app.metrics import error_stats, kickback, kickback_ms_text, phase_stats


def test_error_is_the_euclidean_norm() -> None:
    rendered = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0]])
    stats = error_stats(rendered, np.zeros((2, 3)))
    assert stats["mae_n"] == pytest.approx(2.5)
    assert stats["sd_n"] == pytest.approx(2.5)
    assert error_stats(rendered, rendered, np.zeros(2, bool)) == {"mae_n": None, "sd_n": None, "samples": 0}


def test_phase_stats_keep_phase_order_and_add_all() -> None:
    phase = np.array(["free", "contact", "contact", "free"])
    out = phase_stats(np.ones((4, 3)), np.zeros((4, 3)), phase)
    assert list(out) == ["free", "contact", "all"]
    assert out["contact"]["samples"] == 2
    assert {entry["reference"] for entry in out.values()} == {"measured"}


def test_released_samples_are_scored_against_zero_and_all_against_each_ones_reference() -> None:
    phase = np.array(["contact", "contact", "released", "released"])
    rendered = np.array([[1.0, 0, 0], [1.0, 0, 0], [0.0, 0, 0], [2.0, 0, 0]])
    measured = np.array([[1.0, 0, 0], [0.0, 0, 0], [3.0, 0, 0], [3.0, 0, 0]])
    out = phase_stats(rendered, measured, phase, released=phase == "released", labels=("free", "contact", "released"))
    assert out["free"] == {"mae_n": None, "sd_n": None, "samples": 0, "reference": "measured"}
    assert out["contact"]["mae_n"] == pytest.approx(0.5) and out["contact"]["reference"] == "measured"
    assert out["released"]["mae_n"] == pytest.approx(1.0) and out["released"]["reference"] == "zero"
    # All: the sample-weighted mean of the phases, each sample against its own reference.
    assert out["all"]["mae_n"] == pytest.approx((0.5 * 2 + 1.0 * 2) / 4)
    assert out["all"]["reference"] == "measured while held, zero where released"


def test_kickback_time_and_peak() -> None:
    t = np.arange(10) * 0.001
    held = np.array([1, 1, 1, 0, 0, 0, 0, 0, 0, 0])
    force = np.zeros((10, 3))
    force[3:6, 2] = [1.0, 0.5, 0.2]  # decays to zero at t = 6 ms
    out = kickback(t, force, held)
    assert out == {"releases": 1, "peak_after_release_n": 1.0, "time_to_below_0_05_n_s": pytest.approx(0.003), "settled": True,
                   "max_step_after_release_n": pytest.approx(1.0)}  # the rise from zero at the release
    assert kickback_ms_text(out) == "3"
    assert kickback(t, force, np.ones(10)) is None
    assert kickback_ms_text(None) == "-"


def test_kickback_that_never_settles_is_finite_and_flagged() -> None:
    t = np.arange(10) * 0.001
    held = np.array([1, 1, 0, 0, 0, 0, 0, 0, 0, 0])
    force = np.zeros((10, 3))
    force[:, 0] = 1.0
    out = kickback(t, force, held)
    assert out["settled"] is False
    assert out["time_to_below_0_05_n_s"] == pytest.approx(0.007)
    assert kickback_ms_text(out) == "≥ 7"  # a lower bound: the whole released interval


def test_the_first_touch_is_unknown_for_one_round_trip() -> None:
    from nima_app.metrics import first_touch_unknown

    t = np.arange(0, 3, 1e-3)
    force = np.zeros((len(t), 3))
    force[t >= 1.2, 2] = 2.0  # touches at 1.2 s
    force[(t >= 2.0) & (t < 2.1), 2] = 0.0  # lifts and touches again: not a first touch
    t_touch, unknown = first_touch_unknown(t, force, 0.3)
    assert t_touch == pytest.approx(1.2)
    assert unknown.sum() == 300 and t[unknown][0] == pytest.approx(1.2) and t[unknown][-1] < 1.5
    assert first_touch_unknown(t, force, 0.0)[1].sum() == 0, "at zero delay nothing is unknown"
    assert first_touch_unknown(t, np.zeros_like(force), 0.3) == (None, pytest.approx(np.zeros(len(t), dtype=bool)))
