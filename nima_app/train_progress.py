"""How far ``nima train-tfe`` has got, on stderr, so that stdout keeps only the report.

On a terminal: a bar per network, counting the epochs of all its members against their most
(early stopping ends most members well before). Otherwise (a pipe, a log file): a line when the
training starts, one every ``EPOCHS_PER_LINE`` epochs of a member and one as each member ends,
so that a run of most of an hour in the background is not silent.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

EPOCHS_PER_LINE = 50


class TrainProgress:
    """``progress`` and ``member_done`` for ``follower.tfe.network.train_many``; a context manager.
    ``networks`` is (label, members, max_epochs) per network, in ``train_many``'s task order."""

    def __init__(self, networks: list[tuple[str, int, int]], workers: int, stream: TextIO | None = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.networks = networks
        self.total = sum(members for _, members, _ in networks)
        self.done = 0
        self.started_s = time.monotonic()
        self.bars = None
        if self.stream.isatty():
            from tqdm import tqdm

            self.bars = [tqdm(total=members * max_epochs, desc=label, unit="epoch", leave=False, position=i, file=self.stream)
                         for i, (label, members, max_epochs) in enumerate(networks)]
        else:
            self._line(f"{self.total} network{'s' if self.total != 1 else ''} on {workers} process{'es' if workers > 1 else ''}: "
                       + "; ".join(f"{label} × {members}" for label, members, _ in networks))

    def _line(self, text: str) -> None:
        print(f"nima train-tfe: {text}", file=self.stream, flush=True)

    def _name(self, task: int, member: int) -> str:
        label, members, _ = self.networks[task]
        return f"{label}, network {member + 1}/{members}"

    def epoch(self, task: int, member: int, epoch: int, train_loss: float, val_loss: float) -> None:
        if self.bars is not None:
            self.bars[task].update(1)
            self.bars[task].set_postfix(member=member + 1, train=f"{train_loss:.4f}", val=f"{val_loss:.4f}")
        elif epoch % EPOCHS_PER_LINE == 0:
            self._line(f"{self._name(task, member)}: epoch {epoch}, validation loss {val_loss:.4g}")

    def member_done(self, task: int, member: int, epochs_run: int, train_time_s: float) -> None:
        self.done += 1
        if self.bars is None:
            self._line(f"{self._name(task, member)} done after {epochs_run} epochs ({train_time_s / 60:.1f} min); "
                       f"{self.done}/{self.total} networks, {(time.monotonic() - self.started_s) / 60:.1f} min")

    def close(self) -> None:
        for bar in reversed(self.bars or []):
            bar.close()

    def __enter__(self) -> TrainProgress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
