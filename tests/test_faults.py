"""Recordings as they really come: every fault of issue 4 planted in one realistic session."""

import numpy as np
import pytest

from megcal_core.calibrate import calibrate, calibrate_amplitudes
from megcal_core.errors import SessionError
from megcal_core.metrics import cramer_rao, sensor_errors
from megcal_core.model import CalibratorModel
from megcal_core.simulate import Faults, simulate_session

N_SENSORS = 306
DEAD_COIL, FLAT, NOISY = 7, 10, 20


@pytest.fixture(scope="module")
def hostile():
    faults = Faults(
        offset=2e-9, drift=5e-11, mains=5e-12, mains_frequency=50.0,
        dead_coils=(DEAD_COIL,), flat_channels=(FLAT,), noisy_channels={NOISY: 100.0},
    )
    sim = simulate_session(
        N_SENSORS, noise=1.1e-13, seed=3, duration=10.03, drive_frequency=12.5,
        drive_phase=0.9, phase_known=False, faults=faults,
    )
    result = calibrate(sim.device, sim.calibrator, sim.session, [sim.recording(k, np.float32) for k in range(31)])
    return sim, result


def test_exactly_the_planted_faults_are_flagged(hostile):
    _, result = hostile
    doc = result.document
    flagged_coils = [c.index for c in doc.coils if c.flags]
    assert flagged_coils == [DEAD_COIL]
    assert doc.coils[DEAD_COIL].flags[0].startswith("dead")
    flagged = {i: c.flags for i, c in enumerate(doc.channels) if c.flags}
    assert flagged[FLAT][0].startswith("flat")
    assert flagged[NOISY][0].startswith("noisy")
    good_flagged = set(flagged) - {FLAT, NOISY}
    assert len(good_flagged) <= 0.02 * (N_SENSORS - 2), good_flagged
    assert doc.passed, [g.message for g in doc.gates if not g.passed]


def test_estimated_phase_is_the_true_one(hostile):
    _, result = hostile
    phases = np.array([li.phase for li in result.lockins])[result.coil_mask]
    # after the sign is resolved each coil's phase is the drive's; with an SNR of ~1e3-1e4
    # per channel over 305 channels the common phase is pinned to well below 1e-3 rad
    np.testing.assert_allclose(np.angle(np.exp(1j * (phases - 0.9))), 0, atol=1e-3)


def test_flagged_channels_keep_their_nominal_geometry(hostile):
    sim, result = hostile
    for i in (FLAT, NOISY):
        ch, nominal = result.document.channels[i], sim.device.channels[i]
        assert ch.position == nominal.position
        assert ch.normal == pytest.approx(nominal.normal)
        assert ch.position_sd is None


def test_good_channels_come_out_within_1_5x_the_cramer_rao_bound(hostile):
    sim, result = hostile
    good = result.channel_mask
    err = sensor_errors(result.fitted, sim.truth)
    sigma = sim.amplitude_sigma()
    crb = cramer_rao(sim.truth, CalibratorModel.from_contract(sim.calibrator), sigma, sensor_mask=good, coil_mask=result.coil_mask)
    ratio = np.sqrt(np.mean(err.position[good] ** 2)) / crb.rms_position(good)
    assert ratio < 1.5, ratio


def test_a_session_with_30_percent_bad_channels_needs_review():
    rng = np.random.default_rng(0)
    n = 120
    bad = rng.choice(n, size=int(0.3 * n), replace=False)
    faults = Faults(flat_channels=tuple(int(i) for i in bad[:18]), noisy_channels={int(i): 50.0 for i in bad[18:]})
    sim = simulate_session(n, noise=1.1e-13, seed=4, duration=2.0, faults=faults)
    doc = calibrate(sim.device, sim.calibrator, sim.session, [sim.recording(k) for k in range(31)]).document
    assert not doc.passed
    failed = {g.name: g for g in doc.gates if not g.passed}
    assert "flagged_fraction" in failed
    assert "0.3" in failed["flagged_fraction"].message and "exceeds the limit 0.05" in failed["flagged_fraction"].message
    assert sum(bool(c.flags) for c in doc.channels) >= len(bad)


