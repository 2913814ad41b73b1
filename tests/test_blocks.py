"""Multiplexed sessions (issue 12): every coil of a block driven at once at its own frequency.

Accuracy is judged against the Cramer-Rao bound of the design at hand:
:func:`megcal_core.plan.design_sigma` builds each block's regression on its
drives' sines and cosines with DC and drift, independently of the lock-in, and
its inverse Gram matrix gives every amplitude's sd. The same helmet (one seed)
is also recorded coil by coil, 10 s per coil: a block of 10 s holds the same
information per coil, so the errors must agree. Recordings are float32, as
acquisition systems write them.
"""

import json
import re
import subprocess
import sys

import numpy as np
import pydantic
import pytest

from megcal_core.calibrate import calibrate
from megcal_core.contract import Block, Session
from megcal_core.errors import SessionError
from megcal_core.io import load_session_dir, read_geometry
from megcal_core.lockin import lock_in_session
from megcal_core.metrics import cramer_rao, sensor_errors
from megcal_core.model import CalibratorModel
from megcal_core.plan import design_sigma, expected_position_sd, plan_drive
from megcal_core.simulate import Faults, simulate_session, write_simulated

N_SENSORS, SEED, SFREQ, DURATION = 306, 0, 1000.0, 10.0
DEAD_COIL, FLAT, NOISY = 7, 10, 20
CLOCK_OFFSET = 5e-5  # within a driver's 1e-4 specification


def _run(sim):
    recordings = [sim.recording(k, np.float32) for k in range(len(sim.design))]
    return calibrate(sim.device, sim.calibrator, sim.session, recordings)


def _rms_and_bound(sim, result):
    """RMS position error (m) of the good channels and the design's Cramer-Rao bound for them."""
    good = result.channel_mask
    sigma = design_sigma(sim.design, SFREQ, sim.noise)
    bound = cramer_rao(sim.truth, CalibratorModel.from_contract(sim.calibrator), sigma, sensor_mask=good, coil_mask=result.coil_mask)
    err = sensor_errors(result.fitted, sim.truth).position
    return float(np.sqrt(np.mean(err[good] ** 2))), bound.rms_position(good)


@pytest.fixture(scope="module")
def coil_by_coil():
    sim = simulate_session(N_SENSORS, seed=SEED, duration=DURATION, phase_known=False)
    return sim, _run(sim)


@pytest.fixture(scope="module")
def one_block():
    # 31 coils at once, phases estimated; about 10 s of CPU, most of it the lock-in's
    # design for 31 drives (its segment sums), computed once per design
    sim = simulate_session(N_SENSORS, seed=SEED, blocks=plan_drive(31, SFREQ, DURATION), phase_known=False)
    return sim, _run(sim)


@pytest.fixture(scope="module")
def four_blocks():
    design = plan_drive(31, SFREQ, DURATION, n_blocks=4)
    rng = np.random.default_rng(1)
    # blocks 0 and 1 state their phases, 2 and 3 leave them to the lock-in
    design = [b.model_copy(update={"phases": rng.uniform(0, 2 * np.pi, len(b.coils)).tolist()}) if i < 2 else b for i, b in enumerate(design)]
    sim = simulate_session(N_SENSORS, seed=SEED, blocks=design, phase_known=False)
    return sim, _run(sim)


def test_the_planned_designs_drive_every_coil_once_at_resolvable_frequencies():
    for n_blocks in (1, 4):
        blocks = plan_drive(31, SFREQ, DURATION, n_blocks=n_blocks)
        assert sorted(c for b in blocks for c in b.coils) == list(range(31))
        for b in blocks:
            f = np.array(b.frequencies)
            # one octave: every sum, difference and double of two drives falls outside it
            assert f.max() < 2 * f.min() and f.min() >= 6.0 and f.max() <= SFREQ / 4
            # no 3rd-order product 2 f_i - f_j within the resolving distance of a drive
            im3 = (2 * f[:, None] - f[None, :])[~np.eye(f.size, dtype=bool)]
            assert np.abs(im3[:, None] - f[None, :]).min() >= 3.0 / DURATION - 1e-9
            for base in (50.0, 60.0):  # no line frequency given: clear of both families
                assert np.abs(f / base - np.round(f / base)).min() * base >= 0.6 - 1e-9


@pytest.mark.parametrize("design", ["one_block", "four_blocks"])
def test_a_multiplexed_session_is_as_accurate_as_coil_by_coil(design, coil_by_coil, request):
    sim, result = request.getfixturevalue(design)
    rms, bound = _rms_and_bound(sim, result)
    # 918 error components: the RMS is known to ~2.5%, so 1.2x is a real margin, not noise
    assert rms <= 1.2 * bound, (rms, bound)
    rms_cbc, _ = _rms_and_bound(*coil_by_coil)
    # two noise realisations of one helmet: their RMS differ by ~3.5% sd, 10% is 3 sd
    assert abs(rms / rms_cbc - 1) <= 0.10, (rms, rms_cbc)
    doc = result.document
    assert doc.passed and not any(c.flags for c in doc.channels) and not any(c.flags for c in doc.coils)


