"""Session recordings: round trip, bounded queue, a loop that never waits for the disk, a file that
stays readable when the writing process is killed or the file is cut at any byte, and replay."""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import struct
import subprocess
import sys
import textwrap
import threading
import time
import zlib
from pathlib import Path

import msgpack
import numpy as np
import pytest

from nima_app.replay import add_replay_arguments, replay_summary, run_replay
from shared import protocol
from shared.recording import DROPPED, FORMAT, MAGIC, VERSION, SessionRecorder, read_session

REPO = Path(__file__).resolve().parents[1]
KEY_MOTION, KEY_FORCE = "nima/left/motion", "nima/left/force"


def _motion(seq: int) -> bytes:
    return protocol.encode(protocol.MotionMsg(seq=seq, stamp_ns=1_000 + seq, pos_m=(0.001 * seq, 0.0, 0.0),
                                              vel_m_s=(0.0, 0.0, 0.0), quat_wxyz=(1.0, 0.0, 0.0, 0.0), grip=0.5,
                                              clutch=False, held=True))


def _force(seq: int, fz_n: float) -> bytes:
    return protocol.encode(protocol.ForceMsg(seq=seq, stamp_ns=1_000 + seq, force_n=(0.0, 0.0, fz_n)))


class SlowFile:
    """A real file whose every write first waits, as a disk stalled by another writer would."""

    def __init__(self, path: Path, delay_s: float, fail_after: int | None = None) -> None:
        self._file = open(path, "wb")  # noqa: SIM115 - closed by the recorder, as a real file would be
        self.name = str(path)
        self.delay_s = delay_s
        self.fail_after = fail_after
        self.writes = 0
        self.in_write = threading.Event()
        self.stalled = None
        """The number of the write stuck in the disk now, if one is."""
        self.writes_by_thread: dict[int, int] = {}

    def write(self, data) -> int:
        self.writes += 1
        me = threading.get_ident()
        self.writes_by_thread[me] = self.writes_by_thread.get(me, 0) + 1
        if self.fail_after is not None and self.writes > self.fail_after:
            raise OSError(28, "No space left on device")
        if self.writes > 1:  # the header, written in the constructor, goes through at once
            self.in_write.set()
            self.stalled = self.writes
            time.sleep(self.delay_s)
            self.stalled = None
        return self._file.write(data)

    def flush(self) -> None:
        self._file.flush()

    def fileno(self) -> int:
        return self._file.fileno()

    @property
    def closed(self) -> bool:
        return self._file.closed

    def close(self) -> None:
        self._file.close()


# --- round trip and counters ----------------------------------------------------------------------


def test_every_record_kind_round_trips_with_header_and_footer(tmp_path) -> None:
    path = tmp_path / "leader.nrec"
    config = {"method": "nima", "render": {"max_force_n": 8.0}, "record": tmp_path}  # a Path is kept as text
    with SessionRecorder(path, "leader", "left", config=config, t_origin_monotonic_s=12.5) as rec:
        for i in range(5):
            t = 0.001 * i
            rec.sent(t, KEY_MOTION, _motion(i))
            rec.received(t, KEY_FORCE, bytearray(_force(i, 0.5 * i)))
            rec.measured(t, "handle_pos_m", np.array([0.001 * i, 0.0, -0.002]))
            rec.rendered(t, (0.0, 0.1 * i, 0.2 * i))
            rec.rendered(t, [float(i)], name="grip_force_n")
        rec.event(0.002, "follower_lost")
        rec.event(0.003, "mode", {"from": "ok", "to": "holding"})
        rec.record(0.004, "measured", "tip_force_n", [np.float32(1.5), 2, 3.0])  # numpy scalars are encoded
        rec.record(0.005, "future_kind", "x", 1)  # kept in the file, skipped by this reader
    session = read_session(path)
    assert session.header["format"] == FORMAT and session.header["version"] == VERSION
    assert (session.role, session.arm) == ("leader", "left")
    assert session.header["config"] == {"method": "nima", "render": {"max_force_n": 8.0}, "record": str(tmp_path)}
    assert session.header["t_origin_monotonic_s"] == 12.5
    assert abs(session.header["wall_s"] - time.time()) < 60 and session.header["monotonic_s"] <= time.monotonic()
    assert not session.crashed and session.ignored_tail_bytes == 0
    assert session.footer["records"] == 5 * 5 + 2 + 1 + 1 and session.footer["dropped"] == 0
    assert session.footer["counts"] == {"sent": 5, "received": 5, "measured": 6, "rendered": 10, "event": 2,
                                        "future_kind": 1}
    assert session.records == 5 * 5 + 2 + 1 and session.skipped_records == 1

    assert [p for p in session.sent[KEY_MOTION].data] == [_motion(i) for i in range(5)]
    assert session.received[KEY_FORCE].data == [_force(i, 0.5 * i) for i in range(5)]
    np.testing.assert_array_equal(session.sent[KEY_MOTION].t_s, 0.001 * np.arange(5))
    pos = session.measured["handle_pos_m"]
    np.testing.assert_array_equal(pos.values, [[0.001 * i, 0.0, -0.002] for i in range(5)])
    np.testing.assert_array_equal(session.rendered["force_n"].values, [[0.0, 0.1 * i, 0.2 * i] for i in range(5)])
    np.testing.assert_array_equal(session.rendered["grip_force_n"].values[:, 0], np.arange(5.0))
    np.testing.assert_array_equal(session.measured["tip_force_n"].values, [[1.5, 2.0, 3.0]])
    assert session.events["follower_lost"].data == [None]
    assert session.events["mode"].data == [{"from": "ok", "to": "holding"}]


