"""Latency injected by the relay between two real services: NIMA stays bounded, DFR degrades."""

from __future__ import annotations

import pytest

from nima_app.services_demo import run_services, summarize

ONE_WAY_S = (0.0, 0.05, 0.3)


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = {}
    for method in ("nima", "dfr"):
        for delay in ONE_WAY_S:
            folder = tmp_path_factory.mktemp(f"{method}-{int(delay * 1e3)}ms")
            result = run_services(folder, duration_s=10.0, method=method, seed=0, delay_s=delay)
            summary = summarize(result, 10.0, delay)
            out[(method, delay)] = (summary, summary["max_force_n"])
    for (method, delay), (s, peak) in sorted(out.items()):
        print(f"{method} {delay * 1e3:5.0f} ms one way: contact MAE {s['render']['contact']['mae_n']:.3f} N, "
              f"peak {peak:.2f} N, latency p50 {s['latency_ms']['p50']}")
    return out


def test_relay_adds_the_requested_delay(sweep) -> None:
    for delay in ONE_WAY_S:
        latency = sweep[("nima", delay)][0]["latency_ms"]["p50"]
        assert delay * 1e3 <= latency <= delay * 1e3 + 30.0


def test_nima_error_stays_below_dfr_which_grows_with_delay(sweep) -> None:
    nima = {d: sweep[("nima", d)][0]["render"]["contact"]["mae_n"] for d in ONE_WAY_S}
    dfr = {d: sweep[("dfr", d)][0]["render"]["contact"]["mae_n"] for d in ONE_WAY_S}
    assert dfr[0.3] > dfr[0.0] + 1.0
    assert nima[0.05] < dfr[0.05] and nima[0.3] < dfr[0.3]


def test_nima_stays_bounded_at_every_delay(sweep) -> None:
    """The stability criterion of nima eval: never above 1.2 x the largest true tip force."""
    for delay in ONE_WAY_S:
        summary, peak = sweep[("nima", delay)]
        assert peak <= min(8.0, 1.2 * summary["max_true_force_n"]) + 1e-9
