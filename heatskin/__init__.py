"""Heatskin's Python client: `from heatskin import Client`.

client = Client("http://127.0.0.1:8000")
path = client.skin("knight.glb")          # upload, wait, download knight.skinned.glb

Every error about the server or a job is a `HeatskinClientError` (see `heatskin.client`).
"""

from typing import Any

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


def __getattr__(name: str) -> Any:
    """The client's names, imported on first use: `heatskin skin` loads `heatskin.progress` and
    never pays for httpx (0.1-0.2 s)."""
    if name in __all__:
        from heatskin import client

        return getattr(client, name)
    raise AttributeError(f"module 'heatskin' has no attribute {name!r}")
