"""Test room, acceptance for issue 11: calibrate what real labs record, in a world megcal did not write.

Every session comes from :mod:`mne_world`: MNE's coil definitions and dipole
field at a perturbed truth (5 mm, 4 degrees with twist, 3% gains), the
calibrator at MNE's head origin, 60 Hz mains with harmonics, 1/f noise, a
drive clock offset and no line frequency given. ``calibrate`` runs the whole
engine on the raw recordings, lock-in included; where only the fit is judged
(held twists at high signal-to-noise, a 70 mm calibrator's coils beside the
sensors), ``calibrate_amplitudes`` takes the world's amplitudes with Gaussian
noise of known sd.
"""

import mne
import numpy as np
import pytest
from mne.forward._compute_forward import _magnetic_dipole_field_vec
from mne.forward._make_forward import _create_meg_coils
from mne_world import OPM_NOISE, Lab, make_world, truth_document
from test_observability_and_pose import _twist_errors

from megcal_core.calibrate import calibrate, calibrate_amplitudes
from megcal_core.fif import write_fine_calibration
from megcal_core.lockin import lock_in_session
from megcal_core.metrics import cramer_rao, sensor_errors
from megcal_core.model import CalibratorModel
from megcal_core.plan import plan_drive

pytestmark = pytest.mark.slow


def _calibrated(world):
    # these worlds' gradiometers are balanced: the issue-11 model; tests/test_imbalance.py fits imbalanced ones
    return calibrate(world.device, world.calibrator, world.session, world.recordings(), imbalance_terms=0)


@pytest.fixture(scope="module")
def vectorview():
    world = make_world("neuromag", seed=1)
    return world, _calibrated(world)


def _problems(world, result) -> list[str]:
    """Every way the issue's acceptance fails, so that one failure does not hide the others."""
    doc, problems = result.document, []
    problems += [f"gate {g.name}: {g.message}" for g in doc.gates if not g.passed]
    problems += [f"flagged {c.name}: {c.flags}" for c in doc.channels if c.flags]
    err = sensor_errors(result.fitted, world.truth)
    crb = cramer_rao(world.truth, CalibratorModel.from_contract(world.calibrator), world.amplitude_sigma())
    kinds = world.kinds()
    for kind in sorted(set(kinds)):
        m = kinds == kind
        ratio = np.sqrt(np.mean(err.position[m] ** 2)) / crb.rms_position(m)
        # 102..275 sensors: the RMS of their errors scatters by ~5-7%; 1.2 is the bound
        if ratio > 1.2:
            problems.append(f"{kind}: position RMS error {ratio:.2f} x the Cramer-Rao bound")
    for name, sd in (("position", "position_sd"), ("normal", "normal_sd"), ("gain", "gain_sd")):
        z = getattr(err, name) / np.array([getattr(c, sd) or np.nan for c in doc.channels])
        rms = np.sqrt(np.nanmean(z**2))
        # the band; an honest sd gives ~1, scattering by a few % over 300 channels
        if not 0.7 <= rms <= 1.4:
            problems.append(f"{name}: RMS of error / sd is {rms:.2f}")
    return problems


def _only(problems, *prefixes):
    return [p for p in problems if p.startswith(prefixes)]


def test_vectorview_version_passes_every_gate(vectorview):
    assert not _only(_problems(*vectorview), "gate"), _problems(*vectorview)


def test_vectorview_no_good_channel_is_flagged(vectorview):
    assert not _only(_problems(*vectorview), "flagged")


def test_vectorview_positions_reach_the_cramer_rao_bound(vectorview):
    problems = _only(_problems(*vectorview), "magnetometer", "planar")
    assert not problems, problems


def test_vectorview_sd_are_honest(vectorview):
    problems = [p for p in _problems(*vectorview) if "error / sd" in p]
    assert not problems, problems


def test_vectorview_lockin_found_the_lab(vectorview):
    world, result = vectorview
    s = result.document.lockin
    assert (s.line_frequency, s.line_frequency_source) == (60.0, "detected")
    removed = {ln.frequency for ln in s.lines_removed}
    assert {60.0, 120.0, 180.0} <= removed
    assert abs(s.drive_clock_offset - world.lab.clock_offset) < 4 * s.drive_clock_offset_sd
    # 31 coils x 306 channels pin the offset far below the 1e-4 drivers are specified to
    assert s.drive_clock_offset_sd < 1e-6


