"""The engine's exceptions: what the caller did wrong, and what the data cannot support.

Room of the house: the engine's exceptions.
"""

from __future__ import annotations


class SessionError(ValueError):
    """A session, recording or design that cannot be used, and why."""
