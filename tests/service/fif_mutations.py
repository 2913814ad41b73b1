"""FIF damage for the tests: a seeded mutator for fuzzing the upload path, and the named attacks of issue 17.

Each mutant is one valid FIF file (as MNE writes it) with one damage drawn
from a seeded generator: bytes flipped, a tag header field (kind, type,
size, next) set to a value a reader must distrust (0, -1, its own position,
an earlier one, near 2**31, past the end), the file cut short, or a slice
repeated. The same seed gives the same mutants.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator

import numpy as np

TAG_HEADER = struct.Struct(">iIii")  # kind, type, size, next
DATA_BUFFER, DATA_SKIP = 300, 301  # FIFF_DATA_BUFFER, FIFF_DATA_SKIP
_FIELDS = ("kind", "type", "size", "next")


def fif_bytes(samples: np.ndarray, names: list[str], sfreq: float, path) -> bytes:
    """Samples (T) of magnetometers as a FIF raw file written by MNE, in several data buffers of 0.1 s."""
    import mne

    raw = mne.io.RawArray(samples, mne.create_info(names, sfreq, "mag"), verbose="error")
    raw.save(path, buffer_size_sec=0.1, overwrite=True, verbose="error")
    return path.read_bytes()


def tags(data: bytes) -> list[tuple[int, int, int, int, int]]:
    """(position, kind, type, size, next) of each tag of an undamaged, sequential FIF file."""
    out, pos = [], 0
    while pos + 16 <= len(data):
        kind, type_, size, next_ = TAG_HEADER.unpack_from(data, pos)
        out.append((pos, kind, type_, size, next_))
        if next_ == -1:
            break
        pos = pos + 16 + size if next_ == 0 else next_
    return out


def with_next(data: bytes, position: int, next_: int) -> bytes:
    out = bytearray(data)
    struct.pack_into(">i", out, position + 12, next_)
    return bytes(out)


def looping(data: bytes) -> bytes:
    """The first data buffer's ``next`` pointing at itself: MNE's reader loops on it forever."""
    first = next(t for t in tags(data) if t[1] == DATA_BUFFER)
    return with_next(data, first[0], first[0])


def with_skip(data: bytes, nskip: int) -> bytes:
    """A FIFF_DATA_SKIP of ``nskip`` buffers before the second data buffer (the file has no directory)."""
    second = [t for t in tags(data) if t[1] == DATA_BUFFER][1][0]
    return data[:second] + TAG_HEADER.pack(DATA_SKIP, 3, 4, 0) + struct.pack(">i", nskip) + data[second:]


def _field_value(rng: np.random.Generator, pos: int, size: int) -> int:
    return int(rng.choice([0, -1, -2, pos, max(pos - 16, 0), 2**31 - 1, 2**31 - 16, size, size + 16, rng.integers(-2**31, 2**31)]))


def mutate(data: bytes, rng: np.random.Generator) -> tuple[str, bytes]:
    """One mutant of ``data`` and a short description of its damage."""
    out = bytearray(data)
    positions = [t[0] for t in tags(data)]
    kind = rng.integers(4)
    if kind == 0:
        n = int(rng.integers(1, 9))
        where = rng.integers(0, len(out), n)
        for i in where:
            out[i] ^= int(rng.integers(1, 256))
        return f"flip {n} bytes", bytes(out)
    if kind == 1:
        pos = int(rng.choice(positions))
        field = int(rng.integers(4))
        value = _field_value(rng, pos, len(data))
        struct.pack_into(">I" if field == 1 else ">i", out, pos + 4 * field, value & 0xFFFFFFFF if field == 1 else value)
        return f"tag at {pos}: {_FIELDS[field]} = {value}", bytes(out)
    if kind == 2:
        cut = int(rng.integers(8, len(out)))
        return f"truncated to {cut}", bytes(out[:cut])
    start = int(rng.integers(0, len(out)))
    stop = min(len(out), start + int(rng.integers(1, 4096)))
    return f"bytes {start}..{stop} repeated", bytes(out[:stop] + out[start:])


def mutants(data: bytes, seed: int, count: int) -> Iterator[tuple[str, bytes]]:
    rng = np.random.default_rng(seed)
    for _ in range(count):
        yield mutate(data, rng)
