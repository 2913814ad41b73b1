"""The jobs room's queue: a job's lifecycle as guarded transitions, one function each.

::

                 claim                 succeed
    queued ─────────────────> running ─────────> succeeded
      ^  │                    │  │  │   fail
      │  │ cancel             │  │  └──────────> failed
      │  v                    │  │     cancel
      │ cancelled <───────────┘  │
      │                          │ requeue (the solver died and attempts are left,
      └──────────────────────────┘  or the worker is stopping)

    running with its lease run out ── claim ──> running (the next attempt)
                                 └─ claim, attempts used up ──> failed

Each transition checks the state it leaves before it writes: a worker's
``progress``, ``renew``, ``succeed``, ``requeue`` and ``fail`` touch only a
job that is running under its claim (same worker, same attempt), so a worker
whose lease was lost, or whose job was cancelled, can change nothing; they
return whether they did. ``claim`` takes a queued job, or a running one whose
lease has run out, in one write transaction (``BEGIN IMMEDIATE`` on SQLite,
``FOR UPDATE SKIP LOCKED`` on PostgreSQL). Leases are judged by the
database's clock. ``cancel`` ends a queued or running job and refuses any
other with a 409.

Every transition records its audit record and commits; the worker
(service/worker.py) only supervises processes and heartbeats. After the
commit, ``succeed`` and the failing transitions hand their events to the
worker's notifier, which only queues them (service/notifications/).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import timedelta

from sqlalchemy.orm import Session

from megcal_core.contract import GeometryDocument

from ..audit import service as audit
from ..calibrations import service as calibrations
from ..db import database_now, utcnow
from ..exceptions import Conflict, NotFound
from ..notifications.service import Notifier
from ..sessions import service as sessions
from . import repository
from .models import JobRow, JobStatus


@dataclass(frozen=True)
class Claim:
    """A worker's hold on one attempt of one job."""

    job_id: str
    session_id: str
    device_id: str
    attempt: int
    worker: str


def claimable(db: Session) -> bool:
    """Whether a claim would find a job: a read, so that an idle worker may ask often without taking a write lock."""
    found = repository.oldest_claimable(db, database_now(db), skip_locked=False) is not None
    db.rollback()
    return found


def claim(db: Session, *, worker: str, lease_seconds: float, max_attempts: int, notifier: Notifier) -> Claim | None:
    """queued (or running with its lease run out) -> running: the oldest claimable job, or None.

    A job whose attempts are used up (each time its worker vanished) is failed
    on the way and the next one looked at.
    """
    while True:
        now = database_now(db)
        job = repository.oldest_claimable(db, now, skip_locked=db.get_bind().dialect.name == "postgresql")
        if job is None:
            db.rollback()
            return None
        device_id = sessions.get_row(db, job.session_id).device_id
        if job.attempts >= max_attempts:
            _to_failed(
                db, job, device_id, worker,
                f"gave up after {job.attempts} attempts: each time the worker running it stopped "
                "before it finished (lease expired)",
            )
            db.commit()
            notifier.job_failed(device=device_id, job=job.id, session=job.session_id, error=job.error)
            continue
        job.status, job.attempts, job.worker = JobStatus.running, job.attempts + 1, worker
        job.lease_expires_at = now + timedelta(seconds=lease_seconds)
        job.started_at = job.started_at or now
        job.progress, job.stage = 0.0, None
        audit.record(
            db, actor=f"worker:{worker}", action="job.started", device=device_id, subject=job.id,
            details={"attempt": job.attempts},
        )
        db.commit()
        return Claim(job.id, job.session_id, device_id, job.attempts, worker)


def progress(db: Session, claim: Claim, *, stage: str, value: float) -> bool:
    """running -> running: the stage and the progress (0..1) of the job."""
    changed = _update_if_held(db, claim, stage=stage, progress=value)
    db.commit()
    return changed


def renew(db: Session, claim: Claim, *, lease_seconds: float) -> bool:
    """running -> running: the lease, extended from now by the database's clock; False if the job is not ours."""
    until = database_now(db) + timedelta(seconds=lease_seconds)
    changed = _update_if_held(db, claim, lease_expires_at=until)
    db.commit()
    return changed


