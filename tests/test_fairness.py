"""respfit.fairness: the comparison's terms follow what an optimiser declares."""

from __future__ import annotations

import pytest

from respfit.errors import InputError
from respfit.fairness import fair_terms
from respfit.optimizers import get_optimizer_class
from respfit.optimizers.evolutionary import BasicGA

REFERENCE = [
    {"weights_final": {"diaphragm": 0.2, "liver": 0.8}, "evaluations": 1000},
    {"weights_final": {"diaphragm": 0.4, "liver": 0.6}, "evaluations": 1501},
]


def test_the_source_baselines_get_the_evolved_weights_and_random_search_the_evaluations():
    for name in ("nelder-mead", "powell", "random-search"):
        terms = fair_terms(get_optimizer_class(name), REFERENCE)
        assert terms.weights == pytest.approx({"diaphragm": 0.3, "liver": 0.7})
        assert terms.budget == (1250 if name == "random-search" else None)  # mean, rounded half to even
        assert name in terms.reason and "evolved weights" in terms.reason


def test_the_basic_ga_and_adaptive_or_multi_objective_optimisers_keep_their_own_fitness():
    ga = fair_terms(get_optimizer_class("basic-ga"), REFERENCE)
    assert ga.weights is None and ga.budget is None and "plain fitness" in ga.reason
    ea = fair_terms(get_optimizer_class("adaptive-ea"), REFERENCE)
    assert ea == type(ea)(None, None, "adaptive-ea evolves its own weights")

    class Front(BasicGA):
        name = "front"
        multi_objective = True

    assert fair_terms(Front, REFERENCE).weights is None


def test_a_plugin_declaring_equal_evaluations_gets_them_whatever_its_name():
    class Sampler(BasicGA):
        name = "my-sampler"
        fair_fitness = "evolved"
        equal_evaluations = True

    terms = fair_terms(Sampler, REFERENCE)
    assert terms.budget == 1250 and terms.weights is not None


def test_a_reference_without_weights_is_refused():
    with pytest.raises(InputError, match="no final weights"):
        fair_terms(get_optimizer_class("powell"), [{"weights_final": None, "evaluations": 10}])
    with pytest.raises(InputError, match="no reference runs"):
        fair_terms(get_optimizer_class("powell"), [])


def test_each_built_in_declares_the_terms_of_the_source_comparison():
    from respfit.fairness import declared_terms
    from respfit.optimizers import get_optimizer_class

    got = {n: declared_terms(get_optimizer_class(n))
           for n in ("adaptive-ea", "basic-ga", "random-search", "nelder-mead", "powell")}
    assert got == {"adaptive-ea": ("own", False), "basic-ga": ("plain", False), "random-search": ("evolved", True),
                   "nelder-mead": ("evolved", False), "powell": ("evolved", False)}
