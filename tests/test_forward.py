"""Forward model: the analytic derivatives against central differences."""

import numpy as np
import pytest

from megcal_core.forward import coil_fields, dipole_field, dipole_leadfield
from megcal_core.frames import frame_from_normal, rotvec_to_matrix
from megcal_core.sensors import POINT_MAGNETOMETER, SensorArray, SensorShape

# A two-point sensor with weights of both signs stands in for the gradiometers
# to come: it exercises the rotation derivative's lever-arm term, which a
# point magnetometer leaves at zero.
TWO_POINT = SensorShape(
    "two-point",
    "planar_gradiometer",
    np.array([[0.0, 0.0, 0.0], [0.01, 0.005, 0.002]]),
    np.array([[0.0, 0.0, 1.0], [0.3, 0.0, 0.95]]) / np.linalg.norm([[0, 0, 1.0], [0.3, 0, 0.95]], axis=1)[:, None],
    np.array([1.0, -0.7]),
    True,
)


@pytest.fixture(params=[POINT_MAGNETOMETER, TWO_POINT], ids=lambda s: s.name)
def setup(request, rng):
    pos = rng.normal(size=(5, 3))
    pos = 0.11 * pos / np.linalg.norm(pos, axis=1, keepdims=True)
    sensors = SensorArray.from_shapes(
        tuple("abcde"), pos, frame_from_normal(pos / 0.11), rng.uniform(0.9, 1.1, 5), [request.param] * 5
    )
    return sensors, rng.normal(size=(4, 3)) * 0.03, rng.normal(size=(4, 3)) * 1e-7


def _central(f, h):
    return (f(h) - f(-h)) / (2 * h)


def test_derivatives_match_central_differences(setup):
    sensors, c, q = setup
    exact = coil_fields(sensors, c, q, jacobian=True)
    # central differences have O(h^2) truncation and O(eps/h) rounding error; with
    # h = 1e-6 m (or rad) on a 0.05 m lever both are below 1e-7 relative
    tol = 1e-7
    for a in range(3):
        e = np.eye(3)[a]
        d_pos = _central(lambda h: coil_fields(sensors.replace(positions=sensors.positions + h * e), c, q).value, 1e-6)
        d_rot = _central(
            lambda h: coil_fields(sensors.replace(rotations=sensors.rotations @ rotvec_to_matrix(h * e)), c, q).value,
            1e-6,
        )
        d_mom = _central(lambda h: coil_fields(sensors, c, q + h * e).value, 1e-13)
        d_ctr = _central(lambda h: coil_fields(sensors, c + h * e, q).value, 1e-6)
        scale = np.abs(exact.d_position).max()
        np.testing.assert_allclose(d_pos, exact.d_position[..., a], atol=tol * scale)
        np.testing.assert_allclose(d_ctr, -exact.d_position[..., a], atol=tol * scale)
        np.testing.assert_allclose(d_rot, exact.d_rotation[..., a], atol=tol * np.abs(exact.d_rotation).max() + 1e-30)
        np.testing.assert_allclose(d_mom, exact.d_moment[..., a], atol=tol * np.abs(exact.d_moment).max())


def test_point_magnetometer_does_not_see_rotation_about_its_normal(rng):
    pos = 0.11 * np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
    sensors = SensorArray.from_shapes(("a", "b"), pos, frame_from_normal(pos / 0.11), np.ones(2), [POINT_MAGNETOMETER] * 2)
    d_rot = coil_fields(sensors, rng.normal(size=(4, 3)) * 0.03, rng.normal(size=(4, 3)) * 1e-7, jacobian=True).d_rotation
    # exactly zero up to rounding: the normal is the rotation axis
    assert np.abs(d_rot[..., 2]).max() <= 1e-12 * np.abs(d_rot).max()


def test_leadfield_and_field_vectors_agree_with_readings(setup):
    sensors, c, q = setup
    value = coil_fields(sensors, c, q).value
    lead = dipole_leadfield(sensors, c)  # (K, N, 3)
    np.testing.assert_allclose(np.einsum("knc,kc->nk", lead, q), value, rtol=1e-12)
    if not sensors.twist.any():
        B = dipole_field(sensors.positions, c, q)  # (N, K, 3)
        np.testing.assert_allclose(
            sensors.gains[:, None] * np.einsum("nkc,nc->nk", B, sensors.normals), value, rtol=1e-12
        )


def test_dipole_field_on_axis_is_textbook():
    # on the axis of a dipole, |B| = mu0/(4 pi) * 2 m / r^3
    B = dipole_field(np.array([0.0, 0.0, 0.1]), np.zeros((1, 3)), np.array([[0.0, 0.0, 1e-7]]))
    np.testing.assert_allclose(B[0], [0.0, 0.0, 1e-7 * 2 * 1e-7 / 0.1**3], rtol=1e-14)
