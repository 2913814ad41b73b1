"""FIF and MNE-Python: devices from ``info["chs"]``, recordings in, fine calibration out.

Room of the house: the FIF boundary: devices and recordings in, fine-calibration files out (MNE-Python's formats).

MNE is imported lazily, inside each function, so that nothing pays for it
unless FIF is in use. Positions and frames in ``info["chs"][i]["loc"]`` are
in MNE's device frame, metres: ``loc[0:3]`` is the position and ``loc[3:6]``,
``loc[6:9]``, ``loc[9:12]`` are ``ex``, ``ey``, ``ez``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .contract import COIL_TYPES, Channel, Device, GeometryDocument
from .errors import SessionError
from .frames import tangent_basis

CANONICAL_SYSTEMS = ("neuromag", "ctf151", "ctf275")
_REF_MEG_CH = 301  # FIFFV_REF_MEG_CH: the kind of a reference channel


def device_from_info(info, device_id: str, name: str = "") -> Device:
    """The nominal device of the MEG channels of an ``mne.Info``.

    Parameters
    ----------
    info : mne.Info
    device_id : str
        The device id (``[A-Za-z0-9][A-Za-z0-9._-]{0,63}``).
    name : str

    Returns
    -------
    device : Device
        One channel per MEG channel, reference channels among them (marked
        ``reference``: MNE needs them for CTF compensation), in ``info``
        order, with MNE's coil type and the full frame from ``loc``.

    Raises
    ------
    ValueError
        When a MEG channel's coil type has no definition in MNE's
        ``coil_def.dat``, naming the channel and its type.
    """
    import mne

    picks = mne.pick_types(info, meg=True, ref_meg=True, exclude=())
    undefined = [
        f"{info['chs'][i]['ch_name']} ({int(info['chs'][i]['coil_type'])})"
        for i in picks
        if int(info["chs"][i]["coil_type"]) not in COIL_TYPES
    ]
    if undefined:
        raise ValueError(f"MEG channels of a coil type without a definition in MNE's coil_def.dat: {', '.join(undefined)}")
    channels = []
    for i in picks:
        ch = info["chs"][i]
        loc = np.asarray(ch["loc"], float)
        ex, ey, ez = _orthonormal([loc[3:6], loc[6:9], loc[9:12]])
        channels.append(
            Channel(
                name=ch["ch_name"], position=tuple(loc[:3]), ex=tuple(ex), ey=tuple(ey), ez=tuple(ez),
                coil_type=int(ch["coil_type"]), reference=int(ch["kind"]) == _REF_MEG_CH,
            )
        )
    if not channels:
        raise ValueError("the file holds no MEG channels")
    return Device(id=device_id, name=name, channels=channels)


def canonical_device(system: str, device_id: str) -> Device:
    """A device from MNE's canonical sensor layouts (``neuromag``, ``ctf151``, ``ctf275``)."""
    import mne

    if system not in CANONICAL_SYSTEMS:
        raise ValueError(f"system must be one of {', '.join(CANONICAL_SYSTEMS)}; got {system!r}")
    info = mne.channels.read_meg_canonical_info(system, verbose=False)
    return device_from_info(info, device_id, name=f"canonical {system}")


def _orthonormal(frame):
    """The nearest rotation to a frame stored in float32 (FIF keeps ``loc`` in single precision)."""
    U, _, Vt = np.linalg.svd(np.array(frame, float))
    R = U @ Vt
    return R * np.sign(np.linalg.det(R))


# --------------------------------------------------------------------------
# Recordings in FIF

# A FIF file opens with its FIFF_FILE_ID tag: kind 100, type 31 (id struct),
# big-endian int32s. Gzip (which MNE would decompress for a .fif.gz) opens with 1f 8b.
FIF_MAGIC = b"\x00\x00\x00\x64\x00\x00\x00\x1f"
GZIP_MAGIC = b"\x1f\x8b"
MAX_FIF_BYTES = 64 * 2**30  # the largest FIF a session directory may hold (64 GiB)
_UNIT_T, _UNIT_T_M = 112, 201  # FIFF_UNIT_T, FIFF_UNIT_T_M


def is_fif(prefix: bytes) -> bool:
    """Whether bytes start like an uncompressed FIF file."""
    return bytes(prefix[: len(FIF_MAGIC)]) == FIF_MAGIC


class MissingChannelsError(SessionError):
    """A FIF file lacks some of the device's channels; ``missing`` lists them."""

    def __init__(self, message: str, missing: list[str]) -> None:
        super().__init__(message)
        self.missing = missing


