"""Drive planning room: a block design for a session, and the accuracy it buys.

:func:`plan_drive` proposes the frequencies at which a calibrator's coils are
driven at once. They must stay apart from

- the line frequency and its harmonics (both the 50 Hz and the 60 Hz family
  when the line frequency is not given);
- each other: neighbours are ``RESOLVE_CYCLES`` cycles of the recording
  apart, the contract's resolving distance;
- each other's intermodulation products, which a nonlinearity anywhere in the
  chain (driver, SQUID electronics, ADC) puts at ``f_i + f_j``, ``|f_i - f_j|``
  and ``2 f_i`` (2nd order) and ``2 f_i +- f_j``, ``3 f_i``, ``f_i + f_j + f_k``
  (3rd order). Every frequency of a block lies within one octave ``[a, 2a)``,
  so that every sum and difference falls outside it; the one 3rd-order product
  that can fall inside, ``2 f_i - f_j``, hits a drive exactly when three of
  them are in arithmetic progression. On a grid of step ``delta`` (the
  resolving distance and half a cycle of the recording) the
  frequencies are ``a + delta * m * s`` with ``s`` the integers whose ternary
  digits are 0 or 1 (no three of them are in arithmetic progression), so that
  no product is nearer than ``delta`` to a drive;
- the 1/f corner below (the lowest frequency at least twice the corner: the
  noise power there is at most 1.5x the white level) and the acquisition's
  anti-alias filter above (at most ``sfreq / 4``, where the filters of MEG
  systems, at ``sfreq / 3`` or ``sfreq / 4``, are still flat).

:func:`expected_position_sd` turns a design into the position sd of a typical
sensor, from the Cramer-Rao bound of a nominal 306-channel helmet and the
31-coil calibrator of :mod:`megcal_core.simulate`, so that a lab can trade
session time for accuracy. Frequencies in Hz, durations in s, sd in m.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from .contract import RESOLVE_CYCLES, Block

ANTI_ALIAS_FRACTION = 0.25  # highest drive frequency, as a fraction of sfreq
CORNER_FACTOR = 2.0  # lowest drive frequency, in multiples of the 1/f corner
LINE_CLEARANCE = 2 * RESOLVE_CYCLES  # cycles of the recording between a drive and a line harmonic
LINE_FAMILIES = (50.0, 60.0)
NOMINAL_COILS = 32  # the vertices of simulate's dodecahedron and icosahedron
SPACING_MARGIN = 0.5  # cycles beyond the resolving distance: a rounded frequency must not fall short of it


def _ternary_set(n: int) -> list[int]:
    """The ``n`` smallest integers whose ternary digits are all 0 or 1: no three in arithmetic progression."""
    out, k = [], 0
    while len(out) < n:
        if "2" not in np.base_repr(k, 3):
            out.append(k)
        k += 1
    return out


def _clear_of_lines(f: float, lines, clearance: float) -> bool:
    return all(abs(f - h * base) >= clearance for base in lines for h in range(1, int(f / base) + 2))


def _block_frequencies(n: int, sfreq: float, duration: float, lines, corner: float) -> list[float]:
    """``n`` frequencies (Hz) in the lowest octave that holds them clear of every line and product."""
    delta = (RESOLVE_CYCLES + SPACING_MARGIN) / duration
    lo, hi = max(CORNER_FACTOR * corner, RESOLVE_CYCLES / duration), ANTI_ALIAS_FRACTION * sfreq
    clearance = LINE_CLEARANCE / duration
    spare = 0  # ternary points beyond n, that those near a line may be dropped
    while spare <= n:
        pattern = _ternary_set(n + spare)
        for start in itertools.count():
            a = lo + start * delta
            top = a + delta * pattern[-1]
            if top > hi:
                break
            picked = [a + delta * s for s in pattern if _clear_of_lines(a + delta * s, lines, clearance)][:n]
            if len(picked) == n and picked[-1] < 2 * a:
                return [round(f, 6) for f in picked]
        spare += 1
    raise ValueError(
        f"{n} drive frequencies do not fit between {lo:g} Hz (twice the 1/f corner) and {hi:g} Hz (sfreq / 4) "
        f"clear of the lines and of each other's intermodulation in a {duration:g} s recording; "
        "use more blocks or longer recordings"
    )


def plan_drive(
    n_coils: int,
    sfreq: float,
    duration: float,
    *,
    n_blocks: int = 1,
    line_frequency: float | None = None,
    corner: float = 3.0,
) -> list[Block]:
    """Propose a block design: ``n_blocks`` recordings of ``duration`` s driving every coil once.

    Parameters
    ----------
    n_coils : int
        Coils of the calibrator.
    sfreq : float
        Sampling frequency (Hz).
    duration : float
        Length of each block's recording (s).
    n_blocks : int
        Recordings to split the coils over; the blocks reuse one set of frequencies.
    line_frequency : float | None
        The lab's mains (Hz); None to keep clear of both the 50 and the 60 Hz families.
    corner : float
        The 1/f corner of the sensors' noise (Hz).

    Returns
    -------
    blocks : list of Block
        Coils in order, ``ceil(n_coils / n_blocks)`` or one fewer per block,
        without phases (estimated from the data).
    """
    if not (isinstance(n_coils, int) and n_coils >= 1 and isinstance(n_blocks, int) and 1 <= n_blocks <= n_coils):
        raise ValueError(f"need 1 <= n_blocks <= n_coils, both integers; got n_blocks={n_blocks!r}, n_coils={n_coils!r}")
    for name, value in (("sfreq", sfreq), ("duration", duration)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number; got {value!r}")
    if not (math.isfinite(corner) and corner >= 0):
        raise ValueError(f"corner must be a frequency >= 0 Hz; got {corner!r}")
    lines = LINE_FAMILIES if line_frequency is None else (float(line_frequency),)
    per = -(-n_coils // n_blocks)
    frequencies = _block_frequencies(per, sfreq, duration, lines, corner)
    groups = np.array_split(np.arange(n_coils), n_blocks)
    blocks = [Block(coils=g.tolist(), frequencies=frequencies[: len(g)], duration=duration) for g in groups]
    return blocks  # each Block checked its frequencies resolve in duration


def design_sigma(blocks, sfreq: float, noise) -> np.ndarray:
    """Standard errors (n_channels, n_coils) of every coil's amplitude under a block design.

    Each block's amplitudes are regressed jointly on its drives' sines and
    cosines with DC and drift, as the lock-in does; white ``noise`` per sample
    (T, shape (n_channels,)) then gives the sd from the diagonal of that
    regression's inverse Gram matrix. Phases are taken as known.
    """
    noise = np.asarray(noise, float)
    n_coils = sum(len(b.coils) for b in blocks)
    sigma = np.empty((noise.size, n_coils))
    for block in blocks:
        t = np.arange(int(round(block.duration * sfreq))) / sfreq
        phases = block.phases or [0.0] * len(block.coils)
        w = 2 * np.pi * np.asarray(block.frequencies)[:, None] * t + np.asarray(phases)[:, None]
        X = np.vstack([np.sin(w), np.cos(w), np.ones_like(t), t / t[-1]]).T
        unit = np.sqrt(np.diag(np.linalg.inv(X.T @ X))[: len(block.coils)])
        sigma[:, block.coils] = noise[:, None] * unit
    return sigma


def expected_position_sd(blocks, sfreq: float, *, noise: float = 1.1e-13) -> float:
    """The median position sd (m) of the sensors of a nominal helmet under ``blocks``.

    The helmet is :func:`megcal_core.simulate.simulate_session`'s 306 point
    magnetometers at their nominal geometry, with its 31-coil calibrator at
    the centre; ``noise`` is the white noise per sample (T; 1.1e-13 is
    5 fT/sqrt(Hz) at 1 kHz). The bound is the Cramer-Rao bound of
    :func:`megcal_core.metrics.cramer_rao`.
    """
    from .metrics import cramer_rao
    from .model import CalibratorModel
    from .simulate import simulate_session

    n_coils = sum(len(b.coils) for b in blocks)
    if n_coils > NOMINAL_COILS:
        raise ValueError(f"the nominal calibrator has {NOMINAL_COILS} coils; a design of {n_coils} has no expected sd")
    sim = simulate_session(306, noise=noise, sfreq=sfreq, n_coils=n_coils, displacement=0.0, angle_spread=0.0,
                           gain_spread=0.0, pose_offset=0.0, pose_angle=0.0, blocks=blocks)
    sigma = design_sigma(sim.design, sfreq, sim.noise)
    bound = cramer_rao(sim.truth, CalibratorModel.from_contract(sim.calibrator), sigma)
    return float(np.median(bound.position))
