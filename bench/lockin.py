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
the lock-in limits BLAS to one thread itself.

Then one block (issue 12): the same 306 channels, 10 s, every one of the 31
coils driven at once at its own frequency (42-84 Hz, clear of 50 and 60 Hz
and of each other by at least 0.35 Hz, as ``megcal plan-drive`` proposes),
with 60 Hz mains; ``lock_in_session`` of that one recording (its pass, the
clock offset, 31 phases estimated) beside the memory read of the same bytes
and beside its floor: the one GEMM of every sample with the design's 270 base
columns (31 drives x 8, DC and drift, 10 mains harmonics), which no exact
regression on these columns avoids. The goal there is 100 M samples/s. The figures say which
``OPENBLAS_NUM_THREADS`` and ``OPENBLAS_CORETYPE`` were in force (the
memory read is numpy's own loop, not BLAS).

    .venv/bin/python bench/lockin.py [--repeat 3]

``bench/solve.py`` prints the same sections, after its solver sections.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from megcal_core.fif import canonical_device
from megcal_core.io import open_recording
from megcal_core.contract import Block
from megcal_core.lockin import (
    CHUNK_SAMPLES, LINE_FREQUENCIES, _block_drives, _compiled_pass, _first_design, _padded_base, lock_in_session,
)
from megcal_core.simulate import Faults, simulate_session


def _best(fn, repeat: int) -> float:
    """The best of ``repeat`` runs in CPU seconds of this thread: on a shared machine the wall
    clock counts the other tenants (the lock-in runs BLAS on this one thread)."""
    times = []
    for _ in range(repeat):
        started = time.thread_time()
        fn()
        times.append(time.thread_time() - started)
    return min(times)


# 31 frequencies (Hz) of one 10 s block at 1 kHz, clear of the 50 and 60 Hz families and resolved
BLOCK_FREQUENCIES = (
    42.05, 42.4, 43.1, 43.45, 45.2, 45.55, 46.25, 46.6, 51.5, 51.85, 52.55, 52.9, 54.65, 55.0, 55.7, 56.05,
    70.4, 70.75, 71.45, 71.8, 73.55, 73.9, 74.6, 74.95, 79.85, 80.2, 80.9, 81.25, 83.0, 83.35, 84.05,
)


def _block_recording(n_channels: int, sfreq: float, duration: float = 10.0) -> np.ndarray:
    """306 channels x 10 s, float32: every drive at a random amplitude and phase, 60 Hz mains, white noise."""
    rng = np.random.default_rng(0)
    t = np.arange(int(duration * sfreq)) / sfreq
    drives = np.sin(2 * np.pi * np.outer(BLOCK_FREQUENCIES, t) + rng.uniform(0, 2 * np.pi, (len(BLOCK_FREQUENCIES), 1)))
    x = rng.normal(size=(n_channels, len(BLOCK_FREQUENCIES))) * 1e-11 @ drives
    x += 1e-11 * np.sin(2 * np.pi * 60.0 * t + rng.uniform(0, 2 * np.pi, (n_channels, 1)))
    return (x + 1e-13 * rng.standard_normal(x.shape)).astype(np.float32)


def run(repeat: int = 3, coils: int = 31) -> None:
    """Print both sections; ``bench/solve.py`` runs this too."""
    faults = Faults(mains=1e-11, mains_frequency=60.0, mains_harmonics=(1.0, 0.3, 0.1), noise_corner=3.0, clock_offset=5e-5)
    sim = simulate_session(device=canonical_device("neuromag", "vectorview"), n_coils=coils, seed=0, faults=faults)
    with tempfile.TemporaryDirectory() as tmp:
        paths = []
        for k in range(coils):
            paths.append(Path(tmp) / f"coil_{k}.npy")
            np.save(paths[-1], sim.recording(k, np.float32), allow_pickle=False)
        maps = [open_recording(p) for p in paths]
        n_samples = sum(m.size for m in maps)
        read = _best(lambda: [float(np.sum(m)) for m in maps], repeat)
        n_ch = maps[0].shape[0]
        lock = _best(lambda: lock_in_session(sim.session, maps, n_channels=n_ch), repeat)
        summary = lock_in_session(sim.session, maps, n_channels=n_ch).summary
    print(f"{coils} recordings, {n_samples / 1e6:.1f} M float32 samples ({n_samples * 4 / 1e6:.0f} MB), best of {repeat}, CPU time")
    print(f"BLAS threads: OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}, "
          f"OPENBLAS_CORETYPE={os.environ.get('OPENBLAS_CORETYPE', 'unset')}")
    print("pass: " + ("compiled (megcal_core/_lockin_pass.c, AVX-512)" if _compiled_pass() else
                      "numpy (the compiled pass is not built, or this CPU lacks AVX-512)"))
    print(f"{'memory read (np.sum over the maps)':<40} {read:7.3f} s  {n_samples / read / 1e6:8.0f} M samples/s")
    print(f"{'lock-in (lock_in_session)':<40} {lock:7.3f} s  {n_samples / lock / 1e6:8.0f} M samples/s")
    print(f"lock-in / memory read: {read / lock:.2f} of the read rate")
    print(f"line frequency {summary.line_frequency} Hz ({summary.line_frequency_source}); "
          f"clock offset {summary.drive_clock_offset:.3e} +- {summary.drive_clock_offset_sd:.1e} (true 5e-5)")
    block(sim.session, n_ch, repeat)


def block(session, n_channels: int, repeat: int) -> None:
    """One 10 s block of 31 drive frequencies, from a memory map, beside the read of the same bytes."""
    coils = list(range(len(BLOCK_FREQUENCIES)))
    blocks = [Block(coils=coils, frequencies=list(BLOCK_FREQUENCIES))]  # phases estimated
    session = session.model_copy(update={"drive_frequency": None, "drive_phase": None, "blocks": blocks})
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "block_0.npy"
        np.save(path, _block_recording(n_channels, session.sfreq), allow_pickle=False)
        data = open_recording(path)
        lock_in_session(session, [data], n_channels=n_channels)  # the design's own sums are computed once per design: not timed
        read = _best(lambda: float(np.sum(data)), repeat)
        # the floor of this regression: the one GEMM of every sample with the design's base columns
        design = _first_design(data.shape, session.sfreq, _block_drives(blocks[0]), LINE_FREQUENCIES, CHUNK_SAMPLES)
        base, n = _padded_base(design, np.float32), data.shape[1]
        with threadpool_limits(1):
            gemm = _best(lambda: [data[:, s : s + design.chunk] @ base[: min(design.chunk, n - s)] for s in range(0, n, design.chunk)], repeat)
        lock = _best(lambda: lock_in_session(session, [data], n_channels=n_channels), repeat)
    print(f"one block of {len(BLOCK_FREQUENCIES)} drive frequencies, {data.size / 1e6:.1f} M float32 samples, best of {repeat}, CPU time")
    sums = "megcal_segments_f32's" if _compiled_pass() else "numpy's"
    print(f"pass: BLAS's GEMM against {design.n_columns} columns (padded to {base.shape[1]}), {sums} range and segment sums")
    print(f"{'memory read (np.sum over the map)':<40} {read:7.3f} s  {data.size / read / 1e6:8.0f} M samples/s")
    print(f"{'its GEMM alone (sgemm, one thread)':<40} {gemm:7.3f} s  {data.size / gemm / 1e6:8.0f} M samples/s")
    print(f"{'lock-in (one block)':<40} {lock:7.3f} s  {data.size / lock / 1e6:8.0f} M samples/s")
    print(f"lock-in / memory read: {read / lock:.2f} of the read rate; the GEMM is {gemm / lock:.2f} of the lock-in")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--coils", type=int, default=31)
    args = parser.parse_args()
    run(args.repeat, args.coils)


if __name__ == "__main__":
    main()
