"""The uploads room: one unit of work for every upload kind, above the domains it records into.

Every upload (an ``.npy`` recording of one coil, a FIF recording of one coil,
one FIF file of a whole session, a device's FIF file) goes the same way::

    receive  -> the body streams in, bounded by MEGCAL_MAX_UPLOAD_BYTES, hashed,
                checked against Content-Length and Repr-Digest
    validate -> .npy: header and every sample as they stream; FIF: spooled to a
                private directory, then opened with MNE in the FIF cage
                (service/fif_cage.py: a child under a memory and time limit)
    land     -> a blob in the store (storage.py: fsynced, atomically renamed);
                a FIF's blobs are written by the caged child into the spool and
                adopted into the store by this process once the child succeeded
    stats    -> in the same pass, the lock-in's statistics for the session's design
                (megcal_core.lockin.Accumulator), stored beside the blob
    record   -> one write transaction in the sessions room: the re-upload rules
                below, the recording row, the audit record
    clean up -> on any failure every blob this upload landed is deleted; on
                success the blobs it replaced are: written once, in _landed()

Re-uploading a coil (issue: a mislabelled coil must not go unnoticed): the
same bytes again are an idempotent 200 that changes nothing; different bytes
are a 409 naming both sha256 unless the client says ``?replace=true`` or
sends ``If-Match: "<current sha256>"`` (a stale If-Match is a 412). The
audit keeps the replaced hash. The rule is checked in the record step, under
the session's row lock (PostgreSQL) or SQLite's write lock, so of two
concurrent PUTs of one coil exactly one wins and the other gets the 409.

A FIF body is told from an ``.npy`` one by its first bytes (the FIFF file-id
tag), never by a name. Unlike an ``.npy``, a FIF file cannot be checked as
it streams (its directory may sit at the end), so it is first spooled to a
private temporary directory, then opened with MNE (``preload=False``). Its
MEG channels are matched to the device by name and its sampling frequency
to the session's; the device's channels are copied, chunk by chunk and in
device order, into an ``.npy`` blob (float64, Fortran order so that chunks of
time are written in sequence): the worker reads one kind of file for every
upload, and MNE never runs in the worker, nor in the API's own process. A
conversion whose ``.npy`` would pass MEGCAL_MAX_UPLOAD_BYTES (data skips make
a few bytes stand for 10^12 samples) is refused before a sample is copied.
Gzip-compressed FIF is refused with a 415: decompressing it would be
unbounded work for a few bytes sent.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import hashlib
import io
import logging
import shutil
from collections.abc import AsyncIterator, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from megcal_core.contract import Device, check_resolved
from megcal_core.contract import Session as ContractSession
from megcal_core.errors import SessionError
from megcal_core.fif import FIF_MAGIC, GZIP_MAGIC, MissingChannelsError, is_fif, open_fif_recording, split_fif_session
from megcal_core.io import MAX_HEADER_BYTES, NpyHeader, open_recording, read_npy_header
from megcal_core.lockin import Accumulator, RecordingStatistics, recording_drives, session_line_frequencies

from . import fif_cage
from .devices import fif as device_fif
from .devices.service import get_row as get_device_row
from .exceptions import BadRequest, Conflict, ContentTooLarge, NotFound, PreconditionFailed, Unprocessable, UnsupportedMediaType
from .jobs import service as jobs
from .sessions import repository as session_recordings
from .sessions import service as sessions
from .sessions.schemas import RecordingReceipt
from .storage import BlobStore, StoredBlob, full_disk_is_507

log = logging.getLogger("megcal.uploads")

# Samples are checked in batches of about this many bytes: large enough that
# numpy's per-call cost vanishes, small enough to keep memory flat.
CHECK_BATCH_BYTES = 1 << 20
PIPELINE_BATCH_BYTES = 4 << 20  # bytes handed to the writing thread at a time


@dataclass(frozen=True)
class Body:
    """An upload's body as it arrives, with what its headers say about it."""

    chunks: AsyncIterator[bytes]
    content_length: int | None = None
    repr_digest: str | None = None


