"""Docker is not available here: keep the Dockerfile and compose file consistent with the code."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from service.cli import build_parser
from service.settings import Settings
from worker.storage import parse_s3_url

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


def test_compose_s3_profile_shares_only_redis_and_a_bucket():
    services = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]
    profiled = {name for name, service in services.items() if "s3" in service.get("profiles", [])}
    assert profiled == {"minio", "bucket", "api-s3", "worker-s3"}
    known = {f"HEATSKIN_{name.upper()}" for name in Settings.model_fields}
    aws = {"AWS_ENDPOINT_URL", "AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_DEFAULT_REGION"}
    for name in ("api-s3", "worker-s3"):
        service = services[name]
        _command_parses(service["command"])
        environment = service["environment"]
        assert set(environment) <= known | aws and aws <= set(environment)
        bucket, _ = parse_s3_url(Settings(storage_url=environment["HEATSKIN_STORAGE_URL"]).store_url)
        assert environment["AWS_ENDPOINT_URL"].startswith("http://minio:") and "volumes" not in service
        assert f"store/{bucket}" in services["bucket"]["command"][0]
        assert {"redis", "bucket"} <= set(service["depends_on"])
    assert services["worker-s3"]["deploy"]["replicas"] >= 2


def test_dockerfile_runs_as_non_root_with_a_healthcheck():
    text = (ROOT / "Dockerfile").read_text()
    assert (
        "HEATSKIN_WEB_VENDOR_DIR=/app/node_modules/three" in text and "node_modules/three ./node_modules/three" in text
    )
    assert "FROM python:3.11-slim" in text and "USER heatskin" in text and "HEALTHCHECK" in text and "/healthz" in text
    command = text.split("CMD [", 2)[-1].split("]")[0]
    _command_parses([part.strip().strip('"') for part in command.split(",")])
    for copied in ("COPY worker ./worker", "COPY service ./service", "COPY heatskin ./heatskin", "COPY pyproject.toml"):
        assert copied in text


@pytest.mark.timeout(900)
def test_the_images_files_install_and_run_every_command(tmp_path, shared_models):
    """What the Dockerfile copies from the build context, installed as it does into a fresh venv."""
    context = tmp_path / "app"
    context.mkdir()
    for line in (ROOT / "Dockerfile").read_text().splitlines():
        parts = line.split()
        if parts[:1] == ["COPY"] and not parts[1].startswith("--from"):
            for source in parts[1:-1]:
                copy = shutil.copytree if (ROOT / source).is_dir() else shutil.copy
                copy(ROOT / source, context / source)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    install = subprocess.run(
        [str(venv / "bin" / "python"), "-m", "pip", "install", "-q", str(context)], capture_output=True, text=True
    )
    assert install.returncode == 0, install.stderr[-2000:]
    heatskin = str(venv / "bin" / "heatskin")
    commands = build_parser()._subparsers._group_actions[0].choices
    for command in commands:
        run = subprocess.run([heatskin, command, "--help"], capture_output=True, text=True, cwd=tmp_path)
        assert run.returncode == 0, (command, run.stderr)
    client = subprocess.run([str(venv / "bin" / "python"), "-c", "import heatskin.client"], cwd=tmp_path)
    assert client.returncode == 0
    model = next(p for p in shared_models if p.stem == "SimpleSkin")
    job = subprocess.run(
        [heatskin, "skin", str(model), "-o", str(tmp_path / "out.glb"), "--resolution", "32", "-q"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert job.returncode == 0 and (tmp_path / "out.glb").stat().st_size > 0, job.stderr
