"""The real service for the tests: `megcal serve` as a subprocess on a free loopback
port, with a SQLite file in a temporary directory and real worker processes,
driven over HTTP with httpx. One server serves the whole module run; tests
keep out of each other's way by registering their own device ids.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from megcal_core.contract import Device, Session
from megcal_core.io import write_json
from megcal_core.simulate import Faults, simulate_session, write_simulated

MEGCAL = [sys.executable, "-m", "service.cli"]
N_SENSORS = 40
DURATION = 1.0  # s: the whole service suite stays fast


@dataclass
class Server:
    url: str
    data_dir: Path
    env: dict[str, str]
    log: Path

    def megcal(self, *args: str, check: bool = True) -> subprocess.CompletedProcess:
        """Run the megcal command line against this server's database."""
        return subprocess.run([*MEGCAL, *args], env=self.env, capture_output=True, text=True, check=check, timeout=120)

    def client(self, token: str | None = None) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=30)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(data_dir: Path, **settings: str) -> tuple[Server, subprocess.Popen]:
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
        process = subprocess.Popen(
            [*MEGCAL, "serve", "--host", "127.0.0.1", "--port", str(port)], env=env, stdout=out, stderr=subprocess.STDOUT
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


@pytest.fixture(scope="session")
def server(tmp_path_factory) -> Server:
    server, process = start_server(tmp_path_factory.mktemp("megcal-data"))
    yield server
    stop_server(process)


@pytest.fixture(scope="session")
def tokens(server) -> dict[str, str]:
    """One key per role, made with `megcal keys create`."""
    return {
        role: server.megcal("keys", "create", "--role", role, "--name", f"test-{role}").stdout.strip().splitlines()[-1]
        for role in ("pipeline", "technician", "admin")
    }


@pytest.fixture
def tech(server, tokens):
    with server.client(tokens["technician"]) as client:
        yield client


@pytest.fixture
def admin(server, tokens):
    with server.client(tokens["admin"]) as client:
        yield client


@pytest.fixture
def pipeline(server, tokens):
    with server.client(tokens["pipeline"]) as client:
        yield client


_counter = iter(range(10**6))


@pytest.fixture
def session_dir(tmp_path_factory):
    """make(seed=1, faults=None) -> a simulated session directory of a device of its own.

    Seeds 1 and 3 pass every quality gate at this size (seed 0 misses calibrator_fit narrowly).
    """

    def make(*, device_id: str | None = None, seed: int = 1, faults: Faults | None = None) -> Path:
        device_id = device_id or f"helmet-{os.getpid()}-{next(_counter)}"
        sim = simulate_session(N_SENSORS, seed=seed, duration=DURATION, faults=faults)
        path = write_simulated(tmp_path_factory.mktemp(device_id), sim)
        write_json(path / "device.json", Device.model_validate(sim.device.model_dump() | {"id": device_id}))
        write_json(path / "session.json", Session.model_validate(sim.session.model_dump() | {"device": device_id}))
        return path

    return make
