"""The TFE data sets, the physics baseline, and nima train-tfe end to end (quick)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from follower.tfe.baseline import PhysicsBaseline
from follower.tfe.dataset import TFEDataset, load_csv, save_csv, simulate


@pytest.fixture(scope="module")
def data() -> TFEDataset:
    return simulate(samples=6000, seed=0)


def test_simulated_experiment_has_contact_and_free_motion(data) -> None:
    assert data.x.shape == (6000, 7) and data.y.shape == (6000, 3)
    contact = np.linalg.norm(data.y, axis=1) > 0.05
    assert 0.2 < contact.mean() < 0.8
    assert np.allclose(np.linalg.norm(data.x[:, 3:], axis=1), 1.0)
    assert np.all(np.einsum("ij,ij->i", data.x[1:, 3:], data.x[:-1, 3:]) > 0)  # sign-continuous quaternions


def test_no_contact_experiment_has_no_tip_force() -> None:
    free = simulate(samples=1000, seed=0, contact=False, path_seed=5)
    assert np.all(free.y == 0.0)


def test_physics_baseline_recovers_the_memoryless_rig_and_its_mass() -> None:
    from follower.world import SurgicalWorld, WorldConfig

    world = WorldConfig(trocar_law="coulomb-viscous")  # the law the baseline writes down
    data = simulate(samples=4000, seed=0, world=world)
    n = len(data)
    base = PhysicsBaseline.fit(data.x[: n // 2], data.y[: n // 2], data.tip_vel_m_s[: n // 2])
    err = np.abs(base.predict(data.x[n // 2 :], data.tip_vel_m_s[n // 2 :]) - data.y[n // 2 :])
    assert np.all(err.mean(axis=0) < 0.03)  # the sensor's noise alone: MAE 0.024 N for 0.03 N per axis
    assert base.mass_kg == pytest.approx(SurgicalWorld(world, seed=0).tool_mass_kg, rel=0.02)


def test_the_seal_is_what_the_physics_baseline_cannot_write_down(data) -> None:
    """On the default world the same fit leaves the seal's hysteresis, Stribeck peak, direction,
    depth and tilt dependence: along the shaft (z, the shaft is near vertical) several times the
    noise."""
    n = len(data)
    base = PhysicsBaseline.fit(data.x[: n // 2], data.y[: n // 2], data.tip_vel_m_s[: n // 2])
    err = np.abs(base.predict(data.x[n // 2 :], data.tip_vel_m_s[n // 2 :]) - data.y[n // 2 :]).mean(axis=0)
    assert err[2] > 3 * 0.024, err


def test_csv_round_trip_and_errors(data, tmp_path) -> None:
    path = tmp_path / "rec.csv"
    small = TFEDataset(data.x[:50], data.y[:50], data.tip_vel_m_s[:50])
    save_csv(path, small)
    back = load_csv(path)
    np.testing.assert_allclose(back.x, small.x, rtol=1e-8)
    np.testing.assert_allclose(back.y, small.y, rtol=1e-8, atol=1e-12)
    bad = tmp_path / "bad.csv"
    bad.write_text("fx_robot_n,fy_robot_n\n1,2\n")
    with pytest.raises(ValueError, match="missing column"):
        load_csv(bad)
    header = path.read_text().splitlines()[0]
    bad.write_text(header + "\n" + ",".join(["oops"] + ["0"] * (header.count(",") )) + "\n")
    with pytest.raises(ValueError, match="row 2"):
        load_csv(bad)


def test_fine_manipulation_moves_the_tip_by_millimetres_at_a_few_mm_per_s() -> None:
    from follower.tfe.dataset import FINE_SPAN_M

    def moves_and_slow_share(data):
        """Each 0.4 s segment's largest move along an axis [m], and the share of samples slower than 5 mm/s."""
        ends = data.stream.tip_pos_m[799::800]
        return np.abs(np.diff(ends, axis=0)).max(axis=1), np.mean(np.linalg.norm(data.stream.tip_vel_m_s, axis=1) < 0.005)

    # The workspace's segments: centimetres, slower than 5 mm/s only as they start and stop.
    moves, slow = moves_and_slow_share(simulate(samples=1500, seed=0))
    assert moves.max() > 10 * FINE_SPAN_M and slow < 0.05
    # Fine manipulation: each segment within its reach along every axis (the arm's lag keeps it inside).
    moves, slow = moves_and_slow_share(simulate(samples=1500, seed=0, fine_share=1.0))
    assert moves.max() <= FINE_SPAN_M and slow > 0.3


