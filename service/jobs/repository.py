"""The jobs room's queries: every read and guarded update of the jobs table.

Plain functions of a session returning rows, plain values or whether a row
changed; no HTTP, no audit, no commits: the service and the queue's
transitions decide what they mean.
"""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import and_, or_, select, update
from sqlalchemy.orm import Session

from .models import LOCKING_STATUSES, JobRow, JobStatus


def get(db: Session, job_id: str, *, for_update: bool = False) -> JobRow | None:
    """The job's row or None; ``for_update`` locks it (PostgreSQL) and re-reads it, whatever the session holds."""
    return db.get(JobRow, job_id, with_for_update=for_update, populate_existing=for_update)


def of_session(db: Session, session_id: str) -> list[JobRow]:
    """Every job of the session, in no particular order."""
    return list(db.scalars(select(JobRow).where(JobRow.session_id == session_id)))


def locking_job_id(db: Session, session_id: str) -> str | None:
    """The id of a job of the session that is queued, running or succeeded, if any."""
    return db.scalar(select(JobRow.id).where(JobRow.session_id == session_id, JobRow.status.in_(LOCKING_STATUSES)))


def oldest_claimable(db: Session, now: datetime, *, skip_locked: bool) -> JobRow | None:
    """The oldest job that is queued, or running with its lease run out at ``now``; ``skip_locked`` locks it.

    ``skip_locked`` (PostgreSQL) passes over a job another worker is claiming
    this moment rather than wait for it.
    """
    query = (
        select(JobRow)
        .where(
            or_(
                JobRow.status == JobStatus.queued,
                and_(JobRow.status == JobStatus.running, JobRow.lease_expires_at < now),
            )
        )
        .order_by(JobRow.created_at)
        .limit(1)
    )
    if skip_locked:
        query = query.with_for_update(of=JobRow, skip_locked=True)
    return db.scalar(query)


def _held(job_id: str, worker: str, attempt: int):
    """The guard of every worker transition: the job is running under this worker's attempt."""
    return and_(
        JobRow.id == job_id, JobRow.status == JobStatus.running, JobRow.worker == worker, JobRow.attempts == attempt,
    )


def update_if_held(db: Session, job_id: str, *, worker: str, attempt: int, **values) -> bool:
    """Set ``values`` on the job only if it is running under this worker's attempt; whether it was."""
    return bool(db.execute(update(JobRow).where(_held(job_id, worker, attempt)).values(**values)).rowcount)


def held_for_update(db: Session, job_id: str, *, worker: str, attempt: int) -> JobRow | None:
    """The job's row, locked (PostgreSQL) and re-read, if it is running under this worker's attempt; else None."""
    query = select(JobRow).where(_held(job_id, worker, attempt)).with_for_update()
    return db.scalar(query.execution_options(populate_existing=True))


def status(db: Session, job_id: str) -> str | None:
    return db.scalar(select(JobRow.status).where(JobRow.id == job_id))
