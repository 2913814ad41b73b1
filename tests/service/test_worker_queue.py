"""The queue's claim, lease and retry rules, on a real database (SQLite file or PostgreSQL), without HTTP."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from datetime import timedelta

import numpy as np
import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import update

from megcal_core.simulate import simulate_session
from service.calibrators import service as calibrators
from service.db import Database, run_migrations, utcnow
from service.devices import service as devices
from service.jobs import service as jobs
from service.jobs.models import JobRow
from service.models import metadata
from service.notifications.service import Notifier
from service.sessions import service as sessions
from service.sessions.models import RecordingRow, SessionRow
from service.sessions.schemas import SessionCreate
from service.settings import Settings
from service.worker import Outcome, Worker

from fault_helpers import alive
from http_helpers import DURATION, N_SENSORS

pytestmark = pytest.mark.database  # run again on PostgreSQL by make test (see the Makefile)


@pytest.fixture
def settings(tmp_path, database_url) -> Settings:
    settings = Settings(
        data_dir=tmp_path, database_url=database_url, max_attempts=2, lease_seconds=30, heartbeat_seconds=0.2
    )
    run_migrations(settings.sqlalchemy_url)
    return settings


@pytest.fixture
def job_id(settings, tmp_path) -> str:
    """A queued job whose recordings are recorded (the files hold garbage)."""
    sim = simulate_session(10, seed=0, duration=0.1, n_coils=4)
    db = Database(settings.sqlalchemy_url)
    with db.write() as s:
        calibrators.register(s, sim.calibrator, actor="t")
        devices.register(s, sim.device, actor="t")
        body = SessionCreate.model_validate(sim.session.model_dump(exclude={"device"}))
        session_id = sessions.register(s, sim.device.id, body, actor="t").id
        for k in range(4):
            blob = f"blob_{k:032x}"
            (tmp_path / "blobs" / f"{blob}.npy").parent.mkdir(exist_ok=True)
            (tmp_path / "blobs" / f"{blob}.npy").write_bytes(b"not an npy file")
            s.add(RecordingRow(session_id=session_id, coil=k, bytes=15, sha256="0" * 64, blob=blob,
                               received_at=utcnow(), received_by="t"))
        s.commit()
        job = jobs.enqueue(s, session_id, actor="t")
    db.dispose()
    return job


def _job(settings, job_id) -> JobRow:
    db = Database(settings.sqlalchemy_url)
    with db.read() as s:
        job = s.get(JobRow, job_id)
    db.dispose()
    return job


def _expire_lease(settings, job_id) -> None:
    db = Database(settings.sqlalchemy_url)
    with db.write() as s:
        s.execute(update(JobRow).where(JobRow.id == job_id).values(lease_expires_at=utcnow() - timedelta(seconds=1)))
        s.commit()
    db.dispose()


def test_migrations_match_the_models(settings):
    db = Database(settings.sqlalchemy_url)
    with db.engine.connect() as conn:
        assert compare_metadata(MigrationContext.configure(conn), metadata) == []
    db.dispose()


def test_one_claim_per_job_and_reclaim_after_the_lease(settings, job_id):
    a, b = Worker(settings, name="a"), Worker(settings, name="b")
    claim = a.claim()
    assert claim is not None and claim.job_id == job_id and claim.attempt == 1
    assert b.claim() is None  # held by a's lease
    _expire_lease(settings, job_id)  # a died
    reclaim = b.claim()
    assert reclaim is not None and reclaim.attempt == 2
    job = _job(settings, job_id)
    assert (job.status, job.worker, job.attempts) == ("running", "b", 2)
    a._finish(claim, Outcome(error="a late result"))
    assert _job(settings, job_id).status == "running"  # a no longer owns it: its late result is ignored
    _expire_lease(settings, job_id)  # b died too: max_attempts (2) reached
    assert a.claim() is None
    job = _job(settings, job_id)
    assert job.status == "failed" and "gave up after 2 attempts" in job.error


def test_unusable_recordings_fail_the_job_with_a_plain_message(settings, job_id):
    worker = Worker(settings, name="w")
    worker.run(worker.claim())
    worker.close()
    job = _job(settings, job_id)
    assert job.status == "failed" and job.attempts == 1
    assert "is not a valid .npy file" in job.error and "Traceback" not in job.error


def test_a_stored_session_this_release_cannot_read_fails_its_job_and_not_the_worker(settings, job_id):
    """A document stored under another contract (here: a sampling rate no release accepts) is the
    job's failure, named, not an exception that ends the worker's loop and, on every reclaim, the next."""
    db = Database(settings.sqlalchemy_url)
    with db.write() as s:
        row = s.get(SessionRow, s.get(JobRow, job_id).session_id)
        row.document = json.dumps({**json.loads(row.document), "sfreq": -1.0})
        s.commit()
    db.dispose()
    worker = Worker(settings, name="w")
    worker.run(worker.claim())  # returns: the worker stands
    worker.close()
    job = _job(settings, job_id)
    assert job.status == "failed" and job.attempts == 1
    assert "does not read as this release's session contract" in job.error and "sfreq" in job.error
    assert "Traceback" not in job.error


def test_a_crashed_solver_leaves_the_worker_standing_and_the_job_queued(settings, job_id):
    worker = Worker(settings, name="w")
    claim = worker.claim()
    runner = threading.Thread(target=worker.run, args=(claim,))
    runner.start()
    deadline = time.monotonic() + 30
    # this worker's solver (other tests in this process may have children of their own)
    while worker.solver.pid is None and time.monotonic() < deadline:
        time.sleep(0.01)
    os.kill(worker.solver.pid, signal.SIGKILL)  # as the OOM killer would
    runner.join(30)
    job = _job(settings, job_id)
    assert job.status == "queued" and job.attempts == 1 and "killed by signal 9" in job.error
    assert worker.claim().attempt == 2  # and the worker goes on
    worker.close()


def _simulated_job(settings, sim, device_id: str) -> tuple[str, str]:
    """A queued job of a real simulated session (its recordings stored as blobs); (session id, job id)."""
    db = Database(settings.sqlalchemy_url)
    device = sim.device.model_copy(update={"id": device_id})
    with db.write() as s:
        if device_id.endswith("-a"):
            calibrators.register(s, sim.calibrator, actor="t")
        devices.register(s, device, actor="t")
        body = SessionCreate.model_validate(sim.session.model_dump(exclude={"device"}))
        session_id = sessions.register(s, device_id, body, actor="t").id
        for k in range(len(sim.calibrator.coils)):
            blob = f"blob_{device_id.endswith('-b'):016x}{k:016x}"
            path = settings.data_dir / "blobs" / f"{blob}.npy"
            path.parent.mkdir(exist_ok=True)
            np.save(path, sim.recording(k, np.float32), allow_pickle=False)
            s.add(RecordingRow(session_id=session_id, coil=k, bytes=path.stat().st_size, sha256="0" * 64, blob=blob,
                               received_at=utcnow(), received_by="t"))
        s.commit()
        job = jobs.enqueue(s, session_id, actor="t")
    db.dispose()
    return session_id, job


def test_a_segfaulting_solver_fails_its_job_and_the_next_job_on_the_worker_succeeds(tmp_path, database_url):
    """A real SIGSEGV in the warm solver (a test-only setting) fails that job; the worker's next job succeeds."""
    sim = simulate_session(N_SENSORS, seed=1, duration=DURATION)
    settings = Settings(data_dir=tmp_path, database_url=database_url, max_attempts=1, heartbeat_seconds=0.2)
    run_migrations(settings.sqlalchemy_url)
    crashing, crashing_job = _simulated_job(settings, sim, "helmet-a")
    _, next_job = _simulated_job(settings, sim, "helmet-b")
    worker = Worker(settings.model_copy(update={"solver_segfault_session": crashing}), name="w")
    try:
        worker.solver.start()
        crashed_pid = worker.solver.pid
        worker.run(worker.claim())
        job = _job(settings, crashing_job)
        assert job.status == "failed" and "killed by signal 11" in job.error, job.error
        claim = worker.claim()
        assert claim.job_id == next_job
        worker.run(claim)
        assert _job(settings, next_job).status == "succeeded", _job(settings, next_job).error
        assert worker.solver.pid not in (None, crashed_pid)  # a fresh solver, still warm for the job after
    finally:
        worker.close()


