"""Argument checks shared by the factories and the config (one message format everywhere)."""

from __future__ import annotations

from collections.abc import Iterable


def reject_unknown(
    given: Iterable[str], valid: Iterable[str], *, what: str, where: str | None = None
) -> None:
    """Raises ``ValueError`` naming every key of ``given`` that is not in ``valid``.

    Args:
        given: the keys passed.
        valid: the accepted keys, listed in the message in this order.
        what: what the keys are, e.g. ``"cart-pole parameter"``.
        where: where they came from (a file name), if anywhere.

    Examples:
        >>> reject_unknown(["mass"], ["mass", "length"], what="parameter")
        >>> reject_unknown(["size"], ["mass", "length"], what="parameter")
        Traceback (most recent call last):
        ...
        ValueError: Unknown parameter(s) size; valid ones are: mass, length.
    """
    valid = list(valid)
    unknown = sorted(set(given) - set(valid))
    if unknown:
        head = f"Unknown {what}" if where is None else f"{where} has unknown {what}"
        raise ValueError(f"{head}(s) {', '.join(unknown)}; valid ones are: {', '.join(valid)}.")
