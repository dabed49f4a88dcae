"""Teleoperation session recordings that survive a crash of the process writing them.

The real-time loop hands records to ``SessionRecorder`` through cheap, non-blocking calls
(``sent``, ``received``, ``measured``, ``rendered``, ``event`` or the generic ``record``); each
gives the record the next sequence number, appends it to an in-memory log and returns. A writer
thread encodes what is not yet in the file on a fixed schedule and appends it, so that records
reach the operating system at least every ``flush_interval_s``.

No thread takes records away from the others. The log is append-only: a drain (by the writer, or
by the loop, below) reads the records from the first sequence number not yet known to be in the
file, encodes a batch of them and appends it with one ``write``; only then does it publish that
everything below the batch's end is in the file, and only the loop frees records, once they are
below that mark. So a writer that stops anywhere inside a drain holds nothing another thread
cannot write: its batch is still in the log and still above the mark.

A writer thread can be kept off the CPU, though: on a starved host, or a VM that stops one vCPU
while the other runs the loop, the writer may stall for a hundred milliseconds, before a drain or
in the middle of encoding one, and a kill then loses all of that. So the writer notes each time it
runs (it starts a drain or finishes a write), and the loop's own call drains once
``TAKEOVER_GRACE_S`` has passed since the later of that and the writer's due drain: records then
reach the kernel within ``flush_interval_s + TAKEOVER_GRACE_S`` (plus the loop's drain) of being
recorded as long as the loop runs at all, whatever the writer was doing when it stopped. Releasing
the GIL while encoding does not count as running: a batch (``BATCH_BYTES``) takes a millisecond or
two to encode, and a writer that needs longer is one the host is not running. The one time the loop
does not take over is while the writer's ``write`` has not yet reached the kernel, which the loop
sees from the file's size (``fstat``) not having grown by it, while the writer is in ``fsync``,
and once a write took longer than ``SLOW_WRITE_S`` to reach the kernel or to return, until one
is fast again: that is a slow disk, the loop's own ``write`` would only queue behind the
writer's on the file or wait as long, and the loop must never wait for a disk. A writer that is
back from a fast ``write`` but not run again is overtaken like any other. If both drain at once
they write some records twice; every record carries its sequence number and the reader keeps the
first copy of each, in sequence order. That costs a few bytes per record and a sort in the reader,
and it is what lets the loop write without waiting for any lock the writer may hold while it is
not running.

A file named by a path is opened with ``O_APPEND``: each drain is one ``write`` of whole frames,
and POSIX has the kernel place each such write at the end of the file with no other
modification in between, so two drains writing at once never interleave inside a frame (Linux
holds the file's inode lock for the whole of a regular file's ``write``; NFS does not keep this
promise across clients, and a recording belongs on a local disk anyway). A ``write`` to a
regular file comes back short only when the disk is full, after which the next one fails and
writing stops.

File layout::

    MAGIC                           9 bytes, b"\\x89NIMAREC\\n"
    frame*                          one per record
    frame = length:u32le  crc:u32le  body[length]
    crc   = CRC-32 (zlib) of the four length bytes followed by the body
    body  = one msgpack map

The first record is the header (``{"k": "header", "format": "nima-session", "version": 2,
"role", "arm", "host", "pid", "monotonic_s", "wall_s", "wall_ns", "t_origin_monotonic_s",
"flush_interval_s", "max_queue", "config"}``), the last one of a file closed normally is the
footer (``{"k": "footer", "records", "dropped", "counts", …}``). Every other record is
``{"s": seq, "k": kind, "t": t_s, "n": name, "d": data}`` with ``kind`` one of ``KINDS`` and
``seq`` counting from 0 in the order the loop recorded; a sequence number may appear twice and
frames may be out of sequence order (two drains at once), and one may be missing (a record that
could not be encoded). Version 1, written before sequence numbers, has no ``"s"``: its records
are in file order, each once, and the reader reads both.

Why length + CRC frames rather than a bare msgpack stream: a bare stream does detect a record
cut short (the unpacker runs out of data), but it cannot tell a valid record from garbage that
happens to parse. After a power loss a file's size can reach the disk before its data, leaving a
tail of zeros, and each zero byte is a valid msgpack integer; a torn page can flip bytes inside a
float. The CRC turns both into a detected bad frame, the length bounds what the reader allocates
on a damaged header (a msgpack bin32 header can claim 4 GiB), and covering the length bytes by
the CRC means a damaged length is caught too. A zero-length body is rejected so that a run of
zero bytes (length 0, CRC-32 of nothing = 0) is never read as a record. The reader stops at the
first frame that is cut short or fails its check and reports the bytes it ignored from there.
What it read before is every record up to some sequence number (each drain starts at the mark,
which only a completed earlier ``write`` set), less those that could not be encoded.

Memory stays bounded: a record is refused and counted (drop-newest) when ``max_queue`` records
are not yet in the file, and the loop frees the log in segments of ``SEGMENT_RECORDS`` once they
are written, so at most ``max_queue`` records plus a segment are held (twice that while a stalled
drain keeps its own view of the log alive).

Durability: after each drain the bytes are in the kernel (``write``), which is all a SIGKILL or
an uncaught exception needs, since the page cache belongs to the kernel, not to the process.
``fsync=True`` also waits for the disk after each of the writer's drains, which survives a power
loss or kernel crash but costs a disk round trip per drain (a few ms on an SSD, tens of ms on an
SD card or a busy disk) on the writer thread, never on the loop: a loop's drain only writes, and
the writer's next ``fsync`` covers it.

Times ``t_s`` are seconds on the host's monotonic clock, counted from ``t_origin_monotonic_s``
(0.0: ``t_s`` is ``time.monotonic()`` itself). On Linux CLOCK_MONOTONIC is system-wide, so the
follower's and the leader's files on one host share a time base; the header's pair of monotonic
and wall-clock readings, taken together, converts to wall time across hosts.
"""

