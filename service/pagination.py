"""Opaque cursors for keyset pagination, newest first, and the page a service hands its router."""

from __future__ import annotations

import base64
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Generic, TypeVar

from .exceptions import BadRequest

T = TypeVar("T")


@dataclass(frozen=True)
class Page(Generic[T]):
    """One page of domain objects; ``next`` is the cursor of the following page, None on the last."""

    items: Sequence[T]
    next: str | None


def page_of(rows: Sequence, limit: int, key: Callable[[object], int], wrap: Callable = lambda row: row) -> Page:
    """The page of ``rows``, fetched one more than ``limit``: whether that one exists says whether a next page does."""
    items = [wrap(row) for row in rows[:limit]]
    return Page(items, encode_cursor(key(rows[limit - 1])) if len(rows) > limit else None)


def encode_cursor(before: int) -> str:
    return base64.urlsafe_b64encode(json.dumps({"before": before}).encode()).decode().rstrip("=")


def decode_cursor(cursor: str | None) -> int | None:
    """The key the next page starts below, or None for the first page."""
    if cursor is None:
        return None
    try:
        value = json.loads(base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)))["before"]
    except (ValueError, KeyError, TypeError):
        value = None
    # a bool is an int to Python, and the database's keys are signed 64-bit
    if type(value) is not int or not 0 <= value < 2**63:
        raise BadRequest("cursor is not one this API issued; pass the 'next' value of the previous page unchanged")
    return value