def _far_field(world, info, n_samples=200, seed=0):
    """Interference from six dipoles 2-5 m away, seen by the true sensors (MNE's physics)."""
    rng = np.random.default_rng(seed)
    direction = rng.standard_normal((6, 3))
    centres = direction / np.linalg.norm(direction, axis=1, keepdims=True) * rng.uniform(2, 5, (6, 1))
    picks = [world.true_info.ch_names.index(c.name) for c in world.device.channels]
    coils = _create_meg_coils([world.true_info["chs"][i] for i in picks], "accurate")
    lead = _magnetic_dipole_field_vec(centres, coils) * world.truth.sensors.gains  # (18, n_channels)
    data = lead.T @ rng.standard_normal((18, n_samples))
    return mne.io.RawArray(data, info, verbose="error")


def _shielding(raw, calibration):
    out = mne.preprocessing.maxwell_filter(
        raw, origin=(0.0, 0.0, 0.04), coord_frame="meg", calibration=calibration, regularize=None, verbose="error"
    ).get_data()
    y = raw.get_data()
    return {k: np.linalg.norm(y[p]) / np.linalg.norm(out[p]) for k in ("mag", "grad") for p in [mne.pick_types(raw.info, meg=k)]}


def _assert_shields_as_well_as_the_truth(world, doc, tmp_path):
    """``maxwell_filter`` with the served ``.dat`` shields at least 0.9x as well as with one
    written from the truth, for magnetometers and for gradiometers (the issue's bound)."""
    raw = _far_field(world, world.info)  # the nominal geometry in the file, as a lab's
    megcal = _shielding(raw, write_fine_calibration(tmp_path / "megcal.dat", doc))
    truth = _shielding(raw, write_fine_calibration(tmp_path / "truth.dat", truth_document(doc, world.truth.sensors)))
    for kind in ("mag", "grad"):
        assert megcal[kind] >= 0.9 * truth[kind], (kind, megcal, truth)


def test_vectorview_fine_calibration_shields_as_well_as_the_truth(vectorview, tmp_path):
    world, result = vectorview
    _assert_shields_as_well_as_the_truth(world, result.document, tmp_path)


def test_ctf275_version_passes_and_reaches_the_bound():
    world = make_world("ctf275", seed=2, duration=5.0)
    problems = _problems(world, _calibrated(world))
    assert not problems, problems


@pytest.mark.parametrize("seed, lab, drive", [
    # seed 1 brings a calibrator coil within 18 mm of MZC02-2908: freed in the sensors-alone fits,
    # its twist wandered 10 degrees and crawled back at the iteration limit; freed at the joint
    # solution, robust reweighting moved it by 0.05 sd a step for 100 steps (one block)
    pytest.param(1, Lab(), None, id="seed1-one-block"),
    # seed 45: held nominal, that twist left MZC02-2908 a misfit of chi2 98 over 25
    pytest.param(45, Lab(line_frequency=50.0), 47.0, id="seed45-47Hz-coil-by-coil"),
])
def test_ctf275_the_twist_that_mnes_rule_of_a_circle_sees_converges(seed, lab, drive):
    # MNE describes a CTF coil's circle by its centre and six points 60 degrees apart; near a coil
    # that rule sees a twist, which this world, made with it, has
    extra = {"blocks": plan_drive(31, 1000.0, 10.0)} if drive is None else {"drive_frequency": drive}
    world = make_world("ctf275", seed=seed, lab=lab, duration=10.0 if drive is None else 5.0, **extra)
    result = _calibrated(world)
    problems = _problems(world, result)
    assert not problems, problems  # the converged gate among them
    error = _twist_errors(result, world.truth)
    fitted = [(error[i], c.twist_sd) for i, c in enumerate(result.document.channels) if "twist" in c.fitted]
    # the rule's twist is seen near a coil, and fitted: 1 in seed 1, 3 in seed 45 (2026-12-15),
    # each within 4 of its own sd (a false alarm once in 16 000 if the sd is honest)
    assert fitted and all(abs(e) < 4 * sd for e, sd in fitted), fitted