from __future__ import annotations

import os
import socket
import struct
import threading
import time
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Self

import msgpack
import numpy as np

FORMAT = "nima-session"
VERSION = 2
MAGIC = b"\x89NIMAREC\n"
"""A non-ASCII first byte so that no text file starts this way, and a newline that a text-mode
transfer would rewrite, which then fails the check instead of corrupting the frames silently."""

KINDS = ("sent", "received", "measured", "rendered", "event")
"""What a record says: a payload published or received on a key (bytes), a measured or a rendered
vector (floats), an event (any msgpack-able value: a mode change, a fault, an operator note)."""
VECTOR_KINDS = ("measured", "rendered")
PAYLOAD_KINDS = ("sent", "received")
DROPPED = "dropped"
"""A record the recorder adds where records were refused (the log held ``max_queue`` records not
yet in the file): before the first record accepted after them, or at close. ``d`` is how many
were refused since the previous marker, ``t`` the time of the newest refused one."""

MAX_RECORD_BYTES = 1 << 24
"""The largest body the reader accepts; far above any wire message (64 KiB at most) and a guard
against allocating what a damaged length claims."""

TAKEOVER_GRACE_S = 0.025
"""How long past a due drain the writer may go without running before the loop's next record
drains."""

SLOW_WRITE_S = 0.01
"""A write that took longer than this to reach the kernel or to return is a slow disk: until a
write is fast again, the loop does not take over (its own write would wait as long)."""

YIELD_AFTER_S = 0.0003
"""Encoding time after which the writer releases the GIL once (a few hundred records). A loop
thread that wakes during a drain waits at most this long; releasing much more often makes the
drain itself slow on a busy host, where each release can cost the writer the interpreter's
switch interval (5 ms) to get the GIL back."""

BATCH_BYTES = 1 << 16
"""Encoded bytes after which a drain writes its batch and goes on with a new one, so that a long
drain moves the written mark on as it goes and its buffer does not grow with the backlog."""

SEGMENT_RECORDS = 256
"""Records per segment of the log; written records are freed a whole segment at a time."""

_FRAME = struct.Struct("<II")
_LENGTH = struct.Struct("<I")


def _packable(obj: Any) -> Any:
    # numpy scalars and arrays that are not Python float/int subclasses (float32, int64 arrays)
    if hasattr(obj, "tolist"):
        return obj.tolist()
    return str(obj)  # a Path or an enum in a config: its text is what a reader wants


def _frame(body: bytes) -> bytes:
    length = _LENGTH.pack(len(body))
    return _FRAME.pack(len(body), zlib.crc32(body, zlib.crc32(length))) + body


