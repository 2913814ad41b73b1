"""Up-front argument checks with plain messages, after MNE-Python's ``_check_option`` and ``_validate_type``.

Room of the house: the engine's doorway. Every public function checks its
arguments with these before it does any work, so a wrong keyword fails in
microseconds rather than after a lock-in of many seconds.
"""

from __future__ import annotations

from collections.abc import Sequence


def _alternatives(allowed: Sequence) -> str:
    """``'a'``, ``'a' or 'b'``, ``'a', 'b' or 'c'``."""
    quoted = [repr(a) for a in allowed]
    return quoted[0] if len(quoted) == 1 else ", ".join(quoted[:-1]) + " or " + quoted[-1]


def _check_option(name: str, value, allowed: Sequence):
    """Return ``value`` if it is one of ``allowed``, else raise ``ValueError`` naming both.

    >>> _check_option("method", "lm", ("lm", "simplex"))
    'lm'
    """
    if value not in allowed:
        raise ValueError(f"{name} must be {_alternatives(allowed)}; got {value!r}")
    return value


def _validate_type(value, types, name: str, what: str):
    """Return ``value`` if it is an instance of ``types``, else raise ``TypeError``.

    ``what`` says in words what was expected, e.g. ``"a Device"``.
    """
    if not isinstance(value, types):
        raise TypeError(f"{name} must be {what}; got {type(value).__name__}")
    return value
