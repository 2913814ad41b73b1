"""Unit tests of the engine's small parts: frames, quality flags and gates, the initialisation, argument checks."""

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from megcal_core._validate import _check_option, _validate_type
from megcal_core.calibrate import calibrate, calibrate_amplitudes
from megcal_core.frames import (
    angle_between,
    euler_to_matrix,
    frame_from_normal,
    kabsch,
    rotation_between,
    rotvec_to_matrix,
    skew,
    spherical_to_unit,
    tangent_basis,
    unit_to_spherical,
)
from megcal_core.forward import coil_fields
from megcal_core.initial import calibrator_pose, coil_sign_votes, fit_dipoles, fit_sphere, sensor_starts
from megcal_core.model import CalibratorModel
from megcal_core.quality import (
    QualityLimits, channel_flags, coil_flags, gain_scale, gates, misfit_channels, misfit_coils, misplaced_coils,
)
from megcal_core.sensors import SensorArray
from megcal_core.simulate import calibrator_positions, simulate_session
from megcal_core.solvers.fit import FitStatus

# ---------------------------------------------------------------- frames


def test_rotvec_matches_rodrigues_by_hand(rng):
    w = rng.normal(size=(5, 3))
    theta = np.linalg.norm(w, axis=1)[:, None, None]
    K = skew(w / theta[..., 0])
    by_hand = np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K
    np.testing.assert_allclose(rotvec_to_matrix(w), by_hand, atol=1e-14)
    assert rotvec_to_matrix(np.zeros((2, 4, 3))).shape == (2, 4, 3, 3)
    np.testing.assert_array_equal(rotvec_to_matrix(np.zeros(3)), np.eye(3))


def test_skew_is_the_cross_product(rng):
    v, a = rng.normal(size=(2, 3))
    np.testing.assert_allclose(skew(v) @ a, np.cross(v, a), atol=1e-15)


def test_euler_is_the_papers_z_y_z_product():
    def rz(a):
        return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])

    def ry(a):
        return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])

    np.testing.assert_allclose(euler_to_matrix(0.3, -1.1, 2.0), rz(0.3) @ ry(-1.1) @ rz(2.0), atol=1e-14)


@pytest.mark.parametrize("b", [[0.0, 1.0, 0.0], [0.6, 0.0, 0.8], [0.0, 0.0, -1.0]], ids=["orthogonal", "oblique", "antiparallel"])
def test_rotation_between_maps_a_onto_b(b):
    a = np.array([0.0, 0.0, 1.0])
    R = rotation_between(a, np.array(b))
    np.testing.assert_allclose(R @ a, b, atol=1e-12)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_frames_and_spherical_angles_round_trip(rng):
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    F = frame_from_normal(n)
    np.testing.assert_allclose(F.transpose(0, 2, 1) @ F, np.broadcast_to(np.eye(3), F.shape), atol=1e-12)
    assert np.all(np.linalg.det(F) > 0)
    np.testing.assert_allclose(F[..., 2], n, atol=1e-15)
    e1, e2 = tangent_basis(n)
    np.testing.assert_allclose(np.cross(e1, e2), n, atol=1e-12)
    np.testing.assert_allclose(spherical_to_unit(*unit_to_spherical(n)), n, atol=1e-12)


def test_kabsch_recovers_a_weighted_rigid_motion(rng):
    P = rng.normal(size=(20, 3))
    R = Rotation.from_rotvec([0.4, -0.2, 1.0]).as_matrix()
    t = np.array([0.01, -0.02, 0.03])
    Q = P @ R.T + t
    R2, t2 = kabsch(P, Q)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-12)
    # an outlier with zero weight changes nothing; with weight it would
    Q_bad = Q.copy()
    Q_bad[0] += 1.0
    w = np.ones(20)
    w[0] = 0.0
    np.testing.assert_allclose(kabsch(P, Q_bad, w)[0], R, atol=1e-12)
    assert not np.allclose(kabsch(P, Q_bad)[0], R, atol=1e-3)
    with pytest.raises(ValueError, match=r"two \(n, 3\) point sets"):
        kabsch(P, Q[:5])


