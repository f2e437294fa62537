"""The one way respfit checks an argument: whole numbers, numbers in an interval,
booleans, choices and known keys (with the closest valid name as a hint).

Every check takes the argument's name as the user wrote it (``--workers``,
``alpha``, ``study.toml: problem.alpha``), returns the value converted to its plain
Python type, and otherwise raises ``error`` (an :class:`~respfit.errors.InputError`
unless the caller names another :class:`~respfit.errors.RespfitError` class) with one
message shape: ``NAME: expected WHAT, got VALUE``, then what to do where that is not
obvious. Booleans are never numbers, NaN is never in an interval.
"""

from __future__ import annotations

import difflib
import math
import numbers
from typing import Iterable, Sequence

from .errors import InputError

__all__ = ["whole_number", "number", "boolean", "choice", "known_keys", "did_you_mean", "interval_text",
           "is_number", "is_whole_number"]


def is_number(value) -> bool:
    """A real number (numpy scalars included), not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, _np_bool()))


def is_whole_number(value) -> bool:
    """An integer (numpy integers included), not a bool."""
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, _np_bool()))


def _np_bool():
    import numpy as np

    return np.bool_


def interval_text(low=None, high=None, *, low_open: bool = False, high_open: bool = False) -> str:
    """``[0, 1]``, ``(0, 50]``, ``>= 1``, ``> 0``, ``<= 5`` or ``any number``."""
    if low is None and high is None:
        return "any number"
    if high is None:
        return f"{'>' if low_open else '>='} {low:g}"
    if low is None:
        return f"{'<' if high_open else '<='} {high:g}"
    return f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"


def _suffix(meaning: str) -> str:
    return f" ({meaning})" if meaning else ""


def whole_number(name: str, value, *, low: int | None = 1, high: int | None = None, meaning: str = "",
                 error: type[Exception] = InputError) -> int:
    """``value`` as an int if it is a whole number (not a bool) in ``[low, high]``."""
    if not is_whole_number(value) or (low is not None and value < low) or (high is not None and value > high):
        where = interval_text(low, high)
        what = "a whole number" if low is None and high is None else \
            f"a whole number {'in ' if where[0] in '[(' else ''}{where}"
        raise error(f"{name}: expected {what}{_suffix(meaning)}, got {value!r}")
    return int(value)


def number(name: str, value, *, low: float | None = None, high: float | None = None, low_open: bool = False,
           high_open: bool = False, meaning: str = "", error: type[Exception] = InputError) -> float:
    """``value`` as a float if it is a finite real number (not a bool) in the interval
    ``low .. high`` (each end closed unless ``low_open`` / ``high_open``; None: open-ended)."""
    ok = is_number(value) and math.isfinite(float(value))
    if ok:
        v = float(value)
        ok = not ((low is not None and (v < low or (low_open and v == low)))
                  or (high is not None and (v > high or (high_open and v == high))))
    if not ok:
        where = interval_text(low, high, low_open=low_open, high_open=high_open)
        what = "a finite number" if where == "any number" else f"a number {'in ' if where[0] in '[(' else ''}{where}"
        raise error(f"{name}: expected {what}{_suffix(meaning)}, got {value!r}")
    return float(value)


def boolean(name: str, value, *, error: type[Exception] = InputError) -> bool:
    """``value`` if it is True or False (numpy's bool included)."""
    if not isinstance(value, (bool, _np_bool())):
        raise error(f"{name}: expected true or false, got {value!r}")
    return bool(value)


def did_you_mean(name, valid: Iterable[str]) -> str:
    """`` (did you mean 'x'?)`` for the valid name closest to ``name``, or ``""``."""
    close = difflib.get_close_matches(str(name), [str(v) for v in valid], n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def choice(name: str, value, choices: Sequence, *, error: type[Exception] = InputError):
    """``value`` if it is one of ``choices``; else the error lists them (and the closest)."""
    if value not in choices:
        raise error(f"{name}: got {value!r}{did_you_mean(value, choices) if isinstance(value, str) else ''}; "
                    f"expected one of {', '.join(map(str, choices))}")
    return value


def known_keys(name: str, given: Iterable[str], valid: Sequence[str], *, what: str = "key",
               error: type[Exception] = InputError) -> None:
    """Every key of ``given`` is one of ``valid``; else one error naming the first unknown
    key, the closest valid one and every valid one: ``NAME: unknown WHAT 'x' (did you
    mean 'y'?); valid WHATs: a, b``."""
    for key in given:
        if key not in valid:
            raise error(f"{name}: unknown {what} {key!r}{did_you_mean(key, valid)}; "
                        f"valid {what}s: {', '.join(valid) if valid else '(none)'}")
