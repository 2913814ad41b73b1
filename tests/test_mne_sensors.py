"""Real sensor types: a Vectorview helmet simulated and fitted with MNE's accurate coil definitions."""

from dataclasses import replace

import numpy as np
import pytest

from megcal_core.calibrate import calibrate_amplitudes
from megcal_core.fif import canonical_device
from megcal_core.forward import coil_fields
from megcal_core.metrics import cramer_rao, sensor_errors
from megcal_core.model import CalibratorModel
from megcal_core.sensors import POINT_MAGNETOMETER, SensorArray, mne_shape
from megcal_core.simulate import simulate_session


@pytest.fixture(scope="module")
def vectorview():
    device = canonical_device("neuromag", "vectorview")
    sim = simulate_session(device=device, seed=2)
    M, S = sim.noisy_amplitudes(1)
    return device, sim, M, S


def test_canonical_device_carries_mne_geometry(vectorview):
    device, *_ = vectorview
    kinds = [c.resolved_kind for c in device.channels]
    assert len(device.channels) == 306
    assert kinds.count("magnetometer") == 102 and kinds.count("planar_gradiometer") == 204
    grad = next(c for c in device.channels if c.coil_type == 3012)
    F = np.array([grad.ex, grad.ey, grad.ez])
    np.testing.assert_allclose(F @ F.T, np.eye(3), atol=1e-12)  # re-orthonormalised from float32 loc
    arr = SensorArray.from_device(device)
    assert arr.twist.sum() == 204  # gradiometers see their twist, magnetometers do not


def test_planar_gradiometer_weights_read_tesla_per_metre():
    shape = mne_shape(3012, "accurate")
    # +-1/baseline weights: a uniform gradient dB_z/dx = 1 T/m reads 1
    x = shape.points[:, 0]
    np.testing.assert_allclose(np.sum(shape.weights * x * shape.directions[:, 2]), 1.0, rtol=1e-3)
    assert np.sum(shape.weights) == pytest.approx(0.0, abs=1e-9)  # blind to a uniform field


def test_magnetometers_and_gradiometers_reach_the_cramer_rao_bound(vectorview):
    device, sim, M, S = vectorview
    result = calibrate_amplitudes(device, sim.calibrator, M, S)
    err = sensor_errors(result.fitted, sim.truth)
    # the bound of the model fitted: 3 imbalance terms per gradiometer besides its geometry and gain
    crb = cramer_rao(sim.truth, CalibratorModel.from_contract(sim.calibrator), S, imbalance_terms=3)
    kinds = np.array(sim.truth.sensors.kinds)
    for kind in ("magnetometer", "planar_gradiometer"):
        m = kinds == kind
        ratio = np.sqrt(np.mean(err.position[m] ** 2)) / crb.rms_position(m)
        # 102 or 204 sensors: the RMS scatters by 3-4%; 1.5 is the bound
        assert ratio < 1.5, (kind, ratio)
    sd = np.array([c.position_sd for c in result.document.channels])
    assert 0.7 <= np.sqrt(np.mean((err.position / sd) ** 2)) <= 1.4
    assert result.document.channels[0].coil_type == device.channels[0].coil_type


def test_a_point_model_of_the_same_data_does_measurably_worse(vectorview):
    device, sim, M, S = vectorview
    accurate = sensor_errors(calibrate_amplitudes(device, sim.calibrator, M, S).fitted, sim.truth)
    point_fit = calibrate_amplitudes(device, sim.calibrator, M, S, accuracy="point")
    point = sensor_errors(point_fit.fitted, sim.truth)
    rms = lambda e: np.sqrt(np.mean(e.position**2))  # noqa: E731
    # measured: ~1.4 mm against ~30 um; a factor 10 is a conservative floor for "measurably"
    assert rms(point) > 10 * rms(accurate)
    assert point_fit.document.fit.chi2_per_dof > 10  # and the data say so


def _opm_helmet():
    from megcal_core.contract import Channel, Device
    from megcal_core.simulate import helmet_positions

    pos = helmet_positions(100, radius=0.1)  # OPMs sit on the scalp, closer than SQUIDs
    return Device(
        id="opm-100",
        channels=[
            Channel(name=f"OPM{i:03d}", position=tuple(p), normal=tuple(p / np.linalg.norm(p)), coil_type=8101)
            for i, p in enumerate(pos)
        ],
    )


@pytest.mark.parametrize("make_device", [lambda: canonical_device("ctf275", "ctf275"), _opm_helmet], ids=["ctf275-axial", "opm"])
def test_axial_gradiometers_and_opms_reach_the_cramer_rao_bound(make_device):
    device = make_device()
    sim = simulate_session(device=device, seed=3)
    M, S = sim.noisy_amplitudes(2)
    result = calibrate_amplitudes(device, sim.calibrator, M, S)
    err = sensor_errors(result.fitted, sim.truth)
    # the bound of the model fitted: 3 imbalance terms per gradiometer besides its geometry and gain
    crb = cramer_rao(sim.truth, CalibratorModel.from_contract(sim.calibrator), S, imbalance_terms=3)
    # 100-274 sensors: the RMS of 3-D errors scatters by ~4%; 1.5 is the bound
    assert np.sqrt(np.mean(err.position**2)) / crb.rms_position() < 1.5
    assert not SensorArray.from_device(device).twist.any()  # symmetric about their normal
    assert result.document.passed


