"""Stage 2, initialise: each coil's dipole, the coils left out, the calibrator pose, the signs of an estimated phase.

Room of the house: the engine's first guess (the numerics live in :mod:`megcal_core.initial`).
"""

from __future__ import annotations

import collections
import itertools
from dataclasses import dataclass, replace

import numpy as np

from ..errors import SessionError
from ..initial import calibrator_pose, coil_sign_votes, fit_dipoles
from ..model import Geometry
from ..quality import coil_flags, misplaced_coils
from .prepare import Prepared


@dataclass(frozen=True)
class Initialised:
    """Where the fit starts.

    ``amplitudes`` have the sign of each coil resolved whose drive phase
    was estimated; ``start`` is the nominal sensors with the calibrator pose
    of the dipole fit and unit intensities.
    """

    amplitudes: np.ndarray
    start: Geometry
    coil_mask: np.ndarray
    coil_flags: tuple
    lockins: tuple


def initialise(prepared: Prepared) -> Initialised:
    """Fit each coil's dipole on a grid, flag dead, misplaced and reversed coils, pose the calibrator by Kabsch."""
    p = prepared
    M, S, mask = p.amplitudes, p.sigma, p.channel_mask
    # references sit 8-12 cm above the helmet: out of the helmet's sphere, where the grid is laid
    dipoles = fit_dipoles(p.scan, M, p.helmet_mask)
    changes = [li.envelope_change for li in p.lockins] if p.lockins else None
    flags = tuple(tuple(f) for f in coil_flags(M, S, dipoles.relative_residual, mask, p.options.limits, changes))
    coil_mask = np.array([not f for f in flags])
    _check_block_order(p, dipoles, coil_mask)
    for _ in range(2):  # once more posed without them: two swapped coils pull the pose by ~2 mm
        if coil_mask.sum() < 3:
            break
        misplaced = misplaced_coils(_places(p, dipoles, coil_mask), dipoles.positions, coil_mask, p.options.limits)
        if not misplaced:
            break
        flags = tuple(f + ((misplaced[k],) if k in misplaced else ()) for k, f in enumerate(flags))
        coil_mask[list(misplaced)] = False
    if coil_mask.sum() < 3:
        raise SessionError(f"only {int(coil_mask.sum())} usable coils; at least 3 are needed to fix the calibrator pose{_why(flags)}")
    start = Geometry(p.nominal, calibrator_pose(p.model, dipoles, coil_mask), np.ones(len(coil_mask)))
    votes = coil_sign_votes(p.scan.subset(mask), M[mask], S[mask], start.coil_centers(p.model), start.coil_moments(p.model))
    flags, coil_mask = _reversed_coils(flags, coil_mask, votes, p.phase_known, p.options.limits)
    signs = np.where(p.phase_known | (votes >= 0), 1.0, -1.0)  # a given phase fixes its coil's sign
    M = M * signs[None, :]
    lockins = tuple(li.flipped() if sign < 0 else li for li, sign in zip(p.lockins, signs))
    return Initialised(M, start, coil_mask, flags, lockins)


def _places(p: Prepared, dipoles, coil_mask) -> np.ndarray:
    """The coils' places (m) on the calibrator posed by Kabsch onto these coils' ``dipoles``."""
    return calibrator_pose(p.model, dipoles, coil_mask).apply(p.model.positions)


def _why(flags) -> str:
    """What left the coils out, by kind, and where every coil is dead what to check."""
    kinds = collections.Counter(f[0].split(":")[0] for f in flags if f)
    if not kinds:
        return ""
    said = ", ".join(f"{n} {kind}" for kind, n in kinds.most_common())
    if kinds.get("dead") == len(flags):
        said += ": no drive stood above the noise at its frequency; check the session's drive frequencies and sampling frequency"
    return f" ({said})"


def _check_block_order(p: Prepared, dipoles, coil_mask) -> None:
    """Refuse a session two of whose block recordings read as each other's.

    Blocks often share their drive frequencies, so a block's recording in
    another's slot drives the right frequencies from the wrong coils: half the
    calibrator's dipoles then sit at other coils' places, too many for a coil
    to be told ``misplaced``, and every channel misfit. Each pair of blocks of
    several coils is tried swapped, coil for coil in drive order; a swap that
    poses the calibrator at a third of the distance as recorded names them.
    """
    several = [i for i, b in enumerate(p.blocks) if len(b) > 1]
    if len(several) < 2 or coil_mask.sum() < 3:
        return

    def spread(order):
        moved = replace(dipoles, positions=dipoles.positions[order])
        gaps = _places(p, moved, coil_mask) - moved.positions
        return float(np.sqrt(np.mean(np.sum(gaps**2, axis=1)[coil_mask])))

    recorded = spread(np.arange(len(coil_mask)))
    if recorded <= p.options.limits.misplaced_coil:
        return
    for a, b in itertools.combinations(several, 2):
        order = np.arange(len(coil_mask))
        n = min(len(p.blocks[a]), len(p.blocks[b]))
        order[list(p.blocks[a][:n])], order[list(p.blocks[b][:n])] = p.blocks[b][:n], p.blocks[a][:n]
        swapped = spread(order)
        if swapped < recorded / 3:
            raise SessionError(
                f"recordings {a} and {b} read as each other's blocks: the calibrator's coils sit {recorded * 1e3:.0f} mm (RMS) "
                f"from their dipoles as recorded and {swapped * 1e3:.0f} mm with the two swapped; give each block its own recording"
            )


def _reversed_coils(flags, coil_mask, votes, phase_known, limits):
    """Flag and leave out each coil of a given phase whose channels read the model's field reversed.

    A coil wired reversed, or given a phase pi off, fits nowhere: one such coil
    left every channel misfit. When most coils read reversed it is the
    session's phase convention, or the calibrator's normals, not the coils.
    """
    reversed_ = coil_mask & phase_known & (votes < -limits.reversed_coil_vote)
    judged = coil_mask & phase_known
    if judged.sum() >= 3 and reversed_.sum() > judged.sum() / 2:
        raise SessionError(
            f"the given drive phases read {int(reversed_.sum())} of {int(judged.sum())} coils' fields reversed against the "
            "calibrator's model: a coil's reference is sin(2 pi f t + phase), and the calibrator's coil normals point "
            "along each coil's moment"
        )
    flags = tuple(
        f + (f"reversed: {100 * (1 - votes[k]) / 2:.0f}% of the channels' weight read the model's field reversed; "
             "the coil is wired reversed, or its given drive phase is pi off",) if reversed_[k] else f
        for k, f in enumerate(flags)
    )
    return flags, coil_mask & ~reversed_
