import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from bench.models import MODELS_DIR, model_paths

ROOT = Path(__file__).resolve().parents[1]
OUTPUT_DIR = ROOT / "test-output"


def validate_gltf(data: bytes, tmp_path: Path) -> dict:
    """Run the Khronos glTF-Validator on GLB bytes; returns its report for the file."""
    node = shutil.which("node")
    if node is None or not (ROOT / "node_modules" / "gltf-validator").exists():
        pytest.fail("the glTF validator is not installed: run scripts/bootstrap")
    path = tmp_path / f"validate-{len(list(tmp_path.iterdir()))}.glb"
    path.write_bytes(data)
    run = subprocess.run([node, str(ROOT / "tools" / "validate_gltf.mjs"), str(path)], capture_output=True, text=True)
    return json.loads(run.stdout)[0]


@pytest.fixture
def validator(tmp_path: Path):
    def check(data: bytes) -> dict:
        report = validate_gltf(data, tmp_path)
        errors = [m for m in report["messages"] if m["severity"] == 0]
        assert report["errors"] == 0, errors[:5]
        return report

    return check


def shared_model(paths: list[Path], stem: str) -> Path:
    """The shared model called `stem` (e.g. "CesiumMan")."""
    return next(p for p in paths if p.stem == stem)


@pytest.fixture(scope="session")
def redis_url(tmp_path_factory) -> Iterator[str]:
    """A private redis-server for the whole session, as embedded mode starts it."""
    from service import embedded

    process, url = embedded.start_redis(tmp_path_factory.mktemp("redis"))
    yield url
    embedded.stop([process])


@pytest.fixture(scope="session")
def shared_models() -> list[Path]:
    paths = model_paths()
    if not paths:
        pytest.fail(f"no models found in {MODELS_DIR}")
    return paths


def start_serving(
    data_dir: Path, port: int, workers: int = 1, env: dict[str, str] | None = None
) -> tuple[subprocess.Popen, str]:
    """Start `heatskin serve` on its embedded defaults in `data_dir`; returns it and its URL once
    `workers` workers are up."""
    clean = {k: v for k, v in os.environ.items() if not k.startswith("HEATSKIN_")}
    clean |= {"HEATSKIN_DATA_DIR": str(data_dir)} | (env or {})
    command = [sys.executable, "-m", "service.cli", "serve", "--port", str(port), "--workers", str(workers)]
    process = subprocess.Popen(command, env=clean)
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 30
    while True:
        try:
            if httpx.get(f"{base}/healthz").json()["workers"] >= workers:
                return process, base
        except (httpx.HTTPError, KeyError, ValueError):
            pass
        if time.monotonic() > deadline or process.poll() is not None:
            process.kill()
            raise AssertionError("heatskin serve did not become healthy")
        time.sleep(0.2)


@contextlib.contextmanager
def serving(data_dir: Path, port: int, workers: int = 1, env: dict[str, str] | None = None) -> Iterator[str]:
    """`heatskin serve` on its embedded defaults in `data_dir`; yields its URL once a worker is up."""
    process, base = start_serving(data_dir, port, workers, env)
    try:
        yield base
    finally:
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=40) == 0


def add_api_key(data_dir: Path, name: str = "studio") -> str:
    """A new API key from `heatskin keys add`, which finds a running server's embedded Redis
    through its data dir."""
    added = subprocess.run(
        [sys.executable, "-m", "service.cli", "keys", "add", name],
        capture_output=True,
        text=True,
        env={"HEATSKIN_DATA_DIR": str(data_dir), "PATH": "/usr/bin:/bin"},
        check=True,
    )
    return added.stdout.strip()
