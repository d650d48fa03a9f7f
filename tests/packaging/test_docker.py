"""The Docker image and docker-compose file: valid as written (no Docker engine runs here, so
the image is not built; the compose file is checked by `docker compose config`)."""

from __future__ import annotations

import os
import shutil
import subprocess

import pytest

from tests.conftest import REPO_ROOT


def compose_command() -> list[str] | None:
    if shutil.which("docker") and subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return None


def test_compose_file_is_valid():
    command = compose_command()
    if command is None:
        if os.environ.get("CI"):
            pytest.fail("CI installs docker-compose (.ci/run) to check docker-compose.yml")
        pytest.skip("neither `docker compose` nor `docker-compose` is installed")
    run = subprocess.run([*command, "-f", str(REPO_ROOT / "docker-compose.yml"), "config"], capture_output=True,
                         text=True, cwd=REPO_ROOT, env={**os.environ, "POSTGRES_PASSWORD": "checked"})
    assert run.returncode == 0, run.stderr
    config = run.stdout
    for service in ("db:", "redis:", "mosquitto:", "locus:"):
        assert service in config
    assert "/api/v1/ready" in config  # the image's health is readiness, not mere liveness
    assert "postgresql://locus:checked@db" in config  # the password comes from the environment / .env


def test_dockerfile_copies_what_exists_and_runs_unprivileged():
    text = (REPO_ROOT / "Dockerfile").read_text()
    sources = [line.split()[1:-1] for line in text.splitlines() if line.startswith("COPY ") and "--from" not in line]
    for paths in sources:
        for path in paths:
            assert (REPO_ROOT / path).exists(), path
    assert "USER locus" in text and "HEALTHCHECK" in text and "/api/v1/ready" in text
    assert (REPO_ROOT / ".env.example").exists() and (REPO_ROOT / "deploy" / "mosquitto.conf").exists()
