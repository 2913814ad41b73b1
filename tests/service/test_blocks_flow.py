"""A multiplexed session end to end (issue 12): `megcal upload` of block_<b>.npy files, the real
server and worker, to an active version whose report says how the session was driven.

It runs on the suite's server: a SQLite file, or PostgreSQL in make test's second pass.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from http_helpers import N_SENSORS

from megcal_core.contract import Block, Device, Session
from megcal_core.io import write_json
from megcal_core.simulate import simulate_session, write_simulated

pytestmark = pytest.mark.database  # run again on PostgreSQL by make test (see the Makefile)

DURATION = 1.0  # s per block, as the coil-by-coil service tests record 1 s per coil
# 6 Hz apart (a 1 s recording resolves 3 Hz) and clear of the 50 and 60 Hz harmonics.
FREQUENCIES = [17.0, 23.0, 29.0, 35.0, 41.0, 67.0, 73.0, 79.0]
N_COILS, N_BLOCKS = 31, 4


@pytest.fixture(scope="module")
def block_dir(tmp_path_factory):
    """Four blocks of 7-8 coils each, phases unknown (estimated from the data), 40 sensors."""
    groups = np.array_split(np.arange(N_COILS), N_BLOCKS)
    blocks = [Block(coils=g.tolist(), frequencies=FREQUENCIES[: len(g)], duration=DURATION) for g in groups]
    sim = simulate_session(N_SENSORS, seed=3, duration=DURATION, blocks=blocks, phase_known=False)
    device_id = f"blocks-flow-{os.getpid()}"
    path = write_simulated(tmp_path_factory.mktemp(device_id), sim)
    write_json(path / "device.json", Device.model_validate(sim.device.model_dump() | {"id": device_id}))
    write_json(path / "session.json", Session.model_validate(sim.session.model_dump() | {"device": device_id}))
    return path


def test_a_block_session_uploaded_with_megcal_upload_becomes_the_active_version(server, tokens, pipeline, block_dir):
    assert sorted(p.name for p in block_dir.glob("*.npy")) == [f"block_{b}.npy" for b in range(N_BLOCKS)]
    device = json.loads((block_dir / "device.json").read_text())["id"]
    run = server.megcal("upload", str(block_dir), "--server", server.url, "--token", tokens["technician"], "--calibrate", "--wait")
    assert run.stdout.strip().splitlines()[-1] == f"device {device} version 1: active", run.stdout + run.stderr
    assert f"block 1/{N_BLOCKS} uploaded" in run.stderr and f"block {N_BLOCKS}/{N_BLOCKS} uploaded" in run.stderr

    # The session: every block received, each with its own length.
    session_id = run.stdout.split()[1].rstrip(":")
    blocks = pipeline.get(f"/v1/sessions/{session_id}").json()["blocks"]
    assert [(b["state"], b["n_times"], len(b["coils"])) for b in blocks] == [("received", 1000, 8)] * 3 + [("received", 1000, 7)]

    # The version: the lock-in read the four blocks as designed, and the geometry is the truth's.
    document = pipeline.get(f"/v1/devices/{device}/calibrations/1").json()
    assert [b["coils"] for b in document["lockin"]["blocks"]] == [b["coils"] for b in blocks]
    assert all(b["phases_estimated"] for b in document["lockin"]["blocks"])
    true = json.loads((block_dir / "truth.json").read_text())
    truth = {c["name"]: np.array(c["position"]) for c in true["channels"]}
    # The data fix the sensors relative to the calibrator: compare after the motion that takes
    # the fitted calibrator pose onto the true one (megcal_core.metrics.calibrator_alignment).
    (R_f, t_f), (R_t, t_t) = (
        (np.array(p["rotation"]), np.array(p["translation"])) for p in (document["calibrator_pose"], true["calibrator_pose"])
    )
    fitted = [c for c in document["channels"] if c["position_sd"] is not None]
    aligned = {c["name"]: R_t @ R_f.T @ (np.array(c["position"]) - t_f) + t_t for c in fitted}
    error = np.sqrt(np.mean([np.sum((aligned[c["name"]] - truth[c["name"]]) ** 2) for c in fitted]))
    sd = np.sqrt(np.mean([c["position_sd"] ** 2 for c in fitted]))
    # RMS error over 40 sensors against the RMS of their stated sd: 2x leaves room for the
    # sampling spread of an RMS of 40 and the small bias of a nonlinear fit; blocks sent to the
    # wrong index would drive the wrong coils' model and miss by millimetres, hundreds of sd.
    assert len(fitted) >= N_SENSORS - 2 and error < 2 * sd, (error, sd)

    report = pipeline.get(f"/v1/devices/{device}/calibrations/1/report").json()
    assert report["driven"].startswith(f"in {N_BLOCKS} block(s) of coils driven at once, {N_COILS} coils")
    assert "block 3 drives coil(s) 24, 25, 26, 27, 28, 29, 30 at 17, 23, 29, 35, 41, 67, 73 Hz" in report["driven"]
