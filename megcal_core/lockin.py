"""Lock-in room: one linear regression per recording, with the lab's lines found in the data.

Every channel is regressed, in one streamed pass, on a design of column
*families*: each family is ``tau**j * sin(2 pi f t + phi)`` and
``tau**j * cos(2 pi f t + phi)`` for ``j = 0 .. degree``, with ``tau`` the
time from the middle of the recording over half its length. The drive
frequencies (a list, so that one recording may drive several coils) carry
degree 3, which absorbs a drive clock offset to third order; DC and drift are
the family at 0 Hz, degree 1; the 50 Hz and the 60 Hz mains with their
harmonics, and any given line frequency, are families of degree 0.

Every family is closed under a shift in time, so one precomputed design chunk
serves the whole recording: a chunk's columns are the base chunk times a small
mixing matrix, and the data meet only GEMMs in their own dtype (float32 stays
float32; no float64 copy of the data). Beside the normal equations the same
pass sums each short segment of L samples against ``exp(-2 pi i f_c t)``, at
the middle drive frequency ``f_c``, and plainly: one series for every drive of
a block, each drive's spectrum the same series shifted by ``f - f_c``. The
segment rate keeps the images of DC and of the drives' mirrors outside a
+-10 Hz band about each drive, in which the residual's spectrum, on the fixed
grid of 1/T, gives

- the noise AT the drive frequency, hence every standard error (coloured
  noise: a 1/f part below the drive does not enter), pooled over a session's
  recordings since it belongs to the channel;
- stationary narrowband lines near the drive (rail traction at 16.7 Hz,
  vibration, other HPI coils); a recording that shows one is accumulated once
  more with the line in its design, the one second pass (a line's frequency
  is not known before the data are), and the exact fit confirms it;
- from the plain segment means, the step statistics that flag flux jumps.

All of these statistics are linear in the data (the range aside, a running
min and max), so they can be summed as a recording streams in, and nothing
after the pass needs the samples. The drive clock offset, one relative offset
for every drive of one generator, is fitted jointly over a session's
recordings from their normal equations alone. The 50 and 60 Hz families are
in every design, so a lab on either supply, or with an instrument on the
other, needs no setting; those that stand out are reported.
"""

from __future__ import annotations

import ctypes
import functools
import importlib.machinery
import itertools
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from math import comb
from pathlib import Path

import numpy as np
import scipy  # its fft, linalg and optimize load on first use: at the top they cost 0.4 s of every start-up
from threadpoolctl import threadpool_limits

from .contract import Block, DrivenBlock, LockInSummary, RemovedLine, Session, check_clear_of_mains, check_resolved
from .errors import SessionError
from .io import recording_label

CHI2_1_MEDIAN = 0.454936423119572  # scipy.stats.chi2.median(1), spelled out: scipy.stats costs 0.3 s of every start-up
CHUNK_SAMPLES = 8192
STEP_BLOCK = 200  # samples per block of the robust noise estimate
MIN_CYCLES = 2
# Noise is never reported below this fraction of a channel's range: exact (simulated) data
# would otherwise get zero noise, infinite weights and jump ratios of pure rounding.
NOISE_FLOOR = 1e-9
DRIVE_DEGREE = 3  # the drift's phase turn x to its least-squares cubic: residual ~ 9 j_4(x) ~ x^4 / 105
MAX_CLOCK_OFFSET = 3e-4  # relative; drivers are specified to 1e-4
OFFSET_EVIDENCE = 25.0  # chi2 (1 dof): an offset at the search's bound explains this much more than none only beyond it
LINE_FREQUENCIES = (50.0, 60.0)
N_HARMONICS = 5
SEGMENT_BAND = 10.0  # Hz: the segment sums see +-10 Hz about each drive, clear of aliases
NOISE_BAND = 2.0  # Hz: half-width of the band about a drive in which its noise is measured
EXCLUDE_BINS = 3  # bins of 1/T about the drive and each line left out of the noise
DETECT_Z = 12.0  # a line stands this many sd of the noise-only statistic above its mean
MAX_LINES = 4  # narrowband lines sought about the drives of one recording
# Hz about each drive of a block where lines are sought: a line leaks into a drive's amplitude by
# ~1 / (pi df T) of itself, and 10 pT of rail traction at 16.7 Hz, 25 Hz below a block's lowest
# drive, biased its magnetometers by 8 sd (position RMS 1.75x the bound) when the search reached
# 8 Hz. One drive's search stays at 8 Hz: wider, it cost a 31-recording session 10-15% (issue 11's
# 300 M samples/s), and its series' fold (45 Hz for a 12.5 Hz drive) brings most lines up to 32 Hz
# within 8 Hz of the drive or of its mirror; those at 21-24 Hz and below 4.5 Hz stay unseen
LINE_SEARCH_BAND = 30.0
MIN_LINE_CYCLES = 10  # a line is sought where the record holds at least this many of its cycles
COMPILED_BLOCK_ROWS = 12  # the most rows _lockin_pass.c sums at once (its DEFINE_BLOCK(12, ...)): its scratch
# the most base columns megcal_pass_f32 takes (4 vectors); a block's hundreds are BLAS's GEMM, faster
# there, beside megcal_segments_f32's range and segment sums
COMPILED_MAX_COLUMNS = 64


def _one_blas_thread(func):
    """Run ``func`` with BLAS on one thread: its products are small or tall and thin, and
    threads cost more than they give (measured on 2 busy cores: 25 s against 1.7 s a session)."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with threadpool_limits(limits=1, user_api="blas"):
            return func(*args, **kwargs)

    return wrapper


@dataclass(frozen=True)
class _Family:
    frequency: float
    phase: float
    degree: int

    @property
    def n_columns(self) -> int:
        return (self.degree + 1) * (1 if self.frequency == 0 else 2)


@dataclass(frozen=True)
class LockIn:
    """Lock-in result of one coil's recording.

    Attributes
    ----------
    amplitude : ndarray, shape (n_channels,)
        Component along ``sin(2 pi f t + phase)`` (T), ``f`` the fitted drive frequency.
    sigma : ndarray, shape (n_channels,)
        Standard error of ``amplitude`` (T), from the noise at the drive frequency.
    noise : ndarray, shape (n_channels,)
        Noise at the drive frequency as the white noise per sample that would
        give the same spectral density (T).
    robust_noise : ndarray, shape (n_channels,)
        Noise per sample (T) from the median of the squared second differences
        of the residual's segment means, blind to rare jumps.
    max_step : ndarray, shape (n_channels,)
        The largest of those second differences, on the same per-sample scale
        (T): about 5x ``robust_noise`` for noise alone, ``J sqrt(L / 3) / 2``
        or more for a flux jump of J (L samples per segment).
    peak_to_peak : ndarray, shape (n_channels,)
        Range of the raw samples (T); zero for a flat channel.
    phase : float
        The drive phase (rad) ``amplitude`` is along, measured from the
        recording: where the session gives one, the nearest to it of the two
        pi apart (the given phase fixes the sign), else either of them
        (:mod:`megcal_core.initial` resolves the sign).
    phase_estimated : bool
        Whether the session gave no phase, so that the sign is the model's to resolve.
    n_times : int
    noise_dof : int
        Degrees of freedom of ``noise``: two per spectral bin it was measured
        on, summed over the recordings it pools. ``sigma`` is estimated, not
        known; a chi2 whitened by it is judged against an F distribution.
    frequency : float
        The drive frequency fitted (Hz).
    lines : list of RemovedLine
        Line-frequency harmonics and narrowband lines that stood above the noise.
    envelope_change : float
        How much the drive's amplitude changed over the recording, relative
        to it: the square root of the chi2 its free cubic family explains
        beyond a steady drive at the fitted clock offset, over the steady
        drive's own, in the channels' weights; 0 where that chi2 does not
        stand ``DETECT_Z`` sd above the noise's. A linear drift by a fraction
        ``delta`` over the record reads about ``0.29 delta``; a drive that
        stops halfway 0.93.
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
    noise_dof: int
    frequency: float = 0.0
    lines: tuple = ()
    envelope_change: float = 0.0

    def flipped(self) -> LockIn:
        """The same result referred to the drive phase plus pi."""
        return replace(
            self, amplitude=-self.amplitude, phase=float(np.mod(self.phase + np.pi, 2 * np.pi))
        )


# --------------------------------------------------------------------------
# The design: column families, one base chunk and its mixing matrices


