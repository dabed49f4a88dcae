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
    assert dfr["kickback"]["time_to_below_0_05_n_s"] > 0.1 and dfr["kickback"]["settled"] is False
    assert nima["kickback"]["time_to_below_0_05_n_s"] < 0.01 and nima["kickback"]["settled"] is True
    dfr_row = next(line for line in out.splitlines() if line.startswith("dfr "))
    assert dfr_row.split()[-2] == "≥"  # a lower bound: the force never settled
    # The released phase is scored against zero, the right force for a released handle.
    for phases in (nima["phases"], nima["vs_true"], dfr["phases"]):
        assert phases["released"]["reference"] == "zero"
    assert nima["phases"]["contact"]["reference"] == "measured" and nima["vs_true"]["contact"]["reference"] == "true"
    assert nima["phases"]["released"]["mae_n"] < 0.05 < 0.2 < dfr["phases"]["released"]["mae_n"]
    assert summary["round_trip_s"] == 0.0 and nima["method"]["round_trip_s"] == 0.0
    assert {"still", "moving"} <= set(summary["release"])
    image = matplotlib.image.imread(tmp_path / "forces.png")
    assert image.shape[0] > 400 and image.shape[1] > 800


def test_compare_in_parallel_prints_and_writes_what_one_process_does(tmp_path, capsys) -> None:
    """The variants and the release study in two processes: the same tables, CSVs and summary,
    byte for byte, as one after the other."""
    outs = {}
    for jobs in (1, 2):
        folder = tmp_path / f"jobs{jobs}"
        assert run_compare(folder, seed=3, durations_s=(0.6, 1.6, 0.5, 0.4), jobs=jobs) == 0
        outs[jobs] = capsys.readouterr().out.replace(str(folder), "OUT")
    assert outs[1] == outs[2]
    for path in sorted((tmp_path / "jobs1").iterdir()):
        if path.suffix in (".csv", ".json"):
            assert path.read_bytes() == (tmp_path / "jobs2" / path.name).read_bytes(), path.name
