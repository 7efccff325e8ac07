"""Docker is not available here: keep the Dockerfile and compose file consistent with the code."""

from pathlib import Path

import yaml

from service.cli import build_parser
from service.settings import Settings

ROOT = Path(__file__).resolve().parents[1]


def _command_parses(command: list[str]) -> None:
    assert command[0] == "heatskin"
    build_parser().parse_args(command[1:])


def test_compose_services_use_real_commands_and_settings():
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    services = compose["services"]
    assert "noeviction" in services["redis"]["command"] and "--appendonly" in services["redis"]["command"]
    known = {f"HEATSKIN_{name.upper()}" for name in Settings.model_fields}
    for name in ("api", "worker"):
        _command_parses(services[name]["command"])
        assert set(services[name]["environment"]) <= known
        assert services[name]["environment"]["HEATSKIN_REDIS_URL"].startswith("redis://redis:")
        assert "heatskin-data:/data" in services[name]["volumes"]
    assert services["worker"]["deploy"]["replicas"] >= 2


def test_dockerfile_runs_as_non_root_with_a_healthcheck():
    text = (ROOT / "Dockerfile").read_text()
    assert (
        "HEATSKIN_WEB_VENDOR_DIR=/app/node_modules/three" in text and "node_modules/three ./node_modules/three" in text
    )
    assert "FROM python:3.11-slim" in text and "USER heatskin" in text and "HEALTHCHECK" in text and "/healthz" in text
    command = text.split("CMD [", 2)[-1].split("]")[0]
    _command_parses([part.strip().strip('"') for part in command.split(",")])
    for copied in ("COPY worker ./worker", "COPY service ./service", "COPY pyproject.toml"):
        assert copied in text
