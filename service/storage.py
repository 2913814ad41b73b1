"""Blobs on disk: streamed writes, hashed as they stream, landed by atomic rename.

A blob is first written to a temporary file inside the data directory (so
the final rename never crosses a file system), fsynced, then renamed to a
name the store generates. Nothing a client sends ever becomes part of a
path, and a cut-off upload leaves at most a temporary file that is removed.
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

from .ids import new_id

BLOB_KEY = re.compile(r"^blob_[0-9a-f]{32}$")


@dataclass(frozen=True)
class StoredBlob:
    key: str
    size: int
    sha256: str


class BlobWriter:
    """One blob being written; use as a context manager so a failure leaves nothing."""

    def __init__(self, store: BlobStore) -> None:
        self._store = store
        fd, name = tempfile.mkstemp(dir=store.tmp_dir, prefix="upload-", suffix=".part")
        self._tmp_path = Path(name)
        self._file = os.fdopen(fd, "wb", buffering=1024 * 1024)
        self._sha256 = hashlib.sha256()
        self.size = 0

    def write(self, data: bytes) -> None:
        self._sha256.update(data)
        self._file.write(data)
        self.size += len(data)

    def digest(self) -> bytes:
        return self._sha256.digest()

    def commit(self) -> StoredBlob:
        """Make the blob durable and visible under a new key. Blocking: call off the event loop."""
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        key = new_id("blob")
        os.replace(self._tmp_path, self._store.path(key))
        _fsync_dir(self._store.blob_dir)
        return StoredBlob(key, self.size, self._sha256.hexdigest())

    def discard(self) -> None:
        if not self._file.closed:
            self._file.close()
        self._tmp_path.unlink(missing_ok=True)

    def __enter__(self) -> BlobWriter:
        return self

    def __exit__(self, *exc_info) -> None:
        self.discard()  # after commit() the temporary file is gone already


class BlobStore:
    """Blobs under ``<data dir>/blobs``, named by generated keys."""

    def __init__(self, root: Path) -> None:
        self.blob_dir = root / "blobs"
        self.tmp_dir = root / "tmp"
        self.blob_dir.mkdir(parents=True, exist_ok=True)
        self.tmp_dir.mkdir(parents=True, exist_ok=True)

    def writer(self) -> BlobWriter:
        return BlobWriter(self)

    def path(self, key: str) -> Path:
        if not BLOB_KEY.match(key):
            raise ValueError(f"not a blob key: {key!r}")
        return self.blob_dir / f"{key}.npy"

    def delete(self, key: str) -> None:
        self.path(key).unlink(missing_ok=True)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