@dataclass(frozen=True)
class Replacement:
    """What the client said about replacing a coil's recording that is there already."""

    replace: bool = False
    if_match: str | None = None


@dataclass(frozen=True)
class Landed:
    """One coil's recording after the record step."""

    receipt: RecordingReceipt
    first: bool  # the coil had no recording before
    replaced: str | None = None  # the blob it replaced, deleted once committed
    unchanged: bool = False  # the same bytes as the coil's recording: nothing was recorded


def _check_open(db: Session, session_id: str) -> None:
    job = jobs.locking_job(db, session_id)
    if job is not None:
        raise Conflict(
            f"session {session_id!r} takes no more recordings: calibration job {job} has started "
            "(uploads are accepted until a session is calibrated; a failed or cancelled job reopens it)"
        )


# --------------------------------------------------------------------------
# Receive and validate: an .npy recording, as it streams


@dataclass(frozen=True)
class UploadTarget:
    """Where a recording goes and what it must look like.

    ``coil`` is the index of the recording's block in the session's design
    (coil by coil: the coil's); ``frequencies`` (Hz) are the block's drive
    frequencies, which the recording's length at ``sfreq`` (Hz) must resolve.
    """

    session_id: str
    device_id: str
    coil: int
    n_channels: int
    design: tuple | None = None  # (sfreq, drives, line frequencies) of the lock-in's statistics
    sfreq: float | None = None
    frequencies: tuple[float, ...] = ()
    what: str = "coil"

    @property
    def name(self) -> str:
        return f"{self.what} {self.coil}"


def statistics_design(session: ContractSession, index: int, file_line: float | None = None) -> tuple | None:
    """What recording ``index`` of a session is demodulated with: (sfreq, drives, line frequencies);
    None for a recording the design has no place for (refused elsewhere)."""
    if session.multiplexed and not 0 <= index < len(session.blocks):
        return None
    return (session.sfreq, recording_drives(session, index), session_line_frequencies(session, file_line))


def upload_target(db: Session, session_id: str, coil: int) -> UploadTarget:
    """Check that the session exists, has this block (coil by coil: this coil) and still takes uploads."""
    row = sessions.get_row(db, session_id)
    blocks, what = sessions.design(db, row), sessions.recording_word(row)
    if not 0 <= coil < len(blocks):
        if what == "coil":
            raise NotFound(f"calibrator {row.calibrator_id!r} has coils 0..{len(blocks) - 1}; there is no coil {coil}")
        raise NotFound(
            f"session {session_id!r} has blocks 0..{len(blocks) - 1}, one recording each; there is no block {coil}"
        )
    _check_open(db, session_id)
    session = sessions.contract_session(row)
    return UploadTarget(
        session_id, row.device_id, coil, get_device_row(db, row.device_id).n_channels,
        design=statistics_design(session, coil), sfreq=session.sfreq, frequencies=tuple(blocks[coil].frequencies), what=what,
    )


def check_length(n_times: int, sfreq: float, frequencies, name: str) -> None:
    """Refuse a recording too short to resolve its block's drive frequencies (the contract's rule, from its own length)."""
    duration = n_times / sfreq
    try:
        check_resolved(frequencies, duration, what=name)
    except ValueError as exc:
        raise Unprocessable(f"{name} is {n_times} samples long ({duration:g} s at {sfreq:g} Hz): {exc}") from None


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


def _size_limit(what: str, max_bytes: int, content_length: int | None) -> str:
    """The refusal of a body longer than ``max_bytes``; raised at once when its Content-Length says so."""
    too_large = f"{what} may be at most {max_bytes} bytes (MEGCAL_MAX_UPLOAD_BYTES)"
    if content_length is not None and content_length > max_bytes:
        raise ContentTooLarge(f"{too_large}; Content-Length is {content_length}")
    return too_large