def test_train_tfe_quick_end_to_end(tmp_path) -> None:
    pytest.importorskip("torch")
    model, report = tmp_path / "tfe.npz", tmp_path / "tfe.json"
    proc = subprocess.run([sys.executable, "-m", "nima_app.cli", "train-tfe", "--quick", "--out", str(model), "--json", str(report),
                           "--play-widths-um", "5,10,20,40,160,640"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    # Not a terminal: a line as the training starts and one as each of the four networks ends.
    told = [line for line in proc.stderr.splitlines() if line.startswith("nima train-tfe: ")]
    assert told[0].startswith("nima train-tfe: 4 networks on ")
    done = [line for line in told if " done after " in line]
    assert len(done) == 4 and done[-1].endswith(" min") and "4/4 networks" in done[-1]
    assert {line.split(": ")[1].split(", network")[0] for line in done} == {
        f"{name}, {split} split" for name in ("temporal", "thesis") for split in ("block", "random")}
    r = json.loads(report.read_text())
    assert r["samples"] == 5000 and r["model"] == "temporal" and r["split_block"] == 100
    assert set(r["extractors"]) == {"temporal", "thesis", "physics"}
    for name, splits in r["extractors"].items():
        assert set(splits) == {"block", "random"}
        for entry in splits.values():
            for key in ("test", "new_path", "fine_path", "no_contact"):
                assert len(entry[key]["mae_n"]) == len(entry[key]["maxae_n"]) == len(entry[key]["rmse_n"]) == 3
            if name != "physics":
                assert 1 <= entry["epochs"] <= 40
    # The keys the report has always had: the saved network's block split and the baseline's.
    assert r["test"] == r["extractors"]["temporal"]["block"]["test"]
    assert r["baseline"]["new_path"] == r["extractors"]["physics"]["block"]["new_path"]
    # Even the quick temporal TFE extracts the 1–6 N of contact to a tenth of a newton on a path it
    # never saw, and beats the baseline along the shaft, where the seal's memory is.
    temporal, physics = r["extractors"]["temporal"]["block"], r["extractors"]["physics"]["block"]
    assert max(temporal["new_path"]["mae_n"]) < 0.1
    assert temporal["new_path"]["mae_n"][2] < physics["new_path"]["mae_n"][2]
    for suffix in (".loss.png", ".paths.png", ".thesis.npz", ".physics.npz"):
        assert model.with_suffix(suffix).exists()
    from follower.tfe.extractor import PhysicsExtractor, TFEExtractor, load_extractor

    assert load_extractor(model).temporal
    assert load_extractor(model).features.spec.play_widths_m == pytest.approx((5e-6, 1e-5, 2e-5, 4e-5, 1.6e-4, 6.4e-4))
    assert isinstance(load_extractor(model.with_suffix(".thesis.npz")), TFEExtractor)
    assert not load_extractor(model.with_suffix(".thesis.npz")).temporal
    physics_extractor = load_extractor(model.with_suffix(".physics.npz"))
    assert isinstance(physics_extractor, PhysicsExtractor)
    assert physics_extractor.extract(np.array([0.0, 0.0, -7.8]), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3)).shape == (3,)


def test_tfe_extractor_keeps_quaternion_signs_continuous(tmp_path) -> None:
    from follower.tfe.extractor import TFEExtractor
    from follower.tfe.inference import TFEParams, save_model

    rng = np.random.default_rng(0)
    sizes = [7, 8, 3]
    params = TFEParams(weights=[rng.normal(size=(sizes[i + 1], sizes[i])) for i in range(2)],
                       biases=[rng.normal(size=sizes[i + 1]) for i in range(2)],
                       x_mean=np.zeros(7), x_std=np.ones(7), y_mean=np.zeros(3), y_std=np.ones(3), config={})
    save_model(tmp_path / "m.npz", params)
    ex = TFEExtractor.load(tmp_path / "m.npz")
    assert ex.tared
    q = np.array([0.99, 0.1, 0.0, 0.0]) / np.linalg.norm([0.99, 0.1, 0.0, 0.0])
    raw = np.array([0.1, 0.2, -7.0])
    first = ex.extract(raw, q, np.zeros(3))
    flipped = ex.extract(raw, -q, np.zeros(3))  # the same rotation with the other sign
    np.testing.assert_allclose(first, flipped)


def test_follower_service_extractor_choice(tmp_path) -> None:
    from follower.service import FollowerServiceConfig, make_extractor
    from follower.tip_force import NominalCompensation

    from follower.tfe.extractor import TFEExtractor

    assert isinstance(make_extractor(FollowerServiceConfig(extractor="nominal")), NominalCompensation)
    assert isinstance(make_extractor(FollowerServiceConfig(extractor="tfe")), TFEExtractor)  # the shipped one
    with pytest.raises(ValueError, match="needs gravity_model"):
        make_extractor(FollowerServiceConfig(extractor="gravity"))
    with pytest.raises(ValueError, match="must be one of auto, nominal, gravity, tfe"):
        make_extractor(FollowerServiceConfig(extractor="magic"))
    with pytest.raises(ValueError, match="no such file"):
        make_extractor(FollowerServiceConfig(extractor="tfe", tfe_model=str(tmp_path / "absent.npz")))


def test_a_network_may_take_the_tip_velocity_as_well(tmp_path) -> None:
    pytest.importorskip("torch")
    from follower.tfe.extractor import TFEExtractor
    from follower.tfe.inference import save_model
    from follower.tfe.network import TFEConfig, train

    d = simulate(samples=1500, seed=0)
    result = train(np.hstack([d.x, d.tip_vel_m_s]), d.y, TFEConfig(hidden_layers=2, max_epochs=3, patience=3))
    save_model(tmp_path / "v.npz", result.params)
    ex = TFEExtractor.load(tmp_path / "v.npz")
    assert ex.model.n_inputs == 10
    out = ex.extract(d.x[0, :3], d.x[0, 3:], d.tip_vel_m_s[0])
    assert out.shape == (3,) and np.all(np.isfinite(out))
