"""The real service for the tests: the app in this process (``api``, over httpx.ASGITransport),
or `megcal serve` as a subprocess on a free loopback port, with a SQLite file in a temporary directory (or a fresh PostgreSQL database
when MEGCAL_TEST_DATABASE_URL is set; see databases.py) and real worker processes,
driven over HTTP with httpx. One server serves the whole test run; tests
keep out of each other's way by registering their own device ids.
"""

from __future__ import annotations

from datetime import datetime

import pytest
from databases import fresh_database
from http_helpers import Server, cooldown, device_of, simulated_session, start_server, stop_server


@pytest.fixture(scope="session")
def server(tmp_path_factory) -> Server:
    with fresh_database("suite") as url:
        settings = {"database_url": url} if url else {}
        server, process = start_server(tmp_path_factory.mktemp("megcal-data"), **settings)
        yield server
        stop_server(process)


@pytest.fixture(scope="session")
def api(tmp_path_factory):
    """The app in this process on a database of its own, with one key per role; see inprocess.py."""
    from inprocess import start_api, stop_api

    with fresh_database("inprocess") as url:
        api = start_api(tmp_path_factory.mktemp("megcal-inprocess"), url)
        yield api
        stop_api(api)


@pytest.fixture
def api_tech(api):
    client = api.client("technician")
    yield client
    client.close()


@pytest.fixture
def database_url(tmp_path) -> str:
    """A fresh, migrated-by-the-caller database: a SQLite file in tmp_path, or a new PostgreSQL database."""
    with fresh_database("unit") as url:
        yield url or f"sqlite:///{(tmp_path / 'megcal.db').resolve()}"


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


@pytest.fixture
def session_dir(tmp_path_factory):
    """make(seed=1, faults=None) -> a simulated session directory of a device of its own.

    Seeds 1 and 3 pass every quality gate at this size (seed 0 misses calibrator_fit narrowly).
    """
    return lambda **kwargs: simulated_session(tmp_path_factory, **kwargs)


@pytest.fixture(scope="session")
def three_activations(server, tokens, tmp_path_factory):
    """(device, session directory, [(version, activated_at)] oldest first) after three cooldowns.

    Each cooldown's job activates its version, so the server records three
    activations, read back from ``GET .../calibrations/activations``.
    """
    path = simulated_session(tmp_path_factory)
    device = device_of(path)
    with server.client(tokens["technician"]) as tech:
        for _ in range(3):
            cooldown(tech, path)
    with server.client(tokens["pipeline"]) as pipeline:
        items = pipeline.get(f"/v1/devices/{device}/calibrations/activations").json()["items"]
    return device, path, [(a["version"], datetime.fromisoformat(a["activated_at"])) for a in items]


@pytest.fixture
def make_service(tmp_path):
    """make_service(**settings) -> a Service (fault_helpers) on a data dir and a database of its own, started."""
    from fault_helpers import Service

    made = []
    with fresh_database("fault") as url:
        def make(**settings: str) -> Service:
            service = Service(tmp_path / f"service-{len(made)}", url, **settings)
            made.append(service)
            service.start()
            return service

        try:
            yield make
        finally:
            for service in made:
                service.close()


def pytest_configure(config) -> None:
    config.addinivalue_line(
        "markers", "postgres: needs a PostgreSQL server (MEGCAL_TEST_DATABASE_URL); make test runs these in its second pass"
    )
