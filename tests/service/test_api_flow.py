"""The whole path of one cooldown, over HTTP, through a real worker process."""

from __future__ import annotations

import hashlib
import json

import pytest
from http_helpers import calibrate, coil_paths, device_of, register, upload

from megcal_core.contract import GeometryDocument

pytestmark = pytest.mark.database  # run again on PostgreSQL by make test (see the Makefile)


def test_whole_flow(tech, pipeline, session_dir):
    path = session_dir()
    device = device_of(path)
    session_id = register(tech, path)

    session = pipeline.get(f"/v1/sessions/{session_id}").json()
    assert session["recordings"] == {}
    assert session["device"] == device and session["activate"] is True

    coils = coil_paths(path)
    for k, coil in enumerate(coils):
        data = coil.read_bytes()
        r = upload(tech, session_id, k, data)
        assert r.status_code == 201, r.text
        assert r.json() == {"coil": k, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}

    recordings = pipeline.get(f"/v1/sessions/{session_id}").json()["recordings"]
    assert set(recordings) == {str(k) for k in range(len(coils))}
    assert recordings["0"]["sha256"] == hashlib.sha256(coils[0].read_bytes()).hexdigest()

    job = calibrate(tech, session_id)
    assert job["status"] == "succeeded", job
    assert job["progress"] == 1.0 and job["stage"] == "gates" and job["error"] is None
    assert job["calibration"] == {"device": device, "version": 1}
    assert job["attempts"] == 1 and job["started_at"] <= job["finished_at"]

    r = pipeline.get(f"/v1/devices/{device}/calibrations/active")
    assert r.status_code == 200
    body = r.json()
    assert body["version"] == 1 and body["status"] == "active"
    document = GeometryDocument.model_validate({k: v for k, v in body.items() if k not in ("version", "status")})
    assert document.device == device and document.session == session_id
    assert len(document.channels) == len(json.loads((path / "device.json").read_text())["channels"])
    assert document.passed

    items = pipeline.get(f"/v1/devices/{device}/calibrations").json()
    assert items["next"] is None
    assert [(i["version"], i["session"], i["status"], i["active"]) for i in items["items"]] == [
        (1, session_id, "active", True)
    ]
    summary = {d["id"]: d for d in pipeline.get("/v1/devices").json()["items"]}[device]
    assert summary["active_version"] == 1


def test_health_needs_no_token(server):
    with server.client() as anonymous:
        r = anonymous.get("/v1/health")
    assert r.status_code == 200 and r.json() == {"status": "ok"}


def test_registration_is_idempotent_and_immutable(tech, pipeline, session_dir):
    path = session_dir()
    device = json.loads((path / "device.json").read_text())
    headers = {"Content-Type": "application/json"}
    assert tech.post("/v1/devices", json=device).status_code == 201
    again = tech.post("/v1/devices", json=device)
    assert again.status_code == 200 and again.json()["id"] == device["id"]
    device["channels"][0]["gain"] = 2.0
    changed = tech.post("/v1/devices", json=device)
    assert changed.status_code == 409 and "immutable" in changed.json()["detail"]
    assert pipeline.get(f"/v1/devices/{device['id']}").json()["channels"][0]["gain"] == 1.0
    calibrator = (path / "calibrator.json").read_bytes()
    assert tech.post("/v1/calibrators", content=calibrator, headers=headers).status_code in (200, 201)
    cal_id = json.loads(calibrator)["id"]
    assert pipeline.get(f"/v1/calibrators/{cal_id}").json()["id"] == cal_id
