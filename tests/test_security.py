"""Mutual TLS keeps peers without a CA-issued certificate off the follower, with real processes.

The certificates come from ``deploy/make-certs.sh``; the attackers' from openssl here. Every
attack is run by the same code that, given a CA-issued certificate, does reach the follower,
so a test that passes because nothing could have got through at all fails instead.
"""

from __future__ import annotations

import json
import signal
import os
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest
import zenoh
from nimaproc import run_nima, spawn, wait_listening
from pki import MAKE_CERTS, attacker_options, holder, make_pki, tls_flags
from wire_tools import forged_force, forged_model, forged_motion

from nima_app.services_demo import free_port
from shared import keys, protocol
from shared.recording import read_session
from shared.acl import access_control
from shared.transport import ZenohOptions, open_session, zenoh_config


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> dict[str, Path]:
    # monitor2: a second watcher; its certificate names localhost, so that only the access
    # rules and the lack of gossip, not the name check, stand between it and a leader.
    return make_pki(tmp_path_factory.mktemp("pki"), "monitor", "monitor2", sans=("monitor2=localhost",))


def _follower(pki: dict, port: int, duration_s: float, stats: Path) -> subprocess.Popen:
    proc = spawn("follower", "--listen", f"tls/localhost:{port}", *tls_flags(pki, "follower"), "--duration-s", str(duration_s),
                 "--stats", str(stats))
    wait_listening(proc, port)
    return proc


