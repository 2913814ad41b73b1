"""Test room for the lock-in: exactness, phase, nuisance terms, streaming, and what real labs record
(line frequency, narrowband lines, 1/f noise, drive clock offset)."""

import re

import numpy as np
import pytest

from megcal_core.errors import SessionError
from megcal_core.lockin import CHUNK_SAMPLES, lock_in, lock_in_session
from megcal_core.contract import Block
from megcal_core.plan import plan_drive
from megcal_core.simulate import Faults, simulate_session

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


def test_a_given_phase_fixes_the_sign_and_the_recording_gives_the_phase(amplitudes):
    # the session says 0.5 rad; the recording, started 5 ms after its drive, carries 0.5 + 2 pi
    # 12.5 Hz 5 ms = 0.89: taken as true, the given phase read every amplitude cos(0.39) = 0.92 of itself
    x = _signal(amplitudes, 10030, phase=0.5 + 2 * np.pi * DRIVE * 5e-3)
    r = lock_in(x, SFREQ, DRIVE, 0.5)
    np.testing.assert_allclose(r.amplitude, amplitudes, rtol=1e-8, atol=1e-20)  # noiseless: exact, as above
    # to the ~1e-8 relative that the 2 nT offsets leave of 10 pT signals
    assert r.phase == pytest.approx(0.5 + 2 * np.pi * DRIVE * 5e-3, abs=1e-7) and not r.phase_estimated
    # a given phase more than a quarter turn off reads the other sign: a coil wired reversed
    r = lock_in(x, SFREQ, DRIVE, 0.5 + np.pi)
    np.testing.assert_allclose(r.amplitude, -amplitudes, rtol=1e-8, atol=1e-20)


def test_noise_and_amplitude_sigma_are_honest(amplitudes):
    noise, n = 1.1e-13, 10030
    errs, variances = [], []
    for seed in range(20):
        x = _signal(amplitudes, n, noise=noise, seed=seed)
        r = lock_in(x, SFREQ, DRIVE, 0.9)
        errs.append((r.amplitude - amplitudes) / r.sigma)
        variances.append(r.noise**2)
        assert r.noise_dof == 72  # what the sd's honesty rests on, and what poor_fit's F limit reads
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
    # a 1e-10 T jump over 1e-13 T noise: the unmodelled step leaks into the fitted sinusoids,
    # which lifts this channel's robust noise ~20x, and still stands out 80x
    assert r.max_step[5] / r.robust_noise[5] > 50
    others = np.delete(np.arange(40), [3, 5])
    assert np.all(r.max_step[others] / r.robust_noise[others] < 12)


def test_bad_input_is_refused_with_a_plain_message(amplitudes):
    x = _signal(amplitudes, 1000)
    with pytest.raises(ValueError, match="Nyquist|must lie in"):
        lock_in(x, SFREQ, 600.0)
    x[2, 10] = np.nan
    x[1, 700] = np.inf
    with pytest.raises(ValueError, match="non-finite sample in channel index 2 at sample 10$"):
        lock_in(x, SFREQ, DRIVE, 0.0)


def test_a_non_finite_sample_is_named_by_channel_and_sample():
    sim = simulate_session(n_coils=4, seed=1)
    names = [c.name for c in sim.device.channels]
    recordings = [sim.recording(k, np.float32) for k in range(4)]
    # in the second chunk, so that the sample is counted from the recording's start, not the chunk's
    bad = CHUNK_SAMPLES + 1000
    recordings[3][12, bad] = np.nan
    recordings[3][40, bad + 1] = np.inf  # later: the first bad sample is the one reported
    with pytest.raises(SessionError, match=rf"^coil 3: non-finite sample in channel {re.escape(names[12])} \(index 12\) at sample {bad}$"):
        lock_in_session(sim.session, recordings, n_channels=len(names), channel_names=names)
    with pytest.raises(SessionError, match=rf"^coil 3: non-finite sample in channel index 12 at sample {bad}$"):
        lock_in_session(sim.session, recordings, n_channels=len(names))


# --------------------------------------------------------------------------
# What real labs record: line frequency, narrowband lines, 1/f noise, clock offset