def test_values_are_copied_when_recorded(tmp_path) -> None:
    force = np.zeros(3)
    with SessionRecorder(tmp_path / "f.nrec", "follower", "left") as rec:
        for i in range(3):
            force[2] = float(i)  # the loop reuses its buffer
            rec.measured(0.001 * i, "tip_force_n", force)
    np.testing.assert_array_equal(read_session(tmp_path / "f.nrec").measured["tip_force_n"].values[:, 2], [0, 1, 2])


def test_a_record_that_cannot_be_encoded_is_left_out_and_counted_once(tmp_path) -> None:
    path = tmp_path / "u.nrec"
    with SessionRecorder(path, "leader", "left") as rec:
        rec.event(0.000, "note", "before")
        rec.event(0.001, "note", "\ud800")  # a lone surrogate has no UTF-8 form
        rec.measured(0.002, "handle_pos_m", [0.0, 0.0, 0.1])
    stats = rec.close()
    assert stats["unencodable"] == 1 and stats["records"] == 2 and stats["error"] is None
    session = read_session(path)
    assert session.events["note"].data == ["before"] and session.records == 2
    assert session.footer["counts"] == {"event": 1, "measured": 1} and session.footer["unencodable"] == 1


def test_a_full_queue_refuses_new_records_counts_them_and_marks_the_hole(tmp_path) -> None:
    slow = SlowFile(tmp_path / "q.nrec", delay_s=0.2)
    rec = SessionRecorder(slow, "follower", "left", max_queue=10)
    for i in range(100):  # well inside the first flush interval: nothing has been drained yet
        rec.measured(0.001 * i, "tip_force_n", [float(i), 0.0, 0.0])
    assert rec.dropped == 90
    stats = rec.close()
    assert stats["records"] == 10 and stats["dropped"] == 90 and stats["error"] is None
    session = read_session(tmp_path / "q.nrec")
    np.testing.assert_array_equal(session.measured["tip_force_n"].values[:, 0], np.arange(10.0))  # drop-newest
    assert session.footer["dropped"] == 90
    assert session.dropped == [(pytest.approx(0.099), 90)]  # one marker: how many, and the newest refused
    assert replay_summary(session)["dropped"] == 90


class StallingFile(SlowFile):
    """A slow disk whose writer thread, once its write is in the kernel, is not run for a while
    (a busy host): the loop would take over, and its own write would wait as long."""

    def flush(self) -> None:
        super().flush()
        if threading.current_thread() is not threading.main_thread() and self.writes > 1:
            time.sleep(0.1)


