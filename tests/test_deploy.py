"""deploy/: the image, the compose file, the zenoh TLS examples and the health probe.

The compose file is validated offline against the Compose schema by Debian's docker-compose 1.29
(no daemon needed), and its structure is asserted on the normalized form it prints. The stack
is then run for real, where the machine allows: deploy/build-image.py builds the image from
deploy/Dockerfile on a Debian base made with debootstrap (no registry of images is reachable to
pull python:3.11-slim from) into a private podman store, and the compose file is brought up from
that image with podman-compose inside a network namespace this test makes.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import textwrap
import time
import tomllib
import uuid
from pathlib import Path

import numpy as np
import pytest
from compose_tools import COMPOSE, COMPOSE_TLS, DEPLOY, REPO, _clean_env, _compose, _missing, _need, normalized
from nimaproc import assert_mailbox_accounted

DOCKERFILE = DEPLOY / "Dockerfile"
HEALTHCHECK = DEPLOY / "healthcheck.py"
CI_PACKAGES = DEPLOY / "ci-packages.txt"
BUILD_IMAGE = DEPLOY / "build-image.py"
IMAGE = "nima-teleop"  # what README-deploy.md builds and the compose file runs by default
ROLES = {"follower", "relay", "leader"}
PODMAN_COMPOSE = "podman-compose==1.6.0"  # 1.0.3 (Debian's) mangles exec-form health checks


def _flag(command: list[str], name: str) -> str | None:
    for i, arg in enumerate(command):
        if arg.startswith(name + "="):
            return arg.split("=", 1)[1]
        if arg == name and i + 1 < len(command):
            return command[i + 1]
    return None


# --- compose file ---------------------------------------------------------------------------

def test_ci_installs_what_these_tests_need():
    packages = CI_PACKAGES.read_text().split()
    assert {"docker-compose", "podman", "runc", "catatonit", "iproute2", "debootstrap"} <= set(packages)


def test_compose_file_is_valid_against_the_schema():
    out = _compose("-f", str(COMPOSE), "config", "-q")
    assert out.returncode == 0, f"docker-compose rejects {COMPOSE}: {out.stderr}"


def test_the_validator_rejects_an_invalid_file():
    # The same file with one misspelt key and one wrong type: config -q must fail, or the
    # test above proves nothing.
    text = COMPOSE.read_text()
    for broken in (text.replace("    healthcheck:", "    healthchek:", 1), text.replace("init: true", "init: sometimes", 1)):
        assert broken != text
        out = _compose("-f", "-", "--project-directory", str(DEPLOY), "config", "-q", stdin=broken)
        assert out.returncode != 0, "docker-compose accepted an invalid file"


def test_three_services_each_with_a_health_check_and_gated_start():
    services = normalized()["services"]
    assert set(services) == ROLES
    for name, svc in services.items():
        test = svc.get("healthcheck", {}).get("test")
        assert test and test[0] == "CMD" and test[1] == "nima-healthcheck", (name, test)
        assert svc.get("init") is True, name
        assert svc.get("stop_signal") == "SIGINT", name
        assert svc.get("network_mode") != "host", name
        assert svc["command"][0] == name, f"{name} must run `nima {name}`"
        assert svc["build"]["dockerfile"] == "deploy/Dockerfile"
    assert services["relay"]["depends_on"] == {"follower": {"condition": "service_healthy"}}
    assert services["leader"]["depends_on"] == {"relay": {"condition": "service_healthy"}}
    assert "follower" not in services["follower"].get("depends_on", {})


def test_the_leader_reaches_the_follower_only_through_the_relay():
    services = normalized()["services"]
    follower, relay, leader = (services[r]["command"] for r in ("follower", "relay", "leader"))
    assert _flag(follower, "--listen") == "tcp/0.0.0.0:7447"
    assert _flag(relay, "--listen") == "0.0.0.0:7448"
    assert _flag(relay, "--target") == "follower:7447"
    assert _flag(leader, "--connect") == "tcp/relay:7448"
    assert not any("follower:7447" in arg for arg in leader)
    assert "--listen" not in " ".join(leader), "a listening leader would be advertised to the follower"
    assert not any("--multicast-scouting" in arg for cmd in (follower, leader) for arg in cmd)


def test_delay_and_jitter_come_from_the_environment_with_defaults():
    relay = normalized()["services"]["relay"]["command"]
    assert float(_flag(relay, "--round-trip-ms")) == 0 and float(_flag(relay, "--jitter-ms")) == 0
    relay = normalized({"NIMA_ROUND_TRIP_MS": "300", "NIMA_JITTER_MS": "7"})["services"]["relay"]["command"]
    assert _flag(relay, "--round-trip-ms") == "300" and _flag(relay, "--jitter-ms") == "7"


def test_config_file_mounted_and_simulated_rig_and_console_by_default():
    services = normalized()["services"]
    for name in ("follower", "leader"):
        mounts = [v if isinstance(v, str) else f"{v['source']}:{v['target']}" for v in services[name]["volumes"]]
        assert any(m.split(":")[0].endswith("deploy/nima.toml") and ":/etc/nima/nima.toml" in m for m in mounts), mounts
        assert _flag(services[name]["command"], "--config-file") == "/etc/nima/nima.toml"
    config = tomllib.loads((DEPLOY / "nima.toml").read_text())
    assert config["follower"].get("rig", "sim") == "sim"
    assert config["leader"].get("device", "sim") == "sim"


def test_tls_override_is_valid_and_starts_both_services_secure():
    """The TLS variant, laid over the compose file: valid, both services on tls/ endpoints with
    --require-tls and the certificates and JSON5 files mounted. (tests/test_secure_starts.py
    runs its commands and attacks them.)"""
    assert "docker-compose.tls.yml" in COMPOSE.read_text()
    out = _compose("-f", str(COMPOSE), "-f", str(COMPOSE_TLS), "config", "-q")
    assert out.returncode == 0, out.stderr
    services = normalized(files=(COMPOSE, COMPOSE_TLS))["services"]
    assert _flag(services["follower"]["command"], "--listen") == "tls/0.0.0.0:7447"
    assert _flag(services["leader"]["command"], "--connect") == "tls/relay:7448"
    for role in ("follower", "leader"):
        command, volumes = services[role]["command"], services[role]["volumes"]
        assert "--require-tls" in command and _flag(command, "--config") == f"/etc/nima/zenoh-{role}-tls.json5"
        mounts = {v["target"] if isinstance(v, dict) else v.split(":")[1] for v in volumes}
        assert {"/etc/nima/certs", f"/etc/nima/zenoh-{role}-tls.json5", "/etc/nima/nima.toml"} <= mounts, mounts
    assert "tls" not in " ".join(services["relay"]["command"])  # it moves bytes: TLS runs end to end


@pytest.mark.parametrize("role", ["follower", "leader"])
def test_tls_examples_are_zenoh_configurations(role):
    import zenoh

    conf = zenoh.Config.from_file(str(DEPLOY / f"zenoh-{role}-tls.json5"))  # unknown keys raise
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True
    assert tls["root_ca_certificate"] == "/etc/nima/certs/ca.crt"
    assert tls["connect_certificate"] == f"/etc/nima/certs/{role}.crt"
    assert tls["connect_private_key"] == f"/etc/nima/certs/{role}.key"
    side = "listen" if role == "follower" else "connect"
    endpoints = json.loads(conf.get_json(f"{side}/endpoints"))
    assert endpoints and all(e.startswith("tls/") for e in endpoints)
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


# --- Dockerfile -----------------------------------------------------------------------------

def dockerfile_instructions(path: Path = DOCKERFILE) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with comments dropped and continuation lines joined."""
    instructions, pending = [], ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            continue
        if line.startswith("#"):  # a comment inside a continued instruction
            continue
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        line, pending = pending + line, ""
        word, _, rest = line.partition(" ")
        instructions.append((word.upper(), rest.strip()))
    return instructions