def _session_lockin(n_coils=8, line_frequency=None, **faults):
    """A 60-channel session of ``n_coils`` 10 s recordings with the given faults, demodulated."""
    sim = simulate_session(60, n_coils=n_coils, seed=5, faults=Faults(**faults))
    session = sim.session.model_copy(update={"line_frequency": line_frequency})
    recordings = [sim.recording(k, np.float32) for k in range(n_coils)]
    return sim, lock_in_session(session, recordings, n_channels=60)


def _z(sim, result):
    """Amplitude errors over their reported sd, for every channel and coil."""
    return (result.amplitudes - sim.amplitudes) / result.sigma


def _assert_honest(z):
    # n_coils x 60 standardised errors: their RMS is 1 within ~4/sqrt(2 n) (4 sigma of a chi2)
    bound = 4 / np.sqrt(2 * z.size)
    assert abs(np.sqrt(np.mean(z**2)) - 1) < bound + 0.03, np.sqrt(np.mean(z**2))
    assert abs(np.mean(z)) < 4 / np.sqrt(z.size)  # no bias


def test_60_hz_mains_with_harmonics_is_detected_and_removed():
    sim, r = _session_lockin(mains=1e-11, mains_frequency=60.0, mains_harmonics=(1.0, 0.3, 0.1))
    assert (r.summary.line_frequency, r.summary.line_frequency_source) == (60.0, "detected")
    removed = {ln.frequency for ln in r.summary.lines_removed if ln.kind == "line_harmonic"}
    assert {60.0, 120.0, 180.0} <= removed and not removed & {50.0, 100.0}
    fundamental = next(ln for ln in r.summary.lines_removed if ln.frequency == 60.0)
    # each channel carries 10 pT at a random phase: the fitted RMS amplitude is 10 pT to 1%
    assert abs(fundamental.amplitude - 1e-11) < 1e-13
    _assert_honest(_z(sim, r))


def test_50_and_60_hz_together_are_both_removed():
    sim, r = _session_lockin(mains=1e-11, mains_frequency=50.0, mains_harmonics=(1.0, 0.3), lines=((60.0, 5e-12), (120.0, 2e-12)))
    removed = {ln.frequency for ln in r.summary.lines_removed}
    assert {50.0, 100.0, 60.0, 120.0} <= removed
    # the stronger supply is the lab's line frequency
    assert (r.summary.line_frequency, r.summary.line_frequency_source) == (50.0, "detected")
    _assert_honest(_z(sim, r))


def test_no_line_is_recorded_as_none_and_a_given_one_as_given():
    _, r = _session_lockin(n_coils=3)
    assert (r.summary.line_frequency, r.summary.line_frequency_source) == (None, "none")
    assert r.summary.lines_removed == []
    _, r = _session_lockin(n_coils=3, line_frequency=50.0)
    assert (r.summary.line_frequency, r.summary.line_frequency_source) == (50.0, "given")


def test_a_narrowband_line_near_the_drive_is_found_and_projected_out():
    # 10 pT at 16.7 Hz, 4.2 Hz from the 12.5 Hz drive: unremoved it leaks ~1/(2 pi 4.2 Hz 10 s)
    # of itself, tens of sigma, into every amplitude
    sim, r = _session_lockin(lines=((16.7, 1e-11),), mains=1e-11)
    narrow = [ln for ln in r.summary.lines_removed if ln.kind == "narrowband"]
    assert len(narrow) == 1
    # the frequency to 1e-3 Hz: a line that strong is located far better than the 0.1 Hz bins
    assert abs(narrow[0].frequency - 16.7) < 1e-3
    assert 0.5e-11 < narrow[0].amplitude < 1e-11  # each channel sees 0.5..1 x 10 pT
    _assert_honest(_z(sim, r))


