"""The temporal TFE the package ships for the simulated rig: its file, its refusals, and what it
does on rigs it was never trained on.

The file (``follower/tfe/models/sim_temporal.npz``) is the simulated rig's default extractor. It
was trained across 16 rig draws (seeds 1000–1015); the rigs here (seeds 0–4 and 7) are none of
them. Its bounds are checked, not its bytes: training is bit-identical on one host only.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from follower.tfe.extractor import SHIPPED_SIM_MODEL, TFEExtractor, load_extractor
from follower.tfe.features import FEATURE_LAYOUT, HistorySpec
from follower.tfe.inference import content_sha256, load_params, save_model
from nima_app.evaluate import summarize_run
from nima_app.lab import LabConfig, run_lab
from nima_app.scenario import PegTransfer
from shared.files import save_npz

SHORT = PegTransfer(free_end_s=1.0, carry_start_s=2.0, carry_end_s=2.4, release_s=3.6, end_s=4.2,
                    grasp_s=1.4, ungrasp_s=3.0, settle_s=0.4)
UNSEEN_RIG = 7


def test_the_shipped_file_loads_and_says_how_it_was_made() -> None:
    assert SHIPPED_SIM_MODEL.stat().st_size <= 2 * 1024 * 1024
    params = load_params(SHIPPED_SIM_MODEL)
    prov = params.provenance
    assert prov["rig"] == "simulated"
    assert prov["command"].startswith("nima train-tfe --rigs ")
    assert prov["feature_layout"] == FEATURE_LAYOUT
    assert prov["content_sha256"] == content_sha256(params)
    assert prov["code_version"].startswith("0.")
    assert len(prov["rig_seeds"]) >= 8 and not set(prov["rig_seeds"]) & {0, 1, 2, 3, 4, UNSEEN_RIG}
    # The layout the code makes: the spec it was trained with is the default one, and the
    # network takes its feature vectors.
    assert params.history == HistorySpec().to_dict() == prov["history"]
    assert params.weights[0].shape[1] == HistorySpec().width
    assert params.tare == {"kind": "nominal-weight", "tool_mass_kg": 0.8}
    assert isinstance(load_extractor(), TFEExtractor)


def _entries(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as archive:
        return {key: archive[key] for key in archive.files}


def test_a_file_whose_metadata_does_not_match_is_refused_in_one_line(tmp_path: Path) -> None:
    entries = _entries(SHIPPED_SIM_MODEL)
    prov = json.loads(entries["provenance_json"].item())

    other_layout = dict(entries, provenance_json=np.array(json.dumps({**prov, "feature_layout": "sample9/0"})))
    save_npz(tmp_path / "layout.npz", **other_layout)
    with pytest.raises(ValueError, match=r"feature layout 'sample9/0', this code makes") as err:
        load_params(tmp_path / "layout.npz")
    assert "\n" not in str(err.value)

    altered = dict(entries, W0=entries["W0"] * 1.001)
    save_npz(tmp_path / "altered.npz", **altered)
    with pytest.raises(ValueError, match="does not match its content_sha256") as err:
        load_params(tmp_path / "altered.npz")
    assert "\n" not in str(err.value)

    # A history the file's inputs do not fit is refused before anything else.
    history = json.loads(entries["history_json"].item())
    wider = dict(entries, history_json=np.array(json.dumps({**history, "lags_s": [*history["lags_s"], 0.08]})))
    save_npz(tmp_path / "history.npz", **wider)
    with pytest.raises(ValueError, match="inputs, but its history makes feature vectors of"):
        load_params(tmp_path / "history.npz")

    # Saved again through save_model, a changed model gets its own hash and loads.
    params = load_params(SHIPPED_SIM_MODEL)
    save_model(tmp_path / "resaved.npz", replace(params, biases=(params.biases[0] + 0.0, *params.biases[1:])))
    assert load_params(tmp_path / "resaved.npz").provenance["content_sha256"] == prov["content_sha256"]


def test_it_tares_like_the_follower_and_subtracts_the_offset() -> None:
    ext = load_extractor()
    assert not ext.tared
    with pytest.raises(RuntimeError, match="tare"):
        ext.extract(np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3))
    quat = np.array([0.0, 1.0, 0.0, 0.0])  # the tool pointing down
    for _ in range(10):
        ext.add_tare_sample(np.array([1.0, -2.0, 0.5]), quat)
    ext.finish_tare()
    assert ext.tared
    from follower.tip_force import NominalTare

    tare = NominalTare(0.8)
    tare.add_tare_sample(np.array([1.0, -2.0, 0.5]), quat)
    tare.finish_tare()
    np.testing.assert_allclose(ext.offset_n, tare.offset_n)


def _lab(seed: int, extractor: str):
    config = LabConfig(method="nima", seed=seed, extractor=extractor)
    return summarize_run(run_lab(config, SHORT), SHORT, 0.0)


def test_on_a_rig_it_never_saw_it_extracts_the_tip_force_within_bounds() -> None:
    """End to end in the lab on the rig of seed 7 (its own tool, seal and ±2 N offset): the tip
    force the follower extracts in contact, against the noise-free one. The nominal compensation,
    which cannot know the seal, errs by 0.2 N along the shaft there; the bound is a quarter of
    that, and a network of another rig or a broken file fails it."""
    shipped = _lab(UNSEEN_RIG, "tfe")["extraction"]
    nominal = _lab(UNSEEN_RIG, "nominal")["extraction"]
    assert max(nominal["contact"]) > 0.15
    assert max(shipped["contact"]) < 0.05, shipped
    assert max(shipped["free"]) < 0.05, shipped


def test_a_real_rig_refuses_the_simulated_tfe_in_one_line(tmp_path: Path) -> None:
    from follower.service import FollowerServiceConfig, make_extractor

    with pytest.raises(ValueError, match="trained on the simulated rig, it cannot serve a real one"):
        make_extractor(FollowerServiceConfig(rig="hardware", extractor="tfe", tfe_model=str(SHIPPED_SIM_MODEL)))
    with pytest.raises(ValueError, match="on a real rig needs tfe_model"):
        make_extractor(FollowerServiceConfig(rig="hardware", extractor="tfe"))
    # The default: the shipped TFE on the simulated rig, the nominal compensation on hardware.
    assert isinstance(make_extractor(FollowerServiceConfig()), TFEExtractor)
    assert type(make_extractor(FollowerServiceConfig(rig="hardware"))).__name__ == "NominalCompensation"
    # As documented: the command line, one line on stderr, before any device is opened.
    run = subprocess.run([sys.executable, "-m", "nima_app.cli", "follower", "--duration-s", "1", "--set", "rig=hardware",
                          "--set", "extractor=tfe", "--set", f"tfe_model={SHIPPED_SIM_MODEL}"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode != 0
    lines = [line for line in run.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "trained on the simulated rig" in lines[0], run.stderr


def test_the_remake_command_makes_a_file_of_its_kind_within_bounds(tmp_path: Path) -> None:
    """The shipped file's command, shortened (``--quick``, two rigs): a remade file is checked by
    its bounds and what it says of itself, not by its bytes, which differ across hosts."""
    pytest.importorskip("torch")
    from nima_app.train_tfe import run_train_tfe

    out, report = tmp_path / "m.npz", tmp_path / "m.json"
    assert run_train_tfe(str(out), str(report), quick=True, rigs=(1000, 1001), jobs=1) == 0
    params = load_params(out)
    assert params.tare == {"kind": "nominal-weight", "tool_mass_kg": 0.8}
    assert params.provenance["rig_seeds"] == [1000, 1001] and params.provenance["evaluated_on_rig"] == 0
    new_path = json.loads(report.read_text())["extractors"]["temporal"]["block"]["new_path"]["mae_n"]
    assert max(new_path) < 0.12, new_path  # one network, 40 epochs; the nominal compensation's z: 0.2 N
    assert run_train_tfe(str(out), None, quick=True, rigs=(0, 1), jobs=1) == 2  # the rig it is judged on is not one of them