def test_the_design_bound_is_that_of_coil_by_coil(one_block, coil_by_coil):
    # a 10 s block holds each coil's 10 s: the bounds agree to the regressors' small correlation
    (sim, result), (sim_cbc, result_cbc) = one_block, coil_by_coil
    _, bound = _rms_and_bound(sim, result)
    _, bound_cbc = _rms_and_bound(sim_cbc, result_cbc)
    assert bound == pytest.approx(bound_cbc, rel=0.02)
    # and the lock-in's own sd is the design's, from the noise it measured at each drive
    ratio = result.sigma[result.channel_mask] / design_sigma(sim.design, SFREQ, sim.noise)[result.channel_mask]
    assert np.median(ratio) == pytest.approx(1.0, abs=0.03)


def test_estimated_phases_are_the_true_ones(four_blocks):
    sim, result = four_blocks
    truth = np.array(sim.truth_document()["drive_phases"])
    phases = np.array([li.phase for li in result.lockins])
    # after each coil's sign is resolved; SNR ~1e3 per channel over 306 channels pins a phase to ~1e-5 rad
    np.testing.assert_allclose(np.angle(np.exp(1j * (phases - truth))), 0, atol=1e-3)
    assert [li.phase_estimated for li in result.lockins] == [c not in result.document.lockin.blocks[0].coils + result.document.lockin.blocks[1].coils for c in range(31)]


def test_the_document_says_how_the_session_was_driven(four_blocks):
    sim, result = four_blocks
    summary = result.document.lockin
    assert summary.drive_frequency is None
    assert [b.coils for b in summary.blocks] == [b.coils for b in sim.session.blocks]
    assert [b.frequencies for b in summary.blocks] == [b.frequencies for b in sim.session.blocks]
    assert [b.phases_estimated for b in summary.blocks] == [False, False, True, True]
    assert all(b.duration == DURATION for b in summary.blocks)


def test_a_design_a_block_cannot_resolve_is_refused_with_the_pair_and_the_duration_it_needs():
    message = "drive frequencies 10 Hz and 10.05 Hz of the block are 0.05 Hz apart, which a 10 s recording cannot resolve; they need at least 60 s"
    with pytest.raises(pydantic.ValidationError, match=message):
        Session(device="d", calibrator="c", sfreq=SFREQ, blocks=[Block(coils=[0, 1], frequencies=[10.0, 10.05], duration=10.0)])
    # without a planned duration, the recording's own length is the judge
    session = Session(device="d", calibrator="c", sfreq=SFREQ, blocks=[Block(coils=[0, 1], frequencies=[10.0, 10.05])])
    data = np.random.default_rng(0).standard_normal((4, 10000))
    with pytest.raises(SessionError, match="block 0: " + message.replace("the block", "block 0")):
        lock_in_session(session, [data], n_channels=4)


def test_a_drive_on_a_mains_harmonic_is_refused_with_the_mains_the_lockin_detected():
    # coil by coil at 60 Hz in a 60 Hz lab, no line frequency given: the 120 and 180 Hz harmonics
    # name the mains, and the drive on its fundamental would read the mains as the coils' field (run
    # through the fit, that came out 1,600 bounds off with every channel flagged)
    faults = Faults(mains=1e-11, mains_frequency=60.0, mains_harmonics=(1.0, 0.3, 0.1))
    sim = simulate_session(12, seed=0, n_coils=6, duration=2.0, drive_frequency=60.0, faults=faults)
    recordings = [sim.recording(k, np.float32) for k in range(6)]
    message = ("drive frequency 60 Hz of coil 0 lies on the 60 Hz mains' harmonic 1 (60 Hz), which no recording can "
               "tell apart from the drive; drive the coils clear of the mains' harmonics (megcal plan-drive "
               "--line-frequency 60 plans such drives); the mains frequency was detected in its recordings")
    with pytest.raises(SessionError, match=re.escape(message)):
        lock_in_session(sim.session, recordings, n_channels=12)
    # a session that gives its mains is refused at registration (service.sessions), before any recording
    with pytest.raises(ValueError, match="lies on the 60 Hz mains' harmonic 1"):
        sim.session.model_copy(update={"line_frequency": 60.0}).check_mains()


