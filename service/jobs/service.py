"""The jobs room's service: queueing a calibration, describing and cancelling jobs.

Every change of a job's state after it is queued is a transition in queue.py.
"""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy.orm import Session

from ..audit import service as audit
from ..calibrations import repository as calibrations
from ..calibrators.service import get_row as get_calibrator_row
from ..exceptions import Conflict, NotFound
from ..ids import new_id
from ..sessions import service as sessions
from . import queue, repository
from .models import JobRow, JobStatus


@dataclass(frozen=True)
class Job:
    """A job's row and, once it has succeeded, the (device, version) it made."""

    row: JobRow
    made: tuple[str, int] | None


def enqueue(db: Session, session_id: str, *, actor: str) -> str:
    """Queue the calibration of a session whose every coil has arrived; returns the job id."""
    session = sessions.get_row(db, session_id)
    n_coils = get_calibrator_row(db, session.calibrator_id).n_coils
    missing = sorted(set(range(n_coils)) - sessions.recordings(db, session_id).keys())
    if missing:
        raise Conflict(
            f"session {session_id!r} lacks the recordings of coil(s) {_ranges(missing)} "
            f"({len(missing)} of {n_coils}); upload each with PUT /v1/sessions/{session_id}/recordings/<coil> first",
            missing=missing,
        )
    for job in repository.of_session(db, session_id):
        if job.status in (JobStatus.queued, JobStatus.running):
            raise Conflict(f"session {session_id!r} is being calibrated already by job {job.id} ({job.status})", job=job.id)
        if job.status == JobStatus.succeeded:
            raise Conflict(f"session {session_id!r} has been calibrated already, by job {job.id}", job=job.id)
    job = JobRow(id=new_id("job"), session_id=session_id, created_by=actor)
    db.add(job)
    audit.record(db, actor=actor, action="job.queued", device=session.device_id, subject=job.id, details={"session": session_id})
    db.commit()
    return job.id


def locking_job(db: Session, session_id: str) -> str | None:
    """The job that closes the session to uploads (queued, running or succeeded), if any."""
    return repository.locking_job_id(db, session_id)


def cancel(db: Session, job_id: str, *, actor: str) -> Job:
    """Cancel a queued or running job (see queue.cancel); returns the job as it is now."""
    queue.cancel(db, job_id, actor=actor)
    return describe(db, job_id)


def describe(db: Session, job_id: str) -> Job:
    job = repository.get(db, job_id)
    if job is None:
        raise NotFound(f"no job {job_id!r}")
    made = calibrations.made_from_session(db, job.session_id) if job.status == JobStatus.succeeded else None
    return Job(job, None if made is None else (made.device_id, made.version))


def _ranges(numbers: list[int]) -> str:
    """Sorted numbers as runs: ``0, 1, 3–30`` (a run of three or more with an en dash)."""
    runs: list[list[int]] = []
    for n in numbers:
        if runs and n == runs[-1][-1] + 1:
            runs[-1].append(n)
        else:
            runs.append([n])
    return ", ".join(f"{r[0]}–{r[-1]}" if len(r) > 2 else ", ".join(map(str, r)) for r in runs)