def test_the_solver_stays_warm_across_jobs_and_is_replaced_after_max_jobs(tmp_path, database_url):
    """Two jobs in one solver process (no start per job); MEGCAL_SOLVER_MAX_JOBS=2 retires it after the second."""
    sim = simulate_session(N_SENSORS, seed=1, duration=DURATION)
    settings = Settings(data_dir=tmp_path, database_url=database_url, heartbeat_seconds=0.2, solver_max_jobs=2)
    run_migrations(settings.sqlalchemy_url)
    first = _simulated_job(settings, sim, "helmet-a")[1]
    second = _simulated_job(settings, sim, "helmet-b")[1]
    worker = Worker(settings, name="w")
    try:
        worker.run(worker.claim())
        solver_pid = worker.solver.pid
        assert _job(settings, first).status == "succeeded" and solver_pid is not None and alive(solver_pid)
        worker.run(worker.claim())
        assert _job(settings, second).status == "succeeded"
        assert worker.solver.pid is None and not alive(solver_pid)  # retired after its 2nd job
    finally:
        worker.close()


def test_each_transition_checks_the_state_it_leaves(settings, job_id):
    """A claim that is not the job's current one (lost lease, cancel) can change nothing."""
    from service.errors import Conflict
    from service.jobs import queue

    db, notifier = Database(settings.sqlalchemy_url), Notifier(settings)
    try:
        with db.write() as s:
            claim = queue.claim(s, worker="a", lease_seconds=30, max_attempts=2, notifier=notifier)
        stale = queue.Claim(claim.job_id, claim.session_id, claim.device_id, claim.attempt, "b")  # not b's job
        with db.write() as s:
            assert not queue.renew(s, stale, lease_seconds=30)
            assert not queue.progress(s, stale, stage="solve", value=0.5)
            assert not queue.requeue(s, stale) and not queue.fail(s, stale, "b's error", notifier=notifier)
            assert queue.progress(s, claim, stage="solve", value=0.5) and queue.renew(s, claim, lease_seconds=30)
        with db.write() as s:
            queue.cancel(s, job_id, actor="t")
        with db.write() as s:  # cancelled: the worker's transitions are refused, and so is a second cancel
            assert not queue.renew(s, claim, lease_seconds=30) and not queue.fail(s, claim, "late", notifier=notifier)
            assert queue.is_cancelled(s, job_id)
            with pytest.raises(Conflict, match="has finished \\(cancelled\\)"):
                queue.cancel(s, job_id, actor="t")
        job = _job(settings, job_id)
        assert (job.status, job.error, job.progress) == ("cancelled", "cancelled by t", 0.5)
    finally:
        db.dispose()