def test_an_on_scalp_opm_array_reaches_the_bound():
    # 80 dual-axis QuSpin Gen2 cells (160 channels, MNE's 24 points of coil 8002 in a 2.5 mm rod) 9.5 cm about
    # the head origin, 34-56 mm from the nearest calibrator coil; 15 fT/sqrt(Hz)
    world = make_world("opm", seed=5, duration=5.0, noise=OPM_NOISE)
    problems = _problems(world, _calibrated(world))
    assert not problems, problems


def test_an_opm_arrays_held_twists_are_carried_in_its_sd_at_ten_times_the_signal_to_noise():
    # QuSpin's box repeats every half turn and sees its twist weakly: held nominal (its sd above
    # max_twist_sd), its 4 degrees of disorder moved the positions, which came out 1.69 and 1.83
    # times their sd with 10x the signal-to-noise (a calibrator 10x stronger); now the held
    # twist's a-priori sd is carried into theirs. The amplitudes are the world's with Gaussian
    # noise of known sd, so that only the fit is judged
    world = make_world("opm", seed=1)
    n = int(round(world.duration * world.session.sfreq))
    sigma = np.broadcast_to((world.noise * np.sqrt(2 / n) / 10)[:, None], world.amplitudes.shape).copy()
    M = world.amplitudes + np.random.default_rng(50).normal(0.0, sigma)
    result = calibrate_amplitudes(world.device, world.calibrator, M, sigma, imbalance_terms=0)
    err = sensor_errors(result.fitted, world.truth)
    sd = np.array([c.position_sd for c in result.document.channels], float)
    # 160 channels: an honest sd gives an RMS of about 1, scattering by ~10% (the band is 0.7-1.4)
    assert 0.7 <= np.sqrt(np.mean((err.position / sd) ** 2)) <= 1.3
    assert result.document.passed and not any(c.flags for c in result.document.channels)


def test_a_calibrator_of_16_coils_passes_with_its_far_channels_uncertain():
    # one 10 s block of 16 coils: about 60 Vectorview channels far from them come out with position
    # sd of 0.5-1 mm, flagged uncertain; counted as flagged they failed the version (0.20 > 0.05),
    # though each keeps an estimate ten times better than its nominal position
    world = make_world("neuromag", seed=1, n_coils=16, blocks=plan_drive(16, 1000.0, 10.0, n_blocks=1))
    result = _calibrated(world)
    doc = result.document
    assert doc.passed, [g.message for g in doc.gates if not g.passed]
    gate = {g.name: g for g in doc.gates}
    assert gate["flagged_fraction"].value == 0.0 and 0.1 < gate["uncertain_fraction"].value < 0.25
    problems = _problems(world, result)
    # nothing but the uncertain flags: positions at the 16-coil design's bound, sd honest
    assert all(p.startswith("flagged") and "'uncertain: position sd" in p for p in problems), problems


@pytest.mark.parametrize("system, seed, draw", [("neuromag", 2, 0), ("neuromag", 3, 0), ("neuromag", 3, 1), ("opm", 1, 0), ("opm", 1, 1)])
def test_a_70_mm_calibrator_with_coils_beside_the_sensors_flags_no_sound_channel(system, seed, draw):
    # coils 16-22 mm from the nearest sensors: MEG 0732 (a gradiometer) ended poor_fit at chi2
    # 3e4-7e4 from both of its second starts, MEG 0713 at 3e6; OPM003Z fitted its twist 71-75 degrees
    # off (a basin of chi2 24.7-25 where its nominal twist's is 11.5-25.3) and was flagged turned; MEG
    # 0421 a square's quarter turn off. The amplitudes are the world's with Gaussian noise of known sd
    world = make_world(system, seed=seed, calibrator_radius=0.07)
    n = int(round(world.duration * world.session.sfreq))
    sigma = np.broadcast_to((world.noise * np.sqrt(2 / n))[:, None], world.amplitudes.shape).copy()
    M = world.amplitudes + np.random.default_rng(60 + draw).normal(0.0, sigma)
    doc = calibrate_amplitudes(world.device, world.calibrator, M, sigma, imbalance_terms=0).document
    assert not {c.name: c.flags for c in doc.channels if c.flags}
    assert doc.passed, [g.message for g in doc.gates if not g.passed]


