"""The compose files as Debian's docker-compose 1.29 resolves them, offline (no daemon needed),
for the tests of ``deploy/``."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
COMPOSE = DEPLOY / "docker-compose.yml"
COMPOSE_TLS = DEPLOY / "docker-compose.tls.yml"


REQUIRED = os.environ.get("NIMA_REQUIRE_SYSTEM_TOOLS") == "1"
"""Set by .ci/run, which installs deploy/ci-packages.txt: there a missing tool fails the test.
Elsewhere (a developer's machine without podman) the test is skipped, saying what to install."""


def _missing(what: str) -> None:
    message = f"{what}: apt-get install -y $(cat deploy/ci-packages.txt) (the system packages these tests need)"
    if REQUIRED:
        pytest.fail(message)
    pytest.skip(message)


def _need(binary: str) -> str:
    path = shutil.which(binary)
    if path is None:
        _missing(f"`{binary}` is not installed")
    return path


def _compose(*args: str, env: dict | None = None, stdin: str | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(check=False, args=[_need("docker-compose"), *args], cwd=DEPLOY, capture_output=True, text=True, input=stdin,
                          env={**_clean_env(), **(env or {})}, timeout=60)


def _clean_env() -> dict:
    """The environment without the variables the compose file reads, so defaults are tested."""
    return {k: v for k, v in os.environ.items() if not k.startswith("NIMA_")}


def normalized(env: dict | None = None, files: tuple[Path, ...] = (COMPOSE,)) -> dict:
    """The compose file(s) as docker-compose resolves them (variables substituted, anchors and
    overrides merged)."""
    out = _compose(*(arg for f in files for arg in ("-f", str(f))), "config", env=env)
    assert out.returncode == 0, out.stderr
    # docker-compose depends on Debian's python3-yaml; the project's venv need not have PyYAML.
    parsed = subprocess.run(check=False, args=["/usr/bin/python3", "-c", "import json, sys, yaml; json.dump(yaml.safe_load(sys.stdin), sys.stdout)"],
                            input=out.stdout, capture_output=True, text=True, timeout=30)
    assert parsed.returncode == 0, parsed.stderr
    return json.loads(parsed.stdout)
