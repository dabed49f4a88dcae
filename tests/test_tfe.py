"""The tip-force extractor: training (torch), the numpy export and its forward pass.

Training runs on a small synthetic problem, y = A·f + g(q) + noise, with a quick 3 × 64
network; one short run builds and trains the thesis' 11 × 64 network. The numpy-only tests
(format, corrupted files, no torch at import) run without torch; the training tests skip
when torch is not installed (``pip install -e '.[train]'``).
"""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from follower.tfe.inference import FORMAT_VERSION, NumpyTFE, TFEParams, load_params, save_model

NOISE_STD = 0.1
NOISE_MAE = NOISE_STD * np.sqrt(2 / np.pi)


def _problem(n: int = 3000, seed: int = 1, noise: float = NOISE_STD) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    f = rng.normal(0.0, 2.0, (n, 3))
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    a = np.array([[0.8, 0.1, 0.0], [0.0, -0.7, 0.2], [0.1, 0.0, 0.9]])
    g = np.stack([np.sin(2 * q[:, 0]) + q[:, 1] * q[:, 2], np.cos(q[:, 3]) * q[:, 0], q[:, 1] ** 2 - q[:, 2]], axis=1)
    return np.hstack([f, q]), f @ a.T + g + rng.normal(0.0, noise, (n, 3))


def _random_params(hidden: tuple[int, ...] = (16, 16), seed: int = 0) -> TFEParams:
    rng = np.random.default_rng(seed)
    sizes = (7, *hidden, 3)
    return TFEParams(
        weights=tuple(rng.normal(0, 1 / np.sqrt(i), (o, i)) for i, o in zip(sizes[:-1], sizes[1:])),
        biases=tuple(rng.normal(0, 0.1, o) for o in sizes[1:]),
        x_mean=rng.normal(size=7), x_std=rng.uniform(0.5, 2, 7),
        y_mean=rng.normal(size=3), y_std=rng.uniform(0.5, 2, 3),
        config={"hidden_layers": len(hidden)},
    )


def _reference_forward(p: TFEParams, x: np.ndarray) -> np.ndarray:
    """The documented network, literally: normalise, affine + ReLU, affine, de-normalise."""
    h = (x - p.x_mean) / p.x_std
    for w, b in zip(p.weights[:-1], p.biases[:-1]):
        h = np.maximum(h @ w.T + b, 0.0)
    return (h @ p.weights[-1].T + p.biases[-1]) * p.y_std + p.y_mean


# --------------------------------------------------------------------------- numpy only


