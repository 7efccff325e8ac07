"""The blob stores against one contract, S3 on a real S3 API server (moto's, started here), and the
service scaled out on it: an API and two workers in separate processes that share nothing but
Redis and the bucket."""

import io
import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
import zipfile
from collections.abc import Iterator
from pathlib import Path

import boto3
import httpx
import pytest
from fastapi.testclient import TestClient
from moto.server import ThreadedMotoServer
from pydantic import ValidationError
from redis import Redis
from rq.job import Job

from service import embedded
from service.app import create_app
from service.cleanup import sweep_expired
from service.queue import JSONSerializer
from service.routes.batches import _zip_chunks
from service.settings import Settings
from tests.conftest import shared_model
from worker.storage import CHUNK_BYTES, BlobMissing, BlobStore, LocalStore, StoreUnavailable, open_store

PORTS = range(19100, 19200)
"""This suite's ports (moto, the API, a port nothing listens on)."""
AWS_ENV = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}
SETTLE_S = 40
"""The longest wait for the services to come up or for a job: ample on a machine shared with other work."""


def free_ports(count: int) -> list[int]:
    """`count` ports of PORTS that nothing listens on now."""
    found = []
    for port in PORTS:
        with socket.socket() as probe:
            if probe.connect_ex(("127.0.0.1", port)) != 0:
                found.append(port)
        if len(found) == count:
            return found
    raise AssertionError(f"no {count} free ports in {PORTS}")


def wait_until(condition, what: str) -> None:
    deadline = time.monotonic() + SETTLE_S
    while not condition():
        assert time.monotonic() < deadline, f"{what} within {SETTLE_S} s"
        time.sleep(0.2)


@pytest.fixture(scope="module")
def s3_endpoint() -> Iterator[str]:
    (port,) = free_ports(1)
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    yield f"http://127.0.0.1:{port}"
    server.stop()


@pytest.fixture
def aws_env(monkeypatch, s3_endpoint) -> dict[str, str]:
    """The AWS variables that point boto3 at the moto server, set here and returned for child processes."""
    env = AWS_ENV | {"AWS_ENDPOINT_URL": s3_endpoint}
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    return env


@pytest.fixture
def bucket(aws_env) -> str:
    name = f"heatskin-{uuid.uuid4().hex[:12]}"
    boto3.client("s3").create_bucket(Bucket=name)
    return name


def objects(bucket: str) -> dict[str, bytes]:
    """Every object in `bucket`: key -> content."""
    client = boto3.client("s3")
    listed = client.list_objects_v2(Bucket=bucket).get("Contents", [])
    return {item["Key"]: client.get_object(Bucket=bucket, Key=item["Key"])["Body"].read() for item in listed}


@pytest.fixture(params=["local", "s3"])
def store(request, tmp_path) -> BlobStore:
    if request.param == "local":
        return open_store(tmp_path / "blobs")
    return open_store(f"s3://{request.getfixturevalue('bucket')}/some/prefix")


def test_open_store_picks_the_backend_by_url(tmp_path, bucket):
    assert isinstance(open_store(tmp_path), LocalStore) and isinstance(open_store(str(tmp_path)), LocalStore)
    s3 = open_store(f"s3://{bucket}/a/b/")
    assert (s3.bucket, s3.prefix) == (bucket, "a/b")
    s3.put("results/j/result.glb", b"data")
    assert objects(bucket) == {"a/b/results/j/result.glb": b"data"}


def test_a_blob_streams_back_in_chunks_with_its_size(store):
    data = os.urandom(2 * CHUNK_BYTES + 12345)
    store.put("results/j/result.glb", data)
    blob = store.open_read("results/j/result.glb")
    chunks = list(blob.chunks)
    assert blob.size == len(data) and len(chunks) == 3 and max(map(len, chunks)) == CHUNK_BYTES
    assert b"".join(chunks) == data == store.get("results/j/result.glb")
    assert store.exists("results/j/result.glb") and not store.exists("results/j/result.smd")


def test_a_missing_blob_is_blob_missing(store):
    with pytest.raises(BlobMissing):
        store.get("uploads/nope/mesh")
    with pytest.raises(BlobMissing):
        store.open_read("results/nope/result.glb")


def test_keys_cannot_leave_the_store(store):
    for key in ("uploads/../../outside", "../outside"):
        with pytest.raises(ValueError, match="escapes"):
            store.put(key, b"x")


