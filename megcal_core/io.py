"""Reading and writing session directories, recordings and geometry documents.

Room of the house: the session directory on disk: reading and writing the contract's files.

A session directory holds ``device.json``, ``calibrator.json``,
``session.json`` and one recording per block of the session's design:
``coil_<k>.npy`` for coil ``k`` of a coil-by-coil session, ``block_<b>.npy``
for block ``b`` of a multiplexed one (``session.json``'s ``blocks``). Each
is of shape ``(n_channels, n_times)``, float32 or float64, in tesla; or,
instead of the ``.npy``, a FIF raw file of the same stem (``coil_<k>.fif``,
``block_<b>.fif``) whose MEG channels are matched to the device by name
(see :mod:`megcal_core.fif`). Recordings are opened
as read-only memory maps with ``allow_pickle=False``: nothing in a data file
is ever executed, and no recording has to fit in memory.
"""

from __future__ import annotations

import json
import tokenize
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ValidationError

from .contract import Calibrator, Device, GeometryDocument, Session
from .errors import SessionError

ACCEPTED_DTYPES = ("float32", "float64")
MAX_HEADER_BYTES = 64 * 1024


@dataclass(frozen=True)
class NpyHeader:
    """What an ``.npy`` header declares, and where its data starts."""

    shape: tuple[int, ...]
    dtype: np.dtype
    fortran_order: bool
    data_offset: int

    @property
    def data_bytes(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) * self.dtype.itemsize


@dataclass(frozen=True)
class SessionDirectory:
    """A loaded session directory: its contract models and recording paths."""

    path: Path
    device: Device
    calibrator: Calibrator
    session: Session
    recording_paths: tuple[Path, ...]

    def recordings(self) -> list:
        """Open every block's recording: a validated read-only memory map, or a chunked FIF reader."""
        n_ch = len(self.device.channels)
        out = []
        for k, p in enumerate(self.recording_paths):
            name = f"{recording_label(self.session, k)} ({p.name})"
            if p.suffix == ".fif":
                from .fif import open_fif_recording  # imports MNE: only for FIF sessions

                out.append(open_fif_recording(p, self.device, sfreq=self.session.sfreq, name=name))
            else:
                out.append(open_recording(p, n_channels=n_ch, name=name))
        return out


def recording_stem(session: Session, k: int) -> str:
    """The file name, without suffix, of recording ``k``: ``block_<k>`` for a multiplexed
    session, ``coil_<k>`` coil by coil."""
    return f"block_{k}" if session.multiplexed else f"coil_{k}"


def recording_label(session: Session, k: int) -> str:
    """How messages name recording ``k``: ``block k`` or ``coil k``."""
    return recording_stem(session, k).replace("_", " ")


def read_npy_header(fileobj, *, name: str = "recording") -> NpyHeader:
    """Parse and check an ``.npy`` header without reading any data.

    Parameters
    ----------
    fileobj : file-like
        Positioned at the start of the file; left positioned after the header.
    name : str
        How to call the file in error messages, e.g. ``"coil 3"``.

    Returns
    -------
    header : NpyHeader
    """
    fmt = np.lib.format
    try:
        version = fmt.read_magic(fileobj)
        if version == (1, 0):
            shape, fortran, dtype = fmt.read_array_header_1_0(fileobj, max_header_size=MAX_HEADER_BYTES)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = fmt.read_array_header_2_0(fileobj, max_header_size=MAX_HEADER_BYTES)
        else:
            raise ValueError(f"unsupported .npy version {version}")
    except (ValueError, OSError, SyntaxError, EOFError, tokenize.TokenError) as exc:  # TokenError: a header that does not tokenize
        raise SessionError(f"{name} is not a valid .npy file: {exc}") from None
    if dtype.hasobject:
        raise SessionError(f"{name} holds Python objects; expected float32 or float64 samples")
    if dtype.kind != "f" or dtype.itemsize not in (4, 8):
        raise SessionError(f"{name} has dtype {dtype}; expected float32 or float64 samples in tesla")
    if len(shape) != 2:
        raise SessionError(f"{name} has shape {shape}; expected (n_channels, n_times)")
    return NpyHeader(tuple(int(s) for s in shape), dtype, bool(fortran), fileobj.tell())


