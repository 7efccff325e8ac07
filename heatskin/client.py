"""A small client of the public HTTP API, used by `heatskin submit` and by people's own tools.

Errors
------
Everything the client raises about the server or a job is a `HeatskinClientError`:

- `ServerUnreachable`: no answer (server down, wrong address, connection dropped).
- `RequestFailed`: the server answered with an error (unreadable file, missing key, unknown id);
  `status_code` and `code` are the server's, the message is its own.
- `JobFailed`: the job failed or was canceled; `job_id` and `code` say which and why.
- `BatchFailed` (a `JobFailed`): some files of a batch failed; the others' results and
  manifest.json were written, and `result` is the `BatchResult`.
- `NoWorker`: the job stays queued because the server has no worker running.
- `Timeout`: the wait passed its time limit.

After `NoWorker` and `Timeout` the job goes on on the server: wait for it again by its id.
Local files that cannot be read or written raise the usual `OSError`.
"""

import errno
import io
import json
import os
import re
import time
import zipfile
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePath
from typing import Any
from urllib.parse import unquote

import httpx

DEFAULT_SERVER = "http://127.0.0.1:8000"
TERMINAL = ("succeeded", "failed", "canceled")
FIRST_POLL_S = 0.05
POLL_INTERVAL_S = 0.5
POLL_GROWTH = 1.5
"""The client asks again after FIRST_POLL_S, then each time POLL_GROWTH times later, up to
POLL_INTERVAL_S: a small job (0.2 s on the server) is seen done within a few hundredths of a
second, where a fixed 0.5 s added 0.25 s on average; a long job costs a few requests more."""
TIMEOUT_S = 60.0
NO_WORKER_AFTER_S = 5.0
"""How long a job may sit queued before the client asks the server whether any worker is alive."""
HOLD_S = NO_WORKER_AFTER_S
"""How long the server may hold a status request for a change of the job (`?wait=`): the client
hears of each change, the end included, as it happens, and asks again at once. A server that
answers such a request at once, unchanged (one from before `wait`), is polled as before."""
SHOWN_FIELDS = ("status", "stage", "progress", "queue_position", "counts")

Progress = Callable[[dict[str, Any]], None]
"""Called with each changed status: {"status", "progress", "stage", "queue_position", ...} for a
job, {"status", "counts", ...} for a batch; the last call has the final status."""


class HeatskinClientError(Exception):
    """Base of every error about the server or a job; the message is for people."""


class ServerUnreachable(HeatskinClientError):
    """The server did not answer."""


class RequestFailed(HeatskinClientError):
    """The server refused a request; `status_code` and `code` are its own."""

    def __init__(self, message: str, status_code: int, code: str | None) -> None:
        super().__init__(message)
        self.status_code = status_code
        self.code = code


class JobFailed(HeatskinClientError):
    """A job failed or was canceled; `code` is the service's error code (None when canceled)."""

    def __init__(self, message: str, job_id: str, code: str | None = None) -> None:
        super().__init__(message)
        self.job_id = job_id
        self.code = code


class NoWorker(HeatskinClientError):
    """A job sits queued and the server has no live worker; it stays queued."""


class Timeout(HeatskinClientError):
    """Waiting passed its time limit; the job goes on on the server."""


@dataclass(frozen=True)
class BatchResult:
    """A finished folder batch: where its results are and one manifest entry per input file.

    Each entry is {"input", "job_id", "status", "error", "output"}; files that are not models
    have status "skipped". `manifest` is what `output`/manifest.json holds.
    """

    id: str
    output: Path
    manifest: list[dict[str, Any]] = field(default_factory=list)

    def with_status(self, *statuses: str) -> list[dict[str, Any]]:
        """The manifest entries with one of these statuses, in manifest order."""
        return [entry for entry in self.manifest if entry["status"] in statuses]

    @property
    def failed(self) -> list[dict[str, Any]]:
        return self.with_status("failed", "canceled")


class BatchFailed(JobFailed):
    """Some files of a batch failed; the rest were written. `result` has the full manifest."""

    def __init__(self, result: BatchResult) -> None:
        reasons = "; ".join(f"{e['input']}: {(e['error'] or {}).get('message', e['status'])}" for e in result.failed)
        done = len(result.with_status("succeeded"))
        super().__init__(
            f"{len(result.failed)} of {len(result.failed) + done} files failed ({reasons}); "
            f"the other results and manifest.json are in {result.output}",
            result.id,
            "batch_failed",
        )
        self.result = result


