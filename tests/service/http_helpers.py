"""Helpers the service tests share: the server process, one cooldown's requests, problem+json checks."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx

from megcal_core.contract import Device, Session
from megcal_core.io import write_json
from megcal_core.simulate import Faults, simulate_session, write_simulated


MEGCAL = [sys.executable, "-m", "service.cli"]
N_SENSORS = 40  # the sessions the service tests simulate
DURATION = 1.0  # s per coil: the whole service suite stays fast


@dataclass
class Server:
    url: str
    data_dir: Path
    env: dict[str, str]
    log: Path

    def megcal(self, *args: str, check: bool = True) -> subprocess.CompletedProcess:
        """Run the megcal command line against this server's database."""
        return subprocess.run([*MEGCAL, *args], env=self.env, capture_output=True, text=True, check=check, timeout=120)

    @property
    def database_url(self) -> str:
        return self.env.get("MEGCAL_DATABASE_URL") or f"sqlite:///{(self.data_dir / 'megcal.db').resolve()}"

    def client(self, token: str | None = None) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=30)


_counter = iter(range(10**6))


def simulated_session(
    tmp_path_factory, *, device_id: str | None = None, seed: int = 1, faults: Faults | None = None,
    n_sensors: int = N_SENSORS, duration: float = DURATION, n_coils: int | None = None,
) -> Path:
    """A simulated session directory of a device of its own (or ``device_id``); see ``session_dir``."""
    device_id = device_id or f"helmet-{os.getpid()}-{next(_counter)}"
    coils = {} if n_coils is None else {"n_coils": n_coils}
    sim = simulate_session(n_sensors, seed=seed, duration=duration, faults=faults, **coils)
    path = write_simulated(tmp_path_factory.mktemp(device_id), sim)
    write_json(path / "device.json", Device.model_validate(sim.device.model_dump() | {"id": device_id}))
    write_json(path / "session.json", Session.model_validate(sim.session.model_dump() | {"device": device_id}))
    return path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(data_dir: Path, /, *serve_args: str, **settings: str) -> tuple[Server, subprocess.Popen]:
    env = os.environ | {
        "MEGCAL_DATA_DIR": str(data_dir),
        "MEGCAL_WORKERS": "2",
        "MEGCAL_POLL_SECONDS": "0.1",
        "MEGCAL_HEARTBEAT_SECONDS": "0.5",
        "MEGCAL_LEASE_SECONDS": "5",
    } | {f"MEGCAL_{k.upper()}": v for k, v in settings.items()}
    port = _free_port()
    log = data_dir / "serve.log"
    data_dir.mkdir(parents=True, exist_ok=True)
    with log.open("w") as out:
        # A process group of its own: the fault tests kill the server, its workers and their solvers at once.
        process = subprocess.Popen(
            [*MEGCAL, "serve", "--host", "127.0.0.1", "--port", str(port), *serve_args],
            env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
        )
    server = Server(f"http://127.0.0.1:{port}", data_dir, env, log)
    deadline = time.monotonic() + 60
    while True:
        try:
            if httpx.get(f"{server.url}/v1/health", timeout=1).status_code == 200:
                return server, process
        except httpx.TransportError:
            pass
        if process.poll() is not None or time.monotonic() > deadline:
            process.kill()
            raise RuntimeError(f"megcal serve did not come up:\n{log.read_text()}")
        time.sleep(0.1)


def stop_server(process: subprocess.Popen) -> None:
    process.terminate()
    try:
        process.wait(timeout=30)
    except subprocess.TimeoutExpired:
        process.kill()


def kill_group(process: subprocess.Popen) -> None:
    """SIGKILL a process started by this module and everything it started (kill -9 of the service)."""
    try:
        os.killpg(process.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    process.wait(timeout=30)


def admin_token(server: Server) -> str:
    """The token `megcal serve --print-admin-token` printed into the server's log, just after it came up."""
    deadline = time.monotonic() + 10
    while "its token (shown once)" not in server.log.read_text() and time.monotonic() < deadline:
        time.sleep(0.05)
    lines = server.log.read_text().splitlines()
    return lines[lines.index(next(line for line in lines if "its token (shown once)" in line)) + 1].strip()


def register(client: httpx.Client, path: Path, *, activate: bool = True) -> str:
    """Register a session directory's calibrator, device and session; returns the session id."""
    for kind, name in (("calibrators", "calibrator.json"), ("devices", "device.json")):
        r = client.post(f"/v1/{kind}", content=(path / name).read_bytes(), headers={"Content-Type": "application/json"})
        assert r.status_code in (200, 201), r.text
    session = Session.model_validate_json((path / "session.json").read_bytes())
    body = session.model_dump(exclude={"device"}) | {"activate": activate}
    r = client.post(f"/v1/devices/{session.device}/sessions", json=body)
    assert r.status_code == 201, r.text
    return r.json()["id"]


def coil_paths(path: Path) -> list[Path]:
    return sorted(path.glob("coil_*.npy"), key=lambda p: int(p.stem.split("_")[1]))


def upload(client: httpx.Client, session_id: str, coil: int, data: bytes, **headers: str) -> httpx.Response:
    return client.put(f"/v1/sessions/{session_id}/recordings/{coil}", content=data, headers=headers)


def upload_all(client: httpx.Client, session_id: str, path: Path) -> None:
    for k, coil_path in enumerate(coil_paths(path)):
        r = upload(client, session_id, k, coil_path.read_bytes())
        assert r.status_code == 201, r.text


def wait_for_job(client: httpx.Client, job_id: str, timeout: float = 120) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["status"] not in ("queued", "running"):
            return job
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} still {job['status']} after {timeout} s")


def calibrate(client: httpx.Client, session_id: str) -> dict:
    r = client.post(f"/v1/sessions/{session_id}/calibrate")
    assert r.status_code == 202, r.text
    return wait_for_job(client, r.json()["job"])


def cooldown(client: httpx.Client, path: Path, *, activate: bool = True) -> dict:
    """One whole cooldown: register, upload every coil, calibrate; returns the finished job."""
    session_id = register(client, path, activate=activate)
    upload_all(client, session_id, path)
    job = calibrate(client, session_id)
    assert job["status"] == "succeeded", job
    return job


def device_of(path: Path) -> str:
    return Device.model_validate_json((path / "device.json").read_bytes()).id


def assert_problem(response: httpx.Response, status: int, *words: str) -> dict:
    """A problem+json of this status whose detail mentions every word."""
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/problem+json")
    body = response.json()
    assert body["status"] == status and body["title"] and body["type"] == "about:blank"
    for word in words:
        assert word.lower() in body["detail"].lower(), (word, body["detail"])
    return body
