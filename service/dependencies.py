"""Request-scoped dependencies shared by the routers.

They are coroutines, though they do not await: FastAPI runs a plain function
dependency in its thread pool, and those hops were most of the cost of a
request. Creating a session does no I/O; closing one returns its connection
to the pool (a rollback of SQLite's read transaction, microseconds).
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import Depends, Query, Request
from sqlalchemy.orm import Session

from .db import Database
from .settings import Settings
from .storage import BlobStore


def _database(request: Request) -> Database:
    return request.app.state.db


async def get_read_db(request: Request) -> AsyncIterator[Session]:
    with _database(request).read() as session:
        yield session


async def get_write_db(request: Request) -> AsyncIterator[Session]:
    with _database(request).write() as session:
        yield session


async def get_database(request: Request) -> Database:
    """For the hot path's single indexed reads on the event loop: ``with db.engine.connect()``.

    On SQLite in WAL mode a read never waits for a writer, so such a query
    blocks the loop for its CPU time only (tens of microseconds); the
    connection goes back to the pool before the response is sent.
    """
    return _database(request)


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_store(request: Request) -> BlobStore:
    return request.app.state.store


Db = Annotated[Database, Depends(get_database)]
ReadDB = Annotated[Session, Depends(get_read_db)]
WriteDB = Annotated[Session, Depends(get_write_db)]
AppSettings = Annotated[Settings, Depends(get_settings)]
Store = Annotated[BlobStore, Depends(get_store)]

# The query of every paged list: the previous page's ``next``, and a page size (MEGCAL_PAGE_SIZE when absent).
PageCursor = Annotated[str | None, Query(description="The 'next' of the previous page.")]
PageLimit = Annotated[int | None, Query(ge=1, le=1000)]