@pytest.mark.parametrize("file_type", [SlowFile, StallingFile])
def test_the_loop_never_waits_for_a_slow_disk(tmp_path, file_type) -> None:
    slow = file_type(tmp_path / "slow.nrec", delay_s=0.15)
    payload = _motion(1)
    calls_s = []
    ticks_in_a_stall, stalls_ticked_through = 0, set()
    loop = threading.get_ident()
    with SessionRecorder(slow, "leader", "left") as rec:
        loop_writes = slow.writes_by_thread.get(loop, 0)  # the header's
        deadline = time.monotonic() + 0.6
        while time.monotonic() < deadline:  # a 1 kHz loop recording four streams per tick
            t = time.monotonic()
            stalled = slow.stalled
            start = time.perf_counter()
            rec.sent(t, KEY_MOTION, payload)
            rec.received(t, KEY_FORCE, payload)
            rec.rendered(t, np.array([0.1, 0.2, 0.3]))
            rec.measured(t, "handle_pos_m", np.array([0.0, 0.0, 0.1]))
            calls_s.append((time.perf_counter() - start) / 4)
            if stalled is not None and slow.stalled == stalled:  # a whole tick inside one stuck write
                ticks_in_a_stall += 1
                stalls_ticked_through.add(stalled)
            time.sleep(0.001)
        assert slow.in_write.is_set() and slow.writes >= 3  # the writer really was stuck in write()
        # The loop never wrote itself, and went on ticking while the writer was stuck: a loop that
        # waited for the disk would leave each tick only after the write had ended.
        assert slow.writes_by_thread.get(loop, 0) == loop_writes
        assert ticks_in_a_stall > 0
    calls_us = np.array(calls_s) * 1e6
    print(f"{file_type.__name__}: {len(calls_s)} ticks, {ticks_in_a_stall} of them inside {len(stalls_ticked_through)} stuck "
          f"writes; a call's median {np.median(calls_us):.1f} µs, p99 {np.percentile(calls_us, 99):.1f} µs")
    session = read_session(tmp_path / "slow.nrec")
    assert session.footer["dropped"] == 0 and len(session.sent[KEY_MOTION].t_s) == len(calls_s)


class StarvedWriterRecorder(SessionRecorder):
    """A recorder whose writer thread the host does not run until ``run_writer`` is set (a loaded
    host's scheduler does that to a thread that sleeps between drains)."""

    def __init__(self, *args, **kwargs) -> None:
        self.run_writer = threading.Event()
        super().__init__(*args, **kwargs)

    def _run(self) -> None:
        self.run_writer.wait()
        super()._run()


def test_the_loop_drains_when_the_writer_is_not_run(tmp_path) -> None:
    from shared.recording import TAKEOVER_GRACE_S

    path = tmp_path / "starved.nrec"
    rec = StarvedWriterRecorder(path, "leader", "left", flush_interval_s=0.05)
    worst_s, checks = 0.0, 0
    try:
        start = time.monotonic()
        while (t := time.monotonic()) < start + 0.8:
            rec.measured(t, "handle_pos_m", np.array([t, 0.0, 0.0]))
            if t > start + 0.2 and checks < int((t - start) / 0.05):  # what a kill now would leave
                checks += 1
                newest_s = read_session(path).measured["handle_pos_m"].t_s[-1]
                worst_s = max(worst_s, t - newest_s)
            time.sleep(0.001)
    finally:
        assert rec._thread.is_alive()  # the writer never drained: every drain so far was the loop's
        assert rec.takeovers >= 5  # about one per flush_interval_s + TAKEOVER_GRACE_S
        rec.run_writer.set()
        stats = rec.close()
    print(f"writer not run: {stats['takeovers']} drains by the loop, file at most {worst_s * 1e3:.0f} ms behind it")
    assert checks >= 10
    # One grace period late, plus a tick of this loop (1 ms, longer on a busy host): never the
    # whole starvation (0.8 s here).
    assert worst_s <= rec.flush_interval_s + TAKEOVER_GRACE_S + 0.05, worst_s
    assert stats["dropped"] == 0 and stats["error"] is None


class StallsTheWriter:
    """A value whose encoding stops the recorder's writer thread inside its drain until
    ``release`` is set, as a host that stops running the writer mid-drain does; any other thread
    encodes it at once."""

    def __init__(self) -> None:
        self.stalled = threading.Event()
        self.release = threading.Event()

    def tolist(self) -> str:
        if threading.current_thread().name.startswith("recorder-"):
            self.stalled.set()
            self.release.wait(30)
        return "stalled"


class StopsAfterWrite(SlowFile):
    """A real file whose writer thread, once its write is in the kernel, is not run again until
    ``release`` is set, as a host that stops the writer on its way back from ``write`` does."""

    def __init__(self, path: Path) -> None:
        super().__init__(path, delay_s=0.0)
        self.stopped = threading.Event()
        self.release = threading.Event()

    def write(self, data) -> int:
        n = self._file.write(data)
        self._file.flush()
        if threading.current_thread().name.startswith("recorder-"):
            self.stopped.set()
            self.release.wait(30)
        return n


