"""respfit: segmented CT to a patient-specific breathing model.

The public API is short; each name is imported on first use so that
``import respfit`` stays fast.

- :func:`prepare` turns label volumes into a patient bundle; :func:`load_patient`
  reads and validates one.
- :func:`respfit.fit.fit` fits the respiration model to a bundle's states: the
  problem's :class:`ProblemOptions`, an optimiser, a :class:`FitPlan` of the runs.
- :func:`respfit.export.export` writes a fit's motion as displacement fields, glTF and
  ParaView files.
- :func:`optimize` runs any registered optimiser on a Python objective.
"""

from __future__ import annotations

import importlib

from ._version import __version__
from .errors import BundleError, InputError, RespfitError, SettingsError

_LAZY = {
    "load_patient": "respfit.patient",
    "Patient": "respfit.patient",
    "prepare": "respfit.prepare",
    "FitPlan": "respfit.fit",
    "ProblemOptions": "respfit.problem",
    "optimize": "respfit.optimizers",
}

__all__ = ["__version__", "RespfitError", "InputError", "BundleError", "SettingsError", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'respfit' has no attribute {name!r}")