def _raise_for_error(response: httpx.Response) -> None:
    if response.is_success:
        return
    try:
        error = response.json()["error"]
        message, code = error["message"], error.get("code")
    except (ValueError, KeyError, TypeError):
        message, code = response.text[:200] or response.reason_phrase, None
    raise RequestFailed(f"{response.status_code}: {message}", response.status_code, code)


def download_name(disposition: str) -> str:
    """The file name a Content-Disposition header gives: its exact UTF-8 `filename*` (RFC 8187)
    when there is one, else the quoted `filename`; only the last path part, never a directory."""
    exact = re.search(r"filename\*=UTF-8''([^;\s]+)", disposition, re.IGNORECASE)
    fallback = re.search(r'filename="([^"]*)"', disposition)
    name = unquote(exact.group(1)) if exact else fallback.group(1) if fallback else ""
    last_part = PurePath(name.replace("\\", "/")).name
    return last_part if last_part not in ("", "..") else "result"


def server_url(server: str | None) -> str:
    """The server's base URL: argument, else $HEATSKIN_SERVER, else the local default; a bare
    `host:port` means http://host:port."""
    url = (server or os.environ.get("HEATSKIN_SERVER") or DEFAULT_SERVER).rstrip("/")
    return url if "://" in url else f"http://{url}"


def output_target(target: Path | str) -> tuple[Path, bool]:
    """Where a result goes and whether that is a folder (one that exists, or a name ending in /).

    Checked before anything is uploaded: a file target's folder must exist, so a typo fails at
    once rather than after the server did the work.
    """
    path = Path(target)
    is_folder = str(target).endswith(("/", os.sep)) or path.is_dir()
    if not is_folder and not path.parent.is_dir():
        raise FileNotFoundError(errno.ENOENT, "the output's folder does not exist", str(path.parent))
    return path, is_folder


def folder_inputs(folder: Path, suffixes: Collection[str]) -> tuple[list[Path], list[Path]]:
    """A folder's files split into (models to send: those with one of `suffixes`, files skipped:
    hidden or not a model)."""
    files = sorted(p for p in folder.iterdir() if p.is_file())
    models = [p for p in files if not p.name.startswith(".") and p.suffix.lower() in suffixes]
    return models, [p for p in files if p not in models]


def referenced_files(mesh: Path) -> list[tuple[str, Path]]:
    """(relative path, file) of each file beside a .gltf that it refers to (buffers, images).

    Only paths inside the .gltf's folder are followed: a file that names `../secret` or
    `file:///etc/passwd` sends nothing (and the server says what is missing).
    """
    if mesh.suffix.lower() != ".gltf":
        return []
    try:
        doc = json.loads(mesh.read_bytes())
        uris = [item.get("uri") for key in ("buffers", "images") for item in doc.get(key, [])]
    except (ValueError, AttributeError, TypeError):
        return []  # the server names what is wrong with the file
    found = []
    for uri in dict.fromkeys(u for u in uris if isinstance(u, str) and not u.startswith("data:")):
        parts = [part for part in unquote(uri).replace("\\", "/").split("/") if part not in ("", ".")]
        if not parts or ".." in parts or ":" in uri or uri.startswith("/"):
            continue
        path = mesh.parent.joinpath(*parts)
        if path.is_file():
            found.append(("/".join(parts), path))
    return found


def skipped_entry(path: Path) -> dict[str, Any]:
    """The manifest entry of a file a folder batch did not send."""
    reason = "hidden file" if path.name.startswith(".") else f"not a model file ({path.suffix or 'no extension'})"
    return {
        "input": path.name,
        "path": path.name,
        "job_id": None,
        "status": "skipped",
        "error": {"code": "not_a_model", "message": reason},
        "output": None,
    }


def batch_state(body: dict[str, Any]) -> dict[str, Any]:
    """GET /v1/batches/{id} with an overall status: running until no job is queued or running."""
    counts = body["counts"]
    if {"queued", "running"} & set(counts):
        status = "running" if "running" in counts else "queued"
    else:
        status = "failed" if {"failed", "canceled"} & set(counts) else "succeeded"
    return body | {"status": status}


