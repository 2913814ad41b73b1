"""The auth room's service: creating, listing, revoking and checking API keys."""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import Connection
from sqlalchemy.orm import Session

from ..db import utcnow
from ..exceptions import Conflict, NotFound, Unauthorized, Unprocessable
from . import repository
from .models import ApiKey
from .permissions import Role

TOKEN_PREFIX = "mgc_"
KEY_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._@-]{0,63}")  # fullmatch: "$" would let a final newline in


@dataclass(frozen=True)
class Principal:
    """Who is calling: the key's name (what the audit trail records) and its role."""

    name: str
    role: Role


@dataclass(frozen=True)
class KeyInfo:
    name: str
    role: Role
    created_at: datetime
    revoked_at: datetime | None


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def create_key(db: Session, *, name: str, role: Role) -> str:
    """Create a key and return its token; the token cannot be recovered later."""
    if not KEY_NAME.fullmatch(name):
        raise Unprocessable(f"key name {name!r} must be 1-64 letters, digits or . _ @ -, starting with a letter or digit")
    if repository.name_taken(db, name):
        raise Conflict(f"a key named {name!r} exists already (names stay taken after revocation); choose another name")
    token = TOKEN_PREFIX + secrets.token_urlsafe(32)
    db.add(ApiKey(name=name, role=role.value, token_sha256=hash_token(token)))
    db.commit()
    return token


def list_keys(db: Session) -> list[KeyInfo]:
    keys = repository.all_by_age(db)
    return [KeyInfo(k.name, Role(k.role), k.created_at, k.revoked_at) for k in keys]


def revoke_key(db: Session, name: str) -> None:
    key = repository.by_name(db, name)
    if key is None:
        raise NotFound(f"no key named {name!r}")
    if key.revoked_at is None:
        key.revoked_at = utcnow()
        db.commit()


def token_digest(authorization: str | None) -> str:
    """The sha256 of an ``Authorization: Bearer`` header's token; Unauthorized if there is none."""
    if not authorization:
        raise Unauthorized("this route needs an API key: send 'Authorization: Bearer <token>'")
    scheme, _, token = authorization.partition(" ")
    token = token.strip()
    if scheme.lower() != "bearer" or not token:
        raise Unauthorized("the Authorization header must be 'Bearer <token>'")
    return hash_token(token)


def principal_by_digest(db: Session | Connection, digest: str) -> Principal:
    """The principal of the live key whose token has this digest (:func:`token_digest`); Unauthorized if none."""
    row = repository.live_by_digest(db, digest)
    # The lookup is by hash already; the constant-time compare keeps it that way
    # should the query ever change to a prefix or name lookup.
    if row is None or not hmac.compare_digest(row.token_sha256, digest):
        raise Unauthorized("the API key is unknown or has been revoked")
    return Principal(row.name, Role(row.role))
