"""Multiplexed sessions through the API (issue 12): registration, uploads and the session's state.

A session may drive its coils in blocks, each block one recording at
distinct frequencies. These tests run the app in this process on a real
database (SQLite, or PostgreSQL in the suite's second pass) with a small
device and calibrator: the refusals are about the design and the recordings'
lengths, not the physics, so the samples are plain noise.
"""

from __future__ import annotations

import hashlib
import io
import json

import numpy as np
import pytest
from http_helpers import assert_problem
from sqlalchemy import func, select

from megcal_core.simulate import simulate_session
from service.sessions.models import RecordingRow, SessionRow

pytestmark = pytest.mark.database  # run again on PostgreSQL by make test (see the Makefile)

N_SENSORS, N_COILS, SFREQ = 8, 6, 1000.0
# Block 0 needs 3 / 6 Hz = 0.5 s to resolve its closest pair; block 1 needs 3 / 0.4 Hz = 7.5 s.
BLOCKS = [
    {"coils": [0, 2, 4], "frequencies": [11.0, 17.0, 23.0]},
    {"coils": [5, 3, 1], "frequencies": [13.0, 13.4, 29.0], "phases": [0.0, 0.3, 1.1]},
]


@pytest.fixture(scope="module")
def world(api):
    """A device and a calibrator of N_COILS coils, registered once for the module."""
    sim = simulate_session(N_SENSORS, n_coils=N_COILS, duration=0.1, seed=5)
    device = sim.device.model_copy(update={"id": "blocks-api-helmet"})
    with api.client("technician") as tech:
        for kind, model in (("calibrators", sim.calibrator), ("devices", device)):
            r = tech.post(f"/v1/{kind}", content=model.model_dump_json(), headers={"Content-Type": "application/json"})
            assert r.status_code in (200, 201), r.text
    return device, sim.calibrator


@pytest.fixture
def pipeline_api(api):
    client = api.client("pipeline")
    yield client
    client.close()


def _body(world, **fields) -> dict:
    _, calibrator = world
    return {"calibrator": calibrator.id, "sfreq": SFREQ, "blocks": BLOCKS} | fields


def _sessions_of(api, device_id: str) -> int:
    with api.app.state.db.read() as db:
        return db.scalar(select(func.count()).select_from(SessionRow).where(SessionRow.device_id == device_id))


def _npy(n_times: int, seed: int = 0) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.random.default_rng(seed).normal(0, 1e-12, (N_SENSORS, n_times)), allow_pickle=False)
    return buffer.getvalue()


def _register(api_tech, world, **fields) -> str:
    r = api_tech.post(f"/v1/devices/{world[0].id}/sessions", json=_body(world, **fields))
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _with(b: int, **changes) -> list[dict]:
    return [block | changes if k == b else block for k, block in enumerate(BLOCKS)]