@pytest.fixture(scope="module")
def clean_fit():
    sim = simulate_session(160, seed=5)
    M, S = sim.noisy_amplitudes(1)
    result = calibrate_amplitudes(sim.device, sim.calibrator, M, S)
    return sim, M, S, sensor_errors(result.fitted, sim.truth).position


def test_a_coil_with_crosstalk_is_flagged_and_cannot_drag_the_sensors(clean_fit):
    sim, M, S, clean = clean_fit
    rng = np.random.default_rng(0)
    hit = rng.choice(160, 20, replace=False)
    bad = M.copy()
    bad[hit, 4] += 30 * S[hit, 4] * rng.choice([-1, 1], 20)  # 30 sigma at 20 channels, coil 4 only
    result = calibrate_amplitudes(sim.device, sim.calibrator, bad, S)
    assert [c.index for c in result.document.coils if c.flags] == [4]
    assert result.document.coils[4].flags[0].startswith("poor_fit")
    assert not any(c.flags for c in result.document.channels)
    err = sensor_errors(result.fitted, sim.truth).position
    # one coil fewer of 31 costs ~2% of the information; 10% bounds that with room for noise
    assert np.sqrt(np.mean(err**2)) < 1.1 * np.sqrt(np.mean(clean**2))


def test_a_coil_wired_reversed_is_flagged_and_left_out(clean_fit):
    # its phase given: the fit's intensities are positive, so coil 4's field, reversed, fitted nowhere
    # and every channel misfit; the channels' sign vote names it instead
    sim, M, S, clean = clean_fit
    bad = M.copy()
    bad[:, 4] *= -1
    result = calibrate_amplitudes(sim.device, sim.calibrator, bad, S)
    flagged = {c.index: c.flags for c in result.document.coils if c.flags}
    assert list(flagged) == [4] and flagged[4][0].startswith("reversed"), flagged
    assert not any(c.flags for c in result.document.channels)
    err = sensor_errors(result.fitted, sim.truth).position
    # one coil fewer of 31, as with crosstalk above
    assert np.sqrt(np.mean(err**2)) < 1.1 * np.sqrt(np.mean(clean**2))


def test_a_coil_at_half_its_moment_is_flagged_and_leaves_the_gains_scale_alone(clean_fit):
    # its field fits (the intensity is free); in the intensities' geometric mean it moved every
    # gain by 2^(-1/31) - 1 = -2.2%, some 200 gain sd, with nothing flagged
    sim, M, S, _ = clean_fit
    clean = calibrate_amplitudes(sim.device, sim.calibrator, M, S).fitted.sensors.gains
    weak = M.copy()
    weak[:, 4] *= 0.5
    result = calibrate_amplitudes(sim.device, sim.calibrator, weak, S)
    flagged = {c.index: c.flags for c in result.document.coils if c.flags}
    assert list(flagged) == [4] and flagged[4][0].startswith("intensity: 0.5 of the median coil's"), flagged
    assert result.document.coils[4].intensity == pytest.approx(0.5, rel=0.01)
    # the 30 typical coils fix the scale instead of 31: the gains move by the gauge's own noise, 1e-4
    assert np.max(np.abs(result.fitted.sensors.gains / clean - 1)) < 1e-3


def test_a_session_with_no_drive_at_its_frequencies_says_what_to_check(clean_fit):
    # a drive frequency or sampling frequency that is not the recordings': every coil reads noise,
    # and the refusal said only "0 usable coils"
    sim, _, S, _ = clean_fit
    noise = S * np.random.default_rng(1).standard_normal(S.shape)
    with pytest.raises(SessionError, match=r"only 0 usable coils; .* \(31 dead: no drive stood above the noise at its frequency; "
                                           r"check the session's drive frequencies and sampling frequency\)"):
        calibrate_amplitudes(sim.device, sim.calibrator, noise, S)


