"""The read path's caches across processes: two `megcal serve` on one database, a revocation and an activation.

Each server keeps who a token is (0.5 s) and the active version's bytes
(checked against the database every 0.1 s) in its own memory; these tests
change the database from elsewhere and time how soon every server follows.
The bound they hold the servers to is the issue's, 1 s, on a loaded machine.
"""

from __future__ import annotations

import time

import pytest
from fault_helpers import wait_until
from http_helpers import cooldown, device_of, start_server, stop_server

# The bound: a revocation refused, an activation served, everywhere within this (s).
WITHIN_SECONDS = 1.0


@pytest.fixture(scope="module")
def server_b(server):
    """A second `megcal serve`, without workers, on the suite server's database and data dir."""
    settings = {"data_dir": str(server.data_dir)}
    if "MEGCAL_DATABASE_URL" in server.env:
        settings["database_url"] = server.env["MEGCAL_DATABASE_URL"]
    b, process = start_server(server.data_dir.parent / "server-b", workers="0", **settings)
    yield b
    stop_server(process)


def _two_versions(server, tokens, session_dir) -> tuple[str, int, int]:
    """A device calibrated twice through the suite server, the second version active: (device, first, second)."""
    device_id = f"helmet-readcache-{time.monotonic_ns()}"
    with server.client(tokens["technician"]) as tech:
        first, second = (
            cooldown(tech, session_dir(device_id=device_id, seed=seed))["calibration"]["version"] for seed in (1, 3)
        )
    return device_id, first, second


def _key(server, role: str, name: str) -> str:
    return server.megcal("keys", "create", "--role", role, "--name", name).stdout.strip().splitlines()[-1]


def _first_time(condition, what: str) -> float:
    """Poll ``condition`` until it holds; the monotonic time it first did."""
    wait_until(condition, what, timeout=30, interval=0.01)
    return time.monotonic()


def test_a_revoked_key_is_refused_by_every_server_within_a_second(server, server_b, tokens, session_dir):
    a, b = server, server_b
    with a.client(tokens["technician"]) as tech:
        device = device_of(path := session_dir())
        cooldown(tech, path)
    url = f"/v1/devices/{device}/calibrations/active"
    token = _key(a, "pipeline", "pipe-revoked")
    with a.client(token) as on_a, b.client(token) as on_b:
        for client in (on_a, on_b):  # both servers have the key in their caches now
            assert client.get(url).status_code == 200 and client.get(url).status_code == 200
        a.megcal("keys", "revoke", "pipe-revoked")  # a third process: neither server is told
        revoked = time.monotonic()
        refused = [
            _first_time(lambda c=client: c.get(url).status_code == 401, "the revoked key to be refused") - revoked
            for client in (on_a, on_b)
        ]
    assert max(refused) < WITHIN_SECONDS, refused


def test_an_activation_is_served_by_every_server_within_a_second(server, server_b, tokens, session_dir):
    a, b, admin = server, server_b, tokens["admin"]
    device_id, first, second = _two_versions(server, tokens, session_dir)
    url = f"/v1/devices/{device_id}/calibrations/active"
    token = _key(a, "pipeline", "pipe-readers")
    with a.client(token) as on_a, b.client(token) as on_b, a.client(admin) as admin_a:
        for client in (on_a, on_b):
            assert client.get(url).json()["version"] == second  # cached by both
        etag = on_b.get(url).headers["etag"]
        # B's reader revalidates with If-None-Match: a 304 while the cached version is still the active one.
        assert on_b.get(url, headers={"If-None-Match": etag}).status_code == 304
        r = admin_a.post(f"/v1/devices/{device_id}/calibrations/{first}/activate", json={"reason": "roll back"})
        assert r.status_code == 200, r.text
        activated = time.monotonic()
        assert on_a.get(url).json()["version"] == first  # the activating server at once
        seen = _first_time(lambda: on_b.get(url, headers={"If-None-Match": etag}).status_code == 200,
                           "server B to serve the activation") - activated
        body = on_b.get(url)
        assert body.json()["version"] == first and body.headers["etag"] != etag
    assert seen < WITHIN_SECONDS, seen
