"""Argument checks, written once: every constructor and config of the library validates with these.

Each check returns the value in its canonical type (``int``, ``float``, a tuple of floats) or
raises a ``ValueError`` that names the argument, the expected value and what was given, so
bad input stops at construction with a message like
``"num_features must be an integer >= 1, got 0."``. Booleans are never accepted as numbers.

Examples:
    >>> from sdec_trl.checks import check_int, check_real
    >>> check_int("horizon", 200)
    200
    >>> check_real("alpha", 0.5, low=0.0, high=1.0, high_open=True)
    0.5
    >>> check_real("tau", 0.0, low=0.0, high=1.0, low_open=True)
    Traceback (most recent call last):
    ...
    ValueError: tau must lie in (0, 1], got 0.0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

__all__ = [
    "check_int",
    "check_nonnegative",
    "check_positive",
    "check_positive_sequence",
    "check_real",
]


def _is_real(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def check_int(name: str, value, minimum: int = 1, *, optional: bool = False) -> int | None:
    """``value`` as an ``int >= minimum`` (``None`` passes when ``optional``)."""
    if optional and value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        suffix = " or None" if optional else ""
        raise ValueError(f"{name} must be an integer >= {minimum}{suffix}, got {value!r}.")
    return int(value)


def check_real(
    name: str,
    value,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
) -> float:
    """``value`` as a finite ``float`` in the interval given by ``low`` / ``high``.

    With both bounds the message reads ``"must lie in [low, high)"`` (brackets by openness);
    with one, ``"must be a finite number > low"`` (or ``>=``, ``<``, ``<=``).
    """
    ok = _is_real(value) and math.isfinite(value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if ok:
        return float(value)
    if low is not None and high is not None:
        expected = f"lie in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    elif low is not None:
        expected = f"be a finite number {'>' if low_open else '>='} {low:g}"
    elif high is not None:
        expected = f"be a finite number {'<' if high_open else '<='} {high:g}"
    else:
        expected = "be a finite number"
    raise ValueError(f"{name} must {expected}, got {value!r}.")


def check_positive(name: str, value) -> float:
    """``value`` as a finite ``float > 0``."""
    return check_real(name, value, low=0.0, low_open=True)


def check_nonnegative(name: str, value) -> float:
    """``value`` as a finite ``float >= 0``."""
    return check_real(name, value, low=0.0)


def check_positive_sequence(
    name: str, values, length: int | None = None, *, what: str = ""
) -> tuple[float, ...]:
    """``values`` as a non-empty tuple of finite positive floats (``length`` of them if given).

    ``what`` completes the message (e.g. ``", one per coordinate of obs(f(s, a))"``).
    """
    ok = (
        isinstance(values, Sequence)
        and not isinstance(values, str)
        and len(values) > 0
        and (length is None or len(values) == length)
        and all(_is_real(v) and math.isfinite(v) and v > 0 for v in values)
    )
    if not ok:
        count = "" if length is None else f"{length} "
        raise ValueError(f"{name} must be {count}positive finite numbers{what}, got {values!r}.")
    return tuple(float(v) for v in values)
