"""Request-scoped dependencies shared by the routers."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy.orm import Session

from .db import Database
from .settings import Settings
from .storage import BlobStore


def _database(request: Request) -> Database:
    return request.app.state.db


def get_read_db(request: Request) -> Iterator[Session]:
    with _database(request).read() as session:
        yield session


def get_write_db(request: Request) -> Iterator[Session]:
    with _database(request).write() as session:
        yield session


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_store(request: Request) -> BlobStore:
    return request.app.state.store


ReadDB = Annotated[Session, Depends(get_read_db)]
WriteDB = Annotated[Session, Depends(get_write_db)]
AppSettings = Annotated[Settings, Depends(get_settings)]
Store = Annotated[BlobStore, Depends(get_store)]
