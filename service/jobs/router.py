from __future__ import annotations

from fastapi import APIRouter

from ..auth.dependencies import Caller
from ..auth.permissions import V1
from ..dependencies import ReadDB, WriteDB
from . import service
from .schemas import JobAccepted, JobOut

router = APIRouter(prefix=V1, tags=["jobs"])


@router.post("/sessions/{session_id}/calibrate", status_code=202)
def calibrate_session(session_id: str, db: WriteDB, caller: Caller) -> JobAccepted:
    """Queue the calibration; 409 names the coils still missing."""
    return JobAccepted(job=service.enqueue(db, session_id, actor=caller.name))


@router.get("/jobs/{job_id}")
def get_job(job_id: str, db: ReadDB) -> JobOut:
    return JobOut.from_domain(service.describe(db, job_id))


@router.post("/jobs/{job_id}/cancel")
def cancel_job(job_id: str, db: WriteDB, caller: Caller) -> JobOut:
    """Cancel a queued or running job; 409 when it has finished already."""
    return JobOut.from_domain(service.cancel(db, job_id, actor=caller.name))