class Ticks:
    """A 1 kHz loop recording one vector per tick whose value is the tick's number."""

    def __init__(self, rec: SessionRecorder) -> None:
        self.rec, self.n = rec, 0

    def until(self, done, each_tick=lambda n: None) -> bool:
        give_up_s = time.monotonic() + 10
        while not done() and time.monotonic() < give_up_s:
            each_tick(self.n)
            self.rec.measured(time.monotonic(), "handle_pos_m", [float(self.n), 0.0, 0.0])
            self.n += 1
            time.sleep(0.001)
        return done()

    def until_the_loop_drains(self) -> bool:
        takeovers = self.rec.takeovers
        return self.until(lambda: self.rec.takeovers > takeovers)

    def all_in(self, path: Path) -> None:
        """Every tick so far is in the file, once, in order."""
        np.testing.assert_array_equal(read_session(path).measured["handle_pos_m"].values[:, 0], np.arange(self.n))


def test_the_loop_writes_what_a_writer_stalled_inside_a_drain_had_taken(tmp_path) -> None:
    path = tmp_path / "stalled.nrec"
    stall = StallsTheWriter()
    rec = SessionRecorder(path, "leader", "left", flush_interval_s=0.05)
    ticks, stalls = Ticks(rec), 0

    def record_a_stall(n: int) -> None:
        nonlocal stalls
        if n >= 20 and n % 10 == 0:  # again, in case the loop drained it before the writer did
            rec.event(time.monotonic(), "stall", stall)
            stalls += 1

    try:
        # The writer's batch holds a stall and whatever it took with it, and it stays inside that
        # drain until released.
        assert ticks.until(stall.stalled.is_set, record_a_stall)
        assert ticks.until_the_loop_drains() and not stall.release.is_set()
        # What a kill now would leave: every record so far, those of the writer's batch included.
        ticks.all_in(path)
        session = read_session(path)
        assert session.events["stall"].data == ["stalled"] * stalls and session.crashed
    finally:
        stall.release.set()
        stats = rec.close()
    session = read_session(path)
    assert stats["error"] is None and stats["dropped"] == 0 and stats["unencodable"] == 0
    # The writer wrote its batch after all, repeating what the loop had written: read once each.
    assert session.duplicate_records >= 1
    ticks.all_in(path)
    assert session.events["stall"].data == ["stalled"] * stalls
    assert session.records == session.footer["records"] == stats["records"] == ticks.n + stalls
    assert session.footer["counts"] == {"measured": ticks.n, "event": stalls} and session.ignored_tail_bytes == 0


def test_the_loop_overtakes_a_writer_not_run_again_after_its_write(tmp_path) -> None:
    # The file has grown by the writer's write, so the loop's own write cannot queue behind it:
    # not a slow disk, a writer the host does not run.
    stops = StopsAfterWrite(tmp_path / "after.nrec")
    rec = SessionRecorder(stops, "leader", "left", flush_interval_s=0.05)
    ticks = Ticks(rec)
    try:
        assert ticks.until(stops.stopped.is_set)
        assert ticks.until_the_loop_drains() and not stops.release.is_set()
        ticks.all_in(tmp_path / "after.nrec")
    finally:
        stops.release.set()
        stats = rec.close()
    assert stats["error"] is None and stats["records"] == ticks.n
    ticks.all_in(tmp_path / "after.nrec")


def test_a_failing_disk_stops_the_writer_not_the_loop(tmp_path) -> None:
    broken = SlowFile(tmp_path / "full.nrec", delay_s=0.0, fail_after=1)
    rec = SessionRecorder(broken, "follower", "left", flush_interval_s=0.01)
    rec.measured(0.0, "tip_force_n", [1.0, 2.0, 3.0])
    time.sleep(0.1)
    for i in range(10):
        rec.measured(0.001 * i, "tip_force_n", [1.0, 2.0, 3.0])  # still returns at once
    stats = rec.close()
    assert "No space left" in stats["error"] and stats["dropped"] == 10
    assert stats["lost"] == 1  # accepted before the failure, never written
    session = read_session(tmp_path / "full.nrec")  # the header made it: a crashed, empty recording
    assert session.crashed and session.records == 0


