"""One validator per idea, one message style: ``<where>: <name> <what was expected>, got <value>``.

Every public function checks its arguments up front with these, so that a bad value
is reported where it was given, with the accepted values, before any work starts.
"""
from __future__ import annotations

import difflib
import math
import numbers

__all__ = ["check_option", "check_type", "check_number", "suggest"]


def _prefix(where: str) -> str:
    return f"{where}: " if where else ""


def suggest(word, options) -> str:
    """`` (did you mean 'x'?)`` for the closest of ``options``, or ''."""
    close = difflib.get_close_matches(str(word), [str(o) for o in options], n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def check_option(name: str, value, allowed, where: str = ""):
    """``value`` if it is one of ``allowed``; else ``ValueError: <where>: <name> must be one of ..., got ...``."""
    allowed = tuple(allowed)
    if value not in allowed:
        options = ", ".join(repr(a) for a in allowed)
        raise ValueError(f"{_prefix(where)}{name} must be one of {options}, got {value!r}{suggest(value, allowed)}")
    return value


def check_type(name: str, value, types, expected: str, where: str = ""):
    """``value`` if it is an instance of ``types``; else ``TypeError`` naming what was expected."""
    if not isinstance(value, types):
        raise TypeError(f"{_prefix(where)}{name} must be {expected}, got {type(value).__name__}")
    return value


def check_number(name: str, value, *, minimum=None, maximum=None, exclusive_minimum: bool = False,
                 integer: bool = False, where: str = "") -> float:
    """A finite real number (an int if ``integer``) within the given bounds, or ``ValueError``.

    Overflow in a parameter (``1e300`` squared, say) is the caller's business; this
    refuses NaN, infinities, booleans and non-numbers.
    """
    kind = "an integer" if integer else "a finite number"
    ok_type = isinstance(value, numbers.Integral if integer else numbers.Real) and not isinstance(value, bool)
    if not ok_type or (not integer and not math.isfinite(float(value))):
        raise ValueError(f"{_prefix(where)}{name} must be {kind}, got {value!r}")
    bounds = []
    if minimum is not None:
        bounds.append(f"{'>' if exclusive_minimum else '>='} {minimum:g}")
    if maximum is not None:
        bounds.append(f"<= {maximum:g}")
    low = minimum is not None and (value <= minimum if exclusive_minimum else value < minimum)
    high = maximum is not None and value > maximum
    if low or high:
        raise ValueError(f"{_prefix(where)}{name} must be {kind} {' and '.join(bounds)}, got {value!r}")
    return int(value) if integer else float(value)
