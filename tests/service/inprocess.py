"""Helpers the service tests share: the app in this process, driven through httpx.ASGITransport.

For tests where a separate server process is not the point: no port, no
start-up, the same app, routes, error handlers and a real database (a SQLite
file, or PostgreSQL when MEGCAL_TEST_DATABASE_URL is set). The client keeps
the shape of ``httpx.Client`` (get, post, put, delete returning
``httpx.Response``) so the helpers in http_helpers.py take either.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from pathlib import Path

import httpx

from service.app import create_app
from service.auth.permissions import Role
from service.auth.service import create_key
from service.db import run_migrations
from service.settings import Settings

BASE_URL = "http://megcal.test"


class InProcessClient:
    """A synchronous face on an ``httpx.AsyncClient`` over the ASGI app, on one event loop."""

    def __init__(self, app, loop: asyncio.AbstractEventLoop, token: str | None) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._loop = loop
        self._client = httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url=BASE_URL, headers=headers)

    def request(self, method: str, url: str, **kwargs) -> httpx.Response:
        return self._loop.run_until_complete(self._client.request(method, url, **kwargs))

    def get(self, url: str, **kwargs) -> httpx.Response:
        return self.request("GET", url, **kwargs)

    def post(self, url: str, **kwargs) -> httpx.Response:
        return self.request("POST", url, **kwargs)

    def put(self, url: str, **kwargs) -> httpx.Response:
        return self.request("PUT", url, **kwargs)

    def delete(self, url: str, **kwargs) -> httpx.Response:
        return self.request("DELETE", url, **kwargs)

    def close(self) -> None:
        self._loop.run_until_complete(self._client.aclose())

    def __enter__(self) -> InProcessClient:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


@dataclass
class InProcessAPI:
    data_dir: Path
    app: object
    loop: asyncio.AbstractEventLoop
    tokens: dict[str, str]

    def client(self, role: str | None = None) -> InProcessClient:
        return InProcessClient(self.app, self.loop, self.tokens[role] if role else None)


def start_api(data_dir: Path, database_url: str | None) -> InProcessAPI:
    """Migrate the database, build the app, mint one key per role (no workers: nothing is calibrated)."""
    settings = Settings(data_dir=data_dir, **({"database_url": database_url} if database_url else {}))
    run_migrations(settings.sqlalchemy_url)
    app = create_app(settings)
    with app.state.db.write() as db:
        tokens = {role.value: create_key(db, name=f"inprocess-{role.value}", role=role) for role in Role}
    return InProcessAPI(data_dir, app, asyncio.new_event_loop(), tokens)


def stop_api(api: InProcessAPI) -> None:
    api.app.state.db.dispose()
    api.loop.close()
