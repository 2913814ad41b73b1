"""The command line: keys, and `megcal upload` as a technician would run it."""

from __future__ import annotations

from http_helpers import device_of, start_server, stop_server

from service.auth.service import TOKEN_PREFIX


def test_keys_create_list_revoke(server):
    created = server.megcal("keys", "create", "--role", "pipeline", "--name", "dashboard")
    token = created.stdout.strip().splitlines()[-1]
    assert token.startswith(TOKEN_PREFIX) and len(token) > 40
    with server.client(token) as client:
        assert client.get("/v1/devices").status_code == 200
        assert client.post("/v1/devices", json={}).status_code == 403

    listing = server.megcal("keys", "list").stdout
    row = next(line for line in listing.splitlines() if line.startswith("dashboard "))
    assert "pipeline" in row and row.rstrip().endswith("-")
    assert token not in listing

    server.megcal("keys", "revoke", "dashboard")
    with server.client(token) as client:
        r = client.get("/v1/devices")
    assert r.status_code == 401 and "revoked" in r.json()["detail"]
    row = next(line for line in server.megcal("keys", "list").stdout.splitlines() if line.startswith("dashboard "))
    assert not row.rstrip().endswith("-")


def test_keys_refusals(server):
    server.megcal("keys", "create", "--role", "admin", "--name", "twice")
    again = server.megcal("keys", "create", "--role", "admin", "--name", "twice", check=False)
    assert again.returncode == 1 and "exists already" in again.stderr
    bad_role = server.megcal("keys", "create", "--role", "root", "--name", "x", check=False)
    assert bad_role.returncode == 2 and "invalid choice" in bad_role.stderr
    missing = server.megcal("keys", "revoke", "nobody", check=False)
    assert missing.returncode == 1 and "no key named 'nobody'" in missing.stderr


def test_upload_calibrate_wait(server, tokens, pipeline, session_dir):
    path = session_dir()
    device = device_of(path)
    args = ["upload", str(path), "--server", server.url, "--token", tokens["technician"], "--calibrate", "--wait"]
    first = server.megcal(*args)
    assert first.stdout.strip().splitlines()[-1] == f"device {device} version 1: active"
    assert "coil 0" in first.stderr and "calibration" in first.stderr  # the progress bars
    # The next cooldown of the same helmet: device and calibrator are known already.
    second = server.megcal(*args)
    assert second.stdout.strip().splitlines()[-1] == f"device {device} version 2: active"
    assert [i["version"] for i in pipeline.get(f"/v1/devices/{device}/calibrations").json()["items"]] == [2, 1]


def test_upload_refused_for_a_reader(server, tokens, session_dir):
    # pipeline is the one role that reads only; technician and admin upload (test_upload_and_calibrate).
    result = server.megcal("upload", str(session_dir()), "--server", server.url, "--token", tokens["pipeline"], check=False)
    assert result.returncode == 1 and "403" in result.stderr and "needs role technician" in result.stderr


def test_upload_of_a_broken_directory(server, tokens, tmp_path):
    result = server.megcal("upload", str(tmp_path), "--server", server.url, "--token", tokens["technician"], check=False)
    assert result.returncode == 1 and "device.json is missing" in result.stderr


def test_serve_prints_an_admin_token(tmp_path):
    server, process = start_server(tmp_path / "data", "--print-admin-token", workers="0")
    try:
        lines = server.log.read_text().splitlines()
        token = lines[lines.index(next(line for line in lines if line.startswith("admin key"))) + 1]
        assert token.startswith(TOKEN_PREFIX)
        with server.client(token) as admin:
            r = admin.post("/v1/devices/none/calibrations/1/activate", json={"reason": "role check"})
        assert r.status_code == 404  # allowed to activate, there is just nothing to activate
    finally:
        stop_server(process)
