from __future__ import annotations

from fastapi import APIRouter, Response

from ..auth.dependencies import Caller
from ..auth.permissions import V1
from ..bodies import JSON_BODY
from ..dependencies import ReadDB, WriteDB
from . import service
from .schemas import Calibrator

router = APIRouter(prefix=f"{V1}/calibrators", tags=["calibrators"])

JSON = "application/json"


@router.post("", status_code=201, response_model=Calibrator, **JSON_BODY)
def register_calibrator(calibrator: Calibrator, db: WriteDB, caller: Caller) -> Response:
    created = service.register(db, calibrator, actor=caller.name)
    row = service.get_row(db, calibrator.id)
    headers = {"Location": f"/v1/calibrators/{row.id}"}
    return Response(row.document, status_code=201 if created else 200, media_type=JSON, headers=headers)


@router.get("/{calibrator_id}", response_model=Calibrator)
def get_calibrator(calibrator_id: str, db: ReadDB) -> Response:
    return Response(service.get_row(db, calibrator_id).document, media_type=JSON)
