"""respfit.study.spec and .graph: study files are checked before any work, with the
key named; the plan has one run per (problem, optimiser, seed), deterministic
optimisers once per problem, fairness runs paired with a reference run."""

from __future__ import annotations

from pathlib import Path

import pytest

from respfit.cli import main
from respfit.errors import InputError
from respfit.study import load_study, paired_seed, plan_runs, run_id
from respfit.study.graph import run_terms

PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"

GOOD = """
name = "t"
seeds = 2
budget = 100
[stopping]
stagnation_generations = 7
[[patients]]
name = "A"
phantom = { case = "A", scale = 0.35 }
[[optimizers]]
name = "adaptive-ea"
settings = { population_size = 10 }
[[optimizers]]
name = "random-search"
[[optimizers]]
name = "nelder-mead"
"""


def write(tmp_path, text, name="quick.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_a_good_file_is_read_with_its_defaults_and_stopping(tmp_path):
    spec = load_study(write(tmp_path, GOOD))
    assert spec.seeds == (0, 1) and spec.budget == 100 and spec.reference == "adaptive-ea"
    ea, rs, nm = spec.optimizers
    assert ea.settings == {"population_size": 10, "stagnation_generations": 7}  # stopping merged in
    assert "stagnation_generations" not in rs.settings  # random search has no such setting
    assert not ea.deterministic and nm.deterministic  # from the classes, not the names
    assert rs.needs_reference and nm.needs_reference and not ea.needs_reference  # the classes' declarations
    assert (rs.fair_fitness, rs.equal_evaluations, nm.fair_fitness, nm.equal_evaluations) == ("evolved", True, "evolved", False)
    assert spec.patients[0].phantom == {"case": "A", "scale": 0.35, "seed": 0}


@pytest.mark.parametrize("edit, key", [
    (lambda t: t.replace("population_size = 10", "population_size = 1"), "optimizers[0].settings.population_size"),
    (lambda t: t.replace("population_size = 10", "populaton_size = 10"), "optimizers[0].settings.populaton_size"),
    (lambda t: t.replace('name = "nelder-mead"', 'name = "nelder-meat"'), "optimizers[2].name"),
    (lambda t: t.replace("seeds = 2", "seedz = 2"), "seedz"),
    (lambda t: t.replace("budget = 100", "budget = 0"), "budget"),
    (lambda t: t.replace("budget = 100", ""), "budget"),
    (lambda t: t.replace("seeds = 2", "seeds = [1, 1]"), "seeds"),
    (lambda t: t.replace("stagnation_generations = 7", "stagnation_gens = 7"), "stopping.stagnation_gens"),
    (lambda t: t.replace('scale = 0.35 }', 'scale = 3.0 }'), "patients[0].phantom"),
    (lambda t: t.replace('scale = 0.35 }', 'scale = 0.35, colour = 1 }'), "patients[0].phantom.colour"),
    (lambda t: t.replace('name = "A"', 'name = "A"\nstates = ["phase03"]'), "patients[0].states"),
    (lambda t: t.replace('name = "A"', 'name = "A"\nstates = ["inhale"]'), "patients[0].states"),
    (lambda t: t.replace('name = "random-search"', 'name = "random-search"\nfair_fitness = "own"'),
     "optimizers[1].fair_fitness"),
    (lambda t: t + '[fairness]\nenabled = "yes"\n', "fairness.enabled"),
    (lambda t: t + '[fairness]\nreference = "random-search"\n', "fairness.reference"),
    (lambda t: t + '[fairness]\npairing = "nearest"\n', "fairness.pairing"),
    (lambda t: t.replace('phantom = { case = "A", scale = 0.35 }', 'bundle = "nowhere"'), "patients[0].bundle"),
    (lambda t: t.replace('[[optimizers]]\nname = "adaptive-ea"\nsettings = { population_size = 10 }\n', "")
     .replace("[stopping]\nstagnation_generations = 7\n", ""), "optimizers[0]"),
])
def test_a_bad_file_is_one_error_naming_the_file_and_key(tmp_path, edit, key):
    path = write(tmp_path, edit(GOOD))
    with pytest.raises(InputError) as err:
        load_study(path)
    assert str(err.value).startswith(f"quick.toml: {key}: "), str(err.value)


def test_unknown_keys_list_the_valid_ones(tmp_path):
    with pytest.raises(InputError, match=r"quick.toml: optimizers\[0\].setings: unknown key \(did you mean "
                                         r"'settings'\?\); valid keys are: name, label, settings, budget"):
        load_study(write(tmp_path, GOOD.replace("settings = {", "setings = {")))
    with pytest.raises(InputError, match="quick.toml: optimizers\\[0\\].settings.sigma: adaptive-ea has no setting "
                                         "'sigma'.*its settings are: population_size, "):
        load_study(write(tmp_path, GOOD.replace("population_size = 10", "sigma = 0.1")))


def test_a_bad_toml_file_and_a_missing_file_are_clear_errors(tmp_path):
    with pytest.raises(InputError, match="quick.toml: is not valid TOML"):
        load_study(write(tmp_path, "seeds = [1,"))
    with pytest.raises(InputError, match="no such study file"):
        load_study(tmp_path / "none.toml")


def test_the_command_refuses_a_bad_file_before_any_work(tmp_path, capsys):
    path = write(tmp_path, GOOD.replace("population_size = 10", "population_size = -3"))
    out = tmp_path / "out"
    assert main(["study", str(path), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "respfit study: error: quick.toml: optimizers[0].settings.population_size: " in err
    assert not out.exists()


def test_plan_one_run_per_problem_optimiser_seed_deterministic_once(tmp_path):
    spec = load_study(write(tmp_path, GOOD))
    tasks = plan_runs(spec, spec.patients[0], ["exhale"], tmp_path / "b", tmp_path / "study")
    assert [t.run_id for t in tasks] == [
        "A__exhale__adaptive-ea__s0", "A__exhale__adaptive-ea__s1",
        "A__exhale__random-search__s0", "A__exhale__random-search__s1",
        "A__exhale__nelder-mead__s0"]
    by = {t.run_id: t for t in tasks}
    # same-seed pairing; the deterministic run pairs with the first seed's
    assert by["A__exhale__random-search__s1"].reference == run_id("A", "exhale", "adaptive-ea", 1)
    assert by["A__exhale__nelder-mead__s0"].reference == run_id("A", "exhale", "adaptive-ea", 0)
    assert by["A__exhale__adaptive-ea__s1"].reference is None
    first = load_study(write(tmp_path, GOOD + '[fairness]\npairing = "first-seed"\n'))
    assert paired_seed(first, first.optimizers[1], 1) == 0


def test_run_terms_take_the_reference_runs_weights_and_evaluations(tmp_path):
    spec = load_study(write(tmp_path, GOOD))
    ea, rs, nm = spec.optimizers
    ref = {"weights_final": {"diaphragm": 0.4, "liver": 0.6}, "evaluations": 77}
    assert run_terms(ea, None) == (None, 100)
    assert run_terms(rs, ref) == ({"diaphragm": 0.4, "liver": 0.6}, 77)
    assert run_terms(nm, ref) == ({"diaphragm": 0.4, "liver": 0.6}, 100)


def test_fairness_can_be_switched_off(tmp_path):
    spec = load_study(write(tmp_path, GOOD + "[fairness]\nenabled = false\n"))
    assert not any(o.needs_reference for o in spec.optimizers)
    assert all(t.reference is None for t in plan_runs(spec, spec.patients[0], ["exhale"], tmp_path, tmp_path))


@pytest.mark.parametrize("name", ["vidal2012.toml", "quick.toml"])
def test_the_shipped_pipelines_are_valid(name):
    spec = load_study(PIPELINES / name)
    names = [o.name for o in spec.optimizers]
    assert names == ["adaptive-ea", "basic-ga", "random-search", "nelder-mead", "powell"]
    assert spec.reference == "adaptive-ea"
    assert [o.name for o in spec.optimizers if o.deterministic] == ["nelder-mead", "powell"]
    assert [o.name for o in spec.optimizers if o.needs_reference] == ["random-search", "nelder-mead", "powell"]
    assert spec.optimizer("basic-ga").fair_fitness == "plain"
    if name == "vidal2012.toml":
        assert [p.phantom["case"] for p in spec.patients] == list("ABCDE")
        assert all(p.phantom["scale"] == 1.0 and p.states is None for p in spec.patients)
        assert len(spec.seeds) == 15
        assert spec.optimizer("adaptive-ea").settings["population_size"] == 200


@pytest.mark.parametrize("plugin", ["nsga2", "cma"])
def test_a_study_may_name_an_installed_plugin_optimiser(tmp_path, plugin):
    from respfit.optimizers import available_optimizers

    if not any(i.name == plugin and i.status == "ok" for i in available_optimizers()):
        pytest.skip(f"the {plugin} plugin is not installed here")
    spec = load_study(write(tmp_path, GOOD + f'[[optimizers]]\nname = "{plugin}"\n'))
    opt = spec.optimizer(plugin)
    assert opt.fair_fitness == "own" or opt.needs_reference  # from its class, whichever it declares
    with pytest.raises(InputError, match=rf"quick.toml: optimizers\[3\].settings.no_such: {plugin} has no setting"):
        load_study(write(tmp_path, GOOD + f'[[optimizers]]\nname = "{plugin}"\nsettings = {{ no_such = 1 }}\n'))


def test_the_equal_budget_pipeline_names_the_plugins_without_fairness_terms():
    from respfit.optimizers import available_optimizers

    installed = {i.name for i in available_optimizers() if i.status == "ok"}
    if not {"cma", "nsga2"} <= installed:
        pytest.skip("the cma and nsga2 plugins are not installed (pip install ./plugins/respfit-cma ./plugins/respfit-pymoo)")
    spec = load_study(PIPELINES / "equal-budget.toml")
    assert [o.name for o in spec.optimizers] == ["adaptive-ea", "basic-ga", "cma", "nsga2"]
    assert not any(o.needs_reference for o in spec.optimizers) and len(spec.seeds) == 5
    assert all(o.budget == 20000 for o in spec.optimizers)


def test_a_refused_cluster_option_writes_nothing(tmp_path):
    from respfit.errors import InputError
    from respfit.study import run_study

    out = tmp_path / "study"
    with pytest.raises(InputError, match="a TLS address needs certificates"):
        run_study(PIPELINES / "quick.toml", out, scheduler="tls://127.0.0.1:1")
    with pytest.raises(InputError, match="--workers: only for the local cluster"):
        run_study(PIPELINES / "quick.toml", out, scheduler="tcp://127.0.0.1:1", workers=2)
    assert not out.exists()


LABELLED = GOOD.replace('[[optimizers]]\nname = "random-search"\n',
                        '[[optimizers]]\nname = "adaptive-ea"\nlabel = "ea-rank"\n'
                        'settings = { population_size = 10, stress_reference = "rank" }\n'
                        '[[optimizers]]\nname = "random-search"\n')


def test_one_optimiser_declared_twice_under_two_labels_is_two_methods(tmp_path):
    spec = load_study(write(tmp_path, LABELLED + '[fairness]\nreference = "ea-rank"\n'))
    ea, rank, rs, nm = spec.optimizers
    assert (ea.label, rank.label, rank.name) == ("adaptive-ea", "ea-rank", "adaptive-ea")
    assert rank.settings["stress_reference"] == "rank" and "stress_reference" not in ea.settings
    assert spec.reference == "ea-rank" and spec.optimizer("ea-rank") is rank
    tasks = plan_runs(spec, spec.patients[0], ["exhale"], tmp_path / "b", tmp_path / "s")
    ids = [t.run_id for t in tasks]
    assert len(set(ids)) == len(ids) and run_id("A", "exhale", "ea-rank", 1) in ids
    # the fairness runs pair with the reference method's runs, named by its label
    assert {t.reference for t in tasks if t.optimizer is rs} == {run_id("A", "exhale", "ea-rank", s) for s in (0, 1)}
    # a label is recorded in the spec only when given: a study without labels keeps its digest
    assert "label" in rank.to_dict() and "label" not in ea.to_dict()
    assert load_study(write(tmp_path, GOOD)).digest() == load_study(write(tmp_path, GOOD)).digest()


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace('label = "ea-rank"\n', ''), r"optimizers\[1\].name: 'adaptive-ea' is declared twice "
                                                      r"\(optimizers\[0\] too\); give each declaration"),
    (lambda t: t.replace('label = "ea-rank"', 'label = "adaptive-ea"'), r"optimizers\[1\].label: 'adaptive-ea' is "
                                                                         "declared twice"),
    (lambda t: t.replace('label = "ea-rank"', 'label = "ea__rank"'), r"optimizers\[1\].label: 'ea__rank': use "
                                                                      "letters"),
    (lambda t: t.replace('label = "ea-rank"', 'label = 3'), r"optimizers\[1\].label: expected a non-empty string"),
])
def test_a_bad_label_is_one_error_naming_it(tmp_path, edit, message):
    with pytest.raises(InputError, match="quick.toml: " + message):
        load_study(write(tmp_path, edit(LABELLED)))


@pytest.mark.parametrize("name, seeds, scale", [("stress-readings.toml", 5, 0.5), ("stress-readings-full.toml", 15, 1.0)])
def test_the_stress_reading_pipelines_list_the_adaptive_ea_once_per_reading(name, seeds, scale):
    from respfit.optimizers import available_optimizers
    from respfit.optimizers.evolutionary import STRESS_REFERENCES

    if not any(i.name == "cma" and i.status == "ok" for i in available_optimizers()):
        pytest.skip("the cma plugin is not installed (pip install ./plugins/respfit-cma)")
    spec = load_study(PIPELINES / name)
    readings = [o.settings.get("stress_reference") for o in spec.optimizers if o.name == "adaptive-ea"]
    assert readings == list(STRESS_REFERENCES)  # every reading, each under its own label
    assert [o.label for o in spec.optimizers] == [f"ea-{r}" for r in readings] + ["basic-ga", "cma"]
    assert not any(o.needs_reference for o in spec.optimizers) and len(spec.seeds) == seeds
    assert all(o.settings.get("population_size", 200) == 200 for o in spec.optimizers)
    assert {p.phantom["scale"] for p in spec.patients} == {scale}