class _Drainer:
    """What one of the two threads that drain (the writer thread, the loop) keeps for itself:
    every number here has a single thread that changes it, so none needs a lock, and no two
    encodes ever share a packer's buffer."""

    __slots__ = ("done", "bytes", "unencodable", "unencodable_counts", "high_water", "max_drain_s", "packer")

    def __init__(self) -> None:
        self.done = 0
        """Every record with a lower sequence number is in the file, as far as this thread knows."""
        self.bytes = 0
        self.unencodable = 0
        self.unencodable_counts: dict[str, int] = {}
        self.high_water = 0
        self.max_drain_s = 0.0
        self.packer = msgpack.Packer(use_bin_type=True, default=_packable)


class SessionRecorder:
    """Append-only recording of one service's traffic, measurements and rendered output.

    The recording methods are for one producer thread (the service loop): they number the record
    and append it to the log without a lock, so calls from several threads at once could give
    two records one sequence number. When ``max_queue`` records are not yet in the file, new ones
    are refused and counted (drop-newest): the refusal is the cheapest path the loop can take at
    the moment the machine is already behind, every record already accepted stays in sequence
    without a hole inside it, and a ``dropped`` marker goes where the hole is.

    ``path`` is a file name (created or truncated, parent folders made) or an open binary file
    object, which is then closed by ``close``; the promise that two drains at once never
    interleave inside a frame is the kernel's for a file opened here with ``O_APPEND``, and a
    file object must keep it itself (a buffered file's lock does). The header is written and
    handed to the kernel in the constructor, so construct the recorder before the loop starts.

    A writer that fails (disk full, device gone) stops writing and keeps the error in ``error``;
    the loop is never disturbed, its later records are counted as dropped, and ``close`` returns
    the counters with the error instead of raising, because it is typically called from a
    ``finally:`` whose own exception must not be masked.
    """

    def __init__(self, path: str | os.PathLike | IO[bytes], role: str, arm: str, flush_interval_s: float = 0.05,
                 max_queue: int = 200_000, *, config: Mapping[str, Any] | None = None, fsync: bool = False,
                 t_origin_monotonic_s: float = 0.0) -> None:
        if not flush_interval_s > 0:
            raise ValueError(f"flush_interval_s must be > 0, got {flush_interval_s!r}")
        if max_queue < 1:
            raise ValueError(f"max_queue must be >= 1, got {max_queue!r}")
        self.flush_interval_s = float(flush_interval_s)
        self.max_queue = int(max_queue)
        self.fsync = fsync
        self.dropped = 0
        self.lost = 0
        self.error: str | None = None
        self.takeovers = 0
        """Drains the loop did because the writer had not run for the grace past a due one."""
        self._seq = 0
        """The next record's sequence number; every record below it is in the log (or written)."""
        self._segment: list[tuple[str, float, str, Any] | None] = []
        self._segments: list[tuple[int, list]] = [(0, self._segment)]
        """(first sequence number, records) of each segment not yet freed, oldest first. Only the
        loop appends to a segment, and it replaces this list instead of changing it, so a drain
        reads a snapshot without a lock. A slot is None once a drain found it unencodable."""
        self._markers = 0
        self._counts: dict[str, int] = {}
        self._marked_dropped = 0
        self._last_dropped_t_s = 0.0
        self._writer = _Drainer()
        self._loop = _Drainer()
        self._synced_bytes = 0
        self._closing = threading.Event()
        self._closed = False
        self._writer_due_s = time.monotonic() + self.flush_interval_s + TAKEOVER_GRACE_S
        """When the loop takes over unless the writer runs before."""
        self._writer_in_kernel_until = 0
        """While the writer is in ``write``: the file size once that write is in the kernel
        (infinite in ``fsync``); 0 otherwise. See the module's docstring."""
        self._disk_slow = False
        """Whether the last write took longer than ``SLOW_WRITE_S``."""
        self._writer_writing_since_s: float | None = None
        """When the writer's current ``write`` began (None: not in one)."""
        self._loop_due_s = 0.0
        """The earliest next drain by the loop, one flush interval and the grace after its last:
        a writer that is not run at all gets a drain per interval from the loop, not one per record."""
        if isinstance(path, (str, os.PathLike)):
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            # O_APPEND: one write of whole frames is one append (the module's docstring). Unbuffered:
            # each write is a single write(2) straight to the kernel, so no bytes wait in a
            # user-space buffer that a kill would lose, and two threads writing share no buffer.
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o666)
            try:
                self._file: IO[bytes] = open(fd, "ab", buffering=0)  # noqa: SIM115 - closed by close()
            except BaseException:
                os.close(fd)
                raise
            self.path: str | None = os.fspath(path)
        else:
            self._file = path
            self.path = getattr(path, "name", None)
        monotonic_s, wall_ns = time.monotonic(), time.time_ns()
        self.header = {
            "k": "header", "format": FORMAT, "version": VERSION, "role": role, "arm": arm,
            "host": socket.gethostname(), "pid": os.getpid(),
            "monotonic_s": monotonic_s, "wall_s": wall_ns * 1e-9, "wall_ns": wall_ns,
            "t_origin_monotonic_s": float(t_origin_monotonic_s),
            "flush_interval_s": self.flush_interval_s, "max_queue": self.max_queue, "fsync": bool(fsync),
            "config": dict(config or {}),
        }
        try:
            self._write(MAGIC + _frame(self._writer.packer.pack(self.header)), self._writer)
        except BaseException:
            self._file.close()
            raise
        self._thread = threading.Thread(target=self._run, name=f"recorder-{role}-{arm}", daemon=True)
        self._thread.start()

    # --- called from the loop: append and return ----------------------------------------------

    def record(self, t_s: float, kind: str, name: str, data: Any) -> None:
        """Log one record; ``data`` must not be changed afterwards (pass a copy or an immutable
        value). Kinds outside ``KINDS`` are accepted, so that a newer service can record what an
        older reader skips."""
        seq = self._seq
        full = self.max_queue
        # max_queue records not yet in the file, by the higher of the two marks (no max() call)
        if (seq - self._writer.done >= full and seq - self._loop.done >= full) or self._closed:
            self.dropped += 1
            self._last_dropped_t_s = t_s
            return
        if self.dropped != self._marked_dropped:
            self._mark_dropped()
            seq = self._seq
        # _append without the call: this is the path of every record
        segment = self._segment
        if len(segment) == SEGMENT_RECORDS:
            segment = self._new_segment(seq)
        segment.append((kind, t_s, name, data))
        self._seq = seq + 1
        counts = self._counts
        counts[kind] = counts.get(kind, 0) + 1
        now = time.monotonic()
        if now > self._writer_due_s and now > self._loop_due_s:
            self._take_over()

    def sent(self, t_s: float, key: str, payload: bytes) -> None:
        """A payload published on ``key``, exactly as it went on the wire."""
        self.record(t_s, "sent", key, payload if type(payload) is bytes else bytes(payload))

    def received(self, t_s: float, key: str, payload: bytes) -> None:
        """A payload received on ``key``, before decoding, so rejected messages are kept too."""
        self.record(t_s, "received", key, payload if type(payload) is bytes else bytes(payload))

    def measured(self, t_s: float, name: str, values) -> None:
        """A measured vector (a copy is taken); name it with its unit, e.g. ``tip_force_n``."""
        self.record(t_s, "measured", name, values.tolist() if isinstance(values, np.ndarray) else list(values))

    def rendered(self, t_s: float, values, name: str = "force_n") -> None:
        """The force commanded to the haptic device (a copy is taken)."""
        self.record(t_s, "rendered", name, values.tolist() if isinstance(values, np.ndarray) else list(values))

    def event(self, t_s: float, name: str, data: Any = None) -> None:
        """Something that happened once: a mode change, a lost peer, a fault."""
        self.record(t_s, "event", name, data)

    def _append(self, item: tuple[str, float, str, Any]) -> None:
        seq = self._seq
        segment = self._segment
        if len(segment) == SEGMENT_RECORDS:
            segment = self._new_segment(seq)
        segment.append(item)
        # Published after the append, and a drain reads _seq before _segments: every record below
        # the _seq a drain read is in the segments it reads next, or was written and freed.
        self._seq = seq + 1

    def _new_segment(self, seq: int) -> list:
        done = self._done()
        segment: list = []
        # Full segments wholly below the mark are freed; a drain still reading one holds its own
        # reference to the previous list.
        self._segments = [s for s in self._segments if s[0] + SEGMENT_RECORDS > done] + [(seq, segment)]
        self._segment = segment
        return segment

    def _mark_dropped(self) -> None:
        marked = self.dropped
        self._append((DROPPED, self._last_dropped_t_s, "", marked - self._marked_dropped))
        self._marked_dropped = marked
        self._markers += 1

    def _take_over(self) -> None:
        """A drain on the loop's own time: the writer has not run for the grace past a due drain."""
        in_kernel_until = self._writer_in_kernel_until
        on_its_way = bool(in_kernel_until) and self._file_size() < in_kernel_until
        since = self._writer_writing_since_s
        if on_its_way and since is not None and time.monotonic() - since > SLOW_WRITE_S:
            self._disk_slow = True  # until a write is fast again
        if on_its_way or self._disk_slow:
            # The writer's write is still on its way into the kernel, or a write was slow: a slow
            # disk, which the loop's own write would wait for. Look again after a tick.
            self._loop_due_s = time.monotonic() + 0.001
            return
        if self._drain(self._loop, writer_thread=False):
            self.takeovers += 1
        self._loop_due_s = time.monotonic() + self.flush_interval_s + TAKEOVER_GRACE_S

    def _file_size(self) -> int:
        """The file's size in the kernel (a cheap ``fstat``, which takes no lock a write holds);
        -1 for a file object without a descriptor, which the loop then never overtakes in a write."""
        try:
            return os.fstat(self._file.fileno()).st_size
        except (OSError, ValueError, AttributeError):  # io.UnsupportedOperation is an OSError and a ValueError
            return -1

    # --- draining: the writer thread, the loop's takeover, close ------------------------------

    def _done(self) -> int:
        return max(self._writer.done, self._loop.done)

    def _log(self, start: int, until: int) -> Iterator[tuple[int, list, int]]:
        """(sequence number, segment, index in it) of each record in the log from ``start`` up to
        ``until``; records already freed are skipped (they are in the file)."""
        for base, records in self._segments:
            if base >= until:
                return
            for i in range(max(start, base) - base, min(until - base, len(records))):
                yield base + i, records, i

    def _write(self, data: bytes | bytearray, side: _Drainer) -> None:
        start_s = time.monotonic()
        view = memoryview(data)
        while view:
            # A regular file takes the whole buffer in one write (the module's docstring); a short
            # count only comes from a full disk or a file object that is not a regular file.
            n = self._file.write(view)
            if n is None:  # a non-blocking raw file that could take nothing now
                time.sleep(0.001)
                continue
            view = view[n:]
        self._file.flush()
        self._disk_slow = time.monotonic() - start_s > SLOW_WRITE_S
        side.bytes += len(data)

    def _write_batch(self, side: _Drainer, start: int, until: int, writer_thread: bool) -> int:
        """Encode records from ``start`` on, up to ``until`` or ``BATCH_BYTES``, and append them with
        one write; returns the sequence number below which every record is now in the file."""
        pack, chunk, end = side.packer.pack, bytearray(), until
        clock = time.perf_counter
        yield_at_s = clock() + YIELD_AFTER_S
        for seq, records, i in self._log(start, until):
            item = records[i]
            if item is None:
                continue
            kind, t_s, name, data = item
            try:
                body = pack({"s": seq, "k": kind, "t": t_s, "n": name, "d": data})
            except Exception:  # noqa: BLE001 - an unencodable value: one lost record, not a dead writer
                side.packer.reset()
                # Cleared, so that a later drain neither retries nor counts it again (two drains on
                # it at the same moment would both count it).
                if records[i] is not None:
                    records[i] = None
                    side.unencodable += 1
                    side.unencodable_counts[kind] = side.unencodable_counts.get(kind, 0) + 1
                continue
            chunk += _frame(body)
            if len(chunk) >= BATCH_BYTES:
                end = seq + 1
                break
            if writer_thread and seq % 16 == 0 and clock() > yield_at_s:
                # Encoding holds the GIL, and a loop thread waking meanwhile would otherwise wait
                # for the interpreter's switch interval (5 ms) or the end of the batch.
                time.sleep(0)
                yield_at_s = clock() + YIELD_AFTER_S
        if chunk:
            if writer_thread:
                # A drain by the loop landing meanwhile grows the file too and can let the loop in
                # early; its next write then queues behind this one, once.
                self._writer_in_kernel_until = self._file_size() + len(chunk)
                now_s = time.monotonic()
                self._writer_writing_since_s, self._writer_due_s = now_s, now_s + TAKEOVER_GRACE_S
            try:
                self._write(chunk, side)
            finally:
                if writer_thread:
                    self._writer_writing_since_s = None
            if writer_thread:
                self._writer_in_kernel_until = 0
                self._writer_due_s = time.monotonic() + TAKEOVER_GRACE_S
        return end

    def _drain(self, side: _Drainer, writer_thread: bool) -> bool:
        """Write every record logged so far that is not yet in the file; False once writing has
        failed for good."""
        if self.error is not None:
            return False
        start_s = time.monotonic()
        until = self._seq  # read before _log reads the segments: see _append
        try:
            done = self._done()
            side.high_water = max(side.high_water, until - done)
            while done < until:
                side.done = self._write_batch(side, done, until, writer_thread)
                done = self._done()
            if writer_thread:
                self._sync()
        except Exception as exc:  # noqa: BLE001 - disk full, device gone: the loop must go on
            self._fail(exc)
            return False
        side.max_drain_s = max(side.max_drain_s, time.monotonic() - start_s)
        return True

    def _sync(self) -> None:
        """``fsync`` when asked for and anything was written since the last one (the loop's drains
        included); only the writer thread and close call this."""
        written = self._writer.bytes + self._loop.bytes
        if self.fsync and written != self._synced_bytes:
            self._writer_in_kernel_until = float("inf")  # waiting for the disk: never overtaken
            os.fsync(self._file.fileno())
            self._writer_in_kernel_until = 0
            self._synced_bytes = written

    def _fail(self, exc: Exception) -> None:
        self.error = f"{type(exc).__name__}: {exc}"
        self._closed = True  # refuse and count from now on instead of filling memory
        self.lost = sum(1 for _, records, i in self._log(self._done(), self._seq)
                        if records[i] is not None and records[i][0] != DROPPED)
        self._segments = []  # nothing will be written: free the log (the loop's segment is its own)

    def _run(self) -> None:
        # Deadlines on a fixed grid, so a slow drain does not push every later flush back.
        next_s = time.monotonic() + self.flush_interval_s
        self._writer_due_s = next_s + TAKEOVER_GRACE_S
        while True:
            closing = self._closing.wait(max(next_s - time.monotonic(), 0.0))
            start_s = time.monotonic()
            self._writer_due_s = start_s + TAKEOVER_GRACE_S  # running again
            next_s = max(next_s + self.flush_interval_s, start_s)
            ok = self._drain(self._writer, writer_thread=True)
            # After a slow write the next drain is due at once: the grace counts from now.
            self._writer_due_s = max(next_s, time.monotonic()) + TAKEOVER_GRACE_S
            if not ok or closing:
                return

    # --- lifecycle ------------------------------------------------------------------------------

    def stats(self) -> dict[str, Any]:
        """Counters so far; cheap enough for a status message."""
        writer, loop = self._writer, self._loop
        unencodable = writer.unencodable + loop.unencodable
        # Not yet in the file: a ``dropped`` marker among them counts as a record here until it
        # is written, so ``records`` is exact once nothing is queued (after close, or a failure).
        queued = 0 if self.error is not None else self._seq - self._done()
        counts = dict(self._counts)  # one copy in C: the loop may add a kind meanwhile
        for side in (writer, loop):
            for kind, n in dict(side.unencodable_counts).items():
                counts[kind] -= n
        accepted = self._seq - self._markers
        return {"records": max(accepted - unencodable - self.lost - queued, 0), "dropped": self.dropped,
                "unencodable": unencodable, "lost": self.lost, "queued": queued,
                "bytes": writer.bytes + loop.bytes, "counts": {k: n for k, n in counts.items() if n},
                "queue_high_water": max(writer.high_water, loop.high_water),
                "max_drain_s": max(writer.max_drain_s, loop.max_drain_s), "takeovers": self.takeovers,
                "error": self.error}

    def close(self) -> dict[str, Any]:
        """Write what is not yet in the file and the footer, close the file; returns the counters.
        Idempotent. Call it once the loop has stopped recording (one producer, see the class)."""
        if self._thread.is_alive() or not self._file.closed:
            self._closing.set()
            self._thread.join()
            self._closed = True
            if self.error is None:
                if self.dropped != self._marked_dropped:
                    self._mark_dropped()  # a hole at the end: no record was accepted after it
                # The records logged between the writer's last drain and _closed; the writer has
                # stopped, so this thread drains as the writer.
                if self._drain(self._writer, writer_thread=False):
                    stats = self.stats()
                    footer = {"k": "footer", **{k: stats[k] for k in ("records", "dropped", "unencodable", "counts",
                                                                      "queue_high_water", "max_drain_s", "takeovers")},
                              "monotonic_s": time.monotonic(), "wall_ns": time.time_ns()}
                    try:
                        self._write(_frame(self._writer.packer.pack(footer)), self._writer)
                        self._sync()
                    except Exception as exc:  # noqa: BLE001 - reported in the counters, see the class
                        self.error = f"{type(exc).__name__}: {exc}"
            self._segments = []
            self._segment = []
            try:
                self._file.close()
            except OSError as exc:
                self.error = self.error or f"{type(exc).__name__}: {exc}"
        return self.stats()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


