"""Versions across cooldowns: ETags, automatic activation, candidates, rollback, the audit trail."""

from __future__ import annotations

import pytest
from http_helpers import assert_problem, cooldown, device_of

from megcal_core.simulate import Faults

pytestmark = pytest.mark.database  # run again on PostgreSQL by make test (see the Makefile)


def test_etag_and_304(tech, pipeline, session_dir):
    path = session_dir()
    device = device_of(path)
    cooldown(tech, path)
    first = pipeline.get(f"/v1/devices/{device}/calibrations/active")
    etag = first.headers["etag"]
    assert etag.startswith('"') and etag.endswith('"') and not etag.startswith("W/")
    assert first.headers["cache-control"] == "no-cache"
    again = pipeline.get(f"/v1/devices/{device}/calibrations/active", headers={"If-None-Match": etag})
    assert again.status_code == 304 and again.content == b""
    assert again.headers["etag"] == etag and again.headers["cache-control"] == "no-cache"
    listed = pipeline.get(f"/v1/devices/{device}/calibrations/active", headers={"If-None-Match": f'"other", W/{etag}'})
    assert listed.status_code == 304
    stale = pipeline.get(f"/v1/devices/{device}/calibrations/active", headers={"If-None-Match": '"stale"'})
    assert stale.status_code == 200 and stale.content == first.content
    # The same version by number is the same representation, with the same ETag.
    by_version = pipeline.get(f"/v1/devices/{device}/calibrations/1")
    assert by_version.content == first.content and by_version.headers["etag"] == etag


def test_two_cooldowns_then_a_rollback(tech, admin, pipeline, session_dir):
    first_dir = session_dir(seed=1)
    device = device_of(first_dir)
    second_dir = session_dir(device_id=device, seed=3)
    cooldown(tech, first_dir)
    v1 = pipeline.get(f"/v1/devices/{device}/calibrations/active")
    cooldown(tech, second_dir)
    v2 = pipeline.get(f"/v1/devices/{device}/calibrations/active")
    assert (v1.json()["version"], v2.json()["version"]) == (1, 2)
    assert v1.headers["etag"] != v2.headers["etag"]
    # The first version is still served as it was, now as a candidate.
    old = pipeline.get(f"/v1/devices/{device}/calibrations/1").json()
    assert old["status"] == "candidate" and old["channels"] == v1.json()["channels"]

    # Rolling back needs a reason and an up-to-date If-Match.
    url = f"/v1/devices/{device}/calibrations/1/activate"
    assert_problem(admin.post(url, json={"reason": "  "}), 422, "reason")
    assert_problem(admin.post(url, json={"reason": "x"}, headers={"If-Match": v1.headers["etag"]}), 412, "version 2 is active")
    assert_problem(tech.post(url, json={"reason": "I am no admin"}), 403, "needs role admin")
    r = admin.post(url, json={"reason": "v2 drifted after the helium refill"}, headers={"If-Match": v2.headers["etag"]})
    assert r.status_code == 200, r.text
    assert r.json() == {"device": device, "version": 1, "previous": 2, "status": "active"}
    active = pipeline.get(f"/v1/devices/{device}/calibrations/active")
    assert active.json()["version"] == 1 and active.content == v1.content
    assert r.headers["etag"] == active.headers["etag"] == v1.headers["etag"]
    assert_problem(admin.post(url, json={"reason": "again"}), 409, "active already")

    listing = pipeline.get(f"/v1/devices/{device}/calibrations").json()["items"]
    assert [(i["version"], i["status"], i["active"]) for i in listing] == [(2, "candidate", False), (1, "active", True)]

    trail = pipeline.get(f"/v1/devices/{device}/audit", params={"limit": 1000}).json()["items"]
    actions = [(t["action"], t["actor"], t["subject"]) for t in reversed(trail)]
    activations = [a for a in actions if a[0].startswith("calibration.activat")]
    assert [a[0] for a in activations] == [
        "calibration.activated",  # v1, automatically
        "calibration.activated",  # v2, automatically
        "calibration.activation_refused",  # stale If-Match
        "calibration.activation_refused",  # technician
        "calibration.activated",  # the rollback
        "calibration.activation_refused",  # already active
    ]
    assert activations[0][1].startswith("job:") and activations[1][1].startswith("job:")
    assert activations[3][1] == "test-technician" and activations[4][1] == "test-admin"
    rollback = next(t for t in trail if t["action"] == "calibration.activated" and t["actor"] == "test-admin")
    assert rollback["reason"] == "v2 drifted after the helium refill" and rollback["details"] == {"previous": 2}
    kinds = {a[0] for a in actions}
    assert {"device.registered", "session.registered", "recording.uploaded", "job.queued", "job.started",
            "job.succeeded", "calibration.created"} <= kinds
    uploads = [t for t in trail if t["action"] == "recording.uploaded"]
    assert {u["actor"] for u in uploads} == {"test-technician"} and all(len(u["details"]["sha256"]) == 64 for u in uploads)


