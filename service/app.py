"""The FastAPI app: routers under /v1, error handlers, lifespan."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import APIRouter, Depends, FastAPI
from starlette.requests import ClientDisconnect

from . import __doc__ as description
from .audit.router import router as audit_router
from .audit.service import FailedAuthThrottle
from .auth.cache import KeyCache
from .auth.dependencies import authorize
from .auth.router import router as auth_router
from .auth.permissions import V1, check_route_table
from .calibrations.active_now import ActiveNowRoute
from .calibrations.cache import ActiveCache
from .calibrations.router import poll_router
from .calibrations.router import router as calibrations_router
from .calibrators.router import router as calibrators_router
from .db import Database
from .dependencies import ReadDB
from .devices.router import router as devices_router
from .bodies import BodyGuard, client_gone
from .errors import PROBLEM_RESPONSES, install_error_handlers
from .fif_cage import sweep_spools
from .jobs.router import router as jobs_router
from .reports.service import start_rendering, stop_rendering
from .reports.router import router as reports_router
from .sessions.router import router as sessions_router
from .settings import Settings
from .slashes import RelativeSlashRedirect
from .storage import BlobStore
from .web.router import router as web_router

health_router = APIRouter(prefix=V1, tags=["health"])


@health_router.get("/health")
def health(db: ReadDB) -> dict[str, str]:
    """Answers without a token once the database answers."""
    db.connection().exec_driver_sql("SELECT 1")
    return {"status": "ok"}


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app; the database must have been migrated (``megcal serve`` does it)."""
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.store.sweep_partial()  # uploads cut off by a kill of this server
        sweep_spools(app.state.store)  # and FIF spools
        start_rendering(settings.render_processes)  # the report figures' processes, warming meanwhile
        yield
        stop_rendering()
        app.state.db.dispose()

    app = FastAPI(title="megcal", version="0.1.0", description=description, lifespan=lifespan, redirect_slashes=False)
    app.state.settings = settings
    app.state.db = Database(settings.sqlalchemy_url)
    app.state.store = BlobStore(settings.data_dir)
    app.state.failed_auth = FailedAuthThrottle(settings.failed_auth_audit_seconds)
    app.state.keys = KeyCache()  # who a token is, for 0.5 s
    app.state.active = ActiveCache()  # the active versions' bytes, checked against the database every 0.1 s

    # Every route is authorised against the route table, health included (as public).
    # Routers are matched in this order, one after another: the pipelines' read
    # (calibrations) first; no other router has a path its patterns match.
    app.include_router(poll_router, responses=PROBLEM_RESPONSES)  # it runs authorize itself, first
    for router in (
        calibrations_router,
        health_router,
        calibrators_router,
        devices_router,
        sessions_router,
        jobs_router,
        audit_router,
        auth_router,
        reports_router,
        web_router,
    ):
        app.include_router(router, dependencies=[Depends(authorize)], responses=PROBLEM_RESPONSES)
    # Tried before every router: the poll without a query, without FastAPI's route handling (active_now.py).
    # Inserted in place: it is a plain Starlette route, outside the OpenAPI schema and FastAPI's route caches.
    app.router.routes.insert(0, ActiveNowRoute())
    install_error_handlers(app)
    app.add_exception_handler(ClientDisconnect, client_gone)
    app.add_middleware(BodyGuard, max_bytes=settings.max_body_bytes)
    app.add_middleware(RelativeSlashRedirect)
    check_route_table(app)
    return app