# --- crash safety -----------------------------------------------------------------------------------

CHILD = textwrap.dedent("""
    import mmap, struct, sys, threading, time
    from shared.recording import SessionRecorder
    path = sys.argv[1]
    rec = SessionRecorder(path, "follower", "left", flush_interval_s=0.05)
    # The newest time handed to the recorder, in a shared page the kill does not lose: what was
    # lost is what the recorder was given but did not write, not time the host never ran us.
    with open(sys.argv[2], "wb") as f:
        f.write(bytes(16))
    handed_file = open(sys.argv[2], "r+b")
    handed = mmap.mmap(handed_file.fileno(), 16)

    class StallsTheWriter:
        # Encoding it stops the writer thread inside its drain for good; the loop encodes it at once.
        def tolist(self):
            if threading.current_thread().name.startswith("recorder-"):
                handed[8:16] = struct.pack("<d", 1.0)
                threading.Event().wait()
            return "stalled"

    stall = sys.argv[3:] == ["stall"]
    payload = bytes(120)
    next_s = time.monotonic()
    i = 0
    print("ready", flush=True)
    while True:
        t = time.monotonic()
        rec.measured(t, "tip_force_n", [0.0, 0.0, 0.001 * i])
        rec.sent(t, "nima/left/force", payload)
        # From 0.2 s on, until the writer has taken one (the loop may drain one before it does)
        if stall and i >= 200 and i % 20 == 0 and handed[8:16] == bytes(8):
            rec.event(t, "stall", StallsTheWriter())
        handed[:8] = struct.pack("<d", t)
        i += 1
        if i % 100 == 0:
            print(i, t, flush=True)
        next_s += 0.001
        delay = next_s - time.monotonic()
        if delay > 0:
            time.sleep(delay)
""")


def _losses_at_sigkill(tmp_path: Path, *child_args: str) -> list[float]:
    """Three children killed at a random moment: per kill, the seconds of records handed to the
    recorder that are not in the file."""
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    rng = random.Random()
    gaps_s = []
    for k in range(3):
        path = tmp_path / f"killed{k}.nrec"
        handed_path = tmp_path / f"handed{k}"
        child = subprocess.Popen([sys.executable, str(script), str(path), str(handed_path), *child_args],
                                 stdout=subprocess.PIPE, text=True, env=env, cwd=REPO)
        try:
            assert child.stdout.readline().strip() == "ready"
            # Drain the progress lines so the child never blocks on a full pipe.
            threading.Thread(target=child.stdout.read, daemon=True).start()
            if child_args:  # the kill comes after the writer has stalled
                give_up_s = time.monotonic() + 10
                while handed_path.read_bytes()[8:16] == bytes(8) and time.monotonic() < give_up_s:
                    time.sleep(0.01)
                time.sleep(rng.uniform(0.1, 0.9))
            else:
                time.sleep(rng.uniform(0.3, 1.2))
            # time.monotonic() is CLOCK_MONOTONIC, one clock for every process on a Linux host,
            # so the child's stamps and this kill time compare directly.
            child.send_signal(signal.SIGKILL)
            killed_s = time.monotonic()
            assert child.wait(timeout=10) == -signal.SIGKILL
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
        session = read_session(path)
        assert session.crashed
        measured = session.measured["tip_force_n"]
        newest_s = max(measured.t_s[-1], session.sent["nima/left/force"].t_s[-1])
        handed_s, writer_stalled = struct.unpack("<dd", handed_path.read_bytes()[:16])
        assert newest_s <= handed_s <= killed_s
        assert bool(writer_stalled) == bool(child_args)
        gaps_s.append(handed_s - newest_s)
        # what survived is the whole prefix, in order, with nothing missing inside it
        np.testing.assert_allclose(measured.values[:, 2], 0.001 * np.arange(len(measured.t_s)))
        assert np.all(np.diff(measured.t_s) > 0)
    return gaps_s


def test_a_killed_recorder_loses_at_most_about_one_flush_interval(tmp_path) -> None:
    gaps_s = _losses_at_sigkill(tmp_path)
    print(f"data lost at SIGKILL (handed to the recorder, not in the file): {', '.join(f'{g * 1e3:.1f}' for g in gaps_s)} ms "
          f"(worst {max(gaps_s) * 1e3:.1f} ms)")
    assert max(gaps_s) <= 0.1, gaps_s


