"""Test room, acceptance for issue 12 in the world of issue 11: block sessions in a world megcal did not write.

Every session comes from :mod:`mne_world` (MNE's coil definitions and dipole
field at a perturbed truth, the calibrator at MNE's head origin, 60 Hz mains
with harmonics, 1/f noise, a drive clock offset of 5e-5 and no line frequency
given), driven as :func:`megcal_core.plan.plan_drive` proposes: one 10 s block
of all 31 coils, or four blocks of 7-8 coils, every phase left to the
lock-in. Each is held to issue 11's acceptance (``test_real_labs._problems``),
against the Cramer-Rao bound of its own design (:meth:`World.amplitude_sigma`:
each block's regression, the 1/f noise at each coil's own frequency).

The same helmet (one seed) is also recorded coil by coil, 10 s per coil, to
compare, and the one block is driven off by up to twice the drivers' 1e-4
clock specification; a 50 Hz lab's one block, planned for 50 Hz, with its
clock 1.2x the specification off; a CTF151 block; a block's hostile faults,
swapped cables, reversed channels, swapped coils and a reversed coil; a rail
line far below a block; the signs of estimated phases at 3x the disorder. Module runtime: about 40 s of
CPU on one core (``taskset -c 0``, one BLAS thread), nearly all of it the
calibrations: coil by coil about 12 s, each block session about 3-4 s.
"""

from dataclasses import replace

import numpy as np
import pytest
from mne_world import Lab, make_world
from test_real_labs import _assert_shields_as_well_as_the_truth, _calibrated, _only, _problems

from megcal_core.calibrate import calibrate
from megcal_core.errors import SessionError
from megcal_core.metrics import cramer_rao, sensor_errors
from megcal_core.model import CalibratorModel
from megcal_core.plan import plan_drive

pytestmark = pytest.mark.slow

SEED, N_COILS, SFREQ, DURATION = 1, 31, 1000.0, 10.0
CLOCK_OFFSET = 5e-5  # within a driver's 1e-4 specification
LAB = Lab(clock_offset=CLOCK_OFFSET)  # 60 Hz mains with two harmonics, 1/f corner at 2 Hz, no lines
N_BLOCKS = {"one_block": 1, "four_blocks": 4}


def _flag_kinds(doc) -> dict[str, str]:
    """Each flagged channel's first flag, by its kind (``flat``, ``noisy``, ``displaced``, ...)."""
    return {c.name: c.flags[0].split(":")[0] for c in doc.channels if c.flags}


def _session(world):
    result = _calibrated(world)
    return world, result, _problems(world, result)


@pytest.fixture(scope="module", params=sorted(N_BLOCKS))
def blocks(request):
    # no line frequency given: plan_drive keeps clear of both the 50 and the 60 Hz families
    design = plan_drive(N_COILS, SFREQ, DURATION, n_blocks=N_BLOCKS[request.param])
    assert all(b.phases is None for b in design)  # every phase is the lock-in's to estimate
    return _session(make_world("neuromag", seed=SEED, lab=LAB, blocks=design, duration=DURATION))


@pytest.fixture(scope="module")
def coil_by_coil():
    return _session(make_world("neuromag", seed=SEED, lab=LAB, duration=DURATION))


def test_the_version_passes_every_gate(blocks):
    world, result, problems = blocks
    assert not _only(problems, "gate"), problems
    assert result.document.passed and not any(c.flags for c in result.document.coils)


def test_no_good_channel_is_flagged(blocks):
    assert not _only(blocks[2], "flagged"), blocks[2]


def test_positions_reach_the_design_bound(blocks):
    # 1.2x the bound, magnetometers and gradiometers separately. With the calibrator where a head
    # sits, a few sensors far from it hold most of the bound (some 20-30 sensors' worth), so this
    # RMS scatters by ~10-15% over noise draws: a weak check; the next two tests have the power
    assert not _only(blocks[2], "magnetometer", "planar"), blocks[2]


def test_the_sd_are_honest(blocks):
    problems = [p for p in blocks[2] if "error / sd" in p]
    assert not problems, problems


