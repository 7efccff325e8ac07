"""The blob store on S3 or any S3-compatible server (MinIO, Ceph, R2, moto...), through boto3.

Endpoint, region and credentials come from boto3's usual chain: AWS_ENDPOINT_URL,
AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_DEFAULT_REGION, a profile, or an instance role.
"""

import contextlib
import functools
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import boto3
from botocore.config import Config
from botocore.exceptions import BotoCoreError, ClientError

from worker.storage import Blob, BlobMissing, StoreUnavailable, read_chunks

CONNECT_TIMEOUT_S = 5.0
READ_TIMEOUT_S = 60.0
"""The longest wait for the next bytes of an answer, not for a whole transfer."""
ATTEMPTS = 3
"""Tries per request, the first included: botocore retries throttling and passing network errors."""
CONNECTIONS = 40
"""Connections kept per process: one for each thread of the API's thread pool (Starlette's default)."""
DELETE_BATCH = 1000
"""Keys per DeleteObjects request: the most S3 accepts."""
MISSING_CODES = {"404", "NoSuchKey", "NotFound"}
_CLIENT_LOCK = threading.Lock()
"""A boto3 session is not thread-safe: clients are made from it one at a time."""


@functools.cache
def _session() -> boto3.session.Session:
    """The process's boto3 session, which caches the S3 API model: loading it takes 0.6 s, a client
    made after it 0.03 s. A worker makes it before forking its jobs (worker.jobs.preload), so each
    job's store starts at the cheap end."""
    session = boto3.session.Session()
    session.client("s3")  # the first client is what loads the model into the session
    return session


@contextlib.contextmanager
def _answering(key: str) -> Iterator[None]:
    """BlobMissing for a key the bucket lacks; StoreUnavailable, with the reason, for any other failure."""
    try:
        yield
    except ClientError as exc:
        code = str(exc.response.get("Error", {}).get("Code", ""))
        if code in MISSING_CODES:
            raise BlobMissing(key) from exc
        raise StoreUnavailable(f"the object store refused a request for {key!r}: {exc}") from exc
    except BotoCoreError as exc:
        raise StoreUnavailable(f"the object store is unavailable: {exc}") from exc


class S3Store:
    """Blobs as objects `{prefix}/{key}` in `bucket`. An object appears whole when its PUT completes,
    so readers never see half a result."""

    def __init__(self, bucket: str, prefix: str = "", client: Any = None) -> None:
        self.bucket, self.prefix = bucket, prefix.strip("/")
        config = Config(
            connect_timeout=CONNECT_TIMEOUT_S,
            read_timeout=READ_TIMEOUT_S,
            retries={"mode": "standard", "max_attempts": ATTEMPTS},
            max_pool_connections=CONNECTIONS,
        )
        if client is None:
            with _CLIENT_LOCK:
                client = _session().client("s3", config=config)
        self.client = client

    def _key(self, key: str) -> str:
        parts = key.split("/")
        if any(part in ("", ".", "..") for part in parts):
            raise ValueError(f"blob key escapes the store: {key!r}")
        return f"{self.prefix}/{key}" if self.prefix else key

    def _list(self, prefix: str) -> Iterator[dict[str, Any]]:
        """Every object under the folder `prefix` (a store key), with its full Key and LastModified."""
        folder = self._key(prefix) + "/"
        with _answering(prefix):
            for page in self.client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=folder):
                yield from page.get("Contents", [])

    def put(self, key: str, data: bytes) -> None:
        with _answering(key):
            self.client.put_object(Bucket=self.bucket, Key=self._key(key), Body=data)

    def get(self, key: str) -> bytes:
        with _answering(key):
            return self.client.get_object(Bucket=self.bucket, Key=self._key(key))["Body"].read()

    def open_read(self, key: str) -> Blob:
        with _answering(key):
            answer = self.client.get_object(Bucket=self.bucket, Key=self._key(key))
        return Blob(answer["ContentLength"], read_chunks(answer["Body"]))

    def exists(self, key: str) -> bool:
        try:
            with _answering(key):
                self.client.head_object(Bucket=self.bucket, Key=self._key(key))
        except BlobMissing:
            return False
        return True

    def copy_prefix(self, source: str, target: str) -> None:
        """Copy every object under `source` to the same name under `target`, inside the server
        (one CopyObject each, which takes objects up to 5 GiB: far above what the caps let a result reach)."""
        start, into = len(self._key(source)), self._key(target)
        for item in list(self._list(source)):
            with _answering(source):
                self.client.copy_object(
                    Bucket=self.bucket,
                    Key=into + item["Key"][start:],
                    CopySource={"Bucket": self.bucket, "Key": item["Key"]},
                )

    def remove_older_than(self, prefix: str, age_s: float, keep: Callable[[str], bool] | None = None) -> list[str]:
        """Delete the entries directly under `prefix` (each the objects `prefix/{name}/...`) whose
        newest object was written more than `age_s` ago, except those whose name `keep` says to keep.

        Ages are the server's LastModified against this machine's clock, as the local store
        compares file times: keep the clocks in step (NTP) or the TTL shifts by their difference.
        """
        start = len(self._key(prefix)) + 1
        objects: dict[str, list[str]] = {}
        newest: dict[str, float] = {}
        for item in self._list(prefix):
            name = item["Key"][start:].split("/", 1)[0]
            objects.setdefault(name, []).append(item["Key"])
            newest[name] = max(newest.get(name, 0.0), item["LastModified"].timestamp())
        cutoff = time.time() - age_s
        removed = [name for name in objects if newest[name] < cutoff and not (keep and keep(name))]
        doomed = [key for name in removed for key in objects[name]]
        for first in range(0, len(doomed), DELETE_BATCH):
            batch = [{"Key": key} for key in doomed[first : first + DELETE_BATCH]]
            with _answering(prefix):
                # a key that fails to go stays listed, and the next sweep tries it again
                self.client.delete_objects(Bucket=self.bucket, Delete={"Objects": batch, "Quiet": True})
        return removed
