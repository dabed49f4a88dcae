"""nima monitor logs a running arm to a real .rrd file, read back here."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from nima_app.services_demo import free_port

rerun_chunk = pytest.importorskip("rerun.chunk")


def _spawn(*args: str, env=None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "nima_app.cli", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)


def test_monitor_writes_the_arms_series_to_an_rrd(tmp_path) -> None:
    env = {**os.environ, "HOME": str(tmp_path)}  # rerun writes analytics settings under HOME
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    rrd = tmp_path / "arm.rrd"
    follower = _spawn("follower", "--listen", endpoint, "--duration-s", "10", "--method", "nima")
    monitor = _spawn("monitor", "--connect", endpoint, "--rrd", str(rrd), "--duration-s", "6", env=env)
    leader = _spawn("leader", "--connect", endpoint, "--duration-s", "4.5")
    try:
        assert monitor.wait(timeout=60) == 0, monitor.stderr.read()
        assert leader.wait(timeout=60) == 0, leader.stderr.read()
    finally:
        for proc in (follower, leader, monitor):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    rows: dict[str, int] = {}
    values: dict[str, list] = {}
    for chunk in rerun_chunk.RrdReader(str(rrd)).store().stream():
        path = chunk.entity_path
        rows[path] = rows.get(path, 0) + chunk.num_rows
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if name.endswith("scalars"):
                values.setdefault(path, []).extend(x for row in batch.column(name).to_pylist() if row for x in row)
    for entity in ("/force/predicted", "/model/order/z", "/rates/motion", "/scene/tip", "/scene/shaft", "/scene/force"):
        assert rows.get(entity, 0) > 20, f"{entity}: {rows.get(entity, 0)} rows; have {sorted(rows)}"
    for entity in ("/health/leader/loop_hz", "/health/follower/loop_hz", "/health/follower/impedance_hz"):
        assert rows.get(entity, 0) >= 3, f"{entity}: {rows.get(entity, 0)} rows"
    orders = np.array(values["/model/order/z"])
    assert np.all((orders >= 1) & (orders <= 5))
    assert np.max(values["/rates/motion"]) > 500  # the leader's 1 kHz stream, counted per second
    assert np.all(np.isfinite(values["/force/predicted"]))
    assert 200 < np.max(values["/health/leader/loop_hz"]) < 1100  # the leader reports its ~1 kHz loop (a content check)
    assert 20 < np.max(values["/health/follower/impedance_hz"]) < 200  # and the follower its ~100 Hz models
