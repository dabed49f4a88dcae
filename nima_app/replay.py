"""``nima replay``: what a session recording holds, as a summary, a figure and a rerun file.

A recording of either service (``shared.recording``) is summarised per stream (count, rate,
gaps), per force (rendered on the leader, measured on the follower, and the measured force the
leader received in ``ForceMsg``), and per received key (payloads that do not decode, sequence
numbers missing). Times in the summary count from the first record of the file.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import numpy as np

from shared import protocol
from shared.status import SeqGaps
from shared.recording import (
    PAYLOAD_KINDS,
    VECTOR_KINDS,
    Messages,
    Series,
    Session,
    read_session,
)

GAP_S = 0.1
"""A silence longer than this in a 1 kHz or 100 Hz stream is what the leader's model fade-out
(0.1 s) would already feel, so it is reported."""

EXIT_BAD_INPUT = 2
RATE_BIN_S = 0.1


def _entity(*parts: str) -> str:
    """A rerun entity path from stream names that may hold spaces or other punctuation."""
    return "/".join(re.sub(r"[^A-Za-z0-9_/.-]", "_", p) for p in parts)


def _start_s(session: Session) -> float:
    firsts = [s.t_s[0] for kinds in session.streams.values() for s in kinds.values() if len(s.t_s)]
    return min(firsts) if firsts else 0.0


def _end_s(session: Session) -> float:
    lasts = [s.t_s[-1] for kinds in session.streams.values() for s in kinds.values() if len(s.t_s)]
    return max(lasts) if lasts else 0.0


def _gaps(t_s: np.ndarray, start_s: float, gap_s: float) -> list[dict]:
    if len(t_s) < 2:
        return []
    dt = np.diff(t_s)
    return [{"t_s": float(t_s[i] - start_s), "duration_s": float(dt[i])} for i in np.flatnonzero(dt > gap_s)]


def _force_stats(values: np.ndarray) -> dict:
    values = values[:, :3]
    finite = values[np.all(np.isfinite(values), axis=1)]
    if len(finite) == 0:
        return {"samples": 0}
    norm = np.linalg.norm(finite, axis=1)
    return {"samples": len(finite), "max_norm_n": float(norm.max()), "mean_norm_n": float(norm.mean()),
            "max_abs_n": np.abs(finite).max(axis=0).tolist(), "mean_n": finite.mean(axis=0).tolist(),
            "rms_n": np.sqrt((finite ** 2).mean(axis=0)).tolist()}


def _decoded_forces(stream: Messages) -> Series | None:
    """The ``force_n`` of every ForceMsg among the payloads, or None if there is none."""
    t, forces = [], []
    for t_s, payload in zip(stream.t_s, stream.data):
        try:
            msg = protocol.decode(payload, protocol.ForceMsg)
        except protocol.ProtocolError:
            continue
        t.append(t_s)
        forces.append(msg.force_n)
    return Series(np.array(t), np.array(forces).reshape(-1, 3)) if t else None


def force_series(session: Session) -> dict[str, dict[str, Series]]:
    """``rendered`` and ``measured`` forces by stream name; a measured force is any measured
    vector named in newtons (``…_n``) and any ForceMsg sent or received."""
    rendered = {name: s for name, s in session.rendered.items() if s.values.shape[1] >= 3}
    measured = {name: s for name, s in session.measured.items() if name.endswith("_n") and s.values.shape[1] >= 3}
    for kind in PAYLOAD_KINDS:
        for key, stream in session.kind(kind).items():
            if key.endswith("/force"):
                series = _decoded_forces(stream)
                if series is not None:
                    measured[f"{kind} {key}"] = series
    return {"rendered": rendered, "measured": measured}


def _message_health(stream: Messages) -> dict:
    """Payloads without a readable message header, and seq numbers skipped (messages the
    link lost, or the sender never sent)."""
    gaps = SeqGaps()
    for payload in stream.data:
        gaps.observe(payload)
    return {"undecodable": gaps.unreadable, "types": gaps.types, "seq_missing": gaps.missing,
            "seq_not_increasing": gaps.not_increasing}


def _jsonable(value):
    """Event data and config as JSON: payload bytes become their length, keys strings."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (bytes, bytearray)):
        return f"<{len(value)} bytes>"
    if isinstance(value, float) and not np.isfinite(value):
        return None  # JSON has no NaN
    return value


