from __future__ import annotations

import base64

from typing import Annotated

from fastapi import APIRouter, Path, Request
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from ..auth.dependencies import Caller
from ..auth.permissions import V1
from ..bodies import JSON_BODY
from ..dependencies import AppSettings, ReadDB, Store, WriteDB
from ..errors import BadRequest
from . import service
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
    """Stream one coil's ``.npy`` recording in; it is checked before it is kept."""
    target = await run_in_threadpool(service.upload_target, read_db, session_id, coil)
    await run_in_threadpool(read_db.close)  # hold no transaction while the body streams in
    blob = await service.receive(
        request.stream(),
        target,
        store,
        content_length=_content_length(request),
        repr_digest=request.headers.get("repr-digest"),
        max_bytes=settings.max_upload_bytes,
    )
    try:
        receipt, first, replaced = await run_in_threadpool(service.record, db, target, blob, actor=caller.name)
    except BaseException:
        store.delete(blob.key)
        raise
    if replaced is not None:
        store.delete(replaced)
    digest = base64.b64encode(bytes.fromhex(receipt.sha256)).decode()
    return JSONResponse(
        receipt.model_dump(), status_code=201 if first else 200, headers={"Repr-Digest": f"sha-256=:{digest}:"}
    )


def _content_length(request: Request) -> int | None:
    value = request.headers.get("content-length")
    if value is None:
        return None
    if not value.isdigit():
        raise BadRequest(f"Content-Length must be a whole number of bytes; got {value!r}")
    return int(value)
