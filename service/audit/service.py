"""The audit room's service: writing and reading the audit trail."""

from __future__ import annotations

import threading
import time

from sqlalchemy.orm import Session

from ..pagination import Page, decode_cursor, page_of
from . import repository
from .models import AuditRecord


def record(
    db: Session,
    *,
    actor: str,
    action: str,
    device: str | None = None,
    subject: str | None = None,
    reason: str | None = None,
    details: dict | None = None,
) -> None:
    """Add a record to the caller's transaction; it lands when the caller commits.

    A string longer than its column (a refused request's 300-character id)
    is cut to fit, ending in :data:`TRUNCATED`: PostgreSQL would refuse it.
    """
    db.add(
        AuditRecord(
            actor=_fit("actor", actor), action=_fit("action", action), device=_fit("device", device),
            subject=_fit("subject", subject), reason=reason, details=details,
        )
    )


TRUNCATED = "\u2026"  # what ends a value cut to fit its column


def _fit(column: str, value: str | None) -> str | None:
    length = AuditRecord.__table__.c[column].type.length
    if value is None or len(value) <= length:
        return value
    return value[: length - len(TRUNCATED)] + TRUNCATED


class FailedAuthThrottle:
    """At most one audit record of failed authentication per client address per ``window`` seconds.

    A flood of bad tokens must not become a flood of database writes; the
    failures left unrecorded are counted into the client's next record.
    """

    def __init__(self, window: float, max_clients: int = 10_000) -> None:
        self.window = window
        self.max_clients = max_clients
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def admit(self, client: str) -> bool:
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(client, -self.window) < self.window:
                self._suppressed[client] = self._suppressed.get(client, 0) + 1
                return False
            if len(self._last) >= self.max_clients:  # forget the oldest half rather than grow without bound
                for key in sorted(self._last, key=self._last.get)[: self.max_clients // 2]:
                    self._last.pop(key)
            self._last[client] = now
            return True

    def take_suppressed(self, client: str) -> int:
        with self._lock:
            return self._suppressed.pop(client, 0)


def trail(db: Session, *, action: str | None, cursor: str | None, limit: int) -> Page[AuditRecord]:
    """Every record, newest first, optionally of one action (e.g. ``auth.failed``)."""
    return _page(db, cursor=cursor, limit=limit, action=action)


def device_trail(db: Session, device: str, *, cursor: str | None, limit: int) -> Page[AuditRecord]:
    return _page(db, cursor=cursor, limit=limit, device=device)


def _page(db: Session, *, cursor: str | None, limit: int, action: str | None = None, device: str | None = None) -> Page[AuditRecord]:
    # One record more than the page: whether it exists says whether there is a next page.
    rows = repository.newest_first(db, action=action, device=device, before=decode_cursor(cursor), limit=limit + 1)
    return page_of(rows, limit, key=lambda row: row.id)
