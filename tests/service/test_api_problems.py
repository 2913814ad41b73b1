"""Every error is application/problem+json that names what was wrong and what was expected."""

from __future__ import annotations

import json

from http_helpers import assert_problem, register


def test_unknown_route_and_wrong_method(server, pipeline):
    body = assert_problem(pipeline.get("/v1/nowhere"), 404, "no route /v1/nowhere")
    assert body["instance"] == "/v1/nowhere"
    assert_problem(pipeline.get("/nowhere"), 404, "/v1")  # "/" itself is the web page (issue 8)
    r = pipeline.delete("/v1/devices")
    assert_problem(r, 405, "DELETE is not allowed", "allowed: GET, POST")
    assert r.headers["allow"] == "GET, POST"


def test_validation_names_the_field(tech, session_dir):
    device = json.loads((session_dir() / "device.json").read_text())
    device["channels"][2]["normal"] = [0, 0, 0]
    body = assert_problem(tech.post("/v1/devices", json=device), 422, "channels[2].normal", "non-zero vector")
    assert body["errors"][0]["field"] == "channels[2].normal"
    device["channels"][2]["normal"] = [0, 0, 1]
    device["chanels"] = []
    assert_problem(tech.post("/v1/devices", json=device), 422, "chanels", "unknown fields are rejected")
    del device["chanels"], device["id"]
    assert_problem(tech.post("/v1/devices", json=device), 422, "id: is required")


def test_session_body_uses_the_contract_checks(tech, session_dir):
    path = session_dir()
    register(tech, path)
    device = json.loads((path / "device.json").read_text())["id"]
    session = json.loads((path / "session.json").read_text())
    del session["device"]
    url = f"/v1/devices/{device}/sessions"
    assert_problem(tech.post(url, json=session | {"drive_frequency": 600.0}), 422, "drive_frequency", "nyquist")
    assert_problem(tech.post(url, json=session | {"sfreq": -1}), 422, "sfreq", "greater than 0", "got -1")
    assert_problem(tech.post(url, json=session | {"device": device}), 422, "device", "unknown fields")
    assert_problem(tech.post(url, json=session | {"calibrator": "no-such-cal"}), 404, "no calibrator 'no-such-cal'")
    assert_problem(tech.post("/v1/devices/no-such-device/sessions", json=session), 404, "no device")
    assert_problem(tech.post(url, content=b"{not json", headers={"Content-Type": "application/json"}), 422, "not valid JSON")


def test_path_parameters_are_checked(pipeline):
    assert_problem(pipeline.get("/v1/devices/x/calibrations/latest"), 422, "version", "integer")
    assert_problem(pipeline.get("/v1/devices/x/calibrations", params={"limit": 0}), 422, "limit")


def test_errors_log_no_traceback(server, tech, pipeline):
    """Refusals of every kind, made here, add no traceback to the server's log (whatever ran before)."""
    start = server.log.stat().st_size
    statuses = [
        pipeline.get("/v1/nowhere").status_code,
        pipeline.delete("/v1/devices").status_code,
        tech.post("/v1/devices", content=b"{not json", headers={"Content-Type": "application/json"}).status_code,
        pipeline.get("/v1/devices/x/calibrations/latest").status_code,
        tech.put("/v1/sessions/ses_nope/recordings/0", content=b"\x93NUMPY").status_code,
        pipeline.post("/v1/devices", json={}).status_code,
        tech.post("/v1/jobs/job_nope/cancel").status_code,
    ]
    assert statuses == [404, 405, 422, 422, 404, 403, 404]
    with server.log.open() as log:
        log.seek(start)
        written = log.read()
    assert "Traceback" not in written, written[-3000:]
