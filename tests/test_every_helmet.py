"""Every helmet a lab owns: every coil type MNE defines, CTF reference channels, OPMs, noise-free data.

The readings here are simulated by :func:`mne_world_amplitudes`, a small
simulator built on MNE-Python's own forward path (its coil definitions and
its magnetic dipole field code), not on megcal_core's forward model, so the
fits are tested against a world megcal did not write.
"""

from dataclasses import replace

import numpy as np
import pytest

from megcal_core.calibrate import calibrate_amplitudes
from megcal_core.contract import COIL_TYPES, REFERENCE_COIL_TYPES, Channel, Device
from megcal_core.fif import canonical_device, device_from_info, write_fine_calibration
from megcal_core.frames import frame_from_normal
from megcal_core.initial import fit_sphere
from megcal_core.lockin import NOISE_FLOOR
from megcal_core.metrics import cramer_rao, sensor_errors
from megcal_core.model import CalibratorModel, Geometry, Pose, predict
from megcal_core.sensors import SensorArray
from megcal_core.simulate import helmet_positions, simulate_session

_REF_MEG_CH, _MEG_CH = 301, 1  # FIFFV_REF_MEG_CH, FIFFV_MEG_CH
_POINT_MAGNETOMETER = 2000  # MNE's coil type of a point magnetometer


def mne_world_amplitudes(truth: Geometry, calibrator: CalibratorModel, reference=None) -> np.ndarray:
    """Noise-free readings (T, or T/m) of every sensor for every coil, from MNE's forward code.

    Each sensor becomes an MNE channel (``loc`` from its position and frame,
    its coil type, a point magnetometer where it has none) and MNE's private
    ``_create_meg_coils`` and ``_magnetic_dipole_field_vec`` give the field of
    each calibrator coil, a dipole of moment ``intensity * moment * normal``.
    """
    from mne.forward._compute_forward import _magnetic_dipole_field_vec
    from mne.forward._make_forward import _create_meg_coils

    s = truth.sensors
    reference = np.zeros(len(s), bool) if reference is None else reference
    chs = [
        dict(
            ch_name=name,
            kind=_REF_MEG_CH if ref else _MEG_CH,
            coil_type=_POINT_MAGNETOMETER if t is None else t,
            loc=np.concatenate([p, R[:, 0], R[:, 1], R[:, 2]]),
        )
        for name, t, p, R, ref in zip(s.names, s.coil_types, s.positions, s.rotations, reference)
    ]
    coils = _create_meg_coils(chs, "accurate")
    centers, moments = truth.coil_centers(calibrator), truth.coil_moments(calibrator)
    field = _magnetic_dipole_field_vec(centers, coils).reshape(len(centers), 3, len(chs))
    # MNE's field is in T per A m^2, mu0 / 4 pi included
    return s.gains[:, None] * np.einsum("kcn,kc->nk", field, moments)


def _helmet_centred(truth: Geometry, helmet) -> Geometry:
    """The truth with the calibrator about the centre of the helmet's own sensors (references left out)."""
    center, _ = fit_sphere(truth.sensors.positions[helmet])
    shift = center - fit_sphere(truth.sensors.positions)[0]
    return replace(truth, pose=Pose(truth.pose.rotation, truth.pose.translation + shift))


def _z_rms(err, sd):
    return float(np.sqrt(np.mean((err / sd) ** 2)))


# --------------------------------------------------------------------------
# Every coil type


def test_the_coil_types_are_those_of_mnes_coil_definitions():
    from mne.forward._make_forward import _read_coil_defs

    classes = {int(d["coil_type"]): int(d["coil_class"]) for d in _read_coil_defs(verbose=False)}
    assert set(COIL_TYPES) == set(classes)
    # MNE's coil classes: 1 magnetometer, 2 axial (or off-diagonal) gradiometer, 3 planar gradiometer
    expected = {1: {"magnetometer"}, 2: {"axial_gradiometer", "offdiagonal_gradiometer"}, 3: {"planar_gradiometer"}}
    assert all(COIL_TYPES[t] in expected[c] for t, c in classes.items())
    assert REFERENCE_COIL_TYPES <= set(COIL_TYPES)


def test_a_coil_type_without_a_definition_is_refused_by_name():
    with pytest.raises(ValueError, match="coil_type 1234 has no definition in MNE's coil_def.dat"):
        Channel(name="X", position=(0, 0, 0.1), normal=(0, 0, 1), coil_type=1234)


