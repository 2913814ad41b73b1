"""The file contract: round trips, and plain errors for malformed session directories."""

import json

import numpy as np
import pytest
from pydantic import ValidationError

from megcal_core.contract import Calibrator, Device, GeometryDocument, Session
from megcal_core.io import SessionError, load_session_dir, open_recording, read_geometry, write_json
from megcal_core.simulate import simulate_session, write_simulated


@pytest.fixture
def session_dir(tmp_path):
    sim = simulate_session(30, seed=2, duration=0.5)
    return write_simulated(tmp_path / "s", sim), sim


def test_session_directory_round_trip(session_dir):
    path, sim = session_dir
    loaded = load_session_dir(path)
    assert loaded.device == sim.device
    assert loaded.calibrator == sim.calibrator
    assert loaded.session == sim.session
    recs = loaded.recordings()
    assert len(recs) == len(sim.calibrator.coils)
    np.testing.assert_array_equal(recs[4], sim.recording(4))
    assert isinstance(recs[0], np.memmap)  # never loaded whole
    truth = json.loads((path / "truth.json").read_text())
    assert len(truth["channels"]) == 30


def test_geometry_document_round_trip(session_dir, tmp_path):
    from megcal_core.calibrate import calibrate

    path, sim = session_dir
    loaded = load_session_dir(path)
    doc = calibrate(loaded.device, loaded.calibrator, loaded.session, loaded.recordings(), session_id="s1").document
    write_json(tmp_path / "geometry.json", doc)
    again = read_geometry(tmp_path / "geometry.json")
    assert again == doc
    assert again.fit.success and again.fit.status and again.fit.message
    assert {g.name for g in again.gates} >= {"converged", "calibrator_inside", "calibrator_clearance", "calibrator_pose_sd"}
    # a document stored before the fit carried its status still reads
    old = json.loads(doc.model_dump_json())
    for key in ("status", "message", "success"):
        del old["fit"][key]
    assert GeometryDocument.model_validate(old).fit.status == ""
    assert set(json.loads((tmp_path / "geometry.json").read_text())) >= {
        "device", "session", "method", "created_at", "frame", "channels", "coils", "calibrator_pose", "fit",
    }


def _edit(path, name, change):
    data = json.loads((path / name).read_text())
    change(data)
    (path / name).write_text(json.dumps(data))


@pytest.mark.parametrize(
    "breakage, message",
    [
        (lambda p: (p / "device.json").unlink(), "device.json is missing"),
        (lambda p: (p / "coil_3.npy").unlink(), r"recordings missing for coil\(s\) 3"),
        (lambda p: (p / "session.json").write_text("{not json"), "session.json is not a valid session"),
        (lambda p: _edit(p, "session.json", lambda d: d.update(drive_frequency=600.0)), "Nyquist"),
        (lambda p: _edit(p, "session.json", lambda d: d.update(sfreq=-1)), "sfreq"),
        (lambda p: _edit(p, "session.json", lambda d: d.update(device="other")), "names device 'other'"),
        (lambda p: _edit(p, "device.json", lambda d: d["channels"][1].update(name=d["channels"][0]["name"])), "unique"),
        (lambda p: _edit(p, "device.json", lambda d: d["channels"][0].update(normal=[0, 0, 0])), "non-zero"),
        (lambda p: _edit(p, "device.json", lambda d: d["channels"][0].update(colour="red")), "colour"),
        (lambda p: _edit(p, "calibrator.json", lambda d: d.update(coils=[])), "coils"),
    ],
)
def test_malformed_session_directory_gives_a_plain_error(session_dir, breakage, message):
    path, _ = session_dir
    breakage(path)
    with pytest.raises(SessionError, match=message):
        load_session_dir(path).recordings()


@pytest.mark.parametrize(
    "content, message",
    [
        (lambda: np.zeros((30, 100), dtype=np.complex128), "dtype complex128"),
        (lambda: np.zeros((30, 100), dtype=np.int32), "dtype int32"),
        (lambda: np.zeros((29, 100)), "29 channels; the device has 30"),
        (lambda: np.zeros(100), "expected \\(n_channels, n_times\\)"),
        (lambda: np.array([[{"a": 1}]] * 30, dtype=object), "Python objects"),
    ],
)
def test_bad_recordings_are_refused(tmp_path, content, message):
    np.save(tmp_path / "coil_0.npy", content(), allow_pickle=True)
    with pytest.raises(SessionError, match=message):
        open_recording(tmp_path / "coil_0.npy", n_channels=30, coil=0)


def test_truncated_and_random_recordings_are_refused(tmp_path):
    np.save(tmp_path / "coil_0.npy", np.zeros((30, 100)))
    raw = (tmp_path / "coil_0.npy").read_bytes()
    (tmp_path / "coil_0.npy").write_bytes(raw[:-8])
    with pytest.raises(SessionError, match="truncated"):
        open_recording(tmp_path / "coil_0.npy", n_channels=30, coil=0)
    (tmp_path / "coil_1.npy").write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(SessionError, match="not a valid .npy"):
        open_recording(tmp_path / "coil_1.npy", n_channels=30, coil=1)


def test_a_pickle_in_a_recording_is_never_executed(tmp_path):
    marker = tmp_path / "pwned"

    class Exploit:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    np.save(tmp_path / "coil_0.npy", np.array([[Exploit()]], dtype=object), allow_pickle=True)
    with pytest.raises(SessionError):
        open_recording(tmp_path / "coil_0.npy", n_channels=1, coil=0)
    assert not marker.exists()


def test_contract_rejects_nan_and_normalises_normals():
    with pytest.raises(ValidationError):
        Session(device="d", calibrator="c", sfreq=float("nan"), drive_frequency=10)
    dev = Device(id="d1", channels=[{"name": "A", "position": [0, 0, 0.1], "normal": [0, 0, 2]}])
    assert dev.channels[0].normal == (0.0, 0.0, 1.0)
    with pytest.raises(ValidationError, match="pattern"):
        Device(id="../etc", channels=[{"name": "A", "position": [0, 0, 0.1], "normal": [0, 0, 1]}])
    with pytest.raises(ValidationError, match="one line"):
        Calibrator(id="c", coils=[{"position": [0, 0, z], "normal": [0, 0, 1], "moment": 1e-7} for z in (0, 1, 2)])
    # a misspelt key is refused, not silently replaced by a default
    with pytest.raises(ValidationError, match="line_frequncy"):
        Session(device="d", calibrator="c", sfreq=1000.0, drive_frequency=10.0, line_frequncy=50.0)
