"""Faults on a real `heatskin serve` (its own redis-server and worker processes).

Redis killed and stalled, a worker and the API killed, slow and oversized clients. Each fault
ends with every job succeeded or failed with a reason, and with no process of the data dir
left running: `processes_of` scans /proc for any process that names the data dir in its
command line (redis-server) or environment (workers and their per-job processes).
"""

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from redis import Redis
from rq import Worker
from rq.job import Job

from bench.models import MODELS_DIR
from service import queue
from service.app import create_app
from service.records import TERMINAL
from service.settings import Settings
from tests.conftest import start_serving

PORT = 18600

WORKERS = 2
SERVE_ENV = {
    "HEATSKIN_REDIS_SOCKET_TIMEOUT_S": "2",
    "HEATSKIN_REDIS_CONNECT_TIMEOUT_S": "2",
    "HEATSKIN_HEADER_TIMEOUT_S": "2",
    "HEATSKIN_BODY_STALL_TIMEOUT_S": "2",
    "HEATSKIN_MAX_UPLOAD_MB": "3",
    "HEATSKIN_CLEANUP_INTERVAL_S": "0.5",
}
SETTLE_S = 60
"""How long a fault may take to resolve on a slow, loaded machine."""


class Served:
    """A running `heatskin serve` and its data dir."""

    def __init__(self, process: subprocess.Popen, base: str, data_dir: Path) -> None:
        self.process, self.base, self.data_dir = process, base, data_dir

    def redis(self) -> Redis:
        return Redis.from_url(f"unix://{self.data_dir / 'redis' / 'redis.sock'}", socket_timeout=5)


def processes_of(data_dir: Path) -> dict[int, str]:
    """pid -> command line of every process naming `data_dir` in its command line or environment."""
    marker = str(data_dir).encode()
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline, environ = (entry / "cmdline").read_bytes(), (entry / "environ").read_bytes()
        except OSError:
            continue
        if marker in cmdline or marker in environ:
            found[int(entry.name)] = cmdline.replace(b"\0", b" ").decode(errors="replace")
    return found


def parent_of(pid: int) -> int | None:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return None


def pids(data_dir: Path, kind: str) -> list[int]:
    """Processes of the data dir whose command line holds `kind` ("redis-server", "cli worker")."""
    return sorted(pid for pid, cmdline in processes_of(data_dir).items() if kind in cmdline)


def horses(data_dir: Path) -> dict[int, int]:
    """Job processes (forked by a worker, same command line): horse pid -> worker pid."""
    workers = set(pids(data_dir, "cli worker"))
    return {pid: parent for pid in workers if (parent := parent_of(pid)) in workers}


def worker_running(served: "Served", job_id: str) -> int:
    """Pid of the worker process that runs the job, from its RQ records."""
    redis = served.redis()
    name = Job.fetch(job_id, connection=redis, serializer=queue.JSONSerializer).worker_name
    return Worker.find_by_key(Worker.redis_worker_namespace_prefix + name, connection=redis).pid


def horse_of(data_dir: Path, worker: int) -> int:
    """The work horse of the worker process `worker`, once it has one."""
    wait_until(lambda: worker in horses(data_dir).values(), "a work horse")
    (horse,) = (horse for horse, parent in horses(data_dir).items() if parent == worker)
    return horse


