"""FIF through the API: recordings per coil and per session, devices from FIF,
the fine-calibration file, and the pipeline client with its cache."""

from __future__ import annotations

import gzip
import os

import mne
import numpy as np
import pytest
from history_docs import cooldown, helmet, store
from http_helpers import DURATION, N_SENSORS, assert_problem, calibrate, coil_paths, device_of, register, upload, upload_all

from megcal_core.contract import Device, Session
from megcal_core.fif import canonical_device
from megcal_core.io import write_json
from megcal_core.simulate import simulate_session, write_simulated
from service.db import Database
from service.pipeline_client import Client, apply_to_info

SFREQ = 1000.0


def _info(device: Device, *extra: tuple[str, str]) -> mne.Info:
    names = [c.name for c in device.channels] + [n for n, _ in extra]
    types = ["mag"] * len(device.channels) + [t for _, t in extra]
    return mne.create_info(names, SFREQ, types)


def _save(path, data, info, fmt):
    mne.io.RawArray(data, info, verbose="error").save(path, fmt=fmt, overwrite=True, verbose="error")
    return path


def _per_coil_fifs(directory, tmp_path, fmt="single"):
    """Each coil_<k>.npy as a FIF raw file with a stim and an EEG channel the device lacks, in another order."""
    device = Device.model_validate_json((directory / "device.json").read_bytes())
    order = np.arange(len(device.channels))[::-1]
    names = [device.channels[i].name for i in order] + ["STI101", "EEG001"]
    info = mne.create_info(names, SFREQ, ["mag"] * len(order) + ["stim", "eeg"])
    paths = []
    for k, p in enumerate(coil_paths(directory)):
        data = np.load(p)[order]
        rows = np.vstack([data, np.full((1, data.shape[1]), k + 1.0), np.zeros((1, data.shape[1]))])
        paths.append(_save(tmp_path / f"coil_{k}_raw.fif", rows, info, fmt))
    return paths


def _channels(client, device_id, version):
    r = client.get(f"/v1/devices/{device_id}/calibrations/{version}")
    assert r.status_code == 200, r.text
    doc = r.json()
    return (
        np.array([c["position"] for c in doc["channels"]]),
        np.array([c["normal"] for c in doc["channels"]]),
        np.array([c["gain"] for c in doc["channels"]]),
        np.array([c["position_sd"] for c in doc["channels"]]),
    )


@pytest.fixture(scope="module")
def npy_and_fif(session_dir_module, tech_module, tmp_path_factory):
    """One device calibrated three times from the same samples: .npy, per-coil FIF (float32), one session FIF (float64)."""
    directory = session_dir_module()
    device_id = device_of(directory)
    tech = tech_module
    versions = {}
    # 1. the .npy path
    sid = register(tech, directory, activate=False)
    upload_all(tech, sid, directory)
    versions["npy"] = _version(calibrate(tech, sid))
    # 2. per coil, FIF in single precision (MNE's default)
    tmp = tmp_path_factory.mktemp("fif-per-coil")
    sid = register(tech, directory, activate=False)
    for k, path in enumerate(_per_coil_fifs(directory, tmp)):
        r = upload(tech, sid, k, path.read_bytes())
        assert r.status_code == 201, r.text
        assert r.json()["format"] == "fif" and r.json()["source_bytes"] == path.stat().st_size
    versions["fif_single"] = _version(calibrate(tech, sid))
    # 3. one continuous file, float64, gaps of idle trigger between coils
    device = Device.model_validate_json((directory / "device.json").read_bytes())
    blocks = []
    for k, p in enumerate(coil_paths(directory)):
        data = np.load(p)
        gap = np.zeros((data.shape[0] + 1, 37))
        blocks += [gap, np.vstack([data, np.full((1, data.shape[1]), k + 1.0)])]
    whole = _save(tmp / "session_raw.fif", np.hstack(blocks), _info(device, ("STI101", "stim")), "double")
    sid = register(tech, directory, activate=True)
    r = tech.post(f"/v1/sessions/{sid}/recordings", params={"trigger": "STI101"}, content=whole.read_bytes())
    assert r.status_code == 201, r.text
    assert len(r.json()["recordings"]) == len(coil_paths(directory))
    versions["fif_double"] = _version(calibrate(tech, sid))
    return directory, device_id, versions


def _version(job):
    assert job["status"] == "succeeded", job
    return job["calibration"]["version"]


@pytest.fixture(scope="module")
def session_dir_module(tmp_path_factory):
    """A simulated session directory of a device of its own, the size of the rest of the suite."""

    def make():
        device_id = f"fif-helmet-{os.getpid()}"
        sim = simulate_session(N_SENSORS, seed=1, duration=DURATION)
        path = write_simulated(tmp_path_factory.mktemp(device_id), sim)
        write_json(path / "device.json", Device.model_validate(sim.device.model_dump() | {"id": device_id}))
        write_json(path / "session.json", Session.model_validate(sim.session.model_dump() | {"device": device_id}))
        return path

    return make


@pytest.fixture(scope="module")
def tech_module(server, tokens):
    with server.client(tokens["technician"]) as client:
        yield client


