"""FIF recordings: streamed to a temporary file, checked with MNE, stored as ``.npy`` blobs.

A FIF body is told from an ``.npy`` one by its first bytes (the FIFF file-id
tag), never by a name. Unlike an ``.npy``, a FIF file cannot be checked as
it streams (its directory may sit at the end), so it is first spooled to a
private temporary directory, bounded by ``MEGCAL_MAX_UPLOAD_BYTES`` and
checked against ``Repr-Digest``, then opened with MNE (``preload=False``).
Its MEG channels are matched to the device by name and its sampling
frequency to the session's. The device's channels are then copied, chunk by
chunk and in device order, into an ``.npy`` blob (float64, Fortran order so
that chunks of time are written in sequence): what the worker reads is the
same kind of file for every upload, and MNE never runs in the worker.

Gzip-compressed FIF (``.fif.gz``) is refused with a 415: decompressing it
would be unbounded work for a few bytes sent.
"""

from __future__ import annotations

import base64
import shutil
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from sqlalchemy.orm import Session

from megcal_core.contract import Device
from megcal_core.fif import FIF_MAGIC, GZIP_MAGIC, MissingChannelsError, is_fif, open_fif_recording, split_fif_session
from megcal_core.errors import SessionError

from .. import fif_cage
from ..calibrators.service import get_row as get_calibrator_row
from ..devices.service import get_row as get_device_row
from ..errors import BadRequest, ContentTooLarge, Problem, Unprocessable
from ..storage import BlobStore, StoredBlob
from . import service

SNIFF_BYTES = 8
CONVERT_CHUNK_SAMPLES = 16384


class UnsupportedMediaType(Problem):
    status = 415


@dataclass(frozen=True)
class FifTarget:
    """What a FIF upload of a session must match."""

    session_id: str
    device: Device
    sfreq: float
    n_coils: int


def fif_target(db: Session, session_id: str) -> FifTarget:
    """The session's device, sampling frequency and coil count; refuses a session that takes no uploads."""
    row = service.get_row(db, session_id)
    service._check_open_for_uploads(db, session_id)
    device = Device.model_validate_json(get_device_row(db, row.device_id).document)
    n_coils = get_calibrator_row(db, row.calibrator_id).n_coils
    return FifTarget(session_id, device, service.contract_session(row).sfreq, n_coils)


async def sniff(chunks: AsyncIterator[bytes]) -> tuple[bytes, AsyncIterator[bytes]]:
    """The body's first bytes, and the whole body again as an iterator.

    Reads no further than it must: as soon as the bytes so far cannot begin
    a FIF or a gzip file (an ``.npy`` body, after its first byte), it stops,
    so the ``.npy`` path keeps its early checks.
    """
    head = bytearray()
    iterator = chunks.__aiter__()
    async for chunk in iterator:
        head += chunk
        if len(head) >= SNIFF_BYTES or not (FIF_MAGIC.startswith(bytes(head)) or GZIP_MAGIC.startswith(bytes(head[:2]))):
            break

    async def replay() -> AsyncIterator[bytes]:
        if head:
            yield bytes(head)
        async for chunk in iterator:
            yield chunk

    return bytes(head[:SNIFF_BYTES]), replay()


def is_fif_body(head: bytes) -> bool:
    """Whether a body is FIF; a gzip body is refused here, whatever it holds."""
    if head.startswith(GZIP_MAGIC):
        raise UnsupportedMediaType(
            "the body is gzip-compressed; send an uncompressed FIF raw file (or an .npy recording)"
        )
    return is_fif(head)


