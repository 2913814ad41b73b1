"""The calibrations room's cache: the active version's bytes and ETag in memory, checked against the database.

What a pipeline polls is the active representation, a pure function of the
device's active version (versions are immutable). So each process keeps, per
device, the representation it last served and the version it is of, and
asks the database which version is active at most every
:data:`CHECK_SECONDS`: a primary-key read of ``devices.active_version``, the
pointer every activation moves under the device's row lock. An activation
made in any process, by any host, is served everywhere within that time; an
activation made in this process clears the entry at once.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from sqlalchemy import Engine

from . import repository, service

# How often a process re-reads a device's active pointer (s): the bound on
# how long after an activation elsewhere it may still serve the previous version.
CHECK_SECONDS = 0.1


@dataclass
class _Entry:
    checked: float  # time.monotonic() of the last read of the pointer
    representation: service.Representation


class ActiveCache:
    """The active representation of each device read lately, keyed on the database's pointer."""

    def __init__(self, check_seconds: float = CHECK_SECONDS) -> None:
        self.check_seconds = check_seconds
        self._entries: dict[str, _Entry] = {}

    def active(self, engine: Engine, device_id: str) -> service.Representation:
        """:func:`service.active`, from memory while the pointer has not moved; NotFound as it raises."""
        now = time.monotonic()
        entry = self._entries.get(device_id)
        if entry is not None and now - entry.checked < self.check_seconds:
            return entry.representation
        with engine.connect() as connection:  # indexed reads on the loop: see dependencies.get_database
            if entry is not None and repository.active_pointer(connection, device_id) == entry.representation.version:
                entry.checked = now
                return entry.representation
            representation = service.active(connection, device_id)
        # Its own version, read with its bytes: a pointer that moves meanwhile is seen at the next check.
        self._entries[device_id] = _Entry(now, representation)
        return representation

    def forget(self, device_id: str) -> None:
        """This process moved the device's pointer: read it afresh at the next request."""
        self._entries.pop(device_id, None)
