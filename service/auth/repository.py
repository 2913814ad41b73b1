"""The auth room's queries: every read of the API keys table.

Plain functions of a session (or connection) returning rows, or None when
there is none; no HTTP, no commits: the service decides what they mean.
"""

from __future__ import annotations

from sqlalchemy import Connection, bindparam, select
from sqlalchemy.orm import Session

from .models import ApiKey

# Built once: every authenticated request runs it, and building a statement
# costs as much as executing it.
_KEY_BY_DIGEST = select(ApiKey.name, ApiKey.role, ApiKey.token_sha256).where(
    ApiKey.token_sha256 == bindparam("digest"), ApiKey.revoked_at.is_(None)
)


def by_name(db: Session, name: str) -> ApiKey | None:
    """The key of that name, revoked or not."""
    return db.scalar(select(ApiKey).where(ApiKey.name == name))


def name_taken(db: Session, name: str) -> bool:
    """Whether a key of that name exists (names stay taken after revocation)."""
    return db.scalar(select(ApiKey.id).where(ApiKey.name == name)) is not None


def all_by_age(db: Session) -> list[ApiKey]:
    """Every key, oldest first."""
    return list(db.scalars(select(ApiKey).order_by(ApiKey.created_at, ApiKey.id)))


def live_by_digest(db: Session | Connection, digest: str):
    """The name, role and digest of the unrevoked key with that token digest, or None."""
    return db.execute(_KEY_BY_DIGEST, {"digest": digest}).first()
