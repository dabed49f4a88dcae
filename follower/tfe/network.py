"""Training the tip-force extractor with torch (thesis §3.3.4); the only module importing torch.

7 inputs [F_robot (3), q (4)] → ``hidden_layers`` × ``hidden_units`` ReLU → 3 linear outputs,
MSE loss, Adam, mini-batches of 32, inputs and outputs normalised with the training split's
mean and standard deviation, a seeded 68/17/15 split into training, validation and test sets,
up to 1000 epochs with early stopping on the validation loss (the best epoch's weights are
restored). The result is exported to ``inference.TFEParams`` for the numpy forward pass.

Losses are MSE in normalised output units (each tip-force axis divided by its training-split
standard deviation), evaluated full-batch at the end of every epoch for both the training and
the validation split; entry 0 of the history is the untrained network.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
import torch
from torch import nn

from follower.tfe.features import HistorySpec
from follower.tfe.inference import INPUT_WIDTHS, N_INPUTS, N_OUTPUTS, TFEParams, ensemble_params

STD_FLOOR = 1e-8
MEMBER_SEED_STEP = 1_000_003
"""Member k of an ensemble starts from torch seed ``seed + k × this`` (the split keeps ``seed``)."""


@dataclass(frozen=True)
class TFEConfig:
    hidden_units: int = 64
    hidden_layers: int = 11
    learning_rate: float = 1e-3
    batch_size: int = 32
    max_epochs: int = 1000
    patience: int = 30
    """Stop when the validation loss has not improved for this many epochs."""
    seed: int = 0
    split: tuple[float, float, float] = (0.68, 0.17, 0.15)
    """Fractions for training, validation and test."""
    linear_skip: bool = False
    """Add a linear path from inputs to outputs, started at the least-squares fit (the
    temporal TFE); the thesis' network has none."""
    members: int = 1
    """Networks trained from different starting weights (and batch orders) on the same split,
    their outputs averaged: one exported network, ``inference.ensemble_params``. Where the
    training data are thin (a shaft held still, say) the members guess differently; the mean
    of their guesses errs less than each (a deep ensemble: Lakshminarayanan, Pritzel and
    Blundell, NeurIPS 2017)."""
    split_block: int = 100
    """Consecutive samples that go to the same split together. A recording is a trajectory:
    with a per-sample random split (1, the thesis' protocol) every test sample sits between
    training samples a few milliseconds away, so the test error and the early stopping both
    measure interpolation along the path. Blocks of 100 samples (0.8 s of the simulated
    experiment, two waypoint segments) make validation and test approach the error on a new path."""

    def __post_init__(self) -> None:
        for name in ("hidden_units", "hidden_layers", "batch_size", "max_epochs", "patience", "members", "split_block"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"TFEConfig.{name} must be a positive integer, got {value!r}")
        if not (isinstance(self.learning_rate, (int, float)) and np.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"TFEConfig.learning_rate must be positive, got {self.learning_rate!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"TFEConfig.seed must be a non-negative integer, got {self.seed!r}")
        split = tuple(float(f) for f in self.split)
        if len(split) != 3 or not all(np.isfinite(f) and f > 0 for f in split):
            raise ValueError(f"TFEConfig.split must be three positive fractions, got {self.split!r}")
        if abs(sum(split) - 1.0) > 1e-9:
            raise ValueError(f"TFEConfig.split must sum to 1, got {sum(split):.6g}")
        object.__setattr__(self, "split", split)


@dataclass(frozen=True)
class Split:
    train: np.ndarray
    val: np.ndarray
    test: np.ndarray


@dataclass(frozen=True)
class LossHistory:
    train: np.ndarray
    """(epochs_run + 1,) training MSE (normalised units); entry 0 before any update."""
    val: np.ndarray
    """(epochs_run + 1,) validation MSE (normalised units)."""

    @property
    def best_epoch(self) -> int:
        """The epoch with the lowest validation loss (its weights are the ones kept)."""
        return int(np.argmin(self.val))


@dataclass(frozen=True)
class TrainResult:
    params: TFEParams
    """The exported network (best epoch), for ``inference.save_model`` / ``NumpyTFE``."""
    model: "TFEModule"
    """The torch network with the best weights, raw units in and out, in eval mode."""
    history: LossHistory
    split: Split
    epochs_run: int
    best_epoch: int
    train_time_s: float
    """The members' training time summed, each on one core [s]."""
    member_epochs: tuple[int, ...] = ()
    """Epochs each member ran (``history``, ``epochs_run`` and ``best_epoch`` are the first's)."""


def build_mlp(config: TFEConfig, n_inputs: int = N_INPUTS) -> nn.Sequential:
    """7 (or 10) → hidden_layers × hidden_units ReLU → 3 (float32, He-initialised, biases zero)."""
    layers: list[nn.Module] = []
    width = n_inputs
    for _ in range(config.hidden_layers):
        linear = nn.Linear(width, config.hidden_units)
        nn.init.kaiming_normal_(linear.weight, nonlinearity="relu")
        nn.init.zeros_(linear.bias)
        layers += [linear, nn.ReLU()]
        width = config.hidden_units
    out = nn.Linear(width, N_OUTPUTS)
    nn.init.xavier_uniform_(out.weight)
    nn.init.zeros_(out.bias)
    layers.append(out)
    return nn.Sequential(*layers)


class TFEModule(nn.Module):
    """The MLP between the normalisations: raw [F_robot, q] in, raw F_tip [N] out."""

    def __init__(self, mlp: nn.Module, x_mean: np.ndarray, x_std: np.ndarray,
                 y_mean: np.ndarray, y_std: np.ndarray) -> None:
        super().__init__()
        self.mlp = mlp
        for name, value in (("x_mean", x_mean), ("x_std", x_std), ("y_mean", y_mean), ("y_std", y_std)):
            self.register_buffer(name, torch.as_tensor(np.asarray(value), dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mlp((x - self.x_mean) / self.x_std) * self.y_std + self.y_mean


class SkipMLP(nn.Module):
    """An MLP plus a linear path from its inputs to its outputs: the temporal TFE's load is
    nearly linear in its inputs, which ReLU layers alone approximate only coarsely."""

    def __init__(self, mlp: nn.Sequential, skip: nn.Linear) -> None:
        super().__init__()
        self.layers = mlp
        self.skip = skip

    def __iter__(self):
        return iter(self.layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x) + self.skip(x)


class EnsembleMean(nn.Module):
    """The mean of several ``TFEModule``s' outputs (raw units in and out)."""

    def __init__(self, members: list[TFEModule]) -> None:
        super().__init__()
        self.members = nn.ModuleList(members)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack([m(x) for m in self.members]).mean(dim=0)


def export_params(model: TFEModule, config: TFEConfig | None = None, history: HistorySpec | None = None) -> TFEParams:
    linears = [m for m in model.mlp if isinstance(m, nn.Linear)]
    as_np = lambda t: t.detach().cpu().double().numpy().copy()  # noqa: E731
    return TFEParams(
        weights=tuple(as_np(m.weight) for m in linears),
        biases=tuple(as_np(m.bias) for m in linears),
        x_mean=as_np(model.x_mean), x_std=as_np(model.x_std),
        y_mean=as_np(model.y_mean), y_std=as_np(model.y_std),
        config=dataclasses.asdict(config) if config is not None else {},
        history=history.to_dict() if history is not None else None,
        skip=as_np(model.mlp.skip.weight) if isinstance(model.mlp, SkipMLP) else None,
    )


def split_indices(n: int, fractions: tuple[float, float, float], seed: int, block: int = 1) -> Split:
    """Blocks of ``block`` consecutive samples, in a seeded random order, cut into training,
    validation and test (each non-empty); ``block=1`` is a per-sample random split."""
    n_blocks = -(-n // block)
    if n_blocks < 3:
        raise ValueError(f"need at least 3 blocks to split, got {n} samples in blocks of {block}")
    perm = np.random.default_rng(seed).permutation(n_blocks)
    n_train = max(1, int(round(fractions[0] * n_blocks)))
    n_val = max(1, int(round(fractions[1] * n_blocks)))
    if n_train + n_val >= n_blocks:
        n_train = max(1, n_blocks - n_val - 1)

    def samples(blocks: np.ndarray) -> np.ndarray:
        idx = (blocks[:, None] * block + np.arange(block)).ravel()
        return idx[idx < n]  # the last block may be short

    return Split(*(samples(part) for part in (perm[:n_train], perm[n_train:n_train + n_val], perm[n_train + n_val:])))


def _check_data(x: np.ndarray, y: np.ndarray, width: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.ndim != 2 or (x.shape[1] not in INPUT_WIDTHS and (width is None or x.shape[1] != width)):
        wanted = f"(n, {width}) [the history's features]" if width is not None else "(n, 7) [F_robot, q] or (n, 10) [F_robot, q, v_tip]"
        raise ValueError(f"x must have shape {wanted}, got {x.shape}")
    if y.shape != (len(x), N_OUTPUTS):
        raise ValueError(f"y must have shape ({len(x)}, {N_OUTPUTS}) [F_tip], got {y.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("x and y must be finite")
    return x, y


class _TorchState:
    """Deterministic, few-threaded torch for the duration of a training run; restored after."""

    def __init__(self, threads: int = 1) -> None:
        self.threads = threads

    def __enter__(self) -> None:
        self._threads = torch.get_num_threads()
        self._det = torch.are_deterministic_algorithms_enabled()
        self._warn = torch.is_deterministic_algorithms_warn_only_enabled()
        torch.set_num_threads(self.threads)
        torch.use_deterministic_algorithms(True, warn_only=True)

    def __exit__(self, *exc) -> None:
        torch.set_num_threads(self._threads)
        torch.use_deterministic_algorithms(self._det, warn_only=self._warn)


@dataclass(frozen=True)
class TrainTask:
    """One network (or ensemble) to fit: ``train``'s arguments."""

    x: np.ndarray
    y: np.ndarray
    config: TFEConfig = TFEConfig()
    features: HistorySpec | None = None


@dataclass(frozen=True)
class _Prepared:
    """A task's data as every member trains on it: normalised with the training split's statistics."""

    xn: np.ndarray
    yn: np.ndarray
    split: Split
    x_mean: np.ndarray
    x_std: np.ndarray
    y_mean: np.ndarray
    y_std: np.ndarray


def _prepare(task: TrainTask) -> _Prepared:
    x, y = _check_data(task.x, task.y, task.features.width if task.features is not None else None)
    config = task.config
    split = split_indices(len(x), config.split, config.seed, config.split_block)
    x_mean, y_mean = x[split.train].mean(axis=0), y[split.train].mean(axis=0)
    x_std = np.maximum(x[split.train].std(axis=0), STD_FLOOR)
    y_std = np.maximum(y[split.train].std(axis=0), STD_FLOOR)
    return _Prepared((x - x_mean) / x_std, (y - y_mean) / y_std, split, x_mean, x_std, y_mean, y_std)


def train(x: np.ndarray, y: np.ndarray, config: TFEConfig = TFEConfig(),
          progress: Callable[[int, float, float], None] | None = None, features: HistorySpec | None = None,
          workers: int = 1) -> TrainResult:
    """Train the TFE on x (n, 7) = [F_robot, q] → y (n, 3) = F_tip, or, with ``features`` (a
    ``HistorySpec``), on its feature vectors x (n, features.width) (``follower.tfe.features``).

    ``progress(epoch, train_loss, val_loss)`` is called after every epoch (1-based) of every
    member. The same data and seed give the same history and weights, on any number of
    ``workers`` (processes, one member each at a time)."""
    report = None if progress is None else (lambda task, member, epoch, tr, va: progress(epoch, tr, va))
    return train_many([TrainTask(x, y, config, features)], workers=workers, progress=report)[0]


def train_many(tasks: list[TrainTask], workers: int = 1,
               progress: Callable[[int, int, int, float, float], None] | None = None,
               member_done: Callable[[int, int, int, float], None] | None = None) -> list[TrainResult]:
    """Train several networks, their members spread over ``workers`` processes (``shared.pool``;
    each member is seeded on its own, so the weights do not depend on who trains it or when).

    ``progress(task, member, epoch, train_loss, val_loss)`` is called after every epoch of every
    member, ``member_done(task, member, epochs_run, train_time_s)`` as each member ends, both in
    this process. A result's ``train_time_s`` is its members' training time summed (each on one
    core), not the time it took here."""
    from shared.pool import run_jobs

    prepared = [_prepare(t) for t in tasks]
    jobs = [(t, k) for t, task in enumerate(tasks) for k in range(task.config.members)]
    items = [(prepared[t], tasks[t].config, tasks[t].config.seed + MEMBER_SEED_STEP * k) for t, k in jobs]
    on_report = None if progress is None else (lambda j, epoch, tr, va: progress(*jobs[j], epoch, tr, va))
    on_result = None if member_done is None else (lambda j, out: member_done(*jobs[j], out.epochs_run, out.train_time_s))
    outcomes = run_jobs(_member_job, items, workers, on_report=on_report, on_result=on_result, start_method="spawn")
    results = []
    for t, (task, prep) in enumerate(zip(tasks, prepared)):
        mine = [outcomes[j] for j, (owner, _) in enumerate(jobs) if owner == t]
        modules = [TFEModule(_rebuilt(task.config, prep.xn.shape[1], m.state), prep.x_mean, prep.x_std, prep.y_mean,
                             prep.y_std).eval() for m in mine]
        if len(modules) == 1:
            model, params = modules[0], export_params(modules[0], task.config, task.features)
        else:
            model = EnsembleMean(modules).eval()
            params = ensemble_params([export_params(m, task.config, task.features) for m in modules])
        results.append(TrainResult(params=params, model=model, history=mine[0].history, split=prep.split,
                                   epochs_run=mine[0].epochs_run, best_epoch=mine[0].best_epoch,
                                   train_time_s=sum(m.train_time_s for m in mine),
                                   member_epochs=tuple(m.epochs_run for m in mine)))
    return results


class _MemberOutcome(NamedTuple):
    """What a member's job sends back: numpy only, nothing of torch crosses between processes."""

    state: dict
    """The best epoch's weights, name → array (``state_dict``)."""
    history: LossHistory
    best_epoch: int
    epochs_run: int
    train_time_s: float


def _member_job(index: int, item: tuple, report: Callable[..., None]) -> _MemberOutcome:
    """``shared.pool`` job: one member, trained with one deterministic torch thread."""
    prepared, config, seed = item
    start = time.perf_counter()
    with _TorchState(threads=1):
        mlp, history, best_epoch, epochs_run = _train_member(prepared, config, seed, report)
    state = {k: v.detach().cpu().numpy().copy() for k, v in mlp.state_dict().items()}
    return _MemberOutcome(state, history, best_epoch, epochs_run, time.perf_counter() - start)


def _rebuilt(config: TFEConfig, n_inputs: int, state: dict) -> nn.Module:
    """A member's network with the weights ``_member_job`` returned."""
    with torch.random.fork_rng(devices=[]):  # the starting weights are overwritten: leave torch's RNG alone
        mlp = build_mlp(config, n_inputs)
        if config.linear_skip:
            mlp = SkipMLP(mlp, nn.Linear(n_inputs, N_OUTPUTS, bias=False))
    mlp.load_state_dict({k: torch.as_tensor(v) for k, v in state.items()})
    return mlp.eval()


def _train_member(prepared: _Prepared, config: TFEConfig, seed: int, progress: Callable[[int, float, float], None] | None):
    """One network from ``seed``'s starting weights and batch order: (torch MLP with the best
    epoch's weights, its loss history, the best epoch, the epochs run)."""
    split = prepared.split
    as_t = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    x_tr, y_tr = as_t(prepared.xn[split.train]), as_t(prepared.yn[split.train])
    x_va, y_va = as_t(prepared.xn[split.val]), as_t(prepared.yn[split.val])
    n_inputs = prepared.xn.shape[1]
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    mlp = build_mlp(config, n_inputs)
    if config.linear_skip:
        # Start from the least-squares linear map (the last layer at zero), so that the
        # network begins where a linear model ends and learns what is left.
        skip = nn.Linear(n_inputs, N_OUTPUTS, bias=False)
        a = np.hstack([prepared.xn[split.train], np.ones((len(split.train), 1))])
        coef, *_ = np.linalg.lstsq(a, prepared.yn[split.train], rcond=None)
        with torch.no_grad():
            skip.weight.copy_(torch.as_tensor(coef[:-1].T, dtype=torch.float32))
            out_layer = mlp[-1]
            out_layer.weight.zero_()
            out_layer.bias.copy_(torch.as_tensor(coef[-1], dtype=torch.float32))
        mlp = SkipMLP(mlp, skip)
    optimiser = torch.optim.Adam(mlp.parameters(), lr=config.learning_rate, foreach=True)
    loss_fn = nn.MSELoss()

    def evaluate() -> tuple[float, float]:
        mlp.eval()
        with torch.no_grad():
            tr = float(loss_fn(mlp(x_tr), y_tr))
            va = float(loss_fn(mlp(x_va), y_va))
        mlp.train()
        return tr, va

    tr0, va0 = evaluate()
    train_hist, val_hist = [tr0], [va0]
    best_val, best_epoch, best_state = va0, 0, copy.deepcopy(mlp.state_dict())
    n_train = len(x_tr)
    epoch = 0
    for epoch in range(1, config.max_epochs + 1):
        order = torch.randperm(n_train, generator=gen)
        for i in range(0, n_train, config.batch_size):
            idx = order[i:i + config.batch_size]
            optimiser.zero_grad(set_to_none=True)
            loss = loss_fn(mlp(x_tr[idx]), y_tr[idx])
            loss.backward()
            optimiser.step()
        tr, va = evaluate()
        train_hist.append(tr)
        val_hist.append(va)
        if progress is not None:
            progress(epoch, tr, va)
        if va < best_val:
            best_val, best_epoch, best_state = va, epoch, copy.deepcopy(mlp.state_dict())
        elif epoch - best_epoch >= config.patience:
            break
    mlp.load_state_dict(best_state)
    mlp.eval()
    return mlp, LossHistory(np.array(train_hist), np.array(val_hist)), best_epoch, epoch


def torch_predict(model: TFEModule, x: np.ndarray) -> np.ndarray:
    """The torch model on raw inputs (n, 7) or (7,), float64 numpy out."""
    with torch.no_grad():
        return model(torch.as_tensor(np.asarray(x), dtype=torch.float32)).double().numpy()


def plot_loss_curve(history: LossHistory, path: str | Path, title: str = "TFE training") -> None:
    """Training and validation loss per epoch, log scale, best epoch marked (thesis Fig. 3.10)."""
    from matplotlib.figure import Figure  # no pyplot: renders with Agg, leaves the backend alone

    epochs = np.arange(len(history.train))
    best = history.best_epoch
    fig = Figure(figsize=(7, 4.2), dpi=110)
    ax = fig.add_subplot()
    ax.plot(epochs, history.train, label="training", color="tab:blue", lw=1.3)
    ax.plot(epochs, history.val, label="validation", color="tab:orange", lw=1.3)
    ax.axvline(best, color="0.4", ls="--", lw=1)
    ax.plot([best], [history.val[best]], "o", color="tab:red",
            label=f"best epoch {best} (val {history.val[best]:.3g})")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE (normalised units)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(Path(path))
