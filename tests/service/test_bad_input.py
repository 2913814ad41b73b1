"""Bad input, case by case: a clear 4xx, nothing half-stored, nothing executed, and the service answers on.

Every case runs against a `megcal serve` of this module's own (a small
MEGCAL_MAX_UPLOAD_BYTES, no audit throttle) and asserts the status, the
problem+json shape and words of its detail, that every table's row count
and the data directory's files are what they were, and that /v1/health
still answers afterwards.

Decisions these tests pin down: unknown JSON fields are rejected (422, the
detail says so), never ignored; a non-unit normal is normalised, a zero one
rejected; archives and compressed bodies are refused by their first bytes
(415), never unpacked.
"""

from __future__ import annotations

import base64
import gzip
import hashlib
import io
import json
import os
import pickle
import socket
import sqlite3
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import pytest
from http_helpers import assert_problem, cooldown, start_server, stop_server

from megcal_core.io import write_json
from megcal_core.simulate import simulate_session, write_simulated

pytestmark = pytest.mark.database  # run again on PostgreSQL by make test (see the Makefile)

MAX_UPLOAD = 200_000  # bytes: MEGCAL_MAX_UPLOAD_BYTES of this module's server
N_CHANNELS = 12
MARKER = Path(f"/tmp/megcal-pickle-marker-{os.getpid()}")


class _Exploit:
    """Unpickling this would run `touch MARKER`."""

    def __reduce__(self):
        return (os.system, (f"touch {MARKER}",))


def _npy(array: np.ndarray, *, allow_pickle: bool = False) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=allow_pickle)
    return buffer.getvalue()


@dataclass
class World:
    """What this module's server holds before any bad request: one registered session, one calibrated device."""

    url: str
    data_dir: Path
    tokens: dict[str, str]
    device: dict
    calibrator: dict
    session: dict  # session.json without `device`
    session_id: str
    n_coils: int
    other_device: str  # has calibration version 1
    good_recording: bytes = field(repr=False)

    def client(self, role: str = "technician") -> httpx.Client:
        return httpx.Client(base_url=self.url, headers={"Authorization": f"Bearer {self.tokens[role]}"}, timeout=30)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> World:
    data_dir = tmp_path_factory.mktemp("bad-input")
    server, process = start_server(
        data_dir, workers="1", max_upload_bytes=str(MAX_UPLOAD), failed_auth_audit_seconds="0"
    )
    try:
        tokens = {
            role: server.megcal("keys", "create", "--role", role, "--name", f"bad-{role}").stdout.strip().splitlines()[-1]
            for role in ("pipeline", "technician", "admin")
        }
        sim = simulate_session(N_CHANNELS, seed=1, duration=0.5)
        device = json.loads(sim.device.model_dump_json()) | {"id": "bad-helmet"}
        calibrator = json.loads(sim.calibrator.model_dump_json())
        session = json.loads(sim.session.model_dump_json(exclude={"device"}))
        with server.client(tokens["technician"]) as tech:
            # Another device, calibrated once: its version 1 is what the activation case aims at.
            other = write_simulated(tmp_path_factory.mktemp("other"), sim)
            write_json(other / "device.json", sim.device.model_copy(update={"id": "other-helmet"}))
            write_json(other / "session.json", sim.session.model_copy(update={"device": "other-helmet"}))
            cooldown(tech, other)
            assert tech.post("/v1/devices", json=device).status_code == 201
            r = tech.post("/v1/devices/bad-helmet/sessions", json=session)
            assert r.status_code == 201, r.text
        yield World(
            url=server.url,
            data_dir=data_dir,
            tokens=tokens,
            device=device,
            calibrator=calibrator,
            session=session,
            session_id=r.json()["id"],
            n_coils=len(calibrator["coils"]),
            other_device="other-helmet",
            good_recording=(other / "coil_0.npy").read_bytes(),
        )
    finally:
        stop_server(process)