def test_fif_recordings_give_the_npy_geometry(npy_and_fif, tech):
    _, device_id, versions = npy_and_fif
    pos, nrm, gain, sd = _channels(tech, device_id, versions["npy"])
    # float64 FIF holds exactly the .npy samples: the same geometry to rounding
    pos2, nrm2, gain2, _ = _channels(tech, device_id, versions["fif_double"])
    assert np.abs(pos2 - pos).max() < 1e-12 and np.abs(nrm2 - nrm).max() < 1e-12 and np.abs(gain2 - gain).max() < 1e-12
    # float32 FIF rounds each sample by <= 6e-8 of itself; against 1.1e-13 T of noise per
    # sample on ~1e-11 T signals that is ~1e-5 sigma, so the geometry moves by far less
    # than 1% of its own standard deviation
    pos1, nrm1, gain1, _ = _channels(tech, device_id, versions["fif_single"])
    shift = np.linalg.norm(pos1 - pos, axis=1)
    assert np.max(shift / sd) < 0.01, np.max(shift / sd)
    assert np.abs(gain1 - gain).max() < 1e-4


def test_missing_channels_are_listed_in_a_422(session_dir, tech, tmp_path):
    directory = session_dir()
    device = Device.model_validate_json((directory / "device.json").read_bytes())
    sid = register(tech, directory)
    data = np.load(coil_paths(directory)[0])
    keep = [c.name for c in device.channels if c.name not in ("PMAG003", "PMAG017")]
    idx = [i for i, c in enumerate(device.channels) if c.name in keep]
    path = _save(tmp_path / "short_raw.fif", data[idx], mne.create_info(keep, SFREQ, "mag"), "single")
    body = assert_problem(upload(tech, sid, 0, path.read_bytes()), 422, "PMAG003", "PMAG017", "lacks 2")
    assert body["missing"] == ["PMAG003", "PMAG017"]
    # the sampling frequency must be the session's
    wrong = _save(tmp_path / "fast_raw.fif", data, mne.create_info([c.name for c in device.channels], 2000.0, "mag"), "single")
    assert_problem(upload(tech, sid, 0, wrong.read_bytes()), 422, "2000.0 Hz", "session's sfreq is 1000.0")
    # gzip bodies are refused before anything decompresses them
    assert_problem(upload(tech, sid, 0, gzip.compress(path.read_bytes())), 415, "gzip")
    # and nothing was kept
    assert tech.get(f"/v1/sessions/{sid}").json()["recordings"] == {}


def test_a_session_file_without_a_coil_is_refused(session_dir, tech, tmp_path):
    directory = session_dir()
    device = Device.model_validate_json((directory / "device.json").read_bytes())
    sid = register(tech, directory)
    data = np.load(coil_paths(directory)[0])
    rows = np.vstack([data, np.ones((1, data.shape[1]))])  # only coil 0 is ever driven
    path = _save(tmp_path / "one_raw.fif", rows, _info(device, ("STI101", "stim")), "single")
    r = tech.post(f"/v1/sessions/{sid}/recordings", params={"trigger": "STI101"}, content=path.read_bytes())
    assert_problem(r, 422, "never holds the value(s) 2, 3", "coil(s) 1, 2")
    r = tech.post(f"/v1/sessions/{sid}/recordings", params={"trigger": "STI999"}, content=path.read_bytes())
    assert_problem(r, 422, "no trigger channel 'STI999'", "STI101")


def test_a_device_from_fif(server, tech, tmp_path):
    info = mne.channels.read_meg_canonical_info("neuromag", verbose="error")
    path = tmp_path / "empty_raw.fif"
    _save(path, np.zeros((len(info["chs"]), 10)), info, "single")
    device_id = f"vv-fif-{os.getpid()}"
    r = tech.post("/v1/devices", params={"id": device_id}, content=path.read_bytes(),
                  headers={"Content-Type": "application/octet-stream"})
    assert r.status_code == 201, r.text
    got = Device.model_validate(r.json())
    # FIF keeps loc in float32: the canonical float64 layout comes back within its rounding
    # (~7e-9 m at 0.1 m; frames re-orthonormalised from float32, so within ~1e-7)
    expected = canonical_device("neuromag", device_id)
    assert [c.name for c in got.channels] == [c.name for c in expected.channels]
    assert [c.coil_type for c in got.channels] == [c.coil_type for c in expected.channels]
    for field, atol in (("position", 2e-8), ("ex", 2e-7), ("ey", 2e-7), ("ez", 2e-7)):
        a = np.array([getattr(c, field) for c in got.channels])
        b = np.array([getattr(c, field) for c in expected.channels])
        np.testing.assert_allclose(a, b, rtol=0, atol=atol, err_msg=field)
    assert_problem(tech.post("/v1/devices", content=path.read_bytes()), 400, "?id=")
    # the command line builds the same device offline
    out = server.megcal("device", "import", str(path), "--id", device_id)
    assert Device.model_validate_json(out.stdout).channels == got.channels
    canon = server.megcal("device", "import", "--canonical", "ctf275", "--id", "ctf-1")
    # both sides through JSON: validation re-normalises unit vectors, to the last bit
    assert Device.model_validate_json(canon.stdout) == Device.model_validate_json(
        canonical_device("ctf275", "ctf-1").model_dump_json()
    )