def test_one_line_on_a_harmonic_is_not_taken_for_the_mains_to_refuse_a_drive():
    # a 60 Hz lab's faint mains beside a pump's strong 100 Hz line: the summary names 50 Hz (the
    # larger family), but on one harmonic of its own, which does not refuse a drive 0.2 Hz from 150 Hz
    faults = Faults(mains=1e-13, mains_frequency=60.0, mains_harmonics=(1.0,), lines=((100.0, 1e-12),))
    sim = simulate_session(12, seed=1, n_coils=4, duration=5.0, drive_frequency=150.2, faults=faults)
    result = lock_in_session(sim.session, [sim.recording(k, np.float32) for k in range(4)], n_channels=12)
    assert result.summary.drive_frequency == pytest.approx(150.2, rel=1e-6)


@pytest.fixture(scope="module")
def hostile_block():
    faults = Faults(
        offset=2e-9, drift=5e-11, mains=5e-12, mains_frequency=50.0, mains_harmonics=(1.0, 0.3, 0.1),
        dead_coils=(DEAD_COIL,), flat_channels=(FLAT,), noisy_channels={NOISY: 100.0}, clock_offset=CLOCK_OFFSET,
    )
    sim = simulate_session(N_SENSORS, seed=3, blocks=plan_drive(31, SFREQ, DURATION), phase_known=False, faults=faults)
    return sim, _run(sim)


def test_a_dead_coil_in_a_block_flags_that_coil_alone(hostile_block):
    _, result = hostile_block
    assert [c.index for c in result.document.coils if c.flags] == [DEAD_COIL]
    assert result.document.coils[DEAD_COIL].flags[0].startswith("dead")


def test_the_hostile_faults_in_one_block_are_handled_as_coil_by_coil(hostile_block):
    # the checks of tests/test_faults.py, on one block instead of 31 recordings
    sim, result = hostile_block
    doc = result.document
    flagged = {i: c.flags for i, c in enumerate(doc.channels) if c.flags}
    assert flagged[FLAT][0].startswith("flat") and flagged[NOISY][0].startswith("noisy")
    assert len(set(flagged) - {FLAT, NOISY}) <= 0.02 * (N_SENSORS - 2), flagged
    assert doc.passed, [g.message for g in doc.gates if not g.passed]
    for i in (FLAT, NOISY):
        assert doc.channels[i].position == sim.device.channels[i].position
    rms, bound = _rms_and_bound(sim, result)
    assert rms < 1.5 * bound, (rms, bound)
    assert doc.lockin.line_frequency == 50.0 and doc.lockin.line_frequency_source == "detected"
    # one clock for all 31 drives, fitted from the one recording: within 4 of its own sd
    assert abs(doc.lockin.drive_clock_offset - CLOCK_OFFSET) < 4 * doc.lockin.drive_clock_offset_sd


def test_a_block_session_directory_round_trips(tmp_path):
    blocks = plan_drive(31, SFREQ, 2.0, n_blocks=4)
    sim = simulate_session(12, seed=1, duration=2.0, blocks=blocks)
    write_simulated(tmp_path, sim, np.float32)
    assert sorted(p.name for p in tmp_path.glob("*.npy")) == [f"block_{b}.npy" for b in range(4)]
    loaded = load_session_dir(tmp_path)
    assert loaded.session == sim.session
    np.testing.assert_array_equal(loaded.recordings()[2], sim.recording(2, np.float32))
    (tmp_path / "block_3.npy").unlink()
    with pytest.raises(SessionError, match=r"recordings missing for block\(s\) 3: expected block_<b>.npy or block_<b>.fif"):
        load_session_dir(tmp_path)


def test_the_expected_sd_trades_session_time_for_accuracy():
    one = expected_position_sd(plan_drive(31, SFREQ, DURATION), SFREQ)
    by_coil = expected_position_sd(plan_drive(31, SFREQ, DURATION, n_blocks=31), SFREQ)
    short = expected_position_sd(plan_drive(31, SFREQ, DURATION / 2), SFREQ)
    # the same 10 s per coil: the same sd; half the time: sqrt(2) times the sd (1 / sqrt(T))
    assert one == pytest.approx(by_coil, rel=0.02)
    assert short == pytest.approx(np.sqrt(2) * one, rel=0.03)
    with pytest.raises(ValueError, match="31 drive frequencies do not fit between 6 Hz"):
        plan_drive(31, SFREQ, 1.0)  # 3.5 Hz apart, 121 steps of it: beyond an octave below sfreq / 4


