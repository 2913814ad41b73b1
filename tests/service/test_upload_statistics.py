"""Test room for the lock-in's statistics summed at upload (issue 18) and a FIF file's line frequency
through the service (issue 11): the real server, its worker and the blob store on disk."""

from __future__ import annotations

import dataclasses
import json

import mne
import numpy as np
from http_helpers import calibrate, coil_paths, device_of, register, upload, upload_all

from megcal_core.contract import Device, Session
from megcal_core.simulate import Faults
from megcal_core.lockin import (
    STATISTICS_VERSION,
    RecordingStatistics,
    recording_drives,
    recording_statistics,
    session_line_frequencies,
)


def _landed_statistics(server, before: set) -> list:
    """The statistics files that landed since ``before``, in the order of their blobs' recordings."""
    return sorted(set((server.data_dir / "blobs").glob("*.stats.npz")) - before, key=lambda p: p.stat().st_mtime_ns)


def _statistics_files(server) -> set:
    return set((server.data_dir / "blobs").glob("*.stats.npz"))


def _document(client, job: dict, directory) -> dict:
    assert job["status"] == "succeeded", job
    r = client.get(f"/v1/devices/{device_of(directory)}/calibrations/{job['calibration']['version']}")
    assert r.status_code == 200, r.text
    return r.json()


def _geometry(doc: dict) -> dict:
    return {k: np.array([c[k] for c in doc["channels"]]) for k in ("position", "normal", "gain")}


def _session_with(tech, server, directory) -> tuple[str, list]:
    """A session of ``directory`` registered and uploaded; its statistics files, by coil."""
    before = _statistics_files(server)
    sid = register(tech, directory, activate=False)
    upload_all(tech, sid, directory)
    return sid, _landed_statistics(server, before)


def _spoil(path, k: int, directory, other: Session) -> None:
    """Odd coils: the statistics of another version; even coils: of another design (drive frequency)."""
    if k % 2:
        arrays = dict(np.load(path, allow_pickle=False))
        arrays["meta"] = np.array(str(arrays["meta"]).replace(f'"version": {STATISTICS_VERSION}', '"version": 0'))
        np.savez(path, **arrays)
    else:
        data = np.load(coil_paths(directory)[k])
        recording_statistics(data, other.sfreq, recording_drives(other, k)).save(path)


def _scale_channel_0(path, factor: float) -> None:
    """The statistics of the same recording with channel 0 scaled: they are linear in the samples."""
    stats = RecordingStatistics.load(path)
    st = stats._stats
    XtY, Z, plain, ZF, lo, hi = (getattr(st, k).copy() for k in ("XtY", "Z", "plain", "ZF", "lo", "hi"))
    XtY[:, 0] *= factor  # (n_columns, n_channels); the segment sums and spectra are channel-major
    for a in (Z, plain, ZF, lo, hi):
        a[0] *= factor
    scaled = dataclasses.replace(st, XtY=XtY, Z=Z, plain=plain, lo=lo, hi=hi, ZF=ZF)
    dataclasses.replace(stats, _stats=scaled).save(path)


def test_an_upload_stores_statistics_and_calibrating_from_them_gives_the_blobs_document(session_dir, tech, server):
    directory = session_dir()
    session = Session.model_validate_json((directory / "session.json").read_bytes())
    n_coils = len(coil_paths(directory))

    sid, files = _session_with(tech, server, directory)
    assert len(files) == n_coils  # one beside each recording's blob
    for k, path in enumerate(files):
        stats = RecordingStatistics.load(path)
        assert stats.matches(session.sfreq, recording_drives(session, k), session_line_frequencies(session))
        assert stats.shape == np.load(coil_paths(directory)[k], mmap_mode="r").shape
    from_stats = _geometry(_document(tech, calibrate(tech, sid), directory))

    # statistics of another version, or for another design, are ignored: the blobs are demodulated
    sid, files = _session_with(tech, server, directory)
    other = session.model_copy(update={"drive_frequency": session.drive_frequency + 1.0})
    for k, path in enumerate(files):
        _spoil(path, k, directory, other)
    from_blobs = _geometry(_document(tech, calibrate(tech, sid), directory))
    # the statistics are the sums the worker's own pass makes, to float32 rounding of the
    # products (another order of summation): the geometry agrees far below its sd (~1e-4 m)
    for key, atol in (("position", 1e-9), ("normal", 1e-7), ("gain", 1e-7)):
        np.testing.assert_allclose(from_stats[key], from_blobs[key], rtol=0, atol=atol, err_msg=key)

    # and the worker does solve from matching statistics: channel 0 scaled by 1.05 in them
    # alone gets 5% more gain, which a worker reading the blobs would not find
    sid, files = _session_with(tech, server, directory)
    for path in files:
        _scale_channel_0(path, 1.05)
    ratio = _geometry(_document(tech, calibrate(tech, sid), directory))["gain"] / from_stats["gain"]
    # the other channels' gains move with the refitted coils by far less than 5%
    assert abs(ratio[0] / np.median(ratio[1:]) - 1.05) < 2e-3, ratio[:4]