def test_copy_prefix_copies_every_blob_and_keeps_the_source(store):
    store.put("results/a/result.glb", b"glb")
    store.put("results/a/result.json", b"{}")
    store.put("results/ab/result.glb", b"another job whose id starts alike")
    store.copy_prefix("results/a", "results/b")
    assert store.get("results/b/result.glb") == b"glb" and store.get("results/b/result.json") == b"{}"
    assert store.get("results/a/result.glb") == b"glb" and not store.exists("results/b/b/result.glb")


def test_remove_older_than_removes_whole_entries_except_kept_ones(store):
    for key in ("results/old/result.glb", "results/old/result.json", "results/kept/result.glb", "uploads/old/mesh"):
        store.put(key, b"x")
    assert store.remove_older_than("results", 3600) == []
    assert store.exists("results/old/result.glb")
    time.sleep(0.01)  # every blob strictly older than "now"
    assert store.remove_older_than("results", 0, keep=lambda name: name == "kept") == ["old"]
    assert not store.exists("results/old/result.glb") and not store.exists("results/old/result.json")
    assert store.exists("results/kept/result.glb") and store.exists("uploads/old/mesh")
    assert store.remove_older_than("nothing-here", 0) == []


def test_an_unreachable_or_missing_bucket_is_store_unavailable(monkeypatch, bucket):
    with pytest.raises(StoreUnavailable, match="refused"):
        open_store(f"s3://{bucket}-absent/x").put("uploads/j/mesh", b"x")
    (closed,) = free_ports(1)
    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{closed}")
    with pytest.raises(StoreUnavailable, match="unavailable"):
        open_store(f"s3://{bucket}/x").exists("uploads/j/mesh")


def test_settings_name_the_store(tmp_path):
    assert Settings(data_dir=tmp_path).store_url == str(tmp_path / "blobs")
    assert Settings(data_dir=tmp_path, storage_url="s3://b/p").store_url == "s3://b/p"
    with pytest.raises(ValidationError, match="names a bucket"):
        Settings(storage_url="s3:///prefix")


def test_the_api_answers_503_while_the_store_is_unreachable(monkeypatch, redis_url, tmp_path, shared_models):
    (closed,) = free_ports(1)
    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{closed}")
    settings = Settings(redis_url=redis_url, data_dir=tmp_path, storage_url="s3://bucket/prefix")
    mesh = shared_model(shared_models, "SimpleSkin").read_bytes() + uuid.uuid4().bytes  # no content cache hit
    with TestClient(create_app(settings)) as client:
        answer = client.post("/v1/jobs", files={"mesh": ("s.glb", mesh)})
    assert answer.status_code == 503 and answer.headers["retry-after"]
    assert answer.json()["error"]["code"] == "storage_unavailable"


def _start(command: list[str], env: dict[str, str], data_dir: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "service.cli", *command],
        env=env | {"HEATSKIN_DATA_DIR": str(data_dir)},
        start_new_session=True,
    )


def _workers_up(base: str, count: int) -> bool:
    try:
        return httpx.get(f"{base}/healthz", timeout=5).json()["workers"] == count
    except (httpx.HTTPError, ValueError, KeyError):
        return False


