"""Heatskin's Python client: `from heatskin import Client`.

client = Client("http://127.0.0.1:8000")
path = client.skin("knight.glb")          # upload, wait, download knight.skinned.glb

Every error about the server or a job is a `HeatskinClientError` (see `heatskin.client`).
"""

from heatskin.client import (
    BatchFailed,
    BatchResult,
    Client,
    HeatskinClientError,
    JobFailed,
    NoWorker,
    RequestFailed,
    ServerUnreachable,
    Timeout,
)

__all__ = [
    "BatchFailed",
    "BatchResult",
    "Client",
    "HeatskinClientError",
    "JobFailed",
    "NoWorker",
    "RequestFailed",
    "ServerUnreachable",
    "Timeout",
]
