"""Gradiometer imbalance (issue 13): recovered at the Cramer-Rao bound, written in full, used by maxwell_filter.

Room of the house: the acceptance tests of the imbalance fit and of flagged channels in a pipeline.

One Vectorview session of the independent world (``tests/mne_world.py``,
MNE's coil definitions and field code): positions within +-5 mm, frames
within 4 degrees, gains within +-3%, and imbalances in all three terms of
every planar gradiometer (0.1-1% of a pickup loop's response to a
homogeneous field). Amplitudes are the world's, with Gaussian noise of the
lock-in's sd (5 fT/sqrt(Hz), 3 fT/cm/sqrt(Hz), 10 s per coil); one
gradiometer is flagged before the fit, as the data checks would flag a
flat channel. One calibration serves every test here.
"""

import json
from dataclasses import replace

import mne
import numpy as np
import pytest

from megcal_core.calibrate import calibrate_amplitudes
from megcal_core.fif import canonical_device, write_fine_calibration
from megcal_core.forward import coil_fields
from megcal_core.frames import rotvec_to_matrix
from megcal_core.model import CalibratorModel, predict
from megcal_core.sensors import SensorArray
from megcal_core.simulate import simulate_session
from megcal_core.solvers.lm import IMBALANCE, covariance
from mne_world import interference, make_world, truth_document
from service.pipeline_client import apply_to_raw

FLAGGED = "MEG 1712"  # a gradiometer, flagged before the fit
ORIGIN = (0.0, 0.0, 0.04)  # m, device frame: the expansion origin of maxwell_filter, inside the helmet


@pytest.fixture(scope="module")
def session():
    world = make_world("neuromag", seed=1, imbalance=(1e-3, 1e-2))
    n = int(round(world.duration * world.session.sfreq))
    sigma = np.broadcast_to((world.noise * np.sqrt(2 / n))[:, None], world.amplitudes.shape).copy()
    M = world.amplitudes + np.random.default_rng(5).normal(0.0, sigma)
    names = [c.name for c in world.device.channels]
    flags = [["flat: no signal"] if name == FLAGGED else [] for name in names]
    result = calibrate_amplitudes(world.device, world.calibrator, M, sigma, channel_flags=flags)
    return world, sigma, result


@pytest.fixture(scope="module")
def files(session, tmp_path_factory):
    world, _, result = session
    tmp = tmp_path_factory.mktemp("imbalance")
    truth = truth_document(result.document, world.truth.sensors)
    return {
        "megcal": write_fine_calibration(tmp / "megcal.dat", result.document),
        "truth": write_fine_calibration(tmp / "truth.dat", truth),
        "balanced": write_fine_calibration(tmp / "balanced.dat", truth_document(result.document, world.truth.sensors, 0)),
        "megcal_applied": write_fine_calibration(tmp / "applied.dat", result.document, gains_applied=True),
        "truth_applied": write_fine_calibration(tmp / "truth_applied.dat", truth, gains_applied=True),
    }


def _grads(world):
    return world.truth.sensors.imbalanced & np.array([c.name != FLAGGED for c in world.device.channels])


def test_imbalances_are_recovered_at_the_cramer_rao_bound_with_honest_sd(session):
    world, sigma, result = session
    doc = result.document
    assert doc.passed, [g.message for g in doc.gates if not g.passed]
    grads = _grads(world)
    est = np.array([c.imbalance for c, g in zip(doc.channels, grads) if g])
    sd = np.array([c.imbalance_sd for c, g in zip(doc.channels, grads) if g], float)
    assert est.shape == (203, 3) and np.all(np.isfinite(sd))
    assert all("imbalance" in c.fitted for c, g in zip(doc.channels, grads) if g)
    err = est - world.truth.sensors.imbalance[grads]
    cal = CalibratorModel.from_contract(world.calibrator)
    free = np.broadcast_to(grads[:, None], grads.shape + (3,))
    blocks, _ = covariance(world.truth, cal, sigma, sensor_mask=grads | ~world.truth.sensors.imbalanced,
                           twist=world.truth.sensors.twist, imbalance=free)
    crb = np.sqrt(np.diagonal(blocks[:, IMBALANCE, IMBALANCE], axis1=1, axis2=2))[grads]
    ratio = np.sqrt(np.mean(err**2)) / np.sqrt(np.mean(crb**2))
    z = np.sqrt(np.mean((err / sd) ** 2))
    # 609 terms: the RMS of their errors scatters by ~3%; the bounds. Measured (seed 1): 0.93, 0.97
    assert ratio <= 1.3, ratio
    assert 0.7 <= z <= 1.4, z
    # what was planted is far above what the session resolves: the fit sees imbalance, not noise
    assert np.sqrt(np.mean(world.truth.sensors.imbalance[grads] ** 2)) > 5 * np.sqrt(np.mean(crb**2))