def test_numpy_inference_does_not_import_torch() -> None:
    code = ("import sys, follower.tfe, follower.tfe.inference as m; "
            "m.NumpyTFE(m.TFEParams((__import__('numpy').zeros((3, 7)),), (__import__('numpy').zeros(3),), "
            "*[__import__('numpy').ones(k) for k in (7, 7, 3, 3)])).predict([0.0] * 7); "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_numpy_forward_matches_reference_single_and_batch(tmp_path: Path) -> None:
    params = _random_params()
    x = np.random.default_rng(3).normal(size=(50, 7))
    ref = _reference_forward(params, x)
    save_model(tmp_path / "m.npz", params)
    tfe = NumpyTFE.load(tmp_path / "m.npz")
    np.testing.assert_allclose(tfe.predict(x), ref, rtol=1e-12, atol=1e-12)
    single = np.array([tfe.predict(xi) for xi in x])
    np.testing.assert_allclose(single, ref, rtol=1e-12, atol=1e-12)
    first = tfe.predict(x[0])
    tfe.predict(x[1])
    np.testing.assert_array_equal(first, tfe.predict(x[0]))  # returned arrays are not the buffers
    assert tfe.predict(x[0]).shape == (3,) and tfe.predict(x[:5]).shape == (5, 3)
    with pytest.raises(ValueError, match="shape"):
        tfe.predict(np.zeros(6))
    loaded = tfe.params
    assert loaded.config == {"hidden_layers": 2} and loaded.hidden_sizes == (16, 16)


def test_load_rejects_corrupted_files(tmp_path: Path) -> None:
    good = tmp_path / "good.npz"
    save_model(good, _random_params())
    with np.load(good) as archive:
        entries = {k: archive[k] for k in archive.files}

    def write(name: str, **changes) -> Path:
        path = tmp_path / name
        data = {k: v for k, v in {**entries, **changes}.items() if v is not None}
        with open(path, "wb") as handle:
            np.savez(handle, **data)
        return path

    cases = {
        "truncated": None,
        "text": None,
        "missing": write("missing.npz", W1=None),
        "shape": write("shape.npz", W1=np.zeros((16, 15))),
        "outputs": write("outputs.npz", W2=np.zeros((4, 16)), b2=np.zeros(4)),
        "nan": write("nan.npz", b0=np.full(16, np.nan)),
        "std": write("std.npz", x_std=np.zeros(7)),
        "version": write("version.npz", format_version=np.array(FORMAT_VERSION + 1)),
        "format": write("format.npz", format=np.array("something-else")),
        "config": write("config.npz", config_json=np.array("{not json")),
    }
    raw = good.read_bytes()
    cases["truncated"] = tmp_path / "truncated.npz"
    cases["truncated"].write_bytes(raw[: len(raw) // 2])
    cases["text"] = tmp_path / "text.npz"
    cases["text"].write_text("hello")
    expected = {"truncated": "not a TFE model file", "text": "not a TFE model file", "missing": "lacks W1",
                "shape": "W1 has shape", "outputs": "outputs, expected 3", "nan": "b0 has non-finite",
                "std": "x_std must be positive", "version": "format version", "format": "not a TFE model file",
                "config": "JSON"}
    for name, path in cases.items():
        with pytest.raises(ValueError, match=expected[name]):
            NumpyTFE.load(path)
    with pytest.raises(ValueError, match="no such file"):
        load_params(tmp_path / "absent.npz")
    assert zipfile.is_zipfile(good) and json.loads(str(entries["config_json"])) == {"hidden_layers": 2}
    NumpyTFE.load(good)


# --------------------------------------------------------------------------- training (torch)


@pytest.fixture(scope="module")
def net():
    pytest.importorskip("torch")
    from follower.tfe import network

    return network


@pytest.fixture(scope="module")
def trained(net):
    x, y = _problem()
    seen = []
    result = net.train(x, y, net.TFEConfig(hidden_layers=3, max_epochs=60), progress=lambda *a: seen.append(a))
    return x, y, result, seen


def test_training_learns_the_synthetic_problem(trained) -> None:
    x, y, result, seen = trained
    h = result.history
    assert len(h.train) == len(h.val) == result.epochs_run + 1
    assert [s[0] for s in seen] == list(range(1, result.epochs_run + 1))
    assert seen[-1][1:] == (h.train[-1], h.val[-1])
    assert h.val[result.best_epoch] < h.val[0] / 100  # normalised MSE: ~3 → ~0.01
    split = result.split
    assert (len(split.train), len(split.val), len(split.test)) == (2000, 500, 500)  # 30 blocks: 20/5/5
    assert len(np.unique(np.concatenate([split.train, split.val, split.test]))) == len(x)
    for part in (split.train, split.val, split.test):  # whole blocks of 100 consecutive samples
        assert np.array_equal(np.sort(part).reshape(-1, 100) % 100, np.tile(np.arange(100), (len(part) // 100, 1)))
    mae = np.abs(NumpyTFE(result.params).predict(x[split.test]) - y[split.test]).mean()
    assert mae < 2.5 * NOISE_MAE, f"test MAE {mae:.3f} N against a noise MAE of {NOISE_MAE:.3f} N"
    assert result.train_time_s > 0 and result.params.config["hidden_layers"] == 3


def test_split_blocks_keep_neighbours_together(net) -> None:
    per_sample = net.split_indices(3000, (0.68, 0.17, 0.15), seed=0, block=1)
    assert (len(per_sample.train), len(per_sample.val), len(per_sample.test)) == (2040, 510, 450)
    blocks = net.split_indices(1050, (0.68, 0.17, 0.15), seed=0, block=100)  # 11 blocks, the last one short
    parts = (blocks.train, blocks.val, blocks.test)
    assert np.array_equal(np.sort(np.concatenate(parts)), np.arange(1050))
    owner = np.empty(1050, dtype=int)
    for i, part in enumerate(parts):
        owner[part] = i
    assert all(len(set(owner[b:b + 100])) == 1 for b in range(0, 1050, 100))
    with pytest.raises(ValueError, match="3 blocks"):
        net.split_indices(200, (0.68, 0.17, 0.15), seed=0, block=100)


def test_numpy_export_matches_torch_model(trained, net, tmp_path: Path) -> None:
    x, _, result, _ = trained
    save_model(tmp_path / "tfe.npz", result.params)
    tfe = NumpyTFE.load(tmp_path / "tfe.npz")
    xt = x[result.split.test]
    ref = net.torch_predict(result.model, xt)
    scale = np.abs(ref).max()
    assert np.abs(tfe.predict(xt) - ref).max() <= 1e-5 * scale
    assert np.abs(np.array([tfe.predict(xi) for xi in xt[:100]]) - ref[:100]).max() <= 1e-5 * scale


def test_thesis_architecture_builds_and_trains(net) -> None:
    x, y = _problem(n=1500)
    result = net.train(x, y, net.TFEConfig(max_epochs=4))
    linears = result.params.weights
    assert len(linears) == 12 and result.params.hidden_sizes == (64,) * 11
    assert linears[0].shape == (64, 7) and linears[-1].shape == (3, 64)
    assert result.history.val[-1] < result.history.val[0] / 5
    ref = net.torch_predict(result.model, x[:200])
    assert np.abs(NumpyTFE(result.params).predict(x[:200]) - ref).max() <= 1e-5 * np.abs(ref).max()


def test_training_is_deterministic(net) -> None:
    x, y = _problem(n=800)
    cfg = net.TFEConfig(hidden_layers=2, hidden_units=32, max_epochs=8, seed=5)
    a, b = net.train(x, y, cfg), net.train(x, y, cfg)
    np.testing.assert_array_equal(a.history.train, b.history.train)
    np.testing.assert_array_equal(a.history.val, b.history.val)
    for wa, wb in zip(a.params.weights + a.params.biases, b.params.weights + b.params.biases):
        np.testing.assert_array_equal(wa, wb)
    np.testing.assert_array_equal(a.split.test, b.split.test)
    c = net.train(x, y, net.TFEConfig(hidden_layers=2, hidden_units=32, max_epochs=8, seed=6))
    assert not np.array_equal(a.history.val, c.history.val)


def test_training_on_several_processes_gives_the_same_networks(net) -> None:
    """Members and networks trained two at a time in worker processes (spawned, one torch thread
    each) come out bit for bit as when trained one after the other here, with every epoch of
    every member reported to this process."""
    x, y = _problem(n=800)
    tasks = [net.TrainTask(x, y, net.TFEConfig(hidden_layers=2, hidden_units=16, max_epochs=5, seed=5, linear_skip=True,
                                               members=3)),
             net.TrainTask(x[:, :7], y, net.TFEConfig(hidden_layers=3, hidden_units=8, max_epochs=4, seed=2))]
    seen: dict[int, list] = {1: [], 2: []}
    here = net.train_many(tasks, workers=1, progress=lambda *a: seen[1].append(a))
    there = net.train_many(tasks, workers=2, progress=lambda *a: seen[2].append(a))
    for a, b in zip(here, there):
        for wa, wb in zip(a.params.weights + a.params.biases + (a.params.skip,), b.params.weights + b.params.biases + (b.params.skip,)):
            np.testing.assert_array_equal(wa, wb)
        np.testing.assert_array_equal(a.history.val, b.history.val)
        assert a.member_epochs == b.member_epochs and b.train_time_s > 0
    assert sorted(seen[2]) == sorted(seen[1]) and len(seen[1]) == 3 * 5 + 4
    assert {(t, m) for t, m, *_ in seen[2]} == {(0, 0), (0, 1), (0, 2), (1, 0)}
    single = net.train(x, y, tasks[0].config, workers=2)
    np.testing.assert_array_equal(single.params.weights[1], here[0].params.weights[1])


def test_an_ensemble_is_its_members_mean_in_one_network(net) -> None:
    """Members share the split and differ in their starting weights; the exported network is
    exactly the mean of theirs, and the first member is the single network of the same seed."""
    from follower.tfe.inference import ensemble_params

    x, y = _problem(n=800)
    cfg = net.TFEConfig(hidden_layers=2, hidden_units=16, max_epochs=6, seed=5, linear_skip=True)
    single = net.train(x, y, cfg)
    both = net.train(x, y, net.TFEConfig(**{**cfg.__dict__, "members": 2}))
    np.testing.assert_array_equal(both.split.test, single.split.test)
    np.testing.assert_array_equal(both.history.val, single.history.val)
    assert len(both.member_epochs) == 2 and both.params.hidden_sizes == (32, 32)
    members = [net.export_params(m, cfg) for m in both.model.members]
    for wa, wb in zip(members[0].weights, single.params.weights):
        np.testing.assert_array_equal(wa, wb)
    assert not np.array_equal(members[0].weights[0], members[1].weights[0])
    mean = (NumpyTFE(members[0]).predict(x[:50]) + NumpyTFE(members[1]).predict(x[:50])) / 2
    model = NumpyTFE(both.params)
    np.testing.assert_allclose(model.predict(x[:50]), mean, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.array([model.predict(xi) for xi in x[:50]]), mean, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(net.torch_predict(both.model, x[:50]), mean, rtol=1e-4, atol=1e-4)
    assert both.params.config["members"] == 2
    with pytest.raises(ValueError, match="different numbers of layers"):
        ensemble_params([_random_params((16, 16)), _random_params((16,))])
    with pytest.raises(ValueError, match="no members"):
        ensemble_params([])


def test_an_ensembles_blocks_are_multiplied_alone_and_a_dense_layer_is_not_taken_for_them() -> None:
    """The single-sample path multiplies an ensemble's hidden layers block by block; a network
    whose config says members but whose hidden layers are not block-diagonal is run densely.
    Both give the documented network's output."""
    import dataclasses

    from follower.tfe.inference import ensemble_params

    members = [_random_params((16, 16, 16), seed=s) for s in range(4)]
    ensemble = ensemble_params(members)
    x = np.random.default_rng(9).normal(size=(40, 7))
    mean = np.mean([_reference_forward(m, x) for m in members], axis=0)
    model = NumpyTFE(ensemble)
    assert model.members == 4 and model.blocked_layers == 2
    np.testing.assert_allclose(np.array([model.predict(xi) for xi in x]), mean, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(model.predict(x), mean, rtol=1e-10, atol=1e-12)
    dense = dataclasses.replace(_random_params((64, 64, 64)), config={"members": 4})
    model = NumpyTFE(dense)
    assert model.blocked_layers == 0
    np.testing.assert_allclose(np.array([model.predict(xi) for xi in x]), _reference_forward(dense, x), rtol=1e-10, atol=1e-12)


def test_the_compiled_single_sample_path_is_the_numpy_one_to_rounding() -> None:
    """``predict_input`` runs the compiled forward pass (follower/tfe/kernels.py) for networks
    whose hidden layers share one width, the shipped one among them; numpy's steps otherwise."""
    from follower.tfe.extractor import SHIPPED_SIM_MODEL

    rng = np.random.default_rng(12)
    shipped = NumpyTFE.load(SHIPPED_SIM_MODEL)
    thesis = NumpyTFE(_random_params((64,) * 11))
    for model in (shipped, thesis):
        assert model._compiled is not None
        for _ in range(50):
            model.input[:] = rng.normal(0.0, 3.0, model.n_inputs)
            got, want = model.predict_input(), model.predict_input_numpy()
            assert np.abs(got - want).max() <= 1e-12 * max(np.abs(want).max(), 1.0)
    uneven = _random_params((16, 8))
    model = NumpyTFE(uneven)
    assert model._compiled is None
    x = rng.normal(size=(20, 7))
    np.testing.assert_allclose(np.array([model.predict(xi) for xi in x]), _reference_forward(uneven, x), rtol=1e-12, atol=1e-12)


def test_early_stopping_restores_the_best_epoch(net) -> None:
    # Targets unrelated to the inputs: the validation loss stops improving at once, and the
    # network then over-fits the training split.
    rng = np.random.default_rng(2)
    x, y = rng.normal(size=(400, 7)), rng.normal(size=(400, 3))
    cfg = net.TFEConfig(hidden_layers=2, hidden_units=64, max_epochs=300, patience=8, learning_rate=3e-3)
    result = net.train(x, y, cfg)
    assert result.epochs_run < cfg.max_epochs
    assert result.epochs_run - result.best_epoch == cfg.patience
    assert result.best_epoch == result.history.best_epoch
    assert result.history.val[-1] > result.history.val[result.best_epoch]
    # The exported weights are the best epoch's: their validation MSE is the recorded one.
    p = result.params
    val = result.split.val
    pred_n = (NumpyTFE(p).predict(x[val]) - p.y_mean) / p.y_std
    mse = np.mean((pred_n - (y[val] - p.y_mean) / p.y_std) ** 2)
    assert mse == pytest.approx(result.history.val[result.best_epoch], rel=1e-4)


def test_config_validation(net) -> None:
    for bad in ({"hidden_layers": 0}, {"hidden_units": -1}, {"learning_rate": 0.0}, {"batch_size": 0},
                {"max_epochs": 0}, {"patience": 0}, {"members": 0}, {"split_block": 0}, {"split": (0.7, 0.2, 0.2)}, {"split": (0.9, 0.1, 0.0)},
                {"seed": -1}):
        with pytest.raises(ValueError):
            net.TFEConfig(**bad)
    with pytest.raises(ValueError, match="shape"):
        net.train(np.zeros((10, 6)), np.zeros((10, 3)))


def test_loss_curve_png(trained, net, tmp_path: Path) -> None:
    import matplotlib.image

    path = tmp_path / "loss.png"
    net.plot_loss_curve(trained[2].history, path)
    image = matplotlib.image.imread(path)
    assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100
    assert image[..., :3].std() > 0.01  # not blank