def test_phases_that_read_every_coil_reversed_are_refused_as_a_convention(clean_fit):
    sim, M, S, _ = clean_fit
    with pytest.raises(SessionError, match=r"read 31 of 31 coils' fields reversed .* sin\(2 pi f t \+ phase\)"):
        calibrate_amplitudes(sim.device, sim.calibrator, -M, S)


def test_a_miswired_channel_is_flagged_and_keeps_its_nominal_geometry(clean_fit):
    sim, M, S, clean = clean_fit
    bad = M.copy()
    bad[17] = M[120]  # channel 17 carries the signal of a channel across the helmet
    result = calibrate_amplitudes(sim.device, sim.calibrator, bad, S)
    flagged = {i: c.flags for i, c in enumerate(result.document.channels) if c.flags}
    # no sensor where channel 17 is can see what it reads: the fit either fails (poor_fit) or
    # needs a normal pointing into the helmet (reversed); both are flags, both keep nominal
    assert list(flagged) == [17] and flagged[17][0].split(":")[0] in ("poor_fit", "reversed")
    assert result.document.channels[17].position == sim.device.channels[17].position
    assert not any(c.flags for c in result.document.coils)
    err = sensor_errors(result.fitted, sim.truth).position
    others = np.arange(160) != 17
    assert np.sqrt(np.mean(err[others] ** 2)) < 1.05 * np.sqrt(np.mean(clean[others] ** 2))


def test_a_channel_the_model_cannot_explain_is_left_out_and_weighs_on_nothing(clean_fit):
    sim, M, S, clean = clean_fit
    clean_doc = calibrate_amplitudes(sim.device, sim.calibrator, M, S).document
    bad = M.copy()
    bad[17] += 50 * S[17] * np.random.default_rng(1).standard_normal(31)  # 50 sigma of garbage
    doc = calibrate_amplitudes(sim.device, sim.calibrator, bad, S).document
    flagged = {i: c.flags for i, c in enumerate(doc.channels) if c.flags}
    assert list(flagged) == [17] and flagged[17][0].startswith("poor_fit")
    others = [i for i in range(160) if i != 17]
    sd = np.array([doc.channels[i].position_sd for i in others])
    sd_clean = np.array([clean_doc.channels[i].position_sd for i in others])
    # left out of the fit, the channel neither inflates the others' sds nor fails the chi2 gate
    np.testing.assert_allclose(sd, sd_clean, rtol=0.05)
    assert doc.passed, [g.message for g in doc.gates if not g.passed]


def test_noiseless_recordings_calibrate_exactly():
    sim = simulate_session(60, noise=0.0, seed=2, duration=1.0, phase_known=False)
    result = calibrate(sim.device, sim.calibrator, sim.session, [sim.recording(k) for k in range(31)])
    assert not any(c.flags for c in result.document.channels)
    # the noise floor (1e-9 of each channel's range) sets the weights; the data are exact
    assert sensor_errors(result.fitted, sim.truth).position.max() < 1e-6


def test_a_flagged_channel_cannot_decide_the_sign_of_an_estimated_phase():
    faults = Faults(noisy_channels={5: 100.0})
    sim = simulate_session(60, noise=1.1e-13, seed=2, duration=1.0, phase_known=False, faults=faults)
    recordings = []
    for k in range(31):
        data = sim.recording(k)
        # channel 5 also picks up the drive itself, hugely and with the opposite sign
        t = np.arange(data.shape[1]) / sim.session.sfreq
        data[5] -= 1e-8 * np.sin(2 * np.pi * sim.session.drive_frequency * t + sim.true_phase)
        recordings.append(data)
    result = calibrate(sim.device, sim.calibrator, sim.session, recordings)
    assert [i for i, c in enumerate(result.document.channels) if c.flags] == [5]
    assert result.document.passed


def test_a_recording_of_too_few_drive_cycles_is_refused_plainly():
    from megcal_core.io import SessionError

    sim = simulate_session(30, seed=2, duration=0.1, drive_frequency=12.5)  # 1.25 cycles
    with pytest.raises(SessionError, match="cycles of the 12.5 Hz drive; at least 2"):
        calibrate(sim.device, sim.calibrator, sim.session, [sim.recording(k) for k in range(31)])