def test_the_lockin_found_the_lab(blocks):
    world, result, _ = blocks
    s = result.document.lockin
    assert (s.line_frequency, s.line_frequency_source) == (60.0, "detected")
    assert {60.0, 120.0, 180.0} <= {ln.frequency for ln in s.lines_removed}
    # one generator for every drive of every block: 4 of its own sd, a false alarm once in 16 000
    # runs if the sd is honest, while a lock-in that ignored the offset would miss it by > 1000 sd
    assert abs(s.drive_clock_offset - CLOCK_OFFSET) < 4 * s.drive_clock_offset_sd, (s.drive_clock_offset, s.drive_clock_offset_sd)
    # 31 drives x 306 channels pin the offset far below the 1e-4 drivers are specified to
    assert s.drive_clock_offset_sd < 1e-6
    assert [b.coils for b in s.blocks] == [b.coils for b in world.design]
    assert all(b.phases_estimated for b in s.blocks) and all(b.duration == DURATION for b in s.blocks)


def test_the_estimated_phases_are_the_true_ones(blocks):
    world, result, _ = blocks
    truth = np.array([p for _, p in sorted((c, p) for b in world.design for c, p in zip(b.coils, b.phases))])
    phases = np.array([li.phase for li in result.lockins])
    # amplitude SNR ~1e3 on the nearest channels, over 306 channels: a phase to ~1e-5 rad. 1e-3 is
    # 100x that and well below the phase a wrong model leaves (a clock offset of 5e-5 ignored over
    # the middle of 10 s at 6-84 Hz: 2 pi f eps T / 2 = 0.01-0.13 rad)
    np.testing.assert_allclose(np.angle(np.exp(1j * (phases - truth))), 0, atol=1e-3)


def test_no_line_is_reported_that_the_lab_does_not_have(blocks):
    # drives at 6-10.5 Hz (four blocks) take the search to low frequencies, where the 1/f slope
    # once stood above a block's median level and made a 0.3 pT 'line' near 0.27 Hz
    world, result, _ = blocks
    narrow = [(ln.frequency, ln.amplitude) for ln in result.document.lockin.lines_removed if ln.kind == "narrowband"]
    assert not narrow, narrow  # the lab has mains and its harmonics only


def test_the_fine_calibration_shields_as_well_as_the_truth(blocks, tmp_path):
    # issue 11's bound: 0.9x the shielding of a file written from the truth, on far-field interference
    world, result, _ = blocks
    _assert_shields_as_well_as_the_truth(world, result.document, tmp_path)


@pytest.mark.parametrize("offset", [
    pytest.param(1e-4, id="1e-4"),  # the drivers' specification
    # beyond the specification, inside the lock-in's search: the drift turns x = eps 2 pi f T / 2 =
    # 0.53 rad at 84 Hz, where a Taylor cubic of it came out 5.7 sd low with gains' z-RMS 2.3
    pytest.param(2e-4, id="2e-4"),
])
def test_one_block_holds_up_to_the_clock_specification(offset):
    # the one block's drives are the highest of any design (42-84 Hz): the phase drift is largest there.
    # 2e-4 is beyond the drivers' specification but inside the lock-in's search (MAX_CLOCK_OFFSET 3e-4),
    # which then must not serve a biased answer
    world, result, problems = _session(make_world(
        "neuromag", seed=SEED, lab=Lab(clock_offset=offset), blocks=plan_drive(N_COILS, SFREQ, DURATION), duration=DURATION))
    s = result.document.lockin
    assert abs(s.drive_clock_offset - offset) < 4 * s.drive_clock_offset_sd, (s.drive_clock_offset, s.drive_clock_offset_sd)
    assert not problems, problems


def test_a_clock_beyond_the_search_is_refused_by_name():
    # 1e-3: a drive generator 10x its specification off, or recordings made at 1001 Hz labelled
    # 1000. The offset fitted at the search's bound and every channel of the block misfit, naming
    # nothing; the lab needs to hear which number to check
    world = make_world("neuromag", seed=SEED, lab=Lab(clock_offset=1e-3), blocks=plan_drive(N_COILS, SFREQ, DURATION))
    with pytest.raises(SessionError, match=r"not at the session's frequencies: the drive clock offset fits at the bound .*sampling frequency \(1000 Hz\)"):
        _calibrated(world)


