"""nima compare on a shortened manoeuvre: it runs and writes what it says."""

from __future__ import annotations

import json

import matplotlib.image

from nima_app.compare import VARIANTS, run_compare


def test_compare_writes_tables_csvs_summary_and_plot(tmp_path, capsys) -> None:
    assert run_compare(tmp_path, seed=3, durations_s=(0.6, 1.6, 0.5, 0.4)) == 0
    out = capsys.readouterr().out
    for name in VARIANTS:
        assert name in out
        assert (tmp_path / f"{name}.csv").is_file()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary["variants"]) == set(VARIANTS)
    nima, dfr = summary["variants"]["nima"], summary["variants"]["dfr"]
    assert 0.0 < nima["nonlinear_fraction"] <= 1.0
    assert nima["phases"]["contact"]["mae_n"] > 0
    # DFR keeps pushing after the release; NIMA's presence gate does not.
    assert dfr["kickback"]["time_to_below_0_05_n_s"] > 0.1
    assert nima["kickback"]["time_to_below_0_05_n_s"] < 0.01
    assert {"still", "moving"} <= set(summary["release"])
    image = matplotlib.image.imread(tmp_path / "forces.png")
    assert image.shape[0] > 400 and image.shape[1] > 800
