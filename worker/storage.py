"""Blob store for uploads and results: a local directory or an S3 bucket, behind one interface.
The layout (shared by the API and the workers):

    uploads/{job_id}/{input name}     the files as uploaded ("mesh", "skeleton")
    results/{job_id}/result.{fmt}     the skinned asset: its own format, then each other one once downloaded
    results/{job_id}/weights.npz      the weights, from which the other formats are written

`open_store(url)` builds the store a URL names: ``s3://bucket/prefix`` (worker/s3store.py), or a
directory. The API and each job call it with the same URL, so nothing else has to agree.
"""

import os
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Protocol

from worker.errors import HeatskinError

CHUNK_BYTES = 1 << 20
"""Bytes read per chunk of a streamed blob: big enough to keep a socket busy, small enough to not matter."""
S3_SCHEME = "s3://"


class BlobMissing(LookupError):
    """No blob under this key (never written, or removed by the cleanup)."""


class StoreUnavailable(HeatskinError):
    """The object store did not answer, or refused the request (credentials, bucket, network)."""

    code = "storage_unavailable"


@dataclass(frozen=True)
class Blob:
    """An open blob: its length in bytes and its content, read as it is iterated."""

    size: int
    chunks: Iterator[bytes]


class BlobStore(Protocol):
    def put(self, key: str, data: bytes) -> None: ...
    def get(self, key: str) -> bytes: ...
    def open_read(self, key: str) -> Blob: ...
    def exists(self, key: str) -> bool: ...
    def copy_prefix(self, source: str, target: str) -> None: ...
    def remove_older_than(self, prefix: str, age_s: float, keep: Callable[[str], bool] | None = None) -> list[str]: ...


def upload_key(job_id: str, role: str) -> str:
    return f"uploads/{job_id}/{role}"


def resource_key(job_id: str, index: int) -> str:
    """The `index`-th file a job's .gltf refers to; its URI is the record's inputs["resources"][index]."""
    return upload_key(job_id, f"resource-{index}")


def result_key(job_id: str, fmt: str) -> str:
    return f"results/{job_id}/result.{fmt}"


def weights_key(job_id: str) -> str:
    return f"results/{job_id}/weights.npz"


def read_chunks(stream: BinaryIO) -> Iterator[bytes]:
    """The content of `stream` in CHUNK_BYTES pieces; the stream is closed when they end or are abandoned."""
    with stream:
        while chunk := stream.read(CHUNK_BYTES):
            yield chunk


def parse_s3_url(url: str) -> tuple[str, str]:
    """(bucket, key prefix without slashes at either end) of ``s3://bucket/prefix``."""
    bucket, _, prefix = url.removeprefix(S3_SCHEME).partition("/")
    if not bucket:
        raise ValueError(f"an S3 storage URL names a bucket: s3://bucket/prefix, got {url!r}")
    return bucket, prefix.strip("/")


def open_store(url_or_dir: str | Path) -> BlobStore:
    """The store `url_or_dir` names: ``s3://bucket/prefix`` (endpoint and credentials from the
    usual AWS variables: AWS_ENDPOINT_URL, AWS_ACCESS_KEY_ID, ...), else a local directory."""
    if isinstance(url_or_dir, str) and url_or_dir.startswith(S3_SCHEME):
        # imported here: boto3 takes 0.3 s to import, which a service on a local disk need not pay
        from worker.s3store import S3Store

        return S3Store(*parse_s3_url(url_or_dir))
    return LocalStore(Path(url_or_dir))


class LocalStore:
    """Blobs as files under `root`; writes go through a temporary name so readers never see half a file."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def _path(self, key: str) -> Path:
        path = (self.root / key).resolve()
        if self.root.resolve() not in path.parents:
            raise ValueError(f"blob key escapes the store: {key!r}")
        return path

    def put(self, key: str, data: bytes) -> None:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(path.name + ".partial")
        partial.write_bytes(data)
        partial.replace(path)

    def get(self, key: str) -> bytes:
        try:
            return self._path(key).read_bytes()
        except FileNotFoundError as exc:
            raise BlobMissing(key) from exc

    def open_read(self, key: str) -> Blob:
        try:
            stream = self._path(key).open("rb")
        except FileNotFoundError as exc:
            raise BlobMissing(key) from exc
        return Blob(os.fstat(stream.fileno()).st_size, read_chunks(stream))

    def exists(self, key: str) -> bool:
        return self._path(key).is_file()

    def copy_prefix(self, source: str, target: str) -> None:
        shutil.copytree(self._path(source), self._path(target), dirs_exist_ok=True)
        os.utime(self._path(target))  # copytree keeps the source's time: the copy must age from now, as on S3

    def remove_older_than(self, prefix: str, age_s: float, keep: Callable[[str], bool] | None = None) -> list[str]:
        """Delete the entries directly under `prefix` last written more than `age_s` ago,
        except those whose name `keep` says to keep."""
        base = self._path(prefix)
        cutoff = time.time() - age_s
        removed = []
        for entry in base.iterdir() if base.is_dir() else []:
            if entry.stat().st_mtime < cutoff and not (keep and keep(entry.name)):
                shutil.rmtree(entry, ignore_errors=True)
                removed.append(entry.name)
        return removed
