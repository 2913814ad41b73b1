"""The calibration valid at a date (issue 15): over HTTP, and chosen by the pipeline client from ``meas_date``.

``three_activations`` (conftest.py): one device of the session server with
three cooldowns, each activated by its own job. Instants are taken 1 ms either side of
them: the activations are seconds apart, and both SQLite and PostgreSQL keep
microseconds.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from datetime import datetime, timedelta

import mne
import numpy as np
import pytest
from http_helpers import assert_problem

from service.pipeline_client import ApiError, Client, applied_calibration, apply_to_raw

TICK = timedelta(milliseconds=1)


def _document_sha256(body: bytes) -> str:
    """The sha256 of the stored document: the served body is it with version and status put in front."""
    rest = body.split(b",", 2)[2]  # after '{"version":N,"status":"..."'
    return hashlib.sha256(b"{" + rest).hexdigest()


def test_active_at_an_instant_before_between_and_after_three_activations(three_activations, pipeline):
    device, _, activations = three_activations
    assert [v for v, _ in activations] == [1, 2, 3]
    (_, t1), (_, t2), (_, t3) = activations
    assert t1.tzinfo is not None and t1 < t2 < t3
    url = f"/v1/devices/{device}/calibrations/active"
    early = pipeline.get(url, params={"at": (t1 - TICK).isoformat()})
    assert_problem(early, 404, "had no active calibration", "before its first activation", t1.isoformat())
    for at, version in [(t1, 1), (t2 - TICK, 1), (t2, 2), (t3 - TICK, 2), (t3 + TICK, 3), (t3 + timedelta(days=365), 3)]:
        r = pipeline.get(url, params={"at": at.isoformat()})
        assert r.status_code == 200 and r.json()["version"] == version, (at, r.text)
        same = pipeline.get(f"/v1/devices/{device}/calibrations/{version}")
        assert r.headers["etag"] == same.headers["etag"] and r.content == same.content
        assert r.headers["megcal-document-sha256"] == _document_sha256(r.content)
        assert pipeline.get(url, params={"at": at.isoformat()}, headers={"If-None-Match": r.headers["etag"]}).status_code == 304
    never = pipeline.get("/v1/devices/no-such-device/calibrations/active", params={"at": t1.isoformat()})
    assert_problem(never, 404, "no-such-device")


def _raw(path, device: str, meas_date: datetime | None) -> mne.io.RawArray:
    """A recording on the device's channels (magnetometers, ones), made at ``meas_date``."""
    names = [c["name"] for c in json.loads((path / "device.json").read_text())["channels"]]
    raw = mne.io.RawArray(np.ones((len(names), 100)), mne.create_info(names, 1000.0, "mag"), verbose=False)
    raw.set_meas_date(meas_date)
    with raw.info._unlock():
        raw.info["device_info"] = {"serial": device}
    return raw


def test_the_pipeline_client_applies_the_calibration_of_the_recording_s_day(three_activations, server, tokens, tmp_path):
    device, path, activations = three_activations
    (_, t1), (_, t2), (_, t3) = activations
    with Client(server.url, tokens["pipeline"], cache_dir=tmp_path / "cache") as client:
        v2 = client.geometry(device, 2)
        raw = _raw(path, device, t2 + (t3 - t2) / 2)
        report = apply_to_raw(raw, client)  # the device from info["device_info"], the version from meas_date
        record = applied_calibration(raw.info)
        assert (record["device"], record["version"], record["chosen_by"]) == (device, 2, "meas_date")
        assert record["document_sha256"] == v2["document_sha256"] and len(record["document_sha256"]) == 64
        assert datetime.fromisoformat(record["valid_at"]) == raw.info["meas_date"]
        gains = np.array([c["gain"] for c in v2["channels"]])
        np.testing.assert_allclose(raw.get_data(), np.broadcast_to(1 / gains[:, None], raw.get_data().shape), rtol=1e-15)  # ones divided by v2's gains
        assert len(report.matched) == len(v2["channels"])
        np.testing.assert_array_equal(raw.info["chs"][0]["loc"][:3], v2["channels"][0]["position"])

        raw.save(tmp_path / "day_raw.fif", verbose=False)
        loaded = mne.io.read_raw_fif(tmp_path / "day_raw.fif", preload=True, verbose=False)
        assert applied_calibration(loaded.info) == record  # kept by FIF across save and load
        with pytest.raises(ValueError, match="already had megcal calibration .* version 2 applied"):
            apply_to_raw(loaded, client)

        explicit = _raw(path, device, t2 + (t3 - t2) / 2)
        apply_to_raw(explicit, client, version=1)
        at = _raw(path, device, t2 + (t3 - t2) / 2)
        apply_to_raw(at, client, at=t3 + TICK)
        assert [applied_calibration(r.info)["version"] for r in (explicit, at)] == [1, 3]
        undated = _raw(path, device, None)
        with pytest.warns(UserWarning, match="meas_date'] is not set"):
            apply_to_raw(undated, client)
        assert applied_calibration(undated.info)["chosen_by"] == "active"
        assert applied_calibration(undated.info)["version"] == 3
        too_early = _raw(path, device, t1 - TICK)
        with warnings.catch_warnings(action="error"), pytest.raises(ApiError, match="before its first activation"):
            apply_to_raw(too_early, client)
        assert applied_calibration(too_early.info) is None