def _interrupt(proc: subprocess.Popen, timeout_s: float = 30) -> None:
    """End a service whose part is done as its duration would (SIGINT: --stats written)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    _finish(proc, timeout_s)


def _finish(proc: subprocess.Popen, timeout_s: float = 30) -> None:
    try:
        assert proc.wait(timeout=timeout_s) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _motion(seq: int, t_s: float) -> bytes:
    """A well-formed command that would move the tool 2 cm along x, handle held, clutch released."""
    return protocol.encode(protocol.MotionMsg(seq=seq, stamp_ns=time.time_ns(), pos_m=(min(0.02, 0.01 * t_s), 0.0, 0.0),
                                              vel_m_s=(0.01, 0.0, 0.0), quat_wxyz=(1.0, 0.0, 0.0, 0.0), grip=0.0,
                                              clutch=False, held=True))


def _attack(options: ZenohOptions, seconds: float = 2.5) -> dict:
    """Publish valid motion on the left arm for ``seconds`` while listening to every key and
    asking for every liveliness token under nima/."""
    heard: dict[str, int] = {}
    lock = threading.Lock()

    def on_sample(sample) -> None:
        with lock:
            key = str(sample.key_expr)
            heard[key] = heard.get(key, 0) + 1

    sent = 0
    with open_session(options) as session:
        # Everything under nima/: force and impedance, and status too.
        subscriber = session.declare_subscriber(f"{keys.PREFIX}/**", on_sample)
        # Remote only: the attacker's own subscribers must not count its own motion as heard.
        publisher = session.declare_publisher(keys.motion("left"), express=True, allowed_destination=zenoh.Locality.REMOTE)
        time.sleep(1.0)  # a legitimate peer's routes form within this
        start = time.monotonic()
        while (t := time.monotonic() - start) < seconds:
            publisher.put(_motion(sent, t))
            sent += 1
            time.sleep(0.002)
        tokens = [str(reply.ok.key_expr) for reply in session.liveliness().get(f"{keys.PREFIX}/**", timeout=1.0) if reply.ok]
        subscriber.undeclare()
    return {"sent": sent, "heard": heard, "tokens": tokens}


def test_a_leader_with_a_ca_issued_certificate_drives_the_follower(pki, tmp_path) -> None:
    port = free_port()
    follower = _follower(pki, port, 9.0, tmp_path / "f.json")
    leader = spawn("leader", "--connect", f"tls/localhost:{port}", *tls_flags(pki, "leader"), "--duration-s", "3",
                   "--wait-follower-s", "8", "--stats", str(tmp_path / "l.json"))
    _finish(leader)
    _interrupt(follower)
    f_stats = json.loads((tmp_path / "f.json").read_text())
    l_stats = json.loads((tmp_path / "l.json").read_text())
    sent = l_stats["sent"]["nima/left/motion"][0]
    assert sent > 300 and f_stats["motion_received"] >= 0.99 * sent and f_stats["motion_invalid"] == 0
    assert l_stats["received"][keys.impedance("left")][0] > 40 and l_stats["invalid"] == 0  # 2 s of 50 ms keep-alives


def test_peers_without_a_ca_issued_certificate_reach_nothing(pki, tmp_path) -> None:
    port = free_port()
    rogue = (pki["rogue_ca"], pki["rogue_cert"], pki["rogue_key"])
    attacks = {
        "plain tcp, no TLS": attacker_options(f"tcp/127.0.0.1:{port}"),
        "rogue CA and leaf": attacker_options(f"tls/localhost:{port}", *rogue),
        # ca.crt is public: an attacker may trust the right CA and still hold no leaf it issued.
        "rogue leaf, real CA trusted": attacker_options(f"tls/localhost:{port}", pki["dir"] / "ca.crt", *rogue[1:]),
    }
    follower = _follower(pki, port, 1.0 + 3.6 * len(attacks), tmp_path / "attacked.json")
    results = {name: _attack(options) for name, options in attacks.items()}
    _interrupt(follower)
    attacked = json.loads((tmp_path / "attacked.json").read_text())
    for name, result in results.items():
        print(f"{name}: sent {result['sent']} motion, heard {result['heard']}, liveliness {result['tokens']}")
        assert result["sent"] > 0, name
        assert result["heard"] == {} and result["tokens"] == [], name
    assert attacked["sent"][keys.impedance("left")][0] > 0  # the follower was publishing all along (a 50 ms keep-alive)
    assert attacked["motion_received"] == 0

    # The control: the same attack with the leader's certificate gets through both ways.
    port = free_port()
    follower = _follower(pki, port, 5.0, tmp_path / "control.json")
    d = pki["dir"]
    control = _attack(attacker_options(f"tls/localhost:{port}", d / "ca.crt", d / "leader.crt", d / "leader.key"))
    _interrupt(follower)
    reached = json.loads((tmp_path / "control.json").read_text())
    print(f"leader's certificate: sent {control['sent']} motion, heard {control['heard']}, liveliness {control['tokens']}")
    assert control["heard"].get(keys.impedance("left"), 0) > 0
    assert keys.alive("left", "follower") in control["tokens"]
    assert reached["motion_received"] > 0.9 * control["sent"] and reached["motion_invalid"] == 0


def test_a_watcher_certificate_may_watch_but_not_command(pki, tmp_path) -> None:
    """TLS admits every certificate the CA issued; the follower's access control (shared/acl.py)
    takes motion only from the names it trusts (the leader's), while a monitor still hears the
    models and sees who is present."""
    port = free_port()
    follower = _follower(pki, port, 5.0, tmp_path / "watched.json")
    d = pki["dir"]
    watcher = _attack(attacker_options(f"tls/localhost:{port}", d / "ca.crt", d / "monitor.crt", d / "monitor.key"))
    _interrupt(follower)
    watched = json.loads((tmp_path / "watched.json").read_text())
    print(f"monitor's certificate: sent {watcher['sent']} motion, heard {watcher['heard']}, obeyed {watched['motion_received']}")
    assert watcher["sent"] > 0
    assert watcher["heard"].get(keys.impedance("left"), 0) > 0  # it hears the models
    assert keys.alive("left", "follower") in watcher["tokens"]
    assert watched["motion_received"] == 0


def _spoof_presence(pki: dict, tmp_path: Path, sender: str, role: str, times: int = 5) -> dict[str, int]:
    """A peer holding ``sender``'s certificate declares and withdraws ``role``'s liveliness token
    on a lone TLS follower ``times`` times; returns how often the follower recorded each event."""
    port = free_port()
    rec = tmp_path / f"f-{sender}.rec"
    follower = spawn("follower", "--listen", f"tls/localhost:{port}", *tls_flags(pki, "follower"), "--duration-s", "60",
                     "--session-record", str(rec))
    d = pki["dir"]
    try:
        wait_listening(follower, port)
        options = attacker_options(f"tls/localhost:{port}", d / "ca.crt", d / f"{sender}.crt", d / f"{sender}.key")
        with open_session(options) as peer:
            time.sleep(0.5)
            for _ in range(times):
                token = peer.liveliness().declare_token(keys.alive("left", role))
                time.sleep(0.3)
                token.undeclare()
                time.sleep(0.3)
        follower.send_signal(signal.SIGINT)
        assert follower.wait(timeout=30) == 0, follower.stderr.read()
    finally:
        if follower.poll() is None:
            follower.kill()
            follower.wait()
    events = read_session(rec).events
    return {name: len(series.t_s) for name, series in events.items()}


def test_only_a_leader_certificate_may_declare_the_leader_present(pki, tmp_path) -> None:
    """A leader's token coming back resets the follower's motion sequence filter (a restarted
    console counts from 0): a watcher that could declare one could reset it at will and then
    replay. The monitor's certificate tries, and the follower sees nothing; the leader's
    certificate, the control, is seen every time."""
    spoofed = _spoof_presence(pki, tmp_path, "monitor", "leader")
    genuine = _spoof_presence(pki, tmp_path, "leader", "leader")
    print(f"follower's presence events: from the monitor's certificate {spoofed}, from the leader's {genuine}")
    assert spoofed.get("leader_back", 0) == 0 and spoofed.get("leader_lost", 0) == 0
    assert genuine.get("leader_back", 0) == 5 and genuine.get("leader_lost", 0) == 5


def _feed_the_leader(pki: dict, tmp_path: Path, sender: str) -> dict:
    """A leader that also listens (on TLS) takes a direct link from a peer holding ``sender``'s
    certificate, which publishes forces on the leader's key; returns the leader's statistics."""
    port, leader_port = free_port(), free_port()
    follower = _follower(pki, port, 9.0, tmp_path / f"f-{sender}.json")
    leader = spawn("leader", "--connect", f"tls/localhost:{port}", "--listen", f"tls/localhost:{leader_port}", *tls_flags(pki, "leader"),
                   "--duration-s", "3", "--wait-follower-s", "8", "--stats", str(tmp_path / f"l-{sender}.json"))
    d = pki["dir"]
    try:
        assert leader.stdout.readline().startswith("nima leader: follower found"), leader.stderr.read()
        options = attacker_options(f"tls/localhost:{leader_port}", d / "ca.crt", d / f"{sender}.crt", d / f"{sender}.key")
        with open_session(options) as peer:
            publisher = peer.declare_publisher(keys.force("left"), allowed_destination=zenoh.Locality.REMOTE)
            time.sleep(0.5)
            for seq in range(500):
                publisher.put(forged_force(10**6 + seq))
                time.sleep(0.002)
        _finish(leader)
    finally:
        _interrupt(follower)
    return json.loads((tmp_path / f"l-{sender}.json").read_text())


def test_a_tls_leader_takes_forces_only_from_its_followers(pki, tmp_path) -> None:
    """A monitor's certificate pushing forces straight at the leader reaches nothing (a watcher
    cannot push on the surgeon's hand); the same code with the follower's certificate does."""
    watcher = _feed_the_leader(pki, tmp_path, "monitor")
    trusted = _feed_the_leader(pki, tmp_path, "follower")
    print(f"forces received by the leader: from the monitor's certificate {watcher['received'][keys.force('left')][0]}, "
          f"from the follower's {trusted['received'][keys.force('left')][0]}")
    assert watcher["received"][keys.force("left")][0] == 0  # NIMA's follower sends no forces itself
    assert watcher["received"][keys.impedance("left")][0] > 0  # while the real models flow
    assert 0 < trusted["received"][keys.force("left")][0] <= 500  # of the 500 sent, as many as came within its run


@pytest.mark.parametrize("extra, message", [
    (("--listen", "tcp/127.0.0.1:{port}"), "listen endpoint tcp/127.0.0.1:{port} is not a tls/ endpoint"),
    (("--listen", "tls/localhost:{port}", "--listen", "tcp/0.0.0.0:{port2}"), "listen endpoint tcp/0.0.0.0:{port2} is not a tls/ endpoint"),
    (("--listen", "tls/localhost:{port}", "--connect", "tcp/10.0.0.2:7447"), "connect endpoint tcp/10.0.0.2:7447 is not a tls/ endpoint"),
    (("--listen", "tls/localhost:{port}", "--cfg", 'transport/link/protocols:["tls","tcp"]'), "transport/link/protocols must be"),
])
def test_a_tls_follower_refuses_plain_endpoints(pki, extra, message) -> None:
    port, port2 = free_port(), free_port()
    proc = spawn("follower", *(a.format(port=port, port2=port2) for a in extra), *tls_flags(pki, "follower"), "--duration-s", "1")
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert len(err.strip().splitlines()) == 1 and err.startswith("nima follower: error:")
    assert message.format(port=port, port2=port2) in err


def test_tls_flags_go_together_and_name_a_bad_file(pki, tmp_path) -> None:
    d = pki["dir"]
    cases = [
        (ZenohOptions(tls_ca=str(d / "ca.crt")), "go together: missing --tls-cert, --tls-key"),
        (ZenohOptions(tls_ca=str(tmp_path / "none.crt"), tls_cert=str(d / "leader.crt"), tls_key=str(d / "leader.key")),
         "--tls-ca " + str(tmp_path / "none.crt") + ": cannot read"),
        (ZenohOptions(tls_ca=str(d / "ca.crt"), tls_cert=str(d / "leader.key"), tls_key=str(d / "leader.crt")),
         "not a PEM certificate"),
        (ZenohOptions(listen=("tls/localhost:7447",), require_tls=True), "mutual TLS must be on"),
    ]
    for options, message in cases:
        with pytest.raises(ValueError) as info:
            zenoh_config(options)
        assert message in str(info.value) and "\n" not in str(info.value)


def test_tls_config_keys_and_no_default_plain_listener(pki) -> None:
    d = pki["dir"]
    rules = access_control("leader")
    conf = zenoh_config(ZenohOptions(connect=("tls/localhost:7447",), tls_ca=str(d / "ca.crt"), tls_cert=str(d / "leader.crt"),
                                     tls_key=str(d / "leader.key"), access_control=rules))
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] == str(d / "ca.crt")
    assert tls["listen_certificate"] == tls["connect_certificate"] == str(d / "leader.crt")
    assert tls["listen_private_key"] == tls["connect_private_key"] == str(d / "leader.key")
    # zenoh's default peer listener is tcp/[::]:0; a TLS leader must not open it.
    assert json.loads(conf.get_json("listen/endpoints")) == []
    assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    assert json.loads(conf.get_json("access_control"))["policies"] == rules["policies"]
    plain = zenoh_config(ZenohOptions(connect=("tcp/127.0.0.1:7447",), access_control=rules))  # without TLS nothing changes
    assert json.loads(plain.get_json("transport/link/tls"))["enable_mtls"] is None
    assert json.loads(plain.get_json("transport/link/protocols")) is None
    assert json.loads(plain.get_json("access_control"))["enabled"] is False
    assert json.loads(plain.get_json("scouting/gossip/enabled")) is None


def _tls_file(tmp_path: Path, pki: dict, body: str) -> str:
    d = pki["dir"]
    path = tmp_path / "zenoh.json5"
    path.write_text("{ transport: { link: { tls: { root_ca_certificate: \"%s\", enable_mtls: true, "
                    "listen_certificate: \"%s\", listen_private_key: \"%s\" } } }, %s }"
                    % (d / "ca.crt", d / "follower.crt", d / "follower.key", body))
    return str(path)


def test_tls_from_a_file_or_cfg_alone_is_secure(pki, tmp_path) -> None:
    """TLS set up only by --config or only by --cfg makes the session secure as the flags do:
    TLS links only, no gossip, the program's rules; without rules it refuses to open."""
    d = pki["dir"]
    rules = access_control("follower")
    cfg = (f'transport/link/tls/root_ca_certificate:"{d / "ca.crt"}"', "transport/link/tls/enable_mtls:true",
           f'transport/link/tls/listen_certificate:"{d / "follower.crt"}"', f'transport/link/tls/listen_private_key:"{d / "follower.key"}"')
    for options in (ZenohOptions(config_file=_tls_file(tmp_path, pki, 'listen: { endpoints: ["tls/localhost:7447"] }'),
                                 access_control=rules),
                    ZenohOptions(listen=("tls/localhost:7447",), cfg=cfg, access_control=rules)):
        conf = zenoh_config(options)
        assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]
        assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
        assert json.loads(conf.get_json("access_control"))["enabled"] is True
        with pytest.raises(ValueError, match="needs access rules") as info:
            zenoh_config(replace(options, access_control=None))
        assert "\n" not in str(info.value)
    # Even a tls/ endpoint alone, with no certificate anywhere, is TLS configured: refused for it.
    with pytest.raises(ValueError, match="mutual TLS must be on"):
        zenoh_config(ZenohOptions(listen=("tls/localhost:7447",), access_control=rules))
    # A file may bring its own rules when the caller brings none (a program of another lab's).
    own = zenoh_config(ZenohOptions(config_file=_tls_file(tmp_path, pki, 'listen: { endpoints: ["tls/localhost:7447"] }, '
                                                          'access_control: { enabled: true, default_permission: "deny" }')))
    assert json.loads(own.get_json("access_control"))["enabled"] is True


