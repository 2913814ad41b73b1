"""Concurrency: racing activations (both databases), and 40 jobs on 4 worker processes (PostgreSQL)."""

from __future__ import annotations

import threading
import time
from collections import Counter

import httpx
import pytest
from databases import on_postgres
from fault_helpers import audit, job
from http_helpers import cooldown, device_of, register, upload_all

pytestmark = pytest.mark.database  # run again on PostgreSQL by make test (see the Makefile)

N_JOBS = 40
N_WORKERS = 4
N_DEVICES = 4
ROUNDS = 6


def _race(server, token: str, device: str, versions: tuple[int, int], etag: str) -> list[httpx.Response]:
    """Activate two versions at once, both against the same If-Match."""
    barrier, responses = threading.Barrier(2), [None, None]

    def activate(i: int) -> None:
        with server.client(token) as client:
            barrier.wait()
            responses[i] = client.post(
                f"/v1/devices/{device}/calibrations/{versions[i]}/activate",
                json={"reason": f"race {versions[i]}"}, headers={"If-Match": etag},
            )

    threads = [threading.Thread(target=activate, args=(i,)) for i in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    return responses


def test_racing_activations_one_wins_one_412_both_audited(server, tokens, tech, session_dir):
    path = session_dir()
    device = device_of(path)
    cooldown(tech, path)  # version 1, active
    for _ in range(2):  # versions 2 and 3, candidates
        cooldown(tech, session_dir(device_id=device), activate=False)
    with server.client(tokens["admin"]) as admin:
        for round_ in range(ROUNDS):
            active = admin.get(f"/v1/devices/{device}/calibrations/active")
            current = active.json()["version"]
            contenders = tuple(v for v in (1, 2, 3) if v != current)
            responses = _race(server, tokens["admin"], device, contenders, active.headers["etag"])
            codes = sorted(r.status_code for r in responses)
            assert codes == [200, 412], (round_, [r.text for r in responses])
            winner = next(v for v, r in zip(contenders, responses) if r.status_code == 200)
            assert admin.get(f"/v1/devices/{device}/calibrations/active").json()["version"] == winner
        trail = [a for a in audit(admin, device) if a["reason"] and a["reason"].startswith("race ")]
    activated = [a for a in trail if a["action"] == "calibration.activated"]
    refused = [a for a in trail if a["action"] == "calibration.activation_refused"]
    assert len(activated) == ROUNDS and len(refused) == ROUNDS
    assert all(a["details"]["kind"] == "PreconditionFailed" for a in refused)  # the 412s


@pytest.mark.postgres
def test_forty_jobs_on_four_workers_each_run_once(make_service, session_dir):
    if not on_postgres():
        pytest.skip("needs PostgreSQL: set MEGCAL_TEST_DATABASE_URL (make test does when a server answers)")
    # A short lease, renewed every half second: solves that outlast it many times over must keep it.
    lease = 2.0
    service = make_service(workers="0", lease_seconds=str(lease), heartbeat_seconds="0.5")
    # Small sessions: this test is about the queue, not the solver.
    paths = [session_dir(n_sensors=20, duration=0.5, n_coils=12) for _ in range(N_DEVICES)]
    with service.client() as client:
        sessions = []
        for k in range(N_JOBS):
            path = paths[k % N_DEVICES]
            sessions.append((path, register(client, path)))
            upload_all(client, sessions[-1][1], path)
        jobs = []
        for _, session_id in sessions:
            r = client.post(f"/v1/sessions/{session_id}/calibrate")
            assert r.status_code == 202, r.text
            jobs.append(r.json()["job"])

        started = time.monotonic()
        for _ in range(N_WORKERS):
            service.start_worker()
        deadline = started + 600
        pending = list(jobs)
        while pending:
            pending = [j for j in pending if job(client, j)["status"] in ("queued", "running")]
            assert time.monotonic() < deadline, f"{len(pending)} jobs unfinished"
            assert all(w.poll() is None for w in service.workers), "a worker died"
            time.sleep(1.0)
        wall = time.monotonic() - started
        states = [job(client, j) for j in jobs]

        assert [s["status"] for s in states] == ["succeeded"] * N_JOBS, [s["error"] for s in states]
        assert [s["attempts"] for s in states] == [1] * N_JOBS
        trail = [a for path in paths for a in audit(client, device_of(path))]
    starts = Counter(a["subject"] for a in trail if a["action"] == "job.started")
    double_runs = sum(n - 1 for n in starts.values())
    assert starts == Counter({j: 1 for j in jobs})  # each job claimed exactly once: no lease was stolen
    versions = [a for a in trail if a["action"] == "calibration.created"]
    assert sorted(a["details"]["session"] for a in versions) == sorted(s for _, s in sessions)
    for path in paths:
        numbers = sorted(int(a["subject"]) for a in versions if a["device"] == device_of(path))
        assert numbers == list(range(1, N_JOBS // N_DEVICES + 1))
    by_worker = Counter(a["actor"] for a in trail if a["action"] == "job.started")
    assert len(by_worker) >= 2, by_worker
    durations = [(s["finished_at"], s["started_at"]) for s in states]
    longest = max(_seconds(f) - _seconds(s) for f, s in durations)
    logs = "".join(p.read_text() for p in service.base.glob("worker-*.log"))
    assert "lease lost" not in logs and "Traceback" not in logs
    print(
        f"\n{N_JOBS} jobs on {N_WORKERS} workers: {wall:.1f} s wall, longest job {longest:.1f} s "
        f"(lease {lease:g} s), jobs per worker {sorted(by_worker.values())}, double runs {double_runs}"
    )
    assert longest > lease  # the lease had to be renewed to hold


def _seconds(stamp: str) -> float:
    from datetime import datetime

    return datetime.fromisoformat(stamp.replace("Z", "+00:00")).timestamp()