def test_dockerfile_base_user_health_and_entrypoint():
    ins = dockerfile_instructions()
    kinds = [k for k, _ in ins]
    # The public image by default; deploy/build-image.py passes a debootstrapped Debian instead.
    assert ins[0] == ("ARG", "BASE=python:3.11-slim") and ins[1] == ("FROM", "${BASE}"), ins[:2]
    assert [k for k in kinds if k == "FROM"] == ["FROM"]
    users = [arg for k, arg in ins if k == "USER"]
    assert users and users[-1].split(":")[0] not in ("root", "0")
    assert kinds.index("USER") < kinds.index("ENTRYPOINT")
    health = [arg for k, arg in ins if k == "HEALTHCHECK"]
    assert len(health) == 1 and "CMD" in health[0] and "nima-healthcheck" in health[0]
    assert json.loads(dict(ins)["ENTRYPOINT"]) == ["nima"]
    assert dict(ins)["STOPSIGNAL"] == "SIGINT"
    runs = " ".join(arg for k, arg in ins if k == "RUN")
    assert "pip install ." in runs
    assert not re.search(r"(^|[\s;&|])python\s", runs), "Debian's Python has no `python`, only `python3`"
    copies = [arg for k, arg in ins if k == "COPY"]
    assert any(c.startswith("deploy/healthcheck.py ") and c.endswith("/nima-healthcheck") for c in copies)
    assert any(c.startswith("pyproject.toml README.md") for c in copies)


