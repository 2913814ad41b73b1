"""Reports: the devices at a glance, a device's history, and a calibration version's report, figures and PDF.

Rendering is CPU work, so these are plain functions, run in the thread pool.
"""

from __future__ import annotations

import hashlib
from enum import StrEnum

from fastapi import APIRouter, Request, Response
from starlette.concurrency import run_in_threadpool

from ..auth.permissions import V1
from ..calibrations.schemas import VersionNumber
from ..dependencies import ReadDB
from . import service
from .plots import PLOTS
from .schemas import History, Overview, Report

router = APIRouter(prefix=V1, tags=["reports"])

PlotName = StrEnum("PlotName", {name: name for name in PLOTS})

VERSION = "/devices/{device_id}/calibrations/{version}"
# A version never changes, but the version it is compared with is read from
# the audit trail; revalidating (If-None-Match) costs a read, not a render.
CACHE_CONTROL = "private, no-cache"


async def _rendered(request: Request, key: tuple, media_type: str, render, **headers: str) -> Response:
    etag = '"' + hashlib.sha256(repr(key).encode()).hexdigest()[:32] + '"'
    headers = {"ETag": etag, "Cache-Control": CACHE_CONTROL, **headers}
    if etag in {t.strip().removeprefix("W/") for t in request.headers.get("if-none-match", "").split(",")}:
        return Response(status_code=304, headers=headers)
    return Response(await render(), media_type=media_type, headers=headers)


async def _load(db, device_id: str, version: int) -> service.Subject:
    """The version's report subject; the database session is closed before any render is awaited."""
    try:
        return await run_in_threadpool(service.load, db, device_id, version)
    finally:
        await run_in_threadpool(db.close)


@router.get("/reports/devices")
def devices_overview(db: ReadDB) -> Overview:
    """Every device with its active version, its last cooldown and its newest version's status."""
    return service.overview(db)


@router.get("/devices/{device_id}/history")
def device_history(device_id: str, db: ReadDB) -> History:
    """Every calibration version, newest first: who activated it, its flags, how far it moved."""
    return service.history(db, device_id)


@router.get(f"{VERSION}/report")
def calibration_report(device_id: str, version: VersionNumber, db: ReadDB) -> Report:
    """The report's tables (SI units), and where its figures and PDF are."""
    return service.report(service.load(db, device_id, version))


@router.get(
    f"{VERSION}/plots/{{name}}.svg",
    response_class=Response,
    responses={200: {"content": {"image/svg+xml": {}}, "description": "The figure, with axes, units and colour bars"}},
)
async def calibration_plot(device_id: str, version: VersionNumber, name: PlotName, request: Request, db: ReadDB) -> Response:
    subject = await _load(db, device_id, version)
    return await _rendered(request, (*subject.key, name.value), "image/svg+xml", lambda: service.plot_svg(subject, name.value))


@router.get(
    f"{VERSION}/report.pdf",
    response_class=Response,
    responses={200: {"content": {"application/pdf": {}}, "description": "The whole report, for the quality records"}},
)
async def calibration_report_pdf(device_id: str, version: VersionNumber, request: Request, db: ReadDB) -> Response:
    subject = await _load(db, device_id, version)
    filename = f"megcal-{device_id}-v{version}.pdf"
    return await _rendered(
        request, (*subject.key, "pdf"), "application/pdf", lambda: service.report_pdf(subject),
        **{"Content-Disposition": f'attachment; filename="{filename}"'},
    )
