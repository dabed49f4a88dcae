"""The follower's identification in a process of its own, beside the 1 kHz sample loop.

Identifying a window (3 axes × 5 orders), the long-memory law and the change rule take about
2 ms at 100 Hz, two sample periods. Run in the loop, they made every tenth tick late; run in a
thread beside it, they still held the GIL the loop needs for most of each tick. Here the loop
hands each window's new samples to a process of its own through a pipe and goes on; that
process identifies, decides what to send and encodes it (``follower.model_stream``), and the
loop publishes what is ready at its next sample.

The loop never blocks on the worker: at most ``MAX_IN_FLIGHT`` windows are handed over and not
yet answered. When the worker falls behind (a host short of CPU), the loop keeps the new samples
and hands them over with the next window, and the worker adds everything it finds waiting and
identifies once, at the newest time: the model sent is the newest possible, never a backlog;
``coalesced`` counts the windows so joined. The time a window waited is added to its age on the
wire, so the leader's staleness stays true. A worker that fails or dies is raised in the loop at
its next ``take``: the follower stops, its token goes and the leader fades out.
"""

from __future__ import annotations

import multiprocessing
import pickle
import select
import time

from follower.model_stream import ModelStream, StreamCounts

MAX_IN_FLIGHT = 2
"""Windows handed over and not yet answered before the loop keeps samples back."""
START_TIMEOUT_S = 60.0
"""How long the worker may take to import and start (a cold host)."""


class WorkerFailed(RuntimeError):
    """The identification process failed or went away."""


class ModelWorker:
    def __init__(self, config, stamp_ns) -> None:
        """``config``: the follower's; ``stamp_ns``: a module-level function (it is pickled)."""
        ctx = multiprocessing.get_context("spawn")  # never fork a process that runs zenoh's threads
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(target=_serve, args=(child, config, stamp_ns), name="nima-identification", daemon=True)
        self._process.start()
        child.close()
        # A poll object made once: Connection.poll builds a selector on every call (tens of µs,
        # twice a tick), this one is a single syscall.
        self._readable = select.poll()
        self._readable.register(self._conn.fileno(), select.POLLIN)
        self.counts = StreamCounts()
        self.submitted = 0
        self.answered = 0
        self.coalesced = 0
        """Windows identified together with a later one instead of on their own."""
        self.held_back = 0
        """Windows the loop kept back while the worker was busy (sent with the next)."""
        self._closed = False
        self._wait_ready()

    def _wait_ready(self) -> None:
        if not self._conn.poll(START_TIMEOUT_S):
            self.close()
            raise WorkerFailed(f"the identification process did not start within {START_TIMEOUT_S:g} s")
        self._receive()

    @property
    def pid(self) -> int | None:
        return self._process.pid

    def submit(self, t_s: float, batch) -> bool:
        """Hand a window's new samples over; False (nothing sent) while ``MAX_IN_FLIGHT`` windows
        are unanswered: keep the samples and hand them over with the next window."""
        if self.submitted - self.answered >= MAX_IN_FLIGHT:
            self.held_back += 1
            return False
        self._conn.send_bytes(pickle.dumps((t_s, time.monotonic(), batch), protocol=pickle.HIGHEST_PROTOCOL))
        self.submitted += 1
        return True

    @property
    def busy(self) -> bool:
        """A window handed over has not been answered (by what ``take`` received so far)."""
        return self.answered < self.submitted

    def take(self) -> list[tuple[str, bytes]]:
        """The messages ready to publish, in the order they were made (the worker answers only
        windows handed over: nothing to look for while none is out; one that died meanwhile is
        found at the next window's take, 10 ms later)."""
        out = []
        try:
            while self.busy and self._readable.poll(0):
                out.extend(self._receive())
        except (EOFError, OSError) as e:
            raise WorkerFailed(f"the identification process went away (exit code {self._process.exitcode})") from e
        return out

    def _receive(self) -> list[tuple[str, bytes]]:
        kind, payload = pickle.loads(self._conn.recv_bytes())
        if kind == "error":
            raise WorkerFailed(f"identification failed: {payload}")
        if kind == "ready":
            return []
        messages, counts, windows = payload
        self.counts = counts
        self.answered += windows
        self.coalesced += windows - 1
        return messages

    def close(self, timeout_s: float = 5.0) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._conn.send_bytes(pickle.dumps(None))
        except (OSError, ValueError):
            pass  # already gone
        self._process.join(timeout_s)
        if self._process.is_alive():
            self._process.kill()
            self._process.join()
        self._conn.close()


def _serve(conn, config, stamp_ns) -> None:
    """The worker's loop: wait for a window, take every window waiting, identify once."""
    import shared  # noqa: F401  (one BLAS thread)
    from shared.realtime import make_thread_ordinary

    make_thread_ordinary()
    stream = ModelStream(config, stamp_ns)  # its compiled kernels loaded (or compiled) before "ready"
    conn.send_bytes(pickle.dumps(("ready", None)))
    while True:
        try:
            jobs = [pickle.loads(conn.recv_bytes())]
            while jobs[-1] is not None and conn.poll():
                jobs.append(pickle.loads(conn.recv_bytes()))
        except (EOFError, OSError):
            return  # the follower went away
        if jobs[-1] is None:
            return
        t_s, handed_s, _ = jobs[-1]
        try:
            messages = stream.models(t_s, [batch for _, _, batch in jobs], time.monotonic() - handed_s)
        except Exception as e:  # reported to the loop, which stops the follower
            conn.send_bytes(pickle.dumps(("error", repr(e))))
            return
        conn.send_bytes(pickle.dumps(("models", (messages, stream.counts, len(jobs))), protocol=pickle.HIGHEST_PROTOCOL))
