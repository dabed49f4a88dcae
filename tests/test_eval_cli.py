"""``nima eval`` as a user runs it: one real run at zero delay, its progress, and its input checks."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import matplotlib.image
import pytest

NIMA = Path(sys.executable).with_name("nima")
from nima_app.evaluate import METHODS  # noqa: E402
PHASE_KEYS = {"free", "contact", "released", "all"}


def _nima(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    cmd = [str(NIMA)] if NIMA.exists() else [sys.executable, "-m", "nima_app.cli"]
    return subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def eval_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    # Both into a folder that does not exist yet, as in the README's quick start.
    json_path, plots = out / "new" / "eval.json", out / "new"
    proc = _nima("eval", "--round-trips-s", "0", "--json", str(json_path), "--plots", str(plots))
    return proc, json_path, plots


def test_eval_exits_zero_and_prints_a_line_per_method(eval_run) -> None:
    proc, json_path, plots = eval_run
    assert proc.returncode == 0, proc.stderr
    rows = [line.split() for line in proc.stdout.splitlines() if line.split() and line.split()[0] in METHODS]
    assert [r[0] for r in rows] == list(METHODS)
    for r in rows:
        assert float(r[1]) == 0.0  # the round-trip column
        assert r[-1] in ("yes", "NO")
    by = {r[0]: r for r in rows}
    assert by["dfr"][-3:-1] == ["≥", "2000"]  # DFR never lets go of the handle: a lower bound
    assert "released: zero" in proc.stdout
    assert "tip force extracted in the follower against the noise-free one, MAE x/y/z [N], mean of the runs: free " in proc.stdout
    assert f"wrote {json_path}" in proc.stdout
    for name in ("forces.png", "error_histograms.png", "orders.png"):
        assert str(plots / name) in proc.stdout


def _check_phases(phases: dict, reference: str) -> None:
    assert set(phases) >= PHASE_KEYS
    for name in PHASE_KEYS:
        for key in ("mae_n", "sd_n"):
            value = phases[name][key]
            assert isinstance(value, float) and math.isfinite(value) and value >= 0.0, (name, key, value)
    assert [phases[p]["reference"] for p in ("free", "contact", "released")] == [reference, reference, "zero"]
    # All: every sample against its phase's reference, so the phases' mean weighted by samples.
    weighted = sum(phases[p]["mae_n"] * phases[p]["samples"] for p in ("free", "contact", "released"))
    assert phases["all"]["mae_n"] == pytest.approx(weighted / phases["all"]["samples"])


def test_eval_json_matches_the_schema(eval_run) -> None:
    proc, json_path, _ = eval_run
    assert proc.returncode == 0, proc.stderr
    report = json.loads(json_path.read_text())
    assert report["scenario"] == "peg-transfer"
    assert report["seed"] == 0
    assert report["noise_n"] == pytest.approx(0.03)
    results = report["results"]
    assert isinstance(results, list) and len(results) == len(METHODS)
    assert [r["method"] for r in results] == list(METHODS)
    assert report["round_trips_s"] == [0.0]
    for r in results:
        assert r["round_trip_s"] == 0.0
        _check_phases(r["phases"], "measured")
        _check_phases(r["phases_vs_true"], "true")
        assert 0.0 < r["max_force_n"] <= 8.0
        assert 0.0 <= r["nonlinear_fraction"] <= 1.0
        assert set(r["kickback"]) >= {"peak_after_release_n", "time_to_below_0_05_n_s", "settled"}
        assert r["kickback"]["time_to_below_0_05_n_s"] >= 0.0
        assert isinstance(r["stable"], bool)
        # the nominal compensation's own error, per phase and axis
        assert set(r["extraction"]) == {"free", "contact", "released"}
        for mae in r["extraction"].values():
            assert len(mae) == 3 and all(math.isfinite(v) and v > 0.0 for v in mae)
    by = {r["method"]: r for r in results}
    assert by["ima"]["nonlinear_fraction"] == 0.0
    assert by["nima"]["nonlinear_fraction"] > 0.0
    assert by["nima"]["stable"]
    # The headline of the comparison: DFR pushes the released handle, NIMA does not.
    assert by["dfr"]["kickback"]["time_to_below_0_05_n_s"] > 0.1 and by["dfr"]["kickback"]["settled"] is False
    for method in ("nima", "memory", "nima+memory"):
        assert by[method]["stable"]
        assert by[method]["kickback"]["time_to_below_0_05_n_s"] < 0.05 and by[method]["kickback"]["settled"] is True
        # Scored against zero, the released phase is where DFR errs and the models do not.
        assert by[method]["phases"]["released"]["mae_n"] < 0.05 < 1.0 < by["dfr"]["phases"]["released"]["mae_n"]


def test_eval_runs_the_same_rig_under_another_noise_draw(eval_run, tmp_path) -> None:
    proc0, json0, _ = eval_run
    assert proc0.returncode == 0, proc0.stderr
    json1 = tmp_path / "draw1.json"
    proc = _nima("eval", "--round-trips-s", "0", "--noise-draw", "1", "--json", str(json1))
    assert proc.returncode == 0, proc.stderr
    assert "scenario peg-transfer, seed 0, noise draw 1;" in proc.stdout
    assert "noise draw" not in proc0.stdout
    r0, r1 = json.loads(json0.read_text()), json.loads(Path(json1).read_text())
    assert (r0["noise_draw"], r1["noise_draw"]) == (0, 1)
    for a, b in zip(r0["results"], r1["results"]):
        assert a["method"] == b["method"]
        # Other noise: other errors, of the same size (one rig, one scenario).
        ea, eb = a["phases_vs_true"]["contact"]["mae_n"], b["phases_vs_true"]["contact"]["mae_n"]
        assert ea != eb and 0.5 < eb / ea < 2.0


def test_eval_rejects_a_negative_noise_draw() -> None:
    proc = _nima("eval", "--noise-draw", "-1", timeout=60)
    assert proc.returncode == 2 and "--noise-draw" in proc.stderr


def test_eval_keeps_stdout_for_results_and_tells_progress_on_stderr(eval_run) -> None:
    proc, _, _ = eval_run
    assert "runs done" not in proc.stdout
    lines = [line for line in proc.stderr.splitlines() if line.startswith("nima eval: ")]
    # Not a terminal: a line at the start and one per finished run instead of a bar.
    assert lines[0] == f"nima eval: {len(METHODS)} runs on 2 workers"
    assert [line.split()[2] for line in lines[1:]] == [f"{k}/{len(METHODS)}" for k in range(1, len(METHODS) + 1)]


def test_eval_writes_readable_plots(eval_run) -> None:
    proc, _, plots = eval_run
    assert proc.returncode == 0, proc.stderr
    for name in ("forces.png", "error_histograms.png", "orders.png"):
        image = matplotlib.image.imread(plots / name)
        assert image.ndim == 3 and image.shape[2] in (3, 4)
        assert image.shape[0] >= 200 and image.shape[1] >= 300, (name, image.shape)
        assert image.std() > 0.01  # not a blank canvas


@pytest.mark.parametrize("round_trips", ["-1", "abc", "", "0,nan", "0,,-0.5"])
def test_eval_rejects_bad_round_trips_with_exit_code_2(round_trips: str, tmp_path) -> None:
    json_path = tmp_path / "never.json"
    proc = _nima("eval", f"--round-trips-s={round_trips}", "--json", str(json_path), timeout=60)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert "--round-trips-s" in proc.stderr and "round trips" in proc.stderr
    assert not json_path.exists()


def test_eval_rejects_negative_round_trip_given_as_separate_argument() -> None:
    proc = _nima("eval", "--round-trips-s", "-1", timeout=60)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
