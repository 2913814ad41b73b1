"""Re-uploading a coil: the same bytes are idempotent, other bytes need ?replace=true or If-Match, one of two racers wins.

The rules run in the app in this process (httpx.ASGITransport); the race
runs against the suite's real server, whose database is SQLite in the first
pass of ``make test`` and PostgreSQL in the second.
"""

from __future__ import annotations

import hashlib
import threading

import httpx
import pytest
from http_helpers import assert_problem, coil_paths, register, upload

pytestmark = pytest.mark.database  # run again on PostgreSQL by make test (see the Makefile)


@pytest.fixture
def fresh(api_tech, session_dir):
    path = session_dir()
    return coil_paths(path), register(api_tech, path)


@pytest.fixture
def raced(tech, session_dir):
    path = session_dir()
    return coil_paths(path), register(tech, path)


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _recording(client: httpx.Client, session_id: str, coil: int) -> str | None:
    recordings = client.get(f"/v1/sessions/{session_id}").json()["recordings"]
    return recordings.get(str(coil), {}).get("sha256")


def _uploads_of(client: httpx.Client, session_id: str, device: str) -> list[dict]:
    trail = client.get(f"/v1/devices/{device}/audit", params={"limit": 1000}).json()["items"]
    return [t for t in trail if t["action"] == "recording.uploaded" and t["subject"] == session_id]


def test_a_different_body_is_a_409_naming_both_hashes(api_tech, api, fresh):
    coils, session_id = fresh
    a, b = coils[0].read_bytes(), coils[1].read_bytes()
    assert upload(api_tech, session_id, 0, a).status_code == 201
    blobs = sorted((api.data_dir / "blobs").iterdir())
    body = assert_problem(upload(api_tech, session_id, 0, b), 409, _sha(a), _sha(b), "replace=true", "If-Match")
    assert (body["current_sha256"], body["sha256"]) == (_sha(a), _sha(b))
    assert _recording(api_tech, session_id, 0) == _sha(a)  # nothing changed
    assert sorted((api.data_dir / "blobs").iterdir()) == blobs  # and the refused body left no file


def test_the_same_body_again_is_idempotent(api_tech, api, fresh):
    coils, session_id = fresh
    device = api_tech.get(f"/v1/sessions/{session_id}").json()["device"]
    a = coils[0].read_bytes()
    first = upload(api_tech, session_id, 0, a)
    assert first.status_code == 201 and first.headers["etag"] == f'"{_sha(a)}"'
    blobs = sorted((api.data_dir / "blobs").iterdir())
    again = upload(api_tech, session_id, 0, a)
    assert again.status_code == 200 and again.json() == first.json()
    assert sorted((api.data_dir / "blobs").iterdir()) == blobs  # the second copy was not kept
    assert len(_uploads_of(api_tech, session_id, device)) == 1  # nothing happened, nothing recorded


def test_replace_and_if_match_replace_and_the_audit_keeps_the_old_hash(api_tech, fresh):
    coils, session_id = fresh
    device = api_tech.get(f"/v1/sessions/{session_id}").json()["device"]
    a, b, c = (coils[k].read_bytes() for k in range(3))
    url = f"/v1/sessions/{session_id}/recordings/0"
    assert_problem(api_tech.put(url, content=a, headers={"If-Match": f'"{_sha(a)}"'}), 412, "no recording yet")
    assert upload(api_tech, session_id, 0, a).status_code == 201
    r = api_tech.put(url, content=b, params={"replace": "true"})
    assert r.status_code == 200 and r.json()["sha256"] == _sha(b)
    assert_problem(api_tech.put(url, content=c, headers={"If-Match": f'"{_sha(a)}"'}), 412, _sha(b))
    r = api_tech.put(url, content=c, headers={"If-Match": f'"{_sha(b)}"'})
    assert r.status_code == 200 and _recording(api_tech, session_id, 0) == _sha(c)
    trail = list(reversed(_uploads_of(api_tech, session_id, device)))
    assert [(t["details"]["sha256"], t["details"]["replaced_sha256"]) for t in trail] == [
        (_sha(a), None), (_sha(b), _sha(a)), (_sha(c), _sha(b))
    ]


def test_of_two_concurrent_puts_of_one_coil_exactly_one_wins(server, tokens, raced):
    coils, session_id = raced
    bodies = [coils[0].read_bytes(), coils[1].read_bytes()]
    for coil in range(4):  # a few rounds: each a fresh coil, both bodies sent at once
        barrier = threading.Barrier(2)
        results: list[httpx.Response | None] = [None, None]

        def put(i: int) -> None:
            with server.client(tokens["technician"]) as client:
                barrier.wait()
                results[i] = upload(client, session_id, coil, bodies[i])

        threads = [threading.Thread(target=put, args=(i,)) for i in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        statuses = sorted(r.status_code for r in results)
        assert statuses == [201, 409], [r.text for r in results]
        winner = next(i for i, r in enumerate(results) if r.status_code == 201)
        loser = results[1 - winner]
        assert_problem(loser, 409, _sha(bodies[winner]), _sha(bodies[1 - winner]))
        with server.client(tokens["technician"]) as client:
            assert _recording(client, session_id, coil) == _sha(bodies[winner])
