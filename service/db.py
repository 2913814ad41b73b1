"""The database: engine, sessions, SQLite pragmas and migrations.

SQLite is the embedded default and PostgreSQL the scale-out option; the code
paths differ in only two places, both here: how a write transaction takes its
lock (``BEGIN IMMEDIATE`` on SQLite) and the connection pragmas.
"""

from __future__ import annotations

import os
from datetime import UTC, datetime
from pathlib import Path

from sqlalchemy import DateTime, Engine, create_engine, event, text
from sqlalchemy import exc as sa_exc
from sqlalchemy.engine import Connection
from sqlalchemy.orm import DeclarativeBase, Session, sessionmaker
from sqlalchemy.types import TypeDecorator

MIGRATIONS_DIR = Path(__file__).resolve().parent.parent / "migrations"

# SQLite waits this long for another writer's lock before failing (ms).
SQLITE_BUSY_TIMEOUT_MS = 30_000

# A PostgreSQL server that does not answer a connection attempt within this
# many seconds counts as down (rather than holding a request, or the event loop).
CONNECT_TIMEOUT_S = 5

# What a database that is down, restarting, unreachable or (SQLite) locked or
# out of disk raises: the API answers 503 and workers retry.
DATABASE_UNAVAILABLE: tuple[type[Exception], ...] = (
    sa_exc.OperationalError,
    sa_exc.InterfaceError,
    sa_exc.TimeoutError,
)


class Base(DeclarativeBase):
    pass


class UTCDateTime(TypeDecorator):
    """A timestamp stored as UTC and read back timezone-aware on every dialect."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect):
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("timestamps must be timezone-aware")
        value = value.astimezone(UTC)
        return value if dialect.name == "postgresql" else value.replace(tzinfo=None)

    def process_result_value(self, value: datetime | None, dialect):
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def utcnow() -> datetime:
    return datetime.now(UTC)


def database_now(db: Session) -> datetime:
    """The database server's clock, by which leases are judged.

    Workers on several hosts then agree on when a lease has run out, however
    far their own clocks drift. SQLite's workers share one host and its clock.
    """
    if db.get_bind().dialect.name == "postgresql":
        return db.scalar(text("SELECT clock_timestamp()")).astimezone(UTC)
    return utcnow()


# Connections are checked out on the event loop too (the hot path reads
# there), where waiting for a free one would deadlock: a request holding one
# in a worker thread returns it from the loop. So the pool never waits; past
# POOL_SIZE it opens another connection. How many are open at once is
# bounded by the requests in flight.
POOL_SIZE = 10


def make_engine(url: str) -> Engine:
    """Create the engine, with SQLite set up for concurrent API and workers."""
    pool = {"pool_size": POOL_SIZE, "max_overflow": -1}
    if not url.startswith("sqlite"):
        # pre-ping: a connection the server dropped (a restart) is replaced, not handed out.
        connect_args = {"connect_timeout": CONNECT_TIMEOUT_S} if url.startswith("postgresql") else {}
        return create_engine(url, pool_pre_ping=True, connect_args=connect_args, **pool)
    engine = create_engine(
        url, connect_args={"check_same_thread": False, "timeout": SQLITE_BUSY_TIMEOUT_MS / 1000}, **pool
    )

    @event.listens_for(engine, "connect")
    def _pragmas(dbapi_connection, _record) -> None:
        # Let SQLAlchemy, not the driver, decide when a transaction begins,
        # so that write transactions can take the lock up front (below).
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute("PRAGMA synchronous=NORMAL")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _begin(conn: Connection) -> None:
        # A deferred transaction that reads and then writes can fail with
        # SQLITE_BUSY without waiting; one that starts IMMEDIATE queues for
        # the write lock instead, honouring busy_timeout.
        mode = "IMMEDIATE" if conn.get_execution_options().get("write") else "DEFERRED"
        conn.exec_driver_sql(f"BEGIN {mode}")

    return engine


class Database:
    """The engine and two session factories: one for reads, one for writes.

    A write session takes SQLite's write lock when it begins; on PostgreSQL
    both are the same (row locks are taken where needed with FOR UPDATE).
    """

    def __init__(self, url: str) -> None:
        self.url = url
        self.engine = make_engine(url)
        self.read = sessionmaker(self.engine, expire_on_commit=False)
        self.write = sessionmaker(self.engine.execution_options(write=True), expire_on_commit=False)

    @property
    def dialect(self) -> str:
        return self.engine.dialect.name

    def dispose(self) -> None:
        self.engine.dispose()


def run_migrations(url: str, revision: str = "head") -> None:
    """Bring the database at ``url`` to ``revision`` of the schema (alembic upgrade; the newest by default)."""
    from alembic import command
    from alembic.config import Config

    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    if url.startswith("sqlite:///"):
        _private_sqlite_file(Path(url.removeprefix("sqlite:///")))
    command.upgrade(config, revision)


def _private_sqlite_file(path: Path) -> None:
    """Create a SQLite file 0600 in a directory made 0700 (SQLite gives its -wal and -shm files the same mode)."""
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.close(os.open(path, os.O_CREAT | os.O_WRONLY, 0o600))