def replay_summary(session: Session, gap_s: float = GAP_S) -> dict:
    """Everything ``nima replay`` reports about a recording, as JSON-ready values."""
    start, end = _start_s(session), _end_s(session)
    header = session.header
    streams = {}
    for kind, by_name in session.streams.items():
        for name, stream in by_name.items():
            t = stream.t_s
            span = float(t[-1] - t[0]) if len(t) > 1 else 0.0
            gaps = _gaps(t, start, gap_s)
            entry = {"kind": kind, "name": name, "count": len(t), "first_s": float(t[0] - start),
                     "last_s": float(t[-1] - start), "rate_hz": (len(t) - 1) / span if span > 0 else None,
                     "gaps": gaps, "max_gap_s": float(np.diff(t).max()) if len(t) > 1 else None}
            if kind in PAYLOAD_KINDS:
                entry["bytes"] = int(sum(len(p) for p in stream.data))
                if kind == "received":
                    entry.update(_message_health(stream))
            streams[f"{kind} {name}"] = entry
    forces = force_series(session)
    footer = session.footer
    return {
        "file": session.path,
        "format": header.get("format"), "version": header.get("version"),
        "role": session.role, "arm": session.arm, "host": header.get("host"),
        "start_wall_s": header.get("wall_s", 0.0) + (start + header.get("t_origin_monotonic_s", 0.0)
                                                     - header.get("monotonic_s", 0.0)) if streams else None,
        "duration_s": end - start,
        "complete": footer is not None,
        "ignored_tail_bytes": session.ignored_tail_bytes,
        "records": session.records,
        "skipped_records": session.skipped_records,
        "dropped": footer.get("dropped", 0) if footer else sum(n for _, n in session.dropped),
        "dropped_at_s": [{"t_s": t - start, "count": n} for t, n in session.dropped],
        "gap_threshold_s": gap_s,
        "streams": streams,
        "force": {group: {name: _force_stats(s.values) for name, s in by_name.items()} for group, by_name in forces.items()},
        "events": [{"t_s": float(t - start), "name": name, "data": _jsonable(d)}
                   for name, s in session.events.items() for t, d in zip(s.t_s, s.data)],
        "config": _jsonable(header.get("config", {})),
    }


def format_summary(summary: dict) -> str:
    """The human-readable report ``nima replay`` prints."""
    state = "closed normally" if summary["complete"] else "no footer: the writer did not close it (crash or kill)"
    lines = [(f"{summary['file']}: {summary['role']} of arm {summary['arm']!r}, {summary['duration_s']:.3f} s, "
              f"{summary['records']} records, {summary['dropped']} dropped; {state}")]
    if summary["ignored_tail_bytes"]:
        lines.append(f"  {summary['ignored_tail_bytes']} bytes ignored at the end (a record cut short or damaged)")
    if summary["skipped_records"]:
        lines.append(f"  {summary['skipped_records']} records of a kind or content this reader does not know")
    for label, s in summary["streams"].items():
        rate = f"{s['rate_hz']:9.1f} Hz" if s["rate_hz"] is not None else "        - Hz"
        gaps = f"{len(s['gaps'])} gaps > {summary['gap_threshold_s'] * 1e3:.0f} ms"
        if s["gaps"]:
            gaps += f" (longest {max(g['duration_s'] for g in s['gaps']) * 1e3:.0f} ms)"
        extra = ""
        if "seq_missing" in s:
            extra = f", {s['seq_missing']} seq missing, {s['undecodable']} undecodable"
        lines.append(f"  {label:<36} {s['count']:8d} {rate}  {gaps}{extra}")
    for group, by_name in summary["force"].items():
        for name, f in by_name.items():
            if f["samples"]:
                axes = ", ".join(f"{a} {v:.3f}" for a, v in zip("xyz", f["max_abs_n"]))
                lines.append(f"  {group} {name}: max |f| {f['max_norm_n']:.3f} N, max |f_axis| {axes} N, "
                             f"mean |f| {f['mean_norm_n']:.3f} N")
    for e in summary["events"][:20]:
        lines.append(f"  event at {e['t_s']:.3f} s: {e['name']} {e['data'] if e['data'] is not None else ''}".rstrip())
    if len(summary["events"]) > 20:
        lines.append(f"  … and {len(summary['events']) - 20} more events")
    return "\n".join(lines)


