"""The joint fit: exact on noiseless data, at the Cramer-Rao bound on noisy data, honest, robust."""

import numpy as np
import pytest

from megcal_core.calibrate import calibrate_amplitudes
from megcal_core.frames import rotvec_to_matrix
from megcal_core.metrics import cramer_rao, sensor_errors
from megcal_core.model import CalibratorModel, Pose, predict
from megcal_core.simulate import simulate_session

REALISTIC = 1.1e-13  # T per sample: 5 fT/sqrt(Hz) at 1 kHz


def _fit(sim, amplitudes, sigma, **kwargs):
    return calibrate_amplitudes(sim.device, sim.calibrator, amplitudes, sigma, **kwargs)


def _sd(result):
    return np.array([c.position_sd if c.position_sd is not None else np.nan for c in result.document.channels])


def test_noiseless_recovery_is_exact(session_306):
    sim = session_306
    # a tiny sigma only sets the weights; the data are exact
    result = _fit(sim, sim.amplitudes, np.full(sim.amplitudes.shape, 1e-18))
    err = sensor_errors(result.fitted, sim.truth)
    assert err.position.max() < 1e-6  # 1 micrometre, the bound
    assert np.rad2deg(err.normal.max()) < 1e-3
    assert err.gain.max() < 1e-4
    assert not any(c.flags for c in result.document.channels)
    assert result.document.passed


@pytest.mark.parametrize("noise_factor", [1, 100])
def test_noisy_fit_reaches_the_cramer_rao_bound_and_reports_honest_sds(session_306, noise_factor):
    sim = session_306
    cal = CalibratorModel.from_contract(sim.calibrator)
    ratios, honesty = [], []
    for seed in range(3):
        M, S = sim.noisy_amplitudes(seed)
        dM = (M - sim.amplitudes) * noise_factor
        S = S * noise_factor
        result = _fit(sim, sim.amplitudes + dM, S)
        err = sensor_errors(result.fitted, sim.truth)
        crb = cramer_rao(sim.truth, cal, S)
        ratios.append(np.sqrt(np.mean(err.position**2)) / crb.rms_position())
        honesty.append(np.sqrt(np.mean((err.position / _sd(result)) ** 2)))
        chans = result.document.channels
        normal_sd = np.array([c.normal_sd for c in chans])
        gain_sd = np.array([c.gain_sd for c in chans])
        honesty.append(np.sqrt(np.mean((err.normal / normal_sd) ** 2)))
        signed_gain = result.geometry.sensors.gains - sim.truth.sensors.gains
        honesty.append(np.sqrt(np.mean((signed_gain / gain_sd) ** 2)))
    # the RMS over 306 sensors of a 3-D error scatters by ~2.3% around its expectation;
    # 1.2 leaves room for that and nothing else
    assert max(ratios) < 1.2, ratios
    # position, normal and gain sds alike: the band for RMS(error / reported sd)
    assert all(0.7 <= h <= 1.4 for h in honesty), honesty


def test_robust_over_seeds_and_noise_levels():
    # the failure modes of a plain Gauss-Newton: flipped normals, runaway gains, bad minima.
    # Every sensor must land within 6 of its own reported sds (a 3-D Gaussian error exceeds
    # 6 sd with probability ~1e-7 per sensor) and every gain must stay near 1.
    for seed in range(6):
        for factor in (1, 30, 300):
            sim = simulate_session(160, seed=100 + seed, noise=REALISTIC * factor)
            M, S = sim.noisy_amplitudes(seed)
            result = _fit(sim, M, S)
            err = sensor_errors(result.fitted, sim.truth)
            chans = result.document.channels
            nan = float("nan")
            sd = np.array([c.position_sd if c.position_sd is not None else nan for c in chans])
            normal_sd = np.array([c.normal_sd if c.normal_sd is not None else nan for c in chans])
            gain_sd = np.array([c.gain_sd if c.gain_sd is not None else nan for c in chans])
            flagged = [i for i, c in enumerate(chans) if c.flags and not c.flags[0].startswith("uncertain")]
            assert not flagged, (seed, factor, flagged)
            assert np.all(err.position < 6 * sd + 1e-9), (seed, factor, np.nanmax(err.position / sd))
            assert np.all(err.normal < 6 * normal_sd + 1e-9), (seed, factor, np.nanmax(err.normal / normal_sd))
            gain_err = np.abs(result.geometry.sensors.gains - sim.truth.sensors.gains)
            assert np.all(gain_err < 6 * gain_sd + 1e-9), (seed, factor, np.nanmax(gain_err / gain_sd))


