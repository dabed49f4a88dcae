"""``nima tfe-data``: a follower's session recording as a training set for ``nima train-tfe --data``.

A follower started with ``session_record`` and ``record_sensor`` (``--set record_sensor=true``)
keeps every sensor sample: the raw reading, the orientation, the tip's velocity and position,
and the reference tip force where the rig has one (``follower.service.SENSOR_SERIES``,
``REFERENCE_SERIES``). This writes them in the layout ``follower.tfe.dataset.load_csv`` reads,
one row per sensor sample, so that the temporal TFE's history can be made from them. A
recording without a reference force, with records missing (the history would have holes) or
with series of different lengths is refused, in one line.
"""

from __future__ import annotations

import sys

import numpy as np


def session_dataset(path: str):
    """(the ``TFEDataset`` of a session's sensor samples, their rate [Hz]); ValueError saying
    what is missing."""
    from follower.service import REFERENCE_SERIES, SENSOR_SERIES
    from follower.tfe.dataset import TFEDataset, TFEStream
    from shared.geometry import continuous_quaternions
    from shared.recording import read_session

    try:
        session = read_session(path)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read the recording: {exc}") from None
    if session.role != "follower":
        raise ValueError(f"{path}: a {session.role or 'unknown'} recording; the sensor samples are the follower's")
    measured = session.measured
    missing = [name for name in SENSOR_SERIES if name not in measured]
    if missing:
        raise ValueError(f"{path}: no {', '.join(missing)}: record the follower with --set record_sensor=true")
    if REFERENCE_SERIES not in measured:
        raise ValueError(f"{path}: no reference tip force ({REFERENCE_SERIES}): a real rig needs a reference sensor at "
                         "the tip read beside it; the simulated rig records its own")
    if session.dropped:
        raise ValueError(f"{path}: {sum(n for _, n in session.dropped)} records were dropped while recording: "
                         "the samples have gaps the TFE's history cannot span")
    series = {name: measured[name].values for name in (*SENSOR_SERIES, REFERENCE_SERIES)}
    lengths = {len(v) for v in series.values()}
    if len(lengths) != 1:
        raise ValueError(f"{path}: the sensor series differ in length ({', '.join(f'{k} {len(v)}' for k, v in series.items())})")
    n = lengths.pop()
    if n == 0:
        raise ValueError(f"{path}: no sensor samples")
    widths = {"raw_force_n": 3, "quat_wxyz": 4, "tip_vel_m_s": 3, "tip_pos_m": 3, REFERENCE_SERIES: 3}
    for name, values in series.items():
        if values.shape != (n, widths[name]) or not np.all(np.isfinite(values)):
            raise ValueError(f"{path}: {name} is not {n} finite rows of {widths[name]}")
    rate_hz = (session.header.get("config") or {}).get("sensor_rate_hz")
    if not isinstance(rate_hz, (int, float)) or not rate_hz > 0:
        raise ValueError(f"{path}: the recording does not name its sensor rate (sensor_rate_hz)")
    raw, vel, pos = series["raw_force_n"], series["tip_vel_m_s"], series["tip_pos_m"]
    quat = continuous_quaternions(series["quat_wxyz"])
    stream = TFEStream(float(rate_hz), raw, quat, vel, pos)
    return TFEDataset(np.hstack([raw, quat]), series[REFERENCE_SERIES], vel, stream, np.arange(n)), float(rate_hz)


def run_tfe_data(session_path: str, out_csv: str) -> int:
    from follower.tfe.dataset import save_csv

    try:
        data, rate_hz = session_dataset(session_path)
    except ValueError as exc:
        print(f"nima tfe-data: error: {exc}", file=sys.stderr)
        return 2
    try:
        save_csv(out_csv, data)
    except OSError as exc:
        print(f"nima tfe-data: error: cannot write {out_csv}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    print(f"wrote {out_csv}: {len(data)} sensor samples at {rate_hz:g} Hz "
          f"({len(data) / rate_hz:.1f} s); train with: nima train-tfe --data {out_csv} --rate-hz {rate_hz:g} --out MODEL.npz")
    return 0