@pytest.mark.parametrize(
    ("fields", "words"),
    [
        # 0.05 Hz apart needs 3 / 0.05 = 60 s; the plan says 10 s
        ({"blocks": _with(0, frequencies=[11.0, 11.05, 23.0], duration=10.0)},
         ["blocks[0]", "11 hz and 11.05 hz", "0.05 hz apart", "10 s recording cannot resolve", "at least 60 s"]),
        ({"blocks": [BLOCKS[0], {"coils": [5, 3], "frequencies": [13.0, 29.0]}]}, ["coil(s) [1] in no block"]),
        ({"blocks": [BLOCKS[0], _with(1, coils=[5, 3, 2])[1]]}, ["coil(s) [2] appear in more than one"]),
        ({"blocks": [BLOCKS[0], _with(1, coils=[5, 3, 1, 6], frequencies=[13.0, 13.4, 29.0, 31.0], phases=None)[1]]},
         ["coil(s) [6] beyond the calibrator's 6", "coils 0..5"]),
        ({"drive_frequency": 12.5}, ["no drive_frequency", "each block gives its own"]),
        ({"drive_phase": 0.2}, ["no drive_frequency or drive_phase"]),
        ({"blocks": _with(1, frequencies=[13.0, 13.4, 500.0])}, ["blocks[1].frequencies[2] 500.0 hz", "nyquist"]),
        ({"blocks": _with(0, frequencies=[11.0, 17.0])}, ["a block of 3 coils needs one frequency", "got 2 frequencies"]),
        # 0.1 Hz from the lab's 50 Hz needs 30 s; the plan says 10 s
        ({"blocks": _with(0, frequencies=[11.0, 49.9, 23.0], duration=10.0), "line_frequency": 50.0},
         ["drive frequency 49.9 hz of blocks[0]", "0.1 hz from the 50 hz mains' harmonic 1", "10 s recording cannot",
          "30 s", "plan-drive --line-frequency 50"]),
        # coil by coil on a harmonic of the lab's 60 Hz: no recording tells them apart
        ({"blocks": None, "drive_frequency": 120.0, "line_frequency": 60.0},
         ["drive frequency 120 hz of the session lies on the 60 hz mains' harmonic 2", "no recording can"]),
        ({"blocks": _with(0, frequencies=[11.0, 11.0, 23.0])}, ["distinct"]),
    ],
    ids=["unresolved-pair", "coil-missing", "coil-twice", "coil-beyond", "drive-frequency", "drive-phase",
         "nyquist", "frequency-count", "near-the-mains", "on-a-mains-harmonic", "same-frequency"],
)
def test_a_bad_design_is_refused_at_registration_and_stores_nothing(api, api_tech, world, fields, words):
    before = _sessions_of(api, world[0].id)
    r = api_tech.post(f"/v1/devices/{world[0].id}/sessions", json=_body(world, **fields))
    body = assert_problem(r, 422, *words)
    assert "Traceback" not in body["detail"]
    assert _sessions_of(api, world[0].id) == before


def test_a_session_stored_before_the_mains_check_still_reads(api, api_tech, world):
    # the check is registration's, not the contract's: a stored document that it would refuse
    # (the session's drive on a harmonic of its mains) reads as it did, and the lock-in refuses it later
    session_id = _register(api_tech, world, blocks=None, drive_frequency=20.0)
    with api.app.state.db.write() as db:
        row = db.get(SessionRow, session_id)
        row.document = json.dumps(json.loads(row.document) | {"line_frequency": 20.0})
        db.commit()
    r = api_tech.get(f"/v1/sessions/{session_id}")
    assert r.status_code == 200, r.text
    assert r.json()["line_frequency"] == 20.0


def test_a_design_within_its_planned_durations_is_registered(api_tech, world):
    session_id = _register(api_tech, world, blocks=_with(1, duration=7.5))
    blocks = api_tech.get(f"/v1/sessions/{session_id}").json()["blocks"]
    assert [b["duration"] for b in blocks] == [None, 7.5]


def test_an_upload_too_short_for_its_block_or_beyond_the_design_is_refused(api, api_tech, world):
    session_id = _register(api_tech, world)
    url = f"/v1/sessions/{session_id}/recordings"
    # 1 s resolves block 0 (it needs 0.5 s) but not block 1 (7.5 s): the 422 names the length and the need
    assert api_tech.put(f"{url}/0", content=_npy(1000)).status_code == 201
    assert_problem(
        api_tech.put(f"{url}/1", content=_npy(1000)), 422,
        "block 1 is 1000 samples long (1 s at 1000 hz)", "13 hz and 13.4 hz", "at least 7.5 s",
    )
    assert_problem(api_tech.put(f"{url}/2", content=_npy(1000)), 404, "blocks 0..1", "no block 2")
    with api.app.state.db.read() as db:
        kept = sorted(db.scalars(select(RecordingRow.coil).where(RecordingRow.session_id == session_id)))
    assert kept == [0]
    assert_problem(api_tech.post(f"/v1/sessions/{session_id}/calibrate"), 409, "recordings of block(s) 1", "(1 of 2)")