# --- reading --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Series:
    """One measured or rendered stream: ``values[i]`` at ``t_s[i]``; a row shorter than the
    longest is padded with NaN, so a stream whose width changed still loads."""

    t_s: np.ndarray
    values: np.ndarray


@dataclass(frozen=True)
class Messages:
    """One stream of payloads (bytes) or events (any value), in file order."""

    t_s: np.ndarray
    data: list


@dataclass(frozen=True)
class Session:
    path: str
    header: dict
    footer: dict | None
    """None when the writer never closed the file (a crash, a kill, a power loss)."""
    streams: dict[str, dict[str, Series | Messages]]
    """kind -> name -> stream."""
    dropped: list[tuple[float, int]] = field(default_factory=list)
    """(time of the newest refused record, how many) per ``dropped`` marker."""
    records: int = 0
    """Records read, header and footer excluded."""
    skipped_records: int = 0
    """Records with a valid frame but a kind or content this reader does not know."""
    ignored_tail_bytes: int = 0
    """Bytes after the last valid frame (a record cut short by a crash, or damage)."""
    duplicate_records: int = 0
    """Frames left out because an earlier one had their sequence number (two drains at once)."""

    @property
    def crashed(self) -> bool:
        return self.footer is None

    @property
    def role(self) -> str:
        return self.header.get("role", "")

    @property
    def arm(self) -> str:
        return self.header.get("arm", "")

    def kind(self, kind: str) -> dict[str, Series | Messages]:
        return self.streams.get(kind, {})

    @property
    def sent(self) -> dict[str, Messages]:
        return self.kind("sent")  # type: ignore[return-value]

    @property
    def received(self) -> dict[str, Messages]:
        return self.kind("received")  # type: ignore[return-value]

    @property
    def measured(self) -> dict[str, Series]:
        return self.kind("measured")  # type: ignore[return-value]

    @property
    def rendered(self) -> dict[str, Series]:
        return self.kind("rendered")  # type: ignore[return-value]

    @property
    def events(self) -> dict[str, Messages]:
        return self.kind("event")  # type: ignore[return-value]


