"""Mistakes on the ``nima`` command line, as a user makes them: the real command in a subprocess.

A bad endpoint, zenoh key or configuration file, a listen address already taken, and an output
path that cannot be written each give one line on stderr naming the flag and what is wrong,
exit code 2, and leave no file behind; zenoh's Rust debug text and internal temporary names
never reach the user. An output path is refused before any work, so a long run cannot fail at
its end. ``nima devices`` exits 1 when a device it was asked to probe does not answer.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

import numpy as np
import pytest

from nima_app.services_demo import free_port
from tests.nimaproc import run_nima

INTERNALS = ("Err(", ".rs:", "Traceback", "Message {", "Location", ".tmp")


def one_line_error(proc, command: str, *must_contain: str, code: int = 2) -> str:
    err = proc.stderr.strip()
    assert proc.returncode == code, f"exit {proc.returncode}: {proc.stderr}"
    assert len(err.splitlines()) == 1, f"not one line: {proc.stderr!r}"
    assert err.startswith(f"nima {command}: error: "), err
    for text in must_contain:
        assert text in err, f"{text!r} not in {err!r}"
    for text in INTERNALS:
        assert text not in err, f"{text!r} in {err!r}"
    return err


# --------------------------------------------------------------------------- zenoh flags


@pytest.fixture()
def config_files(tmp_path: Path) -> Path:
    (tmp_path / "unknown-key.json5").write_text('{ mode: "peer", bogus_key: 1 }\n')
    (tmp_path / "syntax.json5").write_text("{ mode: \n")
    (tmp_path / "folder.json5").mkdir()
    return tmp_path


ZENOH_CASES = {
    "connect garbage": (("leader", "--connect", "garbage"),
                        ("--connect garbage: not an endpoint (expected PROTOCOL/ADDRESS, e.g. tcp/10.0.0.2:7447)",)),
    "listen garbage": (("follower", "--listen", "garbage"), ("--listen garbage: not an endpoint",)),
    "port not a number": (("follower", "--connect", "tcp/127.0.0.1:notaport"),
                          ("--connect tcp/127.0.0.1:notaport: port 'notaport' is not a number",)),
    "port too large": (("follower", "--listen", "tcp/127.0.0.1:99999"), ("--listen tcp/127.0.0.1:99999: port",)),
    "unknown protocol": (("follower", "--connect", "foo/10.0.0.2:7447"), ("--connect foo/10.0.0.2:7447: unknown protocol foo",)),
    "unknown cfg key": (("leader", "--cfg", "transport/nonexist:3"),
                        ("--cfg transport/nonexist: no such zenoh configuration key",)),
    "bad cfg value": (("follower", "--cfg", "transport/unicast/max_links:{{"),
                      ("--cfg transport/unicast/max_links: bad value {{",)),
    "bad cfg mode": (("follower", "--cfg", 'mode:"bogus"'), ("--cfg mode: bad value", "bogus")),
    "cfg endpoint": (("follower", "--cfg", 'connect/endpoints:["garbage"]'),
                     ("--cfg connect/endpoints:", "garbage is not an endpoint")),
    "config missing": (("follower", "--config", "{dir}/none.json5"), ("--config {dir}/none.json5: cannot read",)),
    "config folder": (("follower", "--config", "{dir}/folder.json5"), ("--config {dir}/folder.json5: cannot read",)),
    "config unknown key": (("follower", "--config", "{dir}/unknown-key.json5"),
                           ("--config {dir}/unknown-key.json5: not a zenoh configuration: unknown key `bogus_key`",)),
    "config syntax": (("follower", "--config", "{dir}/syntax.json5"), ("--config {dir}/syntax.json5: not a zenoh configuration",)),
    "client without peer": (("follower", "--mode", "client"), ("--mode client needs --connect",)),
    "client, peer absent": (("follower", "--mode", "client", "--connect", "tcp/127.0.0.1:{port}"),
                            ("--connect tcp/127.0.0.1:{port}: nothing answered",)),
}


@pytest.mark.parametrize("case", list(ZENOH_CASES))
def test_a_bad_zenoh_flag_is_one_plain_line(config_files: Path, case: str) -> None:
    args, must_contain = ZENOH_CASES[case]
    port = free_port()
    fill = {"dir": config_files, "port": port}
    proc = run_nima(*(a.format(**fill) for a in args), "--duration-s", "1")
    one_line_error(proc, args[0], *(m.format(**fill) for m in must_contain))


@pytest.mark.parametrize("role", ["follower", "leader"])
@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:{port}", "ws/127.0.0.1:{port}"])
def test_a_listen_port_in_use_is_named(role: str, endpoint: str) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        endpoint = endpoint.format(port=taken.getsockname()[1])
        proc = run_nima(role, "--listen", "tcp/127.0.0.1:0", "--listen", endpoint, "--duration-s", "1")
    one_line_error(proc, role, f"--listen {endpoint}: address already in use")


def test_a_listen_address_of_another_machine_is_named() -> None:
    proc = run_nima("follower", "--listen", "tcp/192.0.2.1:7447", "--duration-s", "1")
    one_line_error(proc, "follower", "--listen tcp/192.0.2.1:7447: not an address of this machine")


def test_connecting_to_an_absent_peer_is_no_error() -> None:
    # A peer waits for the other side (a container started later, a host booting): not a mistake.
    proc = run_nima("follower", "--connect", "tcp/nonexistent-host.invalid:1", "--duration-s", "1")
    assert proc.returncode == 0, proc.stderr


# --------------------------------------------------------------------------- output paths


@pytest.fixture()
def recording(tmp_path: Path) -> Path:
    path = tmp_path / "in.csv"
    t = np.arange(400) / 1000.0
    rows = [f"{x:.4f},{0.001 * np.sin(20 * x):.6f},0,0,{np.sin(20 * x):.4f},0,0" for x in t]
    path.write_text("t_s,x_m,y_m,z_m,fx_n,fy_n,fz_n\n" + "\n".join(rows) + "\n")
    return path


def test_identify_with_a_folder_for_json_writes_no_csv(tmp_path: Path, recording: Path) -> None:
    folder = tmp_path / "summary"
    folder.mkdir()
    before = set(os.listdir(tmp_path))
    proc = run_nima("identify", str(recording), "-o", str(tmp_path / "out.csv"), "--json", str(folder))
    one_line_error(proc, "identify", f"--json {folder}: cannot write: is a directory")
    assert set(os.listdir(tmp_path)) == before and not os.listdir(folder)


def test_identify_with_a_folder_for_output_names_it(tmp_path: Path, recording: Path) -> None:
    folder = tmp_path / "rendered"
    folder.mkdir()
    before = set(os.listdir(tmp_path))
    proc = run_nima("identify", str(recording), "-o", str(folder))
    one_line_error(proc, "identify", f"-o {folder}: cannot write: is a directory")
    assert set(os.listdir(tmp_path)) == before and not os.listdir(folder)


def test_identify_with_one_file_for_both_outputs_is_refused(tmp_path: Path, recording: Path) -> None:
    out = tmp_path / "out.csv"
    proc = run_nima("identify", str(recording), "-o", str(out), "--json", str(out))
    one_line_error(proc, "identify", f"--json {out}: the same file as -o {out}")
    assert not out.exists()


# Each command with an output it cannot write: a folder where a file goes, a file where a folder
# goes. The inputs after the bad output are missing or slow on purpose: the output is refused
# first, before any input is read or any work is done.
OUTPUT_CASES = {
    "synth": (("synth", "{d}"), "{d}: cannot write: is a directory"),
    "eval --json": (("eval", "--json", "{d}", "--extractor", "tfe", "--tfe-model", "{x}/none.npz"), "--json {d}: cannot write"),
    "eval --plots": (("eval", "--plots", "{f}", "--extractor", "tfe", "--tfe-model", "{x}/none.npz"),
                     "--plots {f}: cannot write: is not a folder"),
    "compare": (("compare", "--out", "{f}"), "--out {f}: cannot write: is not a folder"),
    "calibrate": (("calibrate", "gravity", "--out", "{d}"), "--out {d}: cannot write: is a directory"),
    "train-tfe --out": (("train-tfe", "--out", "{d}", "--data", "{x}/none.csv"), "--out {d}: cannot write"),
    "train-tfe --json": (("train-tfe", "--out", "{x}/m.npz", "--json", "{f}/r.json", "--data", "{x}/none.csv"),
                         "--json {f}/r.json: cannot write: {f} is not a folder"),
    "monitor --stats": (("monitor", "--stats", "{d}", "--rrd", "{x}/m.rrd", "--duration-s", "1"), "--stats {d}: cannot write"),
    "monitor --rrd": (("monitor", "--rrd", "{x}/no/m.rrd", "--duration-s", "1"),
                      "--rrd {x}/no/m.rrd: cannot write: folder {x}/no does not exist"),
    "replay": (("replay", "{x}/none.rec", "--json", "{d}"), "--json {d}: cannot write: is a directory"),
    "devices": (("devices", "--json", "{d}"), "--json {d}: cannot write: is a directory"),
    "demo": (("demo", "--out", "{f}"), "--out {f}: cannot write: is not a folder"),
    "follower --stats": (("follower", "--stats", "{d}", "--duration-s", "1"), "--stats {d}: cannot write: is a directory"),
    "follower session_record": (("follower", "--set", "session_record='{d}'", "--duration-s", "1"),
                                "session_record {d}: cannot write: is a directory"),
    "leader --record": (("leader", "--record", "{d}", "--wait-follower-s", "1", "--duration-s", "1"),
                        "--record {d}: cannot write: is a directory"),
}


@pytest.mark.parametrize("case", list(OUTPUT_CASES))
def test_an_unwritable_output_is_refused_before_any_work(tmp_path: Path, case: str) -> None:
    args, message = OUTPUT_CASES[case]
    d, f = tmp_path / "a folder", tmp_path / "a file"
    d.mkdir()
    f.write_text("kept\n")
    before = set(os.listdir(tmp_path))
    fill = {"d": d, "f": f, "x": tmp_path}
    proc = run_nima(*(a.format(**fill) for a in args), timeout=120)
    one_line_error(proc, args[0], message.format(**fill))
    assert set(os.listdir(tmp_path)) == before and not os.listdir(d) and f.read_text() == "kept\n"


# --------------------------------------------------------------------------- delay flags

# Every command takes the round trip; a flag of the old convention, whose value would now mean
# something else, stops the command and says what to pass instead.
RETIRED_DELAY_CASES = {
    "identify --delay-s": (("identify", "{x}/in.csv", "-o", "{x}/out.csv", "--delay-s", "0.15"),
                           "--delay-s was one-way; use --round-trip-s 0.3 for a one-way 0.15 s"),
    "compare --delay-s": (("compare", "--out", "{x}/cmp", "--delay-s=0.05"),
                          "--delay-s was one-way; use --round-trip-s 0.1 for a one-way 0.05 s"),
    "demo --delay-s": (("demo", "--out", "{x}/demo", "--delay-s", "0.1"),
                       "--delay-s was one-way; use --round-trip-s 0.2 for a one-way 0.1 s"),
    "demo --delay-s, no value": (("demo", "--out", "{x}/demo", "--delay-s"),
                                 "--delay-s was one-way; use --round-trip-s with twice the one-way delay [s]"),
    "eval --delays": (("eval", "--json", "{x}/e.json", "--delays", "0,0.3"),
                      "--delays is now --round-trips-s (round trips, as before): use --round-trips-s 0,0.3"),
    "eval --round-trip-s": (("eval", "--round-trip-s", "0.3"), "nima eval takes a list of round trips: use --round-trips-s 0.3"),
    "relay --delay-ms": (("relay", "--listen", "127.0.0.1:0", "--target", "127.0.0.1:1", "--delay-ms", "150"),
                         "--delay-ms was one-way, in each direction; use --round-trip-ms 300 for 150 ms each way"),
}


@pytest.mark.parametrize("case", list(RETIRED_DELAY_CASES))
def test_a_retired_delay_flag_names_the_round_trip_flag(tmp_path: Path, case: str) -> None:
    args, message = RETIRED_DELAY_CASES[case]
    proc = run_nima(*(a.format(x=tmp_path) for a in args))
    one_line_error(proc, args[0], message)
    assert proc.stdout == "" and not os.listdir(tmp_path)


# --------------------------------------------------------------------------- nima devices


def test_devices_exits_1_when_a_device_asked_for_is_absent(tmp_path: Path) -> None:
    out = tmp_path / "devices.json"
    proc = run_nima("devices", "--bota-port", "/dev/nonexistent", "--json", str(out))
    one_line_error(proc, "devices", "--bota-port /dev/nonexistent", code=1)
    assert "bota-serial" in proc.stdout and out.exists()  # the table and its JSON are the report
    proc = run_nima("devices")
    assert proc.returncode == 0, proc.stderr  # nothing asked for: absent hardware is no error
    assert "Exit code 0, or 1 when a device named by --bota-port" in " ".join(run_nima("devices", "--help").stdout.split())


def test_every_install_hint_has_the_readme_form() -> None:
    root = Path(__file__).resolve().parent.parent
    sources = [p for d in ("nima_app", "shared", "follower", "leader") for p in (root / d).rglob("*.py")]
    hints = [line for p in sources for line in p.read_text().splitlines() if "pip install" in line]
    assert hints
    for line in hints:
        if ".whl" in line:  # Kinova's API is a wheel from Kinova's own server, not a project extra
            continue
        assert "pip install -e ." in line or "pip install -e '.[" in line, line


@pytest.mark.parametrize("widths, message", [("5,5", "must be distinct numbers > 0"), ("0,10", "must be > 0, got '0'"),
                                             ("5,x", "not a number: 'x'")])
def test_bad_play_widths_are_refused_before_training(tmp_path: Path, widths: str, message: str) -> None:
    proc = run_nima("train-tfe", "--out", str(tmp_path / "m.npz"), "--play-widths-um", widths, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert f"nima train-tfe: error: argument --play-widths-um: {message}" in proc.stderr
    assert not os.listdir(tmp_path)
