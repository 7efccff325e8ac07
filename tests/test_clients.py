"""`heatskin submit`, the Python Client and the Blender add-on, against a running service."""

import json
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from heatskin import Client
from tests import synthetic
from tests.conftest import ROOT, serving, shared_model
from worker.params import SkinParams

BLENDER_PYTHON = ROOT / ".venv-blender" / "bin" / "python"


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("clients-data")


@pytest.fixture(scope="module")
def server(data_dir):
    with serving(data_dir, 18878) as base:
        yield base


def _submit(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "service.cli", "submit", *args], capture_output=True, text=True, env=env
    )


def test_submit_writes_the_result_next_to_the_input(server, shared_models, tmp_path, validator):
    source = tmp_path / "Fox.glb"
    shutil.copy(shared_model(shared_models, "Fox"), source)
    run = _submit(str(source), "--server", server, "--resolution", "64")
    assert run.returncode == 0, run.stderr
    assert "100.0%" in run.stderr and "wrote" in run.stderr
    validator((tmp_path / "Fox.skinned.glb").read_bytes())


def test_submit_failure_exits_nonzero_with_the_service_message(server, tmp_path):
    lonely = tmp_path / "lonely.obj"
    lonely.write_text(synthetic.capsule((0, 0, 0), (0, 0, 1), 0.2).export(file_type="obj"))
    run = _submit(str(lonely), "--server", server, "-q")
    assert run.returncode == 2
    assert "no skeleton" in run.stderr and run.stderr.startswith("heatskin: error:")
    unreachable = _submit(str(lonely), "--server", "http://127.0.0.1:9", "-q")
    assert unreachable.returncode == 2 and "cannot reach" in unreachable.stderr


def test_submit_batch_sends_a_folder(server, data_dir, shared_models, tmp_path, validator):
    folder = tmp_path / "assets"
    folder.mkdir()
    for stem in ("SimpleSkin", "RiggedSimple"):
        shutil.copy(shared_model(shared_models, stem), folder / f"{stem}.glb")
    # `heatskin keys add` finds the running server's embedded Redis through the data dir.
    added = subprocess.run(
        [sys.executable, "-m", "service.cli", "keys", "add", "studio"],
        capture_output=True,
        text=True,
        env={"HEATSKIN_DATA_DIR": str(data_dir), "PATH": "/usr/bin:/bin"},
        check=True,
    )
    out = tmp_path / "out"
    run = _submit(str(folder), "--batch", "--server", server, "--api-key", added.stdout.strip(), "-o", str(out), "-q")
    assert run.returncode == 0, run.stderr
    manifest = json.loads((out / "manifest.json").read_text())
    assert sorted(m["status"] for m in manifest) == ["succeeded", "succeeded"]
    validator((out / "RiggedSimple.skinned.glb").read_bytes())
    without_key = _submit(str(folder), "--batch", "--server", server, "-q")
    assert without_key.returncode == 2 and "API-Key" in without_key.stderr


def test_client_in_three_lines(server, shared_models, tmp_path):
    source = tmp_path / "Simple.glb"
    shutil.copy(shared_model(shared_models, "SimpleSkin"), source)
    seen = []
    path = Client(server).skin(source, params={"resolution": 48}, progress=seen.append)
    assert path == tmp_path / "Simple.skinned.glb" and path.stat().st_size > 0
    assert seen and seen[-1]["status"] == "succeeded"


@pytest.mark.blender
def test_blender_addon_skins_an_armature_and_meshes(server, tmp_path):
    if not BLENDER_PYTHON.exists():
        pytest.skip("bpy is not installed in .venv-blender (scripts/test installs it)")
    run = subprocess.run(
        [str(BLENDER_PYTHON), str(ROOT / "tests" / "blender_addon_check.py")],
        capture_output=True,
        text=True,
        env={"HEATSKIN_SERVER": server, "PATH": "/usr/bin:/bin"},
        timeout=300,
    )
    summary = next((line for line in run.stdout.splitlines() if line.startswith("{")), None)
    assert run.returncode == 0, (run.stdout[-2000:], run.stderr[-2000:])
    result = json.loads(summary)
    assert result["outcome"] == ["FINISHED"] and all(result["checks"])


def test_addon_zips_into_an_extension(tmp_path):
    build = subprocess.run(
        [sys.executable, str(ROOT / "blender" / "build.py"), str(tmp_path)], capture_output=True, text=True, check=True
    )
    with zipfile.ZipFile(build.stdout.strip()) as archive:
        names = archive.namelist()
    assert {"blender_manifest.toml", "__init__.py", "transport.py", "exchange.py"} <= set(names)


def test_blender_add_on_defaults_are_the_engines():
    source = (ROOT / "blender" / "heatskin_blender" / "__init__.py").read_text()
    defaults = SkinParams()
    for name in ("resolution", "sharpness", "max_influences", "min_weight"):
        found = re.search(rf"{name}: bpy\.props\.\w+\([^)]*?default=([\d.]+)", source, re.S)
        assert found and float(found.group(1)) == getattr(defaults, name), name
