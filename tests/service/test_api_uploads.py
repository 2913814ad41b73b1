"""Recording uploads: checked while they stream, kept only whole, replaceable until calibration."""

from __future__ import annotations

import asyncio
import base64
import hashlib
import io
import json
import socket

import numpy as np
import pytest
from http_helpers import assert_problem, calibrate, coil_paths, register, upload
from sqlalchemy import create_engine, text

from service.errors import BadRequest, ContentTooLarge
from service.storage import BlobStore
from service.uploads import Body, UploadTarget, receive, spool

pytestmark = pytest.mark.database  # run again on PostgreSQL by make test (see the Makefile)


def _npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return buffer.getvalue()


def _n_channels(path) -> int:
    return len(json.loads((path / "device.json").read_text())["channels"])


def _kept(server) -> tuple[list, list]:
    return sorted((server.data_dir / "blobs").iterdir()), sorted((server.data_dir / "tmp").iterdir())


@pytest.fixture
def fresh(tech, session_dir):
    path = session_dir()
    return path, register(tech, path)


@pytest.mark.parametrize(
    ("make", "status", "words"),
    [
        (lambda n: np.zeros((n, 100), dtype=np.int16), 422, ["dtype int16", "float32 or float64"]),
        (lambda n: np.zeros((n - 1, 100)), 422, ["channels", "expected shape"]),
        (lambda n: np.zeros((n * 100,)), 422, ["expected (n_channels, n_times)"]),
        (lambda n: np.full((n, 100), np.nan, dtype=np.float32), 422, ["NaN or infinite"]),
        (lambda n: np.zeros((n, 1)), 422, ["at least 2"]),
    ],
    ids=["int16", "wrong-channel-count", "1-d", "nan", "one-sample"],
)
def test_a_bad_recording_is_refused_and_leaves_nothing(server, tech, pipeline, fresh, make, status, words):
    path, session_id = fresh
    before = _kept(server)
    r = upload(tech, session_id, 0, _npy(make(_n_channels(path))))
    assert_problem(r, status, *words)
    assert pipeline.get(f"/v1/sessions/{session_id}").json()["recordings"] == {}
    assert _kept(server) == before


def test_an_infinity_deep_in_a_large_recording_is_found(server, tech, fresh):
    path, session_id = fresh
    data = np.zeros((_n_channels(path), 20_000), dtype=np.float64)  # several check batches
    data[-1, -3] = np.inf
    assert_problem(upload(tech, session_id, 0, _npy(data)), 422, "NaN or infinite")


def test_not_an_npy_file(tech, fresh):
    _, session_id = fresh
    assert_problem(upload(tech, session_id, 0, b"\x00\x01 certainly not numpy"), 422, "not a valid .npy")
    # A zip (an .npz) is refused by its first bytes, never unpacked.
    assert_problem(upload(tech, session_id, 0, b"PK\x03\x04 certainly not numpy"), 415, "zip archive", "plain .npy")


def test_truncated_and_overlong_bodies(server, tech, fresh):
    path, session_id = fresh
    data = coil_paths(path)[0].read_bytes()
    before = _kept(server)
    # Content-Length checked against the header before the body is read on.
    assert_problem(upload(tech, session_id, 0, data[:-8]), 400, "content-length", "declares")
    # Without Content-Length (chunked), the byte count is checked as it streams.
    assert_problem(tech.put(f"/v1/sessions/{session_id}/recordings/0", content=iter([data[:-8]])), 400, "truncated")
    assert_problem(tech.put(f"/v1/sessions/{session_id}/recordings/0", content=iter([data + b"x" * 8])), 422, "longer")
    assert _kept(server) == before


def test_repr_digest_is_checked(tech, pipeline, fresh):
    path, session_id = fresh
    data = coil_paths(path)[0].read_bytes()
    good = base64.b64encode(hashlib.sha256(data).digest()).decode()
    wrong = base64.b64encode(hashlib.sha256(b"other").digest()).decode()
    assert_problem(upload(tech, session_id, 0, data, **{"Repr-Digest": f"sha-256=:{wrong}:"}), 400, "Repr-Digest")
    assert_problem(upload(tech, session_id, 0, data, **{"Repr-Digest": "sha-256=deadbeef"}), 400, "sha-256=:")
    r = upload(tech, session_id, 0, data, **{"Repr-Digest": f"sha-512=:AAAA:, sha-256=:{good}:"})
    assert r.status_code == 201 and r.headers["repr-digest"] == f"sha-256=:{good}:"


def test_too_large_by_content_length(server, tokens, fresh):
    """Refused on the header alone: the client announces 5 GiB and sends a few bytes."""
    _, session_id = fresh
    host, port = server.url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=10) as conn:
        conn.sendall(
            (
                f"PUT /v1/sessions/{session_id}/recordings/0 HTTP/1.1\r\nHost: {host}\r\n"
                f"Authorization: Bearer {tokens['technician']}\r\nContent-Length: {5 * 2**30}\r\n\r\n"
            ).encode()
            + b"\x93NUMPY"
        )
        reply = b""
        while b"\r\n\r\n" not in reply or not reply.rstrip().endswith(b"}"):
            chunk = conn.recv(65536)
            assert chunk, f"connection closed after {reply!r}"
            reply += chunk
    head, _, body = reply.decode().partition("\r\n\r\n")
    assert head.startswith("HTTP/1.1 413")
    assert "application/problem+json" in head
    assert "MEGCAL_MAX_UPLOAD_BYTES" in json.loads(body)["detail"]


