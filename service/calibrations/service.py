"""The calibrations room's service: creating versions, serving them, moving the active pointer.

Every move of the pointer is a row of the activations table (who, when, why,
replacing which) as well as an audit record; the history and "which version
was active at time t" are read from that table.

A version is served as its geometry document with ``version`` and ``status``
in front. The document's bytes are stored once, when the version is made, so
a read is one indexed query and a byte concatenation. The body is a pure
function of (document bytes, status), so an ETag made of the document's
sha256 and the status is a strong validator of the exact bytes served.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from datetime import datetime
from typing import TYPE_CHECKING

from sqlalchemy import Connection
from sqlalchemy.orm import Session

from megcal_core.contract import GeometryDocument

from ..audit import service as audit
from ..db import utcnow
from ..devices.service import get_row as get_device_row
from ..devices.service import require as require_device
from ..exceptions import Conflict, NotFound, PreconditionFailed, Problem, Unprocessable
from ..pagination import Page, decode_cursor, page_of
from ..settings import Settings
from . import repository
from .diff import Diff, Floors, diff_documents
from .models import CalibrationVersion
from .schemas import Status

if TYPE_CHECKING:  # the row arrives from the devices room's service; only its type is named here
    from ..devices.models import DeviceRow

NOT_AUTO_ACTIVATED = "the session was registered with activate=false"
AUTOMATIC = "automatic: every quality gate passed and the session asked for activation"


@dataclass(frozen=True)
class Representation:
    body: bytes
    etag: str
    version: int
    document_sha256: str  # of the stored document alone, which the ETag abbreviates


def status_of(*, active: bool, passed: bool) -> Status:
    if active:
        return "active"
    return "candidate" if passed else "needs_review"


def _etag(document_sha256: str, status: Status) -> str:
    return f'"{document_sha256[:40]}.{status}"'


def _representation(version: int, status: Status, document: bytes, document_sha256: str) -> Representation:
    body = b'{"version":%d,"status":"%s",%s' % (version, status.encode(), document[1:])
    return Representation(body, _etag(document_sha256, status), version, document_sha256)


def create_version(
    db: Session, *, device_id: str, session_id: str, job_id: str, activate: bool, document: GeometryDocument
) -> tuple[int, bool]:
    """Store a job's result as the device's next version, activating it if it qualifies.

    Idempotent per session: if the session already has a version (a job that
    ran twice), that one is returned. Returns (version, created). The caller
    commits.
    """
    device = get_device_row(db, device_id, for_update=True)
    existing = repository.version_of_session(db, device_id, session_id)
    if existing is not None:
        return existing, False
    passed = document.passed
    reasons = [g.message for g in document.gates if not g.passed]
    if not activate:
        reasons.append(NOT_AUTO_ACTIVATED)
    body = document.model_dump_json().encode()
    version = (repository.newest_version(db, device_id) or 0) + 1
    db.add(
        CalibrationVersion(
            device_id=device_id,
            version=version,
            session_id=session_id,
            job_id=job_id,
            passed=passed,
            reasons=reasons,
            document=body,
            document_sha256=hashlib.sha256(body).hexdigest(),
        )
    )
    actor = f"job:{job_id}"
    audit.record(
        db, actor=actor, action="calibration.created", device=device_id, subject=str(version),
        details={"session": session_id, "job": job_id, "passed": passed, "reasons": reasons},
    )
    if activate and passed:
        _move_pointer(db, device, version, actor=actor, reason=AUTOMATIC)
    return version, True


def _move_pointer(db: Session, device: DeviceRow, version: int, *, actor: str, reason: str) -> int | None:
    """Make ``version`` active: the pointer, the activations row and the audit record; returns the replaced version."""
    previous, device.active_version = device.active_version, version
    repository.add_activation(
        db, device_id=device.id, version=version, by=actor, reason=reason, replaced=previous, at=utcnow()
    )
    audit.record(
        db, actor=actor, action="calibration.activated", device=device.id, subject=str(version),
        reason=reason, details={"previous": previous},
    )
    return previous


@dataclass(frozen=True)
class ActivationRecord:
    """One move of the active pointer, as the history reads it."""

    version: int
    at: datetime
    by: str
    reason: str | None
    replaced: int | None


def activation_history(db: Session, device_id: str) -> list[ActivationRecord]:
    """Every activation of the device's versions, oldest first; raises NotFound for an unknown device."""
    get_device_row(db, device_id)
    return activations(db, device_id)


def activations(db: Session, device_id: str) -> list[ActivationRecord]:
    """Every activation of the versions of a device the caller has read already, oldest first."""
    return [
        ActivationRecord(r.version, r.activated_at, r.activated_by, r.reason, r.replaced_version)
        for r in repository.activations(db, device_id)
    ]


def active_at(db: Session | Connection, device_id: str, at: datetime) -> int | None:
    """The version that was active at time ``at`` (timezone-aware), or None if none was yet."""
    if at.tzinfo is None:
        raise ValueError("active_at needs a timezone-aware time")
    require_device(db, device_id)
    row = repository.last_activation_until(db, device_id, at)
    return None if row is None else row.version


def active(db: Session | Connection, device_id: str) -> Representation:
    """The active version's representation: the pipelines' hot path, one indexed query."""
    row = repository.active_version(db, device_id)
    if row is None:
        require_device(db, device_id)
        raise NotFound(f"device {device_id!r} has no active calibration yet")
    return _representation(row.version, "active", row.document, row.document_sha256)


