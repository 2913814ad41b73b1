"""POST /v1/jobs/{id}/cancel: a queued job at once, a running one by its worker killing the solve."""

from __future__ import annotations

from itertools import count
from pathlib import Path

import pytest
from databases import fresh_database
from fault_helpers import Service, audit, children_of, job, solvers_of, versions_of_session, wait_until
from http_helpers import assert_problem, calibrate, coil_paths, cooldown, device_of, register, upload, upload_all

pytestmark = pytest.mark.database  # run again on PostgreSQL by make test (see the Makefile)

_keys = count()

# A session whose solver process runs about 1.5 s (its imports 0.8 s, a first calibrate() of
# 120 sensors x 31 coils x 4 s 0.8 s, measured): seen running by a 0.05 s poll, and cancelled mid-way.
LONG = {"n_sensors": 120, "duration": 4.0}


def _key(service: Service, role: str) -> tuple[str, str]:
    """A new key of this role on the service: (name, token)."""
    name = f"cancel-{role}-{next(_keys)}"
    token = service.server.megcal("keys", "create", "--role", role, "--name", name).stdout.strip().splitlines()[-1]
    return name, token


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    """A service with one worker, whose solver process the running-job test watches."""
    with fresh_database("cancel") as url:
        service = Service(tmp_path_factory.mktemp("cancel"), url, workers="1")
        try:
            service.start()
            yield service
        finally:
            service.close()


def _cancelled_entries(client, device: str, job_id: str) -> list[dict]:
    return [a for a in audit(client, device) if a["action"] == "job.cancelled" and a["subject"] == job_id]


def test_a_queued_job_is_cancelled_at_once_and_its_session_reopens(make_service, session_dir):
    service = make_service(workers="0")  # no worker: the job stays queued
    name, token = _key(service, "technician")
    path = session_dir()
    with service.server.client(token) as tech:
        session_id = register(tech, path)
        upload_all(tech, session_id, path)
        r = tech.post(f"/v1/sessions/{session_id}/calibrate")
        assert r.status_code == 202, r.text
        job_id = r.json()["job"]
        assert job(tech, job_id)["status"] == "queued"

        r = tech.post(f"/v1/jobs/{job_id}/cancel")
        assert r.status_code == 200, r.text
        cancelled = r.json()
        assert cancelled["id"] == job_id and cancelled["status"] == "cancelled"
        assert name in cancelled["error"] and cancelled["finished_at"] is not None
        assert job(tech, job_id) == cancelled

        [entry] = _cancelled_entries(tech, device_of(path), job_id)
        assert entry["actor"] == name and entry["details"]["was"] == "queued"

        # Cancelled is final; the session takes uploads and a new calibrate again.
        assert_problem(tech.post(f"/v1/jobs/{job_id}/cancel"), 409, job_id, "cancelled")
        r = upload(tech, session_id, 0, coil_paths(path)[0].read_bytes())
        assert r.status_code in (200, 201), r.text
        r = tech.post(f"/v1/sessions/{session_id}/calibrate")
        assert r.status_code == 202, r.text
        assert r.json()["job"] != job_id


def test_a_running_job_is_cancelled_and_its_solver_killed(service, session_dir):
    name, token = _key(service, "technician")
    path = session_dir(**LONG)
    device = device_of(path)
    [worker] = [p for p in children_of(service.process.pid) if b"worker" in Path(f"/proc/{p}/cmdline").read_bytes()]
    with service.server.client(token) as tech:
        session_id = register(tech, path)
        upload_all(tech, session_id, path)
        r = tech.post(f"/v1/sessions/{session_id}/calibrate")
        assert r.status_code == 202, r.text
        job_id = r.json()["job"]
        [solver] = wait_until(lambda: job(tech, job_id)["status"] == "running" and solvers_of(worker),
                              "the job's solver to run", timeout=60)

        r = tech.post(f"/v1/jobs/{job_id}/cancel")
        assert r.status_code == 200, r.text
        assert r.json()["status"] == "cancelled" and name in r.json()["error"]
        # The worker sees it at its next heartbeat and kills the solve, well before it would have ended.
        wait_until(lambda: solver not in solvers_of(worker), "the cancelled job's solver to stop", timeout=15)
        done = job(tech, job_id)
        assert done["status"] == "cancelled" and name in done["error"] and done["calibration"] is None
        assert versions_of_session(tech, device, session_id) == []
        [entry] = _cancelled_entries(tech, device, job_id)
        assert entry["actor"] == name and entry["details"]["was"] == "running"

        # The same worker takes the session's next calibrate, which now succeeds.
        again = calibrate(tech, session_id)
        assert again["status"] == "succeeded", again
        assert versions_of_session(tech, device, session_id) == [again["calibration"]["version"]]


def test_a_finished_job_cannot_be_cancelled(service, session_dir):
    _, token = _key(service, "technician")
    with service.server.client(token) as tech:
        done = cooldown(tech, session_dir())
        r = tech.post(f"/v1/jobs/{done['id']}/cancel")
        assert_problem(r, 409, done["id"], "succeeded", "only a queued or running job")
        assert job(tech, done["id"])["status"] == "succeeded"
        assert_problem(tech.post("/v1/jobs/job_none/cancel"), 404, "job_none")


def test_a_pipeline_may_not_cancel(service, session_dir):
    _, tech_token = _key(service, "technician")
    _, pipeline_token = _key(service, "pipeline")
    with service.server.client(tech_token) as tech, service.server.client(pipeline_token) as pipeline:
        path = session_dir()
        session_id = register(tech, path)
        upload_all(tech, session_id, path)
        job_id = tech.post(f"/v1/sessions/{session_id}/calibrate").json()["job"]
        assert_problem(pipeline.post(f"/v1/jobs/{job_id}/cancel"), 403, "needs role technician")
        assert wait_until(lambda: job(tech, job_id)["status"] not in ("queued", "running"), "the job to end")
        assert job(tech, job_id)["status"] == "succeeded"
