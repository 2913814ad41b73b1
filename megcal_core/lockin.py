"""Streamed quadrature lock-in of one coil's recording (the paper's eq. 2, generalised).

Every channel is regressed on the drive reference in quadrature,
``sin(2 pi f t + phi0)`` and ``cos(2 pi f t + phi0)``, together with a DC
offset, a linear drift and the mains frequency with its harmonics. Only the
normal equations are accumulated, chunk by chunk, so a recording is never in
memory whole and need not hold a whole number of drive cycles. When the drive
phase is unknown, one common phase is estimated from all channels; the
amplitude of each channel is its component along that phase.

The residual gives each channel's white-noise level, hence the standard error
of its amplitude, which weights the fit and sets the reported uncertainties.
A second pass over the residual measures what a single noise figure cannot
show: the largest sample-to-sample step (flux jumps) and a robust noise level.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg

from .contract import LockInSummary, Session
from .errors import SessionError

CHUNK_SAMPLES = 16384
STEP_BLOCK = 200  # samples per block of the robust noise estimate
MIN_CYCLES = 2
# Noise is never reported below this fraction of a channel's range: exact (simulated) data
# would otherwise get zero noise, infinite weights and jump ratios of pure rounding.
NOISE_FLOOR = 1e-9


@dataclass(frozen=True)
class LockIn:
    """Lock-in result of one coil's recording.

    Attributes
    ----------
    amplitude : ndarray, shape (n_channels,)
        Component along ``sin(2 pi f t + phase)`` (T).
    sigma : ndarray, shape (n_channels,)
        Standard error of ``amplitude`` (T).
    noise : ndarray, shape (n_channels,)
        White-noise level per sample from the residual (T).
    robust_noise : ndarray, shape (n_channels,)
        Noise per sample from the median over blocks of the RMS residual step
        (T), blind to rare jumps.
    max_step : ndarray, shape (n_channels,)
        Largest absolute step between consecutive residual samples (T).
    peak_to_peak : ndarray, shape (n_channels,)
        Range of the raw samples (T); zero for a flat channel.
    phase : float
        The drive phase used (rad), given or estimated.
    phase_estimated : bool
    n_times : int
    """

    amplitude: np.ndarray
    sigma: np.ndarray
    noise: np.ndarray
    robust_noise: np.ndarray
    max_step: np.ndarray
    peak_to_peak: np.ndarray
    phase: float
    phase_estimated: bool
    n_times: int

    def flipped(self) -> LockIn:
        """The same result referred to the drive phase plus pi."""
        return replace(
            self, amplitude=-self.amplitude, phase=float(np.mod(self.phase + np.pi, 2 * np.pi))
        )


def _mains_frequencies(sfreq, frequency, duration, mains, n_harmonics):
    if mains is None:
        return []
    resolution = 2.0 / duration
    freqs = [h * mains for h in range(1, n_harmonics + 1)]
    return [f for f in freqs if f < sfreq / 2 - resolution and abs(f - frequency) > resolution]


def _design(start, stop, n_times, sfreq, frequency, phase0, mains_freqs):
    t = np.arange(start, stop) / sfreq
    half = (n_times - 1) / 2
    arg = 2 * np.pi * frequency * t + phase0
    cols = [np.sin(arg), np.cos(arg), np.ones_like(t), (np.arange(start, stop) - half) / max(half, 1)]
    for f in mains_freqs:
        cols += [np.sin(2 * np.pi * f * t), np.cos(2 * np.pi * f * t)]
    return np.stack(cols, axis=1)


def lock_in(
    data,
    sfreq: float,
    frequency: float,
    phase: float | None = None,
    *,
    mains: float | None = 50.0,
    n_harmonics: int = 3,
    chunk_samples: int = CHUNK_SAMPLES,
) -> LockIn:
    """Demodulate one coil's recording.

    Parameters
    ----------
    data : array-like, shape (n_channels, n_times)
        Samples in tesla, float32 or float64; a memory map is read in chunks.
    sfreq : float
        Sampling frequency (Hz).
    frequency : float
        Drive frequency (Hz), below ``sfreq / 2``.
    phase : float | None
        Drive phase (rad) of the reference ``sin(2 pi f t + phase)``; estimated
        when None, up to a sign that :func:`megcal_core.initial` resolves.
    mains : float | None
        Mains frequency (Hz) whose harmonics are projected out; None for none.
    n_harmonics : int
        How many mains harmonics (1 = the fundamental only).
    chunk_samples : int
        Samples per chunk.

    Returns
    -------
    result : LockIn
    """
    if data.ndim != 2:
        raise ValueError(f"a recording must be (n_channels, n_times); got shape {data.shape}")
    if not 0 < frequency < sfreq / 2:
        raise ValueError(f"drive frequency {frequency} Hz must lie in (0, {sfreq / 2}) Hz")
    n_ch, n_times = data.shape
    mains_freqs = _mains_frequencies(sfreq, frequency, n_times / sfreq, mains, n_harmonics)
    phase0 = 0.0 if phase is None else float(phase)
    n_reg = 4 + 2 * len(mains_freqs)
    cycles = n_times / sfreq * frequency
    if cycles < MIN_CYCLES:
        raise ValueError(
            f"a recording of {n_times} samples at {sfreq} Hz holds {cycles:.3g} cycles of the {frequency} Hz drive; "
            f"at least {MIN_CYCLES} are needed to tell the drive from offset and drift"
        )
    if n_times < 2 * n_reg:
        raise ValueError(f"a recording of {n_times} samples is too short; need at least {2 * n_reg}")

    def chunks():
        for start in range(0, n_times, chunk_samples):
            stop = min(start + chunk_samples, n_times)
            y = np.array(data[:, start:stop], dtype=np.float64)  # a writable copy of one chunk
            if not np.all(np.isfinite(y)):
                bad = np.flatnonzero(~np.all(np.isfinite(y), axis=1))
                raise ValueError(f"non-finite samples in channel(s) {bad[:10].tolist()} near sample {start}")
            yield start, stop, y, _design(start, stop, n_times, sfreq, frequency, phase0, mains_freqs)

    # first pass: normal equations, with each channel shifted by its first sample so that
    # nanotesla offsets do not cancel catastrophically against femtotesla signals
    shift = np.asarray(data[:, 0], dtype=np.float64)
    XtX = np.zeros((n_reg, n_reg))
    XtY = np.zeros((n_reg, n_ch))
    YtY = np.zeros(n_ch)
    lo = np.full(n_ch, np.inf)
    hi = np.full(n_ch, -np.inf)
    for _, _, y, X in chunks():
        y -= shift[:, None]
        XtX += X.T @ X
        XtY += (y @ X).T
        YtY += np.einsum("ct,ct->c", y, y)
        lo = np.minimum(lo, y.min(axis=1))
        hi = np.maximum(hi, y.max(axis=1))
    cho = scipy.linalg.cho_factor(XtX)
    beta = scipy.linalg.cho_solve(cho, XtY)
    rss = np.maximum(YtY - np.einsum("rc,rc->c", beta, XtY), 0.0)
    noise = np.sqrt(rss / (n_times - n_reg))

    # second pass: residual steps, for jumps and a robust noise level
    max_step = np.zeros(n_ch)
    block_rms = []
    previous = None
    for _, _, y, X in chunks():
        resid = y - shift[:, None] - beta.T @ X.T
        steps = np.diff(resid if previous is None else np.concatenate([previous, resid], axis=1), axis=1)
        previous = resid[:, -1:]
        if steps.shape[1]:
            max_step = np.maximum(max_step, np.abs(steps).max(axis=1))
            n_blocks = steps.shape[1] // STEP_BLOCK
            if n_blocks:
                blocks = steps[:, : n_blocks * STEP_BLOCK].reshape(n_ch, n_blocks, STEP_BLOCK)
                block_rms.append(np.sqrt(np.mean(blocks**2, axis=2)))
    # the median over blocks ignores the few blocks a jump or a spike falls in; a step of
    # white noise has sd sqrt(2) sigma
    robust_noise = (np.median(np.concatenate(block_rms, axis=1), axis=1) if block_rms else noise * np.sqrt(2)) / np.sqrt(2)
    floor = NOISE_FLOOR * (hi - lo)
    noise, robust_noise = np.maximum(noise, floor), np.maximum(robust_noise, floor)

    C = scipy.linalg.cho_solve(cho, np.eye(n_reg))[:2, :2]  # covariance of (sin, cos) per unit noise^2
    ab = beta[:2].T  # (n_ch, 2)
    if phase is None:
        Cinv = np.linalg.inv(C)
        w = 1.0 / np.maximum(noise, max(noise.max() * 1e-6, 1e-300)) ** 2
        Z = ab @ Cinv
        A = (Z * w[:, None]).T @ Z
        _, vecs = scipy.linalg.eigh(A, Cinv)
        u = vecs[:, -1] / np.linalg.norm(vecs[:, -1])
        delta = float(np.arctan2(u[1], u[0]))
    else:
        delta = 0.0
    u = np.array([np.cos(delta), np.sin(delta)])
    Cinv = np.linalg.inv(C)
    info = u @ Cinv @ u
    amplitude = (ab @ Cinv @ u) / info
    return LockIn(
        amplitude=amplitude,
        sigma=noise / np.sqrt(info),
        noise=noise,
        robust_noise=robust_noise,
        max_step=max_step,
        peak_to_peak=hi - lo,
        phase=float(np.mod(phase0 + delta, 2 * np.pi)),
        phase_estimated=phase is None,
        n_times=n_times,
    )


@dataclass(frozen=True)
class SessionLockIn:
    """Lock-in of every recording of one session.

    Attributes
    ----------
    lockins : list of LockIn
        One per recording, in coil order.
    amplitudes, sigma : ndarray, shape (n_channels, n_coils)
        Amplitudes and their standard errors (T).
    summary : LockInSummary
        What was measured about the lab, for the document.
    """

    lockins: list[LockIn]
    amplitudes: np.ndarray
    sigma: np.ndarray
    summary: LockInSummary


def lock_in_session(
    session: Session,
    recordings: Sequence,
    *,
    n_channels: int,
    progress: Callable[[float], None] | None = None,
) -> SessionLockIn:
    """Demodulate every recording of a session.

    Parameters
    ----------
    session : Session
        Sampling and drive design; ``line_frequency`` when given.
    recordings : sequence of array-like, shape (n_channels, n_times)
        One per coil, in tesla.
    n_channels : int
        Channels of the device, checked against every recording.
    progress : callable(fraction) | None
        Called after each recording.

    Returns
    -------
    result : SessionLockIn
    """
    line_frequency = session.line_frequency if session.line_frequency is not None else 50.0
    summary = LockInSummary(line_frequency=line_frequency, line_frequency_source="given")
    lockins = []
    for k, data in enumerate(recordings):
        if data.ndim != 2 or data.shape[0] != n_channels:
            raise SessionError(f"coil {k}: recording of shape {data.shape}; expected ({n_channels}, n_times)")
        try:
            lockins.append(lock_in(data, session.sfreq, session.drive_frequency, session.drive_phase, mains=line_frequency))
        except ValueError as exc:
            raise SessionError(f"coil {k}: {exc}") from None
        if progress is not None:
            progress((k + 1) / len(recordings))
    amplitudes = np.stack([li.amplitude for li in lockins], axis=1)
    sigma = np.stack([li.sigma for li in lockins], axis=1)
    return SessionLockIn(lockins, amplitudes, sigma, summary)