def assert_nothing_left(data_dir: Path) -> None:
    deadline = time.monotonic() + 15
    while (left := processes_of(data_dir)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not left, f"still running: {left}"


def wait_until(condition, what: str, timeout_s: float = SETTLE_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"{what} within {timeout_s} s"
        time.sleep(0.2)


def workers_up(base: str, count: int) -> bool:
    try:
        return httpx.get(f"{base}/healthz", timeout=10).json()["workers"] == count
    except (httpx.HTTPError, ValueError, KeyError):
        return False


def submit(base: str, model: str = "SimpleSkin", resolution: int = 32) -> str:
    response = httpx.post(
        f"{base}/v1/jobs",
        files={"mesh": (f"{model}.glb", (MODELS_DIR / f"{model}.glb").read_bytes())},
        data={"params": json.dumps({"resolution": resolution})},
        timeout=30,
    )
    assert response.status_code == 202, response.text
    return response.json()["id"]


def status(base: str, job_id: str) -> dict | None:
    """The job's view; None while the service answers 503 (never any other error)."""
    response = httpx.get(f"{base}/v1/jobs/{job_id}", timeout=30)
    if response.status_code == 503:
        assert response.json()["error"]["code"] == "redis_unavailable" and response.headers["retry-after"]
        return None
    assert response.status_code == 200, response.text
    return response.json()


def wait_finished(base: str, job_ids: list[str]) -> dict[str, dict]:
    """Every job's final view, each succeeded or failed with a reason."""
    finals: dict[str, dict] = {}

    def all_finished() -> bool:
        for job_id in set(job_ids) - set(finals):
            view = status(base, job_id)
            if view and view["status"] in TERMINAL:
                finals[job_id] = view
        return len(finals) == len(job_ids)

    wait_until(all_finished, "every job finished")
    for view in finals.values():
        assert view["status"] == "succeeded" or (view["status"] == "failed" and view["error"]["message"]), view
    return finals


def wait_running(base: str, job_id: str) -> None:
    wait_until(lambda: (status(base, job_id) or {}).get("status") == "running", "the job started")


@pytest.fixture(scope="module")
def served(tmp_path_factory) -> Iterator[Served]:
    data_dir = tmp_path_factory.mktemp("faults").resolve() / "data"
    process, base = start_serving(data_dir, PORT, WORKERS, SERVE_ENV)
    try:
        yield Served(process, base, data_dir)
    finally:
        for pid in pids(data_dir, "redis-server"):  # a failed stall test must not leave it stopped
            os.kill(pid, signal.SIGCONT)
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=60) == 0
    assert_nothing_left(data_dir)


@pytest.fixture
def healthy(served: Served) -> Served:
    """The served instance after earlier faults resolved: every worker up."""
    wait_until(lambda: workers_up(served.base, WORKERS), f"{WORKERS} workers up")
    return served


def test_without_redis_routes_answer_503_json_with_retry_after(tmp_path):
    settings = Settings(
        redis_url=f"unix://{tmp_path / 'nothing-listens.sock'}",
        data_dir=tmp_path,
        cleanup_interval_s=0.05,
        redis_retry_after_s=7,
    )
    with TestClient(create_app(settings)) as client:
        time.sleep(0.3)  # the janitor sweeps a few times and fails: the app must not mind
        answers = [
            client.get("/v1/jobs/abc"),
            client.get("/v1/jobs/abc/events"),
            client.post("/v1/jobs?filename=a.obj", content=b"v 0 0 0\n"),
            client.post("/v1/batches", headers={"X-API-Key": "k"}, files={"mesh": ("a.obj", b"v 0 0 0\n")}),
            client.get("/metrics"),
        ]
        for response in answers:
            assert response.status_code == 503, (response.request.url, response.text)
            assert response.json()["error"]["code"] == "redis_unavailable"
            assert response.headers["retry-after"] == "7"
        assert client.get("/healthz").json()["redis"] is False
        assert client.get("/v1/params").status_code == 200


def test_redis_killed_is_restarted_and_every_job_finishes(healthy):
    """...and an event stream open through the restart goes on to the job's end."""
    job_ids = [submit(healthy.base, "CesiumMan", resolution) for resolution in (96, 64, 48)]
    events: list[str] = []
    following = threading.Event()
    follower = threading.Thread(target=follow_events, args=(healthy.base, job_ids[-1], events, following))
    follower.start()
    assert following.wait(SETTLE_S)
    (redis_pid,) = pids(healthy.data_dir, "redis-server")
    os.kill(redis_pid, signal.SIGKILL)
    wait_until(lambda: pids(healthy.data_dir, "redis-server") not in ([], [redis_pid]), "a new redis-server")
    assert len(pids(healthy.data_dir, "redis-server")) == 1
    wait_finished(healthy.base, job_ids)  # their records survived in the append-only file
    assert status(healthy.base, submit(healthy.base)) is not None
    follower.join(timeout=SETTLE_S)
    assert json.loads(events[-1])["status"] in ("succeeded", "failed")


def test_redis_stalled_answers_503_and_the_event_loop_runs_on(healthy):
    job_id = submit(healthy.base, "CesiumMan", 80)
    events: list[str] = []
    following = threading.Event()
    follower = threading.Thread(target=follow_events, args=(healthy.base, job_id, events, following))
    follower.start()
    assert following.wait(SETTLE_S)
    (redis_pid,) = pids(healthy.data_dir, "redis-server")
    stalled_submit: list[httpx.Response] = []
    os.kill(redis_pid, signal.SIGSTOP)
    try:
        submitter = threading.Thread(
            target=lambda: stalled_submit.append(
                httpx.post(f"{healthy.base}/v1/jobs?filename=a.obj", content=b"x", timeout=SETTLE_S)
            )
        )
        submitter.start()
        time.sleep(1)  # the submission now waits on Redis, in a thread and not on the event loop
        params = httpx.get(f"{healthy.base}/v1/params", timeout=30)
        params_answered_first = not stalled_submit
        submitter.join()
        assert params.status_code == 200 and params_answered_first
        assert stalled_submit[0].status_code == 503 and stalled_submit[0].headers["retry-after"]
        assert stalled_submit[0].json()["error"]["code"] == "redis_unavailable"
        assert status(healthy.base, job_id) is None
        assert httpx.get(f"{healthy.base}/healthz", timeout=30).status_code == 503
    finally:
        os.kill(redis_pid, signal.SIGCONT)
    wait_finished(healthy.base, [job_id])
    follower.join(timeout=SETTLE_S)
    assert json.loads(events[-1])["status"] in ("succeeded", "failed")


def follow_events(base: str, job_id: str, events: list[str], following: threading.Event) -> None:
    """Collect the data lines of the job's event stream until it ends; `following` is set at the first."""
    with httpx.stream("GET", f"{base}/v1/jobs/{job_id}/events", timeout=SETTLE_S) as stream:
        for line in stream.iter_lines():
            if line.startswith("data:"):
                events.append(line[5:])
                following.set()


def test_worker_killed_mid_job_takes_its_job_along_and_is_replaced(healthy):
    job_id = submit(healthy.base, "Soldier", 256)
    wait_running(healthy.base, job_id)
    worker = worker_running(healthy, job_id)
    horse = horse_of(healthy.data_dir, worker)
    os.kill(worker, signal.SIGKILL)
    wait_until(lambda: not Path(f"/proc/{horse}").exists() or parent_of(horse) != worker, "the horse dies")
    assert horse not in processes_of(healthy.data_dir)
    (final,) = wait_finished(healthy.base, [job_id]).values()
    assert final["status"] == "succeeded"  # retried on the other or the replacement worker
    wait_until(lambda: workers_up(healthy.base, WORKERS), "the worker replaced")
    assert worker not in pids(healthy.data_dir, "cli worker") and len(pids(healthy.data_dir, "cli worker")) >= WORKERS


def test_a_work_horse_runs_job_after_job_and_one_that_dies_is_replaced(healthy):
    resolutions = iter(range(33, 60))  # a resolution each: the content cache must not answer them
    first = submit(healthy.base, resolution=next(resolutions))
    wait_finished(healthy.base, [first])
    worker = worker_running(healthy, first)
    horse = horse_of(healthy.data_dir, worker)
    ran_on_the_same_worker = 0
    for _ in range(6):  # one job at a time, each to either worker, whose horse waits for it
        job_id = submit(healthy.base, resolution=next(resolutions))
        wait_finished(healthy.base, [job_id])
        ran_on_the_same_worker += worker_running(healthy, job_id) == worker
        assert horse in horses(healthy.data_dir)  # the same process ran its worker's jobs
    assert ran_on_the_same_worker and len(horses(healthy.data_dir)) <= WORKERS

    os.kill(horse, signal.SIGKILL)  # while it waits: the next job on its worker takes a fresh one
    wait_until(lambda: horse not in processes_of(healthy.data_dir), "the killed horse is gone")
    finals = wait_finished(healthy.base, [submit(healthy.base, resolution=next(resolutions)) for _ in range(4)])
    assert all(final["status"] == "succeeded" for final in finals.values())

    job_id = submit(healthy.base, "Soldier", 250)  # killed mid-job: the job is retried
    wait_running(healthy.base, job_id)
    worker = worker_running(healthy, job_id)
    horse = horse_of(healthy.data_dir, worker)
    os.kill(horse, signal.SIGKILL)
    (final,) = wait_finished(healthy.base, [job_id]).values()
    assert final["status"] == "succeeded"
    assert horse not in processes_of(healthy.data_dir)


def test_health_counts_only_workers_alive_now(healthy):
    redis = healthy.redis()
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    ghosts = []
    for name, pid, heartbeat in (
        ("dead-pid", gone.pid, None),
        ("stale-heartbeat", os.getpid(), "2000-01-01T00:00:00.000000Z"),
        ("alive", os.getpid(), None),
    ):
        ghost = Worker(queue.queues(redis), connection=redis, name=f"test-{name}")
        ghost.register_birth()
        redis.hset(ghost.key, "pid", pid)
        if heartbeat:
            redis.hset(ghost.key, "last_heartbeat", heartbeat)
        ghosts.append(ghost)
    try:
        assert httpx.get(f"{healthy.base}/healthz").json()["workers"] == WORKERS + 1
        assert queue.bury_dead_local_workers(redis) == 1
        assert "test-dead-pid" not in {w.name for w in Worker.all(connection=redis)}
    finally:
        for ghost in ghosts:
            ghost.register_death()


def test_second_serve_on_the_same_data_dir_fails_at_once(healthy):
    env = {k: v for k, v in os.environ.items() if not k.startswith("HEATSKIN_")}
    second = subprocess.run(
        [sys.executable, "-m", "service.cli", "serve", "--port", str(PORT + 2)],
        env=env | {"HEATSKIN_DATA_DIR": str(healthy.data_dir)},
        capture_output=True,
        text=True,
        timeout=SETTLE_S,
    )
    assert second.returncode == 2 and "already runs the data dir" in second.stderr
    assert len(pids(healthy.data_dir, "redis-server")) == 1


def raw_request(base: str, head: bytes, body: bytes = b"") -> socket.socket:
    host, port = base.removeprefix("http://").split(":")
    connection = socket.create_connection((host, int(port)))
    connection.settimeout(SETTLE_S)
    connection.sendall(head + body)
    return connection


def read_all(connection: socket.socket) -> bytes:
    """Everything the server sends until it closes the connection."""
    received = b""
    while chunk := connection.recv(65536):
        received += chunk
    connection.close()
    return received


def test_slow_headers_and_stalled_bodies_are_cut_off(healthy):
    slow_headers = [
        raw_request(healthy.base, b"POST /v1/jobs?filename=a.obj HTTP/1.1\r\nHost: x\r\n") for _ in range(5)
    ]
    stalled_bodies = [
        raw_request(
            healthy.base, b"POST /v1/jobs?filename=a.obj HTTP/1.1\r\nHost: x\r\nContent-Length: 1000\r\n\r\n", b"v"
        )
        for _ in range(5)
    ]
    for connection in slow_headers:
        assert read_all(connection) == b""
    for connection in stalled_bodies:
        answer = read_all(connection)
        assert answer.startswith(b"HTTP/1.1 408") and b'"request_timeout"' in answer


def test_declared_oversize_body_is_413_before_it_is_sent(healthy):
    head = b"POST /v1/jobs?filename=a.glb HTTP/1.1\r\nHost: x\r\nContent-Length: %d\r\n\r\n" % (4 * 2**20)
    answer = read_all(raw_request(healthy.base, head))  # no body: a server waiting for it answers 408
    assert answer.startswith(b"HTTP/1.1 413") and b'"too_large"' in answer


def test_api_killed_takes_its_children_along_and_a_restart_finishes_every_job(tmp_path):
    data_dir = tmp_path.resolve() / "data"
    process, base = start_serving(data_dir, PORT + 1, 1, SERVE_ENV)
    try:
        job_ids = [submit(base, "Soldier", 256), submit(base, "CesiumMan", 48), submit(base)]
        wait_running(base, job_ids[0])
        wait_until(lambda: horses(data_dir), "a work horse")
        process.kill()
        process.wait()
        assert_nothing_left(data_dir)
        process, base = start_serving(data_dir, PORT + 1, 1, SERVE_ENV)
        assert len(pids(data_dir, "redis-server")) == 1
        wait_finished(base, job_ids)
    finally:
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=60) == 0
    assert_nothing_left(data_dir)
