"""``nima train-tfe``'s progress when stderr is not a terminal: lines, never silent for long."""

from __future__ import annotations

import io

from nima_app.train_progress import EPOCHS_PER_LINE, TrainProgress


def test_lines_at_the_start_every_fifty_epochs_and_as_each_network_ends() -> None:
    stream = io.StringIO()
    with TrainProgress([("temporal, block split", 2, 1000), ("thesis, random split", 1, 1000)], 2, stream) as shown:
        for epoch in range(1, 2 * EPOCHS_PER_LINE + 8):
            shown.epoch(0, 1, epoch, 0.5, 0.25)
        shown.member_done(0, 1, 2 * EPOCHS_PER_LINE + 7, 90.0)
        shown.member_done(1, 0, 12, 30.0)
    lines = stream.getvalue().splitlines()
    assert lines[0] == "nima train-tfe: 3 networks on 2 processes: temporal, block split × 2; thesis, random split × 1"
    assert lines[1:3] == [f"nima train-tfe: temporal, block split, network 2/2: epoch {e}, validation loss 0.25"
                          for e in (EPOCHS_PER_LINE, 2 * EPOCHS_PER_LINE)]
    assert lines[3].startswith(f"nima train-tfe: temporal, block split, network 2/2 done after {2 * EPOCHS_PER_LINE + 7} "
                               "epochs (1.5 min); 1/3 networks, ")
    assert lines[4].startswith("nima train-tfe: thesis, random split, network 1/1 done after 12 epochs (0.5 min); 2/3 networks, ")
    assert len(lines) == 5


def test_one_process_is_said_in_the_singular() -> None:
    stream = io.StringIO()
    TrainProgress([("thesis, block split", 1, 40)], 1, stream).close()
    assert stream.getvalue() == "nima train-tfe: 1 network on 1 process: thesis, block split × 1\n"