@pytest.mark.parametrize("coil_type", sorted(COIL_TYPES))
def test_every_coil_type_registers_and_simulates(coil_type):
    ex, ey, ez = frame_from_normal(np.array([[0.3, 0.2, 1.0]]) / np.linalg.norm([0.3, 0.2, 1.0]))[0].T
    channel = Channel(name=f"C{coil_type}", position=(0.01, -0.02, 0.1), ex=tuple(ex), ey=tuple(ey), ez=tuple(ez), coil_type=coil_type)
    device = Device(id="one", channels=[channel])
    assert Device.model_validate_json(device.model_dump_json()) == device  # registers as the service stores it
    assert channel.is_reference == (coil_type in REFERENCE_COIL_TYPES)
    sensors = SensorArray.from_device(device)
    calibrator = CalibratorModel(
        positions=np.array([[0.0, 0.0, 0.03], [0.02, 0.0, 0.02], [0.0, -0.02, 0.04]]),
        normals=np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.6, 0.8]]),
        moments=np.full(3, 1e-7),
    )
    truth = Geometry(sensors, Pose.identity(), np.ones(3))
    ours, mne_world = predict(truth, calibrator).value, mne_world_amplitudes(truth, calibrator)
    assert np.all(np.abs(mne_world) > 0)
    # the same integration points in double precision: they agree to rounding
    np.testing.assert_allclose(ours, mne_world, rtol=1e-9)


# --------------------------------------------------------------------------
# CTF275 with its 29 reference channels


def _framed(name: str, position, normal, coil_type: int) -> Channel:
    R = frame_from_normal(np.asarray(normal, float)[None] / np.linalg.norm(normal))[0]
    return Channel(name=name, position=tuple(position), ex=tuple(R[:, 0]), ey=tuple(R[:, 1]), ez=tuple(R[:, 2]), coil_type=coil_type)


def _ctf275_with_references() -> Device:
    """MNE's canonical CTF275 helmet plus 29 references 8-12 cm above its top, as a CTF system carries them.

    Nine reference magnetometers (5002) in three orthogonal triplets and twenty
    reference gradiometers (5003) about the helmet's axis.
    """
    helmet = canonical_device("ctf275", "ctf275-refs").channels
    top = np.array([0.0, 0.0, max(c.position[2] for c in helmet)])
    rng = np.random.default_rng(19)
    refs = []
    for t in range(3):
        centre = top + [0.03 * np.cos(2 * np.pi * t / 3), 0.03 * np.sin(2 * np.pi * t / 3), 0.08]
        refs += [_framed(f"BR{t + 1}{name}", centre, axis, 5002) for axis, name in zip(np.eye(3), "XYZ")]
    for j in range(20):
        c, s = np.cos(2 * np.pi * j / 20), np.sin(2 * np.pi * j / 20)
        refs.append(_framed(f"G{j + 1:02d}", top + [0.06 * c, 0.06 * s, 0.09 + 0.03 * rng.uniform()], [c, s, 1.0 + j % 3], 5003))
    return Device(id="ctf275-refs", name="CTF275 with references", channels=list(helmet) + refs)


@pytest.fixture(scope="module")
def ctf_with_references():
    device = _ctf275_with_references()
    reference = np.array([c.is_reference for c in device.channels])
    sim = simulate_session(device=device, seed=5)
    cal = CalibratorModel.from_contract(sim.calibrator)
    truth = _helmet_centred(sim.truth, ~reference)
    S = sim.amplitude_sigma()
    M = mne_world_amplitudes(truth, cal, reference) + S * np.random.default_rng(6).standard_normal(S.shape)
    result = calibrate_amplitudes(device, sim.calibrator, M, S)
    return device, reference, truth, cal, S, result


@pytest.mark.slow
def test_ctf275_with_references_reaches_the_bound_and_keeps_the_gates(ctf_with_references, tmp_path):
    device, reference, truth, cal, S, result = ctf_with_references
    doc = result.document
    assert sum(ch.reference for ch in doc.channels) == 29
    assert doc.passed, [g.message for g in doc.gates if not g.passed]
    helmet_flagged = [ch.name for ch, ref in zip(doc.channels, reference) if ch.flags and not ref]
    assert len(helmet_flagged) <= 2, helmet_flagged
    err = sensor_errors(result.fitted, truth)
    crb = cramer_rao(truth, cal, S)
    # 274 sensors: the RMS of 3-D errors scatters by ~4%; 1.2 is the bound
    ratio = np.sqrt(np.mean(err.position[~reference] ** 2)) / crb.rms_position(~reference)
    assert ratio <= 1.2, ratio
    calibrated = np.array([bool(ch.fitted) for ch in doc.channels]) & reference
    for i in np.flatnonzero(reference & ~calibrated):  # not fitted: kept nominal
        np.testing.assert_allclose(doc.channels[i].position, device.channels[i].position, atol=1e-12)
    if calibrated.any():
        sd = np.array([doc.channels[i].position_sd for i in np.flatnonzero(calibrated)])
        # 29 references at most: the z-rms of so few scatters by ~15%, inside the issue's [0.7, 1.4]
        assert 0.7 <= _z_rms(err.position[calibrated], sd) <= 1.4
        assert np.all(sd <= 1e-3)
    # the fine-calibration file keeps them too: maxwell_filter wants references when it does not ignore them
    import mne

    fine = mne.preprocessing.read_fine_calibration(write_fine_calibration(tmp_path / "sss_cal.dat", doc))
    assert {device.channels[i].name for i in np.flatnonzero(reference)} <= set(fine["ch_names"])


