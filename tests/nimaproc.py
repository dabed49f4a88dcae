"""The ``nima`` command as real child processes, for the tests that run services."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


MEMORYLESS_TROCAR = ("--set", "world.trocar_law=coulomb-viscous")
"""For a follower in a test of what the services do around a held contact (restarts, failover,
faults): on the seal's trocar the nominal compensation's force flips with every micro-motion of
a resting arm (0.05–1.5 N within a second while the hand rests), which is the extractors'
subject (``tests/test_tfe*.py``, ``tests/test_trocar.py``), not theirs."""


def spawn(*args: str) -> subprocess.Popen:
    """``nima ARGS…`` in the background, text pipes on stdout and stderr."""
    return subprocess.Popen([sys.executable, "-m", "nima_app.cli", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def run_nima(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """``nima ARGS…`` to completion."""
    return subprocess.run([sys.executable, "-m", "nima_app.cli", *args], capture_output=True, text=True, timeout=timeout)


def wait_listening(proc: subprocess.Popen, port: int, timeout_s: float = 30.0) -> None:
    """Until a service started by ``spawn`` takes TCP connections on ``port`` (loopback)."""
    import socket

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read()
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return
        except OSError:
            time.sleep(0.1)
    proc.kill()
    raise AssertionError(f"nothing started listening on port {port} within {timeout_s:g} s")


def finish_all(*procs: subprocess.Popen, timeout_s: float = 60) -> None:
    """Wait for each service in turn to end its run by itself, and assert it exited cleanly."""
    for proc in procs:
        assert proc.wait(timeout=timeout_s) == 0, proc.stderr.read()


def finish_then_interrupt(first: subprocess.Popen, *rest: subprocess.Popen, timeout_s: float = 60) -> None:
    """Wait for ``first`` to end its run by itself, then end each of ``rest`` as its duration
    would (SIGINT: its loop stops, its records and ``--stats`` are written), and assert that
    every one exited cleanly: a service kept only to outlive another does not idle on."""
    finish_all(first, timeout_s=timeout_s)
    for proc in rest:
        proc.send_signal(signal.SIGINT)
    finish_all(*rest, timeout_s=timeout_s)


def stop_all(*procs: subprocess.Popen | None) -> None:
    for proc in procs:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()


def wait_for_rendered_force(recording: Path, above_n: float, hold_s: float = 0.05, timeout_s: float = 30.0) -> float:
    """Read a running leader's session recording (``--session-record``) until the force it has
    rendered over the newest ``hold_s`` stays above ``above_n``; returns that force's newest norm.
    The moment is what the leader did, not a guess from the clock of a host that may run it late."""
    from shared.recording import read_session

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        series = read_session(recording).rendered.get("force_n") if recording.exists() else None
        if series is not None and len(series.t_s):
            norm = np.linalg.norm(series.values, axis=1)
            recent = norm[series.t_s >= series.t_s[-1] - hold_s]
            if recent.min() > above_n:
                return float(norm[-1])
        time.sleep(0.02)
    raise TimeoutError(f"the leader rendered no force above {above_n} N for {hold_s} s within {timeout_s} s")


def assert_link_accounted(sent: int, seq: dict, max_lost: float = 0.001) -> dict:
    """Where the ``sent`` messages a sender published on one key (seq 0, 1, …) went, from a
    receiver's ``SeqGaps`` summary: sent before its first sample (the route was not up yet),
    received and read, received but superseded unread by newer ones (a backlog after the host
    kept the loop off the CPU), lost on the way (the other holes in seq) and sent after its
    newest (it had stopped listening); returned, with these asserted: they add up to ``sent``,
    every payload was a
    readable message of this sender in order (another sender's on the key would break the order
    or go past its count), something arrived, and at most ``max_lost`` of what did was lost
    (the control streams drop rather than block, and their queue holds seconds of messages)."""
    assert seq["unreadable"] == 0 and seq["seq_not_increasing"] == 0, seq
    assert seq["received"] > 0, seq
    early = seq.get("superseded_before_first", 0)  # below the first seq read, but received
    losses = {"sent": sent, "before_first": seq["seq_first"] - early, "received": seq["received"],
              "superseded": early + seq.get("seq_superseded", 0), "lost": seq["seq_missing"] - seq.get("seq_superseded", 0),
              "after_last": sent - 1 - seq["seq_last"]}
    assert losses["before_first"] >= 0 and losses["after_last"] >= 0 and losses["lost"] >= 0, losses
    assert sent == (losses["before_first"] + losses["received"] + losses["superseded"] + losses["lost"]
                    + losses["after_last"]), losses
    assert losses["lost"] <= max_lost * losses["received"], (losses, seq["gaps_at"])
    return losses


def assert_mailbox_accounted(counts: dict) -> None:
    """Every payload a service's subscriber received on one key (``link_counts``) was superseded
    by newer ones in a drain, dropped by its mailbox, still in it at the end, left unread while
    its sender's token was gone, or
    rejected (invalid, out of order, implausibly far ahead) or accepted by the key's sequence
    filter."""
    assert counts["received"] == (counts["superseded"] + counts["dropped"] + counts["pending"] + counts["unheeded"]
                                  + counts["invalid"] + counts["out_of_order"] + counts["implausible"] + counts["accepted"]), counts
