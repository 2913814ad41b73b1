from __future__ import annotations

from fastapi import APIRouter, Response

from ..auth.dependencies import Caller
from ..auth.permissions import V1
from ..dependencies import ReadDB, WriteDB
from . import service
from .schemas import Device, DeviceList

router = APIRouter(prefix=f"{V1}/devices", tags=["devices"])

JSON = "application/json"


@router.post("", status_code=201, response_model=Device)
def register_device(device: Device, db: WriteDB, caller: Caller) -> Response:
    created = service.register(db, device, actor=caller.name)
    row = service.get_row(db, device.id)
    headers = {"Location": f"/v1/devices/{row.id}"}
    return Response(row.document, status_code=201 if created else 200, media_type=JSON, headers=headers)


@router.get("")
def list_devices(db: ReadDB) -> DeviceList:
    return service.list_devices(db)


@router.get("/{device_id}", response_model=Device)
def get_device(device_id: str, db: ReadDB) -> Response:
    return Response(service.get_row(db, device_id).document, media_type=JSON)