def test_build_context_leaves_the_venv_out():
    lines = [l.strip() for l in (REPO / ".dockerignore").read_text().splitlines() if l.strip() and not l.startswith("#")]
    assert lines[0] == "*", "everything is excluded unless listed"
    allowed = {l[1:].rstrip("/") for l in lines if l.startswith("!")}
    copied = {arg.split()[0] for k, arg in dockerfile_instructions() if k == "COPY"} | {"README.md"}
    for src in copied:
        assert src.rstrip("/") in allowed, f"the Dockerfile copies {src}, which .dockerignore leaves out"
    assert not any(a.startswith(".venv") for a in allowed)


# --- the health probe -----------------------------------------------------------------------

def _probe(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(check=False, args=[sys.executable, str(HEALTHCHECK), *args], capture_output=True, text=True, timeout=30)


def test_health_probe_logic():
    sys.path.insert(0, str(DEPLOY))
    try:
        import healthcheck
    finally:
        sys.path.remove(str(DEPLOY))
    listening = [("0A", 7447, 0)]
    linked = [("01", 40000, 7448), ("06", 40001, 7448)]
    assert healthcheck.check(7447, None, listening)[0]
    assert not healthcheck.check(7448, None, listening)[0]
    assert healthcheck.check(None, 7448, linked)[0]
    assert not healthcheck.check(None, 7448, [("06", 40001, 7448)])[0]  # TIME_WAIT is no link
    assert healthcheck.check(None, None, linked)[0]
    assert not healthcheck.check(None, None, [])[0]


def test_health_probe_reads_this_namespace():
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        port = server.getsockname()[1]
        assert _probe("--listening", str(port)).returncode == 0
        assert _probe("--connected", str(port)).returncode == 1
        with socket.create_connection(("127.0.0.1", port)):
            out = _probe("--connected", str(port))
            assert out.returncode == 0, out.stdout
    free = _probe("--listening", str(port))
    assert free.returncode == 1 and "nothing listening" in free.stdout


# --- deploy/build-image.py: where the base's packages and the build's pip come from -------

@pytest.fixture(scope="module")
def builder():
    return _build_image_module()


def test_mirror_from_deb822_sources(builder, tmp_path):
    keyring = tmp_path / "debian.gpg"
    keyring.write_bytes(b"")
    (tmp_path / "sources.list.d").mkdir()
    (tmp_path / "sources.list.d" / "debian.sources").write_text(textwrap.dedent(f"""\
        Types: deb
        URIs: http://security.example/debian-security
        Suites: bookworm-security
        Components: main

        Types: deb
        URIs: http://off.example/debian
        Suites: bookworm
        Enabled: no

        # the mirror
        Types: deb deb-src
        URIs: http://mirror.example/debian
        Suites: bookworm bookworm-updates
        Components: main
        Signed-By: {keyring}
        """))
    # apt reads only *.list and *.sources: a renamed file is switched off.
    (tmp_path / "sources.list.d" / "other.list.disabled").write_text("deb http://not.example/debian bookworm main\n")
    assert builder.apt_mirror("bookworm", tmp_path / "sources.list") == ("http://mirror.example/debian", str(keyring))


def test_mirror_from_a_one_line_sources_list(builder, tmp_path):
    (tmp_path / "sources.list").write_text(textwrap.dedent("""\
        # deb http://commented.example/debian bookworm main
        deb-src http://src.example/debian bookworm main
        deb [arch=amd64 signed-by=/nonexistent.gpg] https://mirror.example/debian bookworm main contrib
        """))
    assert builder.apt_mirror("bookworm", tmp_path / "sources.list") == ("https://mirror.example/debian", None)
    with pytest.raises(builder.StepFailed, match="no `deb` source for trixie.*--mirror"):
        builder.apt_mirror("trixie", tmp_path / "sources.list")


def test_pip_configuration_merged_as_pip_merges_it(builder):
    listing = textwrap.dedent("""\
        :env:.find-links='/srv/wheels'
        :env:.timeout='60'
        global.cert='/etc/ssl/certs/ca-certificates.crt'
        global.find-links='/opt/old'
        global.extra-index-url='file:///srv/pypi/simple https://index.example/simple'
        install.timeout='5'
        """)
    sections = builder.parse_pip_config(listing)
    # PIP_* variables win over every file's section, as they do for pip.
    assert sections == {"global": {"cert": "/etc/ssl/certs/ca-certificates.crt", "find-links": "/srv/wheels", "timeout": "60",
                                   "extra-index-url": "file:///srv/pypi/simple https://index.example/simple"},
                        "install": {}}
    assert "[global]\nfind-links = /srv/wheels\n" in builder.format_pip_config({"global": {"find-links": "/srv/wheels"}})


def test_build_mounts_what_the_pip_configuration_names(builder, tmp_path):
    for folder in ("pypi/simple", "pypi/files", "wheels", "certs"):
        (tmp_path / folder).mkdir(parents=True)
    (tmp_path / "certs" / "bundle.crt").write_text("")
    sections = {"global": {"extra-index-url": f"file://{tmp_path}/pypi/simple https://index.example/simple",
                           "find-links": f"{tmp_path}/wheels {tmp_path}/missing", "cert": f"{tmp_path}/certs/bundle.crt"}}
    paths = builder.local_paths(sections)
    # The index's parent, since its pages link to ../../files/...; paths that do not exist are left out.
    assert set(paths) == {tmp_path / "pypi", tmp_path / "wheels", tmp_path / "certs" / "bundle.crt"}
    mounts = builder.read_only_mounts([tmp_path / "certs", *paths])
    # The bundle is inside the certificates' folder, mounted already.
    assert mounts == [arg for name in ("certs", "pypi", "wheels") for arg in ("-v", f"{tmp_path / name}:{tmp_path / name}:ro")]


# --- the stack, for real --------------------------------------------------------------------

def _run(cmd: list[str], timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=timeout, **kw)


@pytest.fixture(scope="session")
def podman_store(tmp_path_factory):
    """A private podman (store, runtime state, networks) run with runc and lowered ulimits,
    holding the image deploy/build-image.py builds from deploy/Dockerfile on a debootstrapped
    Debian base; removed after the session."""
    if os.geteuid() != 0:
        pytest.skip("debootstrap and podman's store need root")
    for binary in ("podman", "runc", "debootstrap", "tar"):
        _need(binary)
    pm = tmp_path_factory.mktemp("podman")
    for d in ("graph", "run", "tmp", "networks", "work"):
        (pm / d).mkdir()
    (pm / "containers.conf").write_text(textwrap.dedent(f"""\
        [containers]
        default_ulimits = ["nofile=4096:4096", "nproc=4096:4096"]
        [network]
        network_config_dir = "{pm / 'networks'}"
        [engine]
        runtime = "runc"
        tmp_dir = "{pm / 'tmp'}"
        """))
    (pm / "storage.conf").write_text(f'[storage]\ndriver = "overlay"\ngraphroot = "{pm / "graph"}"\nrunroot = "{pm / "run"}"\n')
    env = {**_clean_env(), "CONTAINERS_CONF": str(pm / "containers.conf"), "CONTAINERS_STORAGE_CONF": str(pm / "storage.conf")}
    builder = _build_image_module()
    try:
        try:
            seconds = builder.build_image(tag=IMAGE, work=pm / "work", env=env, log=lambda msg: print(f"\n{msg}", end=""))
        except builder.StepFailed as e:
            pytest.fail(f"building the image from {DOCKERFILE.relative_to(REPO)}: {e}")
        print("\nimage built: " + ", ".join(f"{step} {s:.1f} s" for step, s in seconds.items()))
        yield {"env": env, "seconds": seconds}
    finally:
        _run(["podman", "rmi", "--all", "--force"], env=env)
        shutil.rmtree(pm, ignore_errors=True)


def _build_image_module():
    spec = importlib.util.spec_from_file_location("build_image", BUILD_IMAGE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _in_image(store: dict, *args: str, entrypoint: str | None = None) -> subprocess.CompletedProcess:
    # No network: these runs need none, and podman's default bridge would be set up in the host's namespace.
    return _run(["podman", "run", "--rm", "--network", "none", *(["--entrypoint", entrypoint] if entrypoint else []), IMAGE, *args],
                env=store["env"])


def test_image_runs_nima_by_default(podman_store):
    out = _in_image(podman_store, "--help")
    assert out.returncode == 0, out.stderr[-2000:]
    assert all(role in out.stdout for role in ROLES), out.stdout


def test_image_runs_as_nima_with_its_health_probe(podman_store):
    inspected = _run(["podman", "image", "inspect", IMAGE], env=podman_store["env"])
    assert inspected.returncode == 0, inspected.stderr
    image = json.loads(inspected.stdout)[0]
    config = image["Config"]
    assert config["User"] == "nima" and config["Entrypoint"] == ["nima"] and config["StopSignal"] == "SIGINT", config
    # Kept only in the docker image format, which build-image.py asks for.
    assert image.get("Healthcheck", {}).get("Test") == ["CMD", "nima-healthcheck"], image.get("Healthcheck")
    where = _in_image(podman_store, "-c", "id -un; for c in nima nima-healthcheck python3; do command -v $c; done", entrypoint="sh")
    assert where.stdout.split() == ["nima", "/opt/nima/bin/nima", "/opt/nima/bin/nima-healthcheck", "/opt/nima/bin/python3"], where
    probe = _in_image(podman_store, "--listening", "7447", entrypoint="nima-healthcheck")
    assert probe.returncode == 1 and "nothing listening" in probe.stdout, probe  # it runs, and nothing listens in a bare container
    # The compiled kernels were compiled when the image was built: the services' user loads them
    # from that cache and writes nothing (a compile would add its files).
    cached = _in_image(podman_store, "-c", "cd $NUMBA_CACHE_DIR && find . -type f | sort > /tmp/before && "
                       "python3 -c 'import shared.nima.kernels' && find . -type f | sort | diff /tmp/before - && "
                       "grep -c '[.]nbi$' /tmp/before", entrypoint="sh")
    assert cached.returncode == 0 and int(cached.stdout.split()[-1]) >= 8, cached  # one index per kernel


@pytest.fixture
def podman_env(podman_store, tmp_path):
    """The session's podman, podman-compose, and a network namespace of its own, removed afterwards."""
    for binary in ("ip", "nsenter"):
        _need(binary)
    if not Path("/usr/libexec/podman/catatonit").exists():
        _missing("podman's init (for `init: true`), catatonit, is missing")
    # podman-compose from PyPI into the test's folder: Debian's 1.0.3 turns exec-form health
    # checks into broken shell strings and concatenates overridden commands.
    tools = tmp_path / "pycompose"
    pip = _run([sys.executable, "-m", "pip", "install", "-q", "--disable-pip-version-check", "--target", str(tools), PODMAN_COMPOSE], timeout=300)
    assert pip.returncode == 0, f"cannot install {PODMAN_COMPOSE}: {pip.stderr[-1000:]}"
    ns = f"nimadeploy-{uuid.uuid4().hex[:8]}"
    made = _run(["ip", "netns", "add", ns])
    if made.returncode != 0:
        pytest.skip(f"cannot make a network namespace: {made.stderr.strip()}")
    env = {**podman_store["env"], "PYTHONPATH": str(tools)}
    # nsenter, not `ip netns exec`: the latter remounts /sys, which breaks runc.
    enter = ["nsenter", f"--net=/run/netns/{ns}"]
    try:
        _run(["ip", "-n", ns, "link", "set", "lo", "up"])
        yield {"env": env, "enter": enter, "compose": [*enter, sys.executable, "-m", "podman_compose"], "tmp": tmp_path,
               "seconds": podman_store["seconds"]}
    finally:
        _run([*enter, "podman", "rm", "--all", "--force", "--time", "2"], env=env)
        _run([*enter, "podman", "network", "prune", "--force"], env=env)
        for pid in _run(["ip", "netns", "pids", ns]).stdout.split():  # aardvark-dns, if it lingers
            try:
                os.kill(int(pid), 9)
            except (ProcessLookupError, ValueError):
                pass
        _run(["ip", "netns", "delete", ns])


def test_compose_stack_runs_through_a_delaying_relay(podman_env):
    """Bring the compose file up with a 200 ms round trip (100 ms each way); the leader runs 8 s
    of the peg transfer and must receive models about 100 ms old and render contact force; then
    every container stops in well under the 10 s kill timeout."""
    started = time.monotonic()
    env, tmp = podman_env["env"], podman_env["tmp"]

    out = tmp / "out"
    out.mkdir()
    os.chown(out, 10001, 10001)
    # The leader runs a bounded task and writes its statistics and force record; the rest is
    # the compose file unchanged.
    override = tmp / "override.yml"
    override.write_text(textwrap.dedent(f"""\
        services:
          leader:
            command: [leader, --config-file=/etc/nima/nima.toml, --connect=tcp/relay:7448, --wait-follower-s=60,
                      --duration-s=8, --stats=/out/leader.json, --record=/out/leader.npz]
            volumes: ["{out}:/out"]
        """))
    project = f"nimadeploy{uuid.uuid4().hex[:6]}"
    compose = [*podman_env["compose"], "-p", project, "-f", str(COMPOSE), "-f", str(override)]
    # No NIMA_IMAGE: the compose file's default image is the one the Dockerfile was built as.
    run_env = {**env, "NIMA_ROUND_TRIP_MS": "200"}
    up = _run([*compose, "up", "-d", "--no-build"], env=run_env, cwd=DEPLOY)
    assert up.returncode == 0, up.stdout[-2000:] + up.stderr[-2000:]
    up_s = time.monotonic() - started

    # podman 4.3 runs health checks from systemd timers, absent here; run each by hand.
    healthy, last = {}, {}
    deadline = time.monotonic() + 40
    while len(healthy) < 3 and time.monotonic() < deadline:
        for role in ROLES - set(healthy):
            check = _run([*podman_env["enter"], "podman", "healthcheck", "run", f"{project}_{role}_1"], env=env)
            if check.returncode == 0:
                healthy[role] = round(time.monotonic() - started, 1)
            last[role] = (check.stdout + check.stderr).strip()[-300:]
        time.sleep(0.5)
    assert set(healthy) == ROLES, f"healthy: {healthy}; last check: {last}"

    waited = _run([*podman_env["enter"], "podman", "wait", f"{project}_leader_1"], env=env, timeout=120)
    logs = _run([*podman_env["enter"], "podman", "logs", f"{project}_leader_1"], env=env).stderr
    assert waited.stdout.strip() == "0", logs[-2000:]
    stats = json.loads((out / "leader.json").read_text())
    record = np.load(out / "leader.npz")

    stop_started = time.monotonic()
    down = _run([*compose, "down"], env=run_env, cwd=DEPLOY)
    stop_s = time.monotonic() - stop_started
    assert down.returncode == 0, down.stderr[-2000:]

    # What the host gave is reported, not asserted (about 100 models a second and a 1 kHz loop on
    # an idle host; 283 models in 8 s once on a busy one): models came through the relay, each
    # accounted for, and the leader's loop ran.
    received = stats["received"]["nima/left/impedance"][0]
    assert received > 0, stats
    assert_mailbox_accounted(stats["accounting"]["nima/left/impedance"])
    assert stats["accounting"]["nima/left/impedance"]["accepted"] > 0
    assert 100 <= stats["latency_ms"]["p50"] < 150, stats["latency_ms"]  # the relay's delay, and not a bypass
    assert stats["sent"]["nima/left/motion"][0] > 0
    peak = float(np.max(np.linalg.norm(record["rendered_n"], axis=1)))
    assert 0.2 < peak <= 8.0, peak  # contact force felt, within max_force_n
    assert stop_s < 10, f"stopping the follower and relay took {stop_s:.1f} s"
    built = ", ".join(f"{step} {s:.1f} s" for step, s in podman_env["seconds"].items())
    print(f"\nimage ({built}), up {up_s:.1f} s, healthy at {healthy}, impedance received {received}, "
          f"latency p50 {stats['latency_ms']['p50']:.1f} ms, peak force {peak:.2f} N, down {stop_s:.1f} s, "
          f"total {time.monotonic() - started:.1f} s")
