"""Hardening (issue 17): inputs that would exhaust the host, the last 500s, header tricks, names and files.

The FIF files are written by MNE (:class:`mne.io.RawArray`) and then
damaged byte by byte where the FIF format says a pointer or a count lives
(``fif_mutations.py``), so that the damage is what a hostile client can
send. The fault tests run against a real ``megcal serve`` of this module's
own (SQLite, or PostgreSQL when MEGCAL_TEST_DATABASE_URL is set) and
measure its resident memory (``VmRSS`` of the serving process) around each
attack. Sections: the tag chain and the cage without a server; the high
items against the server; a seeded FIF fuzz; reports; the low items.
"""

from __future__ import annotations

import os
import select
import socket
import struct
import time
from pathlib import Path

import httpx
import mne
import numpy as np
import pytest
from fault_helpers import children_of
from fif_mutations import DATA_BUFFER, fif_bytes, looping, mutants, tags, with_next, with_skip
from http_helpers import assert_problem, coil_paths, register

from megcal_core.contract import Device, Session
from megcal_core.errors import SessionError
from megcal_core.fif_check import check_tag_chain
from megcal_core.simulate import simulate_session, write_simulated
from service import fif_cage
from service.errors import Unprocessable
from service.storage import BlobStore

def fif_of(directory: Path, coil: int = 0) -> bytes:
    """Coil ``coil``'s simulated samples as a FIF raw file written by MNE, channels named as the device's."""
    device = Device.model_validate_json((directory / "device.json").read_bytes())
    sfreq = Session.model_validate_json((directory / "session.json").read_bytes()).sfreq
    samples = np.load(coil_paths(directory)[coil])
    return fif_bytes(samples, [c.name for c in device.channels], sfreq, directory / f"coil_{coil}_raw.fif")


