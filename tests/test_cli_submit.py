"""`heatskin submit`, `heatskin status`, `heatskin keys` and `heatskin.Client` where they used to
mislead: partly failed batches, odd files, output paths, progress lines, resuming, no workers,
a server that is down, and keys sent to the wrong data dir. All against the embedded service."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from heatskin import BatchFailed, Client, HeatskinClientError, RequestFailed, ServerUnreachable
from tests import synthetic
from tests.conftest import ROOT, serving, shared_model


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("submit-data")


@pytest.fixture(scope="module")
def server(data_dir):
    with serving(data_dir, 18901) as base:
        yield base


def _heatskin(*args: str, cwd: Path = ROOT, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    # PYTHONPATH: this checkout's `service`, also from another working folder.
    clean = {k: v for k, v in os.environ.items() if not k.startswith("HEATSKIN_")} | {"PYTHONPATH": str(ROOT)}
    clean |= env or {}
    return subprocess.run(
        [sys.executable, "-m", "service.cli", *args], capture_output=True, text=True, cwd=cwd, env=clean, timeout=300
    )


def _api_key(data_dir: Path, name: str) -> str:
    added = _heatskin("keys", "add", name, env={"HEATSKIN_DATA_DIR": str(data_dir)})
    assert added.returncode == 0, added.stderr
    return added.stdout.strip()


def _lines(stderr: str) -> list[str]:
    """stderr as a terminal shows it: each line's last redraw (after its last carriage return)."""
    return [line.rsplit("\r", 1)[-1] for line in stderr.split("\n")]


def _mixed_folder(folder: Path, shared_models: list[Path]) -> Path:
    """Two skinnable files, one that fails (a mesh with no skeleton) and two that are not models."""
    folder.mkdir()
    for stem in ("SimpleSkin", "RiggedSimple"):
        shutil.copy(shared_model(shared_models, stem), folder / f"{stem}.glb")
    (folder / "lonely.obj").write_text(synthetic.capsule((0, 0, 0), (0, 0, 1), 0.2).export(file_type="obj"))
    (folder / ".DS_Store").write_bytes(b"\x00\x00\x00\x01Bud1")
    (folder / "notes.txt").write_text("rig these by Friday")
    return folder


def test_a_partly_failed_batch_skips_odd_files_lists_failures_and_exits_2(server, data_dir, shared_models, tmp_path):
    folder = _mixed_folder(tmp_path / "assets", shared_models)
    key = _api_key(data_dir, "mixed")
    out = tmp_path / "out"
    run = _heatskin("submit", str(folder), "--batch", "--server", server, "--api-key", key, "-o", str(out))
    assert run.returncode == 2, run.stderr
    lines = _lines(run.stderr)
    batch_id = re.search(r"batch ([0-9a-f]{32})", run.stderr).group(1)
    assert "skipped .DS_Store: not a model file" in lines and "skipped notes.txt: not a model file" in lines
    assert any(line.startswith("batch 3/3, 1 failed") and line.endswith("100.0%") for line in lines)
    error = next(line for line in lines if line.startswith("heatskin: error:"))
    assert "1 of 3 files failed" in error and "lonely.obj" in error and "no skeleton" in error
    manifest = {entry["input"]: entry for entry in json.loads((out / "manifest.json").read_text())}
    assert {name: entry["status"] for name, entry in manifest.items()} == {
        "SimpleSkin.glb": "succeeded",
        "RiggedSimple.glb": "succeeded",
        "lonely.obj": "failed",
        ".DS_Store": "skipped",
        "notes.txt": "skipped",
    }
    assert (out / manifest["RiggedSimple.glb"]["output"]).stat().st_size > 0

    quiet = _heatskin("submit", str(folder), "--batch", "--server", server, "--api-key", key, "-o", str(out), "-q")
    assert quiet.returncode == 2 and quiet.stderr.count("\n") == 1 and quiet.stderr.startswith("heatskin: error:")

    status = _heatskin("status", batch_id, "--server", server, "--api-key", key)
    assert status.returncode == 0, status.stderr
    assert json.loads(status.stdout) | {"jobs": None} == {
        "kind": "batch",
        "id": batch_id,
        "status": "failed",
        "counts": {"succeeded": 2, "failed": 1},
        "jobs": None,
    }


def test_skin_folder_raises_with_the_manifest_it_wrote(server, data_dir, shared_models, tmp_path):
    folder = _mixed_folder(tmp_path / "assets", shared_models)
    seen = []
    with pytest.raises(BatchFailed) as raised:
        Client(server, _api_key(data_dir, "python")).skin_folder(folder, tmp_path / "out", progress=seen.append)
    result = raised.value.result
    assert result.manifest == json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert [e["input"] for e in result.failed] == ["lonely.obj"]
    assert sorted(e["input"] for e in result.with_status("skipped")) == [".DS_Store", "notes.txt"]
    assert seen[-1]["status"] == "failed" and seen[-1]["counts"] == {"succeeded": 2, "failed": 1}