def test_a_killed_recorder_whose_writer_stalled_inside_a_drain_loses_no_more(tmp_path) -> None:
    # The writer stops for good in the middle of a drain from about 0.2 s in, and the kill comes
    # after (the child reports it): only the loop writes from then on, the records of the
    # writer's batch included.
    gaps_s = _losses_at_sigkill(tmp_path, "stall")
    print(f"data lost at SIGKILL, writer stalled inside a drain: {', '.join(f'{g * 1e3:.1f}' for g in gaps_s)} ms "
          f"(worst {max(gaps_s) * 1e3:.1f} ms)")
    assert max(gaps_s) <= 0.1, gaps_s


# --- truncation at every byte ------------------------------------------------------------------------


def _frame_ends(data: bytes) -> list[int]:
    """End offset of every frame (header first, footer last), from the documented layout."""
    ends, offset = [], len(MAGIC)
    while offset < len(data):
        (length,) = struct.unpack_from("<I", data, offset)
        offset += 8 + length
        ends.append(offset)
    assert offset == len(data)
    return ends


def test_a_file_cut_at_any_byte_of_its_last_records_reads_as_a_prefix(tmp_path) -> None:
    full = tmp_path / "full.nrec"
    with SessionRecorder(full, "leader", "left") as rec:
        for i in range(40):
            t = 0.001 * i
            rec.sent(t, KEY_MOTION, _motion(i))
            rec.rendered(t, [0.0, 0.0, 0.01 * i])
        rec.event(0.05, "release", {"held": False})
    data = full.read_bytes()
    ends = _frame_ends(data)
    complete = read_session(full)
    cut_file = tmp_path / "cut.nrec"
    first_cut = ends[-8]  # the last six records, the event and the footer
    for cut in range(first_cut, len(data) + 1):
        cut_file.write_bytes(data[:cut])
        session = read_session(cut_file)
        whole = sum(1 for e in ends if e <= cut)  # frames entirely inside the cut, header included
        last_end = max(e for e in ends if e <= cut)
        assert session.ignored_tail_bytes == cut - last_end
        assert (session.footer is not None) == (cut == len(data))
        assert session.records == min(whole - 1, complete.records)
        n_sent, n_rendered = len(session.sent[KEY_MOTION].t_s), len(session.rendered["force_n"].t_s)
        assert session.sent[KEY_MOTION].data == complete.sent[KEY_MOTION].data[:n_sent]
        np.testing.assert_array_equal(session.rendered["force_n"].values,
                                      complete.rendered["force_n"].values[:n_rendered])


def test_zeros_after_a_power_loss_and_damage_inside_the_file_end_the_read_there(tmp_path) -> None:
    path = tmp_path / "z.nrec"
    with SessionRecorder(path, "follower", "left") as rec:
        for i in range(20):
            rec.measured(0.001 * i, "tip_force_n", [0.0, 0.0, float(i)])
    data = path.read_bytes()
    ends = _frame_ends(data)
    crashed = data[:ends[10]] + bytes(4096)  # size on disk ahead of its data: a tail of zeros
    path.write_bytes(crashed)
    session = read_session(path)
    assert session.crashed and session.records == 10 and session.ignored_tail_bytes == 4096
    damaged = bytearray(data)
    damaged[ends[5] + 12] ^= 0x01  # one flipped bit in the body of record 6
    path.write_bytes(bytes(damaged))
    session = read_session(path)
    assert session.records == 5 and session.crashed and session.ignored_tail_bytes == len(data) - ends[5]


def _built_recording(path: Path, version: int, records: list[dict], footer: dict | None = None) -> None:
    """A recording put together from the documented layout, without the recorder."""

    def frame(obj: dict) -> bytes:
        body = msgpack.packb(obj, use_bin_type=True)
        length = struct.pack("<I", len(body))
        return length + struct.pack("<I", zlib.crc32(body, zlib.crc32(length))) + body

    header = {"k": "header", "format": FORMAT, "version": version, "role": "follower", "arm": "left",
              "monotonic_s": 0.0, "wall_s": 0.0, "t_origin_monotonic_s": 0.0, "config": {}}
    path.write_bytes(MAGIC + b"".join(frame(r) for r in [header, *records, *([footer] if footer else [])]))