def test_50_hz_lab_with_a_16_7_hz_line_beside_a_12_5_hz_drive(tmp_path):
    world = make_world("neuromag", seed=3, lab=Lab(line_frequency=50.0, lines=((16.7, 1e-11),)))
    result = _calibrated(world)
    s = result.document.lockin
    assert (s.line_frequency, s.line_frequency_source) == (50.0, "detected")
    narrow = [ln for ln in s.lines_removed if ln.kind == "narrowband"]
    assert len(narrow) == 1 and abs(narrow[0].frequency - 16.7) < 1e-3, narrow
    problems = _problems(world, result)
    assert not problems, problems
    _assert_shields_as_well_as_the_truth(world, result.document, tmp_path)  # measured 0.989x, mag and grad


def test_noise_corner_at_the_drive_frequency(tmp_path):
    world = make_world("neuromag", seed=4, lab=Lab(noise_corner=12.5))
    result = _calibrated(world)
    assert not [ln for ln in result.document.lockin.lines_removed if ln.kind == "narrowband"]
    problems = _problems(world, result)
    assert not problems, problems
    _assert_shields_as_well_as_the_truth(world, result.document, tmp_path)  # measured 0.989x mag, 0.994x grad


def test_50_and_60_hz_both_present_are_both_detected_and_removed():
    lab = Lab(line_frequency=50.0, harmonics=(1.0, 0.3), lines=((60.0, 5e-12), (120.0, 2e-12)))
    world = make_world("neuromag", seed=5, lab=lab, n_coils=6, duration=5.0)
    s = lock_in_session(world.session, world.recordings(), n_channels=len(world.device.channels)).summary
    assert {50.0, 100.0, 60.0, 120.0} <= {ln.frequency for ln in s.lines_removed}
    assert (s.line_frequency, s.line_frequency_source) == (50.0, "detected")


def test_the_worlds_truth_is_what_its_recordings_carry():
    """The world labels its truth as MNE's field sees it. MNE's canonical Vectorview frames are
    unit and orthogonal to 1e-4 only, and its field scales with them; taken as the truth, they
    labelled gains 1e-4 off (a noiseless fit's gains 0.51 sd RMS from the truth; 1.2 in a 5 kHz block).
    Noiseless, the fit now reaches the truth's gains to a tenth of their sd; the rest is the
    magnetometers' twists held nominal where their sd exceeds a degree."""
    world = make_world("neuromag", seed=41)
    R = world.truth.sensors.rotations
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    result = calibrate_amplitudes(world.device, world.calibrator, world.amplitudes, world.amplitude_sigma(), imbalance_terms=0)
    err = sensor_errors(result.fitted, world.truth)
    z = err.gain / np.array([c.gain_sd for c in result.document.channels])
    assert np.sqrt(np.mean(z**2)) < 0.2, np.sqrt(np.mean(z**2))


def test_twists_beyond_the_held_few_degrees_are_freed_where_the_data_contradict_them():
    """Twice the disorder (10 mm, 8 degrees, twist included), one block. A magnetometer's twist
    that its data see worse than a degree is held nominal, which an 8 degree twist contradicts:
    MEG 0441 and MEG 1811 were flagged poor_fit (chi2 189 and 218 over 25) until a misfit
    channel's held twist became free where its data see it to 10 degrees."""
    world = make_world("neuromag", seed=50, displacement=0.01, angle=np.deg2rad(8.0), blocks=plan_drive(31, 1000.0, 10.0))
    result = _calibrated(world)
    assert not _problems(world, result), _problems(world, result)
    freed = [c.name for c in result.document.channels if c.name in ("MEG 0441", "MEG 1811") and c.twist_sd is not None]
    assert freed == ["MEG 0441", "MEG 1811"], freed


def test_the_papers_simplex_turns_no_sound_magnetometer():
    """The simplex builds its frames from the normals, so a square magnetometer's frame about its
    normal is the solver's, not a turn: judged by its whole frame, 54 of 102 Vectorview
    magnetometers were flagged turned and the version failed its flagged fraction (a review)."""
    world = make_world("neuromag", seed=1, duration=5.0)
    mags = [i for i, c in enumerate(world.device.channels) if c.resolved_kind == "magnetometer"]
    device = world.device.model_copy(update={"channels": [world.device.channels[i] for i in mags]})
    doc = calibrate(device, world.calibrator, world.session, [r[mags] for r in world.recordings()], method="simplex").document
    assert not [c.name for c in doc.channels if any(f.startswith(("turned", "displaced")) for f in c.flags)]
    assert {g.name: g.passed for g in doc.gates}["flagged_fraction"]