def _bound_units_rms(world, result):
    """RMS over every position component of error / its own sensor's bound (the design's)."""
    crb = cramer_rao(world.truth, CalibratorModel.from_contract(world.calibrator), world.amplitude_sigma())
    err = sensor_errors(result.fitted, world.truth).position
    return float(np.sqrt(np.mean((err / crb.position) ** 2)))


def test_blocks_are_as_accurate_as_coil_by_coil(blocks, coil_by_coil):
    # Each sensor's error in units of its own bound: 918 components a session, so each RMS is known
    # to ~2.3% and the ratio of two to ~3.3%; 10% is 3 sd (four seeds gave 0.93-1.09).
    # The raw RMS in metres is not compared: the drives sit at other frequencies, where the 1/f
    # noise differs (one block at 42-84 Hz has a 5% lower bound than 12.5 Hz, four blocks at
    # 6-10.5 Hz a 4% higher one), and a few sensors dominate it, so that two noise draws differ
    # by ~15% (seed 1: 1.16) for an engine that reaches the bound in both.
    block_rms, by_coil_rms = _bound_units_rms(*blocks[:2]), _bound_units_rms(*coil_by_coil[:2])
    assert abs(block_rms / by_coil_rms - 1) <= 0.10, (block_rms, by_coil_rms)
    # and the block reaches its own bound as coil by coil does, to within 20%
    assert block_rms <= 1.2, block_rms
    assert not coil_by_coil[2], coil_by_coil[2]  # the comparison's reference itself passes


def test_a_50_hz_lab_whose_clock_is_beyond_specification():
    # one block planned for 50 Hz mains, the clock 1.2x the drivers' specification off. Seed 14
    # brings a coil within 19 mm of the gradiometer MEG 0742, where the starting scan's point
    # sensors mislead: its start, and its rescan's, lay in another basin (13.7 mm off, chi2 8.4e6
    # over 24 degrees of freedom) until its nominal geometry became a second start too
    design = plan_drive(N_COILS, SFREQ, DURATION, line_frequency=50.0)
    lab = Lab(line_frequency=50.0, clock_offset=-1.2e-4)
    world, result, problems = _session(make_world("neuromag", seed=14, lab=lab, blocks=design, duration=DURATION))
    assert not problems, problems
    s = result.document.lockin
    assert (s.line_frequency, s.line_frequency_source) == (50.0, "detected")
    assert abs(s.drive_clock_offset + 1.2e-4) < 4 * s.drive_clock_offset_sd, (s.drive_clock_offset, s.drive_clock_offset_sd)


def test_a_ctf151_block_flags_no_sound_channel_for_its_estimated_noise():
    # one block: each drive's noise is measured on ~70 degrees of freedom, so a channel's chi2 over
    # the coils is 25 F(25, 70), not chi2(25). Judged as chi2, seed 16 flagged a sound MLC41-606
    # (chi2 78 over 25 against a limit of 74; its amplitudes 1.46 sd RMS off, its noise read 5% low)
    world, result, problems = _session(make_world("ctf151", seed=16, lab=Lab(clock_offset=-1.2e-4), blocks=plan_drive(N_COILS, SFREQ, DURATION)))
    assert not problems, problems
    channel = next(c for c in result.document.channels if c.name == "MLC41-606")
    assert channel.flags == [] and channel.position_sd is not None


