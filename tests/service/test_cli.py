"""The command line: keys, and `megcal upload` as a technician would run it."""

from __future__ import annotations

import subprocess
import time

import pytest
from http_helpers import MEGCAL, device_of, start_server, stop_server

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
    # stderr is a pipe here, not a terminal: plain one-line logs, no bar debris
    n_coils = len(list(path.glob("coil_*.npy")))
    assert f"coil 1/{n_coils} uploaded" in first.stderr and f"coil {n_coils}/{n_coils} uploaded" in first.stderr
    assert "\r" not in first.stderr and "job job_" in first.stderr and "succeeded (" in first.stderr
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


def test_serve_prints_an_admin_token_last_once_up_and_none_on_a_busy_port(tmp_path):
    server, process = start_server(tmp_path / "data", "--print-admin-token", workers="0")
    try:
        deadline = time.monotonic() + 10  # minted just after the server answers its first request
        while "admin key" not in server.log.read_text() and time.monotonic() < deadline:
            time.sleep(0.05)
        lines = server.log.read_text().splitlines()
        at = lines.index(next(line for line in lines if line.startswith("admin key")))
        assert any(line.startswith(f"megcal is up at http://127.0.0.1:{server.url.rsplit(':', 1)[1]}/") for line in lines[:at])
        assert lines[at - 1].startswith("megcal is up") and "Application startup complete" in "\n".join(lines[:at])
        token = lines[at + 1]
        assert token.startswith(TOKEN_PREFIX)
        with server.client(token) as admin:
            r = admin.post("/v1/devices/none/calibrations/1/activate", json={"reason": "role check"})
        assert r.status_code == 404  # allowed to activate, there is just nothing to activate

        port = server.url.rsplit(":", 1)[1]
        busy = subprocess.run([*MEGCAL, "serve", "--port", port, "--print-admin-token"], env=server.env,
                              capture_output=True, text=True, timeout=60)
        assert busy.returncode == 1 and f"cannot listen on 127.0.0.1:{port}" in busy.stderr
        assert TOKEN_PREFIX not in busy.stdout + busy.stderr
        listing = server.megcal("keys", "list").stdout
        assert len([line for line in listing.splitlines() if line.startswith("admin-")]) == 1  # none minted
    finally:
        stop_server(process)


def test_work_without_the_web_page_with_server_and_token_from_the_environment(server, tokens, session_dir):
    path = session_dir()
    device = device_of(path)
    tech = server.env | {"MEGCAL_SERVER": server.url, "MEGCAL_TOKEN": tokens["technician"]}

    def megcal(*args, env=tech):
        return subprocess.run([*MEGCAL, *args], env=env, capture_output=True, text=True, timeout=120)

    uploaded = megcal("upload", str(path), "--no-activate")  # no --server, no --token: a token stays out of ps
    assert uploaded.returncode == 0, uploaded.stderr
    session = uploaded.stdout.split()[1].rstrip(":")
    calibrated = megcal("calibrate-session", session, "--wait")
    assert calibrated.returncode == 0, calibrated.stderr
    assert calibrated.stdout.strip().splitlines()[-1].startswith(f"device {device} version 1: candidate")
    job = calibrated.stdout.split()[1]
    shown = megcal("jobs", "show", job).stdout
    assert f"job       {job}" in shown and "status    succeeded" in shown and f"version   {device} version 1" in shown
    listed = megcal("versions", device).stdout.splitlines()
    assert listed[0].split() == ["VERSION", "STATUS", "ACTIVE", "CREATED", "SESSION"]
    assert listed[1].split()[:2] == ["1", "candidate"] and listed[1].split()[-1] == session

    refused = megcal("activate", device, "1", "--reason", "checked by hand")  # a technician may not
    assert refused.returncode == 1 and "403" in refused.stderr
    admin = tech | {"MEGCAL_TOKEN": tokens["admin"]}
    activated = megcal("activate", device, "1", "--reason", "checked by hand", env=admin)
    assert activated.stdout.strip() == f"device {device}: version 1 is active (no version was)"
    assert megcal("versions", device).stdout.splitlines()[1].split()[:3] == ["1", "active", "yes"]
    no_reason = megcal("activate", device, "1", env=admin)
    assert no_reason.returncode == 2 and "--reason" in no_reason.stderr


def test_a_refused_connection_names_the_url(server):
    env = server.env | {"MEGCAL_TOKEN": "mgc_x"}
    r = subprocess.run([*MEGCAL, "jobs", "show", "job_1", "--server", "http://127.0.0.1:9"], env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "cannot reach the server at http://127.0.0.1:9" in r.stderr and "Traceback" not in r.stderr


def test_keys_create_names_its_database_and_warns_when_it_made_a_new_one(server, tmp_path):
    # SQLite in another data dir, whatever database the server uses
    own = {k: v for k, v in server.env.items() if k != "MEGCAL_DATABASE_URL"}
    elsewhere = own | {"MEGCAL_DATA_DIR": str(tmp_path / "not-the-server")}
    made = subprocess.run([*MEGCAL, "keys", "create", "--role", "pipeline", "--name", "lost"], env=elsewhere,
                          capture_output=True, text=True, timeout=60)
    assert made.returncode == 0 and made.stdout.splitlines()[-1].startswith(TOKEN_PREFIX)
    assert f"database: sqlite:///{tmp_path / 'not-the-server' / 'megcal.db'}" in made.stdout
    assert "no database at" in made.stderr and "will answer 401" in made.stderr
    again = server.megcal("keys", "create", "--role", "pipeline", "--name", "found")
    assert "database: " in again.stdout and again.stderr == ""  # the server's own database: no warning
