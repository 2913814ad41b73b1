"""Benchmark: would a shared chip pose per Vectorview triplet calibrate better? (issue 13, a measurement only)

Usage: ``.venv/bin/python bench/chips.py [--seed 1] [--duration 10]``

A Vectorview triplet is one magnetometer and two planar gradiometers on one
chip. Today every channel has its own pose (position, frame), gain and, for
a gradiometer, 3 imbalance terms. The shared model gives the three members
one chip pose (3 translations and 3 rotations in the device frame, about the
chip's centre) and keeps gains and imbalances per channel.

Both models are compared by their Cramer-Rao bounds at the truth of the
independent world (``tests/mne_world.py``: MNE's coil definitions and field
code, positions within +-5 mm, frames within 4 degrees, gains within +-3%,
3-term imbalances of 0.1-1%), with the lock-in's amplitude sd for a session
of ``--duration`` s per coil. The shared model's Fisher information is the
independent one reparametrised, ``A^T F A``, where ``A`` maps a chip's
parameters to each member's (``dp = dt + dw x (p - c)``, body rotation
``R^T dw``); the intensities stay common to both. Bounds are per channel:
position sd (m, RMS length), normal sd (rad), gain sd, imbalance sd.

Between the two, the chip pose plus small per-channel terms: each
gradiometer's pose tied to its magnetometer's by a Gaussian prior of a given
tolerance. The world plants disorder channel by channel, so its truth does
not obey the shared model. The last section measures how far: the spread within each chip,
and the bias of the shared model's (linearised) noise-free estimate, in units
of its own bound.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from megcal_core.frames import skew  # noqa: E402
from megcal_core.metrics import cramer_rao  # noqa: E402
from megcal_core.model import CalibratorModel, predict  # noqa: E402

# the solver's own information blocks, so that both models are bounded by exactly today's Jacobian
from megcal_core.solvers.lm import (  # noqa: E402
    _intensity_basis,
    _jacobian_columns,
    _normal_blocks,
    _regularise,
    _schur_solve,
    schur_covariance,
    standard_deviations,
)
from mne_world import make_world  # noqa: E402

P = 10  # per-channel parameters of the solver: position 3, rotation 3, log-gain, imbalance 3
CHIP = 6 + 3 * 4  # chip translation 3, rotation 3, then per member log-gain and imbalance 3


def triplets(names) -> np.ndarray:
    """(n_chips, 3) channel indices, magnetometer first: Neuromag ``MEG xxx1`` is the magnetometer, ``xxx2/3`` its gradiometers."""
    groups = {}
    for i, name in enumerate(names):
        groups.setdefault(name.replace(" ", "")[:-1], []).append(i)
    chips = np.array([sorted(g, key=lambda i: names[i][-1]) for g in groups.values()])
    if chips.shape[1:] != (3,):
        raise ValueError(f"expected triplets of channels; got groups of {sorted({len(g) for g in groups.values()})}")
    return chips


def reparametrisation(sensors, chips) -> np.ndarray:
    """(n_chips, 3, P, CHIP): each member's tangent parameters from its chip's."""
    A = np.zeros((*chips.shape, P, CHIP))
    for c, members in enumerate(chips):
        centre = sensors.positions[members].mean(axis=0)
        for j, i in enumerate(members):
            A[c, j, :3, :3] = np.eye(3)
            A[c, j, :3, 3:6] = -skew(sensors.positions[i] - centre)
            A[c, j, 3:6, 3:6] = sensors.rotations[i].T
            A[c, j, 6:10, 6 + 4 * j : 10 + 4 * j] = np.eye(4)
        # members sharing one position: the rotation column of the position rows is then exactly zero
    return A


def information(world, duration):
    """The information blocks ``U, W, V`` at the truth, with today's twists and with every twist, and the amplitudes' sd."""
    truth = world.truth
    n = int(round(duration * world.session.sfreq))
    sigma = np.broadcast_to((world.noise * np.sqrt(2 / n))[:, None], world.amplitudes.shape)
    calibrator = CalibratorModel.from_contract(world.calibrator)
    imbalance = np.repeat(truth.sensors.imbalanced[:, None], 3, axis=1)
    fields = predict(truth, calibrator, jacobian=True)
    basis = _intensity_basis(np.ones(sigma.shape[1], bool), True)

    def blocks(twist):
        J = _jacobian_columns(fields, twist, imbalance)
        return _normal_blocks(J, fields.value, np.zeros_like(fields.value), 1 / sigma**2, basis)[:3]

    # today each channel's twist is a parameter only where its shape sees one; a chip's rotation
    # about its normal is one parameter however its members see it, so there every twist column counts
    return blocks(truth.sensors.twist), blocks(np.ones(len(truth.sensors), bool)), sigma, calibrator, imbalance


def independent_bounds(world, U, W, V, imbalance):
    every = np.ones(len(U), bool)
    blocks, _ = schur_covariance(_regularise(U, every, world.truth.sensors.twist, imbalance), W, V)
    return blocks


def shared_blocks(U, W, A, chips):
    """Chip blocks ``sum A^T U A`` and ``sum A^T W``; parameters no member informs (a magnetometer's imbalance) held."""
    Uc = np.einsum("cjpa,cjpq,cjqb->cab", A, U[chips], A)
    Wc = np.einsum("cjpa,cjpm->cam", A, W[chips])
    held = np.diagonal(Uc, axis1=1, axis2=2) <= 0
    Uc[held[:, :, None] & np.eye(CHIP, dtype=bool)] = 1.0
    return Uc, Wc


def shared_bounds(U, W, V, A, chips):
    """Each member's covariance under the shared model, as (n_channels, P, P)."""
    Uc, Wc = shared_blocks(U, W, A, chips)
    blocks, _ = schur_covariance(Uc, Wc, V)
    out = np.empty((len(U), P, P))
    out[chips] = np.einsum("cjpa,cab,cjqb->cjpq", A, blocks, A)
    return out


def tied_bounds(U, W, V, chips, sensors, tolerance):
    """Each member's covariance with its own pose, tied to its magnetometer's by a Gaussian prior.

    The shared chip pose plus small per-channel terms: a gradiometer's pose
    relative to its magnetometer's has prior sd ``tolerance = (m, rad)`` per
    component (device frame), its nominal offset as the mean. Zero tolerance
    is the shared model, an infinite one today's.
    """
    sd_position, sd_rotation = tolerance
    L = np.zeros((len(chips), 12, 3 * P))
    for c, members in enumerate(chips):
        for k, i in enumerate(members[1:]):
            rows, col = slice(6 * k, 6 * k + 6), (k + 1) * P
            L[c, rows.start : rows.start + 3, col : col + 3], L[c, rows.start : rows.start + 3, :3] = np.eye(3), -np.eye(3)
            L[c, rows.start + 3 : rows.stop, col + 3 : col + 6] = sensors.rotations[i]
            L[c, rows.start + 3 : rows.stop, 3:6] = -sensors.rotations[members[0]]
    prior = np.tile(np.r_[np.full(3, sd_position**-2), np.full(3, sd_rotation**-2)], 2)
    Uc = np.zeros((len(chips), 3 * P, 3 * P))
    for j in range(3):
        Uc[:, j * P : (j + 1) * P, j * P : (j + 1) * P] = U[chips[:, j]]
    Uc += np.einsum("cra,r,crb->cab", L, prior, L)
    held = np.diagonal(Uc, axis1=1, axis2=2) <= 0
    Uc[held[:, :, None] & np.eye(3 * P, dtype=bool)] = 1.0
    blocks, _ = schur_covariance(Uc, W[chips].reshape(len(chips), 3 * P, -1), V)
    out = np.empty((len(U), P, P))
    for j in range(3):
        out[chips[:, j]] = blocks[:, j * P : (j + 1) * P, j * P : (j + 1) * P]
    return out


def print_tied(world, U, W, V, chips, independent):
    gains, kinds = world.truth.sensors.gains, world.kinds()
    ind = _sds(independent, gains)
    print("  chip pose plus per-channel terms within a tolerance: independent / tied bound, medians")
    print(f"  {'tolerance':18s} {'mag position':>13s} {'grad position':>14s} {'grad normal':>12s} {'grad gain':>10s}")
    for tolerance in ((1e-5, 1e-3), (1e-4, 3e-3), (1e-3, np.deg2rad(1.0))):
        tied = _sds(tied_bounds(U, W, V, chips, world.truth.sensors, tolerance), gains)
        r = {q: ind[q] / tied[q] for q in ("position", "normal", "gain")}
        mag, grad = kinds == "magnetometer", kinds == "planar_gradiometer"
        print(f"  {tolerance[0] * 1e6:5.0f} um, {tolerance[1] * 1e3:4.1f} mrad  {np.median(r['position'][mag]):13.2f} "
              f"{np.median(r['position'][grad]):14.2f} {np.median(r['normal'][grad]):12.2f} {np.median(r['gain'][grad]):10.2f}")


def _sds(blocks, gains):
    position, normal, gain = standard_deviations(blocks, gains)
    imbalance = np.sqrt(np.diagonal(blocks[:, 7:10, 7:10], axis1=1, axis2=2).mean(axis=1))
    return {"position": position, "normal": normal, "gain": gain, "imbalance": imbalance}


def print_ratios(world, independent, shared):
    kinds = world.kinds()
    ind, sh = _sds(independent, world.truth.sensors.gains), _sds(shared, world.truth.sensors.gains)
    print("  Cramer-Rao bound, independent / shared (>1: the shared model is better), median and 90th percentile")
    print(f"  {'':12s} {'kind':20s} {'median':>7s} {'p90':>7s}   {'indep. median':>14s} {'shared median':>14s}")
    units = {"position": (1e6, "um"), "normal": (1e3, "mrad"), "gain": (1e6, "ppm"), "imbalance": (1e6, "1e-6")}
    for quantity, (scale, unit) in units.items():
        for kind in ("magnetometer", "planar_gradiometer"):
            if quantity == "imbalance" and kind == "magnetometer":
                continue
            m = kinds == kind
            r = ind[quantity][m] / sh[quantity][m]
            print(f"  {quantity:12s} {kind:20s} {np.median(r):7.2f} {np.percentile(r, 90):7.2f}   "
                  f"{np.median(ind[quantity][m]) * scale:10.2f} {unit:4s}{np.median(sh[quantity][m]) * scale:10.2f} {unit}")
    return ind, sh


def disorder(sensors, chips) -> np.ndarray:
    """(n_channels, P) each member's true pose relative to the pose its chip would give it.

    The chip is taken where its magnetometer truly is, turned as it is; a
    member's pose under the shared model is then the magnetometer's true pose
    times the nominal offset between them, which in MNE's canonical layout is
    the same point and a frame turned about the normal.
    """
    from megcal_core.fif import canonical_device
    from megcal_core.sensors import SensorArray

    nominal = SensorArray.from_device(canonical_device("neuromag", "nominal"))
    delta = np.zeros((len(sensors), P))
    for members in chips:
        mag = members[0]
        turn = sensors.rotations[mag] @ nominal.rotations[mag].T
        for i in members[1:]:
            implied = turn @ nominal.rotations[i]
            delta[i, :3] = sensors.positions[i] - (sensors.positions[mag] + turn @ (nominal.positions[i] - nominal.positions[mag]))
            delta[i, 3:6] = Rotation.from_matrix(implied.T @ sensors.rotations[i]).as_rotvec()
    return delta


def print_bias(world, U, W, V, A, chips, shared):
    """Linearised at the truth: the shared model's best fit to noise-free data, and its error against the truth."""
    sensors = world.truth.sensors
    delta = disorder(sensors, chips)
    Uc, Wc = shared_blocks(U, W, A, chips)
    g = np.einsum("npq,nq->np", U, delta)
    phi, _ = _schur_solve(Uc, Wc, V, np.einsum("cjpa,cjp->ca", A, g[chips]), np.einsum("npm,np->m", W, delta))
    error = np.empty_like(delta)
    error[chips] = np.einsum("cjpa,ca->cjp", A, phi) - delta[chips]
    within = np.linalg.norm(delta[:, :3], axis=1)[chips[:, 1:]]
    turned = np.linalg.norm(delta[:, 3:6], axis=1)[chips[:, 1:]]
    print("  the world's truth against the shared model (disorder planted channel by channel):")
    print(f"    gradiometer off its chip's magnetometer: median {np.median(within) * 1e3:.2f} mm, "
          f"frame turned median {np.degrees(np.median(turned)):.2f} deg")
    sd = _sds(shared, sensors.gains)
    kinds = world.kinds()
    for kind in ("magnetometer", "planar_gradiometer"):
        m = kinds == kind
        pos = np.linalg.norm(error[m, :3], axis=1)
        print(f"    shared-model bias, {kind:18s}: position median {np.median(pos) * 1e6:8.1f} um "
              f"= {np.median(pos / sd['position'][m]):7.1f} x its bound")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--duration", type=float, default=10.0, help="s of drive per coil")
    args = parser.parse_args(argv)
    world = make_world("neuromag", seed=args.seed, imbalance=(1e-3, 1e-2), duration=args.duration)
    chips = triplets([c.name for c in world.device.channels])
    (U, W, V), (U_all, W_all, _), sigma, calibrator, imbalance = information(world, args.duration)
    independent = independent_bounds(world, U, W, V, imbalance)
    # the same bound as megcal_core.metrics.cramer_rao, which the imbalance tests hold the fit to
    check = cramer_rao(world.truth, calibrator, sigma, imbalance_terms=3)
    np.testing.assert_allclose(standard_deviations(independent, world.truth.sensors.gains)[0], check.position, rtol=1e-6)
    A = reparametrisation(world.truth.sensors, chips)
    shared = shared_bounds(U_all, W_all, V, A, chips)
    print(f"Vectorview, seed {args.seed}: {len(chips)} chips, {args.duration:g} s per coil, "
          f"{len(world.calibrator.coils)} coils, 3-term imbalances")
    print_ratios(world, independent, shared)
    print_tied(world, U_all, W_all, V, chips, independent)
    print_bias(world, U_all, W_all, V, A, chips, shared)


if __name__ == "__main__":
    main()