@pytest.mark.timeout(120)
def test_an_api_and_two_workers_share_only_redis_and_the_bucket(tmp_path, bucket, aws_env, shared_models):
    redis_process, redis_url = embedded.start_redis(tmp_path / "redis")
    storage_url = f"s3://{bucket}/heatskin"
    env = {k: v for k, v in os.environ.items() if not k.startswith("HEATSKIN_")} | aws_env
    env |= {"HEATSKIN_REDIS_URL": redis_url, "HEATSKIN_STORAGE_URL": storage_url}
    (port,) = free_ports(1)
    base = f"http://127.0.0.1:{port}"
    data_dirs = [tmp_path / name for name in ("api", "worker-1", "worker-2")]
    processes = [_start(["serve", "--port", str(port), "--workers", "0"], env, data_dirs[0])]
    # the second worker is not told the store: each job carries its URL
    unconfigured = {name: value for name, value in env.items() if name != "HEATSKIN_STORAGE_URL"}
    processes += [_start(["worker"], env, data_dirs[1]), _start(["worker"], unconfigured, data_dirs[2])]
    try:
        wait_until(lambda: _workers_up(base, 2), "the API and two workers up")
        meshes = {name: shared_model(shared_models, name).read_bytes() for name in ("SimpleSkin", "RiggedSimple")}
        submitted = {
            name: httpx.post(
                f"{base}/v1/jobs", files={"mesh": (f"{name}.glb", mesh)}, data={"params": '{"resolution": 32}'}
            )
            for name, mesh in meshes.items()
        }
        assert all(answer.status_code == 202 for answer in submitted.values()), [a.text for a in submitted.values()]
        ids = {name: answer.json()["id"] for name, answer in submitted.items()}

        def finished() -> bool:
            return all(
                httpx.get(f"{base}/v1/jobs/{i}").json()["status"] in ("succeeded", "failed") for i in ids.values()
            )

        wait_until(finished, "both jobs finished")
        redis = Redis.from_url(redis_url)
        for job_id in ids.values():
            assert httpx.get(f"{base}/v1/jobs/{job_id}").json()["status"] == "succeeded"
        done_by = {Job.fetch(i, connection=redis, serializer=JSONSerializer).worker_name for i in ids.values()}
        assert len(done_by) == 2, "each worker took one of the two jobs"

        stored = objects(bucket)
        first = ids["SimpleSkin"]
        download = httpx.get(f"{base}/v1/jobs/{first}/result")
        assert download.status_code == 200 and download.content[:4] == b"glTF"
        assert int(download.headers["content-length"]) == len(download.content)
        assert download.content == stored[f"heatskin/results/{first}/result.glb"]
        assert stored[f"heatskin/uploads/{first}/mesh"] == meshes["SimpleSkin"]
        other = next(f for f in httpx.get(f"{base}/v1/jobs/{first}").json()["formats"] if f != "glb")
        written = httpx.get(f"{base}/v1/jobs/{first}/result", params={"format": other})  # on demand, then kept
        assert written.status_code == 200 and int(written.headers["content-length"]) == len(written.content)
        stored = objects(bucket)
        assert stored[f"heatskin/results/{first}/result.{other}"] == written.content

        again = httpx.post(
            f"{base}/v1/jobs",
            files={"mesh": ("again.glb", meshes["SimpleSkin"])},
            data={"params": '{"resolution": 32}'},
        )
        cached = again.json()
        assert cached["status"] == "succeeded" and cached["id"] != first
        now = objects(bucket)
        copied = {k.split("/")[-1]: v for k, v in now.items() if k.startswith(f"heatskin/results/{cached['id']}/")}
        originals = {k.split("/")[-1]: v for k, v in stored.items() if k.startswith(f"heatskin/results/{first}/")}
        assert copied == originals and "result.glb" in copied
        assert httpx.get(f"{base}/v1/jobs/{cached['id']}/result").content == download.content

        sweep_expired(redis, open_store(storage_url), 3600)
        assert objects(bucket).keys() == now.keys()
        time.sleep(0.01)
        sweep_expired(redis, open_store(storage_url), 0)  # what the API's janitor runs, with every file expired
        assert objects(bucket) == {}
        assert httpx.get(f"{base}/v1/jobs/{first}/result").status_code == 410
        assert not any((data_dir / "blobs").exists() for data_dir in data_dirs), "nothing went to a local disk"
    finally:
        for process in processes:
            os.killpg(process.pid, signal.SIGTERM)
        for process in processes:
            process.wait(timeout=30)
        embedded.stop([redis_process])


def test_a_batch_zip_streams_each_result_and_lists_one_swept_meanwhile(store):
    data = os.urandom(3 * CHUNK_BYTES)
    store.put("results/kept/result.glb", data)
    jobs = [
        {"input": name, "path": name, "job_id": name, "status": "succeeded", "error": None, "formats": ["glb"]}
        for name in ("kept", "swept")
    ]
    pieces = list(_zip_chunks(jobs, ["kept.skinned.glb", "swept.skinned.glb"], store))
    assert max(map(len, pieces)) < len(data) / 2, "the zip goes out in pieces, not whole"
    with zipfile.ZipFile(io.BytesIO(b"".join(pieces))) as bundle:
        assert bundle.read("kept.skinned.glb") == data and "swept.skinned.glb" not in bundle.namelist()
        manifest = json.loads(bundle.read("manifest.json"))
    assert [entry["output"] for entry in manifest] == ["kept.skinned.glb", None]
