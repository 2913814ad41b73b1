"""kill -9 anywhere: in an upload, right after calibrate, in a running job, in a worker; and a full disk.

Each test kills real processes with SIGKILL and restarts them on the same
data dir and database (a SQLite file, or PostgreSQL when the suite runs there).
"""

from __future__ import annotations

import errno
import hashlib
import os
import shutil
import subprocess
import threading

import httpx
import pytest
from databases import on_postgres, sqlite_url
from fault_helpers import alive, audit, job, sigkill, solvers_of, versions_of_session, wait_until
from http_helpers import assert_problem, coil_paths, device_of, register, upload, upload_all, wait_for_job
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from megcal_core.contract import GeometryDocument
from service.calibrations import service as calibrations
from service.calibrations.models import CalibrationVersion
from service.db import Database
from service.models import metadata  # noqa: F401  (registers every table with the ORM)

pytestmark = pytest.mark.database  # run again on PostgreSQL by make test (see the Makefile)

FAST_LEASE = {"lease_seconds": "3", "heartbeat_seconds": "0.5"}


def _partial_files(data_dir) -> list:
    return sorted((data_dir / "tmp").glob("*"))


def _stalled_upload(url: str, token: str, data: bytes, gate: threading.Event, result: dict) -> threading.Thread:
    """PUT ``data`` in a thread, sending half of it and then waiting on ``gate``."""

    def body():
        yield data[: len(data) // 2]
        gate.wait(60)
        yield data[len(data) // 2 :]

    def send() -> None:
        try:
            result["response"] = httpx.put(
                url, content=body(), timeout=60,
                headers={"Authorization": f"Bearer {token}", "Content-Length": str(len(data))},
            )
        except httpx.HTTPError as exc:
            result["error"] = exc

    thread = threading.Thread(target=send, daemon=True)
    thread.start()
    return thread


def test_server_killed_mid_upload_keeps_what_came_before(make_service, session_dir):
    service = make_service(workers="0")
    path = session_dir()
    coils = coil_paths(path)
    with service.client() as client:
        session_id = register(client, path)
        for k in (0, 1):
            assert upload(client, session_id, k, coils[k].read_bytes()).status_code == 201
        before = client.get(f"/v1/sessions/{session_id}").json()["recordings"]
    assert set(before) == {"0", "1"}

    gate, result = threading.Event(), {}
    thread = _stalled_upload(
        f"{service.server.url}/v1/sessions/{session_id}/recordings/2", service.token, coils[2].read_bytes(), gate, result
    )
    # The server has opened its temporary file: it is reading the body.
    wait_until(lambda: _partial_files(service.server.data_dir), "the upload's temporary file")
    service.kill()
    gate.set()
    thread.join(60)
    assert "response" not in result or result["response"].status_code >= 500, result
    assert _partial_files(service.server.data_dir), "the kill should have left the partial file for the restart to sweep"

    service.start()
    assert _partial_files(service.server.data_dir) == []  # swept by the restart
    with service.client() as client:
        after = client.get(f"/v1/sessions/{session_id}").json()["recordings"]
        assert after == before  # coil 2 not received; coils 0 and 1 with the same sha256
        for k in (0, 1):
            assert after[str(k)]["sha256"] == hashlib.sha256(coils[k].read_bytes()).hexdigest()
        # The files on disk are exactly the recorded ones, and intact.
        blobs = service.server.data_dir / "blobs"
        on_disk = {hashlib.sha256(p.read_bytes()).hexdigest() for p in blobs.glob("*.npy")}
        assert on_disk == {after["0"]["sha256"], after["1"]["sha256"]}
        # beside them at most their lock-in statistics, never another's
        assert {p.name for p in blobs.iterdir()} <= {f"{p.stem}{x}" for p in blobs.glob("*.npy") for x in (".npy", ".stats.npz")}
        r = upload(client, session_id, 2, coils[2].read_bytes())
        assert r.status_code == 201, r.text
        assert r.json()["sha256"] == hashlib.sha256(coils[2].read_bytes()).hexdigest()


def test_whole_service_killed_after_calibrate_and_while_a_job_runs(make_service, session_dir):
    service = make_service(workers="1", **FAST_LEASE)
    # the job of a session lasts under a second, so the kill meant to land mid-job may come after
    # it ended (seen once in four CI runs); each of up to three sessions gets its chance
    right_after, *mid_jobs = (session_dir() for _ in range(4))
    with service.client() as client:
        ids = {}
        for path in (right_after, *mid_jobs):
            ids[path] = register(client, path)
            upload_all(client, ids[path], path)

        # Killed the moment the job is accepted.
        r = client.post(f"/v1/sessions/{ids[right_after]}/calibrate")
        assert r.status_code == 202, r.text
        first_job = r.json()["job"]
    service.kill()
    service.start()
    with service.client() as client:
        done = wait_for_job(client, first_job, timeout=180)
        assert done["status"] == "succeeded", done
        assert versions_of_session(client, device_of(right_after), ids[right_after]) == [done["calibration"]["version"]]

    # Killed while the job's solver runs: its lease must run out before it is run again.
    for mid_job in mid_jobs:
        with service.client() as client:
            r = client.post(f"/v1/sessions/{ids[mid_job]}/calibrate")
            assert r.status_code == 202, r.text
            second_job = r.json()["job"]
            wait_until(lambda: job(client, second_job)["stage"] is not None, "the job to be running", timeout=120)
        service.kill()
        service.start()
        with service.client() as client:
            done = wait_for_job(client, second_job, timeout=180)
        assert done["status"] == "succeeded", done
        if done["attempts"] == 2:  # the kill landed mid-job
            break
    with service.client() as client:
        assert done["status"] == "succeeded" and done["attempts"] == 2, done
        device = device_of(mid_job)
        [version] = versions_of_session(client, device, ids[mid_job])
        started = [a for a in audit(client, device) if a["action"] == "job.started" and a["subject"] == second_job]
        assert sorted(a["details"]["attempt"] for a in started) == [1, 2]
        document = GeometryDocument.model_validate(
            {k: v for k, v in client.get(f"/v1/devices/{device}/calibrations/{version}").json().items()
             if k not in ("version", "status")}
        )

    # A double run is harmless: finishing the session again stores nothing new,
    # and the database itself refuses a second version of one session.
    db = Database(service.server.database_url)
    try:
        with db.write() as s:
            again = calibrations.create_version(
                s, device_id=device, session_id=ids[mid_job], job_id=second_job, activate=True, document=document
            )
            s.commit()
        assert again == (version, False)
        with db.write() as s:
            original = s.scalar(select(CalibrationVersion).where(CalibrationVersion.session_id == ids[mid_job]))
            s.add(CalibrationVersion(
                device_id=device, version=version + 100, session_id=ids[mid_job], job_id=second_job, passed=True,
                reasons=[], document=original.document, document_sha256=original.document_sha256,
            ))
            with pytest.raises(IntegrityError):
                s.commit()
    finally:
        db.dispose()
    with service.client() as client:
        assert versions_of_session(client, device, ids[mid_job]) == [version]


def test_worker_killed_mid_job_lease_expires_then_max_attempts_fail_it(make_service, session_dir):
    service = make_service(workers="0", max_attempts="2", lease_seconds="2", heartbeat_seconds="0.3")
    path = session_dir()
    with service.client() as client:
        session_id = register(client, path)
        upload_all(client, session_id, path)
        job_id = client.post(f"/v1/sessions/{session_id}/calibrate").json()["job"]

        for attempt in (1, 2):
            worker = service.start_worker()
            wait_until(lambda: job(client, job_id)["attempts"] == attempt and job(client, job_id)["status"] == "running",
                       f"attempt {attempt} to start", timeout=120)
            [solver] = wait_until(lambda: solvers_of(worker.pid), "the worker's solver process", timeout=60)
            sigkill(worker.pid)  # the worker only, as a crash of it would
            worker.wait(30)
            wait_until(lambda: not alive(solver), "the orphaned solver to stop", timeout=30)
            # The API lives on and still shows the job as running until the lease runs out.
            assert job(client, job_id)["status"] == "running"

        # A third worker finds the job's attempts used up: failed, with the reason.
        service.start_worker()
        final = wait_until(lambda: (j := job(client, job_id))["status"] == "failed" and j, "the job to fail", timeout=60)
        assert final["attempts"] == 2
        assert "gave up after 2 attempts" in final["error"] and "lease expired" in final["error"]
        trail = [a for a in audit(client, device_of(path)) if a["subject"] == job_id]
        assert [a["details"]["attempt"] for a in trail if a["action"] == "job.started"] == [2, 1]  # newest first
        [failed] = [a for a in trail if a["action"] == "job.failed"]
        assert "gave up after 2 attempts" in failed["reason"]
        # A failed job reopens the session: calibrating again runs to the end on the live worker.
        r = client.post(f"/v1/sessions/{session_id}/calibrate")
        assert r.status_code == 202, r.text
        assert wait_for_job(client, r.json()["job"], timeout=180)["status"] == "succeeded"


@pytest.fixture
def tmpfs(tmp_path):
    """tmpfs(options) -> the mount point of a fresh tmpfs mounted with these options, unmounted after the test."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root (CI and this machine run as root)")
    mounts = []

    def mount(options: str):
        point = tmp_path / f"tmpfs-{len(mounts)}"
        point.mkdir()
        subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(point)], check=True)
        mounts.append(point)
        return point

    try:
        yield mount
    finally:
        for point in mounts:
            subprocess.run(["umount", "-l", str(point)], check=False)


@pytest.fixture
def small_disk(tmpfs):
    """A 800 KiB tmpfs: room for two recordings of this suite's size, not three."""
    return tmpfs("size=800k")


def test_disk_full_during_an_upload_is_a_507_and_leaves_nothing(make_service, session_dir, small_disk, tmp_path):
    # The database lives elsewhere (as on PostgreSQL): only the blobs fill the disk.
    elsewhere = {} if on_postgres() else {"database_url": sqlite_url(tmp_path)}
    service = make_service(workers="0", data_dir=str(small_disk / "data"), **elsewhere)
    path = session_dir()
    coils = coil_paths(path)
    assert 2 * coils[0].stat().st_size < 800 * 1024 < 3 * coils[0].stat().st_size
    with service.client() as client:
        session_id = register(client, path)
        for k in (0, 1):
            assert upload(client, session_id, k, coils[k].read_bytes()).status_code == 201
        r = upload(client, session_id, 2, coils[2].read_bytes())
        assert_problem(r, 507, "full", "upload again")
        assert _partial_files(service.server.data_dir) == []
        blobs = service.server.data_dir / "blobs"
        assert len(list(blobs.glob("*.npy"))) == 2  # beside them at most their own lock-in statistics
        assert {p.name for p in blobs.iterdir()} <= {f"{p.stem}{x}" for p in blobs.glob("*.npy") for x in (".npy", ".stats.npz")}
        assert set(client.get(f"/v1/sessions/{session_id}").json()["recordings"]) == {"0", "1"}

        subprocess.run(["mount", "-o", "remount,size=16m", str(small_disk)], check=True)  # space freed
        r = upload(client, session_id, 2, coils[2].read_bytes())
        assert r.status_code == 201, r.text
        assert set(client.get(f"/v1/sessions/{session_id}").json()["recordings"]) == {"0", "1", "2"}


def test_no_file_left_for_the_statistics_is_a_507_and_leaves_nothing(make_service, session_dir, tmpfs, tmp_path):
    # Space aplenty but inodes few: the statistics' temporary file is an upload's second new
    # file, after the blob's, so with one inode free the blob lands and the statistics cannot start.
    disk = tmpfs("size=16m,nr_inodes=64")
    elsewhere = {} if on_postgres() else {"database_url": sqlite_url(tmp_path)}
    service = make_service(workers="0", data_dir=str(disk / "data"), **elsewhere)
    path = session_dir()
    blobs = service.server.data_dir / "blobs"
    with service.client() as client:
        session_id = register(client, path)
        filler = disk / "filler"
        filler.mkdir()
        with pytest.raises(OSError) as full:
            for n in range(64):
                (filler / str(n)).touch()
        assert full.value.errno == errno.ENOSPC
        (filler / "0").unlink()  # one inode free: the blob's
        r = upload(client, session_id, 0, coil_paths(path)[0].read_bytes())
        assert_problem(r, 507, "full", "upload again")
        assert _partial_files(service.server.data_dir) == [] and list(blobs.iterdir()) == []
        assert client.get(f"/v1/sessions/{session_id}").json()["recordings"] == {}

        shutil.rmtree(filler)  # inodes freed
        r = upload(client, session_id, 0, coil_paths(path)[0].read_bytes())
        assert r.status_code == 201, r.text
        assert len(list(blobs.glob("*.stats.npz"))) == 1


def test_disk_full_while_a_fif_upload_spools_is_a_507_and_leaves_nothing(make_service, session_dir, small_disk, tmp_path):
    import mne
    import numpy as np

    from megcal_core.contract import Device
    from service.fif_cage import SPOOL_PREFIX

    elsewhere = {} if on_postgres() else {"database_url": sqlite_url(tmp_path)}
    service = make_service(workers="0", data_dir=str(small_disk / "data"), **elsewhere)
    path = session_dir()
    device = Device.model_validate_json((path / "device.json").read_bytes())
    samples = np.tile(np.load(coil_paths(path)[0]), 3)  # in double precision: a file larger than the disk
    info = mne.create_info([c.name for c in device.channels], 1000.0, "mag")
    mne.io.RawArray(samples, info, verbose="error").save(tmp_path / "big_raw.fif", fmt="double", verbose="error")
    body = (tmp_path / "big_raw.fif").read_bytes()
    assert len(body) > 800 * 1024
    with service.client() as client:
        session_id = register(client, path)
        r = upload(client, session_id, 0, body)
        assert_problem(r, 507, "full", "upload again")
        assert list((service.server.data_dir / "tmp").glob(f"{SPOOL_PREFIX}*")) == []  # the spool went with it
        assert _partial_files(service.server.data_dir) == []
        assert client.get(f"/v1/sessions/{session_id}").json()["recordings"] == {}
