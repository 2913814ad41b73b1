"""The auth room's cache: who a token is, remembered for half a second.

Authentication stays on every request; what is cached is the answer of the
key lookup, keyed on the token's sha256 (no token is kept). Revocation
(``megcal keys revoke``, in any process, on any host) is honoured once an
entry has aged out: within :data:`KEY_CACHE_SECONDS`. A refused token is not
remembered, so a key created a moment ago works at once, and a stream of
made-up tokens fills nothing.
"""

from __future__ import annotations

import time

from sqlalchemy import Engine

from .service import Principal, principal_by_digest, token_digest

# How long a key lookup is trusted (s): a revoked key is refused within this.
KEY_CACHE_SECONDS = 0.5

# More live keys than this at once is no lab's; past it the cache starts afresh.
MAX_ENTRIES = 10_000


class KeyCache:
    """Principals by token digest, each trusted for ``seconds`` after it was read from the database."""

    def __init__(self, seconds: float = KEY_CACHE_SECONDS) -> None:
        self.seconds = seconds
        self._entries: dict[str, tuple[float, Principal]] = {}

    def authenticate(self, engine: Engine, authorization: str | None) -> Principal:
        """Who an ``Authorization`` header's token is, reading the database only for a token not seen lately."""
        digest = token_digest(authorization)  # a malformed header is refused here, every time
        now = time.monotonic()
        hit = self._entries.get(digest)
        if hit is not None and now < hit[0]:
            return hit[1]
        with engine.connect() as connection:  # one indexed read, on the loop: see dependencies.get_database
            principal = principal_by_digest(connection, digest)
        if len(self._entries) >= MAX_ENTRIES:
            self._entries.clear()
        self._entries[digest] = (now + self.seconds, principal)
        return principal
