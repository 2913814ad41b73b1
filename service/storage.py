"""Blobs on disk: streamed writes, hashed as they stream, landed by atomic rename.

A blob is first written to a temporary file inside the data directory (so
the final rename never crosses a file system), fsynced, then renamed to a
name the store generates. Nothing a client sends ever becomes part of a
path, and a cut-off upload leaves at most a temporary file that is removed.
A full file system is a 507 and leaves nothing behind. A temporary file is
named after its writer (host and pid), so that one left by a writer that was
killed is swept when the API starts again: :meth:`BlobStore.sweep_partial`.

Beside a recording's blob may lie its lock-in statistics, ``<key>.stats.npz``
(:class:`megcal_core.lockin.RecordingStatistics`, versioned), summed while it
uploaded; the worker solves from them instead of reading the samples again
when their version and design are the session's (:func:`open_stored_recording`).
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import logging
import os
import re
import socket
import tempfile
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

from .exceptions import InsufficientStorage
from .ids import new_id

log = logging.getLogger("megcal.storage")

BLOB_KEY = re.compile(r"blob_[0-9a-f]{32}")

# upload.<host>.<pid>.<random>.part: which writer a temporary file belongs to.
PARTIAL_SUFFIX = ".part"

# A temporary file this old (s) is swept whoever wrote it: its writer, on
# whatever host, is long gone (no upload takes a day).
PARTIAL_MAX_AGE = 24 * 3600.0

_FULL = (errno.ENOSPC, errno.EDQUOT)


@contextlib.contextmanager
def full_disk_is_507():
    """Inside, an OSError of a full file system (no space, or no inode left) is the 507 every upload gives."""
    try:
        yield
    except OSError as exc:
        if exc.errno in _FULL:
            raise InsufficientStorage(
                "the data directory's file system is full; the upload was not kept. "
                "Free space (or grow the volume) and upload again"
            ) from exc
        raise


@dataclass(frozen=True)
class StoredBlob:
    key: str
    size: int
    sha256: str


class BlobWriter:
    """One blob being written; use as a context manager so a failure leaves nothing."""

    def __init__(self, store: BlobStore) -> None:
        self._store = store
        fd, self._tmp_path = store.partial_file()
        self._file = os.fdopen(fd, "wb", buffering=1024 * 1024)
        self._sha256 = hashlib.sha256()
        self.size = 0

    def write(self, data: bytes) -> None:
        self._sha256.update(data)
        with full_disk_is_507():
            self._file.write(data)
        self.size += len(data)

    def digest(self) -> bytes:
        return self._sha256.digest()

    def commit(self) -> StoredBlob:
        """Make the blob durable and visible under a new key. Blocking: call off the event loop."""
        with full_disk_is_507():
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
        key = new_id("blob")
        os.replace(self._tmp_path, self._store.path(key))
        _fsync_dir(self._store.blob_dir)
        return StoredBlob(key, self.size, self._sha256.hexdigest())

    def discard(self) -> None:
        if not self._file.closed:
            try:
                self._file.close()  # flushes what is buffered: fails again on a full disk
            except OSError:
                pass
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
        for directory in (root, self.blob_dir, self.tmp_dir):  # 0700 when created: recordings are private
            directory.mkdir(mode=0o700, parents=True, exist_ok=True)

    def writer(self) -> BlobWriter:
        return BlobWriter(self)

    def partial_file(self) -> tuple[int, Path]:
        """A new temporary file for a writer to land by rename: its descriptor and path.

        Named after this host and process, for :meth:`sweep_partial`; a full
        file system (no space, or no inode left) is a 507 here too.
        """
        prefix = f"upload.{socket.gethostname()}.{os.getpid()}."
        with full_disk_is_507():
            fd, name = tempfile.mkstemp(dir=self.tmp_dir, prefix=prefix, suffix=PARTIAL_SUFFIX)
        return fd, Path(name)

    def path(self, key: str) -> Path:
        if not BLOB_KEY.fullmatch(key):
            raise ValueError(f"not a blob key: {key!r}")
        return self.blob_dir / f"{key}.npy"

    def adopt(self, path: Path, blob: StoredBlob) -> None:
        """Land a blob another writer made durable at ``path`` (on this file system) under its key."""
        if statistics_path(path).exists():  # its lock-in statistics, written beside it, go with it
            os.replace(statistics_path(path), self.statistics_path(blob.key))
        os.replace(path, self.path(blob.key))
        _fsync_dir(self.blob_dir)

    def statistics_path(self, key: str) -> Path:
        return statistics_path(self.path(key))

    def save_statistics(self, key: str, stats) -> None:
        """Write a blob's lock-in statistics beside it: written whole, fsynced, then renamed into place."""
        fd, tmp = self.partial_file()
        try:
            with full_disk_is_507(), os.fdopen(fd, "wb") as f:
                stats.save(f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.statistics_path(key))
        except BaseException:  # whatever stops the write, no temporary file stays behind
            tmp.unlink(missing_ok=True)
            raise
        _fsync_dir(self.blob_dir)

    def delete(self, key: str) -> None:
        self.statistics_path(key).unlink(missing_ok=True)
        self.path(key).unlink(missing_ok=True)

    def sweep_partial(self) -> int:
        """Remove the temporary files of writers that were killed; returns how many.

        A file is removed if this host wrote it and its process is gone, or
        if it is older than a day. A live writer's file, here or on another
        host sharing the data directory, is left alone.
        """
        removed = 0
        for path in self.tmp_dir.glob(f"upload.*{PARTIAL_SUFFIX}"):
            parts = path.name.removesuffix(PARTIAL_SUFFIX).split(".")
            if left_by_dead_writer(path, ".".join(parts[1:-2]), parts[-2] if len(parts) >= 4 else ""):
                path.unlink(missing_ok=True)
                removed += 1
        if removed:
            log.info("removed %d partial upload(s) left by killed writers", removed)
        return removed


def statistics_path(blob_path: Path) -> Path:
    """Where a blob's lock-in statistics lie: beside it."""
    return Path(blob_path).with_suffix(".stats.npz")


def open_stored_recording(path, *, n_channels: int, name: str):
    """A stored recording for the lock-in: its statistics when a readable file of this version lies beside
    it (the samples attached, for a design they were not computed for), else the samples' memory map."""
    from megcal_core.io import open_recording
    from megcal_core.lockin import RecordingStatistics

    samples = open_recording(path, n_channels=n_channels, name=name)
    try:
        return RecordingStatistics.load(statistics_path(path), samples=samples)
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:  # none yet, another version, damaged: the samples will do
        if not isinstance(exc, FileNotFoundError):
            log.warning("%s: statistics beside %s not used: %s", name, Path(path).name, exc)
        return samples


def left_by_dead_writer(path: Path, writer_host: str, pid: str) -> bool:
    """Whether a temporary file or directory named after its writer may go: this host's and the writer
    gone, or older than :data:`PARTIAL_MAX_AGE` whoever wrote it. False if it is gone already."""
    try:
        age = time.time() - path.stat().st_mtime
    except FileNotFoundError:
        return False
    return (writer_host == socket.gethostname() and pid.isdigit() and not _alive(int(pid))) or age > PARTIAL_MAX_AGE


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
