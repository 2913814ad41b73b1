"""Reports: the devices at a glance, a device's history, and a calibration version's report, figures and PDF.

Rendering is CPU work, so these are plain functions, run in the thread pool.
"""

from __future__ import annotations

import hashlib
from enum import StrEnum

import numpy as np

from fastapi import APIRouter, Request, Response
from starlette.concurrency import run_in_threadpool

from ..auth.permissions import V1
from typing import Annotated

from fastapi import Query

from ..calibrations.schemas import VersionNumber
from ..calibrations.service import diff_criteria
from ..dependencies import AppSettings, ReadDB
from . import service, trend
from .plots import DIFF_PLOTS, PLOTS
from .schemas import DriftOut, History, Overview, Report, SensorTrend, TrendOut

router = APIRouter(prefix=V1, tags=["reports"])

PlotName = StrEnum("PlotName", {name: name for name in PLOTS})
DiffPlotName = StrEnum("DiffPlotName", {name: name for name in DIFF_PLOTS})
MOST_CHANGED = 12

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


async def _load(db, device_id: str, version: int, settings, against: int | None = None) -> service.Subject:
    """The version's report subject; the database session is closed before any render is awaited."""
    try:
        return await run_in_threadpool(
            lambda: service.load(db, device_id, version, against=against, criteria=diff_criteria(settings))
        )
    finally:
        await run_in_threadpool(db.close)


@router.get("/reports/devices")
def devices_overview(db: ReadDB) -> Overview:
    """Every device with its active version, its last cooldown and its newest version's status."""
    return Overview.from_domain(service.overview(db))


@router.get("/devices/{device_id}/history")
def device_history(device_id: str, db: ReadDB, settings: AppSettings) -> History:
    """Every calibration version, newest first: who activated it, its flags, how far it moved."""
    return History.from_domain(service.history(db, device_id, diff_criteria(settings)))


@router.get("/devices/{device_id}/trend")
def device_trend(device_id: str, db: ReadDB, settings: AppSettings) -> TrendOut:
    """Every sensor across the cooldowns: the drifting sensors and the most changed (SI units)."""
    t = service.device_trend(db, device_id, diff_criteria(settings))
    z = np.nan_to_num(t.z, nan=0.0)
    order = np.argsort(-z.max(axis=1, initial=0.0), kind="stable")[:MOST_CHANGED] if t.names else []
    return TrendOut(
        device=device_id, versions=list(t.versions), n_sensors=len(t.names), z_threshold=t.z_threshold,
        drifts=[DriftOut.model_validate(d, from_attributes=True) for d in t.drifts],
        most_changed=[SensorTrend(name=t.names[i], z_max=float(z[i].max(initial=0.0)), n_moved=int(t.moved[i].sum())) for i in order],
        svg=f"{V1}/devices/{device_id}/trend.svg",
    )


@router.get(
    "/devices/{device_id}/trend.svg",
    response_class=Response,
    responses={200: {"content": {"image/svg+xml": {}}, "description": "Sensors by cooldowns: each step's displacement z"}},
)
def device_trend_svg(device_id: str, db: ReadDB, settings: AppSettings) -> Response:
    t = service.device_trend(db, device_id, diff_criteria(settings))
    return Response(trend.svg(t, device_id), media_type="image/svg+xml", headers={"Cache-Control": CACHE_CONTROL})


@router.get(f"{VERSION}/report")
def calibration_report(device_id: str, version: VersionNumber, db: ReadDB, settings: AppSettings) -> Report:
    """The report's tables (SI units), and where its figures and PDF are."""
    return Report.from_domain(service.report(service.load(db, device_id, version, criteria=diff_criteria(settings))))


@router.get(
    f"{VERSION}/diff/plots/{{name}}.svg",
    response_class=Response,
    responses={200: {"content": {"image/svg+xml": {}}, "description": "The change from version `against`, or its z, on two helmet views"}},
)
async def diff_plot(
    device_id: str, version: VersionNumber, name: DiffPlotName, request: Request, db: ReadDB, settings: AppSettings,
    against: Annotated[int, Query(ge=1, le=2**31 - 1, description="The version to compare with.")],
) -> Response:
    subject = await _load(db, device_id, version, settings, against=against)
    return await _rendered(request, (*subject.key, "diff", name.value), "image/svg+xml", lambda: service.diff_plot_svg(subject, name.value))


@router.get(
    f"{VERSION}/plots/{{name}}.svg",
    response_class=Response,
    responses={200: {"content": {"image/svg+xml": {}}, "description": "The figure, with axes, units and colour bars"}},
)
async def calibration_plot(
    device_id: str, version: VersionNumber, name: PlotName, request: Request, db: ReadDB, settings: AppSettings
) -> Response:
    subject = await _load(db, device_id, version, settings)
    return await _rendered(request, (*subject.key, name.value), "image/svg+xml", lambda: service.plot_svg(subject, name.value))


@router.get(
    f"{VERSION}/report.pdf",
    response_class=Response,
    responses={200: {"content": {"application/pdf": {}}, "description": "The whole report, for the quality records"}},
)
async def calibration_report_pdf(
    device_id: str, version: VersionNumber, request: Request, db: ReadDB, settings: AppSettings
) -> Response:
    subject = await _load(db, device_id, version, settings)
    filename = f"megcal-{device_id}-v{version}.pdf"
    return await _rendered(
        request, (*subject.key, "pdf"), "application/pdf", lambda: service.report_pdf(subject),
        **{"Content-Disposition": f'attachment; filename="{filename}"'},
    )