class NullRecorder:
    """What a service records with when no recording was asked for: every call does nothing,
    so the loop calls the recorder unconditionally."""

    def record(self, t_s: float, kind: str, name: str, data: Any) -> None: ...
    def sent(self, t_s: float, key: str, payload: bytes) -> None: ...
    def received(self, t_s: float, key: str, payload: bytes) -> None: ...
    def measured(self, t_s: float, name: str, values) -> None: ...
    def rendered(self, t_s: float, values, name: str = "force_n") -> None: ...
    def event(self, t_s: float, name: str, data: Any = None) -> None: ...

    def close(self) -> dict[str, Any]:
        return {}


def open_recorder(path: str | None, role: str, arm: str, config: Mapping[str, Any] | None = None) -> SessionRecorder | NullRecorder:
    """A ``SessionRecorder`` on ``path``, or a ``NullRecorder`` when ``path`` is None."""
    return NullRecorder() if path is None else SessionRecorder(path, role, arm, config=config)


def _frames(data: bytes, offset: int):
    """Yield (body, end offset) for each intact frame from ``offset``; stop at the first that is
    cut short or fails its check."""
    size = len(data)
    while offset + _FRAME.size <= size:
        length, crc = _FRAME.unpack_from(data, offset)
        end = offset + _FRAME.size + length
        if length == 0 or length > MAX_RECORD_BYTES or end > size:
            return
        body = data[offset + _FRAME.size:end]
        if zlib.crc32(body, zlib.crc32(data[offset:offset + 4])) != crc:
            return
        yield body, end
        offset = end


