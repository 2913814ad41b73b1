"""calibrate(): from a session's recordings (coil by coil or in blocks) to a calibrated geometry document.

Room of the house: the engine's one entry point. It runs the lock-in
(:mod:`.lockin`) and then the stages of :mod:`.stages`, each a pure function
handing a frozen dataclass to the next, reported through
``progress(stage, fraction)``:

1. ``lock-in``: each recording is demodulated at all of its block's drive
   frequencies at once (:func:`~.lockin.lock_in_session`); channels that are flat,
   jump or are far noisier than their neighbours are flagged and left out;
2. ``init``: :func:`~.stages.prepare.prepare` checks the data and
   :func:`~.stages.initialise.initialise` fits each coil's dipole, poses the
   calibrator, leaves out dead coils and resolves the sign of an estimated
   drive phase;
3. ``solve``: :func:`~.stages.fit.fit` runs ``method="lm"`` (default, the
   joint weighted least squares of :mod:`.solvers.lm`) or ``"simplex"`` (the
   seed paper's algorithm, :mod:`.solvers.simplex`); both return one
   :class:`~.solvers.fit.Fit`;
4. ``gates``: :func:`~.stages.helmet_frame.to_helmet_frame` fixes the gauges
   and the output frame, :func:`~.stages.judge.judge` the gates, and
   :func:`~.stages.document.document` writes the contract's document.

Every argument is checked before the lock-in starts.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from ._validate import _validate_type
from .contract import Calibrator, Device, GeometryDocument, Session
from .errors import SessionError
from .lockin import lock_in_session
from .model import Geometry
from .quality import QualityLimits, channel_flags
from .solvers.fit import Fit
from .stages.document import FRAME, document
from .stages.fit import fit
from .stages.helmet_frame import to_helmet_frame
from .stages.initialise import initialise
from .stages.judge import judge
from .stages.prepare import check_options, prepare

__all__ = ["FRAME", "CalibrationResult", "calibrate", "calibrate_amplitudes"]

Progress = Callable[[str, float], None]


@dataclass(frozen=True)
class CalibrationResult:
    """Everything :func:`calibrate` found.

    Attributes
    ----------
    document : GeometryDocument
        The contract output.
    geometry : Geometry
        The calibrated geometry in the output frame; flagged channels keep
        their nominal values.
    fitted : Geometry
        The solver's geometry in its own gauge (calibrator pose held fixed).
    amplitudes, sigma : ndarray, shape (n_channels, n_coils)
        Lock-in amplitudes and their standard errors (T), signs resolved.
    channel_mask, coil_mask : ndarray of bool
        What took part in the fit.
    lockins : list of LockIn
        Empty when the calibration started from amplitudes.
    fit : Fit
        The solver's outcome, the same type for every method.
    """

    document: GeometryDocument
    geometry: Geometry
    fitted: Geometry
    amplitudes: np.ndarray
    sigma: np.ndarray
    channel_mask: np.ndarray
    coil_mask: np.ndarray
    lockins: list
    fit: Fit


def _ignore(stage: str, fraction: float) -> None:
    pass


def calibrate(
    device: Device,
    calibrator: Calibrator,
    session: Session,
    recordings: Sequence,
    *,
    method: str = "lm",
    session_id: str = "",
    loss: str = "huber",
    accuracy: str = "accurate",
    imbalance_terms: int = 3,
    limits: QualityLimits | None = None,
    progress: Progress | None = None,
) -> CalibrationResult:
    """Calibrate a device from one session's recordings, coil by coil or in blocks.

    Parameters
    ----------
    device, calibrator, session : contract models
    recordings : sequence of array-like, shape (n_channels, n_times)
        One per block of ``session.design`` (coil by coil: one per
        calibrator coil), in tesla, float32 or float64 (memory maps are read
        in chunks).
    method : {"lm", "simplex"}
    session_id : str
        Recorded in the document.
    loss : {"huber", "linear", "cauchy"}
        Robust loss of the ``lm`` fit on whitened residuals.
    accuracy : {"accurate", "normal", "point"}
        Which of MNE's integration points model channels with a ``coil_type``.
    imbalance_terms : {3, 1, 0}
        Imbalance terms of each planar gradiometer to fit where the data
        determine them: MaxFilter's 3-term model (the field along the
        gradiometer's ``ex``, ``ey``, ``ez``), its 1-term model (``ex``) or
        none. See ``docs/fine-calibration.md``.
    limits : QualityLimits | None
        Flag and gate thresholds.
    progress : callable(stage, fraction) | None

    Returns
    -------
    result : CalibrationResult
    """
    options = check_options(
        device, calibrator, method=method, loss=loss, accuracy=accuracy, limits=limits, session_id=session_id,
        imbalance_terms=imbalance_terms,
    )
    _validate_type(session, Session, "session", "a megcal_core.contract.Session")
    if progress is not None and not callable(progress):
        raise TypeError(f"progress must be a callable(stage, fraction) or None; got {type(progress).__name__}")
    report = progress or _ignore
    n_coils = len(calibrator.coils)
    try:
        design = session.design(n_coils)
    except ValueError as exc:
        raise SessionError(str(exc)) from None
    if len(recordings) != len(design):
        unit = "blocks" if session.multiplexed else "coils"
        raise SessionError(f"{len(recordings)} recordings for a session of {len(design)} {unit}; expected one recording per block")
    report("lock-in", 0.0)
    measured = lock_in_session(
        session, recordings, n_channels=len(device.channels), channel_names=[c.name for c in device.channels],
        progress=lambda f: report("lock-in", f),
    )
    flags = channel_flags(measured.lockins, [c.position for c in device.channels], [c.resolved_kind for c in device.channels], options.limits)
    prepared = prepare(
        device, calibrator, measured.amplitudes, measured.sigma, channel_flags=flags,
        phase_known=_phase_known(design, n_coils), lockins=measured.lockins, options=options,
        blocks=[b.coils for b in design],
    )
    result = _stages(prepared, report)
    document = result.document.model_copy(update={"lockin": measured.summary})
    return replace(result, document=document)


def _phase_known(design, n_coils: int) -> np.ndarray:
    """Per coil, whether its block gave its drive phase."""
    known = np.zeros(n_coils, bool)
    for block in design:
        known[block.coils] = block.phases is not None
    return known


def calibrate_amplitudes(
    device: Device,
    calibrator: Calibrator,
    amplitudes,
    sigma,
    *,
    phase_known: bool = True,
    channel_flags: list[list[str]] | None = None,
    method: str = "lm",
    session_id: str = "",
    loss: str = "huber",
    accuracy: str = "accurate",
    imbalance_terms: int = 3,
    limits: QualityLimits | None = None,
    progress: Progress | None = None,
    lockins: list | None = None,
) -> CalibrationResult:
    """Calibrate from lock-in amplitudes: the stages after the lock-in.

    Parameters
    ----------
    device, calibrator : contract models
    amplitudes, sigma : ndarray, shape (n_channels, n_coils)
        Lock-in amplitudes and their standard errors (T).
    phase_known : bool or array-like of bool, shape (n_coils,)
        False (for a coil, or for all) when the amplitudes come from an
        estimated drive phase, whose sign is then resolved per coil.
    channel_flags : list of list of str | None
        Flags found in the recordings; flagged channels are left out.
    method, session_id, loss, accuracy, imbalance_terms, limits, progress
        As in :func:`calibrate`.
    lockins : list of LockIn | None
        Kept in the result.

    Returns
    -------
    result : CalibrationResult
    """
    options = check_options(
        device, calibrator, method=method, loss=loss, accuracy=accuracy, limits=limits, session_id=session_id,
        imbalance_terms=imbalance_terms,
    )
    prepared = prepare(
        device, calibrator, amplitudes, sigma, channel_flags=channel_flags, phase_known=phase_known,
        lockins=lockins, options=options,
    )
    return _stages(prepared, progress or _ignore)


def _stages(prepared, report: Progress) -> CalibrationResult:
    """initialise -> fit -> to_helmet_frame -> judge -> document."""
    report("init", 0.0)
    initialised = initialise(prepared)
    report("init", 1.0)
    report("solve", 0.0)
    fitted = fit(prepared, initialised)
    report("solve", 1.0)
    report("gates", 0.0)
    framed = to_helmet_frame(prepared, fitted)
    judgement = judge(prepared, initialised, fitted, framed)
    report("gates", 1.0)
    return CalibrationResult(
        document=document(prepared, initialised, fitted, framed, judgement),
        geometry=framed.geometry,
        fitted=framed.fitted,
        amplitudes=initialised.amplitudes,
        sigma=prepared.sigma,
        channel_mask=prepared.channel_mask,
        coil_mask=fitted.coil_mask,
        lockins=list(initialised.lockins),
        fit=fitted,
    )