def plot_session(session: Session, png_path: str | Path, gap_s: float = GAP_S) -> None:
    """Rendered and measured force per axis, and the message rate of every stream, over time;
    gaps longer than ``gap_s`` shaded red, dropped-record markers as red lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    start, end = _start_s(session), _end_s(session)
    forces = force_series(session)
    fig, axes = plt.subplots(4, 1, figsize=(11, 10), sharex=True, constrained_layout=True)
    styles = {"rendered": "-", "measured": "--"}
    for group, by_name in forces.items():
        for name, s in by_name.items():
            for j, ax in enumerate(axes[:3]):
                ax.plot(s.t_s - start, s.values[:, j], styles[group], lw=0.8, label=f"{group} {name}")
    for j, ax in enumerate(axes[:3]):
        ax.set_ylabel(f"f{'xyz'[j]} [N]")
        ax.grid(alpha=0.3)
    if any(forces.values()):
        axes[0].legend(loc="upper right", fontsize=7)
    else:
        axes[0].text(0.5, 0.5, "no force recorded", transform=axes[0].transAxes, ha="center")
    rate_ax = axes[3]
    edges = np.arange(0.0, max(end - start, RATE_BIN_S) + RATE_BIN_S, RATE_BIN_S)
    for kind, by_name in session.streams.items():
        if kind == "event":
            continue
        for name, s in by_name.items():
            counts, _ = np.histogram(s.t_s - start, bins=edges)
            rate_ax.step(edges[:-1], counts / RATE_BIN_S, where="post", lw=0.8, label=f"{kind} {name}")
    rate_ax.set_ylabel("records / s")
    rate_ax.set_xlabel("time since the first record [s]")
    rate_ax.grid(alpha=0.3)
    if rate_ax.lines:
        rate_ax.legend(loc="upper right", fontsize=7)
    for kind, by_name in session.streams.items():
        if kind == "event":
            continue
        for s in by_name.values():
            for g in _gaps(s.t_s, start, gap_s):
                for ax in axes:
                    ax.axvspan(g["t_s"], g["t_s"] + g["duration_s"], color="red", alpha=0.12, lw=0)
    for t, _ in session.dropped:
        for ax in axes:
            ax.axvline(t - start, color="red", lw=0.8)
    state = "" if session.footer is not None else " — no footer (crashed)"
    fig.suptitle(f"{session.role} {session.arm}: {Path(session.path).name}{state}")
    Path(png_path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png_path, dpi=100)
    plt.close(fig)


def to_rerun(session: Session, rrd_path: str | Path) -> None:
    """Every force and rate as rerun scalar series on a ``t`` timeline (seconds since the first
    record), and events as text logs. Needs ``pip install -e '.[viz]'``."""
    import rerun as rr

    start = _start_s(session)
    rec = rr.RecordingStream(f"nima-replay-{session.role}-{session.arm}")
    Path(rrd_path).parent.mkdir(parents=True, exist_ok=True)
    rec.save(str(rrd_path))
    for group, by_name in force_series(session).items():
        for name, s in by_name.items():
            label = name.replace(" ", "_").replace("/", "_")
            for j, axis in enumerate("xyz"):
                rec.send_columns(_entity("force", group, label, axis), indexes=[rr.TimeColumn("t", duration=s.t_s - start)],
                                columns=rr.Scalars.columns(scalars=s.values[:, j]))
    for kind, by_name in session.streams.items():
        if kind in VECTOR_KINDS or kind == "event":
            continue
        for name, s in by_name.items():
            if len(s.t_s) < 2:
                continue
            edges = np.arange(0.0, s.t_s[-1] - start + RATE_BIN_S, RATE_BIN_S)
            counts, _ = np.histogram(s.t_s - start, bins=edges)
            rec.send_columns(_entity("rates", kind, name), indexes=[rr.TimeColumn("t", duration=edges[:-1])],
                            columns=rr.Scalars.columns(scalars=counts / RATE_BIN_S))
    for name, s in session.events.items():
        for t, d in zip(s.t_s, s.data):
            rec.set_time("t", duration=float(t - start))
            rec.log(_entity("events", name), rr.TextLog(f"{name} {d if d is not None else ''}".strip()))
    rec.flush()
    rec.disconnect()


def add_replay_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="a session recording written by the follower or the leader")
    parser.add_argument("--plot", metavar="PNG", help="write forces and message rates over time to this PNG")
    parser.add_argument("--rrd", metavar="OUT.rrd", help="write forces and rates to a rerun file (needs '.[viz]')")
    parser.add_argument("--json", metavar="OUT", help="write the summary as JSON")
    parser.add_argument("--gap-ms", type=float, default=GAP_S * 1e3,
                        help=f"report silences longer than this in any stream (default {GAP_S * 1e3:.0f})")


def run_replay(args: argparse.Namespace) -> int:
    """Print the summary and write the files asked for; a bad file is one line on stderr and 2."""
    from shared.files import write_json

    if args.rrd:
        try:
            import rerun  # noqa: F401 - checked before anything is written, not after --json and --plot
        except ImportError:
            print("nima replay: error: --rrd needs rerun-sdk: pip install -e '.[viz]'", file=sys.stderr)
            return EXIT_BAD_INPUT
    try:
        session = read_session(args.file)
    except (ValueError, OSError) as exc:
        print(f"nima replay: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    gap_s = getattr(args, "gap_ms", GAP_S * 1e3) / 1e3
    summary = replay_summary(session, gap_s)
    print(format_summary(summary))
    try:
        if args.json:
            write_json(args.json, summary)
        if args.plot:
            plot_session(session, args.plot, gap_s)
        if args.rrd:
            to_rerun(session, args.rrd)
    except OSError as exc:
        print(f"nima replay: error: cannot write output: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return 0
