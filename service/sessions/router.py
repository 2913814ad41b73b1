"""The sessions room's edge: registering a session, and its uploads (the work is service/uploads.py)."""

from __future__ import annotations

import base64
from typing import Annotated

from fastapi import APIRouter, Header, Path, Query, Request
from fastapi.responses import JSONResponse

from ..auth.dependencies import Caller
from ..auth.permissions import V1
from ..bodies import JSON_BODY
from ..dependencies import AppSettings, ReadDB, Store, WriteDB
from ..errors import BadRequest
from ..fif_cage import CageLimits
from .. import uploads
from . import service
from .schemas import RecordingReceipt, SessionCreate, SessionOut

router = APIRouter(prefix=V1, tags=["sessions"])


@router.post("/devices/{device_id}/sessions", status_code=201, **JSON_BODY)
def register_session(device_id: str, body: SessionCreate, db: WriteDB, caller: Caller) -> SessionOut:
    return SessionOut.from_domain(service.register(db, device_id, body, actor=caller.name), {})


@router.get("/sessions/{session_id}")
def get_session(session_id: str, db: ReadDB) -> SessionOut:
    return SessionOut.from_domain(service.get_row(db, session_id), service.recordings(db, session_id))


def _body(request: Request) -> uploads.Body:
    return uploads.Body(request.stream(), _content_length(request), request.headers.get("repr-digest"))


REPLACE = Query(description="Replace a recording of different content that is there already (else a 409).")


@router.put(
    "/sessions/{session_id}/recordings/{coil}",
    response_model=RecordingReceipt,
    responses={
        201: {"description": "The coil's first recording"},
        200: {"description": "A replaced recording, or the same bytes again (nothing changed)"},
    },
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
    replace: Annotated[bool, REPLACE] = False,
    if_match: Annotated[str | None, Header(description='Replace only the recording of this sha256 ("<hex>").')] = None,
) -> JSONResponse:
    """Stream one coil's recording in, ``.npy`` or FIF raw (told apart by content); it is checked before it is kept.

    A FIF body is stored as the ``.npy`` of the device's channels; the
    receipt describes that stored recording, plus ``source_bytes`` and
    ``source_sha256`` of the FIF body received. A coil that has a recording
    of other content already is a 409 unless ``?replace=true`` or
    ``If-Match: "<its sha256>"``; the same bytes again are a 200.
    """
    landed, source = await uploads.put_recording(
        read_db, db, store, session_id, coil, _body(request), uploads.Replacement(replace, if_match),
        max_bytes=settings.max_upload_bytes, cage=CageLimits.from_settings(settings), actor=caller.name,
    )
    receipt = landed.receipt
    headers = {"ETag": f'"{receipt.sha256}"'}
    if source is None:
        headers["Repr-Digest"] = f"sha-256=:{base64.b64encode(bytes.fromhex(receipt.sha256)).decode()}:"
    return JSONResponse(
        receipt.model_dump() | (source or {}), status_code=201 if landed.first else 200, headers=headers
    )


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
    replace: Annotated[bool, REPLACE] = False,
) -> JSONResponse:
    """Take one continuous FIF raw file of the whole session and split it into per-coil recordings.

    The channel named by ``trigger`` holds ``k + 1`` while coil ``k`` is
    driven; each coil's run becomes its recording (``t = 0`` at the run's
    first sample), stored as every other recording is. A coil whose
    recording differs from the one there already is a 409 (nothing is kept)
    unless ``?replace=true``. The file may be as large as all the per-coil
    uploads together (``n_coils * MEGCAL_MAX_UPLOAD_BYTES``).
    """
    content = await uploads.put_session_file(
        read_db, db, store, session_id, trigger, _body(request), uploads.Replacement(replace),
        max_bytes=settings.max_upload_bytes, cage=CageLimits.from_settings(settings), actor=caller.name,
    )
    return JSONResponse(content, status_code=201)


def _content_length(request: Request) -> int | None:
    value = request.headers.get("content-length")
    if value is None:
        return None
    if not value.isdigit():
        raise BadRequest(f"Content-Length must be a whole number of bytes; got {value!r}")
    return int(value)