def test_the_session_shows_its_design_and_each_block_received(api_tech, pipeline_api, world):
    session_id = _register(api_tech, world)
    first = _npy(1000, seed=1)
    assert api_tech.put(f"/v1/sessions/{session_id}/recordings/0", content=first).status_code == 201
    s = pipeline_api.get(f"/v1/sessions/{session_id}").json()
    assert s["multiplexed"] is True and s["drive_frequency"] is None and s["sfreq"] == SFREQ
    received, missing = s["blocks"]
    assert received == {
        "index": 0, "coils": [0, 2, 4], "frequencies": [11.0, 17.0, 23.0], "phases": None, "duration": None,
        "state": "received", "sha256": hashlib.sha256(first).hexdigest(), "bytes": len(first), "n_times": 1000,
    }
    assert missing == {
        "index": 1, "coils": [5, 3, 1], "frequencies": [13.0, 13.4, 29.0], "phases": [0.0, 0.3, 1.1], "duration": None,
        "state": "missing", "sha256": None, "bytes": None, "n_times": None,
    }
    # the field every client read before blocks, unchanged
    assert s["recordings"] == {"0": {"bytes": len(first), "sha256": hashlib.sha256(first).hexdigest()}}


def test_a_coil_by_coil_session_is_one_block_per_coil(api_tech, world):
    session_id = _register(api_tech, world, blocks=None, drive_frequency=12.5, drive_phase=0.25)
    data = _npy(200)
    assert api_tech.put(f"/v1/sessions/{session_id}/recordings/3", content=data).status_code == 201
    s = api_tech.get(f"/v1/sessions/{session_id}").json()
    assert s["multiplexed"] is False and s["drive_frequency"] == 12.5
    assert [(b["coils"], b["frequencies"], b["phases"]) for b in s["blocks"]] == [([k], [12.5], [0.25]) for k in range(N_COILS)]
    assert [b["state"] for b in s["blocks"]] == ["missing"] * 3 + ["received"] + ["missing"] * 2
    assert s["blocks"][3]["n_times"] == 200
    assert_problem(api_tech.put(f"/v1/sessions/{session_id}/recordings/{N_COILS}", content=data), 404, "no coil 6")
    assert_problem(api_tech.post(f"/v1/sessions/{session_id}/calibrate"), 409, "coil(s) 0\u20132, 4, 5", "(5 of 6)")


def test_the_report_words_say_how_the_session_was_driven(api, api_tech, world):
    from service.sessions.service import how_driven

    multiplexed = _register(api_tech, world)
    by_coil = _register(api_tech, world, blocks=None, drive_frequency=12.5)
    with api.app.state.db.read() as db:
        assert how_driven(db, multiplexed) == (
            "in 2 block(s) of coils driven at once, 6 coils each at its own frequency: "
            "block 0 drives coil(s) 0, 2, 4 at 11, 17, 23 Hz; block 1 drives coil(s) 5, 3, 1 at 13, 13.4, 29 Hz (phases given)"
        )
        assert how_driven(db, by_coil) == "coil by coil: 6 recordings, each driving one coil at 12.5 Hz, its phase estimated"


def test_a_fif_block_too_short_for_its_frequencies_is_refused(api_tech, world, tmp_path):
    import mne

    device, _ = world
    session_id = _register(api_tech, world)
    info = mne.create_info([c.name for c in device.channels], SFREQ, "mag")
    path = tmp_path / "block_1_raw.fif"
    data = np.random.default_rng(2).normal(0, 1e-12, (N_SENSORS, 2000))
    mne.io.RawArray(data, info, verbose="error").save(path, verbose="error")
    assert_problem(
        api_tech.put(f"/v1/sessions/{session_id}/recordings/1", content=path.read_bytes()), 422,
        "block 1 is 2000 samples long (2 s at 1000 hz)", "13 hz and 13.4 hz", "at least 7.5 s",
    )
    assert api_tech.get(f"/v1/sessions/{session_id}").json()["recordings"] == {}
