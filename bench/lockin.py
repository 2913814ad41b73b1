"""Bench room: the lock-in stage against the memory-read rate of the same bytes (issue 11).

A 306-channel Vectorview session of 31 coils x 10 s at 1 kHz, float32 (95 M
samples, 379 MB), written as ``coil_<k>.npy`` and opened as memory maps, the
way ``calibrate`` reads a session directory. Two figures over the same page
cache, in the same run:

- memory read: ``np.sum`` over every memory map, the floor any lock-in pays;
- lock-in: ``lock_in_session`` over the same maps, every line family, the
  segment spectrum, the narrowband search and the joint clock-offset fit.

The recordings carry 60 Hz mains with harmonics, 1/f noise and a drive clock
offset, so that nothing is skipped. The goal is 300 M samples/s on one core;
the lock-in limits BLAS to one thread itself. The figures say which
``OPENBLAS_NUM_THREADS`` and ``OPENBLAS_CORETYPE`` were in force (the
memory read is numpy's own loop, not BLAS).

    .venv/bin/python bench/lockin.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from megcal_core.fif import canonical_device
from megcal_core.io import open_recording
from megcal_core.lockin import lock_in_session
from megcal_core.simulate import Faults, simulate_session


def _best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        started = time.perf_counter()
        fn()
        times.append(time.perf_counter() - started)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--coils", type=int, default=31)
    args = parser.parse_args()
    faults = Faults(mains=1e-11, mains_frequency=60.0, mains_harmonics=(1.0, 0.3, 0.1), noise_corner=3.0, clock_offset=5e-5)
    sim = simulate_session(device=canonical_device("neuromag", "vectorview"), n_coils=args.coils, seed=0, faults=faults)
    with tempfile.TemporaryDirectory() as tmp:
        paths = []
        for k in range(args.coils):
            paths.append(Path(tmp) / f"coil_{k}.npy")
            np.save(paths[-1], sim.recording(k, np.float32), allow_pickle=False)
        maps = [open_recording(p) for p in paths]
        n_samples = sum(m.size for m in maps)
        read = _best(lambda: [float(np.sum(m)) for m in maps], args.repeat)
        n_ch = maps[0].shape[0]
        lock = _best(lambda: lock_in_session(sim.session, maps, n_channels=n_ch), args.repeat)
        summary = lock_in_session(sim.session, maps, n_channels=n_ch).summary
    print(f"{args.coils} recordings, {n_samples / 1e6:.1f} M float32 samples ({n_samples * 4 / 1e6:.0f} MB), best of {args.repeat}")
    print(f"BLAS threads: OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}, "
          f"OPENBLAS_CORETYPE={os.environ.get('OPENBLAS_CORETYPE', 'unset')}")
    print(f"{'memory read (np.sum over the maps)':<40} {read:7.3f} s  {n_samples / read / 1e6:8.0f} M samples/s")
    print(f"{'lock-in (lock_in_session)':<40} {lock:7.3f} s  {n_samples / lock / 1e6:8.0f} M samples/s")
    print(f"lock-in / memory read: {read / lock:.2f} of the read rate")
    print(f"line frequency {summary.line_frequency} Hz ({summary.line_frequency_source}); "
          f"clock offset {summary.drive_clock_offset:.3e} +- {summary.drive_clock_offset_sd:.1e} (true 5e-5)")


if __name__ == "__main__":
    main()