def rss(pid: int) -> int:
    """Resident memory of a process, bytes."""
    for line in (Path("/proc") / str(pid) / "status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError(f"no VmRSS for {pid}")


def spools(data_dir: Path) -> list[Path]:
    return sorted((data_dir / "tmp").glob("fif-*"))


# ---------------------------------------------------------------- the tag chain, without a server


@pytest.fixture(scope="module")
def small_fif(tmp_path_factory) -> bytes:
    path = tmp_path_factory.mktemp("fif") / "small_raw.fif"
    info = mne.create_info(["MEG 0111", "MEG 0121"], 1000.0, "mag")
    mne.io.RawArray(np.zeros((2, 3000)), info, verbose="error").save(path, verbose="error")
    return path.read_bytes()


def _check(tmp_path, data: bytes) -> int:
    path = tmp_path / "x_raw.fif"
    path.write_bytes(data)
    return check_tag_chain(path, name="the file")


def test_an_mne_file_passes_the_tag_chain_check(tmp_path, small_fif):
    assert _check(tmp_path, small_fif) == len(tags(small_fif))


@pytest.mark.parametrize("where", ["itself", "back"])
def test_a_next_pointer_that_repeats_or_goes_back_is_refused(tmp_path, small_fif, where):
    buffers = [t for t in tags(small_fif) if t[1] == DATA_BUFFER]
    target = buffers[1][0] if where == "itself" else buffers[0][0]
    with pytest.raises(SessionError, match="repeats or goes back"):
        _check(tmp_path, with_next(small_fif, buffers[1][0], target))


def test_a_truncated_file_and_a_tag_size_near_2_31_are_refused(tmp_path, small_fif):
    with pytest.raises(SessionError, match="truncated"):
        _check(tmp_path, small_fif[: len(small_fif) // 2])
    buffer = next(t for t in tags(small_fif) if t[1] == DATA_BUFFER)[0]
    huge = bytearray(small_fif)
    struct.pack_into(">i", huge, buffer + 8, 2**31 - 16)
    with pytest.raises(SessionError, match="claims 2147483632 bytes"):
        _check(tmp_path, bytes(huge))


# ---------------------------------------------------------------- the cage, without a server


def _forever(path: Path) -> None:
    while True:
        time.sleep(0.05)


def _hog(path: Path) -> None:
    hoard = []
    while True:
        hoard.append(bytearray(64 * 2**20))


def test_the_cage_kills_a_child_at_its_time_and_memory_limits(tmp_path, small_fif):
    path = tmp_path / "upload_raw.fif"
    path.write_bytes(small_fif)
    limits = fif_cage.CageLimits(seconds=1.0, address_space_bytes=1024 * 2**20)
    for function in (_forever, _hog):
        start = time.monotonic()
        with pytest.raises(Unprocessable, match=r"could not be read within 1 s / 1024 MB"):
            fif_cage.run(limits, "coil 0", function, path)
        # 1 s of limit, plus a fork-server start (about 1 s) on a loaded host
        assert time.monotonic() - start < 10
    # the fork server stays; no child of it may outlive its limit
    forkservers = [pid for pid in children_of(os.getpid()) if b"forkserver" in Path(f"/proc/{pid}/cmdline").read_bytes()]
    assert forkservers and all(not children_of(pid) for pid in forkservers), "a caged child outlived its limit"


def test_a_killed_servers_spools_are_swept_and_a_live_ones_kept(tmp_path):
    store = BlobStore(tmp_path)
    live = fif_cage.spool_directory(store)
    dead = store.tmp_dir / f"fif-{socket.gethostname()}.{2**22 + 7}.abc"  # above pid_max: no such process
    (dead / "blobs").mkdir(parents=True)
    (dead / "upload_raw.fif").write_bytes(b"x")
    assert fif_cage.sweep_spools(store) == 1
    assert spools(tmp_path) == [live]


# ---------------------------------------------------------------- against a real server


N_SENSORS = 12
# bytes: MEGCAL_MAX_UPLOAD_BYTES of this module's server, the size of an .npy
# of (12, 20834) float64 (128 bytes of header), so that a file can sit exactly at it
MAX_UPLOAD = 128 + 8 * N_SENSORS * 20834
FAILED_AUTH_WINDOW = 2.0  # s: MEGCAL_FAILED_AUTH_AUDIT_SECONDS of this module's server


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """A `megcal serve` of this module's own (SQLite or PostgreSQL), a technician token and a session for FIFs."""
    from databases import fresh_database
    from fault_helpers import Service

    with fresh_database("hardening") as url:
        base = tmp_path_factory.mktemp("hardening")
        service = Service(
            base, url, max_upload_bytes=str(MAX_UPLOAD), fif_parse_seconds="5", workers="0",
            failed_auth_audit_seconds=str(FAILED_AUTH_WINDOW),
        )
        service.start()
        try:
            sim = simulate_session(N_SENSORS, seed=1, duration=1.0)
            directory = write_simulated(base / "session", sim)
            client = service.client()
            session_id = register(client, directory, activate=False)
            yield service, client, directory, session_id
        finally:
            service.close()


def test_a_looping_fif_is_refused_quickly_everywhere_and_leaves_no_spool(served):
    service, client, directory, session_id = served
    bad = looping(fif_of(directory))
    before = rss(service.process.pid)
    for method, url, params in (
        ("PUT", f"/v1/sessions/{session_id}/recordings/0", {}),
        ("POST", f"/v1/sessions/{session_id}/recordings", {"trigger": "STI101"}),
        ("POST", "/v1/devices", {"id": "from-a-looping-fif"}),
    ):
        start = time.monotonic()
        r = client.request(method, url, params=params, content=bad, timeout=60)
        assert time.monotonic() - start <= 15, (url, time.monotonic() - start)
        assert_problem(r, 422, "repeats or goes back")
    assert rss(service.process.pid) - before < 200 * 2**20
    assert spools(service.server.data_dir) == []
    assert client.get(f"/v1/sessions/{session_id}").json()["recordings"] == {}
    assert client.get("/v1/devices/from-a-looping-fif").status_code == 404


def _raw_post(url: str, path: str, body_bytes: int, *, chunked: bool, token: str | None = None) -> tuple[int, float]:
    """POST ``body_bytes`` of text over a plain socket until the server answers; (status, seconds)."""
    host, port = url.removeprefix("http://").split(":")
    framing = "Transfer-Encoding: chunked" if chunked else f"Content-Length: {body_bytes}"
    auth = f"Authorization: Bearer {token}\r\n" if token else ""
    head = f"POST {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: text/plain\r\n{auth}{framing}\r\n\r\n"
    chunk = b"x" * 2**20
    start = time.monotonic()
    with socket.create_connection((host, int(port)), timeout=10) as s:
        s.sendall(head.encode())
        sent = 0
        # Send until the server answers (or stops reading and closes): a sane server answers long before the end.
        while sent < body_bytes and not select.select([s], [], [], 0)[0]:
            try:
                s.sendall(f"{len(chunk):x}\r\n".encode() + chunk + b"\r\n" if chunked else chunk)
            except (BrokenPipeError, ConnectionResetError):
                break
            sent += len(chunk)
        answer = b""
        while b"\r\n" not in answer:
            answer += s.recv(65536)
    return int(answer.split()[1]), time.monotonic() - start


@pytest.mark.parametrize("chunked", [False, True], ids=["content-length", "chunked"])
def test_a_large_body_is_refused_before_it_is_read(served, chunked):
    service, _, _, _ = served
    before = rss(service.process.pid)
    status, seconds = _raw_post(service.server.url, "/v1/calibrators", 200 * 2**20, chunked=chunked)
    assert status == 401 and seconds <= 5, (status, seconds)
    status, seconds = _raw_post(service.server.url, "/v1/calibrators", 200 * 2**20, chunked=chunked, token=service.token)
    assert status == 413 and seconds <= 5, (status, seconds)
    assert rss(service.process.pid) - before < 100 * 2**20


def test_a_fif_whose_data_skip_expands_past_the_cap_is_refused(served):
    service, client, directory, session_id = served
    good = fif_of(directory)
    n_ch, n_times = np.load(coil_paths(directory)[0], mmap_mode="r").shape
    buffer_samples = next(t for t in tags(good) if t[1] == DATA_BUFFER)[3] // (4 * n_ch)
    nskip = MAX_UPLOAD // (n_ch * buffer_samples * 8) + 1  # just enough buffers of zeros to pass the cap
    bad = with_skip(good, nskip)
    assert len(bad) < MAX_UPLOAD
    r = client.put(f"/v1/sessions/{session_id}/recordings/0", content=bad)
    assert_problem(r, 413, "MEGCAL_MAX_UPLOAD_BYTES", "data skips")
    assert spools(service.server.data_dir) == []
    r = client.put(f"/v1/sessions/{session_id}/recordings/0", content=with_skip(good, 1))
    assert r.status_code == 201, r.text
    # one skipped buffer is stored as zeros: one more buffer of samples, float64
    assert r.json()["bytes"] == 128 + 8 * n_ch * (n_times + buffer_samples) <= MAX_UPLOAD


def _npy_of_size(size: int, n_ch: int) -> bytes:
    """An .npy of float64 (n_ch, n) whose file is exactly ``size`` bytes (the header padded to fit)."""
    import io

    n = (size - 128) // (8 * n_ch)
    f = io.BytesIO()
    np.save(f, np.zeros((n_ch, n)))
    data = f.getvalue()
    assert len(data) == 128 + 8 * n_ch * n
    return data


def test_the_npy_cap_is_exact(served):
    service, client, directory, session_id = served
    n_ch = np.load(coil_paths(directory)[0], mmap_mode="r").shape[0]
    at_cap, over = _npy_of_size(MAX_UPLOAD, n_ch), _npy_of_size(MAX_UPLOAD + 8 * n_ch, n_ch)
    assert len(at_cap) == MAX_UPLOAD and len(over) == MAX_UPLOAD + 8 * n_ch
    assert client.put(f"/v1/sessions/{session_id}/recordings/1", content=at_cap).status_code in (200, 201)
    assert_problem(client.put(f"/v1/sessions/{session_id}/recordings/1", content=over), 413, "at most")


FUZZ_SEED, FUZZ_COUNT = 17, 40  # bench/fuzz_fif.py runs thousands


def test_mutated_fifs_get_no_5xx_and_no_hang(served):
    """A seeded few dozen mutants through the recording PUT: each a 2xx or a 4xx problem, in bounded time and memory."""
    service, client, directory, session_id = served
    good = fif_of(directory)
    before = rss(service.process.pid)
    for description, data in mutants(good, FUZZ_SEED, FUZZ_COUNT):
        start = time.monotonic()
        r = client.put(f"/v1/sessions/{session_id}/recordings/0", content=data, timeout=60)
        # the cage's 5 s plus the file at 8 MiB/s, and a margin for a loaded host
        assert time.monotonic() - start < 15, description
        assert r.status_code < 500, (description, r.text)
        if r.status_code >= 400:
            assert r.headers["content-type"].startswith("application/problem+json"), description
    assert rss(service.process.pid) - before < 200 * 2**20
    assert spools(service.server.data_dir) == []
    assert "Traceback" not in service.server.log.read_text()


# ---------------------------------------------------------------- reports


def test_mathtext_in_channel_names_draws_as_text(tech, session_dir):
    """Channel names that are invalid or empty mathtext: every figure and the PDF still render."""
    import json

    from http_helpers import cooldown, device_of

    from service.reports.plots import PLOTS

    directory = session_dir()
    device = json.loads((directory / "device.json").read_text())
    # every channel, so that the PDF's table of the worst sensors shows some of them
    for i, channel in enumerate(device["channels"]):
        channel["name"] = ["$\\undefinedmacro$ {}", "$$ {}", "a$b$c$ {}"][i % 3].format(i)
    (directory / "device.json").write_text(json.dumps(device))
    job = cooldown(tech, directory, activate=False)
    base = f"/v1/devices/{device_of(directory)}/calibrations/{job['calibration']['version']}"
    for name in PLOTS:
        r = tech.get(f"{base}/plots/{name}.svg")
        assert r.status_code == 200, (name, r.text)
    r = tech.get(f"{base}/report.pdf")
    assert r.status_code == 200 and r.content.startswith(b"%PDF"), r.text[:200]


def test_a_failed_render_is_cached_and_waiting_blocks_nothing(tmp_path):
    import asyncio

    from failing_render import failing_render

    from service.exceptions import RenderFailed
    from service.reports.render import renderer

    calls = tmp_path / "calls"
    key = ("test-device", 1, None, f"failing-{os.getpid()}")
    renderer.start(2)  # as a server's start-up does: the processes are up before the first figure is asked for

    async def attack() -> tuple[list, float]:
        renders = [asyncio.ensure_future(renderer.rendered(key, failing_render, str(calls))) for _ in range(48)]
        start = time.monotonic()
        await asyncio.sleep(0.01)  # the loop still turns while 48 requests wait for one render
        loop_latency = time.monotonic() - start
        return await asyncio.gather(*renders, return_exceptions=True), loop_latency

    results, loop_latency = asyncio.run(attack())
    drawn_by = calls.read_text().split()
    assert len(drawn_by) == 1 and int(drawn_by[0]) != os.getpid()  # once, in a render process
    assert all(isinstance(r, RenderFailed) for r in results), results
    # A loop blocked by the 1 s render would wait >= 1 s; 0.5 s leaves room for a loaded machine.
    assert loop_latency < 0.5
    # The failure is cached: asked again, it is refused without another drawing.
    with pytest.raises(RenderFailed, match="quote reference"):
        asyncio.run(renderer.rendered(key, failing_render, str(calls)))
    assert len(calls.read_text().split()) == 1


# ---------------------------------------------------------------- the last 500s, headers, names, files


def _cursor(value) -> str:
    import base64
    import json

    return base64.urlsafe_b64encode(json.dumps({"before": value}).encode()).decode().rstrip("=")


@pytest.mark.database
@pytest.mark.parametrize("value", [2**64, -1, True, 1.5], ids=["beyond-64-bits", "negative", "boolean", "float"])
def test_a_cursor_the_api_never_issued_is_a_400(served, value):
    service, client, directory, _ = served
    device = Device.model_validate_json((directory / "device.json").read_bytes()).id
    for url in ("/v1/audit", f"/v1/devices/{device}/calibrations", f"/v1/devices/{device}/audit"):
        assert_problem(client.get(url, params={"cursor": _cursor(value)}), 400, "cursor")


@pytest.mark.database
@pytest.mark.parametrize("tail", ["report", "report.pdf", "plots/displacement.svg"])
def test_a_version_beyond_64_bits_is_a_422(served, tail):
    _, client, directory, _ = served
    device = Device.model_validate_json((directory / "device.json").read_bytes()).id
    assert_problem(client.get(f"/v1/devices/{device}/calibrations/{2**64}/{tail}"), 422, "version")


def test_an_npy_header_that_does_not_tokenize_is_a_422(served):
    _, client, _, session_id = served
    header = b"{'descr': '<f8', 'fortran_order': False, 'shape': (12, 4), 'x': '''"
    header += b" " * (118 - len(header) - 1) + b"\n"
    body = b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header + bytes(8 * 48)
    assert_problem(client.put(f"/v1/sessions/{session_id}/recordings/2", content=body), 422, "not a valid .npy")


def test_a_fif_truncated_or_with_a_tag_near_2_31_is_a_422(served):
    _, client, directory, session_id = served
    good = fif_of(directory)
    huge = bytearray(good)
    struct.pack_into(">i", huge, next(t for t in tags(good) if t[1] == DATA_BUFFER)[0] + 8, 2**31 - 16)
    for bad in (good[: len(good) // 2], bytes(huge)):
        assert_problem(client.put(f"/v1/sessions/{session_id}/recordings/2", content=bad), 422, "truncated")


def test_a_client_that_hangs_up_mid_upload_is_one_info_line(served):
    service, _, _, session_id = served
    host, port = service.server.url.removeprefix("http://").split(":")
    log_before = service.server.log.read_text()
    with socket.create_connection((host, int(port)), timeout=10) as s:
        s.sendall(
            f"PUT /v1/sessions/{session_id}/recordings/3 HTTP/1.1\r\nHost: {host}\r\n"
            f"Authorization: Bearer {service.token}\r\nContent-Length: 1000000\r\n\r\n".encode() + b"\x93NUMPY" + bytes(5000)
        )
        time.sleep(0.3)
    time.sleep(1.0)
    logged = service.server.log.read_text()[len(log_before):]
    assert "client disconnected during PUT" in logged, logged
    assert "Traceback" not in logged and "ERROR" not in logged, logged
    assert spools(service.server.data_dir) == [] and not list((service.server.data_dir / "tmp").glob("*.part"))


def test_forwarded_headers_are_not_trusted_by_default(served):
    service, client, _, _ = served

    def failed_auth() -> list[dict]:
        return client.get("/v1/audit", params={"action": "auth.failed", "limit": 1000}).json()["items"]

    seen = {r["id"] for r in failed_auth()}
    time.sleep(FAILED_AUTH_WINDOW + 0.2)  # the throttle's window passes: the next failure is recorded
    with httpx.Client(base_url=service.server.url, timeout=10) as anonymous:
        for i in range(20):
            r = anonymous.get("/v1/me", headers={"Authorization": "Bearer mgc_wrong", "X-Forwarded-For": f"10.0.0.{i}, <script>"})
            assert r.status_code == 401
    records = [r for r in failed_auth() if r["id"] not in seen]
    # one client, so one record (the throttle counts the other 19 into the next)
    assert [r["actor"] for r in records] == ["unauthenticated@127.0.0.1"], records


@pytest.mark.database
def test_an_audit_value_longer_than_its_column_is_cut_with_a_marker(served):
    service, client, _, _ = served
    name = f"tech-{os.getpid()}"
    token = service.server.megcal("keys", "create", "--role", "technician", "--name", name).stdout.strip().splitlines()[-1]
    long_device = "d" * 300
    with service.server.client(token) as tech:
        r = tech.post(f"/v1/devices/{long_device}/calibrations/1/activate", json={"reason": "not mine"})
        assert_problem(r, 403, "needs role admin")
    records = client.get("/v1/audit", params={"action": "calibration.activation_refused", "limit": 10}).json()["items"]
    [record] = [r for r in records if r["actor"] == name]
    assert record["device"] == "d" * 63 + "\u2026"  # VARCHAR(64): 63 characters and the marker


@pytest.mark.database
def test_key_names_are_matched_whole(served):
    service, _, _, _ = served
    r = service.server.megcal("keys", "create", "--role", "pipeline", "--name", "trailing-newline\n", check=False)
    assert r.returncode != 0 and "key name" in r.stderr


def test_the_trailing_slash_redirect_is_relative(served):
    _, client, _, _ = served
    r = client.get("/v1/devices/", params={"limit": 1}, headers={"Host": "evil.example"}, follow_redirects=False)
    assert r.status_code == 307 and r.headers["location"] == "/v1/devices?limit=1"
    assert client.get("/v1/devices/", follow_redirects=True).status_code == 200


def test_the_data_dir_and_database_are_private(served):
    service, _, _, _ = served
    data_dir = service.server.data_dir
    for directory in (data_dir / "blobs", data_dir / "tmp"):
        assert directory.stat().st_mode & 0o777 == 0o700, directory
    database = data_dir / "megcal.db"
    if "database_url" not in service.settings:  # SQLite: the file in the data dir
        assert database.stat().st_mode & 0o777 == 0o600


def test_a_named_proxy_is_believed_and_what_it_passes_on_is_checked(make_service):
    service = make_service(forwarded_allow_ips="127.0.0.1", failed_auth_audit_seconds="0", workers="0")
    with httpx.Client(base_url=service.server.url, timeout=10) as anonymous:
        for forwarded in ("10.1.2.3", "<script>alert(1)</script>"):
            r = anonymous.get("/v1/me", headers={"Authorization": "Bearer mgc_wrong", "X-Forwarded-For": forwarded})
            assert r.status_code == 401
    with service.client() as admin:
        records = admin.get("/v1/audit", params={"action": "auth.failed", "limit": 10}).json()["items"]
    assert sorted(r["actor"] for r in records) == ["unauthenticated@10.1.2.3", "unauthenticated@unknown"]


def test_deploy_trusts_forwarding_from_its_nginx_alone():
    root = Path(__file__).resolve().parents[2] / "deploy"
    env = dict(
        line.split("=", 1) for line in (root / "megcal.env.example").read_text().splitlines() if line and not line.startswith("#")
    )
    site = (root / "nginx" / "megcal.conf").read_text()
    upstream = site.split("upstream megcal {", 1)[1].split("server ", 1)[1].split(":", 1)[0]
    assert env["MEGCAL_FORWARDED_ALLOW_IPS"] == upstream == "127.0.0.1"
    # nginx overwrites the header with the peer's address: a client cannot add entries of its own
    assert "proxy_set_header X-Forwarded-For $remote_addr;" in site and "$proxy_add_x_forwarded_for" not in site


def test_megcal_serve_sweeps_a_killed_servers_fif_spools_at_startup(tmp_path):
    from fault_helpers import Service

    service = Service(tmp_path, None, workers="0")
    stale = tmp_path / "data" / "tmp" / f"fif-{socket.gethostname()}.{2**22 + 7}.abc"  # above pid_max: no such process
    stale.mkdir(parents=True)
    (stale / "upload_raw.fif").write_bytes(b"left by a server that was killed")
    service.start()
    try:
        assert not stale.exists()
    finally:
        service.close()
