"""The services' live view (``shared.console``): what it shows, on a terminal only."""

from __future__ import annotations

import io
import os
import pty
import re
import select
import subprocess
import sys

from rich.console import Console

from nima_app.services_demo import free_port
from shared.console import LiveView, loop_view, render_snapshot

from nimaproc import spawn, stop_all

SNAPSHOT = {"role": "leader", "arm": "left", "state": "ok",
            "loop": {"rate_hz": 998.0, "target_hz": 1000.0, "p99_ms": 1.19, "late_per_s": 20.0, "fifo_priority": 40},
            "model": {"age_ms": 4.2, "orders": (2, 1, 2), "law": True},
            "force": {"rendered": [0.29, 0.28, 1.98]},
            "link": {"in/s": 58.0, "invalid": 0, "law missing": 0},
            "peer": {"name": "follower", "present": True}}


def _text(snapshot: dict) -> str:
    console = Console(file=io.StringIO(), width=120, record=True)
    console.print(render_snapshot(snapshot))
    return console.export_text()


def test_the_view_shows_rate_model_force_link_and_peer() -> None:
    text = _text(SNAPSHOT)
    for expected in ("nima leader left", "ok", "998 of 1000 Hz", "period p99 1.19 ms", "late 20/s", "SCHED_FIFO 40",
                     "age 4 ms", "orders 2/1/2", "long-memory law", "|F|  2.02 N", "(+0.29, +0.28, +1.98)",
                     "in/s 58.0", "law missing 0", "follower", "present"):
        assert expected in text, (expected, text)


def test_the_view_says_what_is_wrong() -> None:
    text = _text({**SNAPSHOT, "state": "estop", "loop": {**SNAPSHOT["loop"], "fifo_priority": 0},
                  "model": {"age_ms": None}, "peer": {"name": "follower", "present": False}})
    assert "ESTOP" in text and "ordinary scheduler" in text and "none yet" in text and "gone" in text


def test_the_view_is_off_when_the_output_is_not_a_terminal() -> None:
    view = LiveView(stream=io.StringIO())
    assert not view.enabled
    with view:
        view.update(SNAPSHOT)
    assert view.renders == 0


def test_a_service_on_a_terminal_shows_the_view_and_a_piped_one_prints_plain_lines() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    follower = spawn("follower", "--listen", endpoint, "--duration-s", "8")
    primary, secondary = pty.openpty()
    leader = subprocess.Popen([sys.executable, "-m", "nima_app.cli", "leader", "--connect", endpoint, "--duration-s", "3"],
                              stdout=secondary, stderr=subprocess.PIPE)
    os.close(secondary)
    out = b""
    try:
        while select.select([primary], [], [], 30)[0]:
            try:
                chunk = os.read(primary, 65536)
            except OSError:  # the leader exited and closed its end
                break
            if not chunk:
                break
            out += chunk
        assert leader.wait(timeout=60) == 0, leader.stderr.read()
        follower_out, _ = follower.communicate(timeout=60)
    finally:
        os.close(primary)
        stop_all(follower, leader)
    text = out.decode(errors="replace")
    assert "\x1b[" in text  # refreshed in place
    plain = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", text)
    assert "nima leader left" in plain and "of 1000 Hz" in plain and "rendered" in plain and "follower" in plain
    assert re.search(r"orders [1-5]/[1-5]/[1-5]", plain)
    assert "\x1b" not in follower_out  # piped: no view


def test_the_loop_line_is_made_from_the_status_figures() -> None:
    rates = {"loop_fifo_priority": 40.0, "loop_p99_ms": 1.19, "loop": 998.0, "loop_late": 20.0, "motion": 150.0}
    assert loop_view(rates, 1000.0) == SNAPSHOT["loop"]
    assert loop_view({}, 1000.0)["rate_hz"] is None  # before the first interval: "starting"
