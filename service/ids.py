"""Generated identifiers: nothing a client sends ever names a file or a row key."""

from __future__ import annotations

import uuid


def new_id(prefix: str) -> str:
    """A random identifier such as ``ses_1f0c...``, safe in URLs and file names."""
    return f"{prefix}_{uuid.uuid4().hex}"