def test_a_stored_recording_opens_as_its_statistics_only_when_they_are_usable(tmp_path):
    from megcal_core.simulate import simulate_session
    from service.storage import open_stored_recording, statistics_path

    sim = simulate_session(12, n_coils=3, seed=1, duration=1.0)
    blob = tmp_path / "blob_0.npy"
    np.save(blob, sim.recording(0, np.float32), allow_pickle=False)
    assert isinstance(open_stored_recording(blob, n_channels=12, name="coil 0"), np.memmap)  # none beside it
    drives = recording_drives(sim.session, 0)
    recording_statistics(np.load(blob), sim.session.sfreq, drives).save(statistics_path(blob))
    opened = open_stored_recording(blob, n_channels=12, name="coil 0")
    assert isinstance(opened, RecordingStatistics) and isinstance(opened.samples, np.memmap)
    _spoil(statistics_path(blob), 1, None, sim.session)  # another version: the samples
    assert isinstance(open_stored_recording(blob, n_channels=12, name="coil 0"), np.memmap)
    statistics_path(blob).write_bytes(b"PK\x03\x04 not an npz")  # damaged: the samples
    assert isinstance(open_stored_recording(blob, n_channels=12, name="coil 0"), np.memmap)


def test_a_fif_files_line_frequency_reaches_the_document(session_dir, tech, server, tmp_path):
    directory = session_dir()
    device = Device.model_validate_json((directory / "device.json").read_bytes())
    session = Session.model_validate_json((directory / "session.json").read_bytes())
    assert session.line_frequency is None
    info = mne.create_info([c.name for c in device.channels], session.sfreq, "mag")
    info["line_freq"] = 60.0
    before = _statistics_files(server)
    sid = register(tech, directory, activate=False)
    for k, path in enumerate(coil_paths(directory)):
        fif = tmp_path / f"coil_{k}_raw.fif"
        mne.io.RawArray(np.load(path), info, verbose="error").save(fif, fmt="double", verbose="error")
        r = upload(tech, sid, k, fif.read_bytes())
        assert r.status_code == 201, r.text
    files = _landed_statistics(server, before)
    assert len(files) == len(coil_paths(directory))
    assert {RecordingStatistics.load(p).line_frequency for p in files} == {60.0}
    doc = _document(tech, calibrate(tech, sid), directory)
    assert (doc["lockin"]["line_frequency"], doc["lockin"]["line_frequency_source"]) == (60.0, "fif")


def _fif_bytes(samples: np.ndarray, device: Device, sfreq: float, path) -> bytes:
    info = mne.create_info([c.name for c in device.channels], sfreq, "mag")
    mne.io.RawArray(samples, info, verbose="error").save(path, fmt="double", verbose="error")
    return path.read_bytes()


def test_an_upload_completes_the_statistics_of_a_line_it_finds_and_calibrate_needs_no_samples(
    session_dir, tech, server, tmp_path
):
    # rail traction at 16.7 Hz beside the 12.5 Hz drive; 3 s, the shortest in which the search
    # places it within 0.05 Hz on this 40-channel helmet (at 2 s it finds 16.8 Hz)
    directory = session_dir(faults=Faults(lines=((16.7, 1e-11),)), duration=3.0)
    device = Device.model_validate_json((directory / "device.json").read_bytes())
    session = Session.model_validate_json((directory / "session.json").read_bytes())
    sid = register(tech, directory, activate=False)
    blobs_before = set((server.data_dir / "blobs").glob("blob_*.npy"))
    stats_before = _statistics_files(server)
    for k, path in enumerate(coil_paths(directory)):
        # coil 0 as FIF: the conversion's statistics are completed as the .npy upload's are
        data = _fif_bytes(np.load(path), device, session.sfreq, tmp_path / "coil_0_raw.fif") if k == 0 else path.read_bytes()
        r = upload(tech, sid, k, data)
        assert r.status_code == 201, r.text
    files = _landed_statistics(server, stats_before)
    assert len(files) == len(coil_paths(directory))
    for path in files:
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(str(f["meta"]))
        assert meta["pending_lines"] == [], path.name  # nothing left for calibrate to pass over the samples for
        assert any(abs(line - 16.7) < 0.05 for line in meta["design_lines"]), meta["design_lines"]

    # the samples zeroed under the stored statistics: a lock-in reading them would find no
    # drive at all, so a succeeded job that removed the line was solved from the statistics alone
    for blob in set((server.data_dir / "blobs").glob("blob_*.npy")) - blobs_before:
        samples = np.load(blob, mmap_mode="r+")
        samples[:] = 0
        samples.flush()
        del samples
    doc = _document(tech, calibrate(tech, sid), directory)
    narrowband = [line["frequency"] for line in doc["lockin"]["lines_removed"] if line["kind"] == "narrowband"]
    assert any(abs(f - 16.7) < 0.05 for f in narrowband), doc["lockin"]["lines_removed"]
