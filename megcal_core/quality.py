"""Flags on channels and coils, and the gates a calibration must pass to become active.

Data checks run before the fit and keep bad data out of it: a flat channel,
a channel with flux jumps, a channel far noisier than its neighbours, a coil
whose amplitudes are indistinguishable from noise or fit no dipole. Result
checks run after it: a sensor the data cannot pin down (its own reported
position uncertainty above a limit), a sensor whose normal came out pointing
into the helmet. Gates then judge the whole version, the calibrator's pose
among it by physics: its coils inside the helmet, clear of every sensor, and
the pose well determined by the data.

Room of the house: the judge's rules. Pure functions of arrays and limits.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .contract import Gate
from .lockin import LockIn

UNCERTAIN = "uncertain:"  # the flag of a channel calibrated but known worse than position_sd: the design's, no fault


class QualityLimits(BaseModel):
    """Thresholds for flags and gates, with defaults for a SQUID helmet.

    Attributes
    ----------
    noisy_factor : float
        A channel is noisy when its noise exceeds this multiple of the median
        noise of its ``neighbours`` nearest channels of its own kind.
    jump_factor : float
        A residual step larger than this multiple of the robust noise is a
        flux jump; white noise stays below about 7x over 10^6 samples.
    flat_factor : float
        A channel is flat when its noise is below this fraction of its kind's median.
    dead_coil_snr : float
        A coil is dead when the RMS over channels of amplitude / sigma is below this.
    dipole_residual : float
        A coil whose best free dipole, fitted with the nominal sensors,
        leaves more than this fraction of its field unexplained is nothing
        like a dipole and is left out. Nominal sensors are centimetres off,
        so this is loose; the fit's outlier test judges coils finely.
    max_intensity_deviation : float
        A fitted coil whose intensity stands more than this fraction from the
        median coil's is flagged ``intensity`` and kept out of the gains'
        gauge (the geometric mean of the others' is 1), though its field stays
        in the fit: a coil at half its moment had moved every gain by 2.2%.
    max_drive_change : float
        A coil whose drive's amplitude changed over its recording by more than
        this (:attr:`megcal_core.lockin.LockIn.envelope_change`, about 0.29x a
        linear drift's fraction) is ``unsteady`` and left out. Steady drives
        read 0.004 or less in a block of the MNE world, beside their neighbours'
        leaks; a drive that stops halfway 0.93, at 90% of the record 0.17.
    reversed_coil_vote : float
        A coil whose drive phase is given is ``reversed`` (wired so, or its
        phase pi off) when its channels' vote on its sign
        (:func:`megcal_core.initial.coil_sign_votes`) is below minus this:
        at 0.5, three quarters of their weight read the model's field reversed.
        A sound coil's vote is 0.68-0.99 in the MNE world (0.57 at three times its disorder).
    misplaced_coil : float
        A coil whose first dipole lies farther than this (m), and than 3x the
        median coil's, from its place on the posed calibrator, and nearer
        another coil's place than half that, carries that coil's field (its
        files or cables swapped) and is left out. Swapped coils' dipoles sit
        33-63 mm from their places; sound ones' at most 13 mm in the MNE world
        (5 mm, 4 degrees of disorder), 35 mm at three times that.
    position_sd : float
        A sensor whose position sd (m) exceeds this is flagged ``uncertain``.
    reference_position_sd : float
        A reference channel is calibrated when its position sd (m) is at most
        this, and otherwise kept nominal and marked not fitted. References sit
        8-12 cm above the helmet, where a calibrator inside it determines
        them to 0.2-0.75 mm; 1 mm keeps such estimates and drops the ones a
        linearised sd no longer describes.
    outlier_sigma : float
        A whitened residual beyond this is an outlier (5: p ~ 6e-7 each).
    coil_outlier_fraction : float
        A coil with outliers at this fraction of the channels (and at least
        3) does not behave as its dipole: crosstalk, a loose turn.
    misfit_probability : float
        A channel whose chi2 over the coils would be exceeded with this
        probability under the noise model is flagged ``poor_fit``.
    max_flagged_fraction, max_chi2_per_dof, max_displacement : float
        Gates: fraction of helmet channels flagged for a fault (every flag
        but ``uncertain``), goodness of fit, largest
        distance (m) of a calibrated sensor from its nominal position. A
        helmet channel fitted farther than ``max_displacement`` is flagged
        ``displaced`` (its data are not that sensor's: a swapped cable, a
        wrong device file), so the gate holds for the rest.
    max_uncertain_fraction : float
        Gate: the fraction of helmet channels calibrated but flagged
        ``uncertain`` (position sd above ``position_sd``). Such a channel is
        no fault, and keeps its estimate and its sd: a calibrator of 16 coils
        leaves a fifth of a Vectorview helmet's channels there (0.5-1 mm, still
        a tenth of what cooling moves them), which failed every such version
        when they counted as flagged. Beyond this fraction the session does not
        determine the helmet: the calibrator too far from it, or too short.
    max_gain_scale : float
        The ``gain_scale`` gate: the factor by which a sensor kind's median
        gain may stand from its nominal gain. Cooling moves gains by percent;
        a factor is the recordings' units (fT as T, T/cm as T/m) or the
        calibrator's moments, which the gains would otherwise carry into
        every pipeline, unflagged (a session's samples x1000 passed every
        other gate with gains of 1000).
    max_turn : float
        A helmet channel whose fitted frame is turned from its nominal one by
        more than this (rad; its normal alone for an axisymmetric rule) is
        flagged ``turned``: cooldown turns a sensor by degrees, and the
        gradiometers of one Vectorview site swapped fit 90 degrees turned.
    max_twist_sd : float
        A sensor's twist about its normal is fitted when the data determine it
        with an sd (rad) at most this. Left nominal, a mounting twist of up to
        4 degrees then adds at most (4 / 1)^2 = 16 to the channel's chi2 over
        the coils, far below the ``poor_fit`` limit (about 70 for 31 coils),
        while fitting such weakly determined angles stalls the joint fit
        (measured on a 306-channel Vectorview session: freeing four
        magnetometer twists at sd 2-4 degrees held it at its 100-iteration
        limit, against 13 iterations without them).
    held_twist_sd : float
        The a-priori sd (rad) of a twist held nominal (``max_twist_sd``): a
        mounting's twist of up to 4 degrees. Where the data see the twist at
        all, its error moves the sensor's position, normal and gain, and their
        sd carry it (:func:`~megcal_core.solvers.lm.fit_lm`).
    max_misfit_twist_sd : float
        A channel the fit cannot explain has its twist, held nominal by
        ``max_twist_sd``, freed when the data determine it with an sd (rad)
        at most this, and keeps it if that explains it: holding a twist
        assumes the few degrees a mounting holds, and twice that (8 degrees)
        left Vectorview magnetometers at chi2 83-218 over 25. A twist seen
        worse adds at most (30 / 10)^2 = 9 for any twist a helmet holds, and
        cannot be a misfit's cause.
    min_coil_clearance : float
        Gate: every coil of the posed calibrator keeps at least this distance
        (m) from every nominal sensor. A dewar wall keeps real coils 1.5-2 cm
        from a SQUID; 1 cm leaves room for nominal positions centimetres off.
    max_pose_sd : float
        Gate: the largest position sd (m) of a coil of the posed calibrator,
        from the pose's own Fisher information with the calibrated sensors.
    max_pose_residual : float
        Gate: RMS distance (m) between each coil's free dipole, refitted with
        the calibrated sensors, and the coils of the posed calibrator: large
        when the calibrator is not the rigid body its definition says.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    noisy_factor: float = Field(10.0, gt=1)
    neighbours: int = Field(8, ge=2)
    jump_factor: float = Field(12.0, gt=1)
    flat_factor: float = Field(1e-3, gt=0, lt=1)
    dead_coil_snr: float = Field(5.0, gt=0)
    dipole_residual: float = Field(0.9, gt=0)
    reversed_coil_vote: float = Field(0.5, gt=0, le=1)
    max_drive_change: float = Field(0.05, gt=0)
    max_intensity_deviation: float = Field(0.1, gt=0)
    misplaced_coil: float = Field(0.015, gt=0)
    position_sd: float = Field(5e-4, gt=0)
    reference_position_sd: float = Field(1e-3, gt=0)
    outlier_sigma: float = Field(5.0, gt=0)
    coil_outlier_fraction: float = Field(0.05, gt=0, le=1)
    misfit_probability: float = Field(1e-6, gt=0, lt=1)
    max_flagged_fraction: float = Field(0.05, ge=0, le=1)
    max_uncertain_fraction: float = Field(0.25, ge=0, le=1)
    max_chi2_per_dof: float = Field(3.0, gt=0)
    max_displacement: float = Field(0.025, gt=0)
    max_turn: float = Field(np.deg2rad(30.0), gt=0)
    max_gain_scale: float = Field(1.5, gt=1)
    max_twist_sd: float = Field(np.deg2rad(1.0), gt=0)
    held_twist_sd: float = Field(np.deg2rad(2.0), gt=0)
    max_misfit_twist_sd: float = Field(np.deg2rad(10.0), gt=0)
    min_coil_clearance: float = Field(0.01, ge=0)
    max_pose_sd: float = Field(1e-3, gt=0)
    max_pose_residual: float = Field(0.003, gt=0)


def channel_flags(lockins: list[LockIn], nominal_positions, kinds, limits: QualityLimits) -> list[list[str]]:
    """Flags from the recordings alone, one list per channel.

    Parameters
    ----------
    lockins : list of LockIn
        One per coil.
    nominal_positions : ndarray, shape (n_channels, 3)
        Used to find each channel's neighbours.
    kinds : sequence of str, shape (n_channels,)
        Each channel's sensor kind: a channel's noise is judged against its
        own kind's only, since a magnetometer's (T) and a planar
        gradiometer's (T/m) are not comparable numbers.
    limits : QualityLimits

    Returns
    -------
    flags : list of list of str
    """
    noise = np.median([li.robust_noise for li in lockins], axis=0)
    ptp = np.min([li.peak_to_peak for li in lockins], axis=0)
    jump_ratio = np.max([li.max_step / np.maximum(li.robust_noise, 1e-300) for li in lockins], axis=0)
    kinds = np.asarray(kinds)
    if kinds.shape != noise.shape:
        raise ValueError(f"kinds must name one sensor kind per channel ({noise.size}); got {kinds.size}")
    reference = np.zeros_like(noise)
    for kind in np.unique(kinds):
        live = (kinds == kind) & (noise > 0)
        reference[kinds == kind] = np.median(noise[live]) if live.any() else 0.0
    flat = (ptp == 0) | (noise <= limits.flat_factor * reference)

    P = np.asarray(nominal_positions, float)
    dist = np.linalg.norm(P[:, None] - P[None], axis=-1)
    np.fill_diagonal(dist, np.inf)
    dist[:, flat] = np.inf  # a flat neighbour says nothing about the noise floor
    dist[kinds[:, None] != kinds[None, :]] = np.inf
    order = np.argsort(dist, axis=1)[:, : limits.neighbours]
    found = np.take_along_axis(np.isfinite(dist), order, axis=1)  # fewer where a kind has fewer channels
    neighbour_noise = np.array([np.median(noise[o[f]]) if f.any() else np.inf for o, f in zip(order, found)])

    flags: list[list[str]] = [[] for _ in range(len(noise))]
    for i in range(len(noise)):
        if flat[i]:
            flags[i].append("flat: the channel records a constant")
            continue
        if jump_ratio[i] > limits.jump_factor:
            flags[i].append(f"flux_jump: a step of {jump_ratio[i]:.0f}x the noise")
        if noise[i] > limits.noisy_factor * neighbour_noise[i]:
            flags[i].append(f"noisy: {noise[i] / neighbour_noise[i]:.0f}x the noise of its neighbours")
    return flags


def coil_flags(amplitudes, sigma, dipole_residual, channel_mask, limits: QualityLimits, envelope_change=None) -> list[list[str]]:
    """Flags on each coil from its amplitudes over the good channels, and from how steady its
    drive was (``envelope_change``, :attr:`LockIn.envelope_change` per coil, when known)."""
    M = np.asarray(amplitudes)[channel_mask]
    S = np.asarray(sigma)[channel_mask]
    snr = np.sqrt(np.mean((M / S) ** 2, axis=0))
    change = np.zeros(M.shape[1]) if envelope_change is None else np.asarray(envelope_change, float)
    flags: list[list[str]] = [[] for _ in range(M.shape[1])]
    for k in range(M.shape[1]):
        if snr[k] < limits.dead_coil_snr:
            flags[k].append(f"dead: RMS signal-to-noise {snr[k]:.1f}, indistinguishable from noise")
        elif change[k] > limits.max_drive_change:
            flags[k].append(f"unsteady: its drive's amplitude changed by {100 * change[k]:.0f}% (RMS, relative) over the "
                            "recording; a driver dropping out, or a loose contact?")
        elif dipole_residual[k] > limits.dipole_residual:
            flags[k].append(f"poor_dipole_fit: {100 * dipole_residual[k]:.0f}% of the field unexplained")
    return flags


def misplaced_coils(places, dipoles, coil_mask, limits: QualityLimits) -> dict[int, str]:
    """Coils whose recording carries another coil's field, with the reason.

    ``places`` are the coils' positions on the posed calibrator and ``dipoles``
    their first dipoles' (n_coils, 3), in m. Such a coil fits a good dipole,
    at the other coil's place, so the residual test does not see it, and two
    swapped coils wrecked the joint fit of every channel. The other coil of a
    swapped pair is named too when its own dipole is ``misplaced_coil`` from
    its place, short of 3x the median: first dipoles scatter by a centimetre or
    more, and a pair's partner may sit between the two places.
    """
    places, dipoles, coil_mask = np.asarray(places), np.asarray(dipoles), np.asarray(coil_mask, bool)
    own = np.linalg.norm(dipoles - places, axis=1)
    apart = np.linalg.norm(dipoles[:, None] - places[None], axis=2)
    np.fill_diagonal(apart, np.inf)
    nearest = np.argmin(apart, axis=1)
    far = coil_mask & (own > max(limits.misplaced_coil, 3 * float(np.median(own[coil_mask]))))
    at_other = far & (apart.min(axis=1) < own / 2)
    out = {}
    for k in np.flatnonzero(at_other):
        j = int(nearest[k])
        out[int(k)] = (f"misplaced: its field's dipole sits {own[k] * 1e3:.0f} mm from its place on the posed calibrator and "
                       f"{apart[k, j] * 1e3:.0f} mm from coil {j}'s; its recording may be coil {j}'s (swapped files or cables?)")
        if coil_mask[j] and own[j] > limits.misplaced_coil and j not in out and not at_other[j]:
            out[j] = (f"misplaced: coil {k}'s field sits at its place on the posed calibrator, its own dipole {own[j] * 1e3:.0f} mm "
                      "from it; the two may be swapped (files or cables)")
    return out


def misfit_coils(residual, channel_mask, coil_mask, limits: QualityLimits) -> dict[int, str]:
    """Coils whose outliers spread over many channels, with the reason.

    A coil problem shows at many channels, a channel problem at many coils,
    so the two are told apart by where the outliers line up.
    """
    r = np.abs(residual)[channel_mask]
    count = (r > limits.outlier_sigma).sum(axis=0)
    least = max(3, int(np.ceil(limits.coil_outlier_fraction * channel_mask.sum())))
    bad = np.flatnonzero(coil_mask & (count >= least))
    if len(bad) > coil_mask.sum() / 3:
        # outliers at most coils: the model's fault, or one coil's, whose field dragged the sensors'
        # fits and spread outliers over the others (a coil 5 mm from its place: its median channel
        # 71 sigma, every other coil's 0.6-0.8); a coil whose median channel is an outlier is told apart
        bad = np.flatnonzero(coil_mask & (np.median(r, axis=0) > limits.outlier_sigma))
        if len(bad) > coil_mask.sum() / 3:
            return {}  # outliers at most coils accuse the model, not the coils: the chi2 gate says so
    return {
        int(k): f"poor_fit: outliers beyond {limits.outlier_sigma:g} sigma at {count[k]} of {int(channel_mask.sum())} channels"
        for k in bad
    }


def misfit_channels(residual, channel_mask, coil_mask, n_params, limits: QualityLimits, noise_dof=None) -> dict[int, str]:
    """Channels the fitted model does not explain, by their chi2 over the coils.

    ``noise_dof`` (n_coils,): the degrees of freedom of the noise that whitened
    each coil's residuals (:attr:`LockIn.noise_dof`), or None when the sigma are
    known. An estimated sigma makes the chi2 a ratio of chi2s: with the coils'
    noise measured on one common band it is ``dof`` times an F(dof, nu)
    variable, which the limit takes, ``nu`` the fewest of the coils'. A block's
    drives share most of their bands, so this is their case, and it is cautious
    for coils measured on separate bands (where the chi2 limit would flag 5x
    too often at nu = 70, and F's higher limit, 106 against 74 over 25
    degrees of freedom, loses little: a real misfit stands in the hundreds).
    Coil by coil the pooled nu is ~2000, where F and chi2 agree to 1%.
    """
    dof = np.maximum(int(coil_mask.sum()) - np.asarray(n_params), 1)
    chi2 = np.sum(np.asarray(residual)[:, coil_mask] ** 2, axis=1)
    from scipy import stats  # here, not at the top: scipy.stats alone costs ~0.4 s of every start-up

    nu = np.inf if noise_dof is None else float(np.min(np.asarray(noise_dof, float)[coil_mask], initial=np.inf))
    if np.isfinite(nu) and nu > 0:  # no noise bins (nu = 0) leaves the noise unknown: chi2's limit
        limit = dof * stats.f.isf(limits.misfit_probability, dof, nu)
        how = f", its noise measured on {nu:.0f}"
    else:
        limit, how = stats.chi2.isf(limits.misfit_probability, dof), ""
    return {
        int(i): f"poor_fit: chi2 {chi2[i]:.0f} over {dof[i]} degrees of freedom{how}, above {limit[i]:.0f}"
        for i in np.flatnonzero(channel_mask & (chi2 > limit))
    }


def coils_outside_helmet(coil_centers, positions, normals, n_nearest: int = 3) -> np.ndarray:
    """Which coils lie outside the helmet's sensor surface.

    A coil is outside when it lies beyond the mean tangent plane of its
    ``n_nearest`` sensors (their normals point out of the helmet). The helmet
    is open below: a coil in the opening, where a neck would be, is inside.

    Parameters
    ----------
    coil_centers : ndarray, shape (n_coils, 3)
        Helmet frame (m).
    positions, normals : ndarray, shape (n_sensors, 3)
        Nominal sensor positions (m) and outward unit normals.
    """
    C, P, N = (np.asarray(a, float) for a in (coil_centers, positions, normals))
    dist = np.linalg.norm(C[:, None] - P[None], axis=-1)
    near = np.argsort(dist, axis=1)[:, :n_nearest]
    beyond = np.einsum("knc,knc->kn", C[:, None] - P[near], N[near])
    return beyond.mean(axis=1) > 0


def coil_clearance(coil_centers, positions) -> float:
    """The smallest distance (m) between any coil and any sensor."""
    C, P = np.asarray(coil_centers, float), np.asarray(positions, float)
    return float(np.min(np.linalg.norm(C[:, None] - P[None], axis=-1)))


def _gate(name, value, limit, unit, what, *, at_least=False):
    passed = bool(value >= limit) if at_least else bool(value <= limit)
    verdict = ("meets" if passed else "falls short of") if at_least else ("within" if passed else "exceeds")
    return Gate(name=name, value=float(value), limit=float(limit), passed=passed, message=f"{what} {value:.4g}{unit} {verdict} the limit {limit:.4g}{unit}")


def gain_scale(gains, nominal_gains, kinds, calibrated) -> tuple[float, str]:
    """The largest factor (>= 1) between a sensor kind's median gain over its ``calibrated``
    channels and its nominal, and that kind's name."""
    kinds, ratio = np.asarray(kinds), np.asarray(gains) / np.asarray(nominal_gains)
    medians = {str(k): float(np.median(ratio[calibrated & (kinds == k)])) for k in np.unique(kinds[calibrated])}
    factors = {k: max(m, 1 / m) for k, m in medians.items()}
    worst = max(factors, key=factors.get, default="")
    return factors.get(worst, 1.0), worst


def gates(
    *,
    flagged_fraction: float,
    uncertain_fraction: float,
    chi2_per_dof: float,
    max_displacement: float,
    coils_outside: int,
    coil_clearance: float,
    pose_sd: float,
    pose_residual: float,
    converged: bool,
    fit_message: str,
    gain_factor: tuple[float, str],
    limits: QualityLimits,
) -> list[Gate]:
    """The quality gates of one calibration version; ``gain_factor`` is :func:`gain_scale`'s."""
    factor, kind = gain_factor
    return [
        Gate(name="converged", value=float(converged), limit=1.0, passed=bool(converged), message=f"the solver stopped: {fit_message}"),
        _gate("flagged_fraction", flagged_fraction, limits.max_flagged_fraction, "", "fraction of channels flagged for a fault"),
        _gate("uncertain_fraction", uncertain_fraction, limits.max_uncertain_fraction, "",
              f"fraction of channels calibrated with a position sd above {limits.position_sd * 1e3:.2g} mm"),
        _gate("chi2_per_dof", chi2_per_dof, limits.max_chi2_per_dof, "", "chi2 per degree of freedom"),
        _gate("max_displacement", max_displacement, limits.max_displacement, " m", "largest displacement from nominal"),
        _gate("calibrator_inside", coils_outside, 0, "", "coils of the posed calibrator outside the helmet:"),
        _gate("calibrator_clearance", coil_clearance, limits.min_coil_clearance, " m", "smallest distance of a coil from a sensor", at_least=True),
        _gate("calibrator_pose_sd", pose_sd, limits.max_pose_sd, " m", "largest position sd of a coil of the posed calibrator"),
        _gate("calibrator_fit", pose_residual, limits.max_pose_residual, " m", "RMS distance of free coil dipoles from the posed calibrator"),
        _gate("gain_scale", factor, limits.max_gain_scale, "x",
              f"median gain of the {kind or 'sensor'} channels, as a factor from nominal (the recordings' units, or the calibrator's moments?),"),
    ]
