"""A private `heatskin serve` for the service benchmarks: its own data dir, no rate limit."""

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator

import httpx

READY_TIMEOUT_S = 60
"""Seconds `heatskin serve` may take to answer /healthz with its workers up."""


@contextlib.contextmanager
def serving(port: int, workers: int) -> Iterator[subprocess.Popen]:
    """`heatskin serve` on 127.0.0.1:`port` with `workers` workers, in a temporary data dir; yields
    the process once /healthz counts every worker, and stops it (Ctrl-C) afterwards."""
    with tempfile.TemporaryDirectory() as data_dir:
        env = {k: v for k, v in os.environ.items() if not k.startswith("HEATSKIN_")}
        env |= {"HEATSKIN_DATA_DIR": data_dir, "HEATSKIN_RATE_LIMIT_PER_MINUTE": "1000000"}
        command = [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port", str(port)]
        server = subprocess.Popen([*command, "--workers", str(workers)], env=env)
        try:
            deadline = time.monotonic() + READY_TIMEOUT_S
            while not _ready(port, workers):
                if time.monotonic() > deadline or server.poll() is not None:
                    raise SystemExit("heatskin serve did not come up")
                time.sleep(0.2)
            yield server
        finally:
            server.send_signal(signal.SIGINT)
            server.wait(timeout=60)


def _ready(port: int, workers: int) -> bool:
    try:
        answer = httpx.get(f"http://127.0.0.1:{port}/healthz")
        return answer.status_code == 200 and answer.json().get("workers", 0) >= workers
    except (httpx.HTTPError, ValueError):
        return False
