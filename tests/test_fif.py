"""FIF recordings read in chunks, session directories holding coil_<k>.fif, and apply_to_raw."""

import gzip

import mne
import numpy as np
import pytest

from megcal_core.fif import FifRecording, MissingChannelsError, open_fif_recording, split_fif_session
from megcal_core.io import SessionError, load_session_dir
from megcal_core.lockin import lock_in
from megcal_core.simulate import simulate_session, write_simulated
from service.pipeline_client import apply_to_raw

SFREQ = 1000.0


@pytest.fixture(scope="module")
def sim():
    return simulate_session(12, seed=1, duration=0.5, n_coils=4)


def _raw(sim, data, *extra):
    names = [c.name for c in sim.device.channels] + [n for n, _ in extra]
    types = ["mag"] * len(sim.device.channels) + [t for _, t in extra]
    return mne.io.RawArray(data, mne.create_info(names, SFREQ, types), verbose="error")


def test_a_fif_recording_streams_like_an_array(sim, tmp_path):
    data = sim.recording(0)
    rows = np.vstack([data[::-1], np.zeros((1, data.shape[1]))])  # reversed order, plus an EEG channel
    names = [c.name for c in sim.device.channels][::-1] + ["EEG001"]
    raw = mne.io.RawArray(rows, mne.create_info(names, SFREQ, ["mag"] * 12 + ["eeg"]), verbose="error")
    raw.save(tmp_path / "c_raw.fif", fmt="double", verbose="error")
    rec = open_fif_recording(tmp_path / "c_raw.fif", sim.device, sfreq=SFREQ)
    assert isinstance(rec, FifRecording) and not rec.raw.preload
    assert rec.shape == data.shape and rec.ndim == 2
    np.testing.assert_array_equal(rec[:, 100:130], data[:, 100:130])  # device order, exact in double
    np.testing.assert_array_equal(rec[:, -1], data[:, -1])
    a = lock_in(rec, SFREQ, 12.5, 0.0, chunk_samples=97)  # many small chunks
    b = lock_in(data, SFREQ, 12.5, 0.0, chunk_samples=97)
    np.testing.assert_array_equal(a.amplitude, b.amplitude)


def test_missing_channels_and_bad_files_are_named(sim, tmp_path):
    data = sim.recording(0)
    keep = [c.name for c in sim.device.channels][2:]
    mne.io.RawArray(data[2:], mne.create_info(keep, SFREQ, "mag"), verbose="error").save(tmp_path / "s_raw.fif", verbose="error")
    with pytest.raises(MissingChannelsError, match="PMAG001, PMAG002") as info:
        open_fif_recording(tmp_path / "s_raw.fif", sim.device)
    assert info.value.missing == ["PMAG001", "PMAG002"]
    with pytest.raises(SessionError, match="sampled at 1000.0 Hz; the session's sfreq is 500.0"):
        open_fif_recording(tmp_path / "s_raw.fif", sim.device.model_copy(update={"channels": sim.device.channels[2:]}), sfreq=500.0)
    (tmp_path / "z_raw.fif").write_bytes(gzip.compress((tmp_path / "s_raw.fif").read_bytes()))
    with pytest.raises(SessionError, match="gzip-compressed"):
        open_fif_recording(tmp_path / "z_raw.fif", sim.device)
    (tmp_path / "n_raw.fif").write_bytes(b"\x93NUMPY" + bytes(100))
    with pytest.raises(SessionError, match="not a FIF file"):
        open_fif_recording(tmp_path / "n_raw.fif", sim.device)


def test_a_session_directory_of_fif_files_calibrates_like_npy(sim, tmp_path):
    from megcal_core.calibrate import calibrate

    npy = write_simulated(tmp_path / "npy", sim)
    fif = write_simulated(tmp_path / "fif", sim)
    for k in range(4):
        (fif / f"coil_{k}.npy").unlink()
        _raw(sim, sim.recording(k)).save(fif / f"coil_{k}.fif", fmt="double", verbose="error")
    a, b = load_session_dir(npy), load_session_dir(fif)
    assert b.recording_paths[0].suffix == ".fif"
    ra = calibrate(a.device, a.calibrator, a.session, a.recordings())
    rb = calibrate(b.device, b.calibrator, b.session, b.recordings())
    # float64 FIF holds the same samples: the same geometry, to the last bits of the solver
    pa = np.array([c.position for c in ra.document.channels])
    pb = np.array([c.position for c in rb.document.channels])
    np.testing.assert_allclose(pb, pa, rtol=0, atol=1e-12)
    np.save(fif / "coil_0.npy", sim.recording(0))
    with pytest.raises(SessionError, match="both coil_<k>.npy and coil_<k>.fif"):
        load_session_dir(fif)


def test_one_session_file_is_split_by_its_trigger(sim, tmp_path):
    blocks = [np.zeros((13, 25))]
    for k in range(4):
        data = sim.recording(k)
        blocks += [np.vstack([data, np.full((1, data.shape[1]), k + 1.0)]), np.zeros((13, 10 + k))]
    _raw(sim, np.hstack(blocks), ("STI101", "stim")).save(tmp_path / "all_raw.fif", fmt="double", verbose="error")
    recs = split_fif_session(tmp_path / "all_raw.fif", sim.device, 4, "STI101", chunk_samples=333)
    for k, rec in enumerate(recs):
        np.testing.assert_array_equal(np.asarray(rec), sim.recording(k))  # t = 0 at each run's first sample
    with pytest.raises(SessionError, match="never holds the value"):
        split_fif_session(tmp_path / "all_raw.fif", sim.device, 5, "STI101")


def test_apply_to_raw_divides_by_the_gain_and_keeps_float64(sim):
    data = sim.recording(0)
    raw = _raw(sim, np.vstack([data, np.zeros((1, data.shape[1]))]), ("STI101", "stim"))
    geometry = {
        "channels": [
            {"name": n, "position": list(p + 1e-9), "normal": list(r[:, 2]), "ex": None, "ey": None, "gain": float(g)}
            for n, p, r, g in zip(sim.truth.sensors.names, sim.truth.sensors.positions, sim.truth.sensors.rotations, sim.truth.sensors.gains)
        ]
    }
    report = apply_to_raw(raw, geometry)
    assert len(report.matched) == 12 and report.missing_in_geometry == []
    np.testing.assert_allclose(raw.get_data()[:12], data / sim.truth.sensors.gains[:, None], rtol=1e-15)
    np.testing.assert_array_equal(raw.get_data()[12], 0.0)  # the stim channel untouched
    loc = raw.info["chs"][0]["loc"]
    assert loc.dtype == np.float64 and loc[0] == sim.truth.sensors.positions[0, 0] + 1e-9
    ez, ex, ey = loc[9:12], loc[3:6], loc[6:9]
    np.testing.assert_allclose([ex @ ez, ey @ ez, ex @ ey], 0.0, atol=1e-12)  # a frame about the new normal