@pytest.mark.parametrize("coil_type, axisymmetric", [
    (5001, True),  # CTF axial gradiometer: a circle, MNE's centre and six points 60 degrees apart per coil
    (6001, True),  # KIT axial gradiometer, the same rule
    (4001, True),  # Magnes magnetometer
    (3024, False),  # Vectorview magnetometer: a square (4 x 4 points), whose twist is real
    (3012, False),  # Vectorview planar gradiometer
    (5002, False),  # CTF reference magnetometer: a square of 4 points
    (8101, False),  # FieldLine OPM: 24 points in a 2.5 x 1 x 1 mm box
])
def test_circular_coils_are_axisymmetric_and_squares_are_not(coil_type, axisymmetric):
    shape = mne_shape(coil_type)
    sensors = SensorArray.from_shapes(["a"], [[0.0, 0.0, 0.1]], [np.eye(3)], [1.0], [shape], [coil_type])
    assert sensors.axisymmetric.tolist() == [axisymmetric]


@pytest.mark.parametrize("coil_type, turns", [
    (3022, 4), (3024, 4),  # Vectorview magnetometers: squares of 4 x 4 points
    (3012, 1),  # Vectorview planar gradiometer: a half turn reverses it
    (8002, 2), (8101, 2),  # QuSpin's and FieldLine's OPMs: boxes of 24 points, longer one way
    (5001, 6),  # CTF axial gradiometer: MNE's accurate circle, six points 60 degrees apart
])
def test_a_rule_repeats_with_its_own_symmetry_about_the_normal(coil_type, turns):
    shape = mne_shape(coil_type)
    sensors = SensorArray.from_shapes(["a"], [[0.0, 0.0, 0.1]], [np.eye(3)], [1.0], [shape], [coil_type])
    assert sensors.twist_symmetry.tolist() == [turns]


def test_a_twist_a_quarter_turn_off_is_turned_back_with_the_same_readings():
    sensors = SensorArray.from_device(canonical_device("neuromag", "vectorview"))
    mag, grad = sensors.kinds.index("magnetometer"), sensors.kinds.index("planar_gradiometer")

    def about_normal(degrees):
        c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    rotations = sensors.rotations.copy()
    rotations[mag] = rotations[mag] @ about_normal(93.0)
    rotations[grad] = rotations[grad] @ about_normal(90.0)
    turned = sensors.replace(rotations=rotations)
    back = turned.twists_nearest(sensors.rotations)
    # the magnetometer 3 degrees from its nominal frame; the gradiometer, which no turn but a whole
    # one repeats, left 90 degrees off, as every other sensor is left where it was
    ex = back.rotations[:, :, 0] @ sensors.rotations[mag][:, 0]
    assert np.degrees(np.arccos(np.clip(ex[mag], -1, 1))) == pytest.approx(3.0, abs=1e-9)
    others = np.arange(len(sensors)) != mag
    np.testing.assert_allclose(back.rotations[others], turned.rotations[others], atol=1e-15)
    # the same readings of the calibrator's field: the square's rule maps onto itself (rounding alone)
    sim = simulate_session(device=canonical_device("neuromag", "vectorview"), seed=0)
    calibrator = CalibratorModel.from_contract(sim.calibrator)
    centers, moments = sim.truth.coil_centers(calibrator), sim.truth.coil_moments(calibrator)
    np.testing.assert_allclose(coil_fields(back, centers, moments).value[mag], coil_fields(turned, centers, moments).value[mag], rtol=1e-12)


def test_a_circle_is_axisymmetric_at_every_accuracy():
    # MNE's "normal" rule of a CTF coil is a square of 4 points; the coil is still a circle
    sensors = SensorArray.from_device(canonical_device("ctf275", "ctf275"), accuracy="normal")
    assert sensors.axisymmetric.all()


def test_a_point_magnetometer_is_axisymmetric_and_a_tangential_one_is_not():
    device = simulate_session(4, seed=0).device  # no coil_type: point magnetometers
    assert SensorArray.from_device(device).axisymmetric.all()
    # no coil_type: judged by its own point, which reads the field along its local x
    tangential = replace(POINT_MAGNETOMETER, directions=np.array([[1.0, 0.0, 0.0]]))
    sensors = SensorArray.from_shapes(["a"], [[0.0, 0.0, 0.1]], [np.eye(3)], [1.0], [tangential])
    assert sensors.axisymmetric.tolist() == [False]