def test_output_paths_are_checked_before_the_upload(server, shared_models, tmp_path):
    source = tmp_path / "Simple.glb"
    shutil.copy(shared_model(shared_models, "SimpleSkin"), source)
    into_new_folder = _heatskin("submit", str(source), "--server", server, "-o", f"{tmp_path}/out/newdir/", "-q")
    assert into_new_folder.returncode == 0, into_new_folder.stderr
    assert (tmp_path / "out" / "newdir" / "Simple.skinned.glb").stat().st_size > 0

    no_folder = _heatskin("submit", str(source), "--server", server, "-o", f"{tmp_path}/nodir/x.glb")
    assert no_folder.returncode == 2
    assert no_folder.stderr == f"heatskin: error: the output's folder does not exist: {tmp_path}/nodir\n"

    folder = tmp_path / "batch"
    folder.mkdir()
    shutil.copy(source, folder)
    for ignored in (["--format", "json"], ["--skeleton", str(source)]):
        refused = _heatskin("submit", str(folder), "--batch", "--server", server, *ignored)
        assert refused.returncode == 2 and "do not apply to a batch" in refused.stderr


def test_progress_lines_ids_timeout_and_resume(server, shared_models, tmp_path):
    source = tmp_path / "Fox.glb"
    shutil.copy(shared_model(shared_models, "Fox"), source)
    # A resolution no other test asks, so the content cache cannot answer at once.
    stopped = _heatskin("submit", str(source), "--server", server, "--resolution", "52", "--timeout", "0")
    assert stopped.returncode == 2
    job_id = re.search(r"^job ([0-9a-f]{32}) on ", stopped.stderr, re.M).group(1)
    assert "after 0 s; it goes on on the server" in _lines(stopped.stderr)[-2]

    out = tmp_path / "resumed"
    out.mkdir()
    resumed = _heatskin("submit", "--resume", job_id, "--server", server, "-o", str(out))
    assert resumed.returncode == 0, resumed.stderr
    assert resumed.stderr.count("100.0%") == 1 and _lines(resumed.stderr)[-2] == f"wrote {out / 'Fox.skinned.glb'}"
    status = json.loads(_heatskin("status", job_id, "--server", server).stdout)
    assert status["kind"] == "job" and status["status"] == "succeeded"
    unknown = _heatskin("status", "0" * 32, "--server", server)
    assert unknown.returncode == 2 and "no job with id" in unknown.stderr and "needs --api-key" in unknown.stderr

    lonely = tmp_path / "lonely.obj"
    lonely.write_text(synthetic.capsule((0, 0, 0), (0, 0, 1), 0.2).export(file_type="obj"))
    failed = _heatskin("submit", str(lonely), "--server", server)
    assert failed.returncode == 2 and "100.0%" not in failed.stderr
    assert _lines(failed.stderr)[-2].startswith("heatskin: error: job ")


def test_a_server_without_workers_is_named(tmp_path, shared_models):
    source = tmp_path / "Simple.glb"
    shutil.copy(shared_model(shared_models, "SimpleSkin"), source)
    with serving(tmp_path / "data", 18902, workers=0) as idle:
        run = _heatskin("submit", str(source), "--server", idle, "-q")
    assert run.returncode == 2
    assert run.stderr == (
        f"heatskin: error: job {run.stderr.split()[3]} is queued but no worker is running on {idle}; "
        "start one with `heatskin worker` (it stays queued until then)\n"
    )


def test_client_errors_are_its_own(server):
    down = Client("http://127.0.0.1:9")
    with pytest.raises(ServerUnreachable, match=r"cannot reach http://127\.0\.0\.1:9"):
        down.status("0" * 32)
    with pytest.raises(RequestFailed) as missing:
        Client(server).status("0" * 32)
    assert missing.value.status_code == 404 and missing.value.code == "not_found"
    assert issubclass(ServerUnreachable, HeatskinClientError) and issubclass(BatchFailed, HeatskinClientError)
    assert Client(server.removeprefix("http://")).workers() >= 1  # a bare host:port means http


def test_keys_say_where_they_went_and_refuse_a_missing_data_dir(server, data_dir, tmp_path):
    added = _heatskin("keys", "add", "where", env={"HEATSKIN_DATA_DIR": str(data_dir)})
    assert added.returncode == 0
    where = data_dir.resolve()
    assert f"added to data dir {where} (Redis unix://{where}/redis/redis.sock)" in added.stderr

    no_dir = _heatskin("keys", "add", "lost", cwd=tmp_path)
    assert no_dir.returncode == 2 and not (tmp_path / "heatskin-data").exists()
    assert f"no Heatskin data dir at {tmp_path.resolve()}/heatskin-data" in no_dir.stderr
    assert "HEATSKIN_DATA_DIR is not set" in no_dir.stderr

    empty = _heatskin("keys", "add", "lost", cwd=tmp_path, env={"HEATSKIN_DATA_DIR": ""})
    assert empty.returncode == 2 and "HEATSKIN_DATA_DIR is empty" in empty.stderr
    assert not (tmp_path / "redis").exists()
