"""The devices room, from FIF: a file's ``info["chs"]`` made into a device.

The body is spooled by the uploads room (service/uploads.py) like a FIF
recording, and only its measurement info is read (:func:`mne.io.read_info`),
never its samples: in the FIF cage's child (service/fif_cage.py), like every
uploaded FIF.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import ValidationError

from megcal_core.contract import Device
from megcal_core.fif import device_from_info

from ..exceptions import Unprocessable, unprocessable


def device_from_file(path: Path, device_id: str, name: str) -> Device:
    """The nominal device of a FIF file's MEG channels; a 422 naming what is wrong with the file."""
    import mne

    try:
        info = mne.io.read_info(path, verbose="error")
    except Exception as exc:  # malformed FIF: MNE raises many kinds
        raise Unprocessable(f"the device file is not a readable FIF file: {exc}") from None
    try:
        return device_from_info(info, device_id, name=name)
    except ValidationError as exc:
        raise Unprocessable(f"the device built from the file is not valid: {unprocessable(exc.errors()).detail}") from None
    except ValueError as exc:
        raise Unprocessable(str(exc)) from None
