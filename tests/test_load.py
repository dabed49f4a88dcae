"""Load: two arms and a monitor per arm at full rates. Memory stays flat (every queue is
bounded); the leader loops' periods and the rates the host gave are reported; every message of
every link is accounted for (the follower, the leader and the monitors count sequence numbers
as samples arrive), with at most one in a thousand lost on the way (none in the 60 s soak
here): every control stream drops a sample rather than ever block a loop.

Soak form: ``NIMA_SOAK_S=60 python -m pytest -m soak -s``; by default (CI) it runs for 12 s.
"""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest
from nimaproc import assert_link_accounted, assert_mailbox_accounted

from nima_app.services_demo import run_arms

LOAD_S = float(os.environ.get("NIMA_SOAK_S", "12"))


def _resident_mb(pid: int) -> tuple[float, float] | None:
    """(anonymous, file-backed) resident memory of a process [MB]; None once it has ended."""
    found = {}
    try:
        with open(f"/proc/{pid}/status") as handle:
            for line in handle:
                key = line.split(":", 1)[0]
                if key in ("RssAnon", "RssFile"):
                    found[key] = int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return (found["RssAnon"], found["RssFile"]) if len(found) == 2 else None


@pytest.mark.soak
def test_two_arms_and_monitors_at_full_rate(tmp_path) -> None:
    samples: dict[str, list[tuple[float, float]]] = {}
    done = threading.Event()
    watch_start_s = []

    def watch(procs) -> None:
        def sample() -> None:
            start = time.monotonic()
            watch_start_s.append(start)
            while not done.is_set():
                for name, proc in procs.items():
                    resident = _resident_mb(proc.pid)
                    if resident is not None and proc.poll() is None:
                        samples.setdefault(name, []).append((time.monotonic() - start, *resident))
                time.sleep(0.5)

        threading.Thread(target=sample, daemon=True).start()

    try:
        results = run_arms(tmp_path, ("left", "right"), LOAD_S, "nima", seed=0, monitor=True, record=False, on_running=watch,
                           timeout_s=LOAD_S + 120)
    finally:
        done.set()
    for arm, result in results.items():
        leader, follower, monitor = result["leader"], result["follower"], result["monitor"]
        loop = leader["loop"]
        motion, impedance, force = f"nima/{arm}/motion", f"nima/{arm}/impedance", f"nima/{arm}/force"
        # Rates are what the host gave (two cores shared by six 1 kHz processes and a test runner
        # fall far behind 1 kHz): reported, never asserted.
        print(f"{arm}: leader loop p50 {loop['period_p50_ms']:.3f} ms, p99 {loop['period_p99_ms']:.3f} ms, "
              f"overruns {loop['overruns']}; motion sent at {leader['sent'][motion][0] / leader['elapsed_s']:.0f} msg/s, "
              f"models at {follower['sent'][impedance][0] / follower['elapsed_s']:.0f} msg/s")
        # Every message of every link accounted for, in order and of its own sender: the control
        # path (counted in the receivers' callbacks) and each monitor's two links. Every stream
        # drops a sample rather than block a loop (congestion control DROP), but its real-time
        # queue holds seconds of messages: none was lost in a 60 s soak here, and never more than
        # one in a thousand may be.
        for name, sent, seq in (("motion -> follower", leader["sent"][motion][0], follower["motion_seq"]),
                                ("impedance -> leader", follower["sent"][impedance][0], leader["impedance_seq"]),
                                ("motion -> monitor", leader["sent"][motion][0], monitor["seq"][motion]),
                                ("impedance -> monitor", follower["sent"][impedance][0], monitor["seq"][impedance])):
            print(f"{arm} {name}: {assert_link_accounted(sent, seq)}")
        assert follower["sent"][force][0] == 0 and monitor["seq"][force]["received"] == 0  # NIMA sends no force
        for counts in (follower["accounting"][motion], leader["accounting"][impedance]):
            assert_mailbox_accounted(counts)
        print(f"{arm} mailboxes: follower {follower['accounting'][motion]}, leader {leader['accounting'][impedance]}")
    # Memory: a leak is anonymous memory that is never given back, so it raises the floor of a
    # process's anonymous resident size. From a third of the run on (imports done, windows full),
    # the floor over the last third of that settled part stays within 5 % (at least 5 MB) of the
    # floor over its first third. Not the size at the ends: a starved process's anonymous memory
    # swings by 10 MB and back within a few seconds (28.7–40.4 MB within one settled part here),
    # and one such swing at the end of a run read as growth.
    # File-backed pages (code of numpy, OpenBLAS and zenoh paged in as new paths first run) are
    # printed, not weighed. A process the host started late (a monitor importing rerun beside six
    # real-time loops on two cores) is still loading then: its settled part begins once it has
    # reached 90 % of its median size, which a leak, growing all along, reaches early and then
    # outgrows. A monitor is still setting up rerun's recording until its first sample arrives (on
    # this two-core host that was 80 % into a 12 s run, while its resident size rose by 10 MB), so
    # its settled part begins a third into its own operation.
    for name, series in samples.items():
        t, anon_mb, file_mb = np.array(series).T
        loaded = t[np.argmax(anon_mb >= 0.9 * np.median(anon_mb))]
        operating_from = 0.0
        if name.startswith("monitor"):
            first = results[name.split()[-1]]["monitor"]["first_sample_monotonic_s"]
            operating_from = t[-1] if first is None else first - watch_start_s[0]
        in_settled = t >= max(LOAD_S / 3, loaded, operating_from + (t[-1] - operating_from) / 3)
        settled, files = anon_mb[in_settled], file_mb[in_settled]
        if len(settled) < 6:
            print(f"{name}: too short a settled part to weigh its memory ({len(settled)} samples)")
            continue
        third = len(settled) // 3
        floor_first, floor_last = settled[:third].min(), settled[-third:].min()
        print(f"{name}: anonymous floor {floor_first:.1f} -> {floor_last:.1f} MB (range {settled.min():.1f}–"
              f"{settled.max():.1f}), file-backed {files[0]:.1f} -> {files[-1]:.1f} MB over {t[in_settled][-1] - t[in_settled][0]:.0f} s")
        assert floor_last - floor_first < max(5.0, 0.05 * floor_first), f"{name}'s anonymous memory grew by {floor_last - floor_first:.1f} MB"
