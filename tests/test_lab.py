"""The closed loop in the in-process lab, on a shortened peg transfer.

Each run takes about 3 s; the module needs eight, computed once, two at a time in worker
processes (which also makes the determinism check a cross-process one).
"""

from __future__ import annotations

import json
import math
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

from nima_app.evaluate import summarize_run
from nima_app.lab import LabConfig, run_lab
from nima_app.scenario import PHASES, PegTransfer

SCENARIO = PegTransfer(free_end_s=1.0, carry_start_s=2.0, carry_end_s=2.4, release_s=3.6, end_s=4.2,
                       grasp_s=1.4, ungrasp_s=3.0, settle_s=0.4)
METHODS = ("nima", "ima", "dfr")
ONE_WAY_DELAYS = (0.0, 0.15)  # 0 and 0.3 s round trip


RUN_KEYS = [(m, d, 0.0, 0) for m in METHODS for d in ONE_WAY_DELAYS] + [("nima", 0.0, 0.0, 1), ("nima", 0.0, 0.2, 0)]
"""(method, one-way delay, loss, replica): replica 1 repeats a configuration for determinism."""


def _lab(key):
    method, one_way_s, loss, _ = key
    return run_lab(LabConfig(method=method, one_way_s=one_way_s, loss=loss), SCENARIO)


_RUNS: dict = {}


@pytest.fixture(scope="module", autouse=True)
def _lab_runs():
    with ProcessPoolExecutor(max_workers=2) as pool:
        _RUNS.update(zip(RUN_KEYS, pool.map(_lab, RUN_KEYS)))
    yield
    _RUNS.clear()


def _run(method: str, one_way_s: float = 0.0, loss: float = 0.0, replica: int = 0):
    return _RUNS[(method, one_way_s, loss, replica)]


def _magnitude(run) -> np.ndarray:
    return np.linalg.norm(run.rendered_n, axis=1)


def test_scenario_fields_are_consistent() -> None:
    s = SCENARIO
    assert s.rest_s < s.free_end_s < s.grasp_s < s.carry_start_s < s.carry_end_s < s.ungrasp_s
    assert s.ungrasp_s < s.release_s - s.settle_s < s.release_s < s.end_s
    assert s.duration_s == s.end_s


def test_same_config_gives_identical_rendered_forces() -> None:
    first = _run("nima")
    second = _run("nima", replica=1)
    assert first is not second
    assert np.array_equal(first.rendered_n, second.rendered_n)
    assert np.array_equal(first.measured_n, second.measured_n)
    assert np.array_equal(first.window_orders, second.window_orders)
    assert first.counters == second.counters


def test_run_covers_the_scenario_at_the_expected_rates() -> None:
    run = _run("nima")
    n_leader = int(round(SCENARIO.duration_s * run.config.device.rate_hz))
    assert len(run.leader_t_s) == n_leader
    assert len(run.follower_t_s) == 2 * n_leader
    assert np.all(np.diff(run.leader_t_s) > 0)
    # There was contact: the true tip force got to something a surgeon feels, and so did the rendering.
    assert np.max(np.linalg.norm(run.true_n, axis=1)) > 0.5
    contact = SCENARIO.phase_index(run.leader_t_s) == 1
    assert np.max(_magnitude(run)[contact]) > 0.5
    # Nothing touches in free motion before the tool reaches the surface.
    early = run.follower_t_s < SCENARIO.rest_s + 0.3
    assert np.max(np.linalg.norm(run.true_n[early], axis=1)) == 0.0


def test_hand_releases_nima_drops_the_force_dfr_kicks_back() -> None:
    for delay in ONE_WAY_DELAYS:
        nima, dfr = _run("nima", delay), _run("dfr", delay)
        for run in (nima, dfr):
            t = run.leader_t_s
            # The device's clock runs one 1 ms tick behind the lab's, hence the 2 ms margin.
            assert np.all(run.held[t < SCENARIO.release_s])
            assert not np.any(run.held[t >= SCENARIO.release_s + 0.002])
        late = nima.leader_t_s >= SCENARIO.release_s + 0.05
        assert late.sum() > 400
        assert np.max(_magnitude(nima)[late]) < 0.05, delay
        # DFR keeps pushing the released handle with the force still measured at the tissue.
        late = dfr.leader_t_s >= SCENARIO.release_s + 0.05
        assert np.max(_magnitude(dfr)[late]) > 0.2, delay
        kick = summarize_run(dfr, SCENARIO, 2 * delay)["kickback"]
        assert kick["time_to_below_0_05_n_s"] > 0.3
        assert summarize_run(nima, SCENARIO, 2 * delay)["kickback"]["time_to_below_0_05_n_s"] < 0.05


@pytest.mark.parametrize("delay", ONE_WAY_DELAYS)
@pytest.mark.parametrize("method", METHODS)
def test_rendered_force_is_finite_and_bounded(method: str, delay: float) -> None:
    run = _run(method, delay)
    assert np.all(np.isfinite(run.rendered_n))
    assert np.all(np.isfinite(run.handle_pos_m))
    assert np.all(_magnitude(run) <= run.config.render.max_force_n * (1 + 1e-12))
    assert np.max(_magnitude(run)) > 0.3  # it did render something


PHASE_KEYS = set(PHASES) | {"all"}


def _check_phases(phases: dict) -> None:
    assert set(phases) == PHASE_KEYS
    for name, stats in phases.items():
        assert set(stats) >= {"mae_n", "sd_n"}
        assert math.isfinite(stats["mae_n"]) and stats["mae_n"] >= 0.0, name
        assert math.isfinite(stats["sd_n"]) and stats["sd_n"] >= 0.0, name