class FifRecording:
    """One coil's samples in a FIF raw file, read in chunks on demand.

    Behaves like a read-only ``(n_channels, n_times)`` float64 array for
    what :func:`megcal_core.lockin.lock_in` needs: ``ndim``, ``shape`` and
    ``data[:, start:stop]`` or ``data[:, i]``. Rows are the device's
    channels in device order; columns are samples ``first .. first +
    n_times - 1`` of the file, so ``t = 0`` is the first of them. Values
    are in MNE's units: T, and T/m for planar gradiometers.

    Attributes
    ----------
    raw : mne.io.Raw
        The file, opened with ``preload=False``.
    picks : ndarray of int
        The file's channel index of each device channel.
    first : int
        The first sample, counted from the start of the file's data.
    """

    ndim = 2
    dtype = np.dtype(np.float64)

    def __init__(self, raw, picks, first: int = 0, n_times: int | None = None) -> None:
        self.raw = raw
        self.picks = np.asarray(picks, int)
        self.first = int(first)
        n_times = raw.n_times - self.first if n_times is None else int(n_times)
        if self.first < 0 or self.first + n_times > raw.n_times:
            raise ValueError(f"samples {first}..{first + n_times} lie outside the file's {raw.n_times}")
        self.shape = (len(self.picks), int(n_times))

    def __len__(self) -> int:
        return self.shape[0]

    @property
    def line_frequency(self) -> float | None:
        """The file's ``info["line_freq"]`` (Hz), which the lock-in uses when the session gives none."""
        value = self.raw.info.get("line_freq")
        return float(value) if value else None

    def __getitem__(self, key):
        rows, cols = key if isinstance(key, tuple) and len(key) == 2 else (key, slice(None))
        if not (isinstance(rows, slice) and rows == slice(None)):
            raise IndexError("a FIF recording is read whole channels at a time: index it as data[:, start:stop]")
        n = self.shape[1]
        if isinstance(cols, (int, np.integer)):
            i = int(cols) + n if cols < 0 else int(cols)
            if not 0 <= i < n:
                raise IndexError(f"sample {cols} outside 0..{n - 1}")
            return self._read(i, i + 1)[:, 0]
        if isinstance(cols, slice):
            start, stop, step = cols.indices(n)
            if step != 1:
                raise IndexError("a FIF recording is read in contiguous chunks (step 1)")
            return self._read(start, max(start, stop))
        raise IndexError(f"cannot index a FIF recording with {key!r}")

    def __array__(self, dtype=None, copy=None):
        data = self._read(0, self.shape[1])
        return data if dtype is None else data.astype(dtype)

    def _read(self, start: int, stop: int) -> np.ndarray:
        if stop <= start:
            return np.empty((self.shape[0], 0))
        return self.raw.get_data(picks=self.picks, start=self.first + start, stop=self.first + stop)


def read_raw(fname):
    """Open a FIF raw file without loading its samples, refusing what it should not follow.

    Parameters
    ----------
    fname : path-like
        An uncompressed FIF raw file (``.fif``). Gzip-compressed bodies are
        refused: they would be decompressed without bound.

    Returns
    -------
    raw : mne.io.Raw
        Opened with ``preload=False``.
    """
    import mne

    fname = Path(fname)
    if not fname.is_file():
        raise SessionError(f"{fname}: file not found")
    size = fname.stat().st_size
    if size > MAX_FIF_BYTES:
        raise SessionError(f"{fname.name} is {size} bytes; a FIF recording may be at most {MAX_FIF_BYTES}")
    with fname.open("rb") as f:
        magic = f.read(len(FIF_MAGIC))
    if magic.startswith(GZIP_MAGIC):
        raise SessionError(f"{fname.name} is gzip-compressed; send the uncompressed FIF file")
    if not is_fif(magic):
        raise SessionError(f"{fname.name} is not a FIF file (it does not start with a FIFF file id tag)")
    try:
        raw = mne.io.read_raw_fif(fname, preload=False, allow_maxshield=False, verbose="error")
    except Exception as exc:  # MNE raises ValueError, OSError, KeyError, ... on malformed files
        raise SessionError(f"{fname.name} is not a readable FIF raw file: {exc}") from None
    if len(raw.filenames) != 1:
        # a split file names its continuation; a recording must stand alone,
        # so that no upload makes the reader open another file on this disk
        raise SessionError(f"{fname.name} is one part of a split FIF file; save the recording as one file")
    return raw


