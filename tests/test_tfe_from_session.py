"""From a session on a rig to a TFE trained for it, as the README gives the path for a real rig:
record (``--session-record`` with ``record_sensor``), convert (``nima tfe-data``), train
(``nima train-tfe --data``), verify (its report and provenance), use (``tfe_model``). Here on a
recording of the simulated rig, the one rig with a reference tip force on hand.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from nima_app.services_demo import run_arms

pytest.importorskip("torch")


def _nima(*args: str, timeout_s: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "nima_app.cli", *args], capture_output=True, text=True, timeout=timeout_s)


def test_a_session_recording_becomes_a_tfe_the_follower_uses(tmp_path: Path) -> None:
    session = tmp_path / "follower.rec"
    run_arms(tmp_path / "run", ("left",), 4.0, "nima", 0,
             follower_extra=("--session-record", str(session), "--set", "record_sensor=true"))
    csv = tmp_path / "data.csv"
    done = _nima("tfe-data", str(session), "--out", str(csv))
    assert done.returncode == 0, done.stderr
    assert "sensor samples at 2000 Hz" in done.stdout
    rows = csv.read_text().splitlines()
    assert rows[0].startswith("fx_robot_n,fy_robot_n,fz_robot_n,qw,qx,qy,qz,fx_tip_n") and rows[0].endswith("px_m,py_m,pz_m")
    assert len(rows) - 1 >= 2000 * 4  # every sample of at least the leader's 4 s

    model = tmp_path / "rig.npz"
    report = tmp_path / "rig.json"
    trained = _nima("train-tfe", "--data", str(csv), "--quick", "--jobs", "1", "--out", str(model), "--json", str(report))
    assert trained.returncode == 0, trained.stderr
    result = json.loads(report.read_text())
    test_mae = result["extractors"]["temporal"]["block"]["test"]["mae_n"]
    assert max(test_mae) < 0.3, test_mae  # verify: its error on the samples it was not trained on
    from follower.tfe.inference import load_params

    provenance = load_params(model).provenance
    assert provenance["rig"] == "recording" and provenance["data"] == str(csv)

    # use: a follower started with it (a rig's own network: nothing to tare, its offset learnt)
    stats = tmp_path / "follower.json"
    used = _nima("follower", "--duration-s", "1.5", "--set", "extractor=tfe", "--set", f"tfe_model={model}",
                 "--stats", str(stats), timeout_s=120)
    assert used.returncode == 0, used.stderr
    assert json.loads(stats.read_text())["samples"] > 0


def test_a_recording_without_the_sensor_samples_is_refused_in_one_line(tmp_path: Path) -> None:
    session = tmp_path / "follower.rec"
    run_arms(tmp_path / "run", ("left",), 1.0, "nima", 0, follower_extra=("--session-record", str(session)))
    done = _nima("tfe-data", str(session), "--out", str(tmp_path / "data.csv"))
    assert done.returncode == 2
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "record_sensor=true" in lines[0], done.stderr
    assert not (tmp_path / "data.csv").exists()
    missing = _nima("tfe-data", str(tmp_path / "absent.rec"), "--out", str(tmp_path / "data.csv"))
    assert missing.returncode == 2 and "cannot read" in missing.stderr
