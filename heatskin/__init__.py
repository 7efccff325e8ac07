"""Heatskin's Python client: `from heatskin import Client`.

client = Client("http://127.0.0.1:8000")
path = client.skin("knight.glb")          # upload, wait, download knight.skinned.glb
"""

from heatskin.client import Client, JobFailed

__all__ = ["Client", "JobFailed"]
