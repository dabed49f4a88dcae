"""A live view of a running service on its terminal: a few lines refreshed twice a second.

The loop hands a snapshot of its health to ``LiveView.update`` at its status cadence (a dict,
cheap to make); a thread of its own, under the ordinary scheduler, renders the newest with
``rich.live`` and never makes the loop wait for the terminal. Off when the output is not a
terminal (piped, redirected, in a container's log), so scripts and logs see plain lines only.

What a snapshot holds (every part optional, ``render_snapshot`` shows what it finds):
``role``, ``arm``, ``state``; ``loop``: ``rate_hz``, ``target_hz``, ``p99_ms``, ``late_per_s``,
``fifo_priority``; ``model``: ``age_ms``, ``orders``, ``law``; ``force``: named vectors [N];
``link``: named counts and rates; ``peer``: ``name``, ``present``; ``identification``: counts.
"""

from __future__ import annotations

import sys
import threading

import numpy as np

from shared.realtime import make_thread_ordinary

REFRESH_S = 0.5


def loop_view(rates: dict[str, float], target_hz: float) -> dict:
    """A snapshot's ``loop`` part from the figures a service's status carries
    (``shared.status.loop_figures`` and its rate meter)."""
    return {"rate_hz": rates.get("loop"), "target_hz": target_hz, "p99_ms": rates.get("loop_p99_ms"),
            "late_per_s": rates.get("loop_late", 0.0), "fifo_priority": rates.get("loop_fifo_priority", 0.0)}


def render_snapshot(snapshot: dict):
    """The view of one snapshot, as a rich renderable (a table of a few rows)."""
    from rich.table import Table
    from rich.text import Text

    table = Table.grid(padding=(0, 2))
    table.add_column(style="bold", no_wrap=True)
    table.add_column()
    state = snapshot.get("state", "?")
    style = {"ok": "green", "estop": "bold red", "stale": "yellow", "holding": "yellow"}.get(state, "")
    title = Text(f"nima {snapshot.get('role', '?')} {snapshot.get('arm', '')}  ")
    title.append(state.upper() if state == "estop" else state, style=style)
    table.add_row("", title)
    loop = snapshot.get("loop")
    if loop:
        rate, target = loop.get("rate_hz"), loop.get("target_hz", 1000.0)
        line = Text(f"{rate:.0f} of {target:.0f} Hz" if rate is not None else "starting",
                    style="red" if rate is not None and rate < 0.95 * target else "")
        if loop.get("p99_ms") is not None:
            p99 = loop["p99_ms"]
            line.append(f"  period p99 {p99:.2f} ms", style="red" if p99 > 2e3 / target else "")
        line.append(f"  late {loop.get('late_per_s', 0):.0f}/s")
        priority = loop.get("fifo_priority", 0)
        line.append(f"  SCHED_FIFO {priority:.0f}" if priority else "  ordinary scheduler", style="" if priority else "yellow")
        table.add_row("loop", line)
    model = snapshot.get("model")
    if model is not None:
        age = model.get("age_ms")
        if age is None:
            table.add_row("model", Text("none yet", style="yellow"))
        else:
            orders = model.get("orders")
            table.add_row("model", Text(f"age {age:.0f} ms  orders {'/'.join(str(n) for n in orders) if orders else '-'}"
                                        f"{'  + long-memory law' if model.get('law') else ''}",
                                        style="yellow" if age > 100 else ""))
    for name, vector in (snapshot.get("force") or {}).items():
        v = np.asarray(vector, dtype=float)
        table.add_row(name, f"|F| {np.linalg.norm(v):5.2f} N  ({v[0]:+.2f}, {v[1]:+.2f}, {v[2]:+.2f})")
    for key in ("identification", "link"):
        part = snapshot.get(key)
        if part:
            table.add_row(key, "  ".join(f"{k} {_figure(v)}" for k, v in part.items()))
    peer = snapshot.get("peer")
    if peer:
        table.add_row(peer.get("name", "peer"), Text("present", style="green") if peer.get("present") else Text("gone", style="bold red"))
    return table


def _figure(value) -> str:
    if isinstance(value, float):
        return f"{value:.1f}"
    return str(value)


class LiveView:
    """The live view of one service; ``enabled`` None: on when ``stream`` is a terminal."""

    def __init__(self, stream=None, enabled: bool | None = None, refresh_s: float = REFRESH_S) -> None:
        self._stream = stream or sys.stdout
        self.enabled = bool(self._stream.isatty()) if enabled is None else enabled
        self._refresh_s = refresh_s
        self._snapshot: dict | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.renders = 0

    def start(self) -> LiveView:
        """Start the rendering thread (before the loop raises its own priority)."""
        if self.enabled and self._thread is None:
            self._thread = threading.Thread(target=self._run, name="nima-live-view", daemon=True)
            self._thread.start()
        return self

    def update(self, snapshot: dict) -> None:
        """The loop's newest snapshot: stored, rendered at the next refresh."""
        if self.enabled:
            with self._lock:
                self._snapshot = snapshot

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def __enter__(self) -> LiveView:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def _run(self) -> None:
        from rich.console import Console
        from rich.live import Live

        make_thread_ordinary()
        console = Console(file=self._stream, force_terminal=True)
        with Live(console=console, auto_refresh=False, transient=False, redirect_stdout=False, redirect_stderr=False) as live:
            while not self._stop.wait(self._refresh_s):
                with self._lock:
                    snapshot, self._snapshot = self._snapshot, None
                if snapshot is not None:
                    live.update(render_snapshot(snapshot), refresh=True)
                    self.renders += 1