def active_document(db: Session, device_id: str) -> tuple[int, GeometryDocument] | None:
    """The active version and its geometry document, or None while none is active."""
    row = repository.active_version(db, device_id)
    return None if row is None else (row.version, GeometryDocument.model_validate_json(row.document))


def active_then(db: Session | Connection, device_id: str, at: datetime) -> Representation:
    """The representation of the version that was active at ``at`` (its status is the one it has now)."""
    version = active_at(db, device_id, at)
    if version is None:
        first = repository.first_activation_at(db, device_id)
        why = (f"that is before its first activation, at {first.isoformat()}" if first is not None
               else "it has never had an active calibration")
        raise NotFound(f"device {device_id!r} had no active calibration at {at.isoformat()}: {why}")
    return one_version(db, device_id, version)


def one_version(db: Session | Connection, device_id: str, version: int) -> Representation:
    row = repository.version_with_pointer(db, device_id, version)
    if row is None:
        raise _no_version(db, device_id, version)
    status = status_of(active=row.active_version == version, passed=row.passed)
    return _representation(version, status, row.document, row.document_sha256)


def _no_version(db: Session | Connection, device_id: str, version: int) -> NotFound:
    require_device(db, device_id)
    newest = repository.newest_version(db, device_id)
    have = f"its versions are 1..{newest}" if newest else "it has no calibration versions yet"
    return NotFound(f"device {device_id!r} has no calibration version {version}; {have}")


def version_row(db: Session, device_id: str, version: int) -> CalibrationVersion:
    """A version's row; raises NotFound naming the versions the device has."""
    row = repository.version_row(db, device_id, version)
    if row is None:
        raise _no_version(db, device_id, version)
    return row


def document(db: Session, device_id: str, version: int) -> GeometryDocument:
    """A version's geometry document; raises NotFound naming the versions the device has."""
    return GeometryDocument.model_validate_json(version_row(db, device_id, version).document)


def diff_criteria(
    settings: Settings, *, z_threshold: float | None = None, position: float | None = None,
    normal: float | None = None, gain: float | None = None,
) -> tuple[float, Floors]:
    """What counts as a move: the values given, else the settings' (MEGCAL_DIFF_*)."""
    floors = Floors(
        position=settings.diff_position_floor if position is None else position,
        normal=settings.diff_normal_floor if normal is None else normal,
        gain=settings.diff_gain_floor if gain is None else gain,
    )
    return (settings.diff_z_threshold if z_threshold is None else z_threshold), floors


def diff(db: Session, device_id: str, version: int, against: int, *, z_threshold: float, floors: Floors) -> Diff:
    """What changed from version ``against`` to version ``version`` of one device (``version`` minus ``against``)."""
    if version == against:
        raise Unprocessable(f"a version compared with itself changes nothing; give another version as against= (not {version})")
    newer, older = document(db, device_id, version), document(db, device_id, against)
    return diff_documents(newer, older, z_threshold=z_threshold, floors=floors, labels=(f"v{version}", f"v{against}"))


@dataclass(frozen=True)
class VersionSummary:
    """A version's row with its status, read against the device's active pointer."""

    row: CalibrationVersion
    status: Status
    active: bool


def list_versions(db: Session, device_id: str, *, cursor: str | None, limit: int) -> Page[VersionSummary]:
    """Versions newest first, ``limit`` per page."""
    device = get_device_row(db, device_id)
    rows = repository.versions_before(db, device_id, decode_cursor(cursor), limit + 1)
    def summary(r: CalibrationVersion) -> VersionSummary:
        active = r.version == device.active_version
        return VersionSummary(r, status_of(active=active, passed=r.passed), active)

    return page_of(rows, limit, key=lambda r: r.version, wrap=summary)


def _if_match(header: str, current_etag: str | None) -> bool:
    """RFC 9110 If-Match: strong comparison against the active representation's ETag."""
    tags = [t.strip() for t in header.split(",")]
    if "*" in tags:
        return current_etag is not None
    return current_etag is not None and current_etag in tags


@dataclass(frozen=True)
class Activated:
    """A move of the active pointer: to ``version`` from ``previous``, and the active representation's new ETag."""

    device: str
    version: int
    previous: int | None
    etag: str


def activate(
    db: Session, device_id: str, version: int, *, reason: str, if_match: str | None, actor: str
) -> Activated:
    """Make ``version`` the device's active version; returns what moved and the new ETag.

    A refused attempt (no such version, a stale If-Match, already active) is
    recorded in the audit trail before it is refused.
    """
    device = get_device_row(db, device_id, for_update=True)

    def refuse(problem: Problem) -> Problem:
        audit.record(
            db, actor=actor, action="calibration.activation_refused", device=device_id, subject=str(version),
            reason=reason, details={"refused": problem.detail, "kind": type(problem).__name__},
        )
        db.commit()
        return problem

    target = repository.version_row(db, device_id, version)
    if target is None:
        raise refuse(_no_version(db, device_id, version))
    current_etag = None
    if device.active_version is not None:
        current_etag = _etag(repository.document_sha256(db, device_id, device.active_version), "active")
    if if_match is not None and not _if_match(if_match, current_etag):
        now = f"version {device.active_version} is active, ETag {current_etag}" if current_etag else "no version is active"
        raise refuse(
            PreconditionFailed(
                f"If-Match {if_match} does not match the active calibration: {now}; "
                "fetch the active calibration again and decide anew"
            )
        )
    if device.active_version == version:
        raise refuse(Conflict(f"version {version} of device {device_id!r} is active already"))
    previous = _move_pointer(db, device, version, actor=actor, reason=reason)
    db.commit()
    return Activated(device_id, version, previous, _etag(target.document_sha256, "active"))
