import json
import shutil
import subprocess
from pathlib import Path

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


@pytest.fixture(scope="session")
def shared_models() -> list[Path]:
    paths = model_paths()
    if not paths:
        pytest.fail(f"no models found in {MODELS_DIR}")
    return paths
