"""FIF and MNE-Python: devices from ``info["chs"]``.

MNE is imported lazily, inside each function, so that nothing pays for it
unless FIF is in use. Positions and frames in ``info["chs"][i]["loc"]`` are
in MNE's device frame, metres: ``loc[0:3]`` is the position and ``loc[3:6]``,
``loc[6:9]``, ``loc[9:12]`` are ``ex``, ``ey``, ``ez``.
"""

from __future__ import annotations

import numpy as np

from .contract import COIL_TYPES, Channel, Device

CANONICAL_SYSTEMS = ("neuromag", "ctf151", "ctf275")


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
        One channel per MEG channel, in ``info`` order, with MNE's coil type
        and the full frame from ``loc``. Reference channels and channels
        whose coil type megcal does not model are left out.
    """
    import mne

    picks = mne.pick_types(info, meg=True, ref_meg=False, exclude=())
    channels = []
    for i in picks:
        ch = info["chs"][i]
        coil_type = int(ch["coil_type"])
        if coil_type not in COIL_TYPES:
            continue
        loc = np.asarray(ch["loc"], float)
        ex, ey, ez = _orthonormal([loc[3:6], loc[6:9], loc[9:12]])
        channels.append(
            Channel(name=ch["ch_name"], position=tuple(loc[:3]), ex=tuple(ex), ey=tuple(ey), ez=tuple(ez), coil_type=coil_type)
        )
    if not channels:
        raise ValueError("the file holds no MEG channels of a coil type megcal models")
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