async def spool(
    chunks: AsyncIterator[bytes],
    store: BlobStore,
    *,
    max_bytes: int,
    content_length: int | None,
    repr_digest: str | None,
    name: str,
) -> tuple[Path, int, str]:
    """Stream a body into ``<tmp>/fif-*/upload_raw.fif``; returns (path, bytes, sha256 hex).

    The file lives alone in a fresh directory, so a split-file reference in
    it finds nothing beside it; the caller removes the directory.
    """
    import hashlib

    too_large = f"{name} may be at most {max_bytes} bytes (MEGCAL_MAX_UPLOAD_BYTES)"
    if content_length is not None and content_length > max_bytes:
        raise ContentTooLarge(f"{too_large}; Content-Length is {content_length}")
    expected = service.parse_repr_digest(repr_digest)
    directory = fif_cage.spool_directory(store)
    path = directory / "upload_raw.fif"
    sha, size = hashlib.sha256(), 0
    try:
        with path.open("wb") as f:
            async for chunk in chunks:
                size += len(chunk)
                if size > max_bytes:
                    raise ContentTooLarge(too_large)
                sha.update(chunk)
                f.write(chunk)
        if content_length is not None and size != content_length:
            raise BadRequest(f"{name}: {size} bytes arrived; Content-Length says {content_length}")
        if expected is not None and sha.digest() != expected:
            raise BadRequest(
                f"{name}: the body's sha-256 is {base64.b64encode(sha.digest()).decode()}, "
                f"Repr-Digest says {base64.b64encode(expected).decode()}; the upload was damaged or mislabelled"
            )
    except BaseException:
        shutil.rmtree(directory, ignore_errors=True)
        raise
    return path, size, sha.hexdigest()


def discard(path: Path) -> None:
    """Remove a spooled file and its directory."""
    shutil.rmtree(path.parent, ignore_errors=True)


def convert_one(path: Path, target: FifTarget, coil: int, store: BlobStore, *, max_bytes: int) -> StoredBlob:
    """Check one coil's FIF file and store the device's channels as an ``.npy`` blob."""
    name = f"coil {coil}"
    try:
        recording = open_fif_recording(path, target.device, sfreq=target.sfreq, name=name)
    except MissingChannelsError as exc:
        raise Unprocessable(str(exc), missing=exc.missing) from None
    except SessionError as exc:
        raise Unprocessable(str(exc).replace("upload_raw.fif", name)) from None
    return _store(recording, store, name, max_bytes)


def convert_split(path: Path, target: FifTarget, trigger: str, store: BlobStore, *, max_bytes: int) -> list[StoredBlob]:
    """Split one continuous FIF file by its trigger channel into one ``.npy`` blob per coil."""
    try:
        recordings = split_fif_session(path, target.device, target.n_coils, trigger, sfreq=target.sfreq)
    except MissingChannelsError as exc:
        raise Unprocessable(str(exc).replace("upload_raw.fif", "the session file"), missing=exc.missing) from None
    except SessionError as exc:
        raise Unprocessable(str(exc).replace("upload_raw.fif", "the session file")) from None
    blobs: list[StoredBlob] = []
    try:
        for k, recording in enumerate(recordings):
            blobs.append(_store(recording, store, f"coil {k}", max_bytes))
    except BaseException:
        for blob in blobs:
            store.delete(blob.key)
        raise
    return blobs


def _store(recording, store: BlobStore, name: str, max_bytes: int) -> StoredBlob:
    n_ch, n_times = recording.shape
    with store.writer() as writer:
        np.lib.format.write_array_header_1_0(
            writer, {"descr": np.lib.format.dtype_to_descr(np.dtype("<f8")), "fortran_order": True, "shape": (n_ch, n_times)}
        )
        fif_cage.check_converted_size(writer.size + n_ch * n_times * 8, (n_ch, n_times), name, max_bytes)
        for start in range(0, n_times, CONVERT_CHUNK_SAMPLES):
            block = recording[:, start : min(start + CONVERT_CHUNK_SAMPLES, n_times)]
            if not np.isfinite(block).all():
                raise Unprocessable(f"{name} holds NaN or infinite samples; expected finite values in tesla")
            # Fortran order of (n_ch, n) is C order of its transpose: time-major
            writer.write(np.ascontiguousarray(block.T, dtype="<f8").tobytes())
        return writer.commit()
