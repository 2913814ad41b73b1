"""The seed paper's Nelder-Mead calibration (method="simplex") on simulated sessions."""

import dataclasses
import functools

import numpy as np
import pytest

from megcal_core import initial
from megcal_core.metrics import sensor_errors
from megcal_core.model import CalibratorModel, Geometry, predict
from megcal_core.sensors import SensorArray
from megcal_core.simulate import simulate_session
from megcal_core.solvers.fit import FitStatus
from megcal_core.solvers.simplex import _sphere_rotation, solve_simplex


@functools.lru_cache(maxsize=None)
def _case(n_sensors, seed):
    """A noiseless session and the paper's initial geometry for it."""
    sim = simulate_session(n_sensors=n_sensors, seed=seed)
    nominal = SensorArray.from_device(sim.device)
    cal = CalibratorModel.from_contract(sim.calibrator)
    pose = initial.calibrator_pose(cal, initial.fit_dipoles(nominal, sim.amplitudes))
    return sim, cal, Geometry(nominal, pose, np.ones(len(cal)))


@functools.lru_cache(maxsize=None)
def _noiseless_fit(n_sensors, seed):
    sim, cal, init = _case(n_sensors, seed)
    M = sim.amplitudes
    return solve_simplex(M, np.ones_like(M), cal, init)


def test_noiseless_meets_the_papers_claim():
    sim, _, init = _case(60, 3)
    res = _noiseless_fit(60, 3)
    err = sensor_errors(res.geometry, sim.truth)
    before = sensor_errors(init, sim.truth)
    # the paper's claim: under 4 mm for every sensor after the roto-translation,
    # starting from nominal positions that are off by up to 17 mm
    assert before.position.max() > 5e-3
    assert err.position.max() < 4e-3
    # the default simplex stops below 10 um, so noiseless data should come out
    # far better than the claim; 0.1 mm catches a loosened tolerance
    assert err.position.max() < 1e-4
    # 1 mrad is the default xatol on an angle; the normals are ~0.2 mrad off
    assert err.normal.max() < 1e-3
    # eq. (12) against exact coils; the intensities stay within 1e-4 of 1, so
    # the S-I scale trade is negligible and gains are absolute to ~1e-4
    assert err.gain.max() < 1e-3
    assert np.all(res.geometry.sensors.gains > 0)


def test_diagnostics_are_populated():
    sim, cal, _ = _case(60, 3)
    res = _noiseless_fit(60, 3)
    assert res.status is FitStatus.SETTLED and res.status.success and "converged" in res.message
    assert 1 <= res.nit < 20
    assert res.displacement_history.shape == (res.nit,)
    assert res.rho_history.shape == (res.nit + 1,)
    # the first sweep moves sensors by centimetres, the last by under tol_displacement
    assert res.displacement_history[0] > 5e-3
    assert res.displacement_history[-1] < 1e-3
    # every NM run needs at least its initial simplex (6 or 7 evaluations)
    assert res.nfev > 7 * (60 + 31) * res.nit
    assert res.nm_failures == 0
    # noiseless data: the correlations reach 1 to within the simplex tolerance
    assert res.rho > 1 - 1e-8
    assert np.all(res.sensor_correlation > 1 - 1e-8)
    assert np.all(res.coil_correlation > 1 - 1e-8)
    # the model reproduces the data to the accuracy of the geometry (~1e-4 relative)
    np.testing.assert_allclose(res.predicted, sim.amplitudes, atol=1e-3 * np.abs(sim.amplitudes).max())
    # exact coils stay rigid, so the Kabsch pose places them within 0.1 mm of the fitted centres
    assert np.abs(res.geometry.coil_centers(cal) - res.coil_centers).max() < 1e-4
    np.testing.assert_allclose(np.linalg.norm(res.coil_normals, axis=1), 1.0, atol=1e-12)


def test_masks_keep_initial_values_and_leave_the_data_out():
    sim, cal, init = _case(40, 5)
    sensor_mask = np.ones(40, bool)
    sensor_mask[[0, 7, 21]] = False
    coil_mask = np.ones(31, bool)
    coil_mask[[4, 30]] = False
    out = ~(sensor_mask[:, None] & coil_mask[None, :])

    def fit(garbage):
        M = np.where(out, garbage, sim.amplitudes)
        return solve_simplex(M, np.ones_like(M), cal, init, sensor_mask=sensor_mask, coil_mask=coil_mask)

    a, b = fit(1e-9), fit(np.nan)
    # data outside the masks never enter a sum: any values there, NaN included, give the same fit
    np.testing.assert_array_equal(a.geometry.sensors.positions, b.geometry.sensors.positions)
    np.testing.assert_array_equal(a.geometry.intensities, b.geometry.intensities)

    s0, s = init.sensors, a.geometry.sensors
    np.testing.assert_array_equal(s.positions[~sensor_mask], s0.positions[~sensor_mask])
    np.testing.assert_array_equal(s.rotations[~sensor_mask], s0.rotations[~sensor_mask])
    np.testing.assert_array_equal(s.gains[~sensor_mask], s0.gains[~sensor_mask])
    np.testing.assert_array_equal(a.coil_centers[~coil_mask], init.coil_centers(cal)[~coil_mask])
    np.testing.assert_array_equal(a.geometry.intensities[~coil_mask], init.intensities[~coil_mask])
    assert np.all(np.isnan(a.sensor_correlation[~sensor_mask]))
    assert np.all(np.isnan(a.coil_correlation[~coil_mask]))
    np.testing.assert_array_equal(a.coil_normals[~coil_mask], init.pose.rotate(cal.normals)[~coil_mask])
    assert np.all(a.predicted[out] == 0)
    # sigma is checked only where data are used: a dead channel may carry inf
    sigma = np.where(out, np.inf, 1.0)
    c = solve_simplex(sim.amplitudes, sigma, cal, init, sensor_mask=sensor_mask, coil_mask=coil_mask, max_sweeps=0)
    assert c.nit == 0
    # the fitted sensors still meet the paper's 4 mm
    assert sensor_errors(a.geometry, sim.truth).position[sensor_mask].max() < 4e-3


