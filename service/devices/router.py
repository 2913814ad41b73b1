"""The devices room's edge: registering devices (JSON or FIF), reading them and their audit trail."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request, Response
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from ..audit import service as audit
from ..audit.schemas import AuditPage
from ..auth.dependencies import Caller
from ..auth.permissions import V1
from ..dependencies import AppSettings, PageCursor, PageLimit, ReadDB, Store, WriteDB
from ..errors import BadRequest, ContentTooLarge, invalid_body
from ..fif_cage import CageLimits
from ..uploads import device_from_fif, is_fif_body, sniff
from . import service
from .schemas import Device, DeviceList

router = APIRouter(prefix=f"{V1}/devices", tags=["devices"])

JSON = "application/json"


# A device document has at most 4096 channels of a few hundred bytes each.
MAX_DEVICE_JSON_BYTES = 16 * 2**20


@router.post(
    "",
    status_code=201,
    response_model=Device,
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                JSON: {"schema": {"$ref": "#/components/schemas/Device"}},
                "application/octet-stream": {"description": "A FIF file; its MEG channels become the device (give ?id=)"},
            },
        }
    },
)
async def register_device(
    request: Request,
    db: WriteDB,
    caller: Caller,
    store: Store,
    settings: AppSettings,
    id: Annotated[str | None, Query(description="With a FIF body: the new device's id.")] = None,
    name: Annotated[str, Query(max_length=200, description="With a FIF body: the device's name.")] = "",
) -> Response:
    """Register a device from its JSON document, or from a FIF file's ``info["chs"]`` (told apart by content)."""
    head, body = await sniff(request.stream())
    if is_fif_body(head):
        if id is None:
            raise BadRequest("a device from a FIF file needs its id: POST /v1/devices?id=<device id>")
        device = await device_from_fif(
            store, body, device_id=id, name=name, max_bytes=settings.max_upload_bytes,
            content_length=_content_length(request), cage=CageLimits.from_settings(settings),
        )
    else:
        if id is not None:
            raise BadRequest("with a JSON body the device id is the document's 'id'; ?id= is for FIF files")
        document = bytearray()
        async for chunk in body:
            document += chunk
            if len(document) > MAX_DEVICE_JSON_BYTES:
                raise ContentTooLarge(f"a device document may be at most {MAX_DEVICE_JSON_BYTES} bytes")
        try:
            device = Device.model_validate_json(bytes(document))
        except ValidationError as exc:
            raise invalid_body(exc.errors()) from None
    created = await run_in_threadpool(service.register, db, device, actor=caller.name)
    row = await run_in_threadpool(service.get_row, db, device.id)
    headers = {"Location": f"/v1/devices/{row.id}"}
    return Response(row.document, status_code=201 if created else 200, media_type=JSON, headers=headers)


def _content_length(request: Request) -> int | None:
    value = request.headers.get("content-length")
    return int(value) if value is not None and value.isdigit() else None


@router.get("")
def list_devices(db: ReadDB) -> DeviceList:
    return DeviceList.model_validate({"items": service.list_devices(db)}, from_attributes=True)


@router.get("/{device_id}", response_model=Device)
def get_device(device_id: str, db: ReadDB) -> Response:
    return Response(service.get_row(db, device_id).document, media_type=JSON)


@router.get("/{device_id}/audit", tags=["audit"])
def device_audit(
    device_id: str,
    db: ReadDB,
    settings: AppSettings,
    cursor: PageCursor = None,
    limit: PageLimit = None,
) -> AuditPage:
    """Who did what to this device, when and why, newest first."""
    service.get_row(db, device_id)
    page = audit.device_trail(db, device_id, cursor=cursor, limit=limit or settings.page_size)
    return AuditPage.model_validate(page, from_attributes=True)