def test_duplicate_and_out_of_order_frames_read_once_each_in_sequence_order(tmp_path) -> None:
    path = tmp_path / "v2.nrec"

    def force(seq: int) -> dict:
        return {"s": seq, "k": "measured", "t": 0.001 * seq, "n": "tip_force_n", "d": [0.0, 0.0, float(seq)]}

    # Two drains at once: one wrote 0-4, the other had begun at 1 and wrote 1-3 after it; then 6
    # reached the file before 5, a marker (7) holds the place of refused records, 8 is there
    # twice, and a frame without a sequence number cannot be placed.
    frames = [force(s) for s in (0, 1, 2, 3, 4, 1, 2, 3, 6, 5)]
    frames += [{"s": 7, "k": DROPPED, "t": 0.0075, "n": "", "d": 3}, force(8), force(8),
               {"k": "measured", "t": 0.1, "n": "tip_force_n", "d": [0.0, 0.0, -1.0]}]
    _built_recording(path, 2, frames, {"k": "footer", "records": 8, "dropped": 3})
    session = read_session(path)
    forces = session.measured["tip_force_n"]
    np.testing.assert_array_equal(forces.values[:, 2], [0, 1, 2, 3, 4, 5, 6, 8])
    np.testing.assert_array_equal(forces.t_s, 0.001 * np.array([0, 1, 2, 3, 4, 5, 6, 8]))
    assert session.records == 8 and session.duplicate_records == 4 and session.skipped_records == 1
    assert session.dropped == [(0.0075, 3)] and not session.crashed and session.ignored_tail_bytes == 0


def test_a_version_1_recording_reads_in_file_order(tmp_path) -> None:
    # Version 1 records carry no sequence number: file order is the order, and a record written
    # twice is two records.
    path = tmp_path / "v1.nrec"
    frames = [{"k": "sent", "t": 0.001 * i, "n": KEY_MOTION, "d": _motion(i)} for i in range(5)]
    frames += [{"k": "rendered", "t": 0.001 * i, "n": "force_n", "d": [0.0, 0.0, 0.1 * i]} for i in (5, 6, 6)]
    frames += [{"k": DROPPED, "t": 0.007, "n": "", "d": 2}, {"k": "event", "t": 0.009, "n": "mode", "d": "holding"}]
    _built_recording(path, 1, frames, {"k": "footer", "records": 9, "dropped": 2})
    session = read_session(path)
    assert session.header["version"] == 1 and not session.crashed
    assert session.sent[KEY_MOTION].data == [_motion(i) for i in range(5)]
    np.testing.assert_allclose(session.rendered["force_n"].values[:, 2], [0.5, 0.6, 0.6])
    assert session.events["mode"].data == ["holding"] and session.dropped == [(0.007, 2)]
    assert session.records == 9 and session.duplicate_records == 0 and session.skipped_records == 0
    summary = replay_summary(session)
    assert summary["version"] == 1 and summary["records"] == 9 and summary["dropped"] == 2


# --- not a recording ------------------------------------------------------------------------------


@pytest.mark.parametrize("content", [b"", b"t_s,x_m\n0,1\n", MAGIC, MAGIC[:4], MAGIC + bytes(64),
                                     b"\x89PNG\r\n\x1a\n" + bytes(100)])
def test_a_file_that_is_not_a_recording_is_a_value_error(tmp_path, content) -> None:
    path = tmp_path / "other.bin"
    path.write_bytes(content)
    with pytest.raises(ValueError, match="other.bin"):
        read_session(path)


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="nima replay")
    add_replay_arguments(parser)
    return parser.parse_args(list(argv))


def test_replay_of_a_file_that_is_not_a_recording_exits_2_with_one_line(tmp_path, capsys) -> None:
    path = tmp_path / "notes.txt"
    path.write_text("not a recording\n")
    assert run_replay(_args(str(path), "--json", str(tmp_path / "s.json"))) == 2
    err = capsys.readouterr().err
    assert err.startswith("nima replay: error:") and err.count("\n") == 1
    assert not (tmp_path / "s.json").exists()
    assert run_replay(_args(str(tmp_path / "missing.nrec"))) == 2


# --- replay -----------------------------------------------------------------------------------------