class Client:
    """Talks to one Heatskin server. Server and key default to HEATSKIN_SERVER / HEATSKIN_API_KEY."""

    def __init__(self, server: str | None = None, api_key: str | None = None) -> None:
        self.server = server_url(server)
        key = api_key or os.environ.get("HEATSKIN_API_KEY")
        self.http = httpx.Client(base_url=self.server, timeout=TIMEOUT_S, headers={"X-API-Key": key} if key else {})

    def _call(self, method: str, path: str, **request: Any) -> httpx.Response:
        """One request; a transport failure is ServerUnreachable, an error answer RequestFailed."""
        try:
            response = self.http.request(method, path, **request)
        except httpx.TransportError as exc:
            raise ServerUnreachable(f"cannot reach {self.server}: {str(exc) or type(exc).__name__}") from exc
        _raise_for_error(response)
        return response

    def submit(self, mesh: Path | str, skeleton: Path | str | None = None, params: dict[str, Any] | None = None) -> str:
        """Upload a mesh (and skeleton, and the files a .gltf refers to); returns the job id."""
        files = [("mesh", (Path(mesh).name, Path(mesh).read_bytes()))]
        if skeleton is not None:
            files.append(("skeleton", (Path(skeleton).name, Path(skeleton).read_bytes())))
        files += [("resources", (name, path.read_bytes())) for name, path in referenced_files(Path(mesh))]
        response = self._call("POST", "/v1/jobs", files=files, data={"params": json.dumps(params or {})})
        return response.json()["id"]

    def status(self, job_id: str, wait_s: float = 0.0) -> dict[str, Any]:
        """The job's status, progress and report (GET /v1/jobs/{id}); with `wait_s`, once it changes
        or ends, or after that many seconds (at most the server's 30)."""
        return self._call("GET", f"/v1/jobs/{job_id}", params={"wait": wait_s} if wait_s else None).json()

    def batch_status(self, batch_id: str) -> dict[str, Any]:
        """The batch's counts by status and each job's status, plus an overall "status"."""
        return batch_state(self._call("GET", f"/v1/batches/{batch_id}").json())

    def model_suffixes(self) -> set[str]:
        """The file suffixes the server reads, meshes and skeletons (its format registry)."""
        registry = self._call("GET", "/v1/formats").json()
        return {*registry["mesh_extensions"], *registry["skeleton_extensions"]}

    def workers(self) -> int:
        """How many workers the server has alive (its /healthz)."""
        return int(self._call("GET", "/healthz").json()["workers"])

    def _known_workers(self) -> int | None:
        """workers(), or None where /healthz does not answer (a proxy that hides it): then the
        wait goes on as before rather than failing on a question it asked itself."""
        try:
            return self.workers()
        except RequestFailed:
            return None

    def _follow(
        self,
        what: str,
        fetch: Callable[[float], dict[str, Any]],
        progress: Progress | None,
        timeout_s: float | None,
        holds: bool = False,
    ) -> dict[str, Any]:
        """Poll `fetch` until its status is terminal; `progress` sees each changed state once.
        `fetch` takes the seconds the server may hold the request for a change, when it `holds`.

        Raises NoWorker when it stays queued NO_WORKER_AFTER_S while the server has no worker,
        and Timeout past `timeout_s` seconds.
        """
        started = time.monotonic()
        queued_since, shown, interval = None, None, FIRST_POLL_S
        while True:
            asked = time.monotonic()
            hold = HOLD_S if holds else 0.0
            if timeout_s is not None:
                hold = max(0.0, min(hold, timeout_s - (asked - started)))
            state = fetch(hold)
            view = {name: state.get(name) for name in SHOWN_FIELDS}
            changed = view != shown
            if progress and changed:
                progress(state)
            shown = view
            if state["status"] in TERMINAL:
                return state
            now = time.monotonic()
            queued_since = (queued_since or asked) if state["status"] == "queued" else None
            if queued_since is not None and now - queued_since >= NO_WORKER_AFTER_S:
                if self._known_workers() == 0:
                    raise NoWorker(
                        f"{what} is queued but no worker is running on {self.server}; "
                        "start one with `heatskin worker` (it stays queued until then)"
                    )
                queued_since = now  # a worker is alive: ask again only after as long
            if timeout_s is not None and now - started >= timeout_s:
                raise Timeout(f"{what} is still {state['status']} after {timeout_s:g} s; it goes on on the server")
            if hold and (changed or now - asked >= hold / 2):
                continue  # the server held the request until this change or its end: ask again at once
            time.sleep(interval)
            interval = min(POLL_INTERVAL_S, interval * POLL_GROWTH)

    def wait(self, job_id: str, progress: Progress | None = None, timeout_s: float | None = None) -> dict[str, Any]:
        """Poll the job until it ends; returns the final status.

        Raises JobFailed when the job failed or was canceled, NoWorker or Timeout (see the module).
        """
        final = self._follow(f"job {job_id}", lambda hold: self.status(job_id, hold), progress, timeout_s, holds=True)
        if final["status"] != "succeeded":
            error = final.get("error") or {}
            raise JobFailed(
                f"job {job_id} {final['status']}: {error.get('message', final['status'])}", job_id, error.get("code")
            )
        return final

    def download(self, job_id: str, target: Path | str, fmt: str | None = None) -> Path:
        """Save the result; a folder target (an existing one, or a name ending in /) gets the
        server's file name (knight.skinned.glb)."""
        path, is_folder = output_target(target)
        response = self._call("GET", f"/v1/jobs/{job_id}/result", params={"format": fmt} if fmt else None)
        if is_folder:
            path.mkdir(parents=True, exist_ok=True)
            path = path / download_name(response.headers["content-disposition"])
        path.write_bytes(response.content)
        return path

    def skin(
        self,
        mesh: Path | str,
        skeleton: Path | str | None = None,
        output: Path | str | None = None,
        params: dict[str, Any] | None = None,
        fmt: str | None = None,
        progress: Progress | None = None,
        timeout_s: float | None = None,
    ) -> Path:
        """Upload, wait, download: the result lands next to the input unless `output` says where."""
        target = output or Path(mesh).resolve().parent
        output_target(target)
        job_id = self.submit(mesh, skeleton, params)
        self.wait(job_id, progress, timeout_s)
        return self.download(job_id, target, fmt)

    def submit_batch(self, folder: Path | str, params: dict[str, Any] | None = None) -> tuple[str, list[Path]]:
        """Send a folder's model files (skeletons pair with meshes by stem) through the batch API.

        Returns the batch id and the files skipped as not models (hidden files, other extensions).
        """
        models, skipped = folder_inputs(Path(folder), self.model_suffixes())
        if not models:
            raise FileNotFoundError(errno.ENOENT, "no model files in the folder", str(folder))
        files = [("mesh", (p.name, p.read_bytes())) for p in models]
        # A .gltf's .bin and images go with it, named by their path from the folder, as it writes
        # them: two models' textures of one name in two folders stay two files.
        referenced = {name: path for p in models for name, path in referenced_files(p) if path not in models}
        files += [("mesh", (name, referenced[name].read_bytes())) for name in sorted(referenced)]
        response = self._call("POST", "/v1/batches", files=files, data={"params": json.dumps(params or {})})
        return response.json()["id"], [p for p in skipped if p not in referenced.values()]

    def wait_batch(
        self, batch_id: str, progress: Progress | None = None, timeout_s: float | None = None
    ) -> dict[str, Any]:
        """Poll the batch until none of its jobs is queued or running; returns its final state."""
        return self._follow(f"batch {batch_id}", lambda _: self.batch_status(batch_id), progress, timeout_s)

    def download_batch(self, batch_id: str, output: Path | str, skipped: Sequence[Path] = ()) -> BatchResult:
        """Write every succeeded result and manifest.json (with the skipped files) into `output`.

        Raises BatchFailed, after writing, when any job failed or was canceled.
        """
        archive = self._call("GET", f"/v1/batches/{batch_id}/result")
        out = Path(output)
        out.mkdir(parents=True, exist_ok=True)
        with zipfile.ZipFile(io.BytesIO(archive.content)) as bundle:
            bundle.extractall(out)
        manifest = json.loads((out / "manifest.json").read_text()) + [skipped_entry(p) for p in skipped]
        (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
        result = BatchResult(batch_id, out, manifest)
        if result.failed:
            raise BatchFailed(result)
        return result

    def skin_folder(
        self,
        folder: Path | str,
        output: Path | str | None = None,
        params: dict[str, Any] | None = None,
        progress: Progress | None = None,
        timeout_s: float | None = None,
    ) -> BatchResult:
        """Send every model file of a folder through the batch API; writes the results and
        manifest.json (into folder/skinned unless `output` says where).

        Raises BatchFailed, after writing the rest, when any file failed.
        """
        out = Path(output or Path(folder) / "skinned")
        batch_id, skipped = self.submit_batch(folder, params)
        self.wait_batch(batch_id, progress, timeout_s)
        return self.download_batch(batch_id, out, skipped)
