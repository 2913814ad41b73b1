"""Upgrading a database made by the first release: no activation history is lost, on SQLite and PostgreSQL.

The fixture ``fixtures/release_0001.db`` was written by the first release's
own server (see ``fixtures/make_release_db.py``), and
``release_0001.history.json`` is what that release's code read back from it:
each device's active version and its activations (from the audit trail, as
it did then). After ``alembic upgrade head`` the same must be read from the
new activations table.
"""

from __future__ import annotations

import json
import shutil
from datetime import timedelta
from pathlib import Path

import pytest
from databases import fresh_database, on_postgres
from sqlalchemy import create_engine, select, text

from service.calibrations.models import ActivationRow
from service.calibrations.service import activate, active_at, activation_history
from service.db import Database, run_migrations
from service.models import metadata
from service.reports.schemas import History
from service.reports.service import history

pytestmark = pytest.mark.database  # run again on PostgreSQL by make test (see the Makefile)

FIXTURES = Path(__file__).parent / "fixtures"
RELEASE_DB = FIXTURES / "release_0001.db"
DEVICES = ("helmet-a", "helmet-b", "helmet-c")


def _sqlite_copy(tmp_path: Path) -> str:
    path = tmp_path / "megcal.db"
    shutil.copy(RELEASE_DB, path)
    return f"sqlite:///{path}"


def _postgres_copy(url: str) -> str:
    """The fixture's rows in a PostgreSQL database at schema revision 0001, as that release would hold them."""
    run_migrations(url, "0001")
    source, target = create_engine(f"sqlite:///{RELEASE_DB}"), create_engine(url)
    with source.connect() as src, target.begin() as dst:
        for table in metadata.sorted_tables:
            if table.name == ActivationRow.__tablename__:
                continue  # the table the upgrade makes
            rows = [dict(r._mapping) for r in src.execute(select(table))]
            if rows:
                dst.execute(table.insert(), rows)
            if "id" in table.c and table.c.id.autoincrement is not False and table.c.id.type.python_type is int:
                # Rows came with their ids: move the sequence past them, as the old server's inserts had.
                dst.execute(text(f"SELECT setval(pg_get_serial_sequence('{table.name}', 'id'), "
                                 f"(SELECT coalesce(max(id), 0) + 1 FROM {table.name}), false)"))
    source.dispose()
    target.dispose()
    return url


def _reading(database: Database) -> dict:
    """What the new code reads back, in the shape the old release's reading was saved."""
    out = {}
    with database.read() as db:
        for device in DEVICES:
            h = History.from_domain(history(db, device))  # as the API answers it
            out[device] = {
                "active_version": h.active_version,
                "activations": sorted(
                    [a.at.isoformat(), item.version, a.actor, a.reason] for item in h.items for a in item.activations
                ),
            }
    return out


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)])
def release_database(request, tmp_path):
    if request.param == "sqlite":
        yield _sqlite_copy(tmp_path)
        return
    if not on_postgres():
        pytest.skip("needs PostgreSQL: set MEGCAL_TEST_DATABASE_URL (make test does when a server answers)")
    with fresh_database("upgrade") as url:
        yield _postgres_copy(url)


def test_upgrade_keeps_every_device_s_activation_history(release_database):
    before = json.loads((FIXTURES / "release_0001.history.json").read_text())
    assert sum(len(d["activations"]) for d in before.values()) == 6  # the fixture holds what its script made
    run_migrations(release_database)
    database = Database(release_database)
    try:
        assert _reading(database) == before
        with database.read() as db:
            # The replaced versions came over from the audit details too.
            assert [(a.version, a.replaced) for a in activation_history(db, "helmet-a")] == [
                (1, None), (2, 1), (3, 2), (1, 3)
            ]
            rows = db.scalars(select(ActivationRow).order_by(ActivationRow.id)).all()
            assert all(r.activated_at.tzinfo is not None for r in rows)
    finally:
        database.dispose()


def test_active_at_reads_the_upgraded_history(release_database):
    run_migrations(release_database)
    database = Database(release_database)
    try:
        with database.read() as db:
            history_a = activation_history(db, "helmet-a")
            first, *_, rollback = history_a
            second = history_a[1]
            tick = timedelta(microseconds=1)
            assert active_at(db, "helmet-a", first.at - tick) is None  # before anything was active
            assert active_at(db, "helmet-a", first.at) == 1
            assert active_at(db, "helmet-a", second.at - tick) == 1
            assert active_at(db, "helmet-a", rollback.at - tick) == 3
            assert active_at(db, "helmet-a", rollback.at + timedelta(days=365)) == 1
            assert active_at(db, "helmet-c", rollback.at) is None  # registered, never calibrated
        # The upgraded database keeps working: a new activation lands in the table and the audit.
        with database.write() as db:
            moved = activate(db, "helmet-a", 2, reason="after the upgrade", if_match=None, actor="test")
            assert (moved.version, moved.previous) == (2, 1)
        with database.read() as db:
            last = activation_history(db, "helmet-a")[-1]
            assert (last.version, last.by, last.reason, last.replaced) == (2, "test", "after the upgrade", 1)
    finally:
        database.dispose()


def test_get_active_at_a_time_over_http(release_database, tmp_path):
    """GET .../calibrations/active?at= on the upgraded database, in this process over ASGI."""
    import asyncio

    from inprocess import InProcessClient

    from service.app import create_app
    from service.auth.permissions import Role
    from service.auth.service import create_key
    from service.settings import Settings

    run_migrations(release_database)
    app = create_app(Settings(data_dir=tmp_path, database_url=release_database))
    loop = asyncio.new_event_loop()
    try:
        with app.state.db.write() as db:
            token = create_key(db, name="reader", role=Role.pipeline)
        with app.state.db.read() as db:
            first, second, third, rollback = activation_history(db, "helmet-a")
        url = "/v1/devices/helmet-a/calibrations/active"
        with InProcessClient(app, loop, token) as client:
            now = client.get(url)
            then = client.get(url, params={"at": (rollback.at - timedelta(microseconds=1)).isoformat()})
            assert (now.json()["version"], then.json()["version"]) == (1, 3)
            assert then.json()["status"] == "candidate"  # v3 as it is now: no longer active
            assert then.content == client.get("/v1/devices/helmet-a/calibrations/3").content
            early = client.get(url, params={"at": (first.at - timedelta(seconds=1)).isoformat()})
            assert early.status_code == 404 and "had no active calibration at" in early.json()["detail"]
            naive = client.get(url, params={"at": "2026-12-15T00:00:00"})
            assert naive.status_code == 422 and "at" in naive.json()["detail"]
    finally:
        app.state.db.dispose()
        loop.close()
