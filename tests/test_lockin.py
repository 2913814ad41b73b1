"""Lock-in: exactness on synthetic sinusoids, phase estimation, nuisance terms, streaming."""

import numpy as np
import pytest

from megcal_core.lockin import lock_in

SFREQ, DRIVE = 1000.0, 12.5


def _signal(amplitudes, n, phase=0.9, offset=2e-9, drift=5e-11, mains=5e-12, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / SFREQ
    x = amplitudes[:, None] * np.sin(2 * np.pi * DRIVE * t + phase)
    x += offset * rng.uniform(-1, 1, (len(amplitudes), 1))
    x += drift * rng.uniform(-1, 1, (len(amplitudes), 1)) * t / t[-1]
    x += mains * np.sin(2 * np.pi * 50 * t + rng.uniform(0, 6, (len(amplitudes), 1)))
    return x + noise * rng.standard_normal(x.shape)


@pytest.fixture
def amplitudes(rng):
    return rng.normal(size=40) * 1e-11


@pytest.mark.parametrize("known_phase", [True, False])
def test_noiseless_amplitudes_are_exact_despite_offset_drift_mains_and_partial_cycles(amplitudes, known_phase):
    n = 10030  # 10.03 s: not a whole number of 12.5 Hz cycles
    x = _signal(amplitudes, n)
    r = lock_in(x, SFREQ, DRIVE, 0.9 if known_phase else None)
    sign = np.sign(r.amplitude @ amplitudes)  # an estimated phase is known up to pi
    # offsets of 2 nT against signals of 10 pT: 1e-8 relative is what float64 leaves after
    # the regression removes a constant 200x larger than the signal
    np.testing.assert_allclose(sign * r.amplitude, amplitudes, rtol=1e-8, atol=1e-20)
    assert np.isclose(np.mod(r.phase - 0.9 + np.pi / 2, np.pi), np.pi / 2, atol=1e-8)
    assert r.phase_estimated is not known_phase


def test_noise_and_amplitude_sigma_are_honest(amplitudes):
    noise, n = 1.1e-13, 10030
    errs, variances = [], []
    for seed in range(20):
        x = _signal(amplitudes, n, noise=noise, seed=seed)
        r = lock_in(x, SFREQ, DRIVE, 0.9)
        errs.append((r.amplitude - amplitudes) / r.sigma)
        variances.append(r.noise**2)
        # the residual steps of 40 channels x 10^4 samples give the per-sample noise to ~0.5%
        np.testing.assert_allclose(np.median(r.robust_noise), noise, rtol=0.05)
    # the noise at the drive comes from 36 bins of the +-2 Hz band, 72 degrees of freedom per
    # channel: over 800 channel-records the mean variance is known to sqrt(2 / 57600) = 0.6%
    np.testing.assert_allclose(np.mean(variances), noise**2, rtol=0.02)
    # 800 standardised errors: their sd is 1 within about 5% (3 sigma of a chi2 with 800 dof)
    assert 0.92 < np.std(errs) < 1.08


def test_float32_and_chunking_do_not_change_the_result(amplitudes):
    x = _signal(amplitudes, 5000, noise=1e-13)
    # at a fixed clock offset the statistics are sums over chunks: only rounding differs
    ref = lock_in(x, SFREQ, DRIVE, 0.9, chunk_samples=100_000, clock_offset=0.0)
    small_chunks = lock_in(x, SFREQ, DRIVE, 0.9, chunk_samples=777, clock_offset=0.0)
    np.testing.assert_allclose(small_chunks.amplitude, ref.amplitude, rtol=1e-10)
    np.testing.assert_allclose(small_chunks.max_step, ref.max_step, rtol=1e-10)
    single = lock_in(x.astype(np.float32), SFREQ, DRIVE, 0.9, clock_offset=0.0)
    # float32 rounds 2 nT offsets to ~1e-16 T per sample, far below the 1e-13 T noise
    assert np.max(np.abs(single.amplitude - ref.amplitude) / ref.sigma) < 0.05


def test_flat_and_jumping_channels_show_in_the_diagnostics(amplitudes):
    x = _signal(amplitudes, 5000, noise=1e-13)
    x[3] = 0.0
    x[5, 2500:] += 1e-10
    r = lock_in(x, SFREQ, DRIVE, 0.9)
    assert r.peak_to_peak[3] == 0
    assert r.max_step[5] / r.robust_noise[5] > 100
    others = np.delete(np.arange(40), [3, 5])
    assert np.all(r.max_step[others] / r.robust_noise[others] < 12)


def test_bad_input_is_refused_with_a_plain_message(amplitudes):
    x = _signal(amplitudes, 1000)
    with pytest.raises(ValueError, match="Nyquist|must lie in"):
        lock_in(x, SFREQ, 600.0)
    x[2, 10] = np.nan
    with pytest.raises(ValueError, match="non-finite samples in channel"):
        lock_in(x, SFREQ, DRIVE, 0.0)
