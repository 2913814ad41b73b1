"""The calibrations room's edge: versions, the active one (now or at a time), activation, fine-calibration files."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header, Query, Request, Response
from pydantic import AwareDatetime

from ..auth.dependencies import Caller
from ..auth.permissions import V1
from ..bodies import JSON_BODY
from ..dependencies import AppSettings, Db, ReadDB, WriteDB
from . import finecal, service
from .schemas import Activation, ActivateBody, CalibrationPage, VersionNumber

router = APIRouter(prefix=f"{V1}/devices/{{device_id}}/calibrations", tags=["calibrations"])

# Caches may keep a copy but must revalidate it (If-None-Match) before use:
# the active pointer can move at any time.
CACHE_CONTROL = "no-cache"


def _conditional(request: Request, rep: service.Representation) -> Response:
    headers = {"ETag": rep.etag, "Cache-Control": CACHE_CONTROL}
    if_none_match = request.headers.get("if-none-match")
    if if_none_match is not None:
        # Weak comparison (RFC 9110, 13.1.2): W/ is ignored for If-None-Match.
        tags = {t.strip().removeprefix("W/") for t in if_none_match.split(",")}
        if "*" in tags or rep.etag in tags:
            return Response(status_code=304, headers=headers)
    return Response(rep.body, media_type="application/json", headers=headers)


@router.get("")
def list_calibrations(
    device_id: str,
    db: ReadDB,
    settings: AppSettings,
    cursor: Annotated[str | None, Query(description="The 'next' of the previous page.")] = None,
    limit: Annotated[int | None, Query(ge=1, le=1000)] = None,
) -> CalibrationPage:
    return service.list_versions(db, device_id, cursor=cursor, limit=limit or settings.page_size)


# The two reads below are what pipelines poll: coroutines doing one indexed
# read on the event loop, serving bytes stored when the version was made.


@router.get("/active", responses={200: {"description": "The active geometry document with version and status"}})
async def get_active_calibration(
    device_id: str,
    request: Request,
    db: Db,
    at: Annotated[
        AwareDatetime | None,
        Query(description="The version that was active at this time (ISO 8601 with its time zone), not the one now."),
    ] = None,
) -> Response:
    """Send the ETag back as If-None-Match to get a 304 while it is unchanged."""
    with db.engine.connect() as connection:
        representation = service.active(connection, device_id) if at is None else service.active_then(connection, device_id, at)
    return _conditional(request, representation)


@router.get("/{version}", responses={200: {"description": "The geometry document with version and status"}})
async def get_calibration(device_id: str, version: VersionNumber, request: Request, db: Db) -> Response:
    with db.engine.connect() as connection:
        representation = service.one_version(connection, device_id, version)
    return _conditional(request, representation)


@router.post("/{version}/activate", **JSON_BODY)
def activate_calibration(
    device_id: str,
    version: VersionNumber,
    body: ActivateBody,
    db: WriteDB,
    caller: Caller,
    response: Response,
    if_match: Annotated[str | None, Header(description="The ETag of the active calibration you decided against.")] = None,
) -> Activation:
    """Move the active pointer to this version (rolling back is activating an older one)."""
    activation, etag = service.activate(db, device_id, version, reason=body.reason, if_match=if_match, actor=caller.name)
    response.headers["ETag"] = etag
    return activation


@router.get(
    "/{version}/fine-calibration.dat",
    response_class=Response,
    responses={200: {"content": {"text/plain": {}}, "description": "MNE/MaxFilter fine-calibration file"}},
)
def get_fine_calibration(
    device_id: str,
    version: VersionNumber,
    db: ReadDB,
    gains_applied: Annotated[
        bool, Query(description="Data already divided by megcal's gains (apply_to_raw): magnetometer coefficients 1.")
    ] = False,
) -> Response:
    """The version as ``mne.preprocessing.maxwell_filter(calibration=...)`` reads it; see docs/fine-calibration.md.

    ``Megcal-Bads`` lists the flagged channels (comma-separated, empty when none): the file writes them at their
    nominal geometry, so a pipeline must mark them bad.
    """
    content, etag, bads = finecal.fine_calibration(db, device_id, version, gains_applied=gains_applied)
    return Response(
        content,
        media_type="text/plain; charset=us-ascii",
        headers={
            "ETag": etag,
            "Content-Disposition": f'attachment; filename="{device_id}-v{version}-sss_cal.dat"',
            "Megcal-Bads": ", ".join(bads),
        },
    )