def test_rigid_coils_when_not_fitted():
    sim, cal, init = _case(40, 6)
    M = sim.amplitudes
    res = solve_simplex(M, np.ones_like(M), cal, init, fit_coils=False)
    # coils stay where step 1 put them, a rigid copy of the calibrator: Kabsch is exact
    np.testing.assert_allclose(res.geometry.coil_centers(cal), res.coil_centers, atol=1e-12)
    np.testing.assert_array_equal(res.geometry.intensities, init.intensities)
    # exact intensities and a rigid calibrator: the sensors alone still meet 4 mm
    assert sensor_errors(res.geometry, sim.truth).position.max() < 4e-3


def test_sphere_only():
    sim, cal, init = _case(40, 6)
    M = sim.amplitudes
    res = solve_simplex(M, np.ones_like(M), cal, init, max_sweeps=0)
    assert res.nit == 0 and res.status is FitStatus.ITERATION_LIMIT and not res.status.success
    assert res.rho_history.shape == (1,) and res.displacement_history.shape == (0,)
    np.testing.assert_array_equal(res.geometry.sensors.positions, init.sensors.positions)
    # step 1 can only improve on the starting pose's correlation (NM starts there)
    rho0 = np.corrcoef(M.ravel(), predict(init, cal).value.ravel())[0, 1]
    assert res.rho >= rho0


def test_noisy_data_stay_within_the_claim():
    sim = simulate_session(n_sensors=40, seed=8)
    _, cal, init = _case(40, 8)
    M, sigma = sim.noisy_amplitudes(1)
    res = solve_simplex(M, sigma, cal, init)
    # 5 fT/sqrt(Hz) leaves an amplitude SNR of ~1e4 on the weakest sensor, so
    # the paper's 4 mm should hold for every sensor, noise included
    assert res.status is FitStatus.SETTLED
    assert sensor_errors(res.geometry, sim.truth).position.max() < 4e-3


def test_euler_chart_is_regular_at_the_start():
    np.testing.assert_allclose(_sphere_rotation(np.zeros(3)), np.eye(3), atol=1e-15)
    # plain z-y-z angles at (0, 0, 0) turn about z twice; the chart must span
    # all three axes there or NM could not rotate the sphere about x
    h = 1e-6
    cols = []
    for a in range(3):
        R = _sphere_rotation(h * np.eye(3)[a])
        cols.append([R[2, 1], R[0, 2], R[1, 0]])
    assert np.linalg.matrix_rank(np.array(cols) / h, tol=0.1) == 3


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"amplitudes": np.zeros((5, 31))}, r"shape \(n_sensors, n_coils\) = \(40, 31\)"),
        ({"amplitudes": np.full((40, 31), np.nan)}, "amplitudes must be finite"),
        ({"sigma": np.zeros((40, 31))}, "sigma must be finite and positive"),
        ({"sigma": np.ones((3, 3))}, "sigma must broadcast"),
        ({"sensor_mask": np.ones(39, bool)}, r"sensor_mask must be a boolean array of shape \(40,\)"),
        ({"coil_mask": np.eye(31, dtype=bool)[0]}, "coil_mask must select at least 3"),
        ({"tol_displacement": 0.0}, "tol_displacement must be a positive"),
        ({"max_sweeps": -1}, "max_sweeps must be a non-negative integer"),
        ({"nm_options": {"xtol": 1e-3}}, "unknown"),
    ],
)
def test_validation(kwargs, match):
    sim, cal, init = _case(40, 6)
    args = {"amplitudes": sim.amplitudes, "sigma": np.ones((40, 31))}
    args.update(kwargs)
    rest = {k: v for k, v in args.items() if k not in ("amplitudes", "sigma")}
    with pytest.raises(ValueError, match=match):
        solve_simplex(args["amplitudes"], args["sigma"], cal, init, **rest)


def test_rejects_shapes_that_see_the_twist_about_the_normal():
    sim, cal, init = _case(40, 6)
    bad = dataclasses.replace(init, sensors=init.sensors.replace(twist=np.ones(len(init.sensors), bool)))
    with pytest.raises(ValueError, match="rotation about their normal"):
        solve_simplex(sim.amplitudes, 1.0, cal, bad)


def test_the_euler_chart_constant_is_the_quarter_turn_it_names():
    # written out so that importing the solver needs no scipy.spatial; exact to rounding
    from megcal_core.frames import euler_to_matrix
    from megcal_core.solvers import simplex

    np.testing.assert_allclose(simplex._EULER_CHART, euler_to_matrix(0.0, np.pi / 2, 0.0), atol=1e-15)
