"""Which database the service tests run on, and a fresh one for each use.

With ``MEGCAL_TEST_DATABASE_URL`` unset the tests use SQLite files in their
temporary directories. Set to a PostgreSQL URL (``make test`` does when a
server answers at 127.0.0.1:5432), every test server and every queue test
gets a database of its own, created under a unique name and dropped after,
so that concurrent runs on one server never see each other's rows.
"""

from __future__ import annotations

import os
import subprocess
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

ENV = "MEGCAL_TEST_DATABASE_URL"


def base_url() -> str | None:
    """The PostgreSQL server the tests run against, or None for SQLite."""
    return os.environ.get(ENV) or None


def on_postgres() -> bool:
    url = base_url()
    return url is not None and make_url(url).get_backend_name() == "postgresql"


def _admin_engine(url: str):
    return create_engine(url, isolation_level="AUTOCOMMIT", pool_pre_ping=True)


@contextmanager
def fresh_database(tag: str = "t") -> Iterator[str | None]:
    """Yield the URL of a new, empty database (None on SQLite: the data dir holds it); drop it after."""
    url = base_url()
    if url is None:
        yield None
        return
    name = f"megcal_{tag}_{os.getpid()}_{uuid.uuid4().hex[:8]}"
    engine = _admin_engine(url)
    with engine.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield make_url(url).set(database=name).render_as_string(hide_password=False)
    finally:
        wait_for_postgres(url)  # a test may have stopped the server
        with engine.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        engine.dispose()


def sqlite_url(directory: Path) -> str:
    return f"sqlite:///{(directory / 'megcal.db').resolve()}"


def wait_for_postgres(url: str, timeout: float = 60) -> None:
    """Return once the server at ``url`` accepts queries again."""
    engine = create_engine(url, pool_pre_ping=True)
    deadline = time.monotonic() + timeout
    try:
        while True:
            try:
                with engine.connect() as conn:
                    conn.execute(text("SELECT 1"))
                return
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
    finally:
        engine.dispose()


def postgres_cluster(action: str) -> None:
    """Stop or start the local PostgreSQL cluster (``pg_ctlcluster``), as root does on this machine."""
    versions = sorted(os.listdir("/etc/postgresql"))
    subprocess.run(
        ["pg_ctlcluster", "--skip-systemctl-redirect", versions[-1], "main", action],
        check=True, capture_output=True, timeout=120,
    )
