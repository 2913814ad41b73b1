"""The poll's fast path (calibrations/active_now.py) answers exactly as the FastAPI route does.

Two apps in this process on the suite server's database: the app as built,
whose router tries :class:`ActiveNowRoute` first, and the same app with that
route taken out, so that every request reaches the FastAPI route. Each
request goes to both; status, every header and the body must be equal.
"""

from __future__ import annotations

import asyncio

import pytest
from http_helpers import assert_problem, cooldown, device_of, register, simulated_session
from inprocess import InProcessClient

from service.app import create_app
from service.calibrations.active_now import PATH, ActiveNowRoute
from service.settings import Settings


def _app(server, *, fast_path: bool):
    app = create_app(Settings(data_dir=server.data_dir, database_url=server.database_url))
    if not fast_path:
        app.router.routes[:] = [r for r in app.router.routes if not isinstance(r, ActiveNowRoute)]
    return app


@pytest.fixture(scope="module")
def devices(server, tokens, tmp_path_factory) -> tuple[str, str]:
    """(a device with an active version, a registered device with none)."""
    with server.client(tokens["technician"]) as tech:
        cooldown(tech, active := simulated_session(tmp_path_factory))
        register(tech, bare := simulated_session(tmp_path_factory))
    return device_of(active), device_of(bare)


@pytest.fixture(scope="module")
def loop():
    loop = asyncio.new_event_loop()
    yield loop
    loop.close()


@pytest.fixture(scope="module")
def both(server, loop):
    """(a client of the app with the fast path, one of the app without it), no token of their own."""
    fast, full = _app(server, fast_path=True), _app(server, fast_path=False)
    with InProcessClient(fast, loop, None) as on_fast, InProcessClient(full, loop, None) as on_full:
        yield on_fast, on_full
    fast.state.db.dispose()
    full.state.db.dispose()


def _same(both, url: str, headers: dict[str, str]):
    on_fast, on_full = both
    fast, full = on_fast.get(url, headers=headers), on_full.get(url, headers=headers)
    assert (fast.status_code, fast.headers.multi_items(), fast.content) == (
        full.status_code, full.headers.multi_items(), full.content,
    )
    return fast


def test_the_fast_path_answers_as_the_route_does(both, devices, tokens):
    active, bare = devices
    url = f"/v1/devices/{active}/calibrations/active"
    reader = {"Authorization": f"Bearer {tokens['pipeline']}"}

    ok = _same(both, url, reader)
    assert ok.status_code == 200 and ok.headers["content-type"] == "application/json"
    assert ok.json()["status"] == "active" and ok.headers["cache-control"] == "no-cache"
    etag = ok.headers["etag"]
    for if_none_match in (etag, f'"other", W/{etag}', "*"):
        not_modified = _same(both, url, reader | {"If-None-Match": if_none_match})
        assert not_modified.status_code == 304 and not_modified.content == b""
    assert _same(both, url, reader | {"If-None-Match": '"stale"'}).status_code == 200

    assert_problem(_same(both, url, {}), 401, "Authorization: Bearer")
    assert_problem(_same(both, url, {"Authorization": "Basic abc"}), 401, "must be 'Bearer <token>'")
    refused = _same(both, url, {"Authorization": "Bearer mgc_forged"})
    assert_problem(refused, 401, "unknown or has been revoked")
    assert refused.headers["www-authenticate"] == "Bearer"

    assert_problem(_same(both, f"/v1/devices/{bare}/calibrations/active", reader), 404, "no active calibration")
    assert_problem(_same(both, "/v1/devices/nobody/calibrations/active", reader), 404, "no device 'nobody'")
    # Every role may read (ROUTE_ROLES: READ is the lowest role), so this route has no 403 to compare.
    for role in ("technician", "admin"):
        assert _same(both, url, {"Authorization": f"Bearer {tokens[role]}"}).status_code == 200


def test_the_fast_path_is_what_answers_the_poll(both, devices, tokens, monkeypatch):
    # the equivalence above would hold as well if the fast route were never reached
    on_fast, on_full = both
    active, _ = devices
    url = f"/v1/devices/{active}/calibrations/active"
    reader = {"Authorization": f"Bearer {tokens['pipeline']}"}
    calls, handle = [], ActiveNowRoute.handle

    async def counted(self, scope, receive, send):
        calls.append(scope["path"])
        await handle(self, scope, receive, send)

    monkeypatch.setattr(ActiveNowRoute, "handle", counted)
    assert on_fast.get(url, headers=reader).status_code == 200 and calls == [url]
    assert on_full.get(url, headers=reader).status_code == 200 and calls == [url]  # that app has no such route
    assert on_fast.get(f"{url}?at=2020-01-01T00:00:00Z", headers=reader).status_code == 404 and calls == [url]


def test_what_the_fast_path_leaves_to_the_route(server, both, devices, tokens):
    active, _ = devices
    url = f"/v1/devices/{active}/calibrations/active"
    reader = {"Authorization": f"Bearer {tokens['pipeline']}"}
    route = ActiveNowRoute()

    def matched(method: str, path: str, query: bytes = b"") -> bool:
        scope = {"type": "http", "method": method, "path": path, "query_string": query, "headers": []}
        return route.matches(scope)[0].name == "FULL"

    assert matched("GET", url)
    for method, path, query in (
        ("GET", url, b"at=2020-01-01T00:00:00Z"), ("GET", url, b"unknown=1"), ("HEAD", url, b""), ("POST", url, b""),
        ("GET", url + "/", b""), ("GET", f"/v1/devices/{active}/calibrations/1", b""),
        ("GET", "/v1/devices/a/b/calibrations/active", b""),
    ):
        assert not matched(method, path, query), (method, path, query)

    # What it leaves is answered as before, by the one route.
    assert_problem(_same(both, f"{url}?at=yesterday", reader), 422, "query.at")
    then = _same(both, f"{url}?at=2000-01-01T00:00:00Z", reader)
    assert_problem(then, 404, "before its first activation")
    assert _same(both, f"{url}?unknown=1", reader).status_code == 200
    on_fast, _ = both
    allowed = on_fast.post(url, headers=reader)
    assert_problem(allowed, 405, "allowed: GET")
    # The OpenAPI document still lists the route, with its at= parameter.
    app = _app(server, fast_path=True)
    operation = app.openapi()["paths"][PATH]["get"]
    app.state.db.dispose()
    assert [p["name"] for p in operation["parameters"]] == ["device_id", "at"]


def test_a_refused_token_on_the_fast_path_is_audited(server, loop, devices, tokens):
    active, _ = devices
    app = _app(server, fast_path=True)  # a throttle of its own: its first failure is recorded
    admin = {"Authorization": f"Bearer {tokens['admin']}"}
    with InProcessClient(app, loop, None) as client:
        def failures() -> list[dict]:
            return client.get("/v1/audit", params={"action": "auth.failed", "limit": 1000}, headers=admin).json()["items"]

        seen = {r["id"] for r in failures()}
        assert client.get(f"/v1/devices/{active}/calibrations/active", headers={"Authorization": "Bearer mgc_nope"}).status_code == 401
        new = [r for r in failures() if r["id"] not in seen]
    app.state.db.dispose()
    assert [(r["subject"], r["details"]["path"]) for r in new] == [
        ("GET /v1/devices/{device_id}/calibrations/active", f"/v1/devices/{active}/calibrations/active")
    ], new
    assert "mgc_nope" not in str(new)