def test_a_weak_coil_leaves_no_square_magnetometer_a_quarter_turn_off(session):
    # coil 4 at half its moment in this helmet: the fit landed MEG 0431 and MEG 1831 91 degrees
    # about their normals, the same readings as their own twist (a square repeats every quarter
    # turn), and flagged both turned, as if their cables were swapped
    world, sigma, _ = session
    M = world.amplitudes + np.random.default_rng(5).normal(0.0, sigma)
    M[:, 4] *= 0.5
    result = calibrate_amplitudes(world.device, world.calibrator, M, sigma)
    flagged = {c.name: c.flags for c in result.document.channels if c.flags}
    assert not flagged, flagged
    assert [c.index for c in result.document.coils if c.flags] == [4]
    # and each magnetometer's calibrated frame, its twist included, within the 4 degrees of the
    # world's disorder of its nominal one (the output frame is the nominal helmet's)
    mags = np.array([k == "magnetometer" for k in world.truth.sensors.kinds])
    nominal = SensorArray.from_device(world.device).rotations[mags]
    relative = np.swapaxes(nominal, 1, 2) @ result.geometry.sensors.rotations[mags]
    turns = np.degrees(np.arccos(np.clip((np.trace(relative, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert turns.max() < 6, np.array(world.truth.sensors.names)[mags][turns >= 6]


def test_the_file_carries_three_terms_that_mne_reads_back(session, files):
    world, _, result = session
    lines = files["megcal"].read_text().splitlines()
    grads = world.truth.sensors.imbalanced
    assert [len(line.split()) for line in lines] == [16 if g else 14 for g in grads]
    cal = mne.preprocessing.read_fine_calibration(files["megcal"])
    written = np.array([imb for imb, g in zip(cal["imb_cals"], grads) if g])
    # six decimals in the file: 5e-7 absolute
    np.testing.assert_allclose(written, [c.imbalance for c, g in zip(result.document.channels, grads) if g], atol=5.1e-7)


def _shielding(raw, calibration):
    out = mne.preprocessing.maxwell_filter(
        raw, origin=ORIGIN, coord_frame="meg", calibration=calibration, regularize=None, verbose="error"
    ).get_data()
    y = raw.get_data()
    good = ~np.isin(raw.ch_names, raw.info["bads"])
    kinds = np.array(raw.get_channel_types())
    return {k: np.linalg.norm(y[(kinds == k) & good]) / np.linalg.norm(out[(kinds == k) & good]) for k in ("mag", "grad")}


@pytest.fixture(scope="module")
def interfered(session):
    world, _, _ = session
    return mne.io.RawArray(interference(world), world.info.copy(), verbose="error")  # the nominal info, as a lab's files


def test_maxwell_filter_shields_with_our_file_as_well_as_with_the_truth(session, files, interfered):
    raw = interfered.copy()
    raw.info["bads"] = [FLAGGED]
    ours, truth, balanced = (_shielding(raw, files[k]) for k in ("megcal", "truth", "balanced"))
    # measured (seed 1), mag / grad: ours ~ truth; the truth without its imbalances shields the grads far worse
    for kind in ("mag", "grad"):
        assert ours[kind] >= 0.9 * truth[kind], (kind, ours, truth)
    assert truth["grad"] > 3 * balanced["grad"], (truth, balanced)


def test_flagged_channels_reach_info_bads_and_maxwell_filter_leaves_them_out(session, files, interfered):
    world, _, result = session
    doc = result.document
    assert doc.bads == [FLAGGED]
    geometry = json.loads(doc.model_dump_json())
    raw = interfered.copy()
    report = apply_to_raw(raw, geometry)
    assert report.bads == [FLAGGED] and raw.info["bads"] == [FLAGGED]
    kept = interfered.copy()
    apply_to_raw(kept, geometry, bads=False)
    assert kept.info["bads"] == []  # the opt-out
    clean = mne.preprocessing.maxwell_filter(raw, origin=ORIGIN, coord_frame="meg", calibration=files["megcal_applied"],
                                             regularize=None, verbose="error").get_data()
    # the flagged channel's data do not reach the other channels' output: spoil them and nothing changes
    spoiled = raw.copy()
    spoiled._data[raw.ch_names.index(FLAGGED)] += 1e-9
    out = mne.preprocessing.maxwell_filter(spoiled, origin=ORIGIN, coord_frame="meg", calibration=files["megcal_applied"],
                                           regularize=None, verbose="error").get_data()
    others = np.arange(len(raw.ch_names)) != raw.ch_names.index(FLAGGED)
    np.testing.assert_allclose(out[others], clean[others], rtol=0, atol=1e-9 * np.abs(clean[others]).max())


def test_the_one_term_model_fits_ex_alone_and_writes_14_field_lines(tmp_path):
    """MaxFilter's 1-term model: megcal's own forward here (the 3-term test above has the independent physics)."""
    sim = simulate_session(device=canonical_device("neuromag", "vectorview"), seed=2, displacement=0.002,
                           angle_spread=0.05, gain_spread=0.03, imbalance=(1e-3, 1e-2))
    b = sim.truth.sensors.imbalance * [1.0, 0.0, 0.0]  # the ex term alone
    truth = replace(sim.truth, sensors=sim.truth.sensors.replace(imbalance=b))
    _, sigma = sim.noisy_amplitudes(1)
    M = predict(truth, CalibratorModel.from_contract(sim.calibrator)).value + np.random.default_rng(2).normal(0.0, sigma)
    doc = calibrate_amplitudes(sim.device, sim.calibrator, M, sigma, imbalance_terms=1).document
    grads = sim.truth.sensors.imbalanced
    assert doc.passed and all(len(c.imbalance) == 1 for c, g in zip(doc.channels, grads) if g)
    z = np.array([(c.imbalance[0] - t) / c.imbalance_sd[0] for c, t, g in zip(doc.channels, b[:, 0], grads) if g])
    # 204 terms: a z-RMS scatters by ~5%; the band
    assert 0.7 <= np.sqrt(np.mean(z**2)) <= 1.4
    path = write_fine_calibration(tmp_path / "one.dat", doc)
    assert {len(line.split()) for line in path.read_text().splitlines()} == {14}
    cal = mne.preprocessing.read_fine_calibration(path)
    assert all(len(cal["imb_cals"][i]) == 1 for i in np.flatnonzero(grads))


def test_the_imbalance_s_derivatives_match_central_differences():
    """With the pickups at work: position, rotation, moment and imbalance derivatives of a Vectorview gradiometer."""
    rng = np.random.default_rng(4)
    sensors = SensorArray.from_device(canonical_device("neuromag", "vectorview")).subset(np.arange(306) < 6)
    sensors = sensors.replace(imbalance=np.where(sensors.imbalanced[:, None], rng.uniform(-6e-3, 6e-3, (6, 3)), 0.0))
    c, q = rng.normal(size=(4, 3)) * 0.02 + [0, 0, 0.04], rng.normal(size=(4, 3)) * 1e-7
    exact = coil_fields(sensors, c, q, jacobian=True)

    def central(f, h):
        return (f(h) - f(-h)) / (2 * h)

    # as in test_forward.py: O(h^2) truncation and O(eps/h) rounding both below 1e-7 relative
    for a in range(3):
        e = np.eye(3)[a]
        checks = [
            (lambda h: coil_fields(sensors.replace(positions=sensors.positions + h * e), c, q).value, 1e-6, exact.d_position),
            (lambda h: coil_fields(sensors.replace(rotations=sensors.rotations @ rotvec_to_matrix(h * e)), c, q).value, 1e-6,
             exact.d_rotation),
            (lambda h: coil_fields(sensors, c, q + h * e).value, 1e-13, exact.d_moment),
            (lambda h: coil_fields(sensors.replace(imbalance=sensors.imbalance + h * e), c, q).value, 1e-6, exact.d_imbalance),
        ]
        for f, h, d in checks:
            np.testing.assert_allclose(central(f, h), d[..., a], atol=1e-7 * np.abs(d).max())
    assert np.all(exact.d_imbalance[~sensors.imbalanced] == 0) and np.any(exact.d_imbalance[sensors.imbalanced])


def test_a_document_without_imbalance_writes_one_zero_term(session, tmp_path):
    """A calibration with ``imbalance_terms=0`` (or an older document): 14-field lines, imbalance 0."""
    _, _, result = session
    chs = [c.model_copy(update={"imbalance": None, "imbalance_sd": None}) for c in result.document.channels]
    path = write_fine_calibration(tmp_path / "none.dat", result.document.model_copy(update={"channels": chs}))
    cal = mne.preprocessing.read_fine_calibration(path)
    grads = np.array([c.imbalance is not None for c in result.document.channels])
    assert {len(line.split()) for line in path.read_text().splitlines()} == {14}
    assert all(cal["imb_cals"][i].tolist() == [0.0] for i in np.flatnonzero(grads))