def _check_digest(name: str, digest: bytes, expected: bytes | None) -> None:
    """Refuse a body whose sha-256 ``digest`` is not the one its Repr-Digest gave (``expected``)."""
    if expected is not None and digest != expected:
        raise BadRequest(
            f"{name}: the body's sha-256 is {base64.b64encode(digest).decode()}, "
            f"Repr-Digest says {base64.b64encode(expected).decode()}; the upload was damaged or mislabelled"
        )


class _SampleCheck:
    """Checks the data part of a recording as it streams: count and finiteness."""

    def __init__(self, header: NpyHeader, name: str) -> None:
        self._dtype = header.dtype
        self._name = name
        self._itemsize = header.dtype.itemsize
        self._expected = header.data_bytes
        self._pending = bytearray()
        self.received = 0
        self.statistics: _StatisticsFeed | None = None  # fed the same bytes, when the design is known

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
        if self.statistics is not None:
            self.statistics.feed(data)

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


class _StatisticsFeed:
    """Sums a recording's lock-in statistics from the bytes of its samples as they stream in.

    A C-order ``.npy`` arrives channel by channel, so whole rows are handed
    on; a Fortran-order one time sample by time sample. Whatever the
    statistics cannot take (a recording too short for the design, a NaN that
    the sample check refuses anyway) leaves the recording without statistics,
    to be demodulated from its blob as before; it never fails the upload.
    """

    def __init__(self, header: NpyHeader, design: tuple, name: str) -> None:
        self._name, self._dtype, self._fortran = name, header.dtype, header.fortran_order
        self._shape = header.shape
        self._unit = (header.shape[0] if self._fortran else header.shape[1]) * header.dtype.itemsize
        self._pending = bytearray()
        self._acc = _accumulator(design, header.shape, "float32" if header.dtype.itemsize == 4 else "float64", name)

    def feed(self, data: bytes | memoryview) -> None:
        if self._acc is not None:
            self._pending += data
            self._flush(max(CHECK_BATCH_BYTES, self._unit))

    def _flush(self, at_least: int) -> None:
        usable = len(self._pending) - len(self._pending) % self._unit
        if usable < at_least:
            return
        samples = np.frombuffer(self._pending, dtype=self._dtype, count=usable // self._dtype.itemsize)
        try:
            if self._fortran:
                self._acc.update(samples.reshape(-1, self._shape[0]).T)
            else:
                self._acc.update_channels(samples.reshape(-1, self._shape[1]))
        except ValueError as exc:  # a NaN among them: the sample check says so
            log.info("%s: no lock-in statistics at upload: %s", self._name, exc)
            self._acc = None
        del samples  # release the buffer export before resizing
        del self._pending[:usable]

    def finish(self) -> RecordingStatistics | None:
        """The statistics, once every sample was fed; None when there are none."""
        if self._acc is not None:
            self._flush(1)  # the last whole rows, fewer than a batch
        if self._acc is None:
            return None
        try:
            return self._acc.finish()
        except ValueError as exc:
            log.info("%s: no lock-in statistics at upload: %s", self._name, exc)
            return None


def _accumulator(design: tuple, shape: tuple[int, int], dtype: str, name: str, *, line_frequency: float | None = None) -> Accumulator | None:
    """The lock-in's accumulator for a recording of this design (sfreq, drives, line frequencies), or None,
    logged, when the design cannot be accumulated: the upload goes on without statistics."""
    sfreq, drives, lines = design
    try:
        return Accumulator(sfreq, *shape, drives, line_frequencies=lines, dtype=dtype, line_frequency=line_frequency)
    except ValueError as exc:
        log.info("%s: no lock-in statistics at upload: %s", name, exc)
        return None


# A 31-drive 10 s block's statistics are 1.6x its float32 samples; a coil's, a few percent.
STATISTICS_MAX_RATIO = 4


def _land_statistics(store: BlobStore, blob: StoredBlob, stats: RecordingStatistics | None) -> None:
    """Store a landed blob's statistics beside it, with the one more pass a narrowband line found needs.

    That pass runs here, before the upload answers, over the blob just
    written (still in the page cache): 14 ms for a 306-channel 10 s float32
    coil, 70 ms for a block of 31 drives. Queued instead, it would race the
    calibrate a client may send the moment the last upload answers, and a
    lock-in given pending statistics demodulates the whole blob again.

    Not when they would outweigh the samples more than ``STATISTICS_MAX_RATIO``
    times: reading them costs milliseconds where demodulating the blob again
    costs ~0.2 s of CPU per 3 M samples, so they are worth some disk, but not
    unbounded disk.
    """
    if stats is None or stats.nbytes > STATISTICS_MAX_RATIO * blob.size:
        return
    if stats.pending_lines:
        stats = stats.completed(open_recording(store.path(blob.key)))
    store.save_statistics(blob.key, stats)


def _all_finite(samples: np.ndarray) -> bool:
    # A float64 sum reads the batch once without a temporary array and is
    # finite whenever every sample is; only a non-finite sum (a NaN or an
    # infinity, or astronomically large values) needs the element-wise check.
    return bool(np.isfinite(np.add.reduce(samples, axis=None, dtype=np.float64)) or np.isfinite(samples).all())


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
    if target.sfreq is not None:
        check_length(header.shape[1], target.sfreq, target.frequencies, target.name)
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
    too_large = _size_limit("a recording", max_bytes, content_length)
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
        _check_digest(target.name, writer.digest(), expected_digest)
        blob = await run_in_threadpool(writer.commit)
    feed = check.statistics
    try:
        await run_in_threadpool(lambda: _land_statistics(store, blob, feed.finish() if feed is not None else None))
    except BaseException:
        store.delete(blob.key)
        raise
    return blob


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
    if target.design is not None:
        check.statistics = _StatisticsFeed(header, target.design, target.name)
    writer.write(prefix)
    check.feed(memoryview(prefix)[header.data_offset :])
    return check




# --------------------------------------------------------------------------
# Receive and validate: a FIF body, spooled, then opened with MNE


SNIFF_BYTES = 8
CONVERT_CHUNK_SAMPLES = 16384


@dataclass(frozen=True)
class SessionTarget:
    """What a FIF upload of a session must match: ``frequencies`` (Hz) are each block's, in design order."""

    session_id: str
    device: Device
    sfreq: float
    frequencies: tuple[tuple[float, ...], ...]
    what: str = "coil"
    session: ContractSession | None = None  # its design, for the lock-in's statistics

    @property
    def n_recordings(self) -> int:
        """How many recordings the session has: one per block (coil by coil: per coil)."""
        return len(self.frequencies)


def session_target(db: Session, session_id: str) -> SessionTarget:
    """The session's device, sampling frequency and design; refuses a session that takes no uploads."""
    row = sessions.get_row(db, session_id)
    _check_open(db, session_id)
    device = Device.model_validate_json(get_device_row(db, row.device_id).document)
    session = sessions.contract_session(row)
    frequencies = tuple(tuple(b.frequencies) for b in sessions.design(db, row))
    return SessionTarget(session_id, device, session.sfreq, frequencies, sessions.recording_word(row), session)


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


async def spool(body: Body, store: BlobStore, *, max_bytes: int, name: str) -> tuple[Path, int, str]:
    """Stream a body into ``<tmp>/fif-*/upload_raw.fif``; returns (path, bytes, sha256 hex).

    The file lives alone in a fresh directory, so a split-file reference in
    it finds nothing beside it; the caller removes the directory (_spooled).
    """
    content_length = body.content_length
    too_large = _size_limit(name, max_bytes, content_length)
    expected = parse_repr_digest(body.repr_digest)
    directory = fif_cage.spool_directory(store)  # named after this process, for the sweep at startup
    path = directory / "upload_raw.fif"
    sha, size = hashlib.sha256(), 0
    try:
        with full_disk_is_507(), path.open("wb") as f:
            async for chunk in body.chunks:
                size += len(chunk)
                if size > max_bytes:
                    raise ContentTooLarge(too_large)
                sha.update(chunk)
                f.write(chunk)
        if content_length is not None and size != content_length:
            raise BadRequest(f"{name}: {size} bytes arrived; Content-Length says {content_length}")
        _check_digest(name, sha.digest(), expected)
    except BaseException:
        shutil.rmtree(directory, ignore_errors=True)
        raise
    return path, size, sha.hexdigest()


def convert_one(path: Path, target: SessionTarget, coil: int, store: BlobStore, *, max_bytes: int) -> StoredBlob:
    """Check one block's (coil's) FIF file and store the device's channels as an ``.npy`` blob (run caged)."""
    name = f"{target.what} {coil}"
    try:
        recording = open_fif_recording(path, target.device, sfreq=target.sfreq, name=name)
    except MissingChannelsError as exc:
        raise Unprocessable(str(exc), missing=exc.missing) from None
    except SessionError as exc:
        raise Unprocessable(str(exc).replace("upload_raw.fif", name)) from None
    check_length(recording.shape[1], target.sfreq, target.frequencies[coil], name)
    return _store_npy(recording, store, name, max_bytes, _fif_design(target, coil, recording))


def _fif_design(target: SessionTarget, index: int, recording) -> tuple | None:
    """The statistics' design for a FIF recording, which may name the line frequency itself."""
    if target.session is None:
        return None
    return statistics_design(target.session, index, getattr(recording, "line_frequency", None))


def convert_split(path: Path, target: SessionTarget, trigger: str, store: BlobStore, *, max_bytes: int) -> list[StoredBlob]:
    """Split one continuous FIF file by its trigger channel into one ``.npy`` blob per coil (run caged).

    ``store`` is the upload's spool: what a failure leaves there goes with it.
    """
    try:
        recordings = split_fif_session(path, target.device, target.n_recordings, trigger, sfreq=target.sfreq)
    except MissingChannelsError as exc:
        raise Unprocessable(str(exc).replace("upload_raw.fif", "the session file"), missing=exc.missing) from None
    except SessionError as exc:
        raise Unprocessable(str(exc).replace("upload_raw.fif", "the session file")) from None
    names = [f"{target.what} {k}" for k in range(len(recordings))]
    for recording, frequencies, name in zip(recordings, target.frequencies, names):
        check_length(recording.shape[1], target.sfreq, frequencies, name)
    return [
        _store_npy(recording, store, name, max_bytes, _fif_design(target, k, recording))
        for k, (recording, name) in enumerate(zip(recordings, names))
    ]


def _store_npy(recording, store: BlobStore, name: str, max_bytes: int, design: tuple | None = None) -> StoredBlob:
    """Copy a FIF recording into an ``.npy`` blob, and its lock-in statistics beside it in the same pass."""
    n_ch, n_times = recording.shape
    acc = None if design is None else _accumulator(
        design, recording.shape, "float64", name, line_frequency=getattr(recording, "line_frequency", None)
    )
    with store.writer() as writer:
        np.lib.format.write_array_header_1_0(
            writer, {"descr": np.lib.format.dtype_to_descr(np.dtype("<f8")), "fortran_order": True, "shape": (n_ch, n_times)}
        )
        fif_cage.check_converted_size(writer.size + n_ch * n_times * 8, (n_ch, n_times), name, max_bytes)
        for start in range(0, n_times, CONVERT_CHUNK_SAMPLES):
            block = recording[:, start : min(start + CONVERT_CHUNK_SAMPLES, n_times)]
            if not _all_finite(block):
                raise Unprocessable(f"{name} holds NaN or infinite samples; expected finite values in tesla")
            # Fortran order of (n_ch, n) is C order of its transpose: time-major
            writer.write(np.ascontiguousarray(block.T, dtype="<f8").tobytes())
            if acc is not None:
                acc.update(block)
        blob = writer.commit()
    _land_statistics(store, blob, acc.finish() if acc is not None else None)
    return blob


# --------------------------------------------------------------------------
# Record: the re-upload rules, in the sessions room's transaction


def _current_tags(if_match: str) -> list[str]:
    return [t.strip().removeprefix("W/").strip('"') for t in if_match.split(",")]


def _check_replacement(target: UploadTarget, current: str | None, new: str, rule: Replacement) -> None:
    """Refuse to put ``new`` over ``current`` (sha256 hex) unless the client asked for it."""
    if rule.if_match is not None:
        tags = _current_tags(rule.if_match)
        if not (current is not None and ("*" in tags or current in tags)):
            now = f'its recording is sha256 "{current}"' if current else "it has no recording yet"
            raise PreconditionFailed(
                f"If-Match {rule.if_match} does not match {target.name} of session {target.session_id!r}: {now}; "
                "fetch the session again and decide anew"
            )
    elif current is not None and not rule.replace:
        raise Conflict(
            f"{target.name} of session {target.session_id!r} has a recording already, sha256 {current}; "
            f"this body differs, sha256 {new}. To replace it, repeat the upload with ?replace=true "
            f'or If-Match: "{current}"',
            current_sha256=current, sha256=new,
        )


def _record_coil(db: Session, target: UploadTarget, blob: StoredBlob, rule: Replacement, *, actor: str) -> Landed:
    receipt = RecordingReceipt(coil=target.coil, bytes=blob.size, sha256=blob.sha256)
    current = session_recordings.recording(db, target.session_id, target.coil)
    if current is not None and current.sha256 == blob.sha256:
        return Landed(receipt, first=False, replaced=blob.key, unchanged=True)  # the new copy is the one to delete
    _check_replacement(target, current.sha256 if current else None, blob.sha256, rule)
    replaced = sessions.save_recording(
        db, target.session_id, target.device_id, target.coil, blob, actor=actor
    )
    return Landed(receipt, first=current is None, replaced=replaced)


def record(db: Session, targets: list[UploadTarget], blobs: list[StoredBlob], rule: Replacement, *, actor: str) -> list[Landed]:
    """Record landed blobs as their coils' recordings in one transaction: all or none."""
    if targets:
        sessions.lock(db, targets[0].session_id)  # concurrent uploads to one session record one at a time
        _check_open(db, targets[0].session_id)
    landed = [_record_coil(db, t, b, rule, actor=actor) for t, b in zip(targets, blobs, strict=True)]
    db.commit()
    return landed


# --------------------------------------------------------------------------
# Clean up: written once, for every upload kind


@contextmanager
def _landed(store: BlobStore) -> Iterator[list[StoredBlob]]:
    """Collect the blobs an upload lands; should anything after fail, delete every one of them."""
    blobs: list[StoredBlob] = []
    try:
        yield blobs
    except BaseException:
        for blob in blobs:
            store.delete(blob.key)
        raise


def _delete_replaced(store: BlobStore, landed: list[Landed]) -> None:
    """After the commit, and outside _landed: the blobs just recorded must survive a failure here."""
    for outcome in landed:
        if outcome.replaced is not None:
            store.delete(outcome.replaced)


def _land_caged(
    cage: fif_cage.CageLimits, what: str, convert, path: Path, store: BlobStore, blobs: list[StoredBlob], *args,
    max_bytes: int,
) -> None:
    """Land a FIF's conversion: run caged, it writes into the spool beside ``path``; its blobs are adopted here.

    Each adopted blob joins ``blobs`` (_landed's list) at once, so that a
    failure part way through, or in the record step, removes every one: a
    session file's recordings land all or none.
    """
    spool = BlobStore(path.parent)
    result = fif_cage.run(cage, what, convert, path, *args, spool, max_bytes=max_bytes)
    for blob in result if isinstance(result, list) else [result]:
        store.adopt(spool.path(blob.key), blob)
        blobs.append(blob)


@contextmanager
def _spooled(path: Path) -> Iterator[Path]:
    try:
        yield path
    finally:
        shutil.rmtree(path.parent, ignore_errors=True)


# --------------------------------------------------------------------------
# The units of work


async def put_recording(
    read_db: Session, db: Session, store: BlobStore, session_id: str, coil: int, body: Body,
    rule: Replacement, *, max_bytes: int, cage: fif_cage.CageLimits, actor: str,
) -> tuple[Landed, dict | None]:
    """One coil's recording, ``.npy`` or FIF: returns how it landed and, for FIF, the source body's size and hash."""
    target = await run_in_threadpool(upload_target, read_db, session_id, coil)
    await run_in_threadpool(read_db.close)  # hold no transaction while the body streams in
    head, chunks = await sniff(body.chunks)
    body, fif_target = Body(chunks, body.content_length, body.repr_digest), None
    if is_fif_body(head):
        fif_target = await run_in_threadpool(session_target, read_db, session_id)
        await run_in_threadpool(read_db.close)
    with _landed(store) as blobs:
        source = None
        if fif_target is None:
            blobs.append(await receive(body.chunks, target, store, content_length=body.content_length,
                                       repr_digest=body.repr_digest, max_bytes=max_bytes))
        else:
            path, size, sha256 = await spool(body, store, max_bytes=max_bytes, name=target.name)
            with _spooled(path):
                await run_in_threadpool(
                    _land_caged, cage, target.name, convert_one, path, store, blobs, fif_target, coil, max_bytes=max_bytes
                )
            source = {"format": "fif", "source_bytes": size, "source_sha256": sha256}
        landed = await run_in_threadpool(record, db, [target], blobs, rule, actor=actor)
    _delete_replaced(store, landed)
    return landed[0], source


async def put_session_file(
    read_db: Session, db: Session, store: BlobStore, session_id: str, trigger: str, body: Body,
    rule: Replacement, *, max_bytes: int, cage: fif_cage.CageLimits, actor: str,
) -> dict:
    """One FIF file of a whole session, split by its trigger channel into every coil's recording."""
    target = await run_in_threadpool(session_target, read_db, session_id)
    await run_in_threadpool(read_db.close)
    head, chunks = await sniff(body.chunks)
    if not is_fif_body(head):
        raise UnsupportedMediaType("a whole session is taken as one FIF raw file; this body is not FIF")
    path, size, sha256 = await spool(
        Body(chunks, body.content_length, body.repr_digest), store,
        max_bytes=max_bytes * target.n_recordings, name="the session file",
    )
    with _landed(store) as blobs:
        with _spooled(path):
            await run_in_threadpool(
                _land_caged, cage, "the session file", convert_split, path, store, blobs, target, trigger,
                max_bytes=max_bytes,
            )
        targets = [UploadTarget(session_id, target.device.id, k, len(target.device.channels), what=target.what)
                   for k in range(len(blobs))]
        landed = await run_in_threadpool(record, db, targets, blobs, rule, actor=actor)
    _delete_replaced(store, landed)
    return {
        "session": session_id,
        "trigger": trigger,
        "source_bytes": size,
        "source_sha256": sha256,
        "recordings": [outcome.receipt.model_dump() | {"format": "fif"} for outcome in landed],
    }


async def device_from_fif(store: BlobStore, chunks: AsyncIterator[bytes], *, device_id: str, name: str,
                          max_bytes: int, content_length: int | None, cage: fif_cage.CageLimits) -> Device:
    """A device's FIF file: spooled, its measurement info read caged (never its samples); nothing is landed."""
    what = "the device file"
    path, _, _ = await spool(Body(chunks, content_length), store, max_bytes=max_bytes, name=what)
    with _spooled(path):
        return await run_in_threadpool(fif_cage.run, cage, what, device_fif.device_from_file, path, device_id, name)
