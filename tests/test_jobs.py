"""The worker process as it prepares to fork a work horse per job."""

import json
import subprocess
import sys
from pathlib import Path

from worker.jobs import BLAS_THREADS_PER_JOB

HORSE = """
import json, os, sys
from threadpoolctl import threadpool_info
from worker import jobs
jobs.preload(sys.argv[1])
read, write = os.pipe()
if os.fork() == 0:  # as RQ forks a horse
    os.write(write, json.dumps([pool["num_threads"] for pool in threadpool_info()]).encode())
    os._exit(0)
os.close(write)
print(os.read(read, 4096).decode())
"""


def test_a_forked_horse_runs_blas_on_one_thread_per_job(tmp_path: Path) -> None:
    worker = subprocess.run(
        [sys.executable, "-c", HORSE, str(tmp_path / "blobs")], capture_output=True, text=True, check=True, timeout=60
    )
    threads = json.loads(worker.stdout)
    assert threads, "the engine's BLAS is loaded before the fork"
    assert set(threads) == {BLAS_THREADS_PER_JOB}, threads
