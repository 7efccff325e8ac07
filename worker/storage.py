"""Blob store for uploads and results: a local directory, behind an interface that object
storage can also implement. The layout (shared with the worker):

    uploads/{job_id}/{input name}     the files as uploaded ("mesh", "skeleton")
    results/{job_id}/result.{fmt}     the skinned asset: its own format, then each other one once downloaded
    results/{job_id}/weights.npz      the weights, from which the other formats are written
"""

import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Protocol


class BlobStore(Protocol):
    def put(self, key: str, data: bytes) -> None: ...
    def get(self, key: str) -> bytes: ...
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
        return self._path(key).read_bytes()

    def exists(self, key: str) -> bool:
        return self._path(key).is_file()

    def copy_prefix(self, source: str, target: str) -> None:
        shutil.copytree(self._path(source), self._path(target), dirs_exist_ok=True)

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
