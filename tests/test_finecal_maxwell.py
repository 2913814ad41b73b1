"""megcal's fine-calibration file, as MNE reads it and as maxwell_filter uses it.

A Vectorview helmet with a perturbed truth (1 mm cube, 0.1 rad spread of the
normal's angles and of the gradiometers' twist, 5% gains, 3-term gradiometer
imbalances of 0.1-1% of a pickup loop's response) sees distant
interference (dipoles 2-5 m away), simulated with the true geometry and MNE's
accurate integration points. The data carry the nominal geometry in their
info, as a lab's files do. maxwell_filter should remove all of it: the
shielding factor (input norm over output norm) measures how well it does
with the nominal geometry, with megcal's fine-calibration file, and with a
file written from the truth (the best a fine-calibration file can do: it
cannot carry positions or gradiometer gains). The same comparison with
megcal-independent physics (MNE's coil definitions and field code) is in
``tests/test_imbalance.py``.
"""

import mne
import numpy as np
import pytest

from megcal_core.calibrate import calibrate_amplitudes
from megcal_core.fif import canonical_device, fine_calibration, write_fine_calibration
from megcal_core.forward import dipole_leadfield
from megcal_core.simulate import simulate_session

ORIGIN = (0.0, 0.0, 0.04)  # m, device frame: inside the helmet


@pytest.fixture(scope="module")
def setting(tmp_path_factory):
    device = canonical_device("neuromag", "vectorview")
    sim = simulate_session(device=device, seed=3, displacement=0.001, angle_spread=0.1, gain_spread=0.05, imbalance=(1e-3, 1e-2))
    M, S = sim.noisy_amplitudes(1)
    document = calibrate_amplitudes(device, sim.calibrator, M, S).document
    tmp = tmp_path_factory.mktemp("finecal")
    truth = _with_geometry(document, sim.truth.sensors)
    files = {
        "megcal": write_fine_calibration(tmp / "megcal.dat", document),
        "truth": write_fine_calibration(tmp / "truth.dat", truth),
    }
    info = mne.channels.read_meg_canonical_info("neuromag", verbose="error")  # nominal geometry
    assert info.ch_names == [c.name for c in device.channels]
    rng = np.random.default_rng(0)
    direction = rng.standard_normal((6, 3))
    centers = direction / np.linalg.norm(direction, axis=1, keepdims=True) * rng.uniform(2, 5, (6, 1))
    lead = dipole_leadfield(sim.truth.sensors, centers)  # true positions, frames, gains, imbalances
    data = np.einsum("snc,sct->nt", lead, rng.standard_normal((6, 3, 200)))
    raw = mne.io.RawArray(data, info, verbose="error")
    return sim, document, truth, files, raw, tmp


def _with_geometry(document, sensors):
    chs = [
        c.model_copy(update={"position": tuple(p), "ex": tuple(R[:, 0]), "ey": tuple(R[:, 1]), "normal": tuple(R[:, 2]), "gain": float(g)}
                     | ({"imbalance": [float(x) for x in b]} if c.imbalance is not None else {}))
        for c, p, R, g, b in zip(document.channels, sensors.positions, sensors.rotations, sensors.gains, sensors.imbalance)
    ]
    return document.model_copy(update={"channels": chs})


def _shielding(raw, calibration):
    out = mne.preprocessing.maxwell_filter(
        raw, origin=ORIGIN, coord_frame="meg", calibration=calibration, regularize=None, verbose="error"
    ).get_data()
    y = raw.get_data()
    return {k: np.linalg.norm(y[p]) / np.linalg.norm(out[p]) for k in ("mag", "grad") for p in [mne.pick_types(raw.info, meg=k)]}


def test_mne_reads_back_what_megcal_means(setting):
    _, document, _, files, raw, _ = setting
    cal = mne.preprocessing.read_fine_calibration(files["megcal"])
    assert len(cal["ch_names"]) == 306
    assert cal["ch_names"][0] == "MEG0113"  # MaxFilter's bare "113", renamed by MNE's reader
    gains = np.array([c.gain for c in document.channels])
    kinds = np.array(raw.get_channel_types())
    imb = np.array([c[0] for c in cal["imb_cals"]])
    # six decimals in the file: 5e-7 absolute
    np.testing.assert_allclose(imb[kinds == "mag"], 1 / gains[kinds == "mag"], atol=5.1e-7)
    grads = kinds == "grad"
    assert all(len(cal["imb_cals"][i]) == 3 for i in np.flatnonzero(grads))  # 16-field lines
    written = np.array([cal["imb_cals"][i] for i in np.flatnonzero(grads)])
    np.testing.assert_allclose(written, [document.channels[i].imbalance for i in np.flatnonzero(grads)], atol=5.1e-7)
    locs = np.array([[*c.position, *c.ex, *c.ey, *c.normal] for c in document.channels])
    np.testing.assert_allclose(cal["locs"], locs, atol=5.1e-7)
    # the dict route writes the same thing
    assert fine_calibration(document)["ch_names"] == cal["ch_names"]


def test_maxwell_filter_shields_far_better_with_megcal_fine_calibration(setting):
    _, _, _, files, raw, _ = setting
    nominal = _shielding(raw, None)
    megcal = _shielding(raw, files["megcal"])
    truth = _shielding(raw, files["truth"])
    # measured (seed 3): nominal mag 23, grad 1.0; megcal mag 515, grad 23; truth 731, 32
    assert megcal["mag"] > 10 * nominal["mag"], (nominal, megcal)
    assert megcal["grad"] > 10 * nominal["grad"], (nominal, megcal)
    # and megcal's file gets most of what any fine-calibration file could. With 1 mm of disorder the
    # truth shields so well that the imbalances' own errors (RMS 3.4e-4, at their Cramer-Rao bound,
    # against 3.7e-3 planted) set the gap: 0.70 and 0.72 measured. The 0.9 is for the
    # +-5 mm session of tests/test_imbalance.py (0.97 and 0.98 there)
    assert megcal["mag"] > 0.6 * truth["mag"] and megcal["grad"] > 0.6 * truth["grad"], (megcal, truth)


def test_the_coefficient_is_one_over_the_gain_in_maxwell_filter(setting):
    """Against MNE's filter, not our writer: writing the gain itself shields worse than 1/gain."""
    sim, _, truth, files, raw, tmp = setting
    wrong = write_fine_calibration(tmp / "gain.dat", truth)
    cal = mne.preprocessing.read_fine_calibration(wrong)
    mag = np.array(raw.get_channel_types()) == "mag"
    cal["imb_cals"] = [np.array([g]) if m else imb for imb, g, m in zip(cal["imb_cals"], sim.truth.sensors.gains, mag)]
    right = _shielding(raw, files["truth"])["mag"]
    inverted = _shielding(raw, cal)["mag"]
    assert right > 5 * inverted, (right, inverted)
