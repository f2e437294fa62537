"""The conformance suite of respfit.testing, run over every optimiser respfit registers."""

from __future__ import annotations

from respfit.optimizers import available_optimizers
from respfit.testing import parametrize_with_checks

BUILTINS = sorted(info.name for info in available_optimizers() if info.package == "respfit")


def test_the_builtins_are_registered():
    assert BUILTINS == ["adaptive-ea", "basic-ga", "nelder-mead", "powell", "random-search", "staged-cma"]


@parametrize_with_checks(BUILTINS)
def test_conformance(optimizer, check):
    check(optimizer)


@parametrize_with_checks([("adaptive-ea", {"population_size": 30}), ("nelder-mead", {"start": "random"})])
def test_conformance_other_settings(optimizer, check):
    check(optimizer)