def snapshot(world: World) -> tuple[dict[str, int], list[tuple[str, int | None]]]:
    """Row counts of every table, and every file of the data dir (with its size, for blobs and partial uploads)."""
    with sqlite3.connect(f"file:{world.data_dir / 'megcal.db'}?mode=ro", uri=True) as db:
        tables = [t for (t,) in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")]
        counts = {t: db.execute(f'SELECT count(*) FROM "{t}"').fetchone()[0] for t in tables}
    files = []
    for path in sorted(world.data_dir.rglob("*")):
        if path.is_file():
            rel = path.relative_to(world.data_dir)
            sized = rel.parts[0] in ("blobs", "tmp")
            files.append((str(rel), path.stat().st_size if sized else None))
    return counts, files


def assert_still_answers(world: World) -> None:
    r = httpx.get(f"{world.url}/v1/health", timeout=10)
    assert r.status_code == 200 and r.json() == {"status": "ok"}


# ---------------------------------------------------------------- the cases


@dataclass(frozen=True)
class Case:
    name: str
    method: str
    path: str  # formatted with the world's session id, device and coil count
    status: int
    words: tuple[str, ...]
    json: object = None
    content: bytes | None = None
    headers: dict[str, str] = field(default_factory=dict)
    role: str = "technician"


def _with(doc: dict, path: tuple, value) -> dict:
    doc = json.loads(json.dumps(doc))
    target = doc
    for key in path[:-1]:
        target = target[key]
    if value is _DELETE:
        del target[path[-1]]
    else:
        target[path[-1]] = value
    return doc


_DELETE = object()
JSON = {"Content-Type": "application/json"}
UPLOAD = "/v1/sessions/{session_id}/recordings/0"


def _json_cases(w: World) -> list[Case]:
    dev, cal, ses = w.device, w.calibrator, w.session
    d = "/v1/devices"
    c = "/v1/calibrators"
    s = "/v1/devices/bad-helmet/sessions"
    raw_dev = json.dumps(_with(dev, ("id",), "fresh-helmet"))
    first_x = json.dumps(dev["channels"][0]["position"][0])
    dup = _with(dev, ("id",), "dup-helmet")
    dup["channels"][1]["name"] = dup["channels"][0]["name"]
    collinear = _with(cal, ("id",), "line-cal")
    for k, coil in enumerate(collinear["coils"]):
        coil["position"] = [0.01 * k, 0.0, 0.0]
    return [
        # broken JSON, wrong types, missing and extra fields
        Case("broken-json", "POST", s, 422, ("not valid JSON",), content=b'{"sfreq": 1000,', headers=JSON),
        Case("json-array", "POST", s, 422, ("object",), content=b"[]", headers=JSON),
        Case("empty-json-body", "POST", s, 422, ("not valid JSON",), content=b" ", headers=JSON),
        Case("sfreq-a-string", "POST", s, 422, ("sfreq", "number"), json=ses | {"sfreq": "fast"}),
        Case("activate-not-bool", "POST", s, 422, ("activate", "boolean"), json=ses | {"activate": "perhaps"}),
        Case("missing-calibrator", "POST", s, 422, ("calibrator", "required"), json=_with(ses, ("calibrator",), _DELETE)),
        Case("extra-field", "POST", s, 422, ("sfrequency", "unknown fields are rejected"), json=ses | {"sfrequency": 1}),
        Case("device-id-a-number", "POST", d, 422, ("id", "string"), json=_with(dev, ("id",), 5)),
        Case("channels-a-string", "POST", d, 422, ("channels",), json=_with(dev, ("id",), "x1") | {"channels": "all"}),
        Case("device-extra-field", "POST", d, 422, ("helmet_size", "unknown fields"), json=dev | {"id": "x2", "helmet_size": 3}),
        Case("channel-extra-field", "POST", d, 422, ("channels[0].colour", "unknown fields"),
             json=_with(_with(dev, ("id",), "x3"), ("channels", 0, "colour"), "red")),
        # NaN and infinities: Python's json writes and reads NaN/Infinity; huge exponents overflow to inf
        Case("nan-token", "POST", d, 422, ("channels[0].position[0]", "finite"),
             content=raw_dev.replace(first_x, "NaN", 1).encode(), headers=JSON),
        Case("infinity-token", "POST", d, 422, ("channels[0].position[0]", "finite"),
             content=raw_dev.replace(first_x, "Infinity", 1).encode(), headers=JSON),
        Case("minus-infinity-token", "POST", d, 422, ("channels[0].position[0]", "finite"),
             content=raw_dev.replace(first_x, "-Infinity", 1).encode(), headers=JSON),
        Case("huge-exponent", "POST", d, 422, ("channels[0].position[0]", "finite"),
             content=raw_dev.replace(first_x, "1e999", 1).encode(), headers=JSON),
        Case("nan-sfreq", "POST", s, 422, ("sfreq", "finite"), content=json.dumps(ses | {"sfreq": float("nan")}).encode(), headers=JSON),
        Case("nan-gain", "POST", d, 422, ("channels[3].gain", "finite"),
             content=json.dumps(_with(_with(dev, ("id",), "x4"), ("channels", 3, "gain"), float("inf"))).encode(), headers=JSON),
        # normals, channels, coils
        Case("zero-normal", "POST", d, 422, ("channels[2].normal", "non-zero"),
             json=_with(_with(dev, ("id",), "x5"), ("channels", 2, "normal"), [0, 0, 0])),
        Case("zero-coil-normal", "POST", c, 422, ("coils[1].normal", "non-zero"),
             json=_with(_with(cal, ("id",), "x6"), ("coils", 1, "normal"), [0.0, 0.0, 0.0])),
        Case("duplicate-channel-names", "POST", d, 422, ("channels", "unique", dev["channels"][0]["name"]), json=dup),
        Case("no-channels", "POST", d, 422, ("channels", "at least 1"), json=_with(dev, ("id",), "x7") | {"channels": []}),
        Case("no-coils", "POST", c, 422, ("coils", "at least 3"), json=_with(cal, ("id",), "x8") | {"coils": []}),
        Case("two-coils", "POST", c, 422, ("coils", "at least 3"), json=_with(cal, ("id",), "x9") | {"coils": cal["coils"][:2]}),
        Case("collinear-coils", "POST", c, 422, ("one line",), json=collinear),
        Case("negative-moment", "POST", c, 422, ("coils[0].moment", "greater than 0"),
             json=_with(_with(cal, ("id",), "x10"), ("coils", 0, "moment"), -1e-7)),
        # sampling rate and drive frequency
        Case("zero-sfreq", "POST", s, 422, ("sfreq", "greater than 0"), json=ses | {"sfreq": 0}),
        Case("negative-sfreq", "POST", s, 422, ("sfreq", "greater than 0", "got -1000"), json=ses | {"sfreq": -1000}),
        Case("drive-at-nyquist", "POST", s, 422, ("drive_frequency", "nyquist"),
             json=ses | {"drive_frequency": ses["sfreq"] / 2}),
        Case("drive-above-nyquist", "POST", s, 422, ("drive_frequency", "nyquist"),
             json=ses | {"drive_frequency": ses["sfreq"] * 3}),
        Case("negative-drive", "POST", s, 422, ("drive_frequency", "greater than 0"), json=ses | {"drive_frequency": -12.5}),
        # unknown references
        Case("unknown-device", "POST", "/v1/devices/no-such-helmet/sessions", 404, ("no device 'no-such-helmet'",), json=ses),
        Case("unknown-calibrator", "POST", s, 404, ("no calibrator 'no-such-cal'",), json=ses | {"calibrator": "no-such-cal"}),
        # ids that are paths, or very long
        Case("device-id-dotdot", "POST", d, 422, ("id", "pattern"), json=_with(dev, ("id",), "../../etc")),
        Case("device-id-absolute", "POST", d, 422, ("id", "pattern"), json=_with(dev, ("id",), "/etc/passwd")),
        Case("device-id-10kB", "POST", d, 422, ("id", "pattern"), json=_with(dev, ("id",), "a" * 10_000)),
        Case("calibrator-id-dotdot", "POST", c, 422, ("id", "pattern"), json=_with(cal, ("id",), "..")),
        Case("session-calibrator-dotdot", "POST", s, 422, ("calibrator", "pattern"), json=ses | {"calibrator": "../x"}),
        # content types and sizes
        Case("session-as-text", "POST", s, 415, ("Content-Type: application/json", "text/plain"),
             content=json.dumps(ses).encode(), headers={"Content-Type": "text/plain"}),
        Case("session-without-content-type", "POST", s, 415, ("no Content-Type",), content=json.dumps(ses).encode()),
        Case("session-as-form", "POST", s, 415, ("application/x-www-form-urlencoded",),
             content=b"sfreq=1000", headers={"Content-Type": "application/x-www-form-urlencoded"}),
        Case("calibrator-as-xml", "POST", c, 415, ("application/xml",), content=b"<calibrator/>",
             headers={"Content-Type": "application/xml"}),
        Case("oversized-json", "POST", c, 413, ("at most",),
             content=b'{"id": "big", "coils": [' + b'{"position": [0, 0, 0]},' * 800_000 + b"]}", headers=JSON),
        Case("oversized-label", "POST", s, 422, ("label", "at most 200"), json=ses | {"label": "x" * 10_000}),
    ]


def _upload_cases(w: World) -> list[Case]:
    n = N_CHANNELS
    good = w.good_recording
    digest = base64.b64encode(hashlib.sha256(b"something else").digest()).decode()
    npz = io.BytesIO()
    np.savez(npz, coil_0=np.zeros((n, 100)))
    zipped = io.BytesIO()
    with zipfile.ZipFile(zipped, "w") as archive:
        archive.writestr("coil_0.npy", good)
    huge_header = ("{'descr': '<f8', 'fortran_order': False, 'shape': (%d, 10000000000), }" % n).ljust(117) + "\n"
    return [
        Case("wrong-channel-count", "PUT", UPLOAD, 422, (f"{n - 1} channels", f"expected shape ({n}, n_times)"),
             content=_npy(np.zeros((n - 1, 100)))),
        Case("complex-dtype", "PUT", UPLOAD, 422, ("complex128", "float32 or float64"), content=_npy(np.zeros((n, 100), complex))),
        Case("int-dtype", "PUT", UPLOAD, 422, ("int64", "float32 or float64"), content=_npy(np.zeros((n, 100), np.int64))),
        Case("float16-dtype", "PUT", UPLOAD, 422, ("float16",), content=_npy(np.zeros((n, 100), np.float16))),
        Case("structured-dtype", "PUT", UPLOAD, 422, ("dtype", "float32 or float64"),
             content=_npy(np.zeros((n, 100), [("x", "<f8")]))),
        Case("object-array", "PUT", UPLOAD, 422, ("python objects", "float32 or float64"),
             content=_npy(np.full((n, 4), 1.5, dtype=object), allow_pickle=True)),
        Case("pickle-exploit-npy", "PUT", UPLOAD, 422, ("python objects",),
             content=_npy(np.array([[_Exploit()] * 2] * n, dtype=object), allow_pickle=True)),
        Case("bare-pickle", "PUT", UPLOAD, 422, ("not a valid .npy",), content=pickle.dumps(_Exploit())),
        Case("nan-samples", "PUT", UPLOAD, 422, ("NaN or infinite",), content=_npy(np.full((n, 100), np.nan))),
        Case("inf-sample", "PUT", UPLOAD, 422, ("NaN or infinite",),
             content=_npy(np.where(np.arange(n * 100).reshape(n, 100) == 777, np.inf, 0.0))),
        Case("one-dimensional", "PUT", UPLOAD, 422, ("expected (n_channels, n_times)",), content=_npy(np.zeros(n * 100))),
        Case("one-sample", "PUT", UPLOAD, 422, ("at least 2",), content=_npy(np.zeros((n, 1)))),
        Case("truncated", "PUT", UPLOAD, 400, ("content-length", "declares"), content=good[: len(good) // 2]),
        Case("random-bytes", "PUT", UPLOAD, 422, ("not a valid .npy",), content=np.random.default_rng(5).bytes(4096)),
        Case("empty-body", "PUT", UPLOAD, 422, ("not a valid .npy",), content=b""),
        Case("npz", "PUT", UPLOAD, 415, ("zip archive", ".npz", "plain .npy"), content=npz.getvalue()),
        Case("zip", "PUT", UPLOAD, 415, ("zip archive",), content=zipped.getvalue()),
        Case("gzip", "PUT", UPLOAD, 415, ("gzip",), content=gzip.compress(good)),
        Case("gzip-content-encoding", "PUT", UPLOAD, 415, ("gzip",), content=gzip.compress(good),
             headers={"Content-Encoding": "gzip"}),
        Case("hdf5", "PUT", UPLOAD, 415, ("HDF5",), content=b"\x89HDF\r\n\x1a\n" + b"\0" * 512),
        Case("digest-mismatch", "PUT", UPLOAD, 400, ("Repr-Digest", "damaged"), content=good,
             headers={"Repr-Digest": f"sha-256=:{digest}:"}),
        Case("digest-malformed", "PUT", UPLOAD, 400, ("sha-256=:",), content=good, headers={"Repr-Digest": "sha-256=abc"}),
        Case("digest-wrong-length", "PUT", UPLOAD, 400, ("32 bytes",), content=good,
             headers={"Repr-Digest": f"sha-256=:{base64.b64encode(b'short').decode()}:"}),
        Case("content-length-over-limit", "PUT", UPLOAD, 413, ("MEGCAL_MAX_UPLOAD_BYTES",), content=_npy(np.zeros((n, 3000)))),
        Case("header-declares-too-much", "PUT", UPLOAD, 413, ("declares", "MEGCAL_MAX_UPLOAD_BYTES"),
             content=b"\x93NUMPY\x01\x00v\x00" + huge_header.encode()),
        Case("coil-out-of-range", "PUT", "/v1/sessions/{session_id}/recordings/{n_coils}", 404,
             ("there is no coil", "coils 0..{last}"), content=good),
        Case("coil-negative", "PUT", "/v1/sessions/{session_id}/recordings/-1", 422, ("coil", "greater than or equal to 0"),
             content=good),
        Case("coil-not-a-number", "PUT", "/v1/sessions/{session_id}/recordings/first", 422, ("coil", "integer"), content=good),
        Case("coil-30-digits", "PUT", "/v1/sessions/{session_id}/recordings/" + "9" * 30, 422, ("coil", "less than"),
             content=good),
        Case("unknown-session", "PUT", "/v1/sessions/ses_nope/recordings/0", 404, ("no session 'ses_nope'",), content=good),
    ]


def _other_cases(w: World) -> list[Case]:
    long = "a" * 10_000
    return [
        Case("calibrate-incomplete", "POST", "/v1/sessions/{session_id}/calibrate", 409, ("lacks the recordings", "coil(s) 0–30 (31 of 31)")),
        Case("calibrate-unknown-session", "POST", "/v1/sessions/ses_nope/calibrate", 404, ("no session",)),
        Case("activate-version-0", "POST", "/v1/devices/other-helmet/calibrations/0/activate", 422,
             ("version", "greater than or equal to 1"), json={"reason": "x"}, role="admin"),
        Case("activate-30-digit-version", "POST", "/v1/devices/other-helmet/calibrations/" + "9" * 30 + "/activate", 422,
             ("version", "less than"), json={"reason": "x"}, role="admin"),
        Case("activate-without-reason", "POST", "/v1/devices/other-helmet/calibrations/1/activate", 422,
             ("reason", "required"), json={}, role="admin"),
        Case("activate-blank-reason", "POST", "/v1/devices/other-helmet/calibrations/1/activate", 422,
             ("reason",), json={"reason": "   "}, role="admin"),
        Case("get-30-digit-version", "GET", "/v1/devices/other-helmet/calibrations/" + "9" * 30, 422, ("version", "less than")),
        Case("get-negative-version", "GET", "/v1/devices/other-helmet/calibrations/-3", 422, ("version", "greater than")),
        Case("dotdot-device", "GET", "/v1/devices/..%2F..%2Fetc%2Fpasswd", 404, ()),
        Case("encoded-dotdot-device", "GET", "/v1/devices/%2e%2e%2f%2e%2e%2fetc", 404, ()),
        Case("absolute-device", "GET", "/v1/devices/%2Fetc%2Fpasswd", 404, ()),
        Case("dotdot-session", "GET", "/v1/sessions/..%2F..%2Fmegcal.db", 404, ()),
        Case("dotdot-calibrator", "GET", "/v1/calibrators/..", 404, ()),
        Case("dotdot-job", "GET", "/v1/jobs/..%2Fjob", 404, ()),
        Case("long-device", "GET", f"/v1/devices/{long}", 404, ("no device",)),
        Case("long-session", "GET", f"/v1/sessions/{long}", 404, ("no session",)),
        Case("long-calibrator", "GET", f"/v1/calibrators/{long}", 404, ("no calibrator",)),
        Case("long-job", "GET", f"/v1/jobs/{long}", 404, ("job",)),
        Case("long-session-upload", "PUT", f"/v1/sessions/{long}/recordings/0", 404, ("no session",), content=b"x"),
        Case("bad-cursor", "GET", "/v1/devices/other-helmet/calibrations?cursor=%00%ff", 400, ("cursor",)),
        Case("limit-zero", "GET", "/v1/devices/other-helmet/audit?limit=0", 422, ("limit",)),
        Case("unknown-route", "GET", "/v1/helmets", 404, ("no route /v1/helmets",)),
        Case("unknown-root-route", "GET", "/etc/passwd", 404, ("no route",)),
        Case("wrong-method", "PATCH", "/v1/devices", 405, ("PATCH is not allowed", "GET, POST")),
        Case("delete-session", "DELETE", "/v1/sessions/{session_id}", 405, ("DELETE is not allowed",)),
        Case("put-on-calibrate", "PUT", "/v1/sessions/{session_id}/calibrate", 405, ("allowed: POST",)),
    ]


# ------------------------------------------------------- issue 17: inputs that would exhaust the host, the last 500s


def _zeros_fif(w: World) -> bytes:
    """Zeros for the world's device channels, as MNE writes a FIF raw file (0.1 s data buffers)."""
    import tempfile

    from fif_mutations import fif_bytes

    names = [c["name"] for c in w.device["channels"]]
    with tempfile.TemporaryDirectory() as tmp:
        return fif_bytes(np.zeros((len(names), 500)), names, w.session["sfreq"], Path(tmp) / "zeros_raw.fif")


def _hardening_cases(w: World) -> list[Case]:
    import struct

    from fif_mutations import DATA_BUFFER, looping, tags, with_skip

    fif = _zeros_fif(w)
    huge_tag = bytearray(fif)
    struct.pack_into(">i", huge_tag, next(t for t in tags(fif) if t[1] == DATA_BUFFER)[0] + 8, 2**31 - 16)
    header = b"{'descr': '<f8', 'fortran_order': False, 'shape': (%d, 4), 'x': '''" % N_CHANNELS  # never closes
    header += b" " * (118 - len(header) - 1) + b"\n"
    untokenizable = b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header + bytes(8 * 4 * N_CHANNELS)
    cursor = {k: base64.urlsafe_b64encode(json.dumps({"before": v}).encode()).decode() for k, v in (("big", 2**64), ("bool", True))}
    version = "/v1/devices/other-helmet/calibrations/" + str(2**64)
    return [
        Case("fif-looping", "PUT", UPLOAD, 422, ("repeats or goes back",), content=looping(fif)),
        Case("fif-looping-session", "POST", "/v1/sessions/{session_id}/recordings?trigger=STI101", 422,
             ("repeats or goes back",), content=looping(fif)),
        Case("fif-looping-device", "POST", "/v1/devices?id=looping-device", 422, ("repeats or goes back",), content=looping(fif)),
        Case("fif-truncated-half", "PUT", UPLOAD, 422, ("truncated",), content=fif[: len(fif) // 2]),
        Case("fif-tag-size-near-2-31", "PUT", UPLOAD, 422, ("claims 2147483632 bytes",), content=bytes(huge_tag)),
        Case("fif-skip-over-cap", "PUT", UPLOAD, 413, ("data skips", "MEGCAL_MAX_UPLOAD_BYTES"), content=with_skip(fif, 1000)),
        Case("npy-header-does-not-tokenize", "PUT", UPLOAD, 422, ("not a valid .npy",), content=untokenizable),
        Case("cursor-beyond-64-bits", "GET", f"/v1/devices/other-helmet/calibrations?cursor={cursor['big']}", 400, ("cursor",)),
        Case("cursor-boolean", "GET", f"/v1/audit?cursor={cursor['bool']}", 400, ("cursor",), role="admin"),
        Case("report-version-beyond-64-bits", "GET", f"{version}/report", 422, ("version", "less than")),
        Case("pdf-version-beyond-64-bits", "GET", f"{version}/report.pdf", 422, ("version", "less than")),
        Case("figure-version-beyond-64-bits", "GET", f"{version}/plots/displacement.svg", 422, ("version", "less than")),
        Case("text-body-over-the-cap", "POST", "/v1/calibrators", 413, ("MEGCAL_MAX_BODY_BYTES",),
             content=b"x" * (16 * 2**20 + 1), headers={"Content-Type": "text/plain"}),
    ]


def _all_case_names() -> list[str]:
    # Case lists are built from the live world; their names are fixed, so they can be listed without it.
    stub = World(
        "", Path(), {}, {"id": "x", "channels": [{"name": n, "position": [0.0, 0, 0]} for n in "abcd"]},
        {"id": "c", "coils": [{"position": [0.0, 0, 0], "normal": [0, 0, 1]}] * 3}, {"sfreq": 1000.0, "calibrator": "c"}, "", 3, "", b"\x93NUMPY",
    )
    return [c.name for c in (*_json_cases(stub), *_upload_cases(stub), *_other_cases(stub), *_hardening_cases(stub))]


CASE_NAMES = _all_case_names()


@pytest.fixture(scope="module")
def cases(world) -> dict[str, Case]:
    built = (*_json_cases(world), *_upload_cases(world), *_other_cases(world), *_hardening_cases(world))
    return {c.name: c for c in built}


def _send(world: World, case: Case) -> httpx.Response:
    fmt = {"session_id": world.session_id, "n_coils": world.n_coils}
    with world.client(case.role) as client:
        return client.request(
            case.method, case.path.format(**fmt), json=case.json, content=case.content, headers=case.headers
        )


@pytest.mark.parametrize("name", CASE_NAMES)
def test_bad_input_is_refused_cleanly(world, cases, name):
    case = cases[name]
    before = snapshot(world)
    response = _send(world, case)
    words = [w.format(last=world.n_coils - 1) for w in case.words]
    body = assert_problem(response, case.status, *words)
    assert 400 <= response.status_code < 500
    assert body["detail"] and body["instance"].startswith("/")
    assert "Traceback" not in response.text and 'File "' not in response.text
    assert snapshot(world) == before, f"{name} changed the database or the data directory"
    assert not MARKER.exists(), "a pickle in an upload was executed"
    assert_still_answers(world)


def test_the_case_list_covers_the_issue():
    """The issue's list, by name: a case dropped from the table fails here."""
    required = {
        "broken-json", "sfreq-a-string", "missing-calibrator", "extra-field", "nan-token", "infinity-token",
        "huge-exponent", "zero-normal", "duplicate-channel-names", "no-coils", "zero-sfreq", "negative-sfreq",
        "drive-at-nyquist", "unknown-device", "unknown-calibrator", "wrong-channel-count", "complex-dtype", "int-dtype",
        "object-array", "nan-samples", "inf-sample", "truncated", "random-bytes", "pickle-exploit-npy",
        "coil-out-of-range", "digest-mismatch", "content-length-over-limit", "calibrate-incomplete", "dotdot-device",
        "encoded-dotdot-device", "absolute-device", "long-device", "unknown-route", "wrong-method", "oversized-json",
        "session-as-text", "npz", "gzip",
    }
    assert required <= set(CASE_NAMES), sorted(required - set(CASE_NAMES))
    assert len(CASE_NAMES) == len(set(CASE_NAMES))


# ------------------------------------------------------- cases with a story


def test_a_non_unit_normal_is_normalised(world):
    device = _with(world.device, ("id",), "unnormal-helmet")
    device["channels"][0]["normal"] = [0.0, 0.0, 7.0]
    with world.client() as tech:
        r = tech.post("/v1/devices", json=device)
    assert r.status_code == 201, r.text
    assert r.json()["channels"][0]["normal"] == [0.0, 0.0, 1.0]


def test_activating_a_version_of_another_device_is_refused_and_audited(world):
    """bad-helmet has no versions; other-helmet's version 1 cannot be activated through it. Only the refusal is kept."""
    counts, files = snapshot(world)
    with world.client("admin") as admin:
        r = admin.post("/v1/devices/bad-helmet/calibrations/1/activate", json={"reason": "wrong helmet"})
        assert_problem(r, 404, "device 'bad-helmet' has no calibration version 1")
        trail = admin.get("/v1/devices/bad-helmet/audit").json()["items"]
        other = admin.get("/v1/devices/other-helmet").json()
    after_counts, after_files = snapshot(world)
    assert after_files == files
    assert after_counts == counts | {"audit_records": counts["audit_records"] + 1}
    assert trail[0]["action"] == "calibration.activation_refused" and trail[0]["reason"] == "wrong helmet"
    assert other["id"] == "other-helmet"  # untouched
    with world.client("pipeline") as pipeline:
        assert pipeline.get("/v1/devices/other-helmet/calibrations/active").status_code == 200
    assert_still_answers(world)


def test_a_refused_activation_by_a_technician_is_audited(world):
    with world.client("technician") as tech:
        r = tech.post("/v1/devices/other-helmet/calibrations/1/activate", json={"reason": "not mine to decide"})
        assert_problem(r, 403, "needs role admin")
    with world.client("admin") as admin:
        [record] = admin.get("/v1/audit", params={"action": "calibration.activation_refused", "limit": 1}).json()["items"]
    assert record["actor"] == "bad-technician" and record["device"] == "other-helmet"


def test_failed_authentication_is_audited_for_admins(world):
    with httpx.Client(base_url=world.url, timeout=10) as anonymous:
        r = anonymous.get("/v1/devices", headers={"Authorization": "Bearer mgc_forged-token-0123456789"})
        assert_problem(r, 401, "unknown or has been revoked")
        assert_problem(anonymous.get("/v1/sessions/ses_x"), 401, "Authorization: Bearer")
    with world.client("admin") as admin:
        page = admin.get("/v1/audit", params={"action": "auth.failed", "limit": 2}).json()
    newest, older = page["items"]
    assert newest["actor"] == "unauthenticated@127.0.0.1" and newest["device"] is None
    assert newest["subject"] == "GET /v1/sessions/{session_id}" and "Authorization" in newest["reason"]
    assert older["subject"] == "GET /v1/devices" and "revoked" in older["reason"]
    assert "mgc_forged" not in json.dumps(page)  # a token, even a wrong one, is never written down
    for role in ("pipeline", "technician"):
        with world.client(role) as client:
            assert_problem(client.get("/v1/audit"), 403, "needs role admin")


def test_a_revoked_key_is_refused_at_once(world):
    env = os.environ | {"MEGCAL_DATA_DIR": str(world.data_dir)}
    import subprocess
    import sys

    def megcal(*args):
        return subprocess.run([sys.executable, "-m", "service.cli", *args], env=env, capture_output=True, text=True, check=True)

    token = megcal("keys", "create", "--role", "technician", "--name", "soon-gone").stdout.strip().splitlines()[-1]
    with httpx.Client(base_url=world.url, headers={"Authorization": f"Bearer {token}"}, timeout=10) as client:
        assert client.get("/v1/devices").status_code == 200  # a connection kept open across the revocation
        megcal("keys", "revoke", "soon-gone")
        assert_problem(client.get("/v1/devices"), 401, "revoked")
    listing = megcal("keys", "list").stdout
    assert token not in listing and "soon-gone" in listing


def test_keys_are_stored_only_as_hashes(world):
    with sqlite3.connect(f"file:{world.data_dir / 'megcal.db'}?mode=ro", uri=True) as db:
        stored = [row for row in db.execute("SELECT * FROM api_keys")]
    dump = json.dumps(stored, default=str)
    for token in world.tokens.values():
        assert len(token) >= 40  # 32 random bytes, url-safe base64, after the prefix
        assert token not in dump and token.removeprefix("mgc_") not in dump
        assert hashlib.sha256(token.encode()).hexdigest() in dump


def test_an_oversized_streaming_upload_is_cut_off_early(world):
    """A chunked body 50 times the limit, whose .npy header says as much: answered 413 while the client is
    still sending (the header is judged before any data is kept), nothing kept."""
    before = snapshot(world)
    host, port = world.url.removeprefix("http://").split(":")
    shape = "{'descr': '<f8', 'fortran_order': False, 'shape': (%d, %d), }" % (N_CHANNELS, 50 * MAX_UPLOAD // 96)
    header = b"\x93NUMPY\x01\x00v\x00" + (shape.ljust(117) + "\n").encode()
    chunk = b"\0" * 16384
    total = 50 * MAX_UPLOAD
    sent = 0
    reply = b""
    with socket.create_connection((host, int(port)), timeout=10) as conn:
        conn.sendall(
            (
                f"PUT /v1/sessions/{world.session_id}/recordings/0 HTTP/1.1\r\nHost: {host}\r\n"
                f"Authorization: Bearer {world.tokens['technician']}\r\nTransfer-Encoding: chunked\r\n\r\n"
            ).encode()
        )
        conn.setblocking(False)
        conn.sendall(b"%x\r\n%s\r\n" % (len(header), header))
        deadline = time.monotonic() + 30
        while sent < total and time.monotonic() < deadline:
            try:
                reply += conn.recv(65536)
                if b"\r\n\r\n" in reply:
                    break
            except BlockingIOError:
                pass
            except ConnectionError:
                break
            try:
                conn.send(b"%x\r\n%s\r\n" % (len(chunk), chunk))
                sent += len(chunk)
            except BlockingIOError:
                time.sleep(0.01)
            except (BrokenPipeError, ConnectionResetError):
                break
        conn.setblocking(True)
        conn.settimeout(10)
        try:
            while b"\r\n\r\n" not in reply:
                data = conn.recv(65536)
                if not data:
                    break
                reply += data
        except (ConnectionError, TimeoutError):
            pass
    assert reply.startswith(b"HTTP/1.1 413"), reply[:300]
    assert b"application/problem+json" in reply.split(b"\r\n\r\n")[0].lower()
    assert sent < total / 2, f"the server let {sent} of {total} bytes in before refusing"
    time.sleep(0.2)
    assert snapshot(world) == before
    assert list((world.data_dir / "tmp").iterdir()) == []
    assert_still_answers(world)


def test_nothing_ran_from_any_pickle():
    assert not MARKER.exists()