def test_pipeline_client_fetches_caches_revalidates_and_applies(npy_and_fif, server, tokens, tmp_path):
    directory, device_id, versions = npy_and_fif
    with Client(server.url, tokens["pipeline"], cache_dir=tmp_path / "cache") as client:
        first = client.active_geometry(device_id)
        assert client.last_status == 200 and first["version"] == versions["fif_double"]
        assert (tmp_path / "cache" / f"{device_id}.active.json").is_file()
        second = client.active_geometry(device_id)
        assert client.last_status == 304 and second == first
        dat = client.fine_calibration(device_id, first["version"], tmp_path / "sss_cal.dat")
    cal = mne.preprocessing.read_fine_calibration(dat)
    assert len(cal["ch_names"]) == len(first["channels"])
    gains = np.array([c["gain"] for c in first["channels"]])
    # MNE reads back 1/gain, to the file's six decimals
    np.testing.assert_allclose(np.concatenate(cal["imb_cals"]), 1 / gains, atol=1e-6)

    device = Device.model_validate_json((directory / "device.json").read_bytes())
    info = _info(device, ("STI101", "stim"), ("MEG9999", "mag"))
    report = apply_to_info(info, first)
    assert len(report.matched) == len(device.channels)
    assert report.missing_in_geometry == ["MEG9999"] and report.missing_in_info == []
    loc = np.array([info["chs"][i]["loc"] for i in range(len(device.channels))])
    # float64 kept: positions exact, normals to the last bit of their re-normalisation
    # (float32 would be off by ~3e-8)
    np.testing.assert_array_equal(loc[:, :3], [c["position"] for c in first["channels"]])
    np.testing.assert_allclose(loc[:, 9:12], [c["normal"] for c in first["channels"]], rtol=0, atol=1e-15)
    frames = loc[:, 3:12].reshape(-1, 3, 3)
    np.testing.assert_allclose(frames @ frames.transpose(0, 2, 1), np.broadcast_to(np.eye(3), frames.shape), atol=1e-12)


def test_fine_calibration_route_is_a_pipeline_read(npy_and_fif, pipeline):
    _, device_id, versions = npy_and_fif
    r = pipeline.get(f"/v1/devices/{device_id}/calibrations/{versions['npy']}/fine-calibration.dat")
    assert r.status_code == 200 and r.headers["etag"].endswith('.dat"')
    lines = r.text.splitlines()
    assert len(lines) == 40 and all(len(line.split()) == 14 for line in lines)
    # no channel flagged in this session: the header is there, and empty
    assert r.headers["megcal-bads"] == ""
    applied = pipeline.get(
        f"/v1/devices/{device_id}/calibrations/{versions['npy']}/fine-calibration.dat", params={"gains_applied": "true"}
    )
    assert applied.status_code == 200 and applied.headers["etag"].endswith('.gains-applied.dat"')
    # for data apply_to_raw corrected: every magnetometer coefficient 1, the geometry unchanged
    assert [line.split()[:13] for line in applied.text.splitlines()] == [line.split()[:13] for line in lines]
    assert {line.split()[13] for line in applied.text.splitlines()} == {"1.000000"}
    assert_problem(pipeline.get(f"/v1/devices/{device_id}/calibrations/999/fine-calibration.dat"), 404, "no calibration version 999")


def test_a_flagged_channel_is_named_by_the_header_and_reaches_info_bads(server, tokens, tech, pipeline, tmp_path):
    """A version with one flagged channel, stored through the real service: the .dat route's ``Megcal-Bads``
    names exactly it, and the pipeline client's ``apply_to_info`` puts it in ``info["bads"]`` (opt-out kept)."""
    device = helmet(f"fif-flagged-{os.getpid()}", n_channels=12)
    flagged = device.channels[5].name
    document = cooldown(device, 1, seed=3, flagged={5: "flat: no signal above the noise"})
    database = Database(server.database_url)
    try:
        (version,) = store(tech, database, device, [document])
    finally:
        database.dispose()
    r = pipeline.get(f"/v1/devices/{device.id}/calibrations/{version}/fine-calibration.dat")
    assert r.status_code == 200, r.text
    assert r.headers["megcal-bads"] == flagged
    # the file itself still has a line for it (at nominal): only the header tells it apart
    assert len(r.text.splitlines()) == len(device.channels)
    with Client(server.url, tokens["pipeline"], cache_dir=tmp_path / "cache") as client:
        geometry = client.geometry(device.id, version)
    assert geometry["bads"] == [flagged]
    info = _info(device)
    info["bads"] = [device.channels[0].name]  # a bad the lab already had stays
    report = apply_to_info(info, geometry)
    assert report.bads == [flagged] and info["bads"] == [device.channels[0].name, flagged]
    kept = _info(device)
    assert apply_to_info(kept, geometry, bads=False).bads == [] and kept["bads"] == []
