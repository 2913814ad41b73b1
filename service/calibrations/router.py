"""The calibrations room's edge: versions, the active one (now or at a time), activation, fine-calibration files."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, Header, Query, Request, Response
from fastapi.exceptions import RequestValidationError
from pydantic import AwareDatetime, TypeAdapter, ValidationError

from ..auth.dependencies import Caller, authorize
from ..auth.permissions import V1
from ..bodies import JSON_BODY
from ..dependencies import AppSettings, Db, PageCursor, PageLimit, ReadDB, WriteDB
from . import finecal, service
from .diff import Diff
from .schemas import Activation, ActivateBody, ActivationHistory, ActivationItem, CalibrationPage, DiffOut, VersionNumber

router = APIRouter(prefix=f"{V1}/devices/{{device_id}}/calibrations", tags=["calibrations"])

# Caches may keep a copy but must revalidate it (If-None-Match) before use:
# the active pointer can move at any time.
CACHE_CONTROL = "no-cache"


# The full sha256 of the stored geometry document (the ETag carries 40 hex of it
# and the status), for clients that record which document they applied.
DOCUMENT_SHA256 = "Megcal-Document-Sha256"


def _conditional(request: Request, rep: service.Representation) -> Response:
    headers = {"ETag": rep.etag, "Cache-Control": CACHE_CONTROL, DOCUMENT_SHA256: rep.document_sha256}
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
    cursor: PageCursor = None,
    limit: PageLimit = None,
) -> CalibrationPage:
    page = service.list_versions(db, device_id, cursor=cursor, limit=limit or settings.page_size)
    return CalibrationPage.from_domain(page)


# The two reads below are what pipelines poll: coroutines on the event loop
# serving bytes stored when the version was made (the active one from memory).


# ?at= is read by the route rather than declared as a parameter: FastAPI's
# per-request validation of that one optional parameter cost the hot path a
# third of its time. It is documented and refused (422) as a declared one would be.
_AT = TypeAdapter(AwareDatetime)
AT_PARAMETER = {
    "name": "at", "in": "query", "required": False, "schema": {"type": "string", "format": "date-time"},
    "description": "The version that was active at this time (ISO 8601 with its time zone), not the one now.",
}


def _moment(request: Request) -> datetime | None:
    raw = request.query_params.get("at")
    if raw is None:
        return None
    try:
        return _AT.validate_python(raw)
    except ValidationError as exc:
        raise RequestValidationError([{**e, "loc": ("query", "at")} for e in exc.errors(include_url=False)]) from None


# The pipelines' poll is authorised in its body rather than by the router's
# dependency: FastAPI's resolution of one more dependency level was a fifth
# of this route's time. It runs the same authorize, first, on every request.
poll_router = APIRouter(prefix=f"{V1}/devices/{{device_id}}/calibrations", tags=["calibrations"])


@poll_router.get(
    "/active",
    responses={200: {"description": "The active geometry document with version and status"}},
    openapi_extra={"parameters": [AT_PARAMETER]},
)
async def get_active_calibration(device_id: str, request: Request) -> Response:
    """Send the ETag back as If-None-Match to get a 304 while it is unchanged."""
    # without at=, active_now.ActiveNowRoute answers before this route: keep its handle in step
    await authorize(request)
    at = _moment(request)
    if at is None:
        return active_now(request, device_id)
    with request.app.state.db.engine.connect() as connection:  # not a dependency: see auth.dependencies.authorize
        representation = service.active_then(connection, device_id, at)
    return _conditional(request, representation)


def active_now(request: Request, device_id: str) -> Response:
    """The active version from memory (calibrations/cache.py), for a caller already authorised.

    The route above without ``at=`` and, ahead of FastAPI, calibrations/active_now.py.
    """
    return _conditional(request, request.app.state.active.active(request.app.state.db.engine, device_id))


@router.get("/activations")
def list_activations(device_id: str, db: ReadDB) -> ActivationHistory:
    """Every move of the active pointer, oldest first: a version is valid from its activation to the next one."""
    items = [
        ActivationItem(version=a.version, activated_at=a.at, activated_by=a.by, reason=a.reason, replaced=a.replaced)
        for a in service.activation_history(db, device_id)
    ]
    return ActivationHistory(device=device_id, items=items)


@router.get("/{version}", responses={200: {"description": "The geometry document with version and status"}})
async def get_calibration(device_id: str, version: VersionNumber, request: Request, db: Db) -> Response:
    with db.engine.connect() as connection:
        representation = service.one_version(connection, device_id, version)
    return _conditional(request, representation)


Floor = Annotated[float | None, Query(ge=0, allow_inf_nan=False)]


@router.get("/{version}/diff")
def diff_calibrations(
    device_id: str,
    version: VersionNumber,
    db: ReadDB,
    settings: AppSettings,
    against: Annotated[int, Query(ge=1, le=2**31 - 1, description="The version to compare with.")],
    z_threshold: Annotated[float | None, Query(gt=0, allow_inf_nan=False, description="Default MEGCAL_DIFF_Z_THRESHOLD.")] = None,
    position_floor: Annotated[Floor, Query(description="m; default MEGCAL_DIFF_POSITION_FLOOR.")] = None,
    normal_floor: Annotated[Floor, Query(description="rad; default MEGCAL_DIFF_NORMAL_FLOOR.")] = None,
    gain_floor: Annotated[Floor, Query(description="relative; default MEGCAL_DIFF_GAIN_FLOOR.")] = None,
) -> DiffOut:
    """Per channel, what changed from version ``against`` to this one, the sd of each change and whether it moved."""
    threshold, floors = service.diff_criteria(
        settings, z_threshold=z_threshold, position=position_floor, normal=normal_floor, gain=gain_floor
    )
    return diff_out(device_id, version, against, service.diff(db, device_id, version, against, z_threshold=threshold, floors=floors))


def diff_out(device_id: str, version: int, against: int, d: Diff) -> DiffOut:
    """The API's body of a diff (the domain object's fields, as they are)."""
    return DiffOut.model_validate(
        {"device": device_id, "version": version, "against": against, "z_threshold": d.z_threshold, "floors": d.floors,
         "summary": d.summary, "channels": list(d.channels), "excluded": list(d.excluded)},
        from_attributes=True,
    )


@router.post("/{version}/activate", **JSON_BODY)
def activate_calibration(
    device_id: str,
    version: VersionNumber,
    body: ActivateBody,
    db: WriteDB,
    caller: Caller,
    request: Request,
    response: Response,
    if_match: Annotated[str | None, Header(description="The ETag of the active calibration you decided against.")] = None,
) -> Activation:
    """Move the active pointer to this version (rolling back is activating an older one)."""
    moved = service.activate(db, device_id, version, reason=body.reason, if_match=if_match, actor=caller.name)
    request.app.state.active.forget(device_id)  # this process's readers see it at once, others within 0.1 s
    response.headers["ETag"] = moved.etag
    return Activation(device=moved.device, version=moved.version, previous=moved.previous, status="active")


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
