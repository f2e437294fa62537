"""Argument checks shared by the library's entry points (prepare, fit, demo, the
fitting problem): one rule and one message for each kind of value."""

from __future__ import annotations

import numpy as np

from .errors import InputError


def whole_number(name: str, value, *, low: int = 1) -> int:
    """``value`` as an int if it is a whole number (not a bool) >= ``low``, else an
    InputError naming ``name`` (the option as the user typed it, e.g. "--workers")."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise InputError(f"{name} must be a whole number >= {low}, got {value!r}")
    return int(value)