def test_angle_between_is_exact_near_zero_and_pi():
    a = np.array([1.0, 0.0, 0.0])
    assert angle_between(a, [np.cos(1e-9), np.sin(1e-9), 0.0]) == pytest.approx(1e-9, rel=1e-6)
    assert angle_between(a, [-1.0, 1e-9, 0.0]) == pytest.approx(np.pi - 1e-9, rel=1e-12)
    assert angle_between(2 * a, [0.0, 5.0, 0.0]) == pytest.approx(np.pi / 2)  # scale-free


# ---------------------------------------------------------------- initial


def test_fit_sphere_recovers_centre_and_radius(rng):
    u = rng.normal(size=(40, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    center, radius = fit_sphere(np.array([0.01, -0.02, 0.03]) + 0.12 * u)
    np.testing.assert_allclose(center, [0.01, -0.02, 0.03], atol=1e-12)
    assert radius == pytest.approx(0.12, rel=1e-12)


@pytest.fixture(scope="module")
def small():
    sim = simulate_session(80, seed=5)
    return sim, CalibratorModel.from_contract(sim.calibrator), SensorArray.from_device(sim.device)


def test_dipole_fit_and_pose_land_near_the_truth(small):
    sim, cal, nominal = small
    dipoles = fit_dipoles(nominal.with_accuracy("point"), sim.amplitudes)
    true_centers = sim.truth.coil_centers(cal)
    # nominal sensors are up to 1.7 cm off (a 2 cm cube), so the dipoles are centimetres off, not more
    assert np.max(np.linalg.norm(dipoles.positions - true_centers, axis=1)) < 0.03
    assert np.all(dipoles.relative_residual < 0.5)
    pose = calibrator_pose(cal, dipoles)
    assert np.linalg.norm(pose.translation - sim.truth.pose.translation) < 0.01


def test_coil_sign_votes_undo_a_flip(small):
    sim, cal, nominal = small
    flip = np.ones(31)
    flip[[2, 9]] = -1
    votes = coil_sign_votes(nominal, sim.amplitudes * flip, sim.amplitude_sigma(), sim.truth.coil_centers(cal), sim.truth.coil_moments(cal))
    np.testing.assert_array_equal(np.sign(votes), flip)
    # nominal sensors up to 1.7 cm off: still most of every coil's channels' weight agrees
    assert np.all(np.abs(votes) > 0.5), votes


def test_a_coil_carrying_another_coils_field_is_misplaced():
    # 31 coils on a 5.5 cm sphere, ~35 mm apart; first dipoles scattered by 4 mm per axis about
    # their places, as nominal sensors 5 mm off leave them (7 mm RMS, up to 13 mm in the MNE world)
    places = calibrator_positions(0.055, 31)
    dipoles = places + np.random.default_rng(0).normal(0, 0.004, places.shape)
    everyone, limits = np.ones(31, bool), QualityLimits()
    assert misplaced_coils(places, dipoles, everyone, limits) == {}
    swapped = dipoles.copy()
    swapped[[3, 20]] = swapped[[20, 3]]
    flags = misplaced_coils(places, swapped, everyone, limits)
    assert sorted(flags) == [3, 20] and "coil 20's" in flags[3] and "coil 3's" in flags[20], flags
    # a partner whose dipole stands between the two places is named by the other's
    swapped[20] = 0.5 * (places[3] + places[20])
    flags = misplaced_coils(places, swapped, everyone, limits)
    assert sorted(flags) == [3, 20] and "coil 3's field sits at its place" in flags[20], flags
    # a coil already left out (dead) is not judged
    assert 3 not in misplaced_coils(places, swapped, np.arange(31) != 3, limits)


def test_a_coils_sign_is_not_decided_by_the_reversed_channels_nearest_it(small):
    # each coil's four strongest channels reversed: summed as model * reading they outweigh the
    # other 76 channels (asserted, so that the vote is what rescues the signs), one vote each they do not
    sim, cal, nominal = small
    centers, moments = sim.truth.coil_centers(cal), sim.truth.coil_moments(cal)
    for k in (2, 9, 20):
        M = sim.amplitudes.copy()
        nearest = np.argsort(-np.abs(M[:, k]))[:4]
        M[nearest, k] *= -1
        model = coil_fields(nominal, centers, moments).value
        assert np.sum(model[:, k] * M[:, k]) < 0
        assert coil_sign_votes(nominal, M, sim.amplitude_sigma(), centers, moments)[k] > 0


def test_sensor_starts_are_closer_than_nominal(small):
    sim, cal, nominal = small
    starts = sensor_starts(nominal, sim.amplitudes, np.full(sim.amplitudes.shape, 1e-15),
                           sim.truth.coil_centers(cal), sim.truth.coil_moments(cal))
    before = np.linalg.norm(nominal.positions - sim.truth.sensors.positions, axis=1)
    after = np.linalg.norm(starts.positions - sim.truth.sensors.positions, axis=1)
    # a 4-point grid over +-12 mm: each start is within a grid step (8 mm) of the truth in each axis
    assert np.median(after) < np.median(before)
    assert np.max(after) < np.sqrt(3) * 0.008


# ---------------------------------------------------------------- quality


def test_coil_flags_name_dead_and_non_dipolar_coils():
    M = np.ones((20, 3))
    S = np.full((20, 3), 0.01)
    S[:, 1] = 10.0  # snr 0.1
    flags = coil_flags(M, S, np.array([0.1, 0.1, 0.95]), np.ones(20, bool), QualityLimits())
    assert flags[0] == [] and flags[1][0].startswith("dead") and flags[2][0].startswith("poor_dipole_fit")


def test_a_channels_noise_is_judged_against_its_own_kind():
    # a Vectorview site: two planar gradiometers (T/m, noise 6.6e-12) and a magnetometer (T, 1.1e-13),
    # 20 sites on a line 3 cm apart; channel 2 is a magnetometer at 50x its noise, channel 3 a
    # gradiometer at its own
    kinds = np.array(["planar_gradiometer", "planar_gradiometer", "magnetometer"] * 20)
    positions = np.repeat(np.arange(20) * 0.03, 3)[:, None] * np.array([1.0, 0.0, 0.0])
    noise = np.where(kinds == "magnetometer", 1.1e-13, 6.6e-12)
    noise[2] *= 50
    lockin = SimpleNamespace(robust_noise=noise, peak_to_peak=np.full(60, 1e-9), max_step=5 * noise)
    flags = channel_flags([lockin], positions, kinds, QualityLimits())
    assert flags[2] == ["noisy: 50x the noise of its neighbours"]
    assert all(f == [] for i, f in enumerate(flags) if i != 2)
    # judged blind to kinds, the 50x magnetometer's 5.5e-12 T passes beside the gradiometers' 6.6e-12 T/m
    assert not any(channel_flags([lockin], positions, ["magnetometer"] * 60, QualityLimits()))


def test_misfit_channels_by_chi2_and_coils_by_spread_outliers():
    rng = np.random.default_rng(0)
    r = rng.normal(size=(100, 31))
    r[7] *= 10  # chi2 ~ 3100 over 24 dof
    limits = QualityLimits()
    channels = misfit_channels(r, np.ones(100, bool), np.ones(31, bool), np.full(100, 7), limits)
    assert list(channels) == [7] and "over 24 degrees of freedom" in channels[7]
    r = rng.normal(size=(100, 31))
    r[:10, 4] = 8.0  # one coil wrong at 10% of channels
    coils = misfit_coils(r, np.ones(100, bool), np.ones(31, bool), limits)
    assert list(coils) == [4]
    r[:10, :] = 8.0  # every coil at the same channels: the channels are to blame, not the coils
    assert misfit_coils(r, np.ones(100, bool), np.ones(31, bool), limits) == {}
    # one coil wrong at every channel, which dragged the sensors' fits into outliers at 6 of 100
    # channels for every other coil: its median channel tells it apart
    r = rng.normal(size=(100, 31))
    r[rng.random(r.shape) < 0.06] = 8.0
    r[:, 4] = 70.0
    assert list(misfit_coils(r, np.ones(100, bool), np.ones(31, bool), limits)) == [4]
    r[:, :20] = 70.0  # most coils wrong at every channel: the model is
    assert misfit_coils(r, np.ones(100, bool), np.ones(31, bool), limits) == {}


def test_a_channel_whitened_by_an_estimated_noise_is_flagged_as_often_as_the_limit_says():
    """A block's coils share one noise band: each channel's 31 residuals are whitened by one
    noise measured on nu = 70 (35 bins), so their chi2 is 24 F(24, 70), whose tail the chi2
    limit underrates (at 1e-6 it flags 180x too often). At misfit_probability 1e-3 over
    200,000 channels, 200 flags are expected: a binomial's 3 sd is 42."""
    rng = np.random.default_rng(3)
    n, nu, limits = 200_000, 70, QualityLimits(misfit_probability=1e-3)
    # a fit of 7 parameters leaves 24 independent residuals of the 31 (the rest zero here)
    r = np.zeros((n, 31))
    r[:, :24] = rng.standard_normal((n, 24)) / np.sqrt(rng.chisquare(nu, (n, 1)) / nu)
    mask, coils, params = np.ones(n, bool), np.ones(31, bool), np.full(n, 7)
    flagged = misfit_channels(r, mask, coils, params, limits, noise_dof=np.full(31, nu))
    assert abs(len(flagged) - 200) < 42, len(flagged)
    assert "its noise measured on 70" in next(iter(flagged.values()))
    assert len(misfit_channels(r, mask, coils, params, limits)) > 3 * 200  # as if the noise were known
    # no noise bins (nu = 0, a lone recording's empty band) leaves the noise unknown: chi2's limit
    assert misfit_channels(r, mask, coils, params, limits, noise_dof=np.zeros(31)) == misfit_channels(r, mask, coils, params, limits)
    # pooled over 31 coil-by-coil recordings (nu ~ 2000) the two limits agree to 1%
    r[:, :24] = rng.standard_normal((n, 24)) / np.sqrt(rng.chisquare(2170, (n, 1)) / 2170)
    assert abs(len(misfit_channels(r, mask, coils, params, limits, noise_dof=np.full(31, 2170))) - 200) < 42


def test_gates_pass_and_fail_at_their_limits():
    limits = QualityLimits()
    good = dict(flagged_fraction=0.0, uncertain_fraction=0.2, chi2_per_dof=1.0, max_displacement=0.01, coils_outside=0,
                coil_clearance=0.03, pose_sd=1e-6, pose_residual=1e-4, converged=True, fit_message="ok",
                gain_factor=(1.02, "magnetometer"), limits=limits)
    assert all(g.passed for g in gates(**good))
    for change, name in [({"converged": False}, "converged"), ({"coils_outside": 1}, "calibrator_inside"),
                         ({"coil_clearance": 0.005}, "calibrator_clearance"), ({"pose_sd": 0.01}, "calibrator_pose_sd"),
                         ({"chi2_per_dof": 5.0}, "chi2_per_dof"), ({"gain_factor": (100.0, "planar_gradiometer")}, "gain_scale"),
                         ({"flagged_fraction": 0.06}, "flagged_fraction"), ({"uncertain_fraction": 0.3}, "uncertain_fraction")]:
        failed = [g.name for g in gates(**{**good, **change}) if not g.passed]
        assert failed == [name]


def test_gain_scale_is_the_worst_kinds_median_factor_from_nominal():
    kinds = np.array(["magnetometer"] * 4 + ["planar_gradiometer"] * 4)
    nominal = np.array([1.0] * 4 + [2.0] * 4)
    gains = np.array([1.01, 0.99, 1.02, 5.0, 0.02, 0.02, 0.02, 2.0])  # one magnetometer far off; the gradiometers' units
    calibrated = np.ones(8, bool)
    factor, kind = gain_scale(gains, nominal, kinds, calibrated)
    assert kind == "planar_gradiometer" and factor == pytest.approx(100.0)
    calibrated[4:] = False  # a kind with no calibrated channel says nothing
    assert gain_scale(gains, nominal, kinds, calibrated) == (pytest.approx(1.015), "magnetometer")


# ---------------------------------------------------------------- checks and status


def test_validation_helpers_say_what_was_expected():
    assert _check_option("method", "lm", ("lm", "simplex")) == "lm"
    with pytest.raises(ValueError, match=r"method must be 'lm' or 'simplex'; got 'trf'"):
        _check_option("method", "trf", ("lm", "simplex"))
    with pytest.raises(TypeError, match="limits must be a QualityLimits; got dict"):
        _validate_type({}, QualityLimits, "limits", "a QualityLimits")


class _Exploding:
    """A recording that must never be read: it proves the checks ran before the lock-in."""

    shape = (80, 1000)

    def __getitem__(self, key):
        raise AssertionError("the lock-in started before the arguments were checked")

    def __array__(self, *args, **kwargs):
        raise AssertionError("the lock-in started before the arguments were checked")


@pytest.mark.parametrize("kwargs, message", [
    ({"method": "trf"}, "method must be 'lm' or 'simplex'; got 'trf'"),
    ({"loss": "l2"}, "loss must be 'linear', 'huber' or 'cauchy'; got 'l2'"),
    ({"accuracy": "high"}, "accuracy must be 'point', 'normal' or 'accurate'; got 'high'"),
])
def test_arguments_are_checked_before_any_lock_in(small, kwargs, message):
    sim, *_ = small
    with pytest.raises(ValueError, match=message):
        calibrate(sim.device, sim.calibrator, sim.session, [_Exploding()] * 31, **kwargs)


def test_a_fit_stopped_by_its_iteration_limit_fails_the_convergence_gate(small, monkeypatch):
    from megcal_core.solvers import lm

    sim, *_ = small
    M, S = sim.noisy_amplitudes(0)
    monkeypatch.setattr(lm, "solve_lm", _with_iterations(lm.solve_lm, 1))
    doc = calibrate_amplitudes(sim.device, sim.calibrator, M, S).document
    assert doc.fit.status == FitStatus.ITERATION_LIMIT.value and not doc.fit.success
    gate = {g.name: g for g in doc.gates}["converged"]
    assert not gate.passed and "iteration limit" in gate.message and not doc.passed


def _with_iterations(solve, n):
    def limited(*args, **kwargs):
        return solve(*args, **{**kwargs, "max_iterations": n})

    return limited


def test_the_stages_are_pure_and_hand_on_frozen_results(small):
    import dataclasses

    sim, *_ = small
    M, S = sim.noisy_amplitudes(0)
    M0, S0 = M.copy(), S.copy()
    a = calibrate_amplitudes(sim.device, sim.calibrator, M, S)
    b = calibrate_amplitudes(sim.device, sim.calibrator, M, S)
    np.testing.assert_array_equal(M, M0)  # the inputs are not touched
    np.testing.assert_array_equal(S, S0)
    np.testing.assert_array_equal(a.geometry.sensors.positions, b.geometry.sensors.positions)  # same in, same out
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.fit.status = FitStatus.STEP


def test_wrong_types_are_named_before_any_lock_in(small):
    sim, *_ = small
    with pytest.raises(TypeError, match="session must be a megcal_core.contract.Session; got dict"):
        calibrate(sim.device, sim.calibrator, {}, [_Exploding()] * 31)
    with pytest.raises(TypeError, match="progress must be a callable"):
        calibrate(sim.device, sim.calibrator, sim.session, [_Exploding()] * 31, progress=3)