def open_recording(path, *, n_channels: int | None = None, coil: int | None = None, name: str | None = None) -> np.ndarray:
    """Open one recording (a coil's or a block's) as a read-only memory map.

    Parameters
    ----------
    path : path-like
        The ``.npy`` file.
    n_channels : int | None
        The device's channel count; checked against the first axis.
    coil : int | None
        The coil index, used to name the file in error messages.
    name : str | None
        How to name the file in error messages instead, e.g. ``"block 2 (block_2.npy)"``.

    Returns
    -------
    data : ndarray, shape (n_channels, n_times)
        Samples in tesla, float32 or float64, not loaded into memory.
    """
    if name is None:
        name = f"coil {coil} ({Path(path).name})" if coil is not None else str(path)
    path = Path(path)
    if not path.is_file():
        raise SessionError(f"{name}: file not found")
    with path.open("rb") as f:
        header = read_npy_header(f, name=name)
    expected = header.data_offset + header.data_bytes
    actual = path.stat().st_size
    if actual < expected:
        raise SessionError(f"{name} is truncated: {actual} bytes, the header promises {expected}")
    if n_channels is not None and header.shape[0] != n_channels:
        raise SessionError(
            f"{name} has {header.shape[0]} channels; the device has {n_channels}"
        )
    if header.shape[1] < 2:
        raise SessionError(f"{name} has {header.shape[1]} samples; expected a recording")
    return np.load(path, mmap_mode="r", allow_pickle=False)


def _read_model(path: Path, model: type[BaseModel]) -> BaseModel:
    if not path.is_file():
        raise SessionError(f"{path.name} is missing from the session directory {path.parent}")
    try:
        return model.model_validate_json(path.read_bytes())
    except ValidationError as exc:
        details = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or '(top level)'}: {e['msg']}" for e in exc.errors()
        )
        raise SessionError(f"{path.name} is not a valid {model.__name__.lower()}: {details}") from None


def load_session_dir(path) -> SessionDirectory:
    """Load and cross-check a session directory.

    Parameters
    ----------
    path : path-like
        A directory holding ``device.json``, ``calibrator.json``,
        ``session.json`` and one recording per block: ``coil_<k>.npy`` (or
        ``coil_<k>.fif``) for every coil, coil by coil; ``block_<b>.npy`` (or
        ``block_<b>.fif``) for every block of a multiplexed session.

    Returns
    -------
    session_dir : SessionDirectory
    """
    path = Path(path)
    if not path.is_dir():
        raise SessionError(f"{path} is not a directory")
    device = _read_model(path / "device.json", Device)
    calibrator = _read_model(path / "calibrator.json", Calibrator)
    session = _read_model(path / "session.json", Session)
    if session.device != device.id:
        raise SessionError(f"session.json names device {session.device!r}, device.json is {device.id!r}")
    if session.calibrator != calibrator.id:
        raise SessionError(
            f"session.json names calibrator {session.calibrator!r}, calibrator.json is {calibrator.id!r}"
        )
    try:
        n_recordings = len(session.design(len(calibrator.coils)))
    except ValueError as exc:
        raise SessionError(f"session.json: {exc}") from None
    what, index = ("block(s)", "b") if session.multiplexed else ("coil(s)", "k")
    stem = f"{what[:-3]}_<{index}>"
    paths, missing, both = [], [], []
    for k in range(n_recordings):
        npy, fif = (path / (recording_stem(session, k) + suffix) for suffix in (".npy", ".fif"))
        if npy.is_file() and fif.is_file():
            both.append(k)
        paths.append(fif if fif.is_file() and not npy.is_file() else npy)
        if not (npy.is_file() or fif.is_file()):
            missing.append(k)
    if missing:
        raise SessionError(
            f"recordings missing for {what} {', '.join(map(str, missing))}: "
            f"expected {stem}.npy or {stem}.fif for {index} = 0..{len(paths) - 1}"
        )
    if both:
        raise SessionError(f"{what} {', '.join(map(str, both))} have both {stem}.npy and {stem}.fif; keep one of them")
    paths = tuple(paths)
    return SessionDirectory(path, device, calibrator, session, paths)


def write_session_dir(path, device: Device, calibrator: Calibrator, session: Session, recordings) -> Path:
    """Write a session directory in the file contract.

    Parameters
    ----------
    path : path-like
        Created if missing.
    device, calibrator, session : contract models
    recordings : sequence of ndarray, shape (n_channels, n_times)
        One per block of the session's design (coil by coil, one per coil), in tesla.

    Returns
    -------
    path : Path
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    for name, model in (("device", device), ("calibrator", calibrator), ("session", session)):
        write_json(path / f"{name}.json", model)
    for k, data in enumerate(recordings):
        np.save(path / f"{recording_stem(session, k)}.npy", np.asarray(data), allow_pickle=False)
    return path


def write_json(path, model: BaseModel) -> None:
    """Write a contract model as indented JSON."""
    Path(path).write_text(model.model_dump_json(indent=2) + "\n")


def read_geometry(path) -> GeometryDocument:
    """Read a geometry document written by :func:`write_json`."""
    return _read_model(Path(path), GeometryDocument)