def _unpack(body: bytes) -> Any:
    try:
        return msgpack.unpackb(body, raw=False, strict_map_key=False)
    except Exception:  # noqa: BLE001 - a valid CRC around something that is not msgpack
        return None


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _in_sequence(logged: list[tuple[int, dict]]) -> list[dict]:
    """The records in sequence order, the first frame of each sequence number only."""
    first: dict[int, dict] = {}
    for seq, rec in logged:
        first.setdefault(seq, rec)
    # A recording is in sequence but for the few frames of two drains at once, and sorting
    # nearly sorted keys is linear.
    return [first[seq] for seq in sorted(first)]


def read_session(path: str | os.PathLike) -> Session:
    """Read a recording, complete or cut short at any byte; ValueError if it is not one.

    OSError propagates for a file that cannot be read at all.
    """
    path = os.fspath(path)
    with open(path, "rb") as handle:
        data = handle.read()
    if not data.startswith(MAGIC):
        raise ValueError(f"{path}: not a NIMA session recording (no {FORMAT} signature)")
    frames = _frames(data, len(MAGIC))
    first = next(frames, None)
    header = _unpack(first[0]) if first else None
    if not isinstance(header, dict) or header.get("k") != "header" or header.get("format") != FORMAT:
        raise ValueError(f"{path}: {FORMAT} signature but no readable header record")
    version = header.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or version > VERSION or version < 1:
        raise ValueError(f"{path}: {FORMAT} version {version!r}; this reader reads versions 1..{VERSION}")
    end = first[1]
    footer = None
    logged: list[tuple[int, dict]] = []
    skipped = 0
    for body, end in frames:  # noqa: B007 - end is the offset after the last good frame, read below
        rec = _unpack(body)
        if not isinstance(rec, dict):
            skipped += 1
            continue
        if rec.get("k") == "footer":
            footer = rec
            break
        seq = rec.get("s") if version >= 2 else len(logged)  # version 1: file order is the order
        if not isinstance(seq, int) or isinstance(seq, bool):
            skipped += 1
            continue
        logged.append((seq, rec))
    in_sequence = _in_sequence(logged)
    times: dict[tuple[str, str], list[float]] = {}
    values: dict[tuple[str, str], list] = {}
    dropped: list[tuple[float, int]] = []
    records = 0
    for rec in in_sequence:
        kind = rec.get("k")
        t_s, name, value = rec.get("t"), rec.get("n"), rec.get("d")
        if not _is_number(t_s):
            skipped += 1
            continue
        if kind == DROPPED:
            if _is_number(value):
                dropped.append((float(t_s), int(value)))
            continue
        if kind not in KINDS or not isinstance(name, str):
            skipped += 1
            continue
        if kind in VECTOR_KINDS:
            if not isinstance(value, list) or not all(_is_number(x) for x in value):
                skipped += 1
                continue
        elif kind in PAYLOAD_KINDS and not isinstance(value, bytes):
            skipped += 1
            continue
        times.setdefault((kind, name), []).append(float(t_s))
        values.setdefault((kind, name), []).append(value)
        records += 1
    streams: dict[str, dict[str, Series | Messages]] = {}
    for (kind, name), t in times.items():
        items = values[(kind, name)]
        if kind in VECTOR_KINDS:
            width = max(len(v) for v in items)
            array = np.full((len(items), width), np.nan)
            for i, v in enumerate(items):
                array[i, :len(v)] = v
            stream: Series | Messages = Series(np.array(t), array)
        else:
            stream = Messages(np.array(t), items)
        streams.setdefault(kind, {})[name] = stream
    return Session(path=path, header=header, footer=footer, streams=streams, dropped=dropped, records=records,
                   skipped_records=skipped, ignored_tail_bytes=len(data) - end,
                   duplicate_records=len(logged) - len(in_sequence))