def test_a_strong_line_leaves_no_lines_of_its_own_beside_the_drive():
    from megcal_core.lockin import Accumulator

    # Fitted without the 16.7 Hz line, the drive's columns take up part of it; the remainder, at
    # 0.4-1.1 Hz from the drive on 306 channels, once stood 12 sd high as three more "lines"
    sim = simulate_session(306, n_coils=31, seed=0, faults=Faults(lines=((16.7, 1e-11),), mains=1e-11, mains_frequency=50.0, noise_corner=2.0))
    drives = [(sim.session.drive_frequency, sim.session.drive_phase or 0.0)]
    acc = Accumulator(sim.session.sfreq, 306, sim.n_times, drives)
    acc.update(sim.recording(0, np.float32))
    pending = acc.finish().pending_lines
    assert len(pending) == 1 and abs(pending[0] - 16.7) < 1e-3, pending


def test_sd_comes_from_the_noise_at_the_drive_frequency():
    # a 1/f corner at the drive frequency doubles the noise power there; the broadband
    # residual would not see it (most of the band is white)
    sim, r = _session_lockin(noise_corner=12.5)
    assert r.summary.lines_removed == []  # a 1/f slope is not a line
    ratio = r.sigma / sim.amplitude_sigma()
    # the noise is pooled over 8 recordings of 72 degrees of freedom each: 3% per channel
    assert abs(np.median(ratio) - 1) < 0.03
    assert {li.noise_dof for li in r.lockins} == {8 * 72}
    _assert_honest(_z(sim, r))


def test_drive_clock_offset_is_fitted_jointly():
    offset = 8e-5
    sim, r = _session_lockin(clock_offset=offset)
    s = r.summary
    assert abs(s.drive_clock_offset - offset) < 4 * s.drive_clock_offset_sd
    assert s.drive_clock_offset_sd < 2e-6  # 8 coils x 60 channels at SNR ~1e3
    assert abs(s.drive_frequency - 12.5 * (1 + offset)) < 1e-4
    _assert_honest(_z(sim, r))


def test_a_fif_files_line_frequency_is_used_when_the_session_gives_none(tmp_path):
    import mne

    from megcal_core.fif import open_fif_recording

    sim = simulate_session(12, n_coils=3, seed=2, duration=2.0)
    info = mne.create_info([c.name for c in sim.device.channels], SFREQ, "mag")
    info["line_freq"] = 60.0
    recordings = []
    for k in range(3):
        mne.io.RawArray(sim.recording(k), info, verbose="error").save(tmp_path / f"c{k}_raw.fif", verbose="error")
        recordings.append(open_fif_recording(tmp_path / f"c{k}_raw.fif", sim.device, sfreq=SFREQ))
    r = lock_in_session(sim.session, recordings, n_channels=12)
    assert (r.summary.line_frequency, r.summary.line_frequency_source) == (60.0, "fif")
    given = sim.session.model_copy(update={"line_frequency": 50.0})
    assert lock_in_session(given, recordings, n_channels=12).summary.line_frequency_source == "given"


# --------------------------------------------------------------------------
# The statistics, one pass as the samples arrive: streamed, stored, solved from


def _recordings_and_stats(sim, n_coils, dtype=np.float32, **kwargs):
    from megcal_core.lockin import LINE_FREQUENCIES, recording_statistics

    drives = [(sim.session.drive_frequency, sim.session.drive_phase or 0.0)]
    recordings = [sim.recording(k, dtype) for k in range(n_coils)]
    stats = [recording_statistics(r, sim.session.sfreq, drives, line_frequencies=LINE_FREQUENCIES, **kwargs) for r in recordings]
    return drives, recordings, stats


def _assert_same_stats(a, b, rtol):
    sa, sb = a._stats, b._stats
    # a narrowband line is refined from sums that differ by rounding: its frequency agrees to 1e-6 Hz
    fa, fb = ([(f.frequency, f.degree) for f in s.design.families] for s in (sa, sb))
    assert len(fa) == len(fb) and all(abs(x[0] - y[0]) < 1e-6 and x[1] == y[1] for x, y in zip(fa, fb))
    for name in ("XtY", "Z", "plain", "ZF", "lo", "hi"):
        np.testing.assert_allclose(getattr(sa, name), getattr(sb, name), rtol=rtol, atol=rtol * np.abs(getattr(sb, name)).max())