def _leader_recording(path: Path) -> None:
    """2 s of a leader: 1 kHz motion out and rendered force, force messages in at 1 kHz with
    a 250 ms silence from 1.0 s and five lost messages at 0.5 s."""
    with SessionRecorder(path, "leader", "left", config={"method": "dfr"}) as rec:
        seq = 0
        for i in range(2000):
            t = 100.0 + 0.001 * i
            fz = 2.0 * np.sin(np.pi * i / 2000)
            rec.sent(t, KEY_MOTION, _motion(i))
            rec.rendered(t, np.array([0.0, 0.1, -fz]))
            if 1000 <= i < 1250:
                continue
            seq += 6 if i == 500 else 1
            rec.received(t, KEY_FORCE, _force(seq, fz))
        rec.event(101.9, "follower_lost")


def test_replay_prints_the_summary_and_writes_plot_json_and_rerun(tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.setenv("HOME", str(tmp_path))  # rerun writes its analytics settings under HOME
    path = tmp_path / "leader.nrec"
    _leader_recording(path)
    png, js, rrd = tmp_path / "out" / "leader.png", tmp_path / "out" / "leader.json", tmp_path / "out" / "leader.rrd"
    try:
        import rerun.chunk as rerun_chunk
    except ImportError:
        rerun_chunk = None
    argv = [str(path), "--plot", str(png), "--json", str(js)] + (["--rrd", str(rrd)] if rerun_chunk else [])
    assert run_replay(_args(*argv)) == 0
    out = capsys.readouterr().out
    assert "leader of arm 'left'" in out and "closed normally" in out
    assert "received nima/left/force" in out and "1 gaps > 100 ms (longest 251 ms)" in out
    assert "5 seq missing" in out and "max |f| 2." in out

    assert png.stat().st_size > 10_000
    summary = json.loads(js.read_text())
    assert summary["complete"] and summary["dropped"] == 0 and summary["config"] == {"method": "dfr"}
    assert summary["duration_s"] == pytest.approx(1.999)
    motion = summary["streams"][f"sent {KEY_MOTION}"]
    assert motion["count"] == 2000 and motion["rate_hz"] == pytest.approx(1000.0) and motion["gaps"] == []
    force_in = summary["streams"][f"received {KEY_FORCE}"]
    assert force_in["count"] == 1750 and force_in["seq_missing"] == 5 and force_in["undecodable"] == 0
    assert len(force_in["gaps"]) == 1
    assert force_in["gaps"][0]["t_s"] == pytest.approx(0.999) and force_in["gaps"][0]["duration_s"] == pytest.approx(0.251)
    rendered = summary["force"]["rendered"]["force_n"]
    assert rendered["max_abs_n"] == pytest.approx([0.0, 0.1, 2.0], abs=1e-6)
    measured = summary["force"]["measured"][f"received {KEY_FORCE}"]
    assert measured["samples"] == 1750 and measured["max_norm_n"] <= 2.0
    assert summary["events"] == [{"t_s": pytest.approx(1.9), "name": "follower_lost", "data": None}]

    if rerun_chunk is None:
        return
    rows: dict[str, int] = {}
    for chunk in rerun_chunk.RrdReader(str(rrd)).store().stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    assert rows["/force/rendered/force_n/z"] == 2000
    assert rows["/force/measured/received_nima_left_force/z"] == 1750
    assert rows["/rates/sent/nima/left/motion"] >= 19
    assert rows["/events/follower_lost"] == 1


def test_replay_of_a_killed_recording_reports_it(tmp_path, capsys) -> None:
    path = tmp_path / "leader.nrec"
    _leader_recording(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2 + 3])
    assert run_replay(_args(str(path))) == 0
    out = capsys.readouterr().out
    assert "no footer" in out and "bytes ignored at the end" in out


def test_replay_of_a_recording_killed_before_its_first_record(tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.setenv("HOME", str(tmp_path))
    path = tmp_path / "empty.nrec"
    with SessionRecorder(path, "follower", "left"):
        pass
    data = path.read_bytes()
    path.write_bytes(data[:_frame_ends(data)[0]])  # the header alone, as a kill right after start leaves it
    argv = [str(path), "--plot", str(tmp_path / "e.png"), "--json", str(tmp_path / "e.json")]
    try:
        import rerun  # noqa: F401

        argv += ["--rrd", str(tmp_path / "e.rrd")]
    except ImportError:
        pass
    assert run_replay(_args(*argv)) == 0
    assert "0 records" in capsys.readouterr().out
    summary = json.loads((tmp_path / "e.json").read_text())
    assert summary["streams"] == {} and not summary["complete"] and summary["duration_s"] == 0.0
    assert (tmp_path / "e.png").stat().st_size > 0
