"""The joint solver on a 306-channel Vectorview with the calibrator where a head sits: few iterations, CRB accuracy.

Room of the house: the solver's convergence tests. The device is MNE's own
Vectorview (coil 3024 magnetometers, 3012 planar gradiometers, MNE's accurate
integration points through ``megcal_core.sensors``); the amplitudes come from
megcal's forward model, as in ``test_observability_and_pose.py``: this file
tests how the solver gets to the minimum, not the physics of the model.

Disorder (issue 11): positions within +-5 mm, every frame turned by up to 4
degrees about a random axis (twist included), gains within +-3 %, 5 fT/sqrt(Hz)
white noise, the calibrator centred on MNE's default head origin.
"""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import megcal_core.solvers.lm as lm
from megcal_core.calibrate import calibrate_amplitudes
from megcal_core.fif import canonical_device
from megcal_core.metrics import cramer_rao, sensor_errors
from megcal_core.model import CalibratorModel, Pose, predict
from megcal_core.simulate import simulate_session

HEAD = np.array([0.0, 0.0, 0.04])  # MNE's default head origin in device coordinates (m)
MAX_ANGLE = np.deg2rad(4.0)


def head_position_vectorview(seed):
    """Simulated session: (device, calibrator, truth, amplitudes, sigma)."""
    sim = simulate_session(
        device=canonical_device("neuromag", "vectorview"), seed=seed,
        displacement=0.01, angle_spread=0.0, gain_spread=0.03, pose_angle=0.0,
    )
    rng = np.random.default_rng([seed, 11])
    sensors = sim.truth.sensors
    axis = rng.normal(size=(len(sensors), 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = MAX_ANGLE * rng.uniform(0.0, 1.0, len(sensors)) ** (1 / 3)  # uniform in the ball of rotations
    rotations = sensors.rotations @ Rotation.from_rotvec(axis * angle[:, None]).as_matrix()
    truth = replace(sim.truth, sensors=sensors.replace(rotations=rotations), pose=Pose(np.eye(3), HEAD))
    _, sigma = sim.noisy_amplitudes(1)
    cal = CalibratorModel.from_contract(sim.calibrator)
    amplitudes = predict(truth, cal).value + np.random.default_rng([seed, 1]).normal(0.0, sigma)
    return sim.device, sim.calibrator, truth, amplitudes, sigma


@pytest.mark.slow
def test_head_position_vectorview_converges_in_few_iterations_at_the_cramer_rao_bound(monkeypatch):
    device, calibrator, truth, M, S = head_position_vectorview(seed=0)
    solves = []

    def counted(*args, **kwargs):
        result = solve_lm(*args, **kwargs)
        solves.append((kwargs.get("fit_intensities", True), result.nit, result.nfev, result.status))
        return result

    solve_lm = lm.solve_lm
    monkeypatch.setattr(lm, "solve_lm", counted)
    # balanced gradiometers (megcal's forward, no imbalance planted): the solver's path to the minimum of the
    # issue-11 model; fitting 3 imbalance terms as well doubles the gradiometers' position CRB here (68 -> 131 um)
    result = calibrate_amplitudes(device, calibrator, M, S, imbalance_terms=0)
    doc = result.document
    assert doc.passed, [g.message for g in doc.gates if not g.passed]
    assert not [i for i, c in enumerate(doc.channels) if c.flags]
    joint = [(nit, nfev, status) for shared, nit, nfev, status in solves if shared]
    # before the per-sensor refine the first joint fit hit its 100-step limit; from a refined
    # start each joint fit converges in under 20 steps (17 and 8 measured), 25 leaves margin
    assert joint and all(status.success and nit <= 25 for nit, _, status in joint), solves
    # a joint evaluation models every channel; the per-sensor passes only those still moving.
    # 28 joint evaluations measured (100+ before)
    assert sum(nfev for _, nfev, _ in joint) <= 40, solves
    crb = cramer_rao(truth, CalibratorModel.from_contract(calibrator), S)
    err = sensor_errors(result.fitted, truth)
    kinds = np.array(truth.sensors.kinds)
    for kind in ("magnetometer", "planar_gradiometer"):
        mine = kinds == kind
        # 102 or 204 sensors: the RMS of one draw scatters by ~10 %; the 1.2x bound
        assert np.sqrt(np.mean(err.position[mine] ** 2)) <= 1.2 * crb.rms_position(mine), kind
    # honest sd: position_sd is the RMS length of the error, so error/sd has RMS ~1; the band
    sd = np.array([c.position_sd for c in doc.channels])
    assert 0.7 <= np.sqrt(np.mean((err.position / sd) ** 2)) <= 1.4