@pytest.mark.parametrize("delay", ONE_WAY_DELAYS)
def test_summary_has_the_eval_schema(delay: float) -> None:
    summaries = {m: summarize_run(_run(m, delay), SCENARIO, 2 * delay) for m in METHODS}
    for method, s in summaries.items():
        assert {"method", "round_trip_s", "phases", "phases_vs_true", "max_force_n", "nonlinear_fraction",
                "kickback", "stable"} <= set(s)
        assert s["method"] == method
        assert s["round_trip_s"] == 2 * delay
        _check_phases(s["phases"])
        _check_phases(s["phases_vs_true"])
        assert s["max_force_n"] == pytest.approx(float(np.max(_magnitude(_run(method, delay)))))
        assert {"peak_after_release_n", "time_to_below_0_05_n_s"} <= set(s["kickback"])
        assert isinstance(s["stable"], bool)
        assert 0.0 <= s["nonlinear_fraction"] <= 1.0
        json.dumps(s)  # serialisable as it stands
    assert summaries["ima"]["nonlinear_fraction"] == 0.0
    assert summaries["nima"]["nonlinear_fraction"] > 0.0
    assert summaries["dfr"]["nonlinear_fraction"] == 0.0  # no models at all
    assert summaries["nima"]["stable"] and summaries["ima"]["stable"]
    # Orders the follower chose: IMA only ever 1, NIMA sometimes more.
    assert np.all(_run("ima", delay).window_orders == 1)
    assert np.any(_run("nima", delay).window_orders > 1)


@pytest.mark.parametrize("method", METHODS)
def test_clean_run_counters(method: str) -> None:
    run = _run(method)
    c = run.counters
    assert c["leader_invalid"] == 0
    assert c["follower_invalid"] == 0
    assert c["leader_dropped"] == 0
    assert c["to_leader"]["lost"] == 0 and c["to_follower"]["lost"] == 0
    assert c["to_follower"]["sent"] == len(run.leader_t_s)  # one motion message per haptic tick
    active_s = SCENARIO.duration_s - 0.2  # after the follower's tare
    if method == "dfr":
        assert abs(c["to_leader"]["sent"] - 1000.0 * active_s) <= 2 + 0.002 * 1000.0 * active_s
    else:  # on change: at most every 100 Hz model, at least the 50 ms keep-alive
        assert 20.0 * active_s - 2 <= c["to_leader"]["sent"] <= 100.0 * active_s + 2
    assert c["to_leader"]["bytes"] > c["to_leader"]["sent"] * 20
    assert c["to_follower"]["bytes"] > c["to_follower"]["sent"] * 20
    if method != "dfr":
        assert len(run.window_orders) == c["to_leader"]["sent"]


def test_lossy_link_loses_messages_and_stays_bounded() -> None:
    run = _run("nima", 0.0, 0.2)
    c = run.counters
    assert c["to_leader"]["lost"] > 0 and c["to_follower"]["lost"] > 0
    assert abs(c["to_follower"]["lost"] / c["to_follower"]["sent"] - 0.2) < 0.05
    assert c["leader_invalid"] == 0 and c["follower_invalid"] == 0
    assert len(run.leader_t_s) == int(round(SCENARIO.duration_s * run.config.device.rate_hz))
    assert np.all(np.isfinite(run.rendered_n))
    assert np.all(_magnitude(run) <= run.config.render.max_force_n * (1 + 1e-12))
    # Losing a fifth of the messages changes the run, yet the loop still renders contact.
    assert not np.array_equal(run.rendered_n, _run("nima").rendered_n)
    contact = SCENARIO.phase_index(run.leader_t_s) == 1
    assert np.max(_magnitude(run)[contact]) > 0.5
    assert summarize_run(run, SCENARIO, 0.0)["stable"]


def test_the_noisy_oracle_is_the_true_force_plus_the_sensors_noise() -> None:
    """``true+noise`` adds white noise of the sensor's SD to the world's noise-free tip force."""
    short = PegTransfer(rest_s=0.1, free_end_s=0.3, carry_start_s=0.5, carry_end_s=0.6, release_s=0.8, end_s=1.0,
                        grasp_s=0.4, ungrasp_s=0.7, settle_s=0.15)
    noisy = run_lab(LabConfig(method="nima", extractor="true+noise"), short)
    error = noisy.measured_n - noisy.true_n
    noise_n = LabConfig().world.noise_n
    assert np.all(np.abs(error.mean(axis=0)) < 0.1 * noise_n)
    np.testing.assert_allclose(error.std(axis=0), noise_n, rtol=0.1)
    # The summary's extraction error is that noise, axis by axis and phase by phase: the MAE of
    # white noise is its SD × √(2/π); the noise-free oracle's is zero.
    for phase, mae in summarize_run(noisy, short, 0.0)["extraction"].items():
        np.testing.assert_allclose(mae, noise_n * math.sqrt(2.0 / math.pi), rtol=0.15, err_msg=phase)
    exact = summarize_run(run_lab(LabConfig(method="nima", extractor="true"), short), short, 0.0)["extraction"]
    assert exact == {phase: [0.0, 0.0, 0.0] for phase in ("free", "contact", "released")}
    with pytest.raises(ValueError, match="true\\+noise"):
        run_lab(LabConfig(extractor="oracle"), short)
