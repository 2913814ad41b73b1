"""Cooldowns of a helmet built straight from the file contract, for the history tests.

No solver runs: each cooldown is the nominal geometry plus the changes a test
asks for, plus Gaussian noise of exactly the sds the document states (so
that ``z`` behaves as it would for an honest fit). Lengths in metres,
angles in radians.
"""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import numpy as np

from megcal_core.contract import Channel, Device, GeometryDocument
from megcal_core.simulate import helmet_positions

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

    A channel in ``flagged`` kept its nominal geometry and has no sds, as the engine leaves a flagged channel.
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
        frame="helmet", channels=channels, coils=[],
        calibrator_pose=dict(rotation=((1, 0, 0), (0, 1, 0), (0, 0, 1)), translation=(0, 0, 0)),
        fit=dict(residual_rms=5e-15, chi2_per_dof=1.0, seconds=1.0, iterations=10),
    ))
