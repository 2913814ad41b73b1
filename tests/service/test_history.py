"""History a physicist can reason with (issue 15): which sensors moved, which drift, and the reports' numbers.

Five cooldowns of a 306-channel helmet, built from the contract
(history_docs.py) and stored through the real service and database: the
third moves three sensors by 0.3 mm (10 sd of a difference), and from the
fourth on one sensor drifts by 0.1 mm per cooldown (3.3 sd a step, below
the diff's threshold of 5). The helmet also sits a few mm from its nominal
geometry, as a cold helmet does, and the third cooldown flags one sensor,
which keeps its nominal geometry: it must be excluded, never counted as a move.
"""

from __future__ import annotations

import time

import pytest
from databases import fresh_database
from history_docs import DRIFT, DRIFTING, FLAGGED, JUMP, JUMPED, cooldown, five_cooldowns, helmet, store
from inprocess import start_api, stop_api

from megcal_core.contract import GeometryDocument
from service.calibrations.diff import Floors, diff_documents
from service.reports import trend
from service.settings import Settings

@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """The in-process API on a database of its own, with the five cooldowns stored as versions 1..5."""
    with fresh_database("history") as url:
        api = start_api(tmp_path_factory.mktemp("megcal-history"), url)
        device = helmet("history-306")
        documents = five_cooldowns(device)
        with api.client("technician") as tech:
            versions = store(tech, api.app.state.db, device, documents)
        yield api, device, documents, versions
        stop_api(api)


@pytest.fixture
def reader(world):
    with world[0].client("pipeline") as client:
        yield client


def names(device, indices) -> set[str]:
    return {device.channels[i].name for i in indices}


def test_the_diff_of_3_against_2_marks_exactly_the_three_moved_sensors(world, reader):
    _, device, _, versions = world
    assert versions == [1, 2, 3, 4, 5]
    r = reader.get(f"/v1/devices/{device.id}/calibrations/3/diff", params={"against": 2})
    assert r.status_code == 200, r.text
    body = r.json()
    assert set(body["summary"]["moved"]) == names(device, JUMPED)
    moved = [c for c in body["channels"] if c["moved"]]
    assert len(moved) == 3
    for c in moved:
        # 0.3 mm against a difference sd of 30 um: z near 10 (noise moves it by about 1)
        assert abs(c["displacement"] - JUMP) < 1e-4 and 7 < c["displacement_z"] < 13, c
        assert c["displacement_sd"] == pytest.approx(30e-6, rel=1e-9)
    # the flagged sensor kept its nominal geometry, 3 mm from the cold truth: excluded, listed, not compared
    flagged = device.channels[FLAGGED].name
    assert body["excluded"] == [{"name": flagged, "reasons": ["v3: flat: no signal above the noise"]}]
    assert flagged not in {c["name"] for c in body["channels"]}
    assert body["summary"]["n_compared"] == 305 and body["summary"]["displacement_max"] < 5e-4
    # the drift's single steps stand below the threshold: not a move
    step = reader.get(f"/v1/devices/{device.id}/calibrations/5/diff", params={"against": 4}).json()
    assert step["summary"]["moved"] == []
    drifter = next(c for c in step["channels"] if c["name"] == device.channels[DRIFTING].name)
    assert 2.5 < drifter["displacement_z"] < 5, drifter


def test_floors_and_threshold_are_settable_and_bad_ones_are_refused(world, reader):
    device = world[1]
    url = f"/v1/devices/{device.id}/calibrations/3/diff"
    assert reader.get(url, params={"against": 2, "position_floor": 1e-3}).json()["summary"]["moved"] == []
    assert reader.get(url, params={"against": 2, "z_threshold": 20}).json()["summary"]["moved"] == []
    both = reader.get(url, params={"against": 2, "position_floor": 0, "z_threshold": 5}).json()
    assert both["floors"]["position"] == 0 and set(both["summary"]["moved"]) == names(device, JUMPED)
    for params, status, words in (
        ({"against": 2, "position_floor": -1}, 422, "position_floor"),
        ({"against": 2, "z_threshold": 0}, 422, "z_threshold"),
        ({}, 422, "against"),
        ({"against": 3}, 422, "itself"),
        ({"against": 99}, 404, "1..5"),
    ):
        r = reader.get(url, params=params)
        assert r.status_code == status and r.headers["content-type"].startswith("application/problem+json"), r.text
        assert words in r.text, r.text


