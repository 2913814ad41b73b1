"""Registering sessions and receiving their recordings.

A recording is checked while it streams in, before any of it is kept: its
``.npy`` header (float32/float64, two axes, one row per device channel) as
soon as the first bytes arrive, then every sample for being finite, the byte
count against the header, and the sha256 against ``Repr-Digest`` if the
client sent one. Only then is the file renamed into place and recorded.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import io
from collections.abc import AsyncIterator
from dataclasses import dataclass

import numpy as np
from pydantic import ValidationError
from sqlalchemy import select
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from megcal_core.contract import Session as ContractSession
from megcal_core.errors import SessionError
from megcal_core.io import MAX_HEADER_BYTES, NpyHeader, read_npy_header

from ..audit import service as audit
from ..calibrators.service import get_row as get_calibrator_row
from ..db import utcnow
from ..devices.service import get_row as get_device_row
from ..errors import (
    BadRequest, Conflict, ContentTooLarge, NotFound, Unprocessable, UnsupportedMediaType, invalid_body,
)
from ..ids import new_id
from ..jobs.models import LOCKING_STATUSES, JobRow
from ..storage import BlobStore, StoredBlob
from .models import RecordingRow, SessionRow
from .schemas import RecordingOut, RecordingReceipt, SessionCreate, SessionOut

# Samples are checked in batches of about this many bytes: large enough that
# numpy's per-call cost vanishes, small enough to keep memory flat.
CHECK_BATCH_BYTES = 1 << 20
PIPELINE_BATCH_BYTES = 4 << 20  # bytes handed to the writing thread at a time


def register(db: Session, device_id: str, body: SessionCreate, *, actor: str) -> SessionOut:
    get_device_row(db, device_id)
    fields = body.model_dump(exclude={"activate"})
    try:
        session = ContractSession(device=device_id, **fields)
    except ValidationError as exc:
        raise invalid_body(exc.errors()) from None
    get_calibrator_row(db, session.calibrator)
    row = SessionRow(
        id=new_id("ses"),
        device_id=device_id,
        calibrator_id=session.calibrator,
        document=session.model_dump_json(),
        activate=body.activate,
        created_by=actor,
    )
    db.add(row)
    audit.record(
        db, actor=actor, action="session.registered", device=device_id, subject=row.id,
        details={"calibrator": session.calibrator, "activate": body.activate, "label": session.label},
    )
    db.commit()
    return _out(row, {})


def get_row(db: Session, session_id: str) -> SessionRow:
    row = db.get(SessionRow, session_id)
    if row is None:
        raise NotFound(f"no session {session_id!r}")
    return row


def contract_session(row: SessionRow) -> ContractSession:
    return ContractSession.model_validate_json(row.document)


def recordings(db: Session, session_id: str) -> dict[int, RecordingRow]:
    rows = db.scalars(select(RecordingRow).where(RecordingRow.session_id == session_id))
    return {r.coil: r for r in rows}


def describe(db: Session, session_id: str) -> SessionOut:
    return _out(get_row(db, session_id), recordings(db, session_id))


def _out(row: SessionRow, received: dict[int, RecordingRow]) -> SessionOut:
    session = contract_session(row)
    return SessionOut(
        id=row.id,
        device=row.device_id,
        calibrator=row.calibrator_id,
        sfreq=session.sfreq,
        drive_frequency=session.drive_frequency,
        drive_phase=session.drive_phase,
        label=session.label,
        activate=row.activate,
        created_at=row.created_at,
        recordings={str(k): RecordingOut(bytes=r.bytes, sha256=r.sha256) for k, r in sorted(received.items())},
    )


def _check_open_for_uploads(db: Session, session_id: str) -> None:
    job = db.scalar(select(JobRow.id).where(JobRow.session_id == session_id, JobRow.status.in_(LOCKING_STATUSES)))
    if job is not None:
        raise Conflict(
            f"session {session_id!r} takes no more recordings: calibration job {job} has started "
            "(uploads are accepted until a session is calibrated; a failed or cancelled job reopens it)"
        )


# --------------------------------------------------------------------------
# Receiving a recording


@dataclass(frozen=True)
class UploadTarget:
    """Where a recording goes and what it must look like."""

    session_id: str
    device_id: str
    coil: int
    n_channels: int

    @property
    def name(self) -> str:
        return f"coil {self.coil}"


def upload_target(db: Session, session_id: str, coil: int) -> UploadTarget:
    """Check that the session exists, has this coil and still takes uploads."""
    row = get_row(db, session_id)
    n_coils = get_calibrator_row(db, row.calibrator_id).n_coils
    if not 0 <= coil < n_coils:
        raise NotFound(f"calibrator {row.calibrator_id!r} has coils 0..{n_coils - 1}; there is no coil {coil}")
    _check_open_for_uploads(db, session_id)
    return UploadTarget(session_id, row.device_id, coil, get_device_row(db, row.device_id).n_channels)


def parse_repr_digest(value: str | None) -> bytes | None:
    """The sha-256 member of an RFC 9530 ``Repr-Digest`` field, if any."""
    if value is None:
        return None
    for member in value.split(","):
        algorithm, sep, encoded = member.strip().partition("=")
        if algorithm.strip().lower() != "sha-256":
            continue
        encoded = encoded.strip()
        if not (sep and len(encoded) >= 2 and encoded[0] == encoded[-1] == ":"):
            break
        try:
            digest = base64.b64decode(encoded[1:-1], validate=True)
        except binascii.Error:
            break
        if len(digest) == 32:
            return digest
        break
    else:
        return None  # only other algorithms: nothing we can check
    raise BadRequest("Repr-Digest must carry sha-256 as a byte sequence, e.g. 'sha-256=:<base64 of 32 bytes>:'")


class _SampleCheck:
    """Checks the data part of a recording as it streams: count and finiteness."""

    def __init__(self, header: NpyHeader, name: str) -> None:
        self._dtype = header.dtype
        self._name = name
        self._itemsize = header.dtype.itemsize
        self._expected = header.data_bytes
        self._pending = bytearray()
        self.received = 0

    def feed(self, data: bytes | memoryview) -> None:
        self.received += len(data)
        if self.received > self._expected:
            raise Unprocessable(
                f"{self._name} is longer than its .npy header declares ({self._expected} data bytes); "
                "expected exactly the array the header describes"
            )
        self._pending += data
        if len(self._pending) >= CHECK_BATCH_BYTES:
            self._check_complete_items()

    def finish(self) -> None:
        if self.received < self._expected:
            raise BadRequest(
                f"{self._name} is truncated: {self.received} data bytes arrived, "
                f"its .npy header declares {self._expected}"
            )
        self._check_complete_items()

    def _check_complete_items(self) -> None:
        usable = len(self._pending) - len(self._pending) % self._itemsize
        samples = np.frombuffer(self._pending, dtype=self._dtype, count=usable // self._itemsize)
        if not _all_finite(samples):
            raise Unprocessable(f"{self._name} holds NaN or infinite samples; expected finite values in tesla")
        del samples  # release the buffer export before resizing
        del self._pending[:usable]


def _all_finite(samples: np.ndarray) -> bool:
    # A float64 sum reads the batch once without a temporary array and is
    # finite whenever every sample is; only a non-finite sum (a NaN or an
    # infinity, or astronomically large values) needs the element-wise check.
    return bool(np.isfinite(np.add.reduce(samples, dtype=np.float64)) or np.isfinite(samples).all())


# Containers that are refused by their first bytes, never opened: an archive
# or a compressed stream can unpack to far more than was sent (a
# decompression bomb), and its members would need limits of their own.
CONTAINER_MAGIC = {
    b"PK\x03\x04": "a zip archive (an .npz file is one)",
    b"PK\x05\x06": "an empty zip archive",
    b"\x89HDF\r\n\x1a\n": "an HDF5 file",
    b"\x1f\x8b": "gzip-compressed",
    b"BZh": "bzip2-compressed",
    b"\xfd7zXZ\x00": "xz-compressed",
    b"\x28\xb5\x2f\xfd": "zstd-compressed",
}


def _refuse_containers(prefix: bytes, target: UploadTarget) -> None:
    for magic, what in CONTAINER_MAGIC.items():
        if prefix.startswith(magic):
            raise UnsupportedMediaType(
                f"{target.name} is {what}; archives and compressed files are not unpacked. "
                "Send the recording as one plain .npy file (numpy.save), one coil per upload"
            )


def _parse_header(prefix: bytes, target: UploadTarget) -> NpyHeader:
    _refuse_containers(prefix, target)
    try:
        header = read_npy_header(io.BytesIO(prefix), name=target.name)
    except SessionError as exc:
        raise Unprocessable(str(exc)) from None
    if header.shape[0] != target.n_channels:
        raise Unprocessable(
            f"{target.name} has {header.shape[0]} channels (rows); device {target.device_id!r} has "
            f"{target.n_channels}: expected shape ({target.n_channels}, n_times)"
        )
    if header.shape[1] < 2:
        raise Unprocessable(f"{target.name} has {header.shape[1]} samples; expected a recording of at least 2")
    return header


async def receive(
    chunks: AsyncIterator[bytes],
    target: UploadTarget,
    store: BlobStore,
    *,
    content_length: int | None,
    repr_digest: str | None,
    max_bytes: int,
) -> StoredBlob:
    """Stream a recording into the blob store, checking it on the way.

    Raises a 4xx :class:`~service.errors.Problem` and keeps nothing if any
    check fails.
    """
    too_large = f"a recording may be at most {max_bytes} bytes (MEGCAL_MAX_UPLOAD_BYTES)"
    if content_length is not None and content_length > max_bytes:
        raise ContentTooLarge(f"{too_large}; Content-Length is {content_length}")
    expected_digest = parse_repr_digest(repr_digest)
    header_window = MAX_HEADER_BYTES + 16
    loop = asyncio.get_running_loop()
    with store.writer() as writer:
        prefix = bytearray()
        check: _SampleCheck | None = None
        received = 0
        # Hashing, writing and the sample check run in a thread, one batch at a time, while
        # the event loop receives the next batch: both sides release the GIL, so they overlap.
        batch = bytearray()
        in_flight: asyncio.Future | None = None
        try:
            async for chunk in chunks:
                received += len(chunk)
                if received > max_bytes:
                    raise ContentTooLarge(too_large)
                if check is not None:
                    batch += chunk
                    if len(batch) >= PIPELINE_BATCH_BYTES:
                        if in_flight is not None:
                            await in_flight
                        in_flight = loop.run_in_executor(None, _consume, writer, check, batch)
                        batch = bytearray()
                    continue
                prefix += chunk
                if len(prefix) >= header_window:
                    check = _start(prefix, target, writer, content_length, max_bytes)
            if check is None:
                check = _start(prefix, target, writer, content_length, max_bytes)
            if in_flight is not None:
                await in_flight
            in_flight = None
            _consume(writer, check, batch)
        finally:
            if in_flight is not None:  # never discard the file under a thread still writing it
                await asyncio.wait([in_flight])
        check.finish()
        if expected_digest is not None and writer.digest() != expected_digest:
            raise BadRequest(
                f"{target.name}: the body's sha-256 is {base64.b64encode(writer.digest()).decode()}, "
                f"Repr-Digest says {base64.b64encode(expected_digest).decode()}; the upload was damaged or mislabelled"
            )
        return await run_in_threadpool(writer.commit)


def _consume(writer, check: _SampleCheck, data: bytearray) -> None:
    writer.write(data)
    check.feed(data)


def _start(prefix: bytearray, target: UploadTarget, writer, content_length: int | None, max_bytes: int) -> _SampleCheck:
    """Validate the header at the start of the body, then hand its remainder on."""
    header = _parse_header(bytes(prefix), target)
    total = header.data_offset + header.data_bytes
    if total > max_bytes:
        raise ContentTooLarge(
            f"{target.name} declares {total} bytes; a recording may be at most {max_bytes} (MEGCAL_MAX_UPLOAD_BYTES)"
        )
    if content_length is not None and content_length != total:
        raise BadRequest(f"Content-Length is {content_length}; the .npy header of {target.name} declares {total} bytes")
    check = _SampleCheck(header, target.name)
    writer.write(prefix)
    check.feed(memoryview(prefix)[header.data_offset :])
    return check


def record(db: Session, target: UploadTarget, blob: StoredBlob, *, actor: str) -> tuple[RecordingReceipt, bool, str | None]:
    """Record a landed blob as the session's recording of its coil.

    Returns the receipt, whether it is the coil's first recording, and the
    blob it replaces (to delete once this is committed).
    """
    _check_open_for_uploads(db, target.session_id)
    outcome = _record(db, target, blob, actor=actor)
    db.commit()
    return outcome


def record_many(
    db: Session, targets: list[UploadTarget], blobs: list[StoredBlob], *, actor: str
) -> list[tuple[RecordingReceipt, bool, str | None]]:
    """Record several coils' blobs (a split session file) in one transaction: all or none."""
    outcomes = []
    if targets:
        _check_open_for_uploads(db, targets[0].session_id)
    for target, blob in zip(targets, blobs, strict=True):
        outcomes.append(_record(db, target, blob, actor=actor))
    db.commit()
    return outcomes


def _record(db: Session, target: UploadTarget, blob: StoredBlob, *, actor: str) -> tuple[RecordingReceipt, bool, str | None]:
    row = db.scalar(
        select(RecordingRow).where(RecordingRow.session_id == target.session_id, RecordingRow.coil == target.coil)
    )
    replaced = row.blob if row is not None else None
    if row is None:
        row = RecordingRow(session_id=target.session_id, coil=target.coil)
        db.add(row)
    row.bytes, row.sha256, row.blob = blob.size, blob.sha256, blob.key
    row.received_at, row.received_by = utcnow(), actor
    audit.record(
        db, actor=actor, action="recording.uploaded", device=target.device_id, subject=target.session_id,
        details={"coil": target.coil, "bytes": blob.size, "sha256": blob.sha256, "replaced": replaced is not None},
    )
    return RecordingReceipt(coil=target.coil, bytes=blob.size, sha256=blob.sha256), replaced is None, replaced
