"""The real service for the tests: `megcal serve` as a subprocess on a free loopback
port, with a SQLite file in a temporary directory and real worker processes,
driven over HTTP with httpx. One server serves the whole test run; tests
keep out of each other's way by registering their own device ids.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from http_helpers import Server, start_server, stop_server

from megcal_core.contract import Device, Session
from megcal_core.io import write_json
from megcal_core.simulate import Faults, simulate_session, write_simulated

N_SENSORS = 40
DURATION = 1.0  # s: the whole service suite stays fast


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