def test_failed_gates_leave_a_candidate_that_says_why(tech, admin, pipeline, session_dir):
    path = session_dir(faults=Faults(flat_channels=tuple(range(16))))
    device = device_of(path)
    cooldown(tech, path)
    assert_problem(pipeline.get(f"/v1/devices/{device}/calibrations/active"), 404, "no active calibration")
    [item] = pipeline.get(f"/v1/devices/{device}/calibrations").json()["items"]
    assert item["status"] == "needs_review" and not item["passed"] and not item["active"]
    assert item["reasons"] and all(isinstance(r, str) and r for r in item["reasons"])
    document = pipeline.get(f"/v1/devices/{device}/calibrations/1").json()
    assert document["status"] == "needs_review"
    assert {g["name"] for g in document["gates"] if not g["passed"]}
    # An admin may still activate it, with a reason; If-Match "*" needs an active version to exist.
    url = f"/v1/devices/{device}/calibrations/1/activate"
    assert_problem(admin.post(url, json={"reason": "x"}, headers={"If-Match": "*"}), 412, "no version is active")
    assert admin.post(url, json={"reason": "reviewed: the flat channels are unplugged"}).status_code == 200
    assert pipeline.get(f"/v1/devices/{device}/calibrations/active").json()["status"] == "active"


def test_activate_false_keeps_a_candidate(tech, pipeline, session_dir):
    path = session_dir()
    device = device_of(path)
    cooldown(tech, path, activate=False)
    [item] = pipeline.get(f"/v1/devices/{device}/calibrations").json()["items"]
    assert (item["status"], item["passed"], item["active"]) == ("candidate", True, False)
    assert item["reasons"] == ["the session was registered with activate=false"]


def test_versions_belong_to_their_device(tech, admin, pipeline, session_dir):
    mine, other = session_dir(), session_dir()
    cooldown(tech, mine)
    cooldown(tech, other)
    other_device = device_of(other)
    assert_problem(
        admin.post(f"/v1/devices/{other_device}/calibrations/2/activate", json={"reason": "wrong device"}),
        404, f"device {other_device!r} has no calibration version 2", "versions are 1..1",
    )
    assert_problem(pipeline.get(f"/v1/devices/{other_device}/calibrations/7"), 404, "no calibration version 7")
    assert_problem(pipeline.get("/v1/devices/nobody/calibrations/active"), 404, "no device 'nobody'")


def test_pagination(tech, pipeline, session_dir):
    first = session_dir(seed=1)
    device = device_of(first)
    cooldown(tech, first)
    cooldown(tech, session_dir(device_id=device, seed=3))
    page = pipeline.get(f"/v1/devices/{device}/calibrations", params={"limit": 1}).json()
    assert [i["version"] for i in page["items"]] == [2] and page["next"]
    rest = pipeline.get(f"/v1/devices/{device}/calibrations", params={"limit": 1, "cursor": page["next"]}).json()
    assert [i["version"] for i in rest["items"]] == [1] and rest["next"] is None
    assert_problem(pipeline.get(f"/v1/devices/{device}/calibrations", params={"cursor": "bogus"}), 400, "cursor")
    audit = pipeline.get(f"/v1/devices/{device}/audit", params={"limit": 2}).json()
    older = pipeline.get(f"/v1/devices/{device}/audit", params={"limit": 2, "cursor": audit["next"]}).json()
    assert audit["items"][-1]["id"] > older["items"][0]["id"]