def _pick_device_channels(raw, device: Device, name: str) -> np.ndarray:
    ch_names = raw.ch_names
    index = {n: i for i, n in enumerate(ch_names)}
    squeezed = {n.replace(" ", ""): i for i, n in enumerate(ch_names)}
    picks, missing, wrong_unit = [], [], []
    for ch in device.channels:
        i = index.get(ch.name, squeezed.get(ch.name.replace(" ", "")))
        if i is None:
            missing.append(ch.name)
            continue
        unit = int(raw.info["chs"][i]["unit"])
        expected = _UNIT_T_M if ch.resolved_kind == "planar_gradiometer" else _UNIT_T
        if unit != expected:
            wrong_unit.append(f"{ch.name} ({'T/m' if expected == _UNIT_T_M else 'T'} expected)")
        picks.append(i)
    if missing:
        raise MissingChannelsError(
            f"{name} lacks {len(missing)} of the {len(device.channels)} channels of device "
            f"{device.id!r}: {', '.join(missing)}",
            missing,
        )
    if wrong_unit:
        raise SessionError(f"{name}: channels in the wrong unit: {', '.join(wrong_unit)}")
    return np.array(picks, int)


def _check_sfreq(raw, sfreq: float | None, name: str) -> None:
    # FIF keeps sfreq as float32: compare to its precision
    if sfreq is not None and not np.isclose(raw.info["sfreq"], sfreq, rtol=1e-6, atol=0):
        raise SessionError(f"{name} is sampled at {raw.info['sfreq']} Hz; the session's sfreq is {sfreq} Hz")


def open_fif_recording(fname, device: Device, *, sfreq: float | None = None, name: str | None = None) -> FifRecording:
    """Open one coil's FIF raw file as a chunked recording of the device's channels.

    Parameters
    ----------
    fname : path-like
        A FIF raw file. Channels are matched to the device by name (spaces
        ignored, as in old Neuromag names ``"MEG 0113"``); channels the
        device lacks (stim, EEG, misc) are ignored.
    device : Device
    sfreq : float | None
        The session's sampling frequency (Hz), checked against the file's.
    name : str | None
        How to call the file in error messages.

    Returns
    -------
    recording : FifRecording
        Rows in device order, T (or T/m for planar gradiometers).

    Raises
    ------
    MissingChannelsError
        When device channels are missing; its ``missing`` lists them.
    """
    name = name or Path(fname).name
    raw = read_raw(fname)
    _check_sfreq(raw, sfreq, name)
    picks = _pick_device_channels(raw, device, name)
    if raw.n_times < 2:
        raise SessionError(f"{name} has {raw.n_times} samples; expected a recording")
    return FifRecording(raw, picks)


def split_fif_session(
    fname, device: Device, n_coils: int, trigger: str, *, sfreq: float | None = None, chunk_samples: int = 65536
) -> list[FifRecording]:
    """Split one continuous FIF raw file into per-coil recordings by its trigger channel.

    Parameters
    ----------
    fname : path-like
    device : Device
    n_coils : int
        The calibrator's coils.
    trigger : str
        The trigger channel (e.g. ``"STI101"``): it holds ``k + 1`` while coil
        ``k`` is driven and anything else (usually 0) between coils.
    sfreq : float | None
        The session's sampling frequency (Hz), checked against the file's.
    chunk_samples : int
        Samples of the trigger channel read at a time.

    Returns
    -------
    recordings : list of FifRecording
        Coil ``k``'s recording is the one contiguous run of samples where the
        trigger equals ``k + 1``; its ``t = 0`` is the run's first sample.
    """
    name = Path(fname).name
    raw = read_raw(fname)
    _check_sfreq(raw, sfreq, name)
    picks = _pick_device_channels(raw, device, name)
    if trigger not in raw.ch_names:
        stim = [n for n, t in zip(raw.ch_names, raw.get_channel_types()) if t == "stim"]
        raise SessionError(
            f"{name} has no trigger channel {trigger!r}; its stim channels: {', '.join(stim) or 'none'}"
        )
    tpick = raw.ch_names.index(trigger)
    runs: list[tuple[int, int, int]] = []  # (value, start, stop)
    current = None
    for start in range(0, raw.n_times, chunk_samples):
        values = np.rint(raw.get_data(picks=[tpick], start=start, stop=min(start + chunk_samples, raw.n_times))[0])
        edges = np.flatnonzero(np.diff(values)) + 1
        bounds = np.concatenate([[0], edges, [len(values)]])
        for a, b in zip(bounds[:-1], bounds[1:]):
            v = int(values[a])
            if current is not None and current[0] == v and current[2] == start + a:
                current[2] = start + b
                continue
            if current is not None:
                runs.append(tuple(current))
            current = [v, start + a, start + b]
    if current is not None:
        runs.append(tuple(current))
    coil_runs: dict[int, list[tuple[int, int]]] = {}
    for v, a, b in runs:
        if 1 <= v <= n_coils:
            coil_runs.setdefault(v - 1, []).append((a, b))
    missing = [k for k in range(n_coils) if k not in coil_runs]
    if missing:
        raise SessionError(
            f"{name}: the trigger {trigger} never holds the value(s) {', '.join(str(k + 1) for k in missing)}, "
            f"so coil(s) {', '.join(map(str, missing))} have no recording; it holds k + 1 while coil k is driven"
        )
    repeated = [k for k, r in coil_runs.items() if len(r) > 1]
    if repeated:
        raise SessionError(
            f"{name}: the trigger {trigger} holds the value of coil(s) {', '.join(map(str, sorted(repeated)))} "
            "in more than one run; each coil must be driven once, in one contiguous run"
        )
    recordings = []
    for k in range(n_coils):
        (a, b), = coil_runs[k]
        if b - a < 2:
            raise SessionError(f"{name}: coil {k} is driven for {b - a} sample(s); expected a recording")
        recordings.append(FifRecording(raw, picks, a, b - a))
    return recordings