def _update_if_held(db: Session, claim: Claim, **values) -> bool:
    """The guard of every worker transition: the job is running under this very claim."""
    return repository.update_if_held(db, claim.job_id, worker=claim.worker, attempt=claim.attempt, **values)


def _held_row(db: Session, claim: Claim) -> JobRow | None:
    # Locked (PostgreSQL): no other worker can reclaim the job, nor anyone cancel it, before the commit.
    return repository.held_for_update(db, claim.job_id, worker=claim.worker, attempt=claim.attempt)


def succeed(db: Session, claim: Claim, document: GeometryDocument, *, notifier: Notifier) -> bool:
    """running -> succeeded: the document becomes the device's next version (once per session)."""
    job = _held_row(db, claim)
    if job is None:
        db.rollback()
        return False
    session = sessions.get_row(db, claim.session_id)
    # What the new version is compared with, read before it may replace it.
    active = calibrations.active_document(db, claim.device_id) if notifier.enabled else None
    version, created = calibrations.create_version(
        db, device_id=claim.device_id, session_id=claim.session_id, job_id=claim.job_id,
        activate=session.activate, document=document,
    )
    job.status, job.progress, job.finished_at, job.lease_expires_at = JobStatus.succeeded, 1.0, utcnow(), None
    audit.record(
        db, actor=f"worker:{claim.worker}", action="job.succeeded", device=claim.device_id, subject=job.id,
        details={"version": version, "passed": document.passed},
    )
    db.commit()
    if created:  # a job run twice made its version once, and announces it once
        notifier.version_made(
            device=claim.device_id, version=version, job=claim.job_id, session=claim.session_id, document=document,
            active=active,
        )
    return True


def requeue(db: Session, claim: Claim, *, error: str | None = None) -> bool:
    """running -> queued: for another attempt (``error`` says why this one ended), or as the worker stops."""
    job = _held_row(db, claim)
    if job is None:
        db.rollback()
        return False
    job.status, job.worker, job.lease_expires_at = JobStatus.queued, None, None
    if error is not None:
        job.error = error
    db.commit()
    return True


def fail(db: Session, claim: Claim, error: str, *, notifier: Notifier) -> bool:
    """running -> failed, with a plain message of why."""
    job = _held_row(db, claim)
    if job is None:
        db.rollback()
        return False
    _to_failed(db, job, claim.device_id, claim.worker, error)
    db.commit()
    notifier.job_failed(device=claim.device_id, job=claim.job_id, session=claim.session_id, error=error)
    return True


def _to_failed(db: Session, job: JobRow, device_id: str, worker: str, error: str) -> None:
    job.status, job.error, job.finished_at, job.lease_expires_at = JobStatus.failed, error, utcnow(), None
    audit.record(db, actor=f"worker:{worker}", action="job.failed", device=device_id, subject=job.id, reason=error)


def cancel(db: Session, job_id: str, *, actor: str) -> None:
    """queued | running -> cancelled; a running job's worker finds its lease refused and stops the solve.

    The job is cancelled here and now: the worker's transitions only touch a
    job that is still running, so it can record nothing after this, and the
    session takes uploads and a new calibrate at once.
    """
    # Locked (PostgreSQL): a worker finishing the job waits for this, or this waits for it.
    job = repository.get(db, job_id, for_update=True)
    if job is None:
        raise NotFound(f"no job {job_id!r}")
    if job.status not in (JobStatus.queued, JobStatus.running):
        raise Conflict(f"job {job_id} has finished ({job.status}); only a queued or running job can be cancelled")
    was = job.status
    job.status, job.error = JobStatus.cancelled, f"cancelled by {actor}"
    job.finished_at, job.lease_expires_at = utcnow(), None
    session = sessions.get_row(db, job.session_id)
    audit.record(
        db, actor=actor, action="job.cancelled", device=session.device_id, subject=job.id,
        details={"session": job.session_id, "was": was},
    )
    db.commit()


def is_cancelled(db: Session, job_id: str) -> bool:
    return repository.status(db, job_id) == JobStatus.cancelled
