"""Every route against every role, generated from the one route table, in the app in this process (ASGI)."""

from __future__ import annotations

import pytest
from fastapi import FastAPI

from service.app import create_app
from service.auth.permissions import ROUTE_ROLES, Role, app_routes, check_route_table
from service.settings import Settings

pytestmark = pytest.mark.database  # run again on PostgreSQL by make test (see the Makefile)

# Values for path parameters: the resources need not exist, authorisation comes first.
PLACEHOLDERS = {"device_id": "no-such-device", "calibrator_id": "none", "session_id": "ses_none", "job_id": "job_none", "version": "1", "coil": "0", "name": "gain"}
CASES = [(method, path, role) for (method, path) in sorted(ROUTE_ROLES) for role in Role]


def _call(client, method: str, path: str):
    url = path.format(**PLACEHOLDERS)
    body = {"reason": "role check"} if path.endswith("/activate") else {}
    return client.request(method, url, json=body if method in ("POST", "PUT") else None)


@pytest.fixture(scope="module")
def app(tmp_path_factory) -> FastAPI:
    return create_app(Settings(data_dir=tmp_path_factory.mktemp("routes")))


def test_every_route_is_in_the_table_and_every_entry_is_a_route(app):
    assert app_routes(app) == set(ROUTE_ROLES)


def test_an_app_with_an_unlisted_route_is_refused(tmp_path):
    app = create_app(Settings(data_dir=tmp_path))

    @app.get("/v1/unlisted")
    def unlisted() -> dict:
        return {}

    app.openapi_schema = None  # the route table is read from the schema
    with pytest.raises(RuntimeError, match="/v1/unlisted"):
        check_route_table(app)


@pytest.mark.parametrize(("method", "path", "role"), CASES, ids=[f"{m} {p} as {r}" for m, p, r in CASES])
def test_role_boundary(api, method, path, role):
    needed = ROUTE_ROLES[(method, path)].role
    with api.client(role.value) as client:
        response = _call(client, method, path)
    if needed is None or role.allows(needed):
        assert response.status_code not in (401, 403) and response.status_code < 500, response.text
    else:
        assert response.status_code == 403, response.text
        assert response.headers["content-type"].startswith("application/problem+json")
        assert f"needs role {needed}" in response.json()["detail"]


@pytest.mark.parametrize(("method", "path"), sorted(ROUTE_ROLES), ids=[f"{m} {p}" for m, p in sorted(ROUTE_ROLES)])
def test_without_a_token(api, method, path):
    with api.client() as anonymous:
        response = _call(anonymous, method, path)
    if ROUTE_ROLES[(method, path)].role is None:
        assert response.status_code == 200
    else:
        assert response.status_code == 401, response.text
        assert response.headers["www-authenticate"] == "Bearer"
        assert response.json()["status"] == 401


@pytest.mark.parametrize("header", ["Bearer mgc_not-a-real-token", "Basic dXNlcjpwYXNz", "Bearer", "mgc_token-without-scheme"])
def test_a_bad_token_is_401(api, header):
    with api.client() as client:
        response = client.get("/v1/devices", headers={"Authorization": header})
    assert response.status_code == 401
    assert response.headers["content-type"].startswith("application/problem+json")


def test_roles_are_ordered():
    assert Role.admin.allows(Role.technician) and Role.technician.allows(Role.pipeline)
    assert not Role.pipeline.allows(Role.technician) and not Role.technician.allows(Role.admin)