def test_too_large_while_streaming(tmp_path):
    """Without Content-Length, the limit is enforced by counting (here before the header is even complete)."""
    store = BlobStore(tmp_path)
    target = UploadTarget("ses_x", "dev", 0, n_channels=4)
    data = _npy(np.zeros((4, 10_000)))

    async def chunks():
        for i in range(0, len(data), 4096):
            yield data[i : i + 4096]

    with pytest.raises(ContentTooLarge, match="at most 1000 bytes"):
        asyncio.run(receive(chunks(), target, store, content_length=None, repr_digest=None, max_bytes=1000))
    assert list(store.blob_dir.iterdir()) == [] and list(store.tmp_dir.iterdir()) == []


def test_a_spooled_body_is_held_to_its_content_length_and_repr_digest(tmp_path):
    """A FIF body is spooled before it is read: the same two checks as an .npy's, and nothing is left behind."""
    store = BlobStore(tmp_path)
    data = b"FIF body " * 1000

    async def spool_it(content_length=None, repr_digest=None, max_bytes=10**6):
        async def chunks():
            yield data

        return await spool(Body(chunks(), content_length, repr_digest), store, max_bytes=max_bytes, name="coil 0")

    with pytest.raises(ContentTooLarge, match="coil 0 may be at most 1000 bytes.*Content-Length is 9000"):
        asyncio.run(spool_it(content_length=len(data), max_bytes=1000))
    wrong = base64.b64encode(hashlib.sha256(b"other").digest()).decode()
    with pytest.raises(BadRequest, match="Repr-Digest says"):
        asyncio.run(spool_it(repr_digest=f"sha-256=:{wrong}:"))
    with pytest.raises(BadRequest, match="9000 bytes arrived; Content-Length says 9001"):
        asyncio.run(spool_it(content_length=len(data) + 1))
    assert list(store.tmp_dir.iterdir()) == []
    good = base64.b64encode(hashlib.sha256(data).digest()).decode()
    path, size, sha256 = asyncio.run(spool_it(content_length=len(data), repr_digest=f"sha-256=:{good}:"))
    assert (path.read_bytes(), size, sha256) == (data, len(data), hashlib.sha256(data).hexdigest())


def test_unknown_session_and_coil(tech, fresh):
    path, session_id = fresh
    data = coil_paths(path)[0].read_bytes()
    assert_problem(upload(tech, "ses_nope", 0, data), 404, "no session")
    n_coils = len(coil_paths(path))
    assert_problem(upload(tech, session_id, n_coils, data), 404, f"0..{n_coils - 1}")


def test_reupload_until_calibration_starts(server, tech, pipeline, fresh):
    path, session_id = fresh
    coils = coil_paths(path)
    first = upload(tech, session_id, 0, coils[1].read_bytes())
    assert first.status_code == 201
    replaced = tech.put(f"/v1/sessions/{session_id}/recordings/0", params={"replace": "true"}, content=coils[0].read_bytes())
    assert replaced.status_code == 200, replaced.text
    recordings = pipeline.get(f"/v1/sessions/{session_id}").json()["recordings"]
    assert recordings["0"]["sha256"] == hashlib.sha256(coils[0].read_bytes()).hexdigest()

    # Calibrating with coils missing is refused, naming them.
    r = tech.post(f"/v1/sessions/{session_id}/calibrate")
    body = assert_problem(r, 409, "coil(s) 1–30 (30 of 31)")
    assert body["missing"] == list(range(1, len(coils)))

    for k, coil in list(enumerate(coils))[1:]:
        assert upload(tech, session_id, k, coil.read_bytes()).status_code == 201
    job = calibrate(tech, session_id)
    assert job["status"] == "succeeded"
    assert_problem(upload(tech, session_id, 0, coils[0].read_bytes()), 409, "no more recordings")
    assert_problem(tech.post(f"/v1/sessions/{session_id}/calibrate"), 409, "calibrated already")


def test_every_kept_file_is_a_recorded_recording(server):
    """Replaced and refused uploads leave no file behind: the blob store holds exactly what the database records."""
    engine = create_engine(server.database_url)
    with engine.connect() as db:
        recorded = set(db.scalars(text("SELECT blob FROM recordings")))
    engine.dispose()
    blobs = server.data_dir / "blobs"
    files = {p.stem for p in blobs.glob("*.npy")}
    assert recorded and files == recorded
    # beside them only their lock-in statistics: a replaced or refused blob's go with it
    assert {p.name for p in blobs.iterdir()} <= {f"{k}.npy" for k in recorded} | {f"{k}.stats.npz" for k in recorded}
    assert list((server.data_dir / "tmp").iterdir()) == []