@pytest.mark.parametrize("how", ["time", "channels"])
@pytest.mark.parametrize("block", [False, True], ids=["one_drive", "block"])
def test_statistics_streamed_equal_statistics_of_the_array(how, block):
    from megcal_core.lockin import LINE_FREQUENCIES, Accumulator, _block_drives

    # a line beside the drives: the stream's search finds it as the array's does, and leaves it
    # pending; a block of 8 drives at 42-47 Hz (86 columns) takes the compiled segment sums
    first = plan_drive(31, 1000.0, 10.0)[0].frequencies[:8]
    line, design = (48.5, [Block(coils=list(range(8)), frequencies=first)]) if block else (16.7, None)
    sim = simulate_session(60, n_coils=8 if block else 3, seed=5, blocks=design, faults=Faults(lines=((line, 1e-11),), mains=1e-11))
    drives = _block_drives(sim.session.blocks[0]) if block else _recordings_and_stats(sim, 1)[0]
    x = sim.recording(0, np.float32)
    acc = Accumulator(sim.session.sfreq, *x.shape, drives, line_frequencies=LINE_FREQUENCIES, dtype="float32")
    if how == "time":  # odd pieces, not aligned with the chunks
        for start in range(0, x.shape[1], 3001):
            acc.update(x[:, start : start + 3001])
    else:  # whole rows, as a C-order .npy arrives
        for start in range(0, x.shape[0], 7):
            acc.update_channels(x[start : start + 7])
    streamed = acc.finish()
    assert abs(streamed.pending_lines[0] - line) < 1e-3  # the strongest first
    from megcal_core.lockin import recording_statistics

    whole = recording_statistics(x, sim.session.sfreq, drives, line_frequencies=LINE_FREQUENCIES)
    # float32 products summed in another order (chunks, BLAS blocking): equal to float32 rounding
    _assert_same_stats(streamed.completed(x), whole, rtol=1e-5)
    with pytest.raises(ValueError, match="incomplete"):
        Accumulator(sim.session.sfreq, *x.shape, drives).finish()


def test_lock_in_from_stored_statistics_equals_lock_in_from_samples(tmp_path):
    from megcal_core.lockin import STATISTICS_VERSION, RecordingStatistics

    sim = simulate_session(30, n_coils=4, seed=3, faults=Faults(mains=1e-11, mains_frequency=60.0, clock_offset=5e-5))
    _, recordings, stats = _recordings_and_stats(sim, 4)
    loaded = []
    for k, st in enumerate(stats):
        st.save(tmp_path / f"{k}.npz")
        loaded.append(RecordingStatistics.load(tmp_path / f"{k}.npz"))
    a = lock_in_session(sim.session, recordings, n_channels=30)
    b = lock_in_session(sim.session, loaded, n_channels=30)
    # the same statistics solved the same way: equal to rounding
    np.testing.assert_allclose(b.amplitudes, a.amplitudes, rtol=1e-12, atol=1e-12 * np.abs(a.amplitudes).max())
    np.testing.assert_allclose(b.sigma, a.sigma, rtol=1e-12)
    assert b.summary == a.summary
    # another design: not solved from, but from the samples beside them when they are at hand
    other = sim.session.model_copy(update={"drive_frequency": 13.5})
    with pytest.raises(SessionError, match=r"^coil 0: its statistics were computed for another design \(sfreq 1000 Hz, drives 12.5 Hz"):
        lock_in_session(other, loaded, n_channels=30)
    with_samples = [RecordingStatistics.load(tmp_path / f"{k}.npz", samples=r) for k, r in enumerate(recordings)]
    c = lock_in_session(other, with_samples, n_channels=30)
    d = lock_in_session(other, recordings, n_channels=30)
    np.testing.assert_array_equal(c.amplitudes, d.amplitudes)
    # another version is refused by name, so that a caller falls back to the samples
    meta = dict(np.load(tmp_path / "0.npz", allow_pickle=False))
    meta["meta"] = np.array(str(meta["meta"]).replace(f'"version": {STATISTICS_VERSION}', '"version": 999'))
    np.savez(tmp_path / "old.npz", **meta)
    with pytest.raises(ValueError, match="version 999"):
        RecordingStatistics.load(tmp_path / "old.npz")
