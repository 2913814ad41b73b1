"""PostgreSQL as database and queue: the claim's SQL, and a server stopped for a few seconds.

The claim test runs on both databases; the outage test stops the local
PostgreSQL cluster and always starts it again (finally), then waits for it.
"""

from __future__ import annotations

import time

import pytest
from databases import base_url, on_postgres, postgres_cluster, wait_for_postgres
from fault_helpers import audit, job, versions_of_session, wait_until
from http_helpers import assert_problem, device_of, register, upload_all, wait_for_job
from sqlalchemy import event

from service.db import run_migrations
from service.jobs import queue
from service.settings import Settings
from service.worker import Worker

pytestmark = pytest.mark.database  # run again on PostgreSQL by make test (see the Makefile)

OUTAGE_SECONDS = 4.0


def test_claims_take_the_lock_each_database_needs(database_url, tmp_path):
    """BEGIN IMMEDIATE on SQLite, FOR UPDATE SKIP LOCKED on PostgreSQL: read from the SQL really sent."""
    run_migrations(database_url)
    worker = Worker(Settings(data_dir=tmp_path, database_url=database_url), name="w")
    sent: list[str] = []
    event.listen(worker.db.engine, "before_cursor_execute", lambda _c, _cur, sql, *_a: sent.append(sql))
    try:
        # the claim's own transaction (an idle Worker.claim asks queue.claimable first, a plain read)
        with worker.db.write() as db:
            assert queue.claim(db, worker="w", lease_seconds=30, max_attempts=3, notifier=worker.notifier) is None
    finally:
        worker.db.dispose()
    sql = " ".join(sent).upper()
    if worker.db.dialect == "postgresql":
        assert "FOR UPDATE OF JOBS SKIP LOCKED" in sql, sent
    else:
        assert sent[0] == "BEGIN IMMEDIATE" and "FOR UPDATE" not in sql, sent


@pytest.mark.postgres
def test_database_outage_answers_503_then_nothing_is_lost(make_service, session_dir):
    if not on_postgres():
        pytest.skip("needs PostgreSQL: set MEGCAL_TEST_DATABASE_URL (make test does when a server answers)")
    # The lease outlasts the outage: a live worker must keep its job through it.
    service = make_service(workers="2", lease_seconds="30", heartbeat_seconds="0.5")
    running, later = session_dir(), session_dir()
    with service.client() as client:
        ids = {path: register(client, path) for path in (running, later)}
        for path in (running, later):
            upload_all(client, ids[path], path)
        r = client.post(f"/v1/sessions/{ids[running]}/calibrate")
        assert r.status_code == 202, r.text
        job_id = r.json()["job"]
        wait_until(lambda: job(client, job_id)["stage"] is not None, "the job to run", timeout=120)

        answers: list[tuple[str, int]] = []
        postgres_cluster("stop")
        try:
            stopped = time.monotonic()
            while time.monotonic() - stopped < OUTAGE_SECONDS:
                for method, url in (
                    ("GET", "/v1/health"),
                    ("GET", f"/v1/jobs/{job_id}"),
                    ("GET", f"/v1/sessions/{ids[later]}"),
                    ("POST", f"/v1/sessions/{ids[later]}/calibrate"),
                ):
                    r = client.request(method, url)
                    answers.append((url, r.status_code))
                    assert_problem(r, 503, "database", "retry")
                    assert r.headers["retry-after"].isdigit()
                time.sleep(0.2)
        finally:
            postgres_cluster("start")
            wait_for_postgres(base_url())
        outage = time.monotonic() - stopped
        print(f"\nPostgreSQL down {outage:.1f} s: {len(answers)} requests, all answered 503 problem+json")
        assert len(answers) >= 8

        # Back: the API answers, the running job ends on its first attempt, the workers take new jobs.
        wait_until(lambda: client.get("/v1/health").status_code == 200, "the API to answer again", timeout=60)
        done = wait_for_job(client, job_id, timeout=180)
        assert done["status"] == "succeeded" and done["attempts"] == 1, done
        r = client.post(f"/v1/sessions/{ids[later]}/calibrate")
        assert r.status_code == 202, r.text
        assert wait_for_job(client, r.json()["job"], timeout=180)["status"] == "succeeded"
        for path in (running, later):  # nothing lost: every recording, one version each, the trail
            assert len(client.get(f"/v1/sessions/{ids[path]}").json()["recordings"]) == len(list(path.glob("coil_*.npy")))
            assert len(versions_of_session(client, device_of(path), ids[path])) == 1
            actions = [a["action"] for a in audit(client, device_of(path))]
            assert actions.count("recording.uploaded") == len(list(path.glob("coil_*.npy")))
            assert actions.count("job.queued") == 1 and actions.count("job.succeeded") == 1
