"""Figures of merit: error statistics and kick-back after release."""

from __future__ import annotations

import numpy as np
import pytest

from nima_app.metrics import error_stats, kickback, phase_stats


def test_error_is_the_euclidean_norm() -> None:
    rendered = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0]])
    stats = error_stats(rendered, np.zeros((2, 3)))
    assert stats["mae_n"] == pytest.approx(2.5)
    assert stats["sd_n"] == pytest.approx(2.5)
    assert np.isnan(error_stats(rendered, rendered, np.zeros(2, bool))["mae_n"])


def test_phase_stats_keep_phase_order_and_add_all() -> None:
    phase = np.array(["free", "contact", "contact", "free"])
    out = phase_stats(np.ones((4, 3)), np.zeros((4, 3)), phase)
    assert list(out) == ["free", "contact", "all"]
    assert out["contact"]["samples"] == 2


def test_kickback_time_and_peak() -> None:
    t = np.arange(10) * 0.001
    held = np.array([1, 1, 1, 0, 0, 0, 0, 0, 0, 0])
    force = np.zeros((10, 3))
    force[3:6, 2] = [1.0, 0.5, 0.2]  # decays to zero at t = 6 ms
    out = kickback(t, force, held)
    assert out == {"releases": 1, "peak_after_release_n": 1.0, "time_to_below_0_05_n_s": pytest.approx(0.003), "settled": True}
    assert kickback(t, force, np.ones(10)) is None


def test_kickback_that_never_settles_is_finite_and_flagged() -> None:
    t = np.arange(10) * 0.001
    held = np.array([1, 1, 0, 0, 0, 0, 0, 0, 0, 0])
    force = np.zeros((10, 3))
    force[:, 0] = 1.0
    out = kickback(t, force, held)
    assert out["settled"] is False
    assert out["time_to_below_0_05_n_s"] == pytest.approx(0.007)
