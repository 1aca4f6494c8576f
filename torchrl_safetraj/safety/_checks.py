"""Argument checks the safety components share (their messages name the component)."""

from __future__ import annotations


def check_count(owner: str, name: str, value: object, *, fix: str = "") -> int:
    """``value`` if it is an ``int >= 1`` (not a bool), else a ``ValueError`` naming ``owner``,
    ``name`` and ``value`` and ending with ``fix`` (e.g. ``"; pass horizon=10"``)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{owner}: {name} must be an int >= 1, got {value!r}{fix}.")
    return value
