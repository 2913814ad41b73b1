"""`megcal simulate` and `megcal calibrate`, run as the commands a user types."""

import json
import subprocess
import sys

import numpy as np

from megcal_core.io import read_geometry

MEGCAL = [sys.executable, "-m", "service.cli"]


def _run(*args, cwd):
    return subprocess.run([*MEGCAL, *args], cwd=cwd, capture_output=True, text=True, timeout=300)


def test_simulate_then_calibrate_recovers_the_truth(tmp_path):
    sim = _run("simulate", str(tmp_path / "s"), "--sensors", "60", "--duration", "2", "--seed", "1", "--unknown-phase", cwd=tmp_path)
    assert sim.returncode == 0, sim.stderr
    assert sorted(p.name for p in (tmp_path / "s").iterdir())[:3] == ["calibrator.json", "coil_0.npy", "coil_1.npy"]
    cal = _run("calibrate", str(tmp_path / "s"), "--out", str(tmp_path / "g.json"), cwd=tmp_path)
    assert cal.returncode == 0, cal.stderr
    doc = read_geometry(tmp_path / "g.json")
    truth = json.loads((tmp_path / "s" / "truth.json").read_text())
    fitted = np.array([c.position for c in doc.channels])
    true = np.array([c["position"] for c in truth["channels"]])
    # the output frame is the nominal helmet's, not the calibrator's, so compare shapes after a
    # best rigid fit; 2 s of realistic noise leaves errors of ~10 um, and 0.1 mm is far above that
    centred = lambda p: p - p.mean(axis=0)  # noqa: E731
    U, _, Vt = np.linalg.svd(centred(fitted).T @ centred(true))
    R = (U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt).T
    assert np.max(np.linalg.norm(centred(fitted) @ R.T - centred(true), axis=1)) < 1e-4
    assert doc.passed


def test_a_malformed_directory_gives_a_message_not_a_traceback(tmp_path):
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "device.json").write_text("{}")
    out = _run("calibrate", str(tmp_path / "s"), "--out", str(tmp_path / "g.json"), cwd=tmp_path)
    assert out.returncode == 1
    assert "device.json is not a valid device" in out.stderr
    assert "Traceback" not in out.stderr
    assert not (tmp_path / "g.json").exists()


def test_simulate_writes_float32_says_how_much_and_takes_a_device(tmp_path):
    out = _run("simulate", str(tmp_path / "s"), "--device", "canonical:neuromag", "--duration", "0.2", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    # 31 coils x 306 channels x 200 samples x 4 bytes = 7.6 MB, announced before writing
    assert "31 coils x 306 channels x 200 samples of float32, 8 MB" in out.stdout
    rec = np.load(tmp_path / "s" / "coil_0.npy", allow_pickle=False)
    assert rec.dtype == np.float32 and rec.shape == (306, 200)
    device = json.loads((tmp_path / "s" / "device.json").read_text())
    assert device["channels"][0]["name"] == "MEG 0113" and device["channels"][0]["coil_type"] == 3012
    wide = _run("simulate", str(tmp_path / "d"), "--sensors", "10", "--duration", "0.2", "--float64", cwd=tmp_path)
    assert wide.returncode == 0 and np.load(tmp_path / "d" / "coil_0.npy", allow_pickle=False).dtype == np.float64
    bad = _run("simulate", str(tmp_path / "b"), "--device", "canonical:elekta", cwd=tmp_path)
    assert bad.returncode == 1 and "system must be one of neuromag" in bad.stderr and "Traceback" not in bad.stderr


def test_help_is_fast_enough_to_not_import_the_service():
    # `megcal --help` must not import the service, mne or matplotlib (issue 16's 0.3 s budget);
    # checking the modules loaded is a test that load on a shared machine cannot make flaky.
    code = "import sys, service.cli as c; c.build_parser(); print(sorted(m for m in ('fastapi', 'mne', 'matplotlib', 'sqlalchemy', 'scipy') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "[]", out.stderr