def test_the_settings_give_the_default_floors(monkeypatch):
    monkeypatch.setenv("MEGCAL_DIFF_Z_THRESHOLD", "7")
    monkeypatch.setenv("MEGCAL_DIFF_POSITION_FLOOR", "2e-4")
    settings = Settings()
    assert (settings.diff_z_threshold, settings.diff_position_floor) == (7.0, 2e-4)
    monkeypatch.setenv("MEGCAL_DIFF_NORMAL_FLOOR", "-1")
    with pytest.raises(ValueError, match="diff_normal_floor"):
        Settings()


# 20 noise-only cooldowns, seeds 1000..1019: 19 diffs of 306 sensors (5814 comparisons).
NOISE_SEEDS = list(range(1000, 1020))


def test_at_most_one_percent_false_alarms_over_20_noise_only_cooldowns():
    device = helmet("noise-306")
    documents = [cooldown(device, k, seed=s) for k, s in enumerate(NOISE_SEEDS)]
    diffs = [diff_documents(b, a) for a, b in zip(documents, documents[1:])]
    alarms = sum(d.summary.n_moved for d in diffs)
    compared = sum(d.summary.n_compared for d in diffs)
    assert compared == 19 * 306
    # The bound is the issue's (1 %); z > 5 under noise alone is far rarer (z**2 ~ chi2_3 / 3 for the
    # displacement), so even the practical floors aside the count here is expected to be 0.
    assert alarms / compared <= 0.01, alarms
    floorless = [diff_documents(b, a, floors=Floors(0, 0, 0)) for a, b in zip(documents, documents[1:])]
    assert sum(d.summary.n_moved for d in floorless) / compared <= 0.01
    # the trend over those cooldowns names no drift
    t = trend.trend(list(enumerate(documents, 1)), z_threshold=5.0, floors=Floors())
    assert t.drifts == ()


def test_the_trend_names_the_drifting_sensor_and_not_the_jumps(world, reader):
    device = world[1]
    body = reader.get(f"/v1/devices/{device.id}/trend").json()
    assert body["versions"] == [1, 2, 3, 4, 5] and body["n_sensors"] == 306
    [drift] = body["drifts"]
    assert drift["name"] == device.channels[DRIFTING].name and (drift["start"], drift["end"]) == (3, 5)
    assert abs(drift["displacement"] - 2 * DRIFT) < 5e-5 and drift["z"] > 5
    top = {s["name"] for s in body["most_changed"][:3]}
    assert top == names(device, JUMPED)  # the jumps are the most changed, but no drift
    svg = reader.get(body["svg"])
    assert svg.status_code == 200 and svg.headers["content-type"].startswith("image/svg+xml")
    assert f"{drift['name']} drifts v3\u2013v5" in svg.text and svg.text.count("<rect") >= 306 * 4
    missing = reader.get("/v1/devices/no-such-helmet/trend")
    assert missing.status_code == 404 and "no-such-helmet" in missing.json()["detail"]


