"""``nima eval`` as a user runs it: one real run at zero delay, and its input checks."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import matplotlib.image
import pytest

NIMA = Path(sys.executable).with_name("nima")
METHODS = ("nima", "ima", "dfr")
PHASE_KEYS = {"free", "contact", "released", "all"}


def _nima(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    cmd = [str(NIMA)] if NIMA.exists() else [sys.executable, "-m", "nima_app.cli"]
    return subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def eval_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    # Both into a folder that does not exist yet, as in the README's quick start.
    json_path, plots = out / "new" / "eval.json", out / "new"
    proc = _nima("eval", "--delays", "0", "--json", str(json_path), "--plots", str(plots))
    return proc, json_path, plots


def test_eval_exits_zero_and_prints_a_line_per_method(eval_run) -> None:
    proc, json_path, plots = eval_run
    assert proc.returncode == 0, proc.stderr
    rows = [line.split() for line in proc.stdout.splitlines() if line.split() and line.split()[0] in METHODS]
    assert [r[0] for r in rows] == list(METHODS)
    for r in rows:
        assert float(r[1]) == 0.0  # the delay column
        assert r[-1] in ("yes", "NO")
    assert f"wrote {json_path}" in proc.stdout
    for name in ("forces.png", "error_histograms.png", "orders.png"):
        assert str(plots / name) in proc.stdout


def _check_phases(phases: dict) -> None:
    assert set(phases) >= PHASE_KEYS
    for name in PHASE_KEYS:
        for key in ("mae_n", "sd_n"):
            value = phases[name][key]
            assert isinstance(value, float) and math.isfinite(value) and value >= 0.0, (name, key, value)


def test_eval_json_matches_the_schema(eval_run) -> None:
    proc, json_path, _ = eval_run
    assert proc.returncode == 0, proc.stderr
    report = json.loads(json_path.read_text())
    assert report["scenario"] == "peg-transfer"
    assert report["seed"] == 0
    assert report["noise_n"] == pytest.approx(0.03)
    results = report["results"]
    assert isinstance(results, list) and len(results) == 3
    assert [r["method"] for r in results] == list(METHODS)
    for r in results:
        assert r["delay_s"] == 0.0
        _check_phases(r["phases"])
        _check_phases(r["phases_vs_true"])
        assert 0.0 < r["max_force_n"] <= 8.0
        assert 0.0 <= r["nonlinear_fraction"] <= 1.0
        assert set(r["kickback"]) >= {"peak_after_release_n", "time_to_below_0_05_n_s"}
        assert r["kickback"]["time_to_below_0_05_n_s"] >= 0.0
        assert isinstance(r["stable"], bool)
    by = {r["method"]: r for r in results}
    assert by["ima"]["nonlinear_fraction"] == 0.0
    assert by["nima"]["nonlinear_fraction"] > 0.0
    assert by["nima"]["stable"]
    # The headline of the comparison: DFR pushes the released handle, NIMA does not.
    assert by["dfr"]["kickback"]["time_to_below_0_05_n_s"] > 0.1
    assert by["nima"]["kickback"]["time_to_below_0_05_n_s"] < 0.05


def test_eval_writes_readable_plots(eval_run) -> None:
    proc, _, plots = eval_run
    assert proc.returncode == 0, proc.stderr
    for name in ("forces.png", "error_histograms.png", "orders.png"):
        image = matplotlib.image.imread(plots / name)
        assert image.ndim == 3 and image.shape[2] in (3, 4)
        assert image.shape[0] >= 200 and image.shape[1] >= 300, (name, image.shape)
        assert image.std() > 0.01  # not a blank canvas


@pytest.mark.parametrize("delays", ["-1", "abc", "", "0,nan", "0,,-0.5"])
def test_eval_rejects_bad_delays_with_exit_code_2(delays: str, tmp_path) -> None:
    json_path = tmp_path / "never.json"
    proc = _nima("eval", f"--delays={delays}", "--json", str(json_path), timeout=60)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert "delays" in proc.stderr
    assert not json_path.exists()


def test_eval_rejects_negative_delay_given_as_separate_argument() -> None:
    proc = _nima("eval", "--delays", "-1", timeout=60)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