@dataclass(frozen=True)
class _Design:
    sfreq: float
    n_times: int
    chunk: int
    segment: int
    drives: tuple  # of _Family, degree DRIVE_DEGREE
    families: tuple  # drives first, then DC/drift, then lines

    def __hash__(self) -> int:
        return self._hash

    @functools.cached_property
    def _hash(self) -> int:
        # once: every cached helper hashes its design, a block's 36 families each time (1.4 ms a block)
        return hash((self.sfreq, self.n_times, self.chunk, self.segment, self.families))

    @functools.cached_property
    def n_columns(self) -> int:
        return sum(f.n_columns for f in self.families)

    @property
    def duration(self) -> float:
        return self.n_times / self.sfreq

    @functools.cached_property
    def centre(self) -> float:
        """The frequency (Hz) the one segment series is demodulated at: the middle drive's, so
        that every drive's offset from it is a difference of drive frequencies (a grid's)."""
        return sorted(fam.frequency for fam in self.drives)[len(self.drives) // 2]

    def base(self, dtype) -> np.ndarray:
        """Columns ``u**i sin(w t')``, ``u**i cos(w t')`` of one chunk, ``t'`` from its start, ``u = t' / chunk``."""
        return _base(self, np.dtype(dtype))

    def _base(self, dtype) -> np.ndarray:
        t = np.arange(self.chunk) / self.sfreq
        u = np.arange(self.chunk) / self.chunk
        powers = [u**i for i in range(max(fam.degree for fam in self.families) + 1)]
        rows, r = np.empty((self.n_columns, self.chunk)), 0  # row-major, then one transpose: a block has ~270
        for fam in self.families:
            w = 2 * np.pi * fam.frequency
            waves = None if fam.frequency == 0 else (np.sin(w * t), np.cos(w * t))  # once per family, not per power
            for i in range(fam.degree + 1):
                for wave in (None,) if waves is None else waves:
                    np.multiply(powers[i], 1.0 if wave is None else wave, out=rows[r])
                    r += 1
        return np.ascontiguousarray(rows.T, dtype=dtype)

    def mixing_blocks(self, start: int) -> list[np.ndarray]:
        """The diagonal blocks, one per family in order, of the block-diagonal ``M`` with global
        columns = ``base @ M`` for the chunk starting at sample ``start``."""
        half = max((self.n_times - 1) / 2, 1.0)
        a, b = (start - (self.n_times - 1) / 2) / half, self.chunk / half  # tau = a + b u
        blocks = []
        for fam in self.families:
            d = fam.degree
            P = np.array([[comb(j, i) * a ** (j - i) * b**i if i <= j else 0.0 for j in range(d + 1)] for i in range(d + 1)])
            if fam.frequency == 0:
                blocks.append(P)
                continue
            psi = 2 * np.pi * fam.frequency * start / self.sfreq + fam.phase
            R = np.array([[np.cos(psi), -np.sin(psi)], [np.sin(psi), np.cos(psi)]])  # rows: base sin, cos
            blocks.append(np.kron(P, R))
        return blocks


@functools.lru_cache(maxsize=8)
def _base(design: _Design, dtype) -> np.ndarray:
    """The base chunk, computed once for every recording of the same design (read-only); in
    float32 the float64 one rounded."""
    base = design._base(dtype) if dtype == np.float64 else design.base(np.float64).astype(dtype)
    base.flags.writeable = False
    return base


@functools.lru_cache(maxsize=8)
def _padded_base(design: _Design, dtype) -> np.ndarray:
    """The base chunk with zero columns up to a multiple of 16 (read-only): OpenBLAS's sgemm
    takes 2.0 ms for 306 x 10,000 samples against 32 columns and 2.6 ms against 30 (measured)."""
    base = design.base(dtype)
    padded = np.zeros((base.shape[0], -(-base.shape[1] // 16) * 16), base.dtype)
    padded[:, : base.shape[1]] = base
    padded.flags.writeable = False
    return padded


@functools.lru_cache(maxsize=8)
def _gram(design: _Design, dtype) -> np.ndarray:
    """``base' base`` in float64, of the base chunk as the data's dtype rounds it."""
    base = design.base(dtype).astype(np.float64)
    return base.T @ base


def _make_design(sfreq, n_times, drives, lines, chunk_samples) -> _Design:
    """The design of these drives ``(frequency, phase)`` and lines (Hz); the one instance of it, so
    that the cached helpers find it by identity (comparing a block's 36 families, 28 times a
    block, cost 1.6 ms)."""
    return _interned_design(float(sfreq), int(n_times), tuple((float(f), float(p)) for f, p in drives),
                            tuple(map(float, lines)), int(chunk_samples))


@functools.lru_cache(maxsize=64)
def _interned_design(sfreq: float, n_times: int, drives: tuple, lines: tuple, chunk_samples: int) -> _Design:
    # segment sums sample the spectrum about each drive at sfreq / segment: fast enough that
    # the images of DC (at -f) and of the drive's own mirror (at -2 f) alias outside the band
    segment = max(int(sfreq / (2 * max(f for f, _ in drives) + 2 * SEGMENT_BAND)), 1)
    chunk = max(segment, (min(chunk_samples, n_times) // segment) * segment)
    fams = [_Family(f, p, DRIVE_DEGREE) for f, p in drives]
    fams.append(_Family(0.0, 0.0, 1))
    fams += [_Family(f, 0.0, 0) for f in lines]
    return _Design(sfreq, n_times, chunk, segment, tuple(fams[: len(drives)]), tuple(fams))


def _line_harmonics(sfreq, duration, drive_freqs, line_frequencies, n_harmonics=N_HARMONICS):
    """Harmonics of each line frequency below Nyquist, clear of the drives and of each other."""
    resolution = EXCLUDE_BINS / duration
    out: list[float] = []
    for base in line_frequencies:
        for h in range(1, n_harmonics + 1):
            f = h * base
            clear = all(abs(f - g) > resolution for g in list(drive_freqs) + out)
            if f < sfreq / 2 - resolution and clear:
                out.append(f)
    return out


# --------------------------------------------------------------------------
# One pass: normal equations, segment sums at each drive, range


@dataclass(frozen=True)
class _Stats:
    design: _Design
    XtX: np.ndarray  # (n_columns, n_columns)
    XtY: np.ndarray  # (n_columns, n_channels)
    # segment sums of the data, (n_channels, n_segments), channel-major so that every product and
    # spectrum runs along contiguous rows: against the centre's exp(-i w t), complex, and plainly
    Z: np.ndarray
    plain: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    ZF: np.ndarray | None = None  # (n_channels, n_band_bins) complex: Z's spectrum on every drive's noise band bins

    @functools.cached_property
    def free_fit(self) -> _Fit:
        """The fit of every column, the drives' degree-3 families absorbing any clock offset;
        once per recording: the line search and the clock offset's weights both read it."""
        return _Fit(_design_gram_inverse(self.design, self.plain.dtype) @ self.XtY)


@functools.lru_cache(maxsize=8)
def _segment_kernels(design: _Design):
    """The kernel ``exp(-i w t')`` over one segment at the design's centre, shape (L,), and the
    design's columns summed against it and plainly for each segment slot of a chunk, shape
    (n_segments_per_chunk, n_columns), complex and real; referred to the start of the chunk.

    One series serves every drive: drive ``d``'s segment spectrum is the
    centre's shifted by ``f_d - centre``. The segment rate that keeps the images
    of DC and of the mirrors clear of the highest drive's band keeps them clear
    of every drive's band about any centre among the drives (an image lands at
    ``sfreq / L - f`` whatever the centre), so one kernel costs no accuracy and
    the sums shrink by the number of drives.
    """
    L, base = design.segment, design.base(np.float64)
    n_seg = design.chunk // L
    e = np.exp(-2j * np.pi * design.centre * np.arange(L) / design.sfreq)
    rot = np.exp(-2j * np.pi * design.centre * np.arange(n_seg) * L / design.sfreq)
    slots = base.reshape(n_seg, L, -1).transpose(0, 2, 1)  # (n_seg, n_columns, L): real products with e's parts
    return e, rot[:, None] * ((slots @ e.real) + 1j * (slots @ e.imag)), slots.sum(axis=2)


@functools.lru_cache(maxsize=8)
def _mixing_runs(design: _Design) -> tuple:
    """Per chunk, its mixing's diagonal blocks stacked by runs of families of one size: ``(first
    row, blocks (n_families, w, w))`` pairs, for :func:`_mixed` (computed once per design: the
    data never enter)."""
    out = []
    for start in range(0, design.n_times, design.chunk):
        runs, row = [], 0
        for _, group in itertools.groupby(design.mixing_blocks(start), key=len):
            stacked = np.stack(list(group))
            runs.append((row, stacked))
            row += stacked.shape[0] * stacked.shape[1]
        out.append(tuple(runs))
    return tuple(out)


def _mixed(runs: tuple, A: np.ndarray) -> np.ndarray:
    """``M' A`` for ``A`` (n_columns, k), from ``M``'s diagonal blocks (:func:`_mixing_runs`): a
    31-drive block's dense 270 x 270 product costs 1.5 ms a chunk, its 8 x 8 blocks a tenth of that."""
    k, out = A.shape[1], []
    for row, B in runs:
        n, w = B.shape[:2]  # the shapes spelled out: k may be 0 (a chunk shorter than a segment)
        out.append((B.transpose(0, 2, 1) @ A[row : row + n * w].reshape(n, w, k)).reshape(n * w, k))
    return np.concatenate(out)


@functools.lru_cache(maxsize=8)
def _design_gram(design: _Design, dtype) -> np.ndarray:
    """``X'X`` of the whole recording (float64) as the data's dtype rounds the base chunk."""
    base, G = design.base(dtype), _gram(design, dtype)
    XtX = np.zeros((design.n_columns, design.n_columns))
    for start, runs in zip(range(0, design.n_times, design.chunk), _mixing_runs(design)):
        b = base[: design.n_times - start].astype(np.float64)  # the last chunk may be short
        C = G if b.shape[0] == design.chunk else b.T @ b
        XtX += _mixed(runs, _mixed(runs, C).T)  # M' C M, C symmetric
    XtX.flags.writeable = False
    return XtX


@functools.lru_cache(maxsize=8)
def _design_gram_inverse(design: _Design, dtype) -> np.ndarray:
    """The inverse of :func:`_design_gram` (read-only): a recording's free fit is one product with
    it (a 31-drive block's: 1.0 ms, against 2.9 for the Cholesky solve of its 306 channels)."""
    XtX = _design_gram(design, dtype)
    inverse = scipy.linalg.cho_solve(scipy.linalg.cho_factor(XtX), np.eye(XtX.shape[0]))
    inverse.flags.writeable = False
    return inverse


@functools.lru_cache(maxsize=8)
def _design_segments(design: _Design):
    """The design's segment sums at the centre ``S``, (n_columns, n_segments) complex, and its
    plain segment sums (n_columns, n_segments)."""
    _, centre_sums, plain_sums = _segment_kernels(design)
    L, n = design.segment, design.n_times
    S, P = np.zeros((n // L, design.n_columns), complex), np.zeros((n // L, design.n_columns))
    for start, runs in zip(range(0, n, design.chunk), _mixing_runs(design)):
        k, s0 = min(design.chunk, n - start) // L, start // L
        S[s0 : s0 + k] = np.exp(-2j * np.pi * design.centre * start / design.sfreq) * _mixed(runs, centre_sums[:k].T).T
        P[s0 : s0 + k] = _mixed(runs, plain_sums[:k].T).T
    S, P = np.ascontiguousarray(S.T), np.ascontiguousarray(P.T)
    for a in (S, P):
        a.flags.writeable = False
    return S, P


class _Pass:
    """The running sums of the one pass for one design and one group of channels, fed in time order.

    Chunks start at multiples of ``design.chunk`` and hold ``design.chunk``
    samples, the last one what remains. Linear in the data but for the range.
    """

    def __init__(self, design: _Design, n_channels: int, dtype) -> None:
        self.design, self.dtype = design, np.dtype(np.float32 if np.dtype(dtype) == np.float32 else np.float64)
        self.XtY = np.zeros((design.n_columns, n_channels))
        # per segment: the real and imaginary sums at the centre, referred to the segment's start,
        # (channels, segments, 2), whose pairs read as complex numbers make Z without a copy, and
        # the plain sum (channels, segments), in the data's dtype (the products are), as the segment
        # products or the compiled pass write them; every segment is written, since chunks hold
        # whole segments
        n_seg = design.n_times // design.segment
        self.pairs, self.plain = np.empty((n_channels, n_seg, 2), self.dtype), np.empty((n_channels, n_seg), self.dtype)
        self.lo, self.hi = np.full(n_channels, np.inf), np.full(n_channels, -np.inf)
        self.reference = None  # per channel: taken out of every sample before its products (add)
        self._scratch = None  # the compiled pass's rows less their references

    def add(self, chunk, start: int) -> None:
        design, L = self.design, self.design.segment
        y = np.asarray(chunk, dtype=self.dtype)
        m, k, s0 = y.shape[1], y.shape[1] // L, start // L
        if self.reference is None:
            # a constant per channel, which the fit's DC column absorbs exactly, where an offset
            # dwarfs the first samples' spread: float32 sums of a 100 nT offset round at the noise's
            # level (amplitudes 1.9 sd off, measured); elsewhere 0, which costs the pass nothing
            head = y[:, : min(m, 16)]
            middle, spread = np.median(head, axis=1), np.ptp(head, axis=1)
            self.reference = np.where(np.abs(middle) > 64 * spread, middle, 0).astype(self.dtype)
        base = _padded_base(design, self.dtype)[:m]
        compiled = _compiled_pass() if _fits_compiled(y) else None
        if compiled is not None and base.shape[1] <= COMPILED_MAX_COLUMNS:  # one read of every row: range, products, segments
            if self._scratch is None:
                self._scratch = np.empty(COMPILED_BLOCK_ROWS * design.chunk, np.float32)
            products, lo, hi = _compiled_sums(compiled, y, self.reference, base, design, self.pairs[:, s0:], self.plain[:, s0:],
                                              self._scratch)
            self._extend_range(lo, hi, y, start)
        elif compiled is not None:  # a block's: its range and segment sums in one read, then BLAS's products
            lo, hi = _compiled_segments(compiled, y, self.reference, design, self.pairs[:, s0:], self.plain[:, s0:])
            self._extend_range(lo, hi, y, start)
            products = _less_reference(y, self.reference) @ base
        else:  # five reads (six with a reference); the range first, so that a NaN is named before it meets a product
            self._extend_range(y.min(axis=1), y.max(axis=1), y, start)
            y = _less_reference(y, self.reference)
            products = y @ base
            if k:
                segments, kernels = _segments_view(y, k, L), _real_kernels(design, self.dtype)
                np.matmul(segments, kernels[:, :2], out=self.pairs[:, s0 : s0 + k])
                np.matmul(segments, kernels[:, 2:], out=self.plain[:, s0 : s0 + k, None])
        runs = _mixing_runs(design)[start // design.chunk]
        self.XtY += _mixed(runs, np.ascontiguousarray(products[:, : design.n_columns].T, dtype=np.float64))

    def _extend_range(self, lo, hi, y, start: int) -> None:
        self.lo, self.hi = np.minimum(self.lo, lo), np.maximum(self.hi, hi)
        if not (np.all(np.isfinite(self.lo)) and np.all(np.isfinite(self.hi))):
            _raise_non_finite(y, start)

    def stats(self) -> _Stats:
        design, L = self.design, self.design.segment
        # chunks hold whole segments, so one rotation for the recording refers every segment to t = 0
        complex_ = np.result_type(self.dtype, np.complex64)  # complex64 for float32 samples
        rotation = np.exp(-2j * np.pi * design.centre * np.arange(self.plain.shape[1]) * L / design.sfreq).astype(complex_)
        Z = self.pairs.view(complex_)[..., 0] * rotation  # each segment's (real, imaginary) pair read as one number
        return _Stats(design, _design_gram(design, self.dtype), self.XtY, Z, self.plain, self.lo, self.hi, _band_spectra(design, Z, self.dtype))


def _accumulate(data, design: _Design) -> _Stats:
    """One pass over a whole recording: normal equations, segment sums, range."""
    one = _Pass(design, data.shape[0], data.dtype)
    for start in range(0, design.n_times, design.chunk):
        one.add(data[:, start : start + design.chunk], start)
    return one.stats()


@functools.lru_cache(maxsize=8)
def _band_grid(design: _Design):
    """The FFT length of the centre's segment series, the indices in that FFT of every drive's
    noise band bins, drive after drive, and per drive their offsets ``nu`` (Hz) from the drive
    and its slice of those indices.

    The bins are those of the segment count's FFT about each drive, excluding
    ``EXCLUDE_BINS`` about it; the FFT is padded (by 1, 2 or 4) until every
    drive's offset from the centre falls on its grid, else each drive takes the
    nearest bin of the 4-fold grid, an eighth of a bin from its own.
    """
    L, sf = design.segment, design.sfreq
    n_seg = design.n_times // L
    n_fft = scipy.fft.next_fast_len(n_seg)  # a length of small primes: segment counts need not be
    nu = np.fft.fftfreq(n_fft, L / sf)
    gap = (EXCLUDE_BINS - 0.5) * sf / (n_seg * L)
    bins = np.flatnonzero((np.abs(nu) <= _noise_band(design.duration)) & (np.abs(nu) >= gap))
    signed = np.where(bins < (n_fft + 1) // 2, bins, bins - n_fft)
    offsets = np.array([fam.frequency - design.centre for fam in design.drives])
    for pad in (1, 2, 4):
        shift = offsets * pad * n_fft * L / sf
        if np.all(np.abs(shift - np.round(shift)) < 1e-6):
            break
    n_big, shift = pad * n_fft, np.round(shift).astype(int)
    bands, at = [], 0
    for off, m in zip(offsets, shift):
        bands.append((nu[bins] + (m * sf / (n_big * L) - off), slice(at, at + bins.size)))
        at += bins.size
    index = np.concatenate([(pad * signed + m) % n_big for m in shift])
    return n_big, index, tuple(bands)


def _band_spectra(design: _Design, series: np.ndarray, dtype=np.float64) -> np.ndarray:
    """The spectrum of a centre's segment series (n, n_segments) on every drive's noise band bins
    (n, n_band_bins), computed in ``dtype``: the data's, whose segment sums hold no more digits."""
    n_big, index, bands = _band_grid(design)
    if len(bands) == 1:  # one drive's few bins: their DFT kernel, as one real GEMM, costs a quarter of the FFT (measured)
        n, n_bins = series.shape[0], index.size
        A = np.concatenate([series.real, series.imag]).astype(dtype, copy=False) @ _band_kernel(design, np.dtype(dtype))
        out = np.empty((n, n_bins), complex)
        out.real = A[:n, :n_bins] - A[n:, n_bins:]
        out.imag = A[:n, n_bins:] + A[n:, :n_bins]
        return out
    single = np.dtype(dtype) == np.float32
    # np.take, not fancy indexing: its gather along rows is 2.5x faster and C-ordered (measured)
    spectrum = scipy.fft.fft(series.astype(np.complex64 if single else complex, copy=False), n=n_big, axis=-1)
    return np.take(spectrum, index, axis=-1).astype(complex)


@functools.lru_cache(maxsize=8)
def _band_kernel(design: _Design, dtype) -> np.ndarray:
    """The DFT kernel of the one drive's noise band bins, its real and its imaginary part side
    by side: (n_segments, 2 n_bins)."""
    n_big, index, _ = _band_grid(design)
    kernel = np.exp(-2j * np.pi * np.outer(np.arange(design.n_times // design.segment), index) / n_big)
    parts = np.ascontiguousarray(np.concatenate([kernel.real, kernel.imag], axis=1), dtype=dtype)
    parts.flags.writeable = False
    return parts


@functools.lru_cache(maxsize=8)
def _noise_bins(design: _Design, dtype) -> np.ndarray:
    """The design's segment sums transformed to every drive's noise band bins, their real and
    imaginary parts interleaved, in ``dtype`` (read-only): (n_columns, 2 n_band_bins).

    The residual's spectrum there is linear in the fit, ``ZF - SF coef``, so the
    noise for any coefficients costs no pass over the segment sums, and one
    product makes both parts. In the data's dtype: float32 samples' ``ZF``
    holds no more digits (its FFT is complex64).
    """
    S, _ = _design_segments(design)
    SF = np.ascontiguousarray(_band_spectra(design, S).view(np.float64), dtype=dtype)
    SF.flags.writeable = False
    return SF


def _segments_view(y: np.ndarray, k: int, L: int) -> np.ndarray:
    """``y``'s first ``k`` segments of ``L`` samples as (n_channels, k, L), a view: a chunk of a
    memory map is not contiguous, and reshaping it would copy the chunk."""
    row, col = y.strides
    return np.lib.stride_tricks.as_strided(y, shape=(y.shape[0], k, L), strides=(row, L * col, col), writeable=False)


@functools.lru_cache(maxsize=8)
def _real_kernels(design: _Design, dtype) -> np.ndarray:
    """The centre's kernel, real and imaginary part, and ones (the plain sum), in the data's dtype: (L, 3)."""
    e, _, _ = _segment_kernels(design)
    out = np.ascontiguousarray(np.stack([e.real, e.imag, np.ones(e.size)], axis=1), dtype=dtype)
    out.flags.writeable = False
    return out


@functools.lru_cache(maxsize=1)
def _compiled_pass():
    """``_lockin_pass.c`` loaded, its ``megcal_pass_f32`` (one read of each row for its range,
    its products with the base and its segment sums) and ``megcal_segments_f32`` (the range and
    the segment sums alone, beside BLAS's products for a design wider than the first takes), or
    None where it was not built or the CPU lacks AVX-512: then numpy makes the same sums in five
    reads."""
    pointer, size = ctypes.c_void_p, ctypes.c_ssize_t
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        path = Path(__file__).with_name("_lockin_pass" + suffix)
        if path.exists():
            library = ctypes.CDLL(str(path))
            if not library.megcal_pass_supported():
                return None
            library.megcal_pass_f32.argtypes = [
                pointer, size, size, size, pointer, pointer, size, pointer, size, pointer, pointer, size, pointer, size,
                pointer, pointer, pointer,
            ]
            library.megcal_pass_f32.restype = ctypes.c_int
            library.megcal_segments_f32.argtypes = [
                pointer, size, size, size, pointer, pointer, size, pointer, size, pointer, size, pointer, pointer,
            ]
            library.megcal_segments_f32.restype = None
            return library
    return None


def _fits_compiled(y: np.ndarray) -> bool:
    """Whether the compiled pass can read ``y`` (n_channels, n) in place: float32 rows of
    contiguous, aligned samples (a memory map's chunk is)."""
    return y.dtype == np.float32 and y.strides[1] == 4 and y.strides[0] % 4 == 0 and y.strides[0] > 0 and y.ctypes.data % 4 == 0


@functools.lru_cache(maxsize=8)
def _segment_columns(design: _Design) -> np.ndarray:
    """The base's columns of ``sin`` and ``cos`` at the centre and of ones, whose products over a
    segment the compiled pass turns into the segment's sums: (3,) intp."""
    starts = np.cumsum([0] + [fam.n_columns for fam in design.families])
    centre = [fam.frequency for fam in design.drives].index(design.centre)
    columns = np.array([starts[centre], starts[centre] + 1, starts[len(design.drives)]], np.intp)
    columns.flags.writeable = False
    return columns


def _compiled_sums(compiled, y: np.ndarray, reference: np.ndarray, base: np.ndarray, design: _Design, pairs: np.ndarray,
                   plain: np.ndarray, scratch: np.ndarray):
    """The products ``(y - reference) @ base`` (n_channels, n_padded), each row's range (of ``y``,
    float32) and the segment sums of ``y - reference`` written into ``pairs`` (n_channels,
    >= n // L, 2) and ``plain`` (n_channels, >= n // L), by the compiled pass; ``reference``
    (n_channels,) float32, ``base`` at most ``COMPILED_MAX_COLUMNS`` wide, ``scratch`` at least
    ``COMPILED_BLOCK_ROWS`` n float32 (a block of rows less their references, kept by the caller:
    a fresh one per chunk costs its page faults).
    """
    n_ch, m = y.shape
    columns = _segment_columns(design)
    sums = np.empty((n_ch, base.shape[1]))  # the pass sums each segment's products in double
    lo, hi = np.full(n_ch, np.inf, np.float32), np.full(n_ch, -np.inf, np.float32)
    status = compiled.megcal_pass_f32(
        y.ctypes.data, y.strides[0] // 4, n_ch, m, reference.ctypes.data, base.ctypes.data, base.shape[1],
        columns.ctypes.data, design.segment, sums.ctypes.data, pairs.ctypes.data, pairs.strides[0] // 4, plain.ctypes.data,
        plain.strides[0] // 4, lo.ctypes.data, hi.ctypes.data, scratch.ctypes.data,
    )
    if status:
        raise RuntimeError(f"the compiled lock-in pass refused {base.shape[1]} base columns")
    return sums, lo, hi


def _compiled_segments(compiled, y: np.ndarray, reference: np.ndarray, design: _Design, pairs: np.ndarray, plain: np.ndarray):
    """Each row's range (of ``y``, float32) and the segment sums of ``y - reference`` written into
    ``pairs`` and ``plain`` as :func:`_compiled_sums` writes them, by the compiled pass's
    ``megcal_segments_f32``: 0.9 ms a 306 x 8190 chunk against numpy's 2.5 (measured)."""
    n_ch, m = y.shape
    kernel = np.ascontiguousarray(_real_kernels(design, np.float32)[:, :2])  # (L, 2): cos and -sin at the centre
    lo, hi = np.full(n_ch, np.inf, np.float32), np.full(n_ch, -np.inf, np.float32)
    compiled.megcal_segments_f32(
        y.ctypes.data, y.strides[0] // 4, n_ch, m, reference.ctypes.data, kernel.ctypes.data, design.segment,
        pairs.ctypes.data, pairs.strides[0] // 4, plain.ctypes.data, plain.strides[0] // 4, lo.ctypes.data, hi.ctypes.data,
    )
    return lo, hi


def _less_reference(y: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``y`` (n_channels, n) less each channel's ``reference``; ``y`` itself where every one is 0."""
    return y - reference[:, None] if np.any(reference) else y


class NonFiniteSample(ValueError):
    """A recording holds a NaN or an infinity; ``channel`` and ``sample`` say where first."""

    def __init__(self, channel: int, sample: int):
        super().__init__(f"non-finite sample in channel index {channel} at sample {sample}")
        self.channel, self.sample = channel, sample


def _raise_non_finite(y: np.ndarray, start: int):
    """Raise for the first non-finite sample of the chunk ``y`` starting at sample ``start``: the
    earliest in time, the lowest channel among those."""
    bad = ~np.isfinite(y)
    sample = int(np.flatnonzero(bad.any(axis=0))[0])
    raise NonFiniteSample(int(np.flatnonzero(bad[:, sample])[0]), start + sample)


# --------------------------------------------------------------------------
# Solving the normal equations for a clock offset and phases


@functools.lru_cache(maxsize=64)
def _drive_blocks(design: _Design, offset: float) -> np.ndarray:
    """(n_drives, 8, 2): each drive's degree-3 family to (sin, cos) at ``f (1 + offset)``, the
    blocks of the drive transform ``T``, block diagonal with the identity for every other family.

    ``sin(theta + x tau) = sin(theta) cos(x tau) + cos(theta) sin(x tau)``, with ``x`` the phase
    the offset turns over half the record, and ``cos(x tau)``, ``sin(x tau)`` replaced by their
    least-squares cubics on ``[-1, 1]``: the Legendre series ``e^{i x tau} = sum_n i^n (2n + 1)
    j_n(x) P_n(tau)`` cut after ``P_3``. The family's fit of a drive at the true offset is then
    (to the sampling grid's ~1% of the already x^4-small remainder) its projection onto these
    columns, so the amplitude carries no truncation bias; a Taylor cubic would bias it by
    ``x^4 / 24``, 3e-3 at 84 Hz over 10 s and an offset of 2e-4.

    Cached (read-only): a session's recordings of one design share every offset tried.
    """
    half = max((design.n_times - 1) / 2, 1.0) / design.sfreq
    x = offset * 2 * np.pi * np.array([fam.frequency for fam in design.drives]) * half  # phase drift over half the record (rad)
    j0, j1, j2, j3 = scipy.special.spherical_jn(np.arange(4)[:, None], x)
    zero = np.zeros_like(x)
    c = np.stack([j0 + 2.5 * j2, zero, -7.5 * j2, zero], axis=1)  # cos(x tau) in powers of tau
    s = np.stack([zero, 3 * j1 + 10.5 * j3, zero, -17.5 * j3], axis=1)  # sin(x tau)
    B = np.empty((x.size, DRIVE_DEGREE + 1, 2, 2))  # drive, power, (tau^j sin, tau^j cos), (sin, cos) reference
    B[:, :, 0, 0], B[:, :, 1, 0], B[:, :, 0, 1], B[:, :, 1, 1] = c, s, -s, c
    # tau = 0 is mid-record, where the offset has already turned the phase by x: the phase
    # at t = 0 is what the session gives
    turn = np.stack([np.stack([np.cos(x), -np.sin(x)], axis=1), np.stack([np.sin(x), np.cos(x)], axis=1)], axis=1)
    blocks = B.reshape(x.size, -1, 2) @ turn
    blocks.flags.writeable = False
    return blocks


def _reduce_rows(A: np.ndarray, blocks: np.ndarray) -> np.ndarray:
    """``T' A`` for ``A`` (n_columns, k): each drive's rows through its block, ``T`` never formed
    (a 31-drive block: 270 rows to 84 at a thirtieth of the dense product's cost)."""
    n_d, w, _ = blocks.shape
    head = np.ascontiguousarray(A[: n_d * w]).reshape(n_d, w, -1)
    return np.concatenate([(blocks.transpose(0, 2, 1) @ head).reshape(2 * n_d, -1), A[n_d * w :]])


@dataclass(frozen=True, eq=False)
class _Fit:
    """Coefficients of a recording's regression: ``beta`` (n_coefficients, n_channels) on the
    columns ``X T`` of the drive transform whose ``blocks`` :func:`_drive_blocks` gives, or on
    every column of the design when ``blocks`` is None (a free fit).

    Every product of a design sum with the coefficients is taken on the design's side first
    (:meth:`fitted`): ``T' S`` is cheap, and ``beta`` has 2 rows per drive instead of 8.
    """

    beta: np.ndarray
    blocks: np.ndarray | None = None
    cho: tuple | None = None  # the reduced normal matrix's Cholesky factor

    def fitted(self, sums: np.ndarray) -> np.ndarray:
        """``coef' sums`` (n_channels, k) for real design sums (n_columns, k), in their dtype."""
        rows = sums if self.blocks is None else _reduce_rows(sums, self.blocks.astype(sums.dtype, copy=False))
        return self.beta.T.astype(sums.dtype, copy=False) @ rows


def _reduced_normal(XtX: np.ndarray, blocks: np.ndarray) -> np.ndarray:
    """``T' X'X T`` (n_reduced, n_reduced)."""
    return _reduce_rows(np.ascontiguousarray(_reduce_rows(XtX, blocks).T), blocks)


def _reduced(stats: _Stats, offset: float) -> _Fit:
    """The fit of the design's reduced columns at ``offset``."""
    blocks = _drive_blocks(stats.design, offset)
    cho = scipy.linalg.cho_factor(_reduced_normal(stats.XtX, blocks))
    return _Fit(scipy.linalg.cho_solve(cho, _reduce_rows(stats.XtY, blocks)), blocks, cho)


def _drives_part(XtX: np.ndarray, n_drive: int) -> tuple[np.ndarray, np.ndarray]:
    """The drives' normal matrix with DC, drift and the lines projected out (its Schur
    complement), and ``H`` (n_drive, n_other): a right-hand side's drives' part is
    ``rhs[:n_drive] - H @ rhs[n_drive:]`` (a 31-drive block's H is 248 x 22, a twelfth of
    the product with ``[I, -H]``)."""
    A_DN = XtX[:n_drive, n_drive:]
    H = scipy.linalg.solve(XtX[n_drive:, n_drive:], A_DN.T, assume_a="pos").T
    return XtX[:n_drive, :n_drive] - H @ A_DN.T, H


def _explained(design: _Design, G: np.ndarray, Q: np.ndarray, offset: float) -> float:
    """Weighted energy the drives at ``offset`` explain beyond DC, drift and the lines.

    ``sum_c w_c b_c' A^-1 b_c`` on the drives' part ``b = XtY_D - H XtY_N``: with their
    normal matrix ``G`` and ``H`` from :func:`_drives_part`, and ``Q = b W b'``, it is
    ``tr(A^-1 T' Q T)``. Without the other columns' energy, a constant that,
    with offsets 200 times the signal, would drown the drives' in rounding.
    """
    blocks = _drive_blocks(design, offset)
    # finite (the pass refuses a non-finite sample): scipy's checks would cost a fifth of each of ~15 calls
    cho = scipy.linalg.cho_factor(_reduced_normal(G, blocks), check_finite=False)
    return float(np.trace(scipy.linalg.cho_solve(cho, _reduced_normal(Q, blocks), check_finite=False)))


def _weights(stats: _Stats, fit: _Fit) -> np.ndarray:
    """1 / noise^2 at the first drive, the noise floored as reported; zero for a flat channel."""
    floor = NOISE_FLOOR * (stats.hi - stats.lo)
    return np.where(floor > 0, 1 / np.maximum(_band_noise(stats, fit, drives=[0]).levels[0], np.maximum(floor, 1e-150)) ** 2, 0.0)


def _clock_offset(all_stats: Sequence[_Stats]) -> tuple[float, float]:
    """The relative drive clock offset of a session's recordings and its sd.

    Each channel is weighted by its noise in the free fit, whose degree-3 drive
    families absorb any offset. Weighted by the noise at offset 0 instead, the
    unmodelled drift leaks into the noise band of the strongest channels and
    mutes them, which leaves the offset's sd about 20 times what the data allow
    and biased by ~2 sd.
    """
    return _fit_offset(all_stats, [_weights(stats, stats.free_fit) for stats in all_stats])


def _fit_offset(all_stats: Sequence[_Stats], weights: Sequence[np.ndarray]) -> tuple[float, float]:
    """The relative drive clock offset that explains most of every recording, and its sd."""

    # the explained energy is linear in Q: recordings of one design (one cached X'X) share one term
    groups: dict[int, list] = {}
    for s, w in zip(all_stats, weights):
        if id(s.XtX) not in groups:
            groups[id(s.XtX)] = [s.design, *_drives_part(s.XtX, sum(f.n_columns for f in s.design.drives)), 0.0]
        group = groups[id(s.XtX)]
        n_drive = group[2].shape[0]
        b = s.XtY[:n_drive] - group[2] @ s.XtY[n_drive:]
        group[3] = group[3] + (b * w) @ b.T

    def loss(e):
        return -sum(_explained(design, G, Q, e) for design, G, _, Q in groups.values())

    res = scipy.optimize.minimize_scalar(loss, bounds=(-MAX_CLOCK_OFFSET, MAX_CLOCK_OFFSET), method="bounded", options={"xatol": 1e-10})
    # at the bound, the drives may still rise towards it, and each one's phase wanders off its family
    # beyond it: at 1e-3 all of a block's channels misfit, and 69% of a coil-by-coil session's, naming nothing
    gained = loss(0.0) - res.fun if abs(res.x) > (1 - 1e-3) * MAX_CLOCK_OFFSET else 0.0
    if gained > OFFSET_EVIDENCE:
        raise SessionError(
            f"the drives are not at the session's frequencies: the drive clock offset fits at the bound of its search, "
            f"{res.x:+.1e} (drivers are specified to 1e-4), where the drives explain {gained:.3g} (chi2) more than at none; "
            f"check the session's drive frequencies and its sampling frequency ({all_stats[0].design.sfreq:g} Hz) "
            "against the recordings'"
        )
    h = 1e-6
    curvature = (loss(res.x + h) - 2 * res.fun + loss(res.x - h)) / h**2
    # loss is minus twice the log-likelihood up to a constant: var = 2 / curvature
    return float(res.x), float(np.sqrt(2 / curvature)) if curvature > 0 else float("inf")


def _residual_segments(stats: _Stats, fit: _Fit) -> np.ndarray:
    """(n_channels, n_segments) complex: the residual's segment sums at the centre, in the
    precision of the segment sums (complex64 from float32 samples, whose sums hold no more)."""
    complex_ = stats.Z.dtype
    # one real GEMM (a quarter of a complex one) whose rows read as complex: one contiguous subtraction
    return stats.Z - fit.fitted(_segment_parts(stats.design, stats.Z.real.dtype)).view(complex_)


@functools.lru_cache(maxsize=8)
def _segment_parts(design: _Design, dtype) -> np.ndarray:
    """The design's segment sums at the centre, real and imaginary parts interleaved, in
    ``dtype`` (read-only): (n_columns, 2 n_segments)."""
    S, _ = _design_segments(design)
    parts = np.ascontiguousarray(S.view(np.float64), dtype=dtype)
    parts.flags.writeable = False
    return parts


def _residual_spectrum(stats: _Stats, fit: _Fit, d: int, keep: Callable[[np.ndarray], np.ndarray]):
    """The residual's complex spectrum about drive ``d`` at the offsets ``nu`` (Hz) that ``keep`` selects.

    The grid is the FFT's of the segment sums, about the drive; only the few
    bins wanted are computed, as one product with their DFT kernel, which
    shifts the centre's series to the drive. Returns ``nu`` kept and the
    spectrum there, (n_channels, n_nu).
    """
    r = _residual_segments(stats, fit)
    design, n_seg = stats.design, r.shape[1]
    n_fft = scipy.fft.next_fast_len(n_seg)  # a length of small primes: segment counts need not be
    nu = np.fft.fftfreq(n_fft, design.segment / design.sfreq)
    bins = np.flatnonzero(keep(nu))
    shift = np.exp(-2j * np.pi * (design.drives[d].frequency - design.centre) * np.arange(n_seg) * design.segment / design.sfreq)
    kernel = np.exp(-2j * np.pi * np.outer(np.arange(n_seg), bins) / n_fft) * shift[:, None]
    return nu[bins], r @ kernel


@dataclass(frozen=True)
class _Noise:
    """Per drive, each channel's noise per sample (T), and its degrees of freedom (n_drives,):
    two per bin of the band it was measured on."""

    levels: list[np.ndarray]
    dof: np.ndarray


def _band_noise(stats: _Stats, fit: _Fit, lines=(), others: bool = False, drives=None) -> _Noise:
    """Per drive (of ``drives``, every one by default), each channel's noise per sample (T)
    equivalent to the spectral density in its noise band.

    From the residual spectrum on the band's bins, kept with the statistics,
    leaving out each of ``lines`` (Hz) by ``EXCLUDE_BINS`` bins and, when
    ``others``, the recording's other drives by one bin: their fitted sine and
    cosine empty the residual within about a bin of them. One product serves
    every drive's band.
    """
    design = stats.design
    n_used = stats.Z.shape[1] * design.segment
    gap, one_bin = (EXCLUDE_BINS - 0.5) * design.sfreq / n_used, design.sfreq / n_used
    _, _, bands = _band_grid(design)
    which = np.arange(len(bands)) if drives is None else np.asarray(drives)
    SF, ZF = _noise_bins(design, stats.Z.real.dtype), stats.ZF.view(np.float64)  # parts interleaved
    if drives is not None:  # the bins of the drives asked for; every drive has as many
        cols = np.concatenate([np.arange(bands[d][1].start, bands[d][1].stop) for d in which])
        parts = (2 * cols[:, None] + np.arange(2)).ravel()
        SF, ZF = SF[:, parts], ZF[:, parts]
    R = np.subtract(ZF, fit.fitted(SF), dtype=ZF.dtype).reshape(ZF.shape[0], which.size, -1, 2)  # (channels, drives, bins, parts)
    power = R[..., 0] ** 2 + R[..., 1] ** 2  # a sum over the last axis of 2 costs 6x (measured)
    nu = np.stack([bands[d][0] for d in which])  # (drives, bins): offsets from each drive (Hz)
    f0 = np.array([design.drives[d].frequency for d in which])
    ok = _clear_of_lines(design, nu, lines, (f0 - design.centre)[:, None], gap)
    if others:
        f_all = np.array([fam.frequency for fam in design.drives])
        near = np.abs(nu[:, :, None] - (f_all - f0[:, None])[:, None, :]) < one_bin  # (drives, bins, every drive)
        near &= (np.arange(f_all.size) != which[:, None])[:, None, :]  # not the drive's own
        ok &= ~near.any(axis=2)
    count = ok.sum(axis=1)
    # no bin left: NaN, which the caller names
    total = np.einsum("cdb,db->cd", power, ok.astype(power.dtype))
    mean = np.divide(total, count, out=np.full(power.shape[:2], np.nan), where=count > 0)
    return _Noise(list(np.sqrt(mean / n_used).T), 2 * count)


def _noise_near(stats: _Stats, fit: _Fit, lines, centre: float, half_width: float) -> np.ndarray:
    """Per-channel noise per sample (T) equivalent to the spectral density within ``half_width``
    (Hz) of ``centre`` (Hz from the first drive), leaving out the drive and each of ``lines``
    (Hz) by ``EXCLUDE_BINS`` bins."""
    design = stats.design
    n_used = stats.Z.shape[1] * design.segment
    gap, shift = (EXCLUDE_BINS - 0.5) * design.sfreq / n_used, design.drives[0].frequency - design.centre

    def keep(nu):
        return (np.abs(nu - centre) <= half_width) & (np.abs(nu) >= gap) & _clear_of_lines(design, nu, lines, shift, gap)

    _, R = _residual_spectrum(stats, fit, 0, keep)
    # white noise of sd sigma over n samples gives E|R|^2 = n sigma^2 at every nu: each
    # term of the sum has modulus one
    return np.sqrt(np.mean(R.real**2 + R.imag**2, axis=1) / n_used)


def _clear_of_lines(design: _Design, nu: np.ndarray, lines, offset, gap: float) -> np.ndarray:
    """Which offsets ``nu`` (Hz from a drive ``offset`` Hz from the centre, broadcast against
    ``nu``) lie ``gap`` (Hz) clear of every image of ``lines`` (Hz) that passes the segment
    kernel: a fitted line empties the residual about its images."""
    ok = np.ones(np.broadcast(nu, offset).shape, bool)
    for x in (x for f in lines for x in _images(design, f, 0.5)):
        ok &= np.abs(nu - (x - offset)) >= gap
    return ok


def _noise_band(duration: float) -> float:
    """Half-width (Hz) of the noise band: NOISE_BAND, widened for short records to hold 8 bins a side."""
    return min(max(NOISE_BAND, (EXCLUDE_BINS + 8) / duration), 0.8 * SEGMENT_BAND)


def _narrowband_lines(stats: _Stats, fit: _Fit) -> list[float]:
    """Frequencies (Hz) of lines near the drives standing ``DETECT_Z`` sd above the noise.

    The strongest peak about any drive is located, its line fitted and
    subtracted from the segment sums, and the search repeated: a line's
    sidelobes stand above the noise far from it, also about the other drives
    of a block, and must not count as lines of their own.
    """
    found: list[float] = []
    r = _residual_segments(stats, fit)
    for _ in range(MAX_LINES):
        peak = _strongest_line(stats, r, found)
        if peak is None:
            break
        found.append(peak[1])
    return found


def _kernel_gain(design: _Design, offset: float) -> float:
    """The segment sum's gain for a tone ``offset`` (Hz) from the centre, ``L`` at the centre; its
    phase is that of the segment's middle time."""
    x = np.pi * offset / design.sfreq
    return float(design.segment if abs(np.sin(x)) < 1e-12 else np.sin(design.segment * x) / np.sin(x))


def _images(design: _Design, f: float, min_gain: float) -> list[float]:
    """Where a real line at ``f`` (Hz) stands in the centre's segment series: its offsets (Hz)
    ``f - fc`` and, mirrored, ``-f - fc``, each folded by the segment rate into its band, those
    whose segment kernel passes at least ``min_gain`` of a line at the centre."""
    rate = design.sfreq / design.segment
    return [
        float((x + rate / 2) % rate - rate / 2)
        for x in (f - design.centre, -f - design.centre)
        if abs(_kernel_gain(design, x)) >= min_gain * design.segment
    ]


def _search_bins(design: _Design, nu: np.ndarray, known: list[float]) -> np.ndarray:
    """Which offsets ``nu`` (Hz) from the centre the line search looks at: within
    ``LINE_SEARCH_BAND`` of some drive of a block (8 Hz of a lone drive) and inside the segment
    series' own band, clear of every drive and of the ``known`` lines' sidelobes."""
    dur, fc, rate = design.duration, design.centre, design.sfreq / design.segment
    band = LINE_SEARCH_BAND if len(design.drives) > 1 else SEGMENT_BAND * 0.8
    near, clear = np.zeros(nu.size, bool), np.ones(nu.size, bool)
    for fam in design.drives:
        off = np.abs(nu - (fam.frequency - fc))
        near |= off <= min(band, fam.frequency - max(EXCLUDE_BINS, MIN_LINE_CYCLES) / dur)
        clear &= off >= EXCLUDE_BINS / dur  # fitted, a drive leaves the residual empty about it
        _, mirror = _images(design, fam.frequency, 0.0)  # and about its mirror, which a block's 30 Hz can reach
        clear &= np.abs(nu - mirror) >= EXCLUDE_BINS / dur
    near &= np.abs(nu) <= 0.45 * rate  # beyond, the series folds
    for f in known:  # a line's own sidelobes are not lines, about either of its images
        for image in _images(design, f, 0.1):
            clear &= np.abs(nu - image) > 2 * EXCLUDE_BINS / dur
    return near & clear


def _strongest_line(stats: _Stats, r: np.ndarray, known: list[float]) -> tuple[float, float] | None:
    """The strongest line (its z score and frequency, Hz) about the drives in the residual's
    segment sums ``r`` once the ``known`` lines are subtracted, or None when none stands
    ``DETECT_Z`` sd above the noise."""
    dur, fc, L, sf = stats.design.duration, stats.design.centre, stats.design.segment, stats.design.sfreq
    tc = (np.arange(r.shape[1]) * L + (L - 1) / 2) / sf
    if known:
        # a real line at f is also at -f, -fc - f from the centre, which the segment sums
        # alias into the band: subtract both, with the design's own segment sums, since the
        # fit that left it out took up part of it in the drives' columns, whose remainder
        # would stand beside the drive as lines of their own
        E = np.exp(2j * np.pi * np.outer(tc, [x for f in known for x in (f - fc, -fc - f)]))
        basis, _ = np.linalg.qr(np.concatenate([E, _design_segments(stats.design)[0].T], axis=1))
        r = r - (r @ basis.conj()) @ basis.T
    else:
        basis = None
    # half-bin grid or finer, refined after; of primes 2, 3 and 5 (924 = 4 x 3 x 7 x 11 costs 1.25x 960)
    nu = np.fft.fftfreq(scipy.fft.next_fast_len(2 * r.shape[1], real=True), L / sf)
    bins = np.flatnonzero(_search_bins(stats.design, nu, known))
    if not bins.size:
        return None
    bins = bins[np.argsort(nu[bins])]  # in frequency, for the local levels
    # along each channel's row, in single precision: a peak 12 sd above the noise does not need
    # 16 digits (float32 samples' residual is complex64 already)
    R = np.take(scipy.fft.fft(r.astype(np.complex64, copy=False), n=nu.size, axis=-1), bins, axis=1)
    P = R.real**2 + R.imag**2  # channel-major, for the block medians
    level = _local_level(P, 2 * int(np.ceil(dur)), fc + nu[bins])  # blocks of ~1 Hz
    # never below the noise floor: the residual of exact data is rounding, whose peaks are not lines
    floor = r.shape[1] * L * (NOISE_FLOOR * (stats.hi - stats.lo)) ** 2
    level = np.maximum(level, np.maximum(floor, 1e-300)[:, None])
    power = np.sum(P / level, axis=0)
    i = int(np.argmax(power))
    z = (power[i] - P.shape[0]) / np.sqrt(P.shape[0])
    if z < DETECT_Z:
        return None
    return float(z), _line_frequency(stats.design, r, tc, nu[bins][i], level[:, i], basis)


def _local_level(P: np.ndarray, width: int, freqs: np.ndarray) -> np.ndarray:
    """Each channel's noise power at each frequency ``freqs`` (Hz, ascending, positive): the
    median over blocks of ``width`` bins, interpolated between the blocks' middles in log power
    against log frequency.

    Local, so that 1/f noise rising towards low frequencies is not taken for
    lines, and interpolated, so that the lowest bins of a block on a 1/f slope
    are not judged against the block's middle (306 channels summed made them a
    line 20 sd high); the median of an exponential is ln 2 times its mean.
    """
    n = P.shape[1]
    whole = max(n // width, 1) - 1  # blocks of exactly ``width``; the last takes the remainder
    medians = [_median_last(P[:, whole * width :])[:, None]]
    if whole:
        medians.insert(0, _median_last(P[:, : whole * width].reshape(P.shape[0], whole, width)))
    log_level = np.log(np.maximum(np.concatenate(medians, axis=1) / np.log(2), 1e-300))
    log_f = np.log(freqs)
    middles = np.append(log_f[: whole * width].reshape(whole, width).mean(axis=1), log_f[whole * width :].mean())
    if middles.size == 1:
        return np.repeat(np.exp(log_level), n, axis=1)
    upper = np.clip(np.searchsorted(middles, log_f), 1, middles.size - 1)
    w = np.clip((log_f - middles[upper - 1]) / (middles[upper] - middles[upper - 1]), 0.0, 1.0)
    weights = np.zeros((middles.size, n))  # the interpolation as one product: a gather of every bin costs 3x
    weights[upper - 1, np.arange(n)], weights[upper, np.arange(n)] = 1 - w, w
    return np.exp(log_level @ weights)


def _median_last(x: np.ndarray) -> np.ndarray:
    """``np.median(x, axis=-1)``: rows of up to 64, and float32 rows, sorted (a 306 x 15 x 20 sort
    costs 0.6x a partition and the max below it, numpy's vectorised float32 sort of 306 x 452
    0.6x), longer float64 ones by one partition about the middle, its lower neighbour the
    largest below it (a partition about two indices costs 4-5x one; measured)."""
    n = x.shape[-1]
    if n <= 64 or x.dtype == np.float32:
        p = np.sort(x, axis=-1)
        lower = p[..., (n - 1) // 2]
    else:
        p = np.partition(x, n // 2, axis=-1)
        lower = p[..., n // 2] if n % 2 else p[..., : n // 2].max(axis=-1)
    return 0.5 * (lower + p[..., n // 2])


def _line_frequency(design: _Design, r, tc, nu0: float, level, basis=None) -> float:
    """The frequency (Hz) of the real line whose image stands at ``nu0`` (Hz) from the centre
    in the segment sums ``r``, refined to where it explains most of them.

    A line ``a cos(2 pi g t + phi)`` stands at ``g - fc`` and, mirrored, at ``-g - fc``, each
    through the segment kernel's gain there, and the segment rate ``R`` aliases both: the peak
    may be the line ``fc + nu0 + m R`` or the mirror of one at ``m R - fc - nu0``. Fitted with
    one real amplitude and phase per channel, and the two images in their fixed ratio, the line
    itself explains the sums best (a 25 Hz line beside drives at 6-10.5 Hz once came out as its
    mirror's image at 16.67 Hz). ``basis`` (orthonormal columns) is what was projected out of
    ``r`` before, and is projected out of each candidate too, so that they compete fairly.
    """
    fc, sf, dur = design.centre, design.sfreq, design.duration
    rate, low = sf / design.segment, MIN_LINE_CYCLES / dur
    stacked = np.concatenate([r.real, r.imag], axis=1)  # the two coefficients per channel are real

    def image(offset):
        return _kernel_gain(design, offset) * np.exp(2j * np.pi * offset * tc)

    def explained(g):
        direct, mirror = image(g - fc), image(-g - fc)
        V = np.stack([direct + mirror, 1j * (direct - mirror)], axis=1)
        if basis is not None:
            V = V - basis @ (basis.conj().T @ V)
        Q, _ = np.linalg.qr(np.concatenate([V.real, V.imag]))
        return float(np.sum((stacked @ Q) ** 2 / level[:, None]))

    folds = range(-int(sf / 2 / rate) - 2, int(sf / 2 / rate) + 3)
    candidates = [g for m in folds for g in (fc + nu0 + m * rate, m * rate - fc - nu0) if low <= g <= sf / 2 - low]
    g0 = max(candidates, key=explained)
    bounds = (g0 - 0.5 / dur, g0 + 0.5 / dur)
    return float(scipy.optimize.minimize_scalar(lambda g: -explained(g), bounds=bounds, method="bounded", options={"xatol": 1e-7}).x)


def _drive_amplitudes(Ainv, beta, noise, phase_given):
    """Per drive, its amplitude along its phase (n_drives, n_channels), its sd per unit noise
    (n_drives,) and its phase correction (rad, n_drives); ``Ainv`` is the inverse of the reduced
    normal matrix, ``noise`` (n_drives, n_channels), ``phase_given`` (n_drives,) bool. Every
    drive's 2 x 2 problems in one batched call: one drive at a time, a 31-drive block's took
    4.1 ms, at once 0.9 (cProfile).

    Every drive's phase is measured, one for all channels: the generalised
    eigenvector of the weighted scatter of its (sin, cos) components. A given
    phase fixes its sign alone: of the two measured phases pi apart, the one
    nearest it. Taken as true, a phase the recording does not have reads each
    amplitude times the cosine of the difference: a recording that starts 1 ms
    after its drive turns an 84 Hz drive by 0.53 rad, and a block's phases so
    given moved every gain by 8% (794 sd) through the intensities' gauge, every
    gate passed.
    """
    n_d = noise.shape[0]
    pairs = 2 * np.arange(n_d)[:, None] + np.arange(2)
    Cinv = np.linalg.inv(Ainv[pairs[:, :, None], pairs[:, None, :]])  # (n_drives, 2, 2)
    ab = beta[: 2 * n_d].reshape(n_d, 2, -1).transpose(0, 2, 1)  # (n_drives, n_ch, 2): sin and cos components
    # through the Cholesky factor of Cinv, as LAPACK's sygvd takes it
    w = 1.0 / np.maximum(noise, np.maximum(noise.max(axis=1, keepdims=True) * 1e-6, 1e-300)) ** 2
    Zw = ab @ Cinv
    scatter = (Zw * w[:, :, None]).transpose(0, 2, 1) @ Zw
    inv_factor = np.linalg.inv(np.linalg.cholesky(Cinv))
    _, vecs = np.linalg.eigh(inv_factor @ scatter @ inv_factor.transpose(0, 2, 1))
    top = (inv_factor.transpose(0, 2, 1) @ vecs[:, :, -1:])[:, :, 0]
    delta = np.arctan2(top[:, 1], top[:, 0])
    given = np.asarray(phase_given, bool)
    delta[given] -= np.pi * np.round(delta[given] / np.pi)
    u = np.stack([np.cos(delta), np.sin(delta)], axis=1)[:, :, None]  # (n_drives, 2, 1)
    info = (u.transpose(0, 2, 1) @ Cinv @ u)[:, 0, 0]
    return (ab @ Cinv @ u)[:, :, 0] / info[:, None], 1.0 / np.sqrt(info), delta


def _steps(stats: _Stats, fit: _Fit):
    """Largest step in the residual's segment means, and a robust noise, both per sample (T).

    Second differences of the means of L-sample segments: they see a flux jump
    J as a step of at least ``J / 2`` and are blind to the slow trend a jump
    leaves after the drift is fitted, and to 1/f noise. For white noise of sd
    sigma they have sd ``sigma sqrt(6 / L)``; scaled by ``sqrt(L / 3)`` they
    compare with the robust noise as a sample step once did (a ratio of about
    5 for noise alone). The robust noise is the median of their squares, blind
    to the few a jump or a spike falls in. Computed from the segment sums,
    without a pass over the data: the sums' second differences less the fit's,
    which are linear in the design's (:func:`_design_steps`).
    """
    L, plain = stats.design.segment, stats.plain
    if plain.shape[1] < 4:
        return None, None
    d2 = _second_differences(plain)  # L times the means'
    d2 -= fit.fitted(_design_steps(stats.design, plain.dtype))  # in the sums' precision: DC and drift have none
    largest = np.maximum(d2.max(axis=1), -d2.min(axis=1)) / L
    robust = np.sqrt(_median_last(np.square(d2, out=d2)) / (CHI2_1_MEDIAN * 6 * L))
    return largest * np.sqrt(L / 3), robust


@functools.lru_cache(maxsize=8)
def _design_steps(design: _Design, dtype) -> np.ndarray:
    """The second differences of the design's plain segment sums, (n_columns, n_segments - 2), in
    ``dtype`` (read-only). DC's and drift's are zero: every segment holds L samples."""
    _, P = _design_segments(design)
    D2 = np.ascontiguousarray(_second_differences(P), dtype=dtype)
    D2.flags.writeable = False
    return D2


def _second_differences(a: np.ndarray) -> np.ndarray:
    """``a[:, 2:] - 2 a[:, 1:-1] + a[:, :-2]``, along each row, with one temporary."""
    d2 = a[:, 2:] - a[:, 1:-1]
    d2 -= a[:, 1:-1]
    d2 += a[:, :-2]
    return d2


# --------------------------------------------------------------------------
# One recording


def _check(shape, sfreq, drives):
    if len(shape) != 2:
        raise ValueError(f"a recording must be (n_channels, n_times); got shape {tuple(shape)}")
    n_times = shape[1]
    for f, _ in drives:
        if not 0 < f < sfreq / 2:
            raise ValueError(f"drive frequency {f} Hz must lie in (0, {sfreq / 2}) Hz")
        cycles = n_times / sfreq * f
        if cycles < MIN_CYCLES:
            raise ValueError(
                f"a recording of {n_times} samples at {sfreq} Hz holds {cycles:.3g} cycles of the {f} Hz drive; "
                f"at least {MIN_CYCLES} are needed to tell the drive from offset and drift"
            )
    duration = n_times / sfreq
    if duration * 0.8 * SEGMENT_BAND < EXCLUDE_BINS + 1:
        raise ValueError(
            f"a recording of {duration:.3g} s is too short to measure the noise about the drive; "
            f"need at least {(EXCLUDE_BINS + 1) / (0.8 * SEGMENT_BAND):.2g} s"
        )


def _first_design(shape, sfreq, drives, line_frequencies, chunk_samples) -> _Design:
    """The design of a recording's first pass: drives, DC and drift, line harmonics."""
    _check(shape, sfreq, drives)
    n_times = shape[1]
    lines = _line_harmonics(sfreq, n_times / sfreq, [f for f, _ in drives], line_frequencies)
    design = _make_design(sfreq, n_times, drives, lines, chunk_samples)
    if n_times < 2 * design.n_columns:
        raise ValueError(f"a recording of {n_times} samples is too short; need at least {2 * design.n_columns}")
    return design


def _design_lines(design: _Design) -> list[float]:
    return [fam.frequency for fam in design.families[len(design.drives) + 1 :]]


def _lines_found(stats: _Stats, harmonics) -> list[float]:
    """Narrowband lines near the drives that the design does not hold, from the statistics alone."""
    # every column free: the drive's degree-3 family absorbs any clock offset, so that what it
    # leaves near the drive is not taken for a line
    found = _narrowband_lines(stats, stats.free_fit)
    # a line on a drive or on a family already held would make the design singular
    held = list(harmonics) + [fam.frequency for fam in stats.design.drives]
    out: list[float] = []
    for g in found:
        if all(abs(g - f) > EXCLUDE_BINS / stats.design.duration for f in held + out):
            out.append(g)
    return out


def _with_lines(design: _Design, found) -> _Design:
    drives = [(fam.frequency, fam.phase) for fam in design.drives]
    return _make_design(design.sfreq, design.n_times, drives, _design_lines(design) + list(found), design.chunk)


def _accumulate_recording(data, sfreq, drives, line_frequencies, chunk_samples) -> _Stats:
    """The linear statistics of one recording; accumulated again with any narrowband line found.

    ``data`` is the samples, or :class:`RecordingStatistics`: used when they
    were computed for this design, else their ``samples`` are demodulated.
    """
    if isinstance(data, RecordingStatistics):
        if data.matches(sfreq, drives, line_frequencies) and not data.pending_lines:
            return data._stats
        if data.samples is None:
            raise ValueError(f"its statistics were computed for another design ({data.describe()}) and its samples are not at hand")
        data = data.samples
    design = _first_design(data.shape, sfreq, drives, line_frequencies, chunk_samples)
    stats = _accumulate(data, design)
    found = _lines_found(stats, _design_lines(design))
    return _accumulate(data, _with_lines(design, found)) if found else stats


# --------------------------------------------------------------------------
# The statistics as a public object: accumulated as a recording streams in, stored, solved from

STATISTICS_VERSION = 5  # of the statistics and their file; a file of another version is not read (5: the line search reaches 30 Hz about a block's drives)


def _drive_key(drives) -> tuple:
    return tuple((float(f), float(p)) for f, p in drives)


@dataclass(frozen=True, eq=False)
class RecordingStatistics:
    """The lock-in's sufficient statistics of one recording, for one design.

    Everything the lock-in needs after its pass over the samples: the normal
    equations, the segment sums at the middle drive (every drive's residual spectrum on the
    fixed grid of 1/T), the range. :func:`lock_in_session` takes it in place
    of a recording's samples. Made by :class:`Accumulator` or
    :func:`recording_statistics`; written and read by :meth:`save` and
    :meth:`load`.

    Attributes
    ----------
    sfreq : float
        Sampling frequency (Hz).
    drives : tuple of (float, float)
        The design's drives: frequency (Hz) and the phase (rad) of the reference.
    line_frequencies : tuple of float
        Line frequencies (Hz) whose harmonics the design holds.
    dtype : str
        The samples' dtype, ``"float32"`` or ``"float64"``.
    pending_lines : tuple of float
        Narrowband lines (Hz) found that the design does not yet hold; while
        any is pending, the statistics need one more pass over the samples
        (:meth:`completed`).
    line_frequency : float | None
        A FIF file's ``info["line_freq"]`` (Hz), for the session's lock-in.
    samples : array-like | None
        The recording itself, demodulated instead when the session's design
        is not the one the statistics were computed for.
    """

    sfreq: float
    drives: tuple
    line_frequencies: tuple
    dtype: str
    pending_lines: tuple
    _stats: _Stats
    line_frequency: float | None = None
    samples: object = None

    @property
    def shape(self) -> tuple[int, int]:
        """(n_channels, n_times) of the recording."""
        return (self._stats.XtY.shape[1], self._stats.design.n_times)

    @property
    def ndim(self) -> int:
        return 2

    @property
    def nbytes(self) -> int:
        """Bytes of the statistics' arrays, as :meth:`save` writes them."""
        st = self._stats
        return sum(a.nbytes for a in (st.XtY, st.Z, st.plain, st.lo, st.hi, st.ZF))

    def matches(self, sfreq, drives, line_frequencies) -> bool:
        """Whether these statistics were computed for this design."""
        return (float(sfreq), _drive_key(drives), tuple(map(float, line_frequencies))) == (self.sfreq, self.drives, self.line_frequencies)

    def describe(self) -> str:
        drives = ", ".join(f"{f:g} Hz" for f, _ in self.drives)
        return f"sfreq {self.sfreq:g} Hz, drives {drives}, lines {', '.join(f'{f:g}' for f in self.line_frequencies)} Hz"

    @_one_blas_thread
    def completed(self, samples) -> RecordingStatistics:
        """The statistics with every narrowband line found in their design: one more pass over ``samples`` if any is pending."""
        if not self.pending_lines:
            return self
        stats = _accumulate(samples, _with_lines(self._stats.design, self.pending_lines))
        return replace(self, pending_lines=(), _stats=stats)

    def save(self, path) -> None:
        """Write the statistics as an ``.npz`` (no pickles), with their version and design, to a path or an open binary file."""
        st = self._stats
        meta = {
            "version": STATISTICS_VERSION, "sfreq": self.sfreq, "n_times": st.design.n_times, "chunk": st.design.chunk,
            "drives": self.drives, "line_frequencies": self.line_frequencies, "design_lines": _design_lines(st.design),
            "dtype": self.dtype, "pending_lines": self.pending_lines, "line_frequency": self.line_frequency,
        }
        arrays = {"meta": np.array(json.dumps(meta)), "XtY": st.XtY, "Z": st.Z, "plain": st.plain, "ZF": st.ZF, "lo": st.lo, "hi": st.hi}
        if hasattr(path, "write"):  # an open binary file
            np.savez(path, **arrays)
            return
        with open(path, "wb") as f:
            np.savez(f, **arrays)

    @classmethod
    def load(cls, path, *, samples=None) -> RecordingStatistics:
        """Read statistics written by :meth:`save`; ValueError for another version or a damaged file."""
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(str(f["meta"]))
            if meta.get("version") != STATISTICS_VERSION:
                raise ValueError(f"statistics of version {meta.get('version')!r}; this lock-in reads version {STATISTICS_VERSION}")
            drives = _drive_key(meta["drives"])
            design = _make_design(meta["sfreq"], meta["n_times"], drives, meta["design_lines"], meta["chunk"])
            dtype = np.dtype(meta["dtype"])
            arrays = {k: f[k] for k in ("XtY", "Z", "plain", "ZF", "lo", "hi")}
        n_ch = arrays["XtY"].shape[-1]
        n_seg, n_band = design.n_times // design.segment, _band_grid(design)[1].size
        fits = arrays["Z"].shape == arrays["plain"].shape == (n_ch, n_seg) and arrays["ZF"].shape == (n_ch, n_band)
        if arrays["XtY"].shape != (design.n_columns, n_ch) or not fits:
            raise ValueError("the statistics' arrays do not fit their design; the file is damaged")
        stats = _Stats(design, _design_gram(design, dtype), *(arrays[k] for k in ("XtY", "Z", "plain", "lo", "hi", "ZF")))
        return cls(
            float(meta["sfreq"]), drives, tuple(meta["line_frequencies"]), dtype.name, tuple(meta["pending_lines"]),
            stats, meta["line_frequency"], samples,
        )


class Accumulator:
    """The lock-in's statistics of one recording, summed as its samples arrive.

    Parameters
    ----------
    sfreq : float
        Sampling frequency (Hz).
    n_channels, n_times : int
        The recording's shape, known before its samples (an ``.npy`` header).
    drives : sequence of (float, float)
        Drive frequency (Hz) and reference phase (rad) of every coil the
        recording drives.
    line_frequencies : sequence of float
        Line frequencies (Hz) whose harmonics the design holds.
    dtype : str
        The samples' dtype, ``"float32"`` or ``"float64"``.
    line_frequency : float | None
        A FIF file's ``info["line_freq"]`` (Hz), kept with the statistics.

    Notes
    -----
    Feed the samples either in time order, every channel at once
    (:meth:`update`, any number of samples a call), or channel by channel,
    whole rows (:meth:`update_channels`: a C-order ``.npy`` arrives so),
    not both. :meth:`finish` then searches the statistics for narrowband lines;
    one found is left in ``pending_lines`` for :meth:`RecordingStatistics.completed`.
    """

    def __init__(self, sfreq, n_channels, n_times, drives, *, line_frequencies=LINE_FREQUENCIES,
                 dtype="float32", line_frequency=None, chunk_samples=CHUNK_SAMPLES) -> None:
        self._design = _first_design((int(n_channels), int(n_times)), float(sfreq), list(drives), line_frequencies, chunk_samples)
        self._key = (float(sfreq), _drive_key(drives), tuple(map(float, line_frequencies)))
        self._dtype, self._n_channels, self._line_frequency = np.dtype(dtype).name, int(n_channels), line_frequency
        self._pass: _Pass | None = None  # time order
        self._buffer, self._filled, self._start = None, 0, 0
        self._groups: list[_Stats] = []  # channel order
        self._rows = 0

    @_one_blas_thread
    def update(self, chunk) -> None:
        """The next samples in time, (n_channels, n), every channel."""
        chunk = np.asarray(chunk)
        if self._groups or chunk.ndim != 2 or chunk.shape[0] != self._n_channels:
            raise ValueError(f"update takes (n_channels={self._n_channels}, n) samples in time order, not mixed with update_channels")
        design = self._design
        if self._pass is None:
            self._pass = _Pass(design, self._n_channels, self._dtype)
            self._buffer = np.empty((self._n_channels, design.chunk), self._pass.dtype)
        at = 0
        while at < chunk.shape[1]:
            room = min(design.chunk, design.n_times - self._start) - self._filled
            if room <= 0:
                raise ValueError(f"more samples than the {design.n_times} the recording declares")
            take = min(room, chunk.shape[1] - at)
            self._buffer[:, self._filled : self._filled + take] = chunk[:, at : at + take]
            self._filled, at = self._filled + take, at + take
            if take == room:
                self._pass.add(self._buffer[:, : self._filled], self._start)
                self._start, self._filled = self._start + self._filled, 0

    @_one_blas_thread
    def update_channels(self, rows) -> None:
        """The next channels, (k, n_times): whole rows, every sample."""
        rows = np.asarray(rows)
        if self._pass is not None or rows.ndim != 2 or rows.shape[1] != self._design.n_times:
            raise ValueError(f"update_channels takes whole rows (k, n_times={self._design.n_times}), not mixed with update")
        try:
            self._groups.append(_accumulate(rows.astype(self._dtype, copy=False), self._design))
        except NonFiniteSample as exc:
            raise NonFiniteSample(self._rows + exc.channel, exc.sample) from None
        self._rows += rows.shape[0]

    @_one_blas_thread
    def finish(self) -> RecordingStatistics:
        """The statistics; ValueError when fewer samples arrived than the recording declares."""
        if self._pass is not None and self._start == self._design.n_times:
            stats = self._pass.stats()
        elif self._groups and self._rows == self._n_channels:
            g = self._groups
            stats = replace(
                g[0], XtY=np.concatenate([s.XtY for s in g], axis=1), Z=np.concatenate([s.Z for s in g]),
                plain=np.concatenate([s.plain for s in g]),
                lo=np.concatenate([s.lo for s in g]), hi=np.concatenate([s.hi for s in g]),
                ZF=np.concatenate([s.ZF for s in g]),
            )
        else:
            raise ValueError("the recording is incomplete: not every sample of every channel arrived")
        pending = tuple(_lines_found(stats, _design_lines(self._design)))
        return RecordingStatistics(*self._key, self._dtype, pending, stats, self._line_frequency)


def recording_drives(session: Session, index: int) -> list[tuple[float, float]]:
    """The drives of a session's recording ``index`` (coil by coil, a coil; else a block): pairs of
    frequency (Hz) and reference phase (rad), 0 where the phase is to be estimated."""
    if not session.multiplexed:
        return [(float(session.drive_frequency), float(session.drive_phase or 0.0))]
    return _block_drives(session.blocks[index])


def _block_drives(block: Block) -> list[tuple[float, float]]:
    """A block's (frequency Hz, reference phase rad) per coil, 0 where the phase is to be estimated."""
    return [(float(f), float(p)) for f, p in zip(block.frequencies, block.phases or [0.0] * len(block.coils))]


def session_line_frequencies(session: Session, file_line: float | None = None) -> tuple[float, ...]:
    """The line frequencies (Hz) a session's lock-in holds: 50 and 60 Hz, and the session's own or,
    when it names none, a FIF file's ``info["line_freq"]``."""
    line = session.line_frequency if session.line_frequency is not None else file_line
    return tuple(dict.fromkeys(LINE_FREQUENCIES + ((float(line),) if line else ())))


@_one_blas_thread
def recording_statistics(data, sfreq, drives, *, line_frequencies=LINE_FREQUENCIES, line_frequency=None,
                         chunk_samples=CHUNK_SAMPLES) -> RecordingStatistics:
    """The statistics of a whole recording at hand, (n_channels, n_times), with any narrowband line in their design."""
    stats = _accumulate_recording(data, float(sfreq), list(drives), tuple(line_frequencies), chunk_samples)
    dtype = "float32" if np.dtype(data.dtype) == np.float32 else "float64"
    return RecordingStatistics(float(sfreq), _drive_key(drives), tuple(map(float, line_frequencies)), dtype, (), stats, line_frequency)


def _solve_recording(stats: _Stats, fit: _Fit, offset: float, phases, noise: _Noise | None = None) -> list[LockIn]:
    """Per drive of one recording, from its statistics and their reduced ``fit`` at ``offset``
    alone: amplitudes, noise (its own band's unless ``noise`` is given), steps."""
    design, beta = stats.design, fit.beta
    Ainv = scipy.linalg.cho_solve(fit.cho, np.eye(beta.shape[0]))  # once: every drive and line reads it
    floor = NOISE_FLOOR * (stats.hi - stats.lo)
    max_step, robust = _steps(stats, fit)
    noise = _band_noise(stats, fit, _design_lines(design)) if noise is None else noise
    levels = [np.maximum(n, floor) for n in noise.levels]
    # the recording's lines, judged against the noise at its first drive: one verdict for every drive
    lines = tuple(_removed_lines(stats, fit, Ainv, levels[0]))
    amplitudes, unit_sds, deltas = _drive_amplitudes(Ainv, beta, np.stack(levels), [p is not None for p in phases])
    changes = _envelope_changes(stats, offset, np.stack(levels))
    return [
        LockIn(
            amplitude=amplitude,
            sigma=level * unit_sd,
            noise=level,
            robust_noise=np.maximum(robust if robust is not None else level, floor),
            max_step=max_step if max_step is not None else np.zeros_like(level),
            peak_to_peak=stats.hi - stats.lo,
            phase=float(np.mod(fam.phase + delta, 2 * np.pi)),
            phase_estimated=phase is None,
            n_times=design.n_times,
            noise_dof=int(dof),
            frequency=fam.frequency * (1 + offset),
            lines=lines,
            envelope_change=float(change),
        )
        for fam, phase, level, dof, amplitude, unit_sd, delta, change in zip(
            design.drives, phases, levels, noise.dof, amplitudes, unit_sds, deltas, changes)
    ]


def _envelope_changes(stats: _Stats, offset: float, noise: np.ndarray) -> np.ndarray:
    """Per drive, :attr:`LockIn.envelope_change`, from the free fit: each drive's 8 coefficients
    against the steady drive at ``offset`` (its 2 columns of the drive transform), by generalised
    least squares in their covariance; ``noise`` (n_drives, n_channels) per sample (T).

    A drive that stops halfway through a block had its amplitude read as half, which its
    coil's intensity absorbed, and left its residual in the noise and steps of the channels
    near it: they were flagged noisy, the coil was not, and every gain moved 2% (43 sd)
    through the intensities' gauge.
    """
    design, w = stats.design, DRIVE_DEGREE + 1
    rows, C_inv = _family_information(design, stats.plain.dtype)
    T = _drive_blocks(design, offset)  # (n_drives, 8, 2)
    b = stats.free_fit.beta[rows]  # (n_drives, 8, n_channels)
    TC = T.transpose(0, 2, 1) @ C_inv
    steady = T @ np.linalg.solve(TC @ T, TC @ b)
    weights = np.divide(1.0, noise**2, out=np.zeros_like(noise), where=noise > 0)  # a flat channel says nothing

    def weighted_norm(x):  # per drive, sum over channels of w x' C_inv x: batched products, not a 4-operand einsum (5 ms)
        return np.sum(np.sum((C_inv @ x) * x, axis=1) * weights, axis=1)

    beyond, signal = weighted_norm(b - steady), weighted_norm(steady)
    n = noise.shape[1]
    dof = 2 * (w - 1) * n  # 6 a channel: the free family's 8 coefficients less the steady drive's 2
    z = (beyond - dof) / np.sqrt(2 * dof)
    return np.where(z > DETECT_Z, np.sqrt(beyond / np.maximum(signal, 1e-300)), 0.0)


@functools.lru_cache(maxsize=8)
def _family_information(design: _Design, dtype) -> tuple[np.ndarray, np.ndarray]:
    """Each drive family's columns (n_drives, 8) and the inverse of its coefficients' covariance
    per unit noise (n_drives, 8, 8), read-only: once per design, not per recording."""
    w = DRIVE_DEGREE + 1
    rows = 2 * w * np.arange(len(design.drives))[:, None] + np.arange(2 * w)
    C_inv = np.linalg.inv(_design_gram_inverse(design, dtype)[rows[:, :, None], rows[:, None, :]])
    for a in (rows, C_inv):
        a.flags.writeable = False
    return rows, C_inv


@functools.lru_cache(maxsize=8)
def _design_harmonics(design: _Design) -> frozenset:
    """The mains harmonics a design's lines are judged as: once per design, not once per drive."""
    return frozenset(_line_harmonics(design.sfreq, design.duration, [f.frequency for f in design.drives], LINE_FREQUENCIES))


def _removed_lines(stats: _Stats, fit: _Fit, Ainv, noise) -> list[RemovedLine]:
    """The lines of the design that the exact fit finds ``DETECT_Z`` sd above the noise.

    A harmonic is judged against the noise at the drive; a narrowband line,
    which the segment search proposed, against the noise within 1 Hz of
    itself, so that a 1/f slope below the drive is not taken for a line.
    """
    design = stats.design
    f0 = design.drives[0].frequency
    lines = _design_lines(design)
    harmonics = _design_harmonics(design)
    floor = np.maximum(NOISE_FLOOR * (stats.hi - stats.lo), 1e-150)
    col = 2 * len(design.drives) + 2  # the reduced drives' columns, then DC and drift, then the lines'
    b = fit.beta[col:].reshape(len(lines), 2, fit.beta.shape[1])  # per line, its (sin, cos) coefficients
    var = np.diag(Ainv)[col:].reshape(len(lines), 2)  # and their variance per unit noise^2

    def chi2(level, which):
        ok = level > 0  # a flat channel says nothing about a line
        w = np.where(ok, 1 / np.where(ok, level, 1.0) ** 2, 0.0)
        return np.sum(np.square(b[which]) @ w / var[which], axis=-1), max(int(ok.sum()), 1)

    at_drive, n_ch = chi2(noise, slice(None))  # every line against the noise at the drive: one product
    out = []
    for i, f in enumerate(lines):
        narrow = f not in harmonics
        x, n = (at_drive[i], n_ch)
        if narrow and abs(f - f0) < SEGMENT_BAND:
            x, n = chi2(np.maximum(_noise_near(stats, fit, lines, f - f0, 1.0), floor), i)
        if (x - 2 * n) / np.sqrt(4 * n) > DETECT_Z:
            amplitude = float(np.sqrt(np.mean(np.sum(b[i] ** 2, axis=0))))
            out.append(RemovedLine(frequency=f, amplitude=amplitude, kind="narrowband" if narrow else "line_harmonic"))
    return out


@_one_blas_thread
def lock_in(
    data,
    sfreq: float,
    frequency: float,
    phase: float | None = None,
    *,
    line_frequencies: Sequence[float] = LINE_FREQUENCIES,
    clock_offset: float | None = None,
    chunk_samples: int = CHUNK_SAMPLES,
) -> LockIn:
    """Demodulate one coil's recording.

    Parameters
    ----------
    data : array-like, shape (n_channels, n_times)
        Samples in tesla (T/m for planar gradiometers), float32 or float64;
        read in chunks, never copied whole.
    sfreq : float
        Sampling frequency (Hz).
    frequency : float
        Nominal drive frequency (Hz), below ``sfreq / 2``.
    phase : float | None
        Drive phase (rad) of the reference ``sin(2 pi f t + phase)``, which
        fixes the sign of the phase measured from the data; when None, the
        sign is left to :func:`megcal_core.initial`.
    line_frequencies : sequence of float
        Line frequencies (Hz) whose first harmonics are always in the
        regression; 50 and 60 Hz by default, both, since a lab may host an
        instrument on either supply.
    clock_offset : float | None
        Relative offset of the drive clock, ``f_true / f - 1``; None to fit it
        from this recording alone (a session fits one for all its recordings).
    chunk_samples : int
        Samples per chunk, rounded down to whole segments.

    Returns
    -------
    result : LockIn
    """
    drives = [(float(frequency), 0.0 if phase is None else float(phase))]
    stats = _accumulate_recording(data, sfreq, drives, tuple(line_frequencies), chunk_samples)
    if clock_offset is None:
        clock_offset, _ = _clock_offset([stats])
    return _solve_recording(stats, _reduced(stats, clock_offset), clock_offset, [phase])[0]


# --------------------------------------------------------------------------
# One session


@dataclass(frozen=True)
class SessionLockIn:
    """Lock-in of every recording of one session.

    Attributes
    ----------
    lockins : list of LockIn
        One per coil, in coil order; the coils of one block share their
        recording's diagnostics (noise per sample, steps, range).
    amplitudes, sigma : ndarray, shape (n_channels, n_coils)
        Amplitudes and their standard errors (T).
    summary : LockInSummary
        What was measured about the lab, for the document.
    """

    lockins: list[LockIn]
    amplitudes: np.ndarray
    sigma: np.ndarray
    summary: LockInSummary


def _line_source(session: Session, recordings) -> tuple[float | None, str]:
    if session.line_frequency is not None:
        return float(session.line_frequency), "given"
    from_files = {getattr(r, "line_frequency", None) for r in recordings} - {None}
    if len(from_files) == 1:
        return float(from_files.pop()), "fif"
    return None, "none"


def _summarise(session: Session, line, source, blocks, recorded, offset, offset_sd) -> LockInSummary:
    """The lines removed (merged over recordings), how the session was driven, and, when no
    line frequency was given, the detected one.

    ``recorded`` holds, per recording, its number of samples and the lines its exact fit found.
    """
    merged: dict[float, list[RemovedLine]] = {}
    resolution = EXCLUDE_BINS * session.sfreq / max(n for n, _ in recorded)
    for _, found in recorded:
        for ln in found:
            key = next((k for k in merged if abs(k - ln.frequency) < resolution), ln.frequency)
            merged.setdefault(key, []).append(ln)
    lines = [
        RemovedLine(frequency=float(np.median([x.frequency for x in group])), amplitude=float(np.median([x.amplitude for x in group])), kind=group[0].kind)
        for group in merged.values()
        if len(group) * 2 > len(recorded)  # stationary: seen in most recordings, not in one by chance
    ]
    lines.sort(key=lambda x: x.frequency)
    if source == "none":
        strength = {f: sum(x.amplitude for x in lines if x.kind == "line_harmonic" and _is_harmonic(x.frequency, f)) for f in LINE_FREQUENCIES}
        best = max(strength, key=strength.get)
        if strength[best] > 0:
            line, source = best, "detected"
    driven = [
        DrivenBlock(coils=b.coils, frequencies=b.frequencies, duration=n / session.sfreq, phases_estimated=b.phases is None)
        for b, (n, _) in zip(blocks, recorded)
    ]
    return LockInSummary(
        line_frequency=line,
        line_frequency_source=source,
        lines_removed=lines,
        drive_frequency=None if session.multiplexed else session.drive_frequency * (1 + offset),
        drive_clock_offset=offset,
        drive_clock_offset_sd=offset_sd if np.isfinite(offset_sd) else None,
        noise_band=_noise_band(max(n for n, _ in recorded) / session.sfreq),
        blocks=driven,
    )


def _is_harmonic(f: float, base: float) -> bool:
    h = round(f / base)
    return h >= 1 and abs(f - h * base) < 1e-6 * f


def _session_blocks(session: Session, n_recordings: int) -> list[Block]:
    """The blocks the recordings follow: the session's own, or one coil each, coil by coil."""
    blocks = session.blocks if session.multiplexed else session.design(n_recordings)
    if len(blocks) != n_recordings:
        raise SessionError(f"{n_recordings} recordings for a session of {len(blocks)} blocks; expected one recording per block")
    return list(blocks)


def _check_recording(session: Session, b: int, block: Block, data, n_channels) -> None:
    """Refuse a recording of the wrong shape, or one too short to resolve its block's frequencies."""
    what = recording_label(session, b)
    if data.ndim != 2 or data.shape[0] != n_channels:
        raise SessionError(f"{what}: recording of shape {data.shape}; expected ({n_channels}, n_times)")
    try:
        # the design is judged by the recording's own length, whatever duration it planned
        check_resolved(block.frequencies, data.shape[1] / session.sfreq, what=what)
    except ValueError as exc:
        raise SessionError(f"{what}: {exc}") from None


def _block_stats(session: Session, b: int, block: Block, data, channel_names, line_frequencies) -> _Stats:
    """One recording's statistics, every refusal a SessionError naming the recording."""
    what = recording_label(session, b)
    try:
        return _accumulate_recording(data, session.sfreq, _block_drives(block), line_frequencies, CHUNK_SAMPLES)
    except NonFiniteSample as exc:
        name = f"{channel_names[exc.channel]} (index {exc.channel})" if channel_names is not None else f"index {exc.channel}"
        raise SessionError(f"{what}: non-finite sample in channel {name} at sample {exc.sample}") from None
    except ValueError as exc:
        raise SessionError(f"{what}: {exc}") from None


@_one_blas_thread
def lock_in_session(
    session: Session,
    recordings: Sequence,
    *,
    n_channels: int,
    channel_names: Sequence[str] | None = None,
    progress: Callable[[float], None] | None = None,
) -> SessionLockIn:
    """Demodulate every recording of a session, with one drive clock offset for all.

    Each recording is regressed on all of its block's drive frequencies at
    once, with DC, drift and the lab's lines; each coil's phase is measured,
    its sign fixed by the block's given phase or, when it gives none, left to
    :mod:`megcal_core.initial`. Each amplitude's sd comes from the noise at its own drive
    frequency.

    Parameters
    ----------
    session : Session
        Sampling and drive design (coil by coil or in blocks); ``line_frequency`` when given.
    recordings : sequence of array-like, shape (n_channels, n_times)
        One per block of the design (coil by coil: one per coil), in tesla.
        A recording with a ``line_frequency`` attribute (a FIF file's
        ``info["line_freq"]``) names the line frequency when the session does not.
    n_channels : int
        Channels of the device, checked against every recording.
    channel_names : sequence of str | None
        The device's channel names in recording order, to name a channel in
        an error; None to name it by index alone.
    progress : callable(fraction) | None
        Called after each recording's pass and after each recording's solve.

    Returns
    -------
    result : SessionLockIn
    """
    if channel_names is not None and len(channel_names) != n_channels:
        raise ValueError(f"{len(channel_names)} channel names for {n_channels} channels")
    blocks = _session_blocks(session, len(recordings))
    line, source = _line_source(session, recordings)
    line_frequencies = session_line_frequencies(session, line)
    for b, (block, data) in enumerate(zip(blocks, recordings)):  # every recording's shape before any pass
        _check_recording(session, b, block, data, n_channels)
        if line is not None:  # given or from the files: before any pass; a detected one after them
            _check_clear_of_mains(session, b, block, data.shape[1] / session.sfreq, line, source)
    all_stats = []
    report = progress or (lambda fraction: None)
    for b, (block, data) in enumerate(zip(blocks, recordings)):
        stats = _block_stats(session, b, block, data, channel_names, line_frequencies)
        all_stats.append(stats)
        report(0.5 * (b + 1) / len(recordings))
    offset, offset_sd = _clock_offset(all_stats)
    fits = [_reduced(stats, offset) for stats in all_stats]
    noise = _pooled_noise(all_stats, fits)
    by_coil: dict[int, LockIn] = {}
    for b, (block, stats, fit) in enumerate(zip(blocks, all_stats, fits)):
        phases = block.phases or [None] * len(block.coils)
        by_coil.update(zip(block.coils, _solve_recording(stats, fit, offset, phases, noise[b])))
        report(0.5 + 0.5 * (b + 1) / len(recordings))
    lockins = [by_coil[k] for k in sorted(by_coil)]
    recorded = [(s.design.n_times, by_coil[block.coils[0]].lines) for block, s in zip(blocks, all_stats)]
    amplitudes = np.stack([li.amplitude for li in lockins], axis=1)
    sigma = np.stack([li.sigma for li in lockins], axis=1)
    summary = _summarise(session, line, source, blocks, recorded, offset, offset_sd)
    if summary.line_frequency_source == "detected" and _mains_evident(summary):
        for b, (block, stats) in enumerate(zip(blocks, all_stats)):
            _check_clear_of_mains(session, b, block, stats.design.duration, summary.line_frequency, "detected")
    return SessionLockIn(lockins, amplitudes, sigma, summary)


_MAINS_SOURCES = {"given": "given by the session", "fif": "read from its files",
                  "detected": "detected in its recordings (give the session's line_frequency if the lab's is another)"}


def _check_clear_of_mains(session: Session, b: int, block: Block, duration: float, line: float, source: str) -> None:
    """Refuse a drive that a harmonic of the mains hides: the lock-in would read the mains as the
    coil's field (a 60 Hz drive in a 60 Hz lab came out 1,600 bounds off, every channel flagged,
    after 90 s of a fit that could not converge)."""
    try:
        check_clear_of_mains(block.frequencies, line, duration, what=recording_label(session, b))
    except ValueError as exc:
        raise SessionError(f"{exc}; the mains frequency was {_MAINS_SOURCES[source]}") from None


def _mains_evident(summary: LockInSummary) -> bool:
    """Whether the detected mains stands on two harmonics of its own, not shared with the other
    family (300 Hz is both's): one line at 100 Hz, a pump's, would otherwise name a 50 Hz mains
    in a 60 Hz lab and refuse a drive planned beside 150 Hz."""
    line = summary.line_frequency
    others = [f for f in LINE_FREQUENCIES if f != line]
    own = [ln for ln in summary.lines_removed if ln.kind == "line_harmonic" and _is_harmonic(ln.frequency, line)
           and not any(_is_harmonic(ln.frequency, f) for f in others)]
    return len(own) >= 2


def _pooled_noise(all_stats: Sequence[_Stats], fits: Sequence) -> list[_Noise]:
    """Per recording, each drive's noise at its frequency, pooled over the recordings that
    drive the same frequency, with the pooled degrees of freedom; ``fits`` are the
    recordings' :func:`_reduced` fits.

    A channel's noise is a property of the channel at that frequency, not of the coil
    driven; pooling gives its sd from every such recording's band instead of one's ~70
    degrees of freedom (coil by coil, from all of them). Each band leaves out the lines
    and every other drive of its recording, whose fitted sine and cosine empty the
    residual about them: the noise there would read low.
    """
    power: dict[float, list[np.ndarray]] = {}
    dof: dict[float, int] = {}
    per: list[list[float]] = []
    for stats, fit in zip(all_stats, fits):
        drives = [f.frequency for f in stats.design.drives]
        band = _band_noise(stats, fit, _design_lines(stats.design), others=True)
        for f, noise, n in zip(drives, band.levels, band.dof):
            if not np.all(np.isfinite(noise)):
                raise SessionError(
                    f"the noise at {f:g} Hz cannot be measured: the lines and the other drives of its recording "
                    f"leave no frequency within {_noise_band(stats.design.duration):.3g} Hz of it; plan the drive "
                    "frequencies further apart (megcal plan-drive) or record longer"
                )
            power.setdefault(f, []).append(noise**2)
            dof[f] = dof.get(f, 0) + int(n)
        per.append(drives)
    return [_Noise([np.sqrt(np.mean(power[f], axis=0)) for f in drives], np.array([dof[f] for f in drives])) for drives in per]
