"""Helpers the service tests share: one cooldown's requests, problem+json checks."""

from __future__ import annotations

import time
from pathlib import Path

import httpx

from megcal_core.contract import Device, Session


def register(client: httpx.Client, path: Path, *, activate: bool = True) -> str:
    """Register a session directory's calibrator, device and session; returns the session id."""
    for kind, name in (("calibrators", "calibrator.json"), ("devices", "device.json")):
        r = client.post(f"/v1/{kind}", content=(path / name).read_bytes(), headers={"Content-Type": "application/json"})
        assert r.status_code in (200, 201), r.text
    session = Session.model_validate_json((path / "session.json").read_bytes())
    body = session.model_dump(exclude={"device"}) | {"activate": activate}
    r = client.post(f"/v1/devices/{session.device}/sessions", json=body)
    assert r.status_code == 201, r.text
    return r.json()["id"]


def coil_paths(path: Path) -> list[Path]:
    return sorted(path.glob("coil_*.npy"), key=lambda p: int(p.stem.split("_")[1]))


def upload(client: httpx.Client, session_id: str, coil: int, data: bytes, **headers: str) -> httpx.Response:
    return client.put(f"/v1/sessions/{session_id}/recordings/{coil}", content=data, headers=headers)


def upload_all(client: httpx.Client, session_id: str, path: Path) -> None:
    for k, coil_path in enumerate(coil_paths(path)):
        r = upload(client, session_id, k, coil_path.read_bytes())
        assert r.status_code == 201, r.text


def wait_for_job(client: httpx.Client, job_id: str, timeout: float = 120) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["status"] not in ("queued", "running"):
            return job
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} still {job['status']} after {timeout} s")


def calibrate(client: httpx.Client, session_id: str) -> dict:
    r = client.post(f"/v1/sessions/{session_id}/calibrate")
    assert r.status_code == 202, r.text
    return wait_for_job(client, r.json()["job"])


def cooldown(client: httpx.Client, path: Path, *, activate: bool = True) -> dict:
    """One whole cooldown: register, upload every coil, calibrate; returns the finished job."""
    session_id = register(client, path, activate=activate)
    upload_all(client, session_id, path)
    job = calibrate(client, session_id)
    assert job["status"] == "succeeded", job
    return job


def device_of(path: Path) -> str:
    return Device.model_validate_json((path / "device.json").read_bytes()).id


def assert_problem(response: httpx.Response, status: int, *words: str) -> dict:
    """A problem+json of this status whose detail mentions every word."""
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/problem+json")
    body = response.json()
    assert body["status"] == status and body["title"] and body["type"] == "about:blank"
    for word in words:
        assert word.lower() in body["detail"].lower(), (word, body["detail"])
    return body
