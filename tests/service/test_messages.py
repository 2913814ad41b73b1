"""Error messages a new user meets (issue 16): they name what was missing, briefly."""

from __future__ import annotations

import json

from http_helpers import assert_problem, device_of


def _session_with_coil_0(tech, path) -> str:
    """Register what ``path`` needs and upload coil 0 alone; returns the session id."""
    for kind, name in (("calibrators", "calibrator.json"), ("devices", "device.json")):
        r = tech.post(f"/v1/{kind}", content=(path / name).read_bytes(), headers={"Content-Type": "application/json"})
        assert r.status_code in (200, 201), r.text
    body = {k: v for k, v in json.loads((path / "session.json").read_text()).items() if k != "device"}
    session = tech.post(f"/v1/devices/{device_of(path)}/sessions", json=body).json()["id"]
    r = tech.put(f"/v1/sessions/{session}/recordings/0", content=(path / "coil_0.npy").read_bytes(),
                 headers={"Content-Type": "application/octet-stream"})
    assert r.status_code in (200, 201), r.text
    return session


def test_calibrating_an_incomplete_session_gives_the_missing_coils_as_a_range(tech, session_dir):
    session = _session_with_coil_0(tech, session_dir())
    body = assert_problem(tech.post(f"/v1/sessions/{session}/calibrate"), 409, "coil(s) 1–30 (30 of 31)")
    assert body["missing"] == list(range(1, 31))  # the machine-readable list stays complete


def test_activation_without_a_body_names_the_reason_it_needs(admin):
    for request in ({}, {"headers": {"Content-Type": "application/json"}}):
        body = assert_problem(admin.post("/v1/devices/nothing/calibrations/1/activate", **request), 422, "reason")
        assert body["errors"] == [{"field": "reason", "message": "is required but missing"}]


def test_the_last_cooldown_counts_calibrated_sessions_and_says_when_one_is_uploading(tech, session_dir):
    path = session_dir()
    _session_with_coil_0(tech, path)
    history = tech.get(f"/v1/devices/{device_of(path)}/history").json()
    assert history["last_cooldown"] is None and history["uploading"] is True
    overview = {d["id"]: d for d in tech.get("/v1/reports/devices").json()["items"]}
    assert overview[device_of(path)]["last_cooldown"] is None  # an open session is not a cooldown yet