def test_plan_drive_then_simulate_then_calibrate_on_the_command_line(tmp_path):
    def megcal(*args):
        return subprocess.run([sys.executable, "-m", "service.cli", *args], cwd=tmp_path, capture_output=True, text=True, timeout=300)

    plan = megcal("plan-drive", "--coils", "31", "--sfreq", "1000", "--duration", "2", "--blocks", "4", "--line-frequency", "50")
    assert plan.returncode == 0, plan.stderr
    assert "4 block(s) of 2 s, 8 s of recording in all (coil by coil at 2 s per coil: 62 s)" in plan.stderr
    assert "expected position sd of a typical sensor" in plan.stderr
    (tmp_path / "plan.json").write_text(plan.stdout)
    assert [b["coils"] for b in json.loads(plan.stdout)["blocks"]][0] == list(range(8))
    sim = megcal("simulate", "s", "--design", "plan.json", "--sensors", "60", "--duration", "2", "--unknown-phase",
                 "--offset", "1e-9", "--mains", "5e-12", "--mains-frequency", "50", "--dead-coil", "3", "--line", "16.7:1e-11")
    assert sim.returncode == 0, sim.stderr
    assert "4 blocks x 60 channels x 2000 samples of float32" in sim.stdout
    cal = megcal("calibrate", "s", "--out", "g.json")
    doc = read_geometry(tmp_path / "g.json")
    assert [c.index for c in doc.coils if c.flags] == [3], cal.stdout
    assert [b.coils for b in doc.lockin.blocks] == [b["coils"] for b in json.loads(plan.stdout)["blocks"]]
    bad = megcal("simulate", "b", "--design", "plan.json", "--sensors", "60", "--sfreq", "10")
    assert bad.returncode == 1 and "Nyquist" in bad.stderr and "Traceback" not in bad.stderr


def test_a_block_keeps_one_segment_series_and_measures_the_noise_at_every_drive():
    from megcal_core.lockin import recording_statistics

    # 8 drives over 40 Hz, far from the middle one the shared series is shifted most
    freqs, n_ch, sigma = [20.0, 23.35, 27.1, 31.45, 38.2, 44.05, 52.9, 59.3], 20, 1e-13
    rng = np.random.default_rng(4)
    t = np.arange(int(DURATION * SFREQ)) / SFREQ
    amps = rng.normal(size=(n_ch, len(freqs))) * 1e-11
    x = amps @ np.sin(2 * np.pi * np.outer(freqs, t)) + sigma * rng.standard_normal((n_ch, t.size))
    block = recording_statistics(x, SFREQ, [(f, 0.0) for f in freqs])
    alone = recording_statistics(x, SFREQ, [(freqs[-1], 0.0)])  # the highest sets the segment length
    # the segment sums no longer grow with the drives: one series at the middle drive, one plain
    assert block._stats.Z.shape == alone._stats.Z.shape
    blocks = [Block(coils=list(range(len(freqs))), frequencies=freqs, phases=[0.0] * len(freqs))]
    session = simulate_session(n_ch, n_coils=len(freqs), seed=SEED).session
    session = session.model_copy(update={"drive_frequency": None, "drive_phase": None, "blocks": blocks})
    result = lock_in_session(session, [block], n_channels=n_ch)
    noise = np.array([li.noise for li in result.lockins])  # (drives, channels)
    # white noise: each drive's band (about 70 degrees of freedom a channel, 20 channels) reads
    # sigma to ~2% sd; 8% is 4 sd, and a shift of the series that missed its drive by a bin, or
    # a band taken from an alias, would read the drive's leakage or the wrong density
    np.testing.assert_allclose(noise.mean(axis=1), sigma, rtol=0.08)
    z = (result.amplitudes - amps) / result.sigma
    assert abs(np.std(z) - 1) < 0.15  # 160 amplitudes: the sds are honest to ~6% (1 sd)


@pytest.mark.parametrize("frequency", [16.7, 25.0])
def test_a_line_whose_mirror_aliases_beside_the_drives_is_found_at_its_own_frequency(frequency):
    # Four blocks drive 6-10.5 Hz, so the segment sums run at ~42 Hz: a 25 Hz line's mirror
    # image aliases to 16.67 Hz, inside the drives' search band, and was once reported there
    # (the 25 Hz line left unmodelled, its leakage inflating the sds by 10%). A 16.7 Hz line is
    # found directly.
    blocks = plan_drive(31, SFREQ, DURATION, n_blocks=4)
    sim = simulate_session(N_SENSORS, seed=3, blocks=blocks, faults=Faults(lines=((frequency, 1e-11),), mains=1e-11))
    result = lock_in_session(sim.session, [sim.recording(b, np.float32) for b in range(len(blocks))], n_channels=N_SENSORS)
    narrow = [ln.frequency for ln in result.summary.lines_removed if ln.kind == "narrowband"]
    # a 10 pT line over 10 s on 306 channels is located far better than 1e-3 Hz
    assert len(narrow) == 1 and abs(narrow[0] - frequency) < 1e-3, narrow
    z = (result.amplitudes - sim.amplitudes) / result.sigma
    assert abs(np.sqrt(np.mean(z**2)) - 1) < 0.05  # 9486 amplitudes: honest to ~0.7% (1 sd)
