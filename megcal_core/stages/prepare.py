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
IMBALANCE_TERMS = (3, 1, 0)  # MaxFilter's 3-term and 1-term models, or none
# The accuracy the model attains, relative to a channel's RMS amplitude over the coils.
# The solver stops at sensor steps of 1e-10 m (``solve_lm``'s xtol), which change a
# reading 5 cm from a coil by ~1e-8 of itself; MNE's and megcal's sums of the same
# integration points agree to ~1e-15. Below a tenth of a sigma at 1e-7, the solver's
# end point then explains noise-free data, while the lock-in of real recordings
# (signal-to-noise at most ~1e5) keeps sigma within 1e-4 of its own.
MODEL_ACCURACY = 1e-7


@dataclass(frozen=True)
class Options:
    """The keyword arguments of a calibration, checked."""

    method: str
    loss: str
    accuracy: str
    limits: QualityLimits
    session_id: str
    imbalance_terms: int = 3


@dataclass(frozen=True)
class Prepared:
    """Checked data and what every later stage needs from the inputs.

    ``sigma`` is ``inf`` on channels flagged by the data checks, so that they
    carry no weight anywhere; ``channel_flags`` holds their reasons. On the
    other channels it is the lock-in's standard error combined with the
    model's attainable accuracy (:data:`MODEL_ACCURACY`), so that noise-free
    data are judged against what the model can reach, not against zero.
    ``reference`` marks the device's reference channels: they take part in
    the fit but not in what describes the helmet (:attr:`helmet_mask`).
    ``phase_known`` says per coil whether its drive phase was given; an
    estimated one leaves the coil's sign to resolve.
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
    reference: np.ndarray
    phase_known: np.ndarray
    lockins: tuple
    options: Options
    started: float
    blocks: tuple = ()  # the coils each recording drove, in drive order; () when unknown

    @property
    def helmet_mask(self) -> np.ndarray:
        """Usable channels of the helmet proper: its sphere, its frame and the calibrator's room inside it."""
        return self.channel_mask & ~self.reference


def check_options(device, calibrator, *, method, loss, accuracy, limits, session_id, imbalance_terms=3) -> Options:
    """Validate the arguments of :func:`megcal_core.calibrate.calibrate` up front."""
    _validate_type(device, Device, "device", "a megcal_core.contract.Device")
    _validate_type(calibrator, Calibrator, "calibrator", "a megcal_core.contract.Calibrator")
    _check_option("method", method, METHODS)
    _check_option("loss", loss, LOSSES)
    _check_option("accuracy", accuracy, tuple(ACCURACIES))
    limits = QualityLimits() if limits is None else _validate_type(limits, QualityLimits, "limits", "a QualityLimits")
    _validate_type(session_id, str, "session_id", "a string")
    _check_option("imbalance_terms", imbalance_terms, IMBALANCE_TERMS)
    return Options(method, loss, accuracy, limits, session_id, imbalance_terms)


def prepare(
    device: Device, calibrator: Calibrator, amplitudes, sigma, *, channel_flags, phase_known, lockins, options: Options, blocks=(),
) -> Prepared:
    """Check the amplitudes against the device and calibrator and mask the flagged channels; ``blocks``
    are the coils each recording drove, in drive order (a session's design), when known."""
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
    floor = MODEL_ACCURACY * np.sqrt(np.mean(np.where(mask[:, None], M, 0.0) ** 2, axis=1, keepdims=True))
    S = np.where(mask[:, None], np.hypot(S, floor), np.inf)
    reference = np.array([c.is_reference for c in device.channels])
    if (mask & ~reference).sum() < 10:
        raise SessionError(f"only {int((mask & ~reference).sum())} usable helmet channels (not references); at least 10 are needed")
    if lockins and len(lockins) != n_coils:
        raise ValueError(f"lockins must hold one LockIn per coil ({n_coils}); got {len(lockins)}")
    known = np.broadcast_to(np.asarray(phase_known, bool), (n_coils,)).copy()  # one bool for all coils, or one per coil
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
        reference=reference,
        phase_known=known,
        lockins=tuple(lockins or ()),
        options=options,
        started=started,
        blocks=tuple(tuple(int(k) for k in b) for b in blocks),
    )
