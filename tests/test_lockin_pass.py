"""Test room for the lock-in's compiled pass (``megcal_core/_lockin_pass.c``): it must make the
same sums as the numpy pass it replaces, for every design width, channel count and chunk, and be
the pass in use where the CPU can run it."""

import contextlib
import re
from pathlib import Path

import numpy as np
import pytest

from megcal_core import lockin
from megcal_core.lockin import NonFiniteSample, lock_in

SFREQ = 1000.0
# 8 drives of a planned block: 70 columns with DC, drift and two lines, wider than the compiled pass takes
WIDE = [(f, 0.0) for f in (42.05, 43.1, 45.2, 51.5, 55.7, 70.4, 74.6, 80.9)]


@contextlib.contextmanager
def _pass(monkeypatch, compiled: bool):
    """The compiled pass, or (``compiled`` False) numpy's in its place, for the block's duration."""
    with monkeypatch.context() as m:
        if not compiled:
            m.setattr(lockin, "_compiled_pass", lambda: None)
        yield


def _sums(data, design, compiled: bool, monkeypatch):
    """The pass's range, normal equations' right-hand side and segment sums, by one of the two paths."""
    with _pass(monkeypatch, compiled):
        one = lockin._Pass(design, data.shape[0], data.dtype)
        for start in range(0, design.n_times, design.chunk):
            one.add(data[:, start : start + design.chunk], start)
    return one


def _needs_compiled():
    if lockin._compiled_pass() is None:
        pytest.skip("the compiled pass was not built or this CPU lacks AVX-512 (the next test says which)")


@pytest.fixture
def compiled_pass():
    _needs_compiled()


def _driven(seed: int, offset: float) -> np.ndarray:
    """40 channels x 10 s: a 10 pT drive at 12.5 Hz, offsets up to ``offset`` (T), 0.1 pT of noise (float64)."""
    rng = np.random.default_rng(seed)
    t = np.arange(10_000) / SFREQ
    amplitudes = 1e-11 * rng.normal(size=40)
    data = amplitudes[:, None] * np.sin(2 * np.pi * 12.5 * t + 0.4) + offset * rng.uniform(-1, 1, (40, 1))
    return data + 1e-13 * rng.standard_normal(data.shape)


def test_the_compiled_pass_is_in_use_where_the_cpu_has_avx512():
    flags = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    has_avx512 = bool(re.search(r"^flags\s*:.*\bavx512f\b", flags, re.M))
    built = any(Path(lockin.__file__).parent.glob("_lockin_pass*.so"))
    if has_avx512:
        # a build that failed quietly (the extension is optional) would halve the lock-in's speed
        assert built, "megcal_core/_lockin_pass.c was not built: run make install with a C compiler"
        assert lockin._compiled_pass() is not None
    else:
        assert lockin._compiled_pass() is None


def _lines(n):
    """``n`` line frequencies (Hz) clear of the drives: each adds two columns to the design."""
    return [20.0 + 7.3 * j for j in range(n)]


@pytest.mark.parametrize(
    ("n_channels", "drives", "n_lines", "n_times", "chunk"),
    [
        (306, [(12.5, 0.3)], 10, 10_000, lockin.CHUNK_SAMPLES),  # 30 columns, padded to 32: two vectors, 25 blocks of 12 rows, 6 single
        (5, [(12.5, 0.0)], 3, 3_001, 1_000),  # 16: one vector, single rows only
        (13, [(12.5, 0.0)], 19, 7_777, 3_000),  # 48: three vectors, a block of 8 rows and 5 single
        (7, [(12.5, 0.0)], 27, 5_000, lockin.CHUNK_SAMPLES),  # 64: four vectors, a block of 6 rows and 1 single
        # 70 columns (8 drives): BLAS's products beside megcal_segments_f32, 24 gathers of 16 segments and a tail of 15 a chunk
        (11, WIDE, 2, 4_000, 1_999),
    ],
)
def test_the_compiled_pass_makes_the_numpy_passs_sums(compiled_pass, monkeypatch, n_channels, drives, n_lines, n_times, chunk):
    rng = np.random.default_rng(n_channels)
    t = np.arange(n_times) / SFREQ
    data = 1e-9 * rng.uniform(-1, 1, (n_channels, 1)) + 1e-11 * np.sin(2 * np.pi * 12.5 * t) + 1e-13 * rng.standard_normal((n_channels, n_times))
    data = data.astype(np.float32)
    design = lockin._make_design(SFREQ, n_times, drives, _lines(n_lines), chunk)
    fast, slow = _sums(data, design, True, monkeypatch), _sums(data, design, False, monkeypatch)
    np.testing.assert_array_equal(fast.lo, slow.lo)
    np.testing.assert_array_equal(fast.hi, slow.hi)
    # both sum float32 products in float32, in blocks of a few hundred samples but in another
    # order: each is within ~1e-7 of the sums' scale, times a few for the number of blocks
    scale = np.abs(slow.XtY).max(axis=0)
    assert np.max(np.abs(fast.XtY - slow.XtY) / scale) < 2e-6
    scale = np.maximum(np.abs(slow.pairs).max(axis=(1, 2)), np.abs(slow.plain).max(axis=1))  # per channel
    assert np.max(np.abs(fast.pairs - slow.pairs) / scale[:, None, None]) < 1e-6
    assert np.max(np.abs(fast.plain - slow.plain) / scale[:, None]) < 1e-6