def test_the_report_and_timeline_count_moves_without_flagged_channels(world, reader):
    device = world[1]
    report = reader.get(f"/v1/devices/{device.id}/calibrations/3/report").json()
    assert report["previous"] == 2
    assert set(report["moved_from_previous"]) == names(device, JUMPED)
    assert report["excluded_from_previous"] == [device.channels[FLAGGED].name]
    # the flagged sensor's nominal geometry is 3 mm off: counting it would put the maximum near 3 mm
    assert report["from_previous"]["max"] < 5e-4
    history = reader.get(f"/v1/devices/{device.id}/history").json()
    v3 = next(i for i in history["items"] if i["version"] == 3)
    assert set(v3["moved"]) == names(device, JUMPED) and v3["from_before"]["max"] < 5e-4


def test_the_compare_figures_draw_z_and_the_change(world, reader):
    device = world[1]
    for name in ("z", "change"):
        r = reader.get(f"/v1/devices/{device.id}/calibrations/3/diff/plots/{name}.svg", params={"against": 2})
        assert r.status_code == 200 and r.headers["content-type"].startswith("image/svg+xml"), r.text[:300]
        assert "compared with v2" in r.text
    r = reader.get(f"/v1/devices/{device.id}/calibrations/3/diff/plots/z.svg", params={"against": 77})
    assert r.status_code == 404 and "1..5" in r.json()["detail"]


TREND_SECONDS = 2.0  # the issue's bound, CPU; about 0.5 s here (bench/report.py), so 4x room for a slower machine


def test_the_trend_of_50_cooldowns_of_306_sensors_renders_in_under_2_s():
    device = helmet("trend-50")
    stored = [(k + 1, cooldown(device, k, seed=2000 + k).model_dump_json()) for k in range(50)]  # as the database holds them
    start = time.process_time()  # CPU time: this machine is shared, wall time is noisy
    versions = [(v, GeometryDocument.model_validate_json(body)) for v, body in stored]
    t = trend.trend(versions, z_threshold=5.0, floors=Floors())
    body = trend.svg(t, device.id)
    seconds = time.process_time() - start
    assert t.z.shape == (306, 49) and body.count(b"<rect") >= 306 * 49
    assert seconds < TREND_SECONDS, seconds


def test_a_channel_absent_from_one_version_or_without_sd_is_never_called_moved():
    device = helmet("edge-12", 12)
    older = cooldown(device, 1, seed=1)
    channels = [c.model_dump() for c in cooldown(device, 2, seed=2).channels]
    channels[0]["position"] = tuple(p + 0.01 for p in channels[0]["position"])  # 10 mm, but no sd to judge it by
    channels[0]["position_sd"] = None
    newer = older.model_copy(update={"channels": [type(older.channels[0]).model_validate(c) for c in channels[:-1]]})
    d = diff_documents(newer, older, labels=("v2", "v1"))
    assert [(e.name, e.reasons) for e in d.excluded] == [(device.channels[-1].name, ("absent from v2",))]
    first = d.channels[0]
    assert first.displacement > 0.0099 and first.displacement_sd is None and first.displacement_z is None
    assert not first.moved and d.summary.n_moved == 0 and d.summary.n_compared == 11
    with pytest.raises(ValueError, match="z_threshold"):
        diff_documents(newer, older, z_threshold=-1)
    with pytest.raises(ValueError, match="position floor"):
        Floors(position=float("nan"))


def test_a_report_and_the_history_read_the_device_row_once(world):
    from sqlalchemy import event

    from service.reports import service as reports

    api, device = world[0], world[1]
    database = api.app.state.db
    sent: list[str] = []

    def keep(_conn, _cursor, sql, *_args) -> None:
        sent.append(" ".join(sql.split()).lower())

    event.listen(database.engine, "before_cursor_execute", keep)
    try:
        with database.read() as db:
            subject = reports.load(db, device.id, 3)
            assert subject.previous == 2  # the activations still give the version before
            assert sum(" from devices" in sql for sql in sent) == 1
            sent.clear()
            assert [step.row.version for step in reports.history(db, device.id).items] == [5, 4, 3, 2, 1]
            assert sum(" from devices" in sql for sql in sent) == 1
    finally:
        event.remove(database.engine, "before_cursor_execute", keep)
