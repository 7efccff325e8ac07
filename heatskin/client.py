"""A small client of the public HTTP API, used by `heatskin submit` and by people's own tools."""

import io
import json
import os
import re
import time
import zipfile
from collections.abc import Callable
from pathlib import Path, PurePath
from typing import Any
from urllib.parse import unquote

import httpx

DEFAULT_SERVER = "http://127.0.0.1:8000"
TERMINAL = ("succeeded", "failed", "canceled")
POLL_INTERVAL_S = 0.5
TIMEOUT_S = 60.0

Progress = Callable[[dict[str, Any]], None]
"""Called with each status update: {"status", "progress", "stage", "queue_position", ...}."""


class JobFailed(Exception):
    """A job or a request failed; the message is the service's own."""


def _raise_for_error(response: httpx.Response) -> None:
    if response.is_success:
        return
    try:
        message = response.json()["error"]["message"]
    except (ValueError, KeyError, TypeError):
        message = response.text[:200] or response.reason_phrase
    raise JobFailed(f"{response.status_code}: {message}")


def download_name(disposition: str) -> str:
    """The file name a Content-Disposition header gives: its exact UTF-8 `filename*` (RFC 8187)
    when there is one, else the quoted `filename`; only the last path part, never a directory."""
    exact = re.search(r"filename\*=UTF-8''([^;\s]+)", disposition, re.IGNORECASE)
    fallback = re.search(r'filename="([^"]*)"', disposition)
    name = unquote(exact.group(1)) if exact else fallback.group(1) if fallback else ""
    last_part = PurePath(name.replace("\\", "/")).name
    return last_part if last_part not in ("", "..") else "result"


class Client:
    """Talks to one Heatskin server. Server and key default to HEATSKIN_SERVER / HEATSKIN_API_KEY."""

    def __init__(self, server: str | None = None, api_key: str | None = None) -> None:
        self.server = (server or os.environ.get("HEATSKIN_SERVER") or DEFAULT_SERVER).rstrip("/")
        key = api_key or os.environ.get("HEATSKIN_API_KEY")
        self.http = httpx.Client(base_url=self.server, timeout=TIMEOUT_S, headers={"X-API-Key": key} if key else {})

    def submit(self, mesh: Path | str, skeleton: Path | str | None = None, params: dict[str, Any] | None = None) -> str:
        """Upload a mesh (and skeleton); returns the job id."""
        files = {"mesh": (Path(mesh).name, Path(mesh).read_bytes())}
        if skeleton is not None:
            files["skeleton"] = (Path(skeleton).name, Path(skeleton).read_bytes())
        response = self.http.post("/v1/jobs", files=files, data={"params": json.dumps(params or {})})
        _raise_for_error(response)
        return response.json()["id"]

    def status(self, job_id: str) -> dict[str, Any]:
        response = self.http.get(f"/v1/jobs/{job_id}")
        _raise_for_error(response)
        return response.json()

    def wait(self, job_id: str, progress: Progress | None = None) -> dict[str, Any]:
        """Follow the job's event stream (polling if the stream breaks) until it ends.

        Returns the final status; raises JobFailed when the job failed or was canceled.
        """
        try:
            with self.http.stream("GET", f"/v1/jobs/{job_id}/events", timeout=None) as stream:
                _raise_for_error(stream)
                for line in stream.iter_lines():
                    if line.startswith("data:") and progress:
                        progress(json.loads(line[5:]))
        except httpx.TransportError:
            pass
        while (final := self.status(job_id))["status"] not in TERMINAL:
            if progress:
                progress(final)
            time.sleep(POLL_INTERVAL_S)
        if final["status"] != "succeeded":
            reason = final["error"]["message"] if final.get("error") else final["status"]
            raise JobFailed(f"job {job_id} {final['status']}: {reason}")
        return final

    def download(self, job_id: str, target: Path | str, fmt: str | None = None) -> Path:
        """Save the result; a directory target gets the server's file name (knight.skinned.glb)."""
        response = self.http.get(f"/v1/jobs/{job_id}/result", params={"format": fmt} if fmt else None)
        _raise_for_error(response)
        target = Path(target)
        if target.is_dir():
            target = target / download_name(response.headers["content-disposition"])
        target.write_bytes(response.content)
        return target

    def skin(
        self,
        mesh: Path | str,
        skeleton: Path | str | None = None,
        output: Path | str | None = None,
        params: dict[str, Any] | None = None,
        fmt: str | None = None,
        progress: Progress | None = None,
    ) -> Path:
        """Upload, wait, download: the result lands next to the input unless `output` says where."""
        job_id = self.submit(mesh, skeleton, params)
        self.wait(job_id, progress)
        return self.download(job_id, output or Path(mesh).resolve().parent, fmt)

    def skin_folder(
        self,
        folder: Path | str,
        output: Path | str | None = None,
        params: dict[str, Any] | None = None,
        progress: Progress | None = None,
    ) -> Path:
        """Send every file of a folder through the batch API; writes the results and manifest.json."""
        folder = Path(folder)
        files = [("mesh", (p.name, p.read_bytes())) for p in sorted(folder.iterdir()) if p.is_file()]
        response = self.http.post("/v1/batches", files=files, data={"params": json.dumps(params or {})})
        _raise_for_error(response)
        batch_id = response.json()["id"]
        while True:
            state = self.http.get(f"/v1/batches/{batch_id}")
            _raise_for_error(state)
            counts = state.json()["counts"]
            if progress:
                progress({"status": "running", "counts": counts})
            if not {"queued", "running"} & set(counts):
                break
            time.sleep(POLL_INTERVAL_S)
        archive = self.http.get(f"/v1/batches/{batch_id}/result")
        _raise_for_error(archive)
        out = Path(output or folder / "skinned")
        out.mkdir(parents=True, exist_ok=True)
        with zipfile.ZipFile(io.BytesIO(archive.content)) as z:
            z.extractall(out)
        return out