def test_make_certs_issues_both_purposes_and_guards_the_ca(pki, tmp_path) -> None:
    d = pki["dir"]
    for name in ("follower", "leader", "monitor"):
        assert (d / f"{name}.key").stat().st_mode & 0o777 == 0o600
        text = _ext(d / f"{name}.crt", "subjectAltName,extendedKeyUsage")
        assert "TLS Web Server Authentication" in text and "TLS Web Client Authentication" in text
        # Each leaf names only its own hosts: the follower's also the loopback it listens on.
        names = {"follower": ["DNS:follower", "DNS:localhost", "IP Address:127.0.0.1"]}.get(name, [f"DNS:{name}"])
        assert _sans(d / f"{name}.crt") == names, name
    assert (d / "ca.key").stat().st_mode & 0o777 == 0o600
    before = (d / "ca.crt").read_bytes()
    proc = subprocess.run(["bash", str(MAKE_CERTS), "--out", str(d)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "--force" in proc.stderr and (d / "ca.crt").read_bytes() == before
    out = tmp_path / "extra"
    proc = subprocess.run(["bash", str(MAKE_CERTS), "--out", str(out), "--san", "10.0.0.2", "--san", "DNS:or.example",
                           "--san", "monitor=10.0.0.5", "monitor"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    # A bare --san is the follower's (the host the leader dials); NAME=SAN is NAME's alone.
    assert _sans(out / "follower.crt") == ["DNS:follower", "DNS:localhost", "IP Address:127.0.0.1", "IP Address:10.0.0.2",
                                           "DNS:or.example"]
    assert _sans(out / "leader.crt") == ["DNS:leader"]
    assert _sans(out / "monitor.crt") == ["DNS:monitor", "IP Address:10.0.0.5"]
    proc = subprocess.run(["bash", str(MAKE_CERTS), "--out", str(tmp_path / "none"), "--san", "relay=10.0.0.9"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "leaf 'relay', which is not being issued" in proc.stderr
    assert not (tmp_path / "none").exists()


def _ext(cert: Path, ext: str) -> str:
    return subprocess.run(["openssl", "x509", "-in", str(cert), "-noout", "-ext", ext], capture_output=True, text=True,
                          check=True).stdout


def _sans(cert: Path) -> list[str]:
    """A certificate's subjectAltName entries, in order."""
    return [entry.strip() for entry in _ext(cert, "subjectAltName").splitlines()[1].split(",")]


def _leader_links_to(pki: dict, name: str) -> list:
    """A peer holding ``name``'s certificate listens on tls/localhost; a leader dials it there.
    Returns the sessions the listener had while the leader waited for a follower."""
    port = free_port()
    d = pki["dir"]
    options = ZenohOptions(listen=(f"tls/localhost:{port}",), tls_ca=str(d / "ca.crt"), tls_cert=str(d / f"{name}.crt"),
                           tls_key=str(d / f"{name}.key"), access_control=access_control(name))
    with open_session(options) as listener:
        leader = spawn("leader", "--connect", f"tls/localhost:{port}", *tls_flags(pki, "leader"), "--duration-s", "1",
                       "--wait-follower-s", "3")
        try:
            time.sleep(2.5)
            peers = list(listener.info.peers_zid())
        finally:
            leader.wait(timeout=30)
    return peers


def test_the_leader_links_only_to_the_follower_certificate(pki) -> None:
    """Only the follower's certificate names the host the leader dials (make-certs.sh gives each
    role its own names): a monitor listening there gets no link from the leader; the follower's
    certificate, the control, does."""
    assert _leader_links_to(pki, "monitor") == []
    assert len(_leader_links_to(pki, "follower")) == 1


FORGED_SEQ = 10**9


def _feed_a_monitor(pki: dict, tmp_path: Path, as_leader: str, as_follower: str) -> dict:
    """A TLS monitor listens; peers holding ``as_leader``'s and ``as_follower``'s certificates
    publish on the keys a leader and a follower own (motion; forces, models) with seq numbers
    from ``FORGED_SEQ`` on. Returns the monitor's statistics."""
    port = free_port()
    stats = tmp_path / f"monitor-{as_leader}-{as_follower}.json"
    env_home = tmp_path / "home"
    env_home.mkdir(exist_ok=True)
    monitor = subprocess.Popen([sys.executable, "-m", "nima_app.cli", "monitor", "--listen", f"tls/localhost:{port}",
                                *tls_flags(pki, "monitor2"), "--rrd", str(tmp_path / f"{as_leader}.rrd"), "--duration-s", "6",
                                "--stats", str(stats)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               env={**os.environ, "HOME": str(env_home)})
    try:
        wait_listening(monitor, port)
        threads = []
        for name, kinds in ((as_leader, ("motion",)), (as_follower, ("force", "impedance"))):
            threads.append(threading.Thread(target=_forge, args=(holder(pki, f"tls/localhost:{port}", name), kinds)))
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        _finish(monitor)
    finally:
        if monitor.poll() is None:
            monitor.kill()
            monitor.wait()
    return json.loads(stats.read_text())


def _forge(options: ZenohOptions, kinds: tuple[str, ...], count: int = 300) -> None:
    build = {"motion": forged_motion, "force": forged_force, "impedance": forged_model}
    with open_session(options) as session:
        pubs = {kind: session.declare_publisher(getattr(keys, kind)("left")) for kind in kinds}
        time.sleep(1.0)
        for i in range(count):
            for kind, pub in pubs.items():
                pub.put(build[kind](FORGED_SEQ + i))
            time.sleep(0.004)


def test_a_monitor_takes_each_key_only_from_its_role(pki, tmp_path) -> None:
    """Another monitor's certificate feeding a TLS monitor forged motion, 999 N forces and models
    reaches nothing; the control, the leader's certificate for motion and the follower's for
    forces and models, reaches every key."""
    forged = _feed_a_monitor(pki, tmp_path, "monitor", "monitor")
    control = _feed_a_monitor(pki, tmp_path, "leader", "follower")
    for name, stats in (("monitor's certificate", forged), ("leader's and follower's", control)):
        print(f"{name}: the monitor received {stats['received']}")
    assert all(count == 0 for count in forged["received"].values()), forged["received"]
    assert all(count > 0 for count in control["received"].values()), control["received"]
    assert all(s["seq_highest"] >= FORGED_SEQ for s in control["seq"].values())


def test_a_tls_monitor_beside_the_follower_hears_no_motion(pki, tmp_path) -> None:
    """The deploy guide's promise: a monitor connected to a TLS follower hears its keys but not
    the leader's motion, even when it listens with a certificate that names the host (the
    leader learns of no other peer: no gossip). In plain TCP gossip is on and a listening
    monitor does hear the motion (tests/test_monitor.py)."""
    port, monitor_port = free_port(), free_port()
    follower = _follower(pki, port, 10.0, tmp_path / "f.json")
    home = tmp_path / "home"
    home.mkdir()
    monitor = subprocess.Popen([sys.executable, "-m", "nima_app.cli", "monitor", "--connect", f"tls/localhost:{port}",
                                "--listen", f"tls/localhost:{monitor_port}", *tls_flags(pki, "monitor2"),
                                "--rrd", str(tmp_path / "m.rrd"), "--duration-s", "7", "--stats", str(tmp_path / "m.json")],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "HOME": str(home)})
    leader = spawn("leader", "--connect", f"tls/localhost:{port}", *tls_flags(pki, "leader"), "--duration-s", "4",
                   "--wait-follower-s", "10", "--stats", str(tmp_path / "l.json"))
    try:
        _finish(leader)
        _finish(monitor)
        _interrupt(follower)
    finally:
        for proc in (leader, monitor, follower):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    heard = json.loads((tmp_path / "m.json").read_text())["received"]
    sent = json.loads((tmp_path / "l.json").read_text())["sent"][keys.motion("left")][0]
    print(f"the leader sent {sent} motion; the monitor beside the follower received {heard}")
    assert sent > 300
    assert heard[keys.motion("left")] == 0
    assert heard[keys.impedance("left")] > 0


def test_a_watcher_certificate_may_still_stop_the_arm(pki, tmp_path) -> None:
    """nima estop runs with rules of its own under TLS (it only publishes the stop); a monitor's
    certificate, which may command nothing, still stops the arm: failing safe."""
    port = free_port()
    follower = _follower(pki, port, 8.0, tmp_path / "f.json")
    stop = run_nima("estop", "--connect", f"tls/localhost:{port}", *tls_flags(pki, "monitor"), "--wait-s", "4")
    _finish(follower)
    print(stop.stdout.strip(), stop.stderr.strip())
    assert stop.returncode == 0, stop.stderr
    assert json.loads((tmp_path / "f.json").read_text())["estopped"] is True
