"""Roles, and the one table that says which role each route needs.

Every route of the app must appear here: :func:`check_route_table` refuses to
build an app with a route missing from the table (or a table entry with no
route), and the tests walk the table to check every role against every route.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from functools import cache

from fastapi import FastAPI
from starlette.routing import compile_path

V1 = "/v1"


class Role(StrEnum):
    """What a key may do; each role may do everything the ones before it may."""

    pipeline = "pipeline"  # reads
    technician = "technician"  # reads, registers, uploads, calibrates
    admin = "admin"  # all of that, and activates

    def allows(self, needed: Role) -> bool:
        return _RANK[self] >= _RANK[needed]


# Each role's place in the order above, counted once: every authorised request asks.
_RANK = {role: rank for rank, role in enumerate(Role)}


@dataclass(frozen=True)
class Permission:
    """The role a route needs (None: no token at all).

    ``refusal_action``, when set, is the audit action under which a 403 on
    this route is recorded: refused activations belong in the trail.
    """

    role: Role | None
    refusal_action: str | None = None


PUBLIC = Permission(None)
READ = Permission(Role.pipeline)
WRITE = Permission(Role.technician)

ROUTE_ROLES: dict[tuple[str, str], Permission] = {
    ("GET", "/v1/health"): PUBLIC,
    ("POST", "/v1/calibrators"): WRITE,
    ("GET", "/v1/calibrators/{calibrator_id}"): READ,
    ("POST", "/v1/devices"): WRITE,
    ("GET", "/v1/devices"): READ,
    ("GET", "/v1/devices/{device_id}"): READ,
    ("POST", "/v1/devices/{device_id}/sessions"): WRITE,
    ("GET", "/v1/sessions/{session_id}"): READ,
    ("PUT", "/v1/sessions/{session_id}/recordings/{coil}"): WRITE,
    ("POST", "/v1/sessions/{session_id}/recordings"): WRITE,
    ("POST", "/v1/sessions/{session_id}/calibrate"): WRITE,
    ("GET", "/v1/jobs/{job_id}"): READ,
    ("POST", "/v1/jobs/{job_id}/cancel"): WRITE,
    ("GET", "/v1/devices/{device_id}/calibrations"): READ,
    ("GET", "/v1/devices/{device_id}/calibrations/active"): READ,
    ("GET", "/v1/devices/{device_id}/calibrations/activations"): READ,
    ("GET", "/v1/devices/{device_id}/calibrations/{version}"): READ,
    ("GET", "/v1/devices/{device_id}/calibrations/{version}/fine-calibration.dat"): READ,
    ("GET", "/v1/devices/{device_id}/calibrations/{version}/diff"): READ,
    ("POST", "/v1/devices/{device_id}/calibrations/{version}/activate"): Permission(
        Role.admin, refusal_action="calibration.activation_refused"
    ),
    ("GET", "/v1/devices/{device_id}/audit"): READ,
    ("GET", "/v1/audit"): Permission(Role.admin),
    ("GET", "/v1/me"): READ,
    # reports: the dashboard's tables, figures and PDF
    ("GET", "/v1/reports/devices"): READ,
    ("GET", "/v1/devices/{device_id}/history"): READ,
    ("GET", "/v1/devices/{device_id}/calibrations/{version}/report"): READ,
    ("GET", "/v1/devices/{device_id}/calibrations/{version}/report.pdf"): READ,
    ("GET", "/v1/devices/{device_id}/calibrations/{version}/plots/{name}.svg"): READ,
    ("GET", "/v1/devices/{device_id}/calibrations/{version}/diff/plots/{name}.svg"): READ,
    ("GET", "/v1/devices/{device_id}/trend"): READ,
    ("GET", "/v1/devices/{device_id}/trend.svg"): READ,
    # the web pages: shells whose script calls the API with the user's token
    ("GET", "/"): PUBLIC,
    ("GET", "/devices"): PUBLIC,
    ("GET", "/devices/{device_id}"): PUBLIC,
    ("GET", "/devices/{device_id}/calibrations/{version}"): PUBLIC,
    ("GET", "/devices/{device_id}/compare"): PUBLIC,
    ("GET", "/upload"): PUBLIC,
    ("GET", "/static/megcal.css"): PUBLIC,
    ("GET", "/static/megcal.js"): PUBLIC,
}


@cache
def _templates() -> list[tuple[str, object]]:
    return [(method, compile_path(path)[0]) for method, path in ROUTE_ROLES]


def route_of(method: str, path: str) -> tuple[str, dict[str, str]] | None:
    """The table's path template for a concrete request, and its path parameters; None if it has none."""
    for (table_method, template), regex in zip(ROUTE_ROLES, (regex for _, regex in _templates())):
        match = regex.match(path) if table_method == method else None
        if match:
            return template, match.groupdict()
    return None


def allowed_methods(path: str) -> list[str]:
    """The methods the table has for a concrete path, for a 405's Allow header."""
    return sorted({method for method, regex in _templates() if regex.match(path)})


def app_routes(app: FastAPI) -> set[tuple[str, str]]:
    """Every (method, path template) of the app's API, as its OpenAPI schema lists them."""
    return {(method.upper(), path) for path, item in app.openapi()["paths"].items() for method in item}


def check_route_table(app: FastAPI) -> None:
    """Fail loudly if a route has no entry in :data:`ROUTE_ROLES`, or the reverse."""
    routes = app_routes(app)
    unlisted = sorted(routes - ROUTE_ROLES.keys())
    stale = sorted(ROUTE_ROLES.keys() - routes)
    if unlisted or stale:
        raise RuntimeError(f"route table out of date: routes without a role {unlisted}; entries without a route {stale}")