# --------------------------------------------------------------------------
# Fine calibration out


def fine_calibration(document: GeometryDocument, *, gains_applied: bool = False) -> dict:
    """The calibrated geometry as MNE's fine-calibration dict.

    Parameters
    ----------
    document : GeometryDocument
    gains_applied : bool
        For data whose gains are already corrected (the pipeline client's
        ``apply_to_raw``): every magnetometer coefficient is then 1.

    Returns
    -------
    calibration : dict
        ``ch_names``, ``locs`` (N, 12: position, ``ex``, ``ey``, ``ez``) and
        ``imb_cals``, as :func:`mne.preprocessing.read_fine_calibration`
        returns them and :func:`mne.preprocessing.write_fine_calibration`
        takes them. A channel that reads tesla (magnetometers, axial
        gradiometers: MNE's "mag") carries its calibration coefficient,
        ``1 / gain``: :func:`mne.preprocessing.maxwell_filter` divides the
        magnetometer rows of its basis by it, and megcal's gain multiplies
        the field to give the reading. A planar gradiometer (T/m, MNE's
        "grad") carries its imbalance: three terms (a 16-field line) when
        any gradiometer of the document has three, one (``ex``, 14 fields)
        otherwise, 0 where the document has none; a file has no place for a
        gradiometer's gain. Positions are written, though ``maxwell_filter``
        ignores them.
    """
    planar = [COIL_TYPES.get(ch.coil_type, "magnetometer") == "planar_gradiometer" for ch in document.channels]
    terms = 3 if any(len(ch.imbalance or ()) == 3 for ch, p in zip(document.channels, planar) if p) else 1
    names, locs, imb_cals = [], [], []
    for ch, is_planar in zip(document.channels, planar):
        ez = np.asarray(ch.normal, float)
        if ch.ex is not None and ch.ey is not None:
            ex, ey = np.asarray(ch.ex, float), np.asarray(ch.ey, float)
        else:  # a point magnetometer: any frame about its normal
            ex, ey = tangent_basis(ez / np.linalg.norm(ez))
        # MaxFilter's files name channels without spaces (``MEG0113``, written
        # as ``113``); MNE matches them to ``info`` with spaces removed
        names.append(ch.name.replace(" ", ""))
        locs.append(np.concatenate([ch.position, ex, ey, ez]))
        imb_cals.append(_imbalance_terms(ch, terms) if is_planar else np.array([1.0 if gains_applied else 1.0 / ch.gain]))
    return {"ch_names": names, "locs": np.array(locs), "imb_cals": imb_cals}


def _imbalance_terms(channel, terms: int) -> np.ndarray:
    """A gradiometer's ``terms`` imbalance values; a 1-term channel in a 3-term file has no ey, ez terms (0)."""
    out = np.zeros(terms)
    given = np.asarray(channel.imbalance or (), float)[:terms]
    out[: len(given)] = given
    return out


def write_fine_calibration(fname, document: GeometryDocument, *, gains_applied: bool = False) -> Path:
    """Write the calibrated geometry as a MaxFilter/MNE fine-calibration ``.dat`` file.

    Parameters
    ----------
    fname : path-like
        Must end in ``.dat``.
    document : GeometryDocument
    gains_applied : bool
        As for :func:`fine_calibration`.

    Returns
    -------
    fname : Path

    Notes
    -----
    Written by :func:`mne.preprocessing.write_fine_calibration` from
    :func:`fine_calibration`; six decimals per value (1 um, 1e-6 of a unit
    vector, 1e-6 of a coefficient). See ``docs/fine-calibration.md`` for
    what the format cannot carry.
    """
    import mne

    fname = Path(fname)
    if fname.suffix != ".dat":
        raise ValueError(f"a fine-calibration file must end in .dat; got {fname.name!r}")
    mne.preprocessing.write_fine_calibration(fname, fine_calibration(document, gains_applied=gains_applied))
    return fname