@pytest.mark.parametrize("drives", [[(12.5, 0.0)], WIDE])
def test_a_non_finite_sample_is_named_alike_by_both_passes(compiled_pass, monkeypatch, drives):
    rng = np.random.default_rng(3)
    data = (1e-12 * rng.standard_normal((21, 9_000))).astype(np.float32)
    data[17, 8_500] = np.inf
    data[19, 8_400] = np.nan  # earlier in time: the one named
    design = lockin._make_design(SFREQ, 9_000, drives, [50.0, 60.0], 4_000)  # 14 and 70 columns
    for compiled in (True, False):
        with pytest.raises(NonFiniteSample) as info:
            _sums(data, design, compiled, monkeypatch)
        assert (info.value.channel, info.value.sample) == (19, 8_400)


def test_lock_in_by_either_pass_is_as_close_to_float64(compiled_pass, monkeypatch):
    data = _driven(4, 2e-9)
    exact = lock_in(data, SFREQ, 12.5, 0.4, clock_offset=0.0)  # float64 samples: the numpy pass
    fast = lock_in(data.astype(np.float32), SFREQ, 12.5, 0.4, clock_offset=0.0)
    with _pass(monkeypatch, False):
        slow = lock_in(data.astype(np.float32), SFREQ, 12.5, 0.4, clock_offset=0.0)
    # float32 rounds the 2 nT offsets to ~1e-16 T a sample: 0.01 sd of the amplitudes, by either
    # pass (measured 0.012 and 0.011); the compiled pass summing 16 segments in float32 made it 0.57
    for result in (fast, slow):
        assert np.max(np.abs(result.amplitude - exact.amplitude) / exact.sigma) < 0.05
        np.testing.assert_allclose(result.sigma, exact.sigma, rtol=1e-2)
    np.testing.assert_array_equal(fast.peak_to_peak, slow.peak_to_peak)


@pytest.mark.parametrize("offset", [1e-7, 1e-6, 1e-5])
@pytest.mark.parametrize("compiled", [True, False])
def test_a_large_offset_costs_float32_samples_nothing_beyond_their_own_rounding(monkeypatch, offset, compiled):
    if compiled:  # numpy's pass is tested wherever the compiled one cannot run
        _needs_compiled()
    data = _driven(5, offset).astype(np.float32)
    exact = lock_in(data.astype(np.float64), SFREQ, 12.5, 0.4, clock_offset=0.0)  # the same samples, in double
    with _pass(monkeypatch, compiled):
        single = lock_in(data, SFREQ, 12.5, 0.4, clock_offset=0.0)
    # each channel's first samples are its reference, taken out before any float32 sum: measured
    # <= 0.003 sd and sigma exact; summed with the offset, the previous release was 1.5, 33 and
    # 211 sd off at 0.1, 1 and 10 uT, its sigma 1.02, 1.9 and 29 times too large
    assert np.max(np.abs(single.amplitude - exact.amplitude) / exact.sigma) < 0.05
    np.testing.assert_allclose(single.sigma, exact.sigma, rtol=1e-2)