def test_a_fif_of_a_device_with_references_imports_them(tmp_path):
    import mne

    device = _ctf275_with_references()
    ch_types = ["ref_meg" if c.is_reference else "mag" for c in device.channels]
    info = mne.create_info([c.name for c in device.channels], 1000.0, ch_types)
    with info._unlock():
        for ch, c in zip(info["chs"], device.channels):
            ch["coil_type"] = c.coil_type
            ch["loc"] = np.concatenate([c.position, c.ex, c.ey, c.ez])
    fname = tmp_path / "ctf_raw.fif"
    mne.io.RawArray(np.zeros((len(device.channels), 10)), info, verbose=False).save(fname, verbose=False)
    imported = device_from_info(mne.io.read_info(fname, verbose=False), "ctf275-refs")
    assert [c.name for c in imported.channels] == [c.name for c in device.channels]
    assert [c.is_reference for c in imported.channels] == [c.is_reference for c in device.channels]
    assert sum(c.reference for c in imported.channels) == 29
    assert {c.coil_type for c in imported.channels if c.reference} == {5002, 5003}
    # FIF keeps loc in float32: positions agree to ~1e-8 m
    np.testing.assert_allclose([c.position for c in imported.channels], [c.position for c in device.channels], atol=1e-7)


# --------------------------------------------------------------------------
# OPMs and noise-free data


def test_a_quspin_gen2_helmet_reaches_the_bound():
    pos = helmet_positions(100, radius=0.1)  # OPMs sit on the scalp, closer than SQUIDs
    device = Device(
        id="quspin-gen2",
        channels=[
            Channel(name=f"OPM{i:03d}", position=tuple(p), normal=tuple(p / np.linalg.norm(p)), coil_type=8002)
            for i, p in enumerate(pos)
        ],
    )
    sim = simulate_session(device=device, seed=7)
    cal = CalibratorModel.from_contract(sim.calibrator)
    S = sim.amplitude_sigma()
    M = mne_world_amplitudes(sim.truth, cal) + S * np.random.default_rng(8).standard_normal(S.shape)
    result = calibrate_amplitudes(device, sim.calibrator, M, S)
    err = sensor_errors(result.fitted, sim.truth)
    crb = cramer_rao(sim.truth, cal, S)
    # 100 sensors: the RMS of 3-D errors scatters by ~7%; 1.2 is the bound
    assert np.sqrt(np.mean(err.position**2)) / crb.rms_position() <= 1.2
    sd = np.array([c.position_sd for c in result.document.channels])
    # 100 sensors: the z-rms scatters by ~7%, well inside the issue's [0.7, 1.4]
    assert 0.7 <= _z_rms(err.position, sd) <= 1.4
    assert result.document.passed, [g.message for g in result.document.gates if not g.passed]


@pytest.mark.slow  # ~50 s: the huber fit of noise-free data spends its first fits at their iteration limit
def test_noise_free_vectorview_data_calibrate_to_the_bounds_limit():
    device = canonical_device("neuromag", "vectorview")
    sim = simulate_session(device=device, seed=9)
    M = mne_world_amplitudes(sim.truth, CalibratorModel.from_contract(sim.calibrator))
    # what the lock-in reports for a noise-free recording: its floor, a fraction of each recording's range
    S = NOISE_FLOOR * 2 * np.abs(M)
    result = calibrate_amplitudes(device, sim.calibrator, M, S)
    assert not any(ch.flags for ch in result.document.channels), [ch.flags for ch in result.document.channels if ch.flags]
    err = sensor_errors(result.fitted, sim.truth)
    # the bound: the model's own accuracy, far below any noise, leaves errors under 1 um
    assert np.max(err.position) < 1e-6, np.max(err.position)
    assert result.document.passed, [g.message for g in result.document.gates if not g.passed]


def test_a_fif_channel_of_an_undefined_coil_type_is_refused_by_name():
    import mne

    info = mne.create_info(["MEG 001", "MEG 002"], 1000.0, "mag")
    with info._unlock():
        for ch in info["chs"]:
            ch["loc"] = np.r_[0.0, 0.0, 0.1, np.eye(3).ravel()]
        info["chs"][1]["coil_type"] = 9999
    with pytest.raises(ValueError, match=r"MEG 002 \(9999\)"):
        device_from_info(info, "bad")
