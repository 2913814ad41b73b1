"""Issue 11 in the engine: twists fitted where the data see them, and a calibrator pose judged by physics.

The device is made of MNE's own coil definitions (Vectorview magnetometers,
coil 3024, MNE's accurate 16-point square of 25.8 mm, through
``megcal_core.sensors``); the amplitudes come from megcal's forward model.
"""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from megcal_core.calibrate import calibrate_amplitudes
from megcal_core.contract import Device
from megcal_core.fif import canonical_device
from megcal_core.metrics import calibrator_alignment
from megcal_core.model import CalibratorModel, Pose, predict
from megcal_core.quality import QualityLimits, coil_clearance, coils_outside_helmet
from megcal_core.sensors import SensorArray
from megcal_core.simulate import calibrator_positions, simulate_session
from megcal_core.stages.judge import pose_uncertainty

HEAD = np.array([0.0, 0.0, 0.04])  # MNE's default head origin in device coordinates (m)
TWIST = np.deg2rad(2.0)


@pytest.fixture(scope="module")
def twisted_magnetometer():
    """102 Vectorview magnetometers, the calibrator where a head sits, the top magnetometer twisted by 2 degrees."""
    vectorview = canonical_device("neuromag", "vectorview")
    device = Device(id="vv-mags", channels=[c for c in vectorview.channels if c.coil_type == 3024])
    sim = simulate_session(device=device, seed=2, pose_angle=0.0)
    cal = CalibratorModel.from_contract(sim.calibrator)
    sensors = sim.truth.sensors
    top = int(np.argmax(sensors.positions[:, 2]))
    rotations = sensors.rotations.copy()
    rotations[top] = rotations[top] @ Rotation.from_rotvec([0.0, 0.0, TWIST]).as_matrix()
    truth = replace(sim.truth, sensors=sensors.replace(rotations=rotations), pose=Pose(np.eye(3), HEAD))
    _, sigma = sim.noisy_amplitudes(1)
    amplitudes = predict(truth, cal).value + np.random.default_rng(0).normal(0.0, sigma)
    return device, sim.calibrator, truth, top, amplitudes, sigma


def _twist_errors(result, truth):
    """Fitted minus true rotation about each sensor's own normal (rad), after the roto-translation."""
    aligned = result.fitted.transformed(calibrator_alignment(result.fitted.pose, truth.pose))
    relative = np.swapaxes(truth.sensors.rotations, 1, 2) @ aligned.sensors.rotations
    return Rotation.from_matrix(relative).as_rotvec()[:, 2]


def test_a_twisted_vectorview_magnetometer_gets_its_twist_fitted_with_an_honest_sd(twisted_magnetometer):
    device, calibrator, truth, top, M, S = twisted_magnetometer
    result = calibrate_amplitudes(device, calibrator, M, S)
    doc = result.document
    channel = doc.channels[top]
    assert channel.flags == []
    assert channel.fitted == ["position", "normal", "twist", "gain"]
    assert channel.twist_sd < np.deg2rad(0.5)  # the data see it: well under the 1-degree limit
    err = _twist_errors(result, truth)
    fitted = np.array(["twist" in c.fitted for c in doc.channels])
    sd = np.array([c.twist_sd if c.twist_sd is not None else np.nan for c in doc.channels])
    # one Gaussian draw stays within 4 sd with probability 1 - 6e-5
    assert abs(err[top]) < 4 * sd[top]
    # ~30 fitted twists: the RMS of error/sd scatters by ~13%; the honesty band
    assert fitted.sum() >= 10
    assert 0.7 <= np.sqrt(np.mean((err[fitted] / sd[fitted]) ** 2)) <= 1.4
    assert all(c.twist_sd is None for c, f in zip(doc.channels, fitted) if not f)
    assert doc.passed, [g.message for g in doc.gates if not g.passed]


def test_the_same_twist_held_nominal_is_flagged(twisted_magnetometer):
    # the premise of the test above: a limit no twist can meet turns the fit back into the old rule
    device, calibrator, truth, top, M, S = twisted_magnetometer
    doc = calibrate_amplitudes(device, calibrator, M, S, limits=QualityLimits(max_twist_sd=1e-9, max_misfit_twist_sd=1e-9)).document
    assert any(f.startswith("poor_fit") for f in doc.channels[top].flags)
    assert not any("twist" in c.fitted for c in doc.channels)


def test_a_held_twist_the_data_contradict_is_freed(twisted_magnetometer):
    # no twist freed by its sd alone: the twisted magnetometer misfits held nominal, and is freed
    # as a misfit whose data see its twist (to max_misfit_twist_sd), which explains it
    device, calibrator, truth, top, M, S = twisted_magnetometer
    doc = calibrate_amplitudes(device, calibrator, M, S, limits=QualityLimits(max_twist_sd=1e-9)).document
    assert "twist" in doc.channels[top].fitted and doc.channels[top].twist_sd is not None
    assert all(c.flags == [] for c in doc.channels), [(c.name, c.flags) for c in doc.channels if c.flags]


def test_a_point_magnetometer_twist_is_reported_not_fitted():
    sim = simulate_session(60, seed=4)  # point magnetometers: no coil_type
    M, S = sim.noisy_amplitudes(0)
    doc = calibrate_amplitudes(sim.device, sim.calibrator, M, S).document
    assert all(c.fitted == ["position", "normal", "gain"] and c.twist_sd is None for c in doc.channels)


def test_a_calibrator_at_the_head_position_passes_every_pose_gate(twisted_magnetometer):
    device, calibrator, *_ , M, S = twisted_magnetometer
    gates = {g.name: g for g in calibrate_amplitudes(device, calibrator, M, S).document.gates}
    for name in ("calibrator_inside", "calibrator_clearance", "calibrator_pose_sd", "calibrator_fit"):
        assert gates[name].passed, gates[name].message
    assert "calibrator_offset" not in gates  # the sphere-distance rule is gone


@pytest.fixture(scope="module")
def helmet():
    nominal = SensorArray.from_device(canonical_device("neuromag", "vectorview"))
    return nominal.positions, nominal.normals, calibrator_positions(0.055, 31)


def test_pose_physics_inside_and_clear_at_the_head(helmet):
    positions, normals, coils = helmet
    assert not coils_outside_helmet(coils + HEAD, positions, normals).any()
    # the top coil comes within ~2.4 cm of the top sensors: clear of the 1 cm limit, and close
    assert 0.02 < coil_clearance(coils + HEAD, positions) < 0.03


@pytest.mark.parametrize("where", [(0.0, 0.0, 0.12), (0.13, 0.0, 0.0), (0.0, -0.13, 0.02)], ids=["top", "side", "front"])
def test_pose_physics_outside_the_helmet_or_through_the_sensors_fails(helmet, where):
    positions, normals, coils = helmet
    moved = coils + np.array(where)
    assert coils_outside_helmet(moved, positions, normals).any()
    assert coil_clearance(moved, positions) < QualityLimits().min_coil_clearance


def test_pose_sd_grows_with_the_noise(twisted_magnetometer):
    device, calibrator, truth, *_ , S = twisted_magnetometer
    cal = CalibratorModel.from_contract(calibrator)
    mask = np.ones(S.shape, bool)
    quiet = pose_uncertainty(truth, cal, S, mask)
    # linear in sigma: the Fisher information scales as 1/sigma^2; 1e-6 relative is rounding
    assert pose_uncertainty(truth, cal, 1e5 * S, mask) == pytest.approx(1e5 * quiet, rel=1e-6)
    assert quiet < QualityLimits().max_pose_sd < 1e5 * quiet
