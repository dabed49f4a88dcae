"""Reading and writing the CSV recordings of ``nima identify``, with errors that name the row.

Input layout: a header row with at least ``t_s,x_m,y_m,z_m,fx_n,fy_n,fz_n`` (motion command in
metres and tool-tip force in newtons, one row per sample, time strictly increasing). Optional:
``held`` (0/1, the handle is held) and ``phase`` (a free-text label per sample, used to break
the summary down). Other columns are ignored.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.files import write_all_atomically, write_atomically  # noqa: F401  (part of this module's API)

REQUIRED = ("t_s", "x_m", "y_m", "z_m", "fx_n", "fy_n", "fz_n")
OUTPUT_COLUMNS = ("t_s", "fx_n", "fy_n", "fz_n", "order_x", "order_y", "order_z")


class RecordingError(ValueError):
    """Bad input: the message names the file, row or column."""


@dataclass(frozen=True)
class CsvRecording:
    t_s: np.ndarray
    pos_m: np.ndarray
    force_n: np.ndarray
    held: np.ndarray | None
    phase: np.ndarray | None


def read_recording(path: str | Path) -> CsvRecording:
    path = Path(path)
    try:
        handle = open(path, newline="", encoding="utf-8-sig")  # -sig: a spreadsheet's BOM is not part of the first name
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read: {exc.strerror or exc}") from None
    with handle:
        reader = csv.reader(handle)
        try:
            header = next(reader)
        except StopIteration:
            raise RecordingError(f"{path}: empty file (no header row)") from None
        except (csv.Error, UnicodeDecodeError) as exc:
            raise RecordingError(f"{path}: not a CSV file: {exc}") from None
        header = [h.strip() for h in header]
        missing = [c for c in REQUIRED if c not in header]
        if missing:
            raise RecordingError(f"{path}: missing column(s) {', '.join(missing)} (header: {','.join(header)})")
        col = {name: header.index(name) for name in header}
        numeric = list(REQUIRED) + (["held"] if "held" in col else [])
        values: list[list[float]] = []
        phases: list[str] = []
        try:
            for row in reader:
                line = reader.line_num
                if not row or all(not cell.strip() for cell in row):
                    continue
                if len(row) < len(header):
                    raise RecordingError(f"{path}: row {line}: {len(row)} fields, header has {len(header)}")
                parsed = []
                for name in numeric:
                    cell = row[col[name]].strip()
                    try:
                        value = float(cell)
                    except ValueError:
                        raise RecordingError(f"{path}: row {line}, column {name}: not a number: {cell!r}") from None
                    if not math.isfinite(value):
                        raise RecordingError(f"{path}: row {line}, column {name}: not finite: {cell!r}")
                    if name == "held" and value not in (0.0, 1.0):
                        raise RecordingError(f"{path}: row {line}, column held: must be 0 or 1, got {cell!r}")
                    parsed.append(value)
                if values and parsed[0] <= values[-1][0]:
                    raise RecordingError(f"{path}: row {line}, column t_s: time not increasing ({parsed[0]} after {values[-1][0]})")
                values.append(parsed)
                if "phase" in col:
                    phases.append(row[col["phase"]].strip())
        except (csv.Error, UnicodeDecodeError) as exc:
            raise RecordingError(f"{path}: not a CSV file: {exc}") from None
    if not values:
        raise RecordingError(f"{path}: no data rows after the header")
    data = np.array(values, dtype=float)
    return CsvRecording(
        t_s=data[:, 0],
        pos_m=data[:, 1:4],
        force_n=data[:, 4:7],
        held=data[:, 7].astype(bool) if "held" in col else None,
        phase=np.array(phases) if "phase" in col else None,
    )


def rendered_writer(t_s: np.ndarray, force_n: np.ndarray, orders: np.ndarray):
    """The writer of the output of ``nima identify``, for ``write_atomically``."""
    def write(handle) -> None:
        w = csv.writer(handle)
        w.writerow(OUTPUT_COLUMNS)
        for t, f, o in zip(t_s, force_n, orders):
            w.writerow([repr(float(t)), *(f"{x:.6g}" for x in f), *(int(n) for n in o)])

    return write


def write_rendered(path: str | Path, t_s: np.ndarray, force_n: np.ndarray, orders: np.ndarray) -> None:
    write_atomically(path, rendered_writer(t_s, force_n, orders))


def write_recording(path: str | Path, t_s, pos_m, force_n, held=None, phase=None, extra: dict[str, np.ndarray] | None = None) -> None:
    """The input layout of ``nima identify``, plus optional columns."""
    extra = extra or {}

    def write(handle) -> None:
        w = csv.writer(handle)
        header = list(REQUIRED) + (["held"] if held is not None else []) + (["phase"] if phase is not None else []) + list(extra)
        w.writerow(header)
        for i in range(len(t_s)):
            row = [repr(float(t_s[i])), *(f"{x:.9g}" for x in pos_m[i]), *(f"{x:.6g}" for x in force_n[i])]
            if held is not None:
                row.append(int(held[i]))
            if phase is not None:
                row.append(phase[i])
            row.extend(f"{extra[k][i]:.6g}" for k in extra)
            w.writerow(row)

    write_atomically(path, write)
