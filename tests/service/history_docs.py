"""Cooldowns of a helmet built straight from the file contract, for the history tests.

No solver runs: each cooldown is the nominal geometry plus the changes a test
asks for, plus Gaussian noise of exactly the sds the document states (so
that ``z`` behaves as it would for an honest fit). Lengths in metres,
angles in radians.

:func:`store` keeps them through the real service: the device, calibrator
and sessions are registered over its HTTP API, and each document is stored
by the jobs room's own ``succeed`` transition, as a worker would, on a job
held as running under a claim (so that no worker of the server can take it).
"""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import numpy as np

from megcal_core.contract import Channel, Device, GeometryDocument
from megcal_core.simulate import calibrator_positions, helmet_positions
from service.ids import new_id
from service.jobs import queue
from service.jobs.models import JobRow, JobStatus
from service.notifications.service import Notifier
from service.settings import Settings

# The sd of one version's position (RMS length, m): a difference of two versions
# then has sd 30 um, so that 0.3 mm is 10 sd, as the acceptance puts it.
POSITION_SD = 30e-6 / np.sqrt(2)
NORMAL_SD = 1e-3  # rad, RMS angle
GAIN_SD = 2e-4
START = datetime(2026, 1, 5, 9, 0, tzinfo=UTC)


def helmet(device_id: str, n_channels: int = 306) -> Device:
    positions = helmet_positions(n_channels)
    normals = positions / np.linalg.norm(positions, axis=1, keepdims=True)
    return Device(id=device_id, name=f"{n_channels}-channel helmet", channels=[
        Channel(name=f"MEG{i + 1:04d}", position=tuple(p), normal=tuple(n)) for i, (p, n) in enumerate(zip(positions, normals))
    ])


def _tilted(normals: np.ndarray, rng: np.random.Generator, sd: float) -> np.ndarray:
    """Each normal turned by a random small angle whose RMS is ``sd`` (rad): two tangent components of sd/sqrt(2)."""
    helper = np.where(np.abs(normals[:, [2]]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    e1 = np.cross(normals, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(normals, e1)
    a = rng.normal(0, sd / np.sqrt(2), (len(normals), 2))
    out = normals + a[:, [0]] * e1 + a[:, [1]] * e2
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def cooldown(device: Device, index: int, seed: int, *, offsets: dict[int, np.ndarray] | None = None,
             flagged: dict[int, str] | None = None) -> GeometryDocument:
    """Cooldown ``index``: nominal + ``offsets`` (channel -> (3,) m) + noise of the stated sds.

    A channel in ``flagged`` kept its nominal geometry and has no sds, and is listed in ``bads``, as the engine
    leaves a flagged channel.
    """
    rng = np.random.default_rng(seed)
    n = len(device.channels)
    nominal = np.array([c.position for c in device.channels])
    normals = np.array([c.resolved_normal for c in device.channels])
    positions = nominal + rng.normal(0, POSITION_SD / np.sqrt(3), (n, 3))
    for i, offset in (offsets or {}).items():
        positions[i] += offset
    tilted = _tilted(normals, rng, NORMAL_SD)
    gains = 1 + rng.normal(0, GAIN_SD, n)
    flagged = flagged or {}
    channels = []
    for i, c in enumerate(device.channels):
        if i in flagged:
            channels.append(dict(name=c.name, position=c.position, normal=c.resolved_normal, gain=1.0,
                                 position_sd=None, normal_sd=None, gain_sd=None, flags=[flagged[i]]))
        else:
            channels.append(dict(name=c.name, position=tuple(positions[i]), normal=tuple(tilted[i]), gain=float(gains[i]),
                                 position_sd=POSITION_SD, normal_sd=NORMAL_SD, gain_sd=GAIN_SD,
                                 fitted=["position", "normal", "gain"]))
    return GeometryDocument.model_validate(dict(
        device=device.id, session=f"cooldown-{index}", method="lm", created_at=START + timedelta(days=30 * index),
        frame="helmet", channels=channels, coils=[], bads=[device.channels[i].name for i in sorted(flagged)],
        calibrator_pose=dict(rotation=((1, 0, 0), (0, 1, 0), (0, 0, 1)), translation=(0, 0, 0)),
        fit=dict(residual_rms=5e-15, chi2_per_dof=1.0, seconds=1.0, iterations=10),
    ))


CALIBRATOR = {
    "id": "history-calibrator",
    "coils": [{"position": tuple(p), "normal": (0.0, 0.0, 1.0), "moment": 1e-7} for p in calibrator_positions(n_coils=8)],
}


def store(client, database, device: Device, documents: list[GeometryDocument]) -> list[int]:
    """Register ``device`` and store ``documents`` as its versions, in order; returns their version numbers.

    ``client`` is an httpx-like client with a technician's key; ``database`` a
    :class:`service.db.Database` on the server's database. Every document
    passes its (absent) gates and its session asks for activation, so each
    version becomes the active one in turn.
    """
    for path, body in (("/v1/calibrators", CALIBRATOR), ("/v1/devices", device.model_dump(mode="json"))):
        r = client.post(path, json=body)
        assert r.status_code in (200, 201), r.text
    silent = Notifier(Settings(notify_urls=""))  # stored as a worker would, announced to no one
    out = []
    for document in documents:
        r = client.post(f"/v1/devices/{device.id}/sessions",
                        json={"calibrator": CALIBRATOR["id"], "sfreq": 1000.0, "drive_frequency": 12.5, "label": document.session})
        assert r.status_code == 201, r.text
        session_id = r.json()["id"]
        job = JobRow(id=new_id("job"), session_id=session_id, created_by="history-tests", status=JobStatus.running.value,
                     attempts=1, worker="history-tests", lease_expires_at=datetime.now(UTC) + timedelta(hours=1))
        with database.write() as db:
            db.add(job)
            db.commit()
            claim = queue.Claim(job.id, session_id, device.id, 1, "history-tests")
            assert queue.succeed(db, claim, document.model_copy(update={"session": session_id}), notifier=silent)
        out.append(client.get(f"/v1/devices/{device.id}/calibrations", params={"limit": 1}).json()["items"][0]["version"])
    return out


# The acceptance scenario: which sensors jump, which drifts, which is flagged, by how much.
JUMPED = (10, 150, 290)
DRIFTING = 77
FLAGGED = 200
JUMP = 3e-4  # m
DRIFT = 1e-4  # m per cooldown
COLD = 3e-3  # m: the scale of every sensor's cold offset from nominal


def _directions(n: int, seed: int) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def five_cooldowns(device):
    """The five documents of the acceptance scenario (cooldowns 1..5, fixed seeds 101..105)."""
    cold = {i: COLD * v for i, v in enumerate(_directions(len(device.channels), 7))}
    jump_dirs, drift_dir = _directions(3, 8), _directions(1, 9)[0]
    documents = []
    for k in range(1, 6):
        offsets = dict(cold)
        if k >= 3:
            for i, d in zip(JUMPED, jump_dirs):
                offsets[i] = offsets[i] + JUMP * d
        if k >= 4:
            offsets[DRIFTING] = offsets[DRIFTING] + DRIFT * (k - 3) * drift_dir
        documents.append(cooldown(device, k, seed=100 + k, offsets=offsets,
                                  flagged={FLAGGED: "flat: no signal above the noise"} if k == 3 else None))
    return documents
