"""The FIF cage: every uploaded FIF file is read in a child process, under a memory and a time limit.

MNE's FIF reader trusts the file: a tag whose ``next`` points back at
itself sends it round forever, growing its memory by tens of MB/s. So the
API never opens an uploaded FIF itself. Each read (a recording PUT, a
session FIF POST, a device import) runs a module-level function in a child
forked from a fork server that has imported MNE once (tens of ms a child,
not the seconds of a fresh interpreter), with ``RLIMIT_AS`` at
``MEGCAL_FIF_PARSE_BYTES``. The child first walks the file's tag chain
(:func:`megcal_core.fif_check.check_tag_chain`), refusing a loop before MNE
sees it. The parent waits ``MEGCAL_FIF_PARSE_SECONDS`` plus the time to
read the file at :data:`MIN_READ_BYTES_PER_SECOND`, and kills the child at
the limit: a 422 "could not be read within N s / M MB".

A child writes what it converts into the upload's own spool directory (as a
:class:`~service.storage.BlobStore` rooted there); the uploads room's land
step (service/uploads.py) adopts the blobs into the real store only once the
child has succeeded, and removes the spool directory whatever happens. Spools are named after
their host and process (``fif-<host>.<pid>.*``), so that
:func:`sweep_spools` removes, at startup, those of a server that was killed.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import resource
import shutil
import socket
import tempfile
from dataclasses import dataclass
from pathlib import Path

from megcal_core.errors import SessionError
from megcal_core.fif_check import check_tag_chain

from .exceptions import ContentTooLarge, Problem, Unprocessable
from .settings import Settings
from .storage import BlobStore, full_disk_is_507, left_by_dead_writer

log = logging.getLogger("megcal.fif_cage")

# The slowest a child may read (and convert) an honest FIF on a loaded host;
# a 2 GB session file gets MEGCAL_FIF_PARSE_SECONDS + 256 s.
MIN_READ_BYTES_PER_SECOND = 8 * 2**20

SPOOL_PREFIX = "fif-"
# What the fork server imports once, so that each child starts warm: MNE's own
# modules by name, since its lazy attributes would import them in every child.
_PRELOAD = ["mne.io.fiff.raw", "mne._fiff.meas_info", "megcal_core.fif", "service.uploads", "service.devices.fif"]
_context = multiprocessing.get_context("forkserver")
_context.set_forkserver_preload(_PRELOAD)


@dataclass(frozen=True)
class CageLimits:
    """How long (s) and how much address space (bytes) one FIF read may take."""

    seconds: float
    address_space_bytes: int

    @classmethod
    def from_settings(cls, settings: Settings) -> CageLimits:
        return cls(settings.fif_parse_seconds, settings.fif_parse_bytes)

    def seconds_for(self, path: Path) -> float:
        return self.seconds + path.stat().st_size / MIN_READ_BYTES_PER_SECOND

    def refusal(self, what: str, seconds: float) -> Unprocessable:
        return Unprocessable(
            f"{what}: the FIF file could not be read within {seconds:.3g} s / {self.address_space_bytes // 2**20} MB "
            "(MEGCAL_FIF_PARSE_SECONDS, MEGCAL_FIF_PARSE_BYTES); it is damaged or not a FIF raw file"
        )


def spool_directory(store: BlobStore) -> Path:
    """A fresh private directory for one FIF upload, named after this host and process; a full
    disk is a 507, as for the store's own partial files."""
    prefix = f"{SPOOL_PREFIX}{socket.gethostname()}.{os.getpid()}."
    with full_disk_is_507():
        return Path(tempfile.mkdtemp(dir=store.tmp_dir, prefix=prefix))


def sweep_spools(store: BlobStore) -> int:
    """Remove the spool directories of servers that were killed (this host, pid gone) or older than a day."""
    removed = 0
    for path in store.tmp_dir.glob(f"{SPOOL_PREFIX}*"):
        parts = path.name.removeprefix(SPOOL_PREFIX).split(".")
        if left_by_dead_writer(path, ".".join(parts[:-2]), parts[-2] if len(parts) >= 3 else ""):
            shutil.rmtree(path, ignore_errors=True)
            removed += 1
    if removed:
        log.info("removed %d FIF spool(s) left by killed servers", removed)
    return removed


def run(limits: CageLimits, what: str, function, path: Path, *args, **kwargs):
    """``function(path, *args, **kwargs)`` in a caged child; its result, or its :class:`Problem` raised here.

    Blocking (it waits for the child): call it off the event loop.
    ``function`` must be a module-level function and its arguments and
    result picklable. Whatever the child raises that is not a
    :class:`Problem` is the file's fault, a 422 naming ``what``.
    """
    receiver, sender = _context.Pipe(duplex=False)
    child = _context.Process(
        target=_child_main, args=(sender, limits.address_space_bytes, what, function, path, args, kwargs), daemon=True
    )
    child.start()
    sender.close()
    seconds = limits.seconds_for(path)
    try:
        message = receiver.recv() if receiver.poll(seconds) else None
    except EOFError:  # the child died without a word: killed by the kernel, or crashed
        message = None
    finally:
        receiver.close()
        if child.is_alive():
            child.kill()
        child.join()
    if message is None or message[0] == "memory":
        log.info("%s: FIF read stopped at the cage's limit (%.3g s / %d B)", what, seconds, limits.address_space_bytes)
        raise limits.refusal(what, seconds)
    kind, *payload = message
    if kind == "problem":
        problem_type, detail, extra = payload
        raise problem_type(detail, **extra)
    return payload[0]


def check_converted_size(stored_bytes: int, shape: tuple[int, int], name: str, max_bytes: int) -> None:
    """Refuse, before any sample is copied, a FIF recording whose ``.npy`` would be over the upload cap.

    FIF data skips (``FIFF_DATA_SKIP``) count as samples: a few bytes of
    file can stand for 10^12 of them.
    """
    if stored_bytes > max_bytes:
        n_ch, n_times = shape
        raise ContentTooLarge(
            f"{name} would be stored as {stored_bytes} bytes ({n_ch} channels x {n_times} samples x 8 bytes, "
            f"data skips included), over MEGCAL_MAX_UPLOAD_BYTES ({max_bytes})"
        )


def _child_main(sender, address_space_bytes: int, what: str, function, path: Path, args: tuple, kwargs: dict) -> None:
    resource.setrlimit(resource.RLIMIT_AS, (address_space_bytes, address_space_bytes))
    try:
        check_tag_chain(path, name=what)
        message = ("ok", function(path, *args, **kwargs))
    except Problem as exc:
        message = ("problem", type(exc), exc.detail, exc.extra)
    except SessionError as exc:
        message = ("problem", Unprocessable, str(exc).replace(path.name, what), {})
    except MemoryError:
        message = ("memory",)
    except Exception as exc:  # MNE on a malformed file: ValueError, OSError, KeyError, struct.error, ...
        detail = f"{what} is not a readable FIF file ({type(exc).__name__}: {exc})"
        message = ("problem", Unprocessable, detail, {})
    try:
        sender.send(message)
    except MemoryError:
        sender.send(("memory",))
    finally:
        sender.close()
