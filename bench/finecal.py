"""Benchmark: megcal's fine calibration head to head with MNE's ``compute_fine_calibration`` (issue 13).

Usage: ``.venv/bin/python bench/finecal.py [--seed 1] [--empty-room 60] [--sfreq 200]``

One truth, the Vectorview of the independent world (``tests/mne_world.py``:
MNE's coil definitions and field code), with positions within +-5 mm, frames
within 4 degrees, gains within +-3% and 3-term imbalances of 0.1-1%.

- megcal calibrates from the coil session's amplitudes (the world's, plus
  Gaussian noise of the lock-in's sd);
- MNE's :func:`mne.preprocessing.compute_fine_calibration` (1 and 3 terms)
  fits a simulated empty-room recording of the same truth: sensor noise
  (5 fT/sqrt(Hz), 3 fT/cm/sqrt(Hz)) plus far dipoles and homogeneous fields.

Shielding (input norm over output norm of ``maxwell_filter``) is measured on
another stretch of that interference without noise, carried by the nominal
info as a lab's files carry it: with each ``.dat`` alone, and with the
geometry applied to the data first (the pipeline client's ``apply_to_raw``)
and the ``.dat`` for corrected gains. The last section times the 306-channel
solve with and without the imbalance fit, in one run (CPU time).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import mne
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from megcal_core.calibrate import calibrate_amplitudes  # noqa: E402
from megcal_core.fif import write_fine_calibration  # noqa: E402
from mne_world import interference, make_world, truth_document  # noqa: E402
from service.pipeline_client import apply_to_raw  # noqa: E402

ORIGIN = (0.0, 0.0, 0.04)  # m, device frame: MNE's default head origin, inside the helmet
WHITE = {"mag": 5e-15, "grad": 3e-13}  # T/sqrt(Hz), T/m/sqrt(Hz)


def _session(world, seed):
    n = int(round(world.duration * world.session.sfreq))
    sigma = np.broadcast_to((world.noise * np.sqrt(2 / n))[:, None], world.amplitudes.shape).copy()
    return world.amplitudes + np.random.default_rng([seed, 5]).normal(0.0, sigma), sigma


def _raw(world, data, sfreq):
    info = world.info.copy()
    with info._unlock():  # an empty room: no head, so no device-to-head transform (MNE checks)
        info["sfreq"], info["dev_head_t"] = sfreq, None
    return mne.io.RawArray(data, info, verbose="error")


def _empty_room(world, seconds, sfreq, seed):
    n = int(round(seconds * sfreq))
    kinds = np.array(["grad" if k == "planar_gradiometer" else "mag" for k in world.truth.sensors.kinds])
    white = np.array([WHITE[k] for k in kinds]) * np.sqrt(sfreq / 2)
    noise = white[:, None] * np.random.default_rng([seed, 9]).standard_normal((len(kinds), n))
    return _raw(world, interference(world, n, seed=seed) + noise, sfreq)


def _shielding(raw, calibration, geometry=None):
    raw = raw.copy()
    if geometry is not None:
        apply_to_raw(raw, geometry)
    out = mne.preprocessing.maxwell_filter(
        raw, origin=ORIGIN, coord_frame="meg", calibration=calibration, regularize=None, verbose="error"
    ).get_data()
    y, kinds = raw.get_data(), np.array(raw.get_channel_types())
    return {k: np.linalg.norm(y[kinds == k]) / np.linalg.norm(out[kinds == k]) for k in ("mag", "grad")}


def _imbalance_error(estimate, truth):
    """Relative RMS error of gradiometer imbalances: |estimate - truth| / |truth| over every term."""
    return float(np.linalg.norm(estimate - truth) / np.linalg.norm(truth))


def bench_shielding(seed, seconds, sfreq, tmp):
    world = make_world("neuromag", seed=seed, imbalance=(1e-3, 1e-2))
    M, S = _session(world, seed)
    doc = calibrate_amplitudes(world.device, world.calibrator, M, S).document
    truth = truth_document(doc, world.truth.sensors)
    er = _empty_room(world, seconds, sfreq, seed)
    t = time.perf_counter()
    mne_cal = {n: mne.preprocessing.compute_fine_calibration(er, n_imbalance=n, origin=ORIGIN, verbose="error")[0] for n in (1, 3)}
    mne_seconds = time.perf_counter() - t
    test = _raw(world, interference(world, 2000, seed=seed + 100), sfreq)
    files = {
        "megcal": write_fine_calibration(tmp / "megcal.dat", doc),
        "truth": write_fine_calibration(tmp / "truth.dat", truth),
        "megcal_applied": write_fine_calibration(tmp / "megcal_applied.dat", doc, gains_applied=True),
        "truth_applied": write_fine_calibration(tmp / "truth_applied.dat", truth, gains_applied=True),
    }
    rows = [
        ("no calibration", _shielding(test, None)),
        ("MNE 1-term (empty room)", _shielding(test, mne_cal[1])),
        ("MNE 3-term (empty room)", _shielding(test, mne_cal[3])),
        ("megcal .dat", _shielding(test, files["megcal"])),
        ("truth .dat", _shielding(test, files["truth"])),
        ("megcal apply_to_raw + .dat", _shielding(test, files["megcal_applied"], json.loads(doc.model_dump_json()))),
        ("truth apply_to_raw + .dat", _shielding(test, files["truth_applied"], json.loads(truth.model_dump_json()))),
    ]
    print(f"Vectorview, seed {seed}: +-5 mm, 4 deg, +-3% gains, 3-term imbalances 0.1-1%; maxwell_filter origin {ORIGIN} m")
    print(f"  MNE compute_fine_calibration on {seconds:.0f} s of empty room at {sfreq:.0f} Hz: {mne_seconds:.0f} s for both")
    print(f"  {'shielding (input/output norm)':34s} {'mag':>9s} {'grad':>9s}   {'/ truth .dat':>13s}")
    base = dict(rows)["truth .dat"]
    for label, s in rows:
        ref = dict(rows)["truth apply_to_raw + .dat"] if "apply_to_raw" in label else base
        print(f"  {label:34s} {s['mag']:9.1f} {s['grad']:9.2f}   {s['mag'] / ref['mag']:6.2f} {s['grad'] / ref['grad']:6.2f}")
    best = {k: max(dict(rows)[f"MNE {n}-term (empty room)"][k] for n in (1, 3)) for k in ("mag", "grad")}
    ours = dict(rows)["megcal apply_to_raw + .dat"]
    print(f"  megcal apply_to_raw + .dat over MNE's best: mag {ours['mag'] / best['mag']:.1f}x, grad {ours['grad'] / best['grad']:.1f}x (goal >= 3x)")
    _print_imbalance_errors(world, doc, mne_cal)


def _print_imbalance_errors(world, doc, mne_cal):
    grads = world.truth.sensors.imbalanced
    planted = world.truth.sensors.imbalance[grads]
    ours = np.array([c.imbalance for c, g in zip(doc.channels, grads) if g])
    print("  gradiometer imbalance, relative RMS error against the planted terms:")
    print(f"    megcal 3-term {_imbalance_error(ours, planted):.3f}")
    names = [c.name.replace(" ", "") for c in world.device.channels]
    for n, cal in mne_cal.items():
        index = {name.replace(" ", ""): i for i, name in enumerate(cal["ch_names"])}
        est = np.array([cal["imb_cals"][index[name]] for name, g in zip(names, grads) if g])
        print(f"    MNE {n}-term    {_imbalance_error(est, planted[:, :n]):.3f} (of the {n} term{'s' if n > 1 else ''} it fits)")


def bench_cost(seed, repeat):
    """CPU time of the 306-channel solve with the 3-term imbalance fit and without, interleaved."""
    world = make_world("neuromag", seed=seed)  # balanced: both models explain the data
    M, S = _session(world, seed)
    times = {3: [], 0: []}
    for _ in range(repeat):
        for terms in times:
            t = time.process_time()
            calibrate_amplitudes(world.device, world.calibrator, M, S, imbalance_terms=terms)
            times[terms].append(time.process_time() - t)
    with_, without = min(times[3]), min(times[0])
    print(f"306-channel solve, CPU best of {repeat}: without imbalance {without:.2f} s, 3-term {with_:.2f} s "
          f"(+{(with_ / without - 1) * 100:.0f}%, limit +30%)")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--empty-room", type=float, default=60.0, help="seconds of empty room for MNE")
    parser.add_argument("--sfreq", type=float, default=200.0, help="Hz, of the empty room and the test stretch")
    parser.add_argument("--repeat", type=int, default=2)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="megcal-bench-finecal-") as tmp:
        bench_shielding(args.seed, args.empty_room, args.sfreq, Path(tmp))
    bench_cost(args.seed, args.repeat)


if __name__ == "__main__":
    main()
