"""Devices from FIF: a file's ``info["chs"]`` made into a device.

The body is spooled like a FIF recording (see :mod:`service.sessions.fif`)
and only its measurement info is read (:func:`mne.io.read_info`), never
its samples.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from pathlib import Path

from pydantic import ValidationError

from megcal_core.contract import Device
from megcal_core.fif import device_from_info

from .. import fif_cage
from ..errors import Unprocessable
from ..sessions import fif as fif_uploads
from ..storage import BlobStore


async def receive_device(
    body: AsyncIterator[bytes],
    store: BlobStore,
    *,
    device_id: str,
    name: str,
    max_bytes: int,
    content_length: int | None,
    limits: fif_cage.CageLimits,
) -> Device:
    """Spool a FIF body and build the nominal device of its MEG channels."""
    path, _, _ = await fif_uploads.spool(
        body, store, max_bytes=max_bytes, content_length=content_length, repr_digest=None, name="the device file"
    )
    try:
        from starlette.concurrency import run_in_threadpool

        return await run_in_threadpool(fif_cage.run, limits, "the device file", _device, path, device_id, name)
    finally:
        fif_uploads.discard(path)


def _device(path: Path, device_id: str, name: str) -> Device:
    import mne

    try:
        info = mne.io.read_info(path, verbose="error")
    except Exception as exc:  # malformed FIF: MNE raises many kinds
        raise Unprocessable(f"the device file is not a readable FIF file: {exc}") from None
    try:
        return device_from_info(info, device_id, name=name)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'device'}: {e['msg']}" for e in exc.errors())
        raise Unprocessable(f"the device built from the file is not valid: {problems}") from None
    except ValueError as exc:
        raise Unprocessable(str(exc)) from None
