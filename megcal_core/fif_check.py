"""FIF tag chain, checked before MNE reads a file: the engine's guard against files that never end.

A FIF file is a chain of tags, each a 16-byte big-endian header (kind,
type, size, next) and ``size`` bytes of data. ``next`` is 0 when the next
tag follows at once, -1 at the end, and otherwise the byte position of the
next tag. A reader without a tag directory follows that chain from byte 0
(as :func:`mne.io.read_raw_fif` does): a ``next`` that points back at its
own tag or at any earlier byte sends it round forever, and a tag whose
``size`` runs past the end of the file is a truncated or forged file. This
module walks the chain the same way, with positions strictly increasing, so
the walk itself always ends, and refuses such a file with a plain message.
"""

from __future__ import annotations

import struct
from pathlib import Path

from .errors import SessionError

TAG_HEADER_BYTES = 16
_NEXT_SEQUENTIAL, _NEXT_NONE = 0, -1
_HEADER = struct.Struct(">iIii")  # kind, type, size, next: as FIF (and MNE) lay them out


def check_tag_chain(fname, *, name: str | None = None) -> int:
    """Walk a FIF file's chain of tags and refuse one that loops or overruns the file.

    Parameters
    ----------
    fname : path-like
        The FIF file.
    name : str | None
        How to call the file in error messages.

    Returns
    -------
    n_tags : int
        The tags in the chain.

    Raises
    ------
    SessionError
        When a tag's ``next`` repeats or goes back to an earlier position, a
        tag's size is negative or runs past the end of the file, or the
        chain stops inside a tag header.
    """
    path = Path(fname)
    name = name or path.name
    file_size = path.stat().st_size
    pos, n_tags = 0, 0
    with path.open("rb") as f:
        while pos < file_size:
            f.seek(pos)
            header = f.read(TAG_HEADER_BYTES)
            if len(header) < TAG_HEADER_BYTES:
                raise SessionError(
                    f"{name} is truncated: the tag at byte {pos} has {len(header)} of its {TAG_HEADER_BYTES} header bytes"
                )
            kind, _, size, next_ = _HEADER.unpack(header)
            n_tags += 1
            end = pos + TAG_HEADER_BYTES + size
            if size < 0 or end > file_size:
                raise SessionError(
                    f"{name} is truncated or damaged: tag {kind} at byte {pos} claims {size} bytes of data, "
                    f"but the file has {file_size - pos - TAG_HEADER_BYTES} after its header"
                )
            if next_ == _NEXT_NONE:
                break
            following = end if next_ == _NEXT_SEQUENTIAL else next_
            if following <= pos:
                raise SessionError(
                    f"{name} is damaged: tag {kind} at byte {pos} names byte {following} as the next tag, "
                    "which repeats or goes back in the file (a reader would loop forever); expected a later position"
                )
            pos = following
    return n_tags
