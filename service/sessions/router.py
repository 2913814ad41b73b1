from __future__ import annotations

import base64
from typing import Annotated

from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from ..auth.dependencies import Caller
from ..auth.permissions import V1
from ..bodies import JSON_BODY
from ..dependencies import AppSettings, ReadDB, Store, WriteDB
from .. import fif_cage
from ..errors import BadRequest
from . import fif, service
from .schemas import RecordingReceipt, SessionCreate, SessionOut

router = APIRouter(prefix=V1, tags=["sessions"])


@router.post("/devices/{device_id}/sessions", status_code=201, **JSON_BODY)
def register_session(device_id: str, body: SessionCreate, db: WriteDB, caller: Caller) -> SessionOut:
    return service.register(db, device_id, body, actor=caller.name)


@router.get("/sessions/{session_id}")
def get_session(session_id: str, db: ReadDB) -> SessionOut:
    return service.describe(db, session_id)


@router.put(
    "/sessions/{session_id}/recordings/{coil}",
    response_model=RecordingReceipt,
    responses={201: {"description": "The coil's first recording"}, 200: {"description": "A replaced recording"}},
    openapi_extra={"requestBody": {"required": True, "content": {"application/octet-stream": {}}}},
)
async def put_recording(
    session_id: str,
    coil: Annotated[int, Path(ge=0, le=1023, description="The coil's index in the calibrator, from 0.")],
    request: Request,
    read_db: ReadDB,
    db: WriteDB,
    store: Store,
    settings: AppSettings,
    caller: Caller,
) -> JSONResponse:
    """Stream one coil's recording in, ``.npy`` or FIF raw (told apart by content); it is checked before it is kept.

    A FIF body is stored as the ``.npy`` of the device's channels; the
    receipt describes that stored recording, plus ``source_bytes`` and
    ``source_sha256`` of the FIF body received.
    """
    target = await run_in_threadpool(service.upload_target, read_db, session_id, coil)
    await run_in_threadpool(read_db.close)  # hold no transaction while the body streams in
    head, body = await fif.sniff(request.stream())
    if fif.is_fif_body(head):
        return await _put_fif(target, body, request, read_db, db, store, settings, caller)
    blob = await service.receive(
        body,
        target,
        store,
        content_length=_content_length(request),
        repr_digest=request.headers.get("repr-digest"),
        max_bytes=settings.max_upload_bytes,
    )
    receipt, first = await _record(db, target, blob, store, caller)
    digest = base64.b64encode(bytes.fromhex(receipt.sha256)).decode()
    return JSONResponse(
        receipt.model_dump(), status_code=201 if first else 200, headers={"Repr-Digest": f"sha-256=:{digest}:"}
    )


async def _record(db, target, blob, store, caller):
    """Record a landed blob; on failure remove it, on success remove the blob it replaces."""
    try:
        receipt, first, replaced = await run_in_threadpool(service.record, db, target, blob, actor=caller.name)
    except BaseException:
        store.delete(blob.key)
        raise
    if replaced is not None:
        store.delete(replaced)
    return receipt, first


async def _put_fif(target, body, request, read_db, db, store, settings, caller) -> JSONResponse:
    fif_target = await run_in_threadpool(fif.fif_target, read_db, target.session_id)
    await run_in_threadpool(read_db.close)
    path, size, sha256 = await fif.spool(
        body, store, max_bytes=settings.max_upload_bytes, content_length=_content_length(request),
        repr_digest=request.headers.get("repr-digest"), name=target.name,
    )
    try:
        blob = await run_in_threadpool(
            fif_cage.convert, store, fif_cage.CageLimits.from_settings(settings), target.name, fif.convert_one, path,
            fif_target, target.coil, max_bytes=settings.max_upload_bytes,
        )
    finally:
        fif.discard(path)
    receipt, first = await _record(db, target, blob, store, caller)
    content = receipt.model_dump() | {"format": "fif", "source_bytes": size, "source_sha256": sha256}
    return JSONResponse(content, status_code=201 if first else 200)


@router.post(
    "/sessions/{session_id}/recordings",
    status_code=201,
    openapi_extra={"requestBody": {"required": True, "content": {"application/octet-stream": {}}}},
)
async def post_session_recording(
    session_id: str,
    request: Request,
    read_db: ReadDB,
    db: WriteDB,
    store: Store,
    settings: AppSettings,
    caller: Caller,
    trigger: Annotated[str, Query(min_length=1, max_length=64, description="The trigger channel, e.g. STI101")],
) -> JSONResponse:
    """Take one continuous FIF raw file of the whole session and split it into per-coil recordings.

    The channel named by ``trigger`` holds ``k + 1`` while coil ``k`` is
    driven; each coil's run becomes its recording (``t = 0`` at the run's
    first sample), stored as every other recording is, replacing any before.
    The file may be as large as all the per-coil uploads together
    (``n_coils * MEGCAL_MAX_UPLOAD_BYTES``).
    """
    fif_target = await run_in_threadpool(fif.fif_target, read_db, session_id)
    await run_in_threadpool(read_db.close)
    head, body = await fif.sniff(request.stream())
    if not fif.is_fif_body(head):
        raise fif.UnsupportedMediaType("a whole session is taken as one FIF raw file; this body is not FIF")
    path, size, sha256 = await fif.spool(
        body, store, max_bytes=settings.max_upload_bytes * fif_target.n_coils, content_length=_content_length(request),
        repr_digest=request.headers.get("repr-digest"), name="the session file",
    )
    try:
        blobs = await run_in_threadpool(
            fif_cage.convert, store, fif_cage.CageLimits.from_settings(settings), "the session file", fif.convert_split,
            path, fif_target, trigger, max_bytes=settings.max_upload_bytes,
        )
    finally:
        fif.discard(path)
    targets = [
        service.UploadTarget(session_id, fif_target.device.id, k, len(fif_target.device.channels)) for k in range(len(blobs))
    ]
    try:
        outcome = await run_in_threadpool(service.record_many, db, targets, blobs, actor=caller.name)
    except BaseException:
        for blob in blobs:
            store.delete(blob.key)
        raise
    for _, _, replaced in outcome:
        if replaced is not None:
            store.delete(replaced)
    content = {
        "session": session_id,
        "trigger": trigger,
        "source_bytes": size,
        "source_sha256": sha256,
        "recordings": [receipt.model_dump() | {"format": "fif"} for receipt, _, _ in outcome],
    }
    return JSONResponse(content, status_code=201)


def _content_length(request: Request) -> int | None:
    value = request.headers.get("content-length")
    if value is None:
        return None
    if not value.isdigit():
        raise BadRequest(f"Content-Length must be a whole number of bytes; got {value!r}")
    return int(value)
