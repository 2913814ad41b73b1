"""Benchmark of the engine: accuracy against the Cramer-Rao bound and wall time, lm beside simplex.

Usage: ``.venv/bin/python bench/solve.py [--sensors 160 306] [--noise 1 10 100] [--repeat 3]``

For each helmet size and noise level (multiples of 5 fT/sqrt(Hz) at 1 kHz over
10 s per coil) both methods run on the same lock-in amplitudes, alternately,
so that the machine's load falls on both alike. Times are the best of
``--repeat`` runs of :func:`megcal_core.calibrate.calibrate_amplitudes`
(initialisation, solve and gates). Errors are after the paper's
roto-translation. A section runs the hostile session of issue 4 from
raw recordings through :func:`megcal_core.calibrate.calibrate`; the last one
a 306-channel Vectorview with the calibrator at the head position (issue 11's
disorder), the scenario of ``tests/test_head_position_vectorview.py``. The
``blocks`` section (issue 12) records one helmet coil by coil (31 x 10 s), in
four blocks and in one block of 10 s (``megcal plan-drive``'s designs) and
prints session time and accuracy side by side, each against the Cramer-Rao
bound of its own design. The last, ``bench/lockin.py``'s, times the lock-in
stage beside the memory-read rate of the same data (issues 11 and 12).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from lockin import run as bench_lockin  # bench/lockin.py: the lock-in beside the memory read of its data
from megcal_core.calibrate import calibrate, calibrate_amplitudes
from megcal_core.metrics import cramer_rao, sensor_errors
from megcal_core.model import CalibratorModel
from megcal_core.plan import design_sigma, plan_drive
from megcal_core.simulate import Faults, simulate_session

REALISTIC = 1.1e-13


def _timed(fn, repeat):
    best, out = np.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def _row(label, seconds, result, sim, crb_rms, mask=None):
    err = sensor_errors(result.fitted, sim.truth).summary(mask)["position"]
    return (
        f"  {label:8s} {seconds * 1e3:9.1f} ms   median {err['median'] * 1e6:8.2f} um   p95 {err['p95'] * 1e6:8.2f} um"
        f"   max {err['max'] * 1e6:8.2f} um   RMS/CRB {err['rms'] / crb_rms:5.2f}"
    )


def bench_clean(n_sensors, factors, repeat, seed=0):
    for factor in factors:
        sim = simulate_session(n_sensors, noise=REALISTIC * factor, seed=seed)
        M, S = sim.noisy_amplitudes(seed + 1)
        cal = CalibratorModel.from_contract(sim.calibrator)
        crb = cramer_rao(sim.truth, cal, S).rms_position()
        run = lambda method: calibrate_amplitudes(sim.device, sim.calibrator, M, S, method=method)  # noqa: E731
        t_lm, t_sx = np.inf, np.inf
        for _ in range(repeat):  # interleaved, so both see the same load
            t, lm = _timed(lambda: run("lm"), 1)
            t_lm = min(t_lm, t)
            t, sx = _timed(lambda: run("simplex"), 1)
            t_sx = min(t_sx, t)
        print(f"{n_sensors} sensors x 31 coils, noise {factor}x realistic (CRB RMS {crb * 1e6:.2f} um)")
        print(_row("lm", t_lm, lm, sim, crb))
        print(_row("simplex", t_sx, sx, sim, crb))
        print(f"  simplex / lm wall time: {t_sx / t_lm:.0f}x")


def bench_hostile(n_sensors=306, seed=3):
    faults = Faults(offset=2e-9, drift=5e-11, mains=5e-12, dead_coils=(7,), flat_channels=(10,), noisy_channels={20: 100.0})
    sim = simulate_session(n_sensors, noise=REALISTIC, seed=seed, duration=10.03, drive_phase=0.9, phase_known=False, faults=faults)
    recordings = [sim.recording(k, np.float32) for k in range(len(sim.calibrator.coils))]
    t = time.perf_counter()
    result = calibrate(sim.device, sim.calibrator, sim.session, recordings)
    seconds = time.perf_counter() - t
    good = result.channel_mask
    sigma = sim.amplitude_sigma()
    crb = cramer_rao(sim.truth, CalibratorModel.from_contract(sim.calibrator), sigma, sensor_mask=good, coil_mask=result.coil_mask)
    doc = result.document
    samples = sum(r.size for r in recordings)
    print(f"hostile session: {n_sensors} sensors, unknown phase 0.9 rad, 2 nT offsets, 50 pT drift, 5 pT mains, 10.03 s of 12.5 Hz")
    print(f"  planted: dead coil 7, flat channel 10, channel 20 at 100x noise")
    print(f"  flagged coils: {[c.index for c in doc.coils if c.flags]}   flagged channels: {[i for i, c in enumerate(doc.channels) if c.flags]}")
    print(_row("lm", seconds, result, sim, crb.rms_position(good), good))
    print(f"  whole calibrate() incl. lock-in of {samples / 1e6:.0f} M samples: {seconds:.1f} s ({samples / seconds / 1e6:.0f} M samples/s)")
    print(f"  fit: {doc.fit.status} after {doc.fit.iterations} iterations ({doc.fit.message})")
    print(f"  gates passed: {doc.passed}")


def bench_head_position(repeat, seed=0):
    # the scenario lives beside its test, so that bench and test fit the same session
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_head_position_vectorview import head_position_vectorview

    device, calibrator, truth, M, S = head_position_vectorview(seed)
    # balanced gradiometers, as tests/test_head_position_vectorview.py fits them; bench/finecal.py has the imbalance fit
    seconds, result = _timed(lambda: calibrate_amplitudes(device, calibrator, M, S, imbalance_terms=0), repeat)
    crb = cramer_rao(truth, CalibratorModel.from_contract(calibrator), S)
    err = sensor_errors(result.fitted, truth)
    doc = result.document
    kinds = np.array(truth.sensors.kinds)
    print("306-channel Vectorview, calibrator at the head origin (0, 0, 40) mm: +-5 mm, frames <= 4 deg, gains +-3 %")
    print(f"  lm {seconds * 1e3:9.1f} ms (best of {repeat}); final fit {doc.fit.status} after {doc.fit.iterations} iterations")
    for kind in ("magnetometer", "planar_gradiometer"):
        mine = kinds == kind
        rms = float(np.sqrt(np.mean(err.position[mine] ** 2)))
        print(f"  {kind:18s} position RMS {rms * 1e6:7.2f} um   RMS/CRB {rms / crb.rms_position(mine):5.2f}")
    print(f"  gates passed: {doc.passed}   flagged channels: {[i for i, c in enumerate(doc.channels) if c.flags]}")


def bench_blocks(n_sensors=306, seed=0, duration=10.0):
    print(f"session designs: {n_sensors} sensors x 31 coils, {duration:g} s per recording, phases estimated, float32")
    designs = [("coil by coil", None), ("4 blocks", plan_drive(31, 1000.0, duration, n_blocks=4)), ("1 block", plan_drive(31, 1000.0, duration))]
    for label, blocks in designs:
        sim = simulate_session(n_sensors, seed=seed, duration=duration, blocks=blocks, phase_known=False)
        recordings = [sim.recording(k, np.float32) for k in range(len(sim.design))]
        t = time.perf_counter()
        result = calibrate(sim.device, sim.calibrator, sim.session, recordings)
        seconds = time.perf_counter() - t
        good = result.channel_mask
        sigma = design_sigma(sim.design, sim.session.sfreq, sim.noise)
        crb = cramer_rao(sim.truth, CalibratorModel.from_contract(sim.calibrator), sigma, sensor_mask=good, coil_mask=result.coil_mask)
        rms = float(np.sqrt(np.mean(sensor_errors(result.fitted, sim.truth).position[good] ** 2)))
        session = sum(b.duration for b in sim.design)
        samples = sum(r.size for r in recordings)
        print(f"  {label:12s} session {session:6.0f} s   position RMS {rms * 1e6:6.2f} um   RMS/CRB {rms / crb.rms_position(good):5.2f}"
              f"   calibrate() {seconds:5.1f} s ({samples / seconds / 1e6:4.0f} M samples/s)   gates passed: {result.document.passed}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sensors", type=int, nargs="+", default=[160, 306])
    parser.add_argument("--noise", type=float, nargs="+", default=[1, 10, 100], help="multiples of realistic noise")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--no-hostile", action="store_true")
    parser.add_argument("--blocks-only", action="store_true", help="only the session designs section")
    args = parser.parse_args(argv)
    if args.blocks_only:
        bench_blocks()
        return
    for n in args.sensors:
        bench_clean(n, args.noise, args.repeat)
    if not args.no_hostile:
        bench_hostile()
    bench_head_position(args.repeat)
    bench_blocks()
    bench_lockin(args.repeat)


if __name__ == "__main__":
    main()
