"""Stage 1, prepare: check every argument before any work, and shape the data for the stages after.

Room of the house: the engine's doorway (with :mod:`megcal_core._validate`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .._validate import _check_option, _validate_type
from ..contract import Calibrator, Device
from ..errors import SessionError
from ..model import CalibratorModel
from ..quality import QualityLimits
from ..sensors import ACCURACIES, SensorArray
from ..solvers.lm import LOSSES

METHODS = ("lm", "simplex")


@dataclass(frozen=True)
class Options:
    """The keyword arguments of a calibration, checked."""

    method: str
    loss: str
    accuracy: str
    limits: QualityLimits
    session_id: str


@dataclass(frozen=True)
class Prepared:
    """Checked data and what every later stage needs from the inputs.

    ``sigma`` is ``inf`` on channels flagged by the data checks, so that they
    carry no weight anywhere; ``channel_flags`` holds their reasons.
    """

    device: Device
    calibrator: Calibrator
    model: CalibratorModel
    nominal: SensorArray
    scan: SensorArray
    amplitudes: np.ndarray
    sigma: np.ndarray
    channel_mask: np.ndarray
    channel_flags: tuple
    phase_known: bool
    lockins: tuple
    options: Options
    started: float


def check_options(device, calibrator, *, method, loss, accuracy, limits, session_id) -> Options:
    """Validate the arguments of :func:`megcal_core.calibrate.calibrate` up front."""
    _validate_type(device, Device, "device", "a megcal_core.contract.Device")
    _validate_type(calibrator, Calibrator, "calibrator", "a megcal_core.contract.Calibrator")
    _check_option("method", method, METHODS)
    _check_option("loss", loss, LOSSES)
    _check_option("accuracy", accuracy, tuple(ACCURACIES))
    limits = QualityLimits() if limits is None else _validate_type(limits, QualityLimits, "limits", "a QualityLimits")
    _validate_type(session_id, str, "session_id", "a string")
    return Options(method, loss, accuracy, limits, session_id)


def prepare(
    device: Device, calibrator: Calibrator, amplitudes, sigma, *, channel_flags, phase_known: bool, lockins, options: Options
) -> Prepared:
    """Check the amplitudes against the device and calibrator and mask the flagged channels."""
    started = time.perf_counter()
    M = np.array(amplitudes, float)
    S = np.asarray(sigma, float)
    n_ch, n_coils = len(device.channels), len(calibrator.coils)
    if M.shape != (n_ch, n_coils) or S.shape != M.shape:
        raise ValueError(f"amplitudes and sigma must be ({n_ch}, {n_coils}); got {M.shape} and {S.shape}")
    flags = tuple(tuple(f) for f in channel_flags) if channel_flags is not None else ((),) * n_ch
    if len(flags) != n_ch:
        raise ValueError(f"channel_flags must hold one list per channel ({n_ch}); got {len(flags)}")
    mask = np.array([not f for f in flags])
    S = np.where(mask[:, None], S, np.inf)  # a flagged channel carries no weight anywhere
    if not (np.all(np.isfinite(M[mask])) and np.all(np.isfinite(S[mask]) & (S[mask] > 0))):
        raise SessionError("amplitudes must be finite and their standard errors finite and positive on usable channels")
    if mask.sum() < 10:
        raise SessionError(f"only {int(mask.sum())} usable channels; at least 10 are needed")
    nominal = SensorArray.from_device(device, options.accuracy)
    return Prepared(
        device=device,
        calibrator=calibrator,
        model=CalibratorModel.from_contract(calibrator),
        nominal=nominal,
        scan=nominal.with_accuracy("point"),
        amplitudes=M,
        sigma=S,
        channel_mask=mask,
        channel_flags=flags,
        phase_known=bool(phase_known),
        lockins=tuple(lockins or ()),
        options=options,
        started=started,
    )