def test_invariant_to_a_rigid_motion_of_the_whole_truth():
    """Moving the helmet, its nominal geometry and the truth together moves the result with them."""
    base = simulate_session(120, seed=7)
    motion = Pose(rotvec_to_matrix(np.array([0.3, -0.2, 0.5])), np.array([0.04, -0.03, 0.02]))
    channels = [
        c.model_copy(update={"position": tuple(motion.apply(c.position)), "normal": tuple(motion.rotate(c.normal))})
        for c in base.device.channels
    ]
    moved_device = base.device.model_copy(update={"channels": channels})
    moved_truth = base.truth.transformed(motion)
    cal = CalibratorModel.from_contract(base.calibrator)
    M, S = base.noisy_amplitudes(1)
    moved_M = M + (predict(moved_truth, cal).value - base.amplitudes)  # the same noise on the moved data
    a = _fit(base, M, S).document
    b = calibrate_amplitudes(moved_device, base.calibrator, moved_M, S).document
    pa = motion.apply(np.array([c.position for c in a.channels]))
    pb = np.array([c.position for c in b.channels])
    # both fits converge to the same optimum to their step tolerance (1e-10 m); the starting
    # grids differ (they are axis-aligned), so agreement to 1e-8 m shows equivariance, not luck
    np.testing.assert_allclose(pb, pa, atol=1e-8)
    na = motion.rotate(np.array([c.normal for c in a.channels]))
    np.testing.assert_allclose(np.array([c.normal for c in b.channels]), na, atol=1e-7)


def test_output_frame_is_fixed_to_the_nominal_helmet(session_306):
    sim = session_306
    M, S = sim.noisy_amplitudes(0)
    result = _fit(sim, M, S)
    nominal = np.array([c.position for c in sim.device.channels])
    fitted = np.array([c.position for c in result.document.channels])
    # the best rigid motion from the output onto nominal is the identity: the mean displacement
    # and the mean moment of the displacements about the centroid both vanish to rounding
    assert np.linalg.norm(np.mean(fitted - nominal, axis=0)) < 1e-12
    c = nominal.mean(axis=0)
    torque = np.sum(np.cross(fitted - c, nominal - c), axis=0) / np.sum((nominal - c) ** 2)
    assert np.linalg.norm(torque) < 1e-12
    gmean = np.exp(np.mean(np.log([c.intensity for c in result.document.coils])))
    assert abs(gmean - 1) < 1e-12


def test_lm_is_never_worse_than_simplex():
    sim = simulate_session(60, seed=11, noise=REALISTIC * 100)
    M, S = sim.noisy_amplitudes(2)
    lm = sensor_errors(_fit(sim, M, S).fitted, sim.truth)
    simplex = sensor_errors(_fit(sim, M, S, method="simplex").fitted, sim.truth)
    rms = lambda e: np.sqrt(np.mean(e.position**2))  # noqa: E731
    assert rms(lm) <= 1.05 * rms(simplex)


def test_a_channel_started_in_the_wrong_basin_is_started_again():
    from dataclasses import replace

    from functools import partial

    from megcal_core.quality import QualityLimits
    from megcal_core.sensors import SensorArray
    from megcal_core.solvers.fit import Problem
    from megcal_core.solvers.lm import _restart_misfits, solve_lm

    sim = simulate_session(160, seed=8)
    M, S = sim.noisy_amplitudes(0)
    cal = CalibratorModel.from_contract(sim.calibrator)
    # start from the truth, but throw three sensors 2 cm off with their normals turned inwards
    truth = sim.truth.sensors
    wrong = [5, 60, 121]
    positions, rotations = truth.positions.copy(), truth.rotations.copy()
    positions[wrong] += 0.02 * truth.normals[wrong]
    rotations[wrong] = rotations[wrong] @ rotvec_to_matrix(np.array([np.pi * 0.9, 0.0, 0.0]))
    start = replace(sim.truth, sensors=truth.replace(positions=positions, rotations=rotations))
    first = solve_lm(M, S, cal, start, loss="huber")
    assert first.chi2_per_dof > 10  # the premise: they are stuck
    channels, coils = np.ones(160, bool), np.ones(31, bool)
    nominal = SensorArray.from_device(sim.device)
    problem = Problem(M, S, cal, start, nominal, channels, coils, "huber", QualityLimits())
    solve = partial(solve_lm, M, S, cal, twist=first.twist, loss="huber")
    again = _restart_misfits(problem, first, solve, coils)
    # back at the noise: chi2/dof within the scatter of ~4900 residuals (2%) plus model-free slack
    assert again.chi2_per_dof < 1.1
    err = sensor_errors(again.geometry, sim.truth).position
    assert np.max(err[wrong]) < 1e-4