def test_a_vectorview_blocks_hostile_faults_are_flagged_alone():
    # issue 12's hostile faults in one block of the MNE world: a flat channel, a magnetometer at 100x
    # its noise, a flux jump of 200 sd, and an offset of 50 nT drifting by 1 nT. Judged against its 8
    # nearest channels of any kind (mostly gradiometers, whose noise in T/m reads 60x a
    # magnetometer's in T), the noisy magnetometer read 1.7x its neighbours and was not flagged
    world = make_world("neuromag", seed=7, lab=LAB, blocks=plan_drive(N_COILS, SFREQ, DURATION))
    names = [c.name for c in world.device.channels]
    flat, noisy, jump, drift = (names.index(n) for n in ("MEG 0142", "MEG 0511", "MEG 0943", "MEG 1412"))
    assert world.device.channels[noisy].resolved_kind == "magnetometer"
    (data,) = world.recordings()
    data[flat] = data[flat, 0]
    data[noisy] += (100 * world.noise[noisy] * np.random.default_rng(0).standard_normal(data.shape[1])).astype(np.float32)
    data[jump, data.shape[1] // 2 :] += 200 * world.noise[jump]
    data[drift] += np.linspace(5e-8, 5.1e-8, data.shape[1], dtype=np.float32)
    doc = calibrate(world.device, world.calibrator, world.session, [data], imbalance_terms=0).document
    flags = _flag_kinds(doc)
    assert flags == {"MEG 0142": "flat", "MEG 0511": "noisy", "MEG 0943": "flux_jump"}, flags
    assert all(g.passed for g in doc.gates), [g.message for g in doc.gates if not g.passed]


def test_swapped_cables_are_flagged_and_the_version_stands():
    # two neighbouring magnetometers' cables swapped, and the two gradiometers of one site's: each
    # channel fits its data well, as the other sensor, so the fit alone did not see it. The
    # magnetometers fitted 33 and 39 mm from home failed the whole version at its largest
    # displacement gate, naming no channel; the gradiometers fitted 90 degrees turned, trusted
    world = make_world("neuromag", seed=7, lab=LAB, blocks=plan_drive(N_COILS, SFREQ, DURATION))
    names = [c.name for c in world.device.channels]
    for a, b in (("MEG 0111", "MEG 0141"), ("MEG 0112", "MEG 0113")):
        i, j = names.index(a), names.index(b)
        world.amplitudes[[i, j]] = world.amplitudes[[j, i]]
    doc = calibrate(world.device, world.calibrator, world.session, world.recordings(), imbalance_terms=0).document
    flags = _flag_kinds(doc)
    assert flags == {"MEG 0111": "displaced", "MEG 0141": "displaced", "MEG 0112": "turned", "MEG 0113": "turned"}, flags
    assert all(g.passed for g in doc.gates), [g.message for g in doc.gates if not g.passed]
    assert set(flags) <= set(doc.bads)


def test_a_rail_line_far_below_a_blocks_drives_is_found_and_removed():
    # 10 pT of 16.7 Hz rail traction, 25 Hz below the block's lowest drive (42 Hz): a line leaks
    # ~1 / (pi df T) of itself into a drive's amplitude, here 8 sd of a near magnetometer's. The
    # search reached 8 Hz about the drives, so it stayed in the residual and the magnetometers'
    # position RMS read 1.75x the bound
    world = make_world("neuromag", seed=63, lab=Lab(lines=((16.7, 1e-11),)), blocks=plan_drive(N_COILS, SFREQ, DURATION))
    world, result, problems = _session(world)
    assert not problems, problems
    found = [ln for ln in result.document.lockin.lines_removed if ln.kind == "narrowband"]
    assert len(found) == 1 and abs(found[0].frequency - 16.7) < 0.01, found


def test_reversed_channels_in_a_block_of_estimated_phases_are_flagged_alone():
    # a magnetometer and two planar gradiometers wired reversed, in one block whose phases the
    # lock-in estimates: the two gradiometers beside coil 4 outweighed the helmet in its sign
    # (summed as model * reading), which flipped it, and every channel of the version failed its fit
    world = make_world("neuromag", seed=7, lab=LAB, blocks=plan_drive(N_COILS, SFREQ, DURATION))
    names = [c.name for c in world.device.channels]
    reversed_ = ["MEG 0111", "MEG 0112", "MEG 1823"]
    world.amplitudes[[names.index(n) for n in reversed_]] *= -1
    result = _calibrated(world)
    doc = result.document
    # coil by coil (phases given) flags the same three the same way: reversed, turned, reversed
    flags = _flag_kinds(doc)
    assert set(flags) == set(reversed_) and set(flags.values()) <= {"reversed", "turned", "poor_fit"}, flags
    assert all(g.passed for g in doc.gates), [g.message for g in doc.gates if not g.passed]
    assert not any(c.flags for c in doc.coils)


def test_estimated_phases_keep_their_signs_at_three_times_the_disorder():
    # 15 mm and 12 degrees per sensor, four blocks: the nominal model's sign of a coil was wrong for
    # coils 1, 2 and 4 when the channels nearest each coil decided it; one vote a channel, none is
    world = make_world("neuromag", seed=4, lab=LAB, blocks=plan_drive(N_COILS, SFREQ, DURATION, n_blocks=4),
                       displacement=0.015, angle=np.deg2rad(12.0))
    result = _calibrated(world)
    agreement = np.sum(result.amplitudes * world.amplitudes, axis=0)
    assert np.all(agreement > 0), np.flatnonzero(agreement <= 0)
    assert all(g.passed for g in result.document.gates), [g.message for g in result.document.gates if not g.passed]


def test_swapped_coils_are_flagged_and_the_version_stands():
    # the cables of coils 3 and 5 swapped at the driver: each coil's field sits at the other's
    # frequency. Each fits a good dipole, at the other's place, which the residual test does not
    # see; the joint fit then left every channel misfit and the version failed, naming no coil
    world = make_world("neuromag", seed=3, lab=LAB, blocks=plan_drive(N_COILS, SFREQ, DURATION))
    world.amplitudes[:, [3, 5]] = world.amplitudes[:, [5, 3]]
    doc = _calibrated(world).document
    flagged = {c.index: c.flags[0].split(":")[0] for c in doc.coils if c.flags}
    assert flagged == {3: "misplaced", 5: "misplaced"}, flagged
    assert not any(c.flags for c in doc.channels), _flag_kinds(doc)
    assert all(g.passed for g in doc.gates), [g.message for g in doc.gates if not g.passed]


def test_a_coil_wired_reversed_in_a_block_of_given_phases_is_flagged_alone():
    # with its phase given, a reversed coil fitted nowhere (intensities are positive) and every
    # channel misfit; with an estimated one its sign is the vote's anyway, and no fault
    rng = np.random.default_rng(4)
    design = [b.model_copy(update={"phases": rng.uniform(0, 2 * np.pi, len(b.coils)).tolist()}) for b in plan_drive(N_COILS, SFREQ, DURATION)]
    world = make_world("neuromag", seed=9, lab=LAB, blocks=design)
    world.amplitudes[:, 4] *= -1
    result = _calibrated(world)
    doc = result.document
    flagged = {c.index: c.flags[0].split(":")[0] for c in doc.coils if c.flags}
    assert flagged == {4: "reversed"}, flagged
    assert not any(c.flags for c in doc.channels), _flag_kinds(doc)
    assert all(g.passed for g in doc.gates), [g.message for g in doc.gates if not g.passed]
    # the bound of the 30 coils left (1.02x and 0.84x it measured): 1.2x, the bound
    sigma = world.amplitude_sigma()
    sigma[:, 4] = np.inf
    crb = cramer_rao(world.truth, CalibratorModel.from_contract(world.calibrator), sigma)
    err, kinds = sensor_errors(result.fitted, world.truth).position, world.kinds()
    for kind in set(kinds):
        assert np.sqrt(np.mean(err[kinds == kind] ** 2)) < 1.2 * crb.rms_position(kinds == kind), kind


def test_a_coil_off_its_place_on_the_calibrator_is_flagged_alone():
    # coil 4 2 mm from where the calibrator's definition puts it (a loose coil): no sensor geometry
    # explains its field. At 5 mm the joint fit left all 306 channels misfit, naming no coil; at 2 mm
    # the sensors' starts, dragged by it, spread outliers over five sound coils, left out with it
    world = make_world("neuromag", seed=3, lab=LAB, blocks=plan_drive(N_COILS, SFREQ, DURATION))
    before = world.amplitudes[:, 4].copy()
    world.move_coil(4, (0.0, 0.0, 0.0))
    np.testing.assert_allclose(world.amplitudes[:, 4], before, rtol=1e-12)  # the world moves what it made
    world.move_coil(4, (0.002, 0.0, 0.0))
    world, result, problems = _session(world)
    flagged = {c.index: c.flags[0].split(":")[0] for c in result.document.coils if c.flags}
    assert flagged == {4: "poor_fit"}, flagged
    assert not problems, problems  # against the bound of all 31 coils: 30 are left


def test_a_drive_that_stops_before_the_end_of_its_block_is_flagged_unsteady():
    # coil 4's driver drops out at 90% of the 10 s block: its amplitude read 0.9 of its field,
    # which its intensity absorbed, and through the intensities' gauge every gain moved by 0.3%
    world = make_world("neuromag", seed=2, lab=LAB, blocks=plan_drive(N_COILS, SFREQ, DURATION))
    (data,) = world.recordings()
    block = world.design[0]
    j, cut = block.coils.index(4), int(0.9 * data.shape[1])
    t = np.arange(cut, data.shape[1]) / SFREQ
    drive = np.sin(2 * np.pi * block.frequencies[j] * (1 + LAB.clock_offset) * t + block.phases[j])
    data[:, cut:] -= (world.amplitudes[:, [4]] * drive).astype(np.float32)
    result = calibrate(world.device, world.calibrator, world.session, [data], imbalance_terms=0)
    flagged = {c.index: c.flags[0].split(":")[0] for c in result.document.coils if c.flags}
    assert flagged == {4: "unsteady"}, flagged
    changes = [li.envelope_change for li in result.lockins]
    # 0.17 read by hand; steady drives 0.004 or less beside it (or 0, unseen above the noise)
    assert changes[4] > 0.1 and max(changes[:4] + changes[5:]) < 0.01, changes
    # the gains within the honesty band (0.7-1.4), coil 4 out of their gauge
    err = sensor_errors(result.fitted, world.truth)
    z = err.gain / np.array([c.gain_sd or np.nan for c in result.document.channels])
    assert np.sqrt(np.nanmean(z**2)) <= 1.4, np.sqrt(np.nanmean(z**2))


def test_a_block_recorded_a_millisecond_after_its_drive_keeps_its_gains():
    # phases given, the recording 1 ms late: each drive's phase 2 pi f 1 ms off (0.26-0.53 rad at
    # 42-84 Hz); read along the given phases, the amplitudes came out cos() of that, which the
    # intensities absorbed, and every gain moved 8% (error / sd RMS 794) with every gate passed
    rng = np.random.default_rng(5)
    design = [b.model_copy(update={"phases": rng.uniform(0, 2 * np.pi, len(b.coils)).tolist()})
              for b in plan_drive(N_COILS, SFREQ, DURATION)]
    world = make_world("neuromag", seed=SEED, lab=LAB, blocks=design, duration=DURATION)
    late = tuple(b.model_copy(update={"phases": [p + 2 * np.pi * f * 1e-3 for p, f in zip(b.phases, b.frequencies)]})
                 for b in world.design)
    world = replace(world, design=late)
    world, result, problems = _session(world)
    assert not problems, problems
    assert not any(c.flags for c in result.document.coils)


def test_two_block_recordings_in_each_others_slots_are_refused_by_name():
    # four blocks share their drive frequencies, so block 1's recording in block 0's slot drives
    # the right frequencies from the wrong coils: half the calibrator's dipoles sat at other coils'
    # places, every channel misfit, and ten coils were flagged for their intensities
    world = make_world("neuromag", seed=2, lab=LAB, blocks=plan_drive(N_COILS, SFREQ, DURATION, n_blocks=4))
    recordings = world.recordings()
    recordings[0], recordings[1] = recordings[1], recordings[0]
    with pytest.raises(SessionError, match=r"^recordings 0 and 1 read as each other's blocks: .* mm \(RMS\) .* as recorded and .* mm with the two swapped"):
        calibrate(world.device, world.calibrator, world.session, recordings, imbalance_terms=0)
    # as recorded, the same session calibrates
    assert _calibrated(world).document.passed
