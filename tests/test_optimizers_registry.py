"""The entry-point registry and `respfit optimizers`: built-ins, broken, invalid and
conflicting plugins (real distributions on sys.path, found by importlib.metadata)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from respfit.cli import main
from respfit.errors import SettingsError
from respfit.optimizers import available_optimizers, get_optimizer, optimize

GOOD_PLUGIN = '''
import numpy as np
from respfit.optimizers import Optimizer, Setting


class Coordinate(Optimizer):
    """Tiny plugin: random coordinate steps around the best point."""
    name = "coordinate"
    summary = "random coordinate steps around the best point"
    settings_table = (Setting("step", float, 0.2, "step as a fraction of the range", low=0.0, low_open=True),)

    def _setup(self):
        self._x = self.rng.random(self.dim)

    def _ask(self, max_n):
        m = min(8, max_n or 8)
        U = np.repeat(self._x[None], m, axis=0)
        i = self.rng.integers(0, self.dim, m)
        U[np.arange(m), i] += self.rng.normal(0, self.settings["step"], m)
        return np.clip(U, 0, 1)

    def _tell(self, U, F, fitness):
        if self.best is not None:
            self._x = self._best_u.copy()


class Misnamed(Coordinate):
    name = "something-else"


class BadFairness(Coordinate):
    name = "bad-fairness"
    fair_fitness = "adaptive"


class BadEqual(Coordinate):
    name = "bad-equal"
    equal_evaluations = "yes"


class NoFront(Coordinate):
    name = "no-front"
    multi_objective = True
'''


def _fake_distribution(root: Path, name: str, entry_points: dict[str, str], modules: dict[str, str] = {}) -> None:
    info = root / f"{name}-1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n")
    lines = "\n".join(f"{k} = {v}" for k, v in entry_points.items())
    (info / "entry_points.txt").write_text(f"[respfit.optimizers]\n{lines}\n")
    for mod, text in modules.items():
        (root / f"{mod}.py").write_text(textwrap.dedent(text))


@pytest.fixture
def plugins_on_path(tmp_path, monkeypatch):
    _fake_distribution(tmp_path, "good-plugin", {"coordinate": "goodplug:Coordinate",
                                                 "misnamed": "goodplug:Misnamed",
                                                 "bad-fairness": "goodplug:BadFairness",
                                                 "bad-equal": "goodplug:BadEqual",
                                                 "no-front": "goodplug:NoFront"}, {"goodplug": GOOD_PLUGIN})
    _fake_distribution(tmp_path, "broken-plugin", {"broken-one": "no_such_module_xyz:Thing",
                                                   "not-an-optimizer": "json:JSONDecoder"})
    _fake_distribution(tmp_path, "squatter", {"random-search": "goodplug:Coordinate"})
    monkeypatch.syspath_prepend(str(tmp_path))
    available_optimizers(refresh=True)
    yield tmp_path
    monkeypatch.undo()
    available_optimizers(refresh=True)


def test_builtins_are_found_through_the_entry_point_group():
    infos = {i.name: i for i in available_optimizers(refresh=True)}
    for name in ("adaptive-ea", "basic-ga", "random-search", "nelder-mead", "powell"):
        assert infos[name].status == "ok" and infos[name].package == "respfit"
        assert infos[name].cls.name == name and infos[name].summary
    assert infos["adaptive-ea"].capabilities == {"batch": True, "deterministic": False, "multi_objective": False,
                                                 "adaptive_fitness": True}
    with pytest.raises(SettingsError, match="did you mean 'powell'"):
        get_optimizer("powel")


def test_broken_invalid_and_conflicting_plugins_are_listed_and_never_break_the_others(plugins_on_path):
    infos = available_optimizers()
    by = {}
    for i in infos:
        by.setdefault(i.name, []).append(i)
    assert by["coordinate"][0].status == "ok" and by["coordinate"][0].package == "good-plugin"
    broken = by["broken-one"][0]
    assert broken.status == "broken" and "no_such_module_xyz" in broken.reason and broken.package == "broken-plugin"
    bad = by["not-an-optimizer"][0]
    assert bad.status == "invalid" and "not a subclass of respfit.optimizers.Optimizer" in bad.reason
    assert by["misnamed"][0].status == "invalid" and "'something-else'" in by["misnamed"][0].reason
    assert by["bad-fairness"][0].status == "invalid" and "fair_fitness is 'adaptive'" in by["bad-fairness"][0].reason
    assert by["bad-equal"][0].status == "invalid" and "equal_evaluations is 'yes', not a bool" in by["bad-equal"][0].reason
    assert by["no-front"][0].status == "invalid" and "_front" in by["no-front"][0].reason
    assert {i.status for i in by["random-search"]} == {"conflict"} and len(by["random-search"]) == 2
    with pytest.raises(SettingsError) as err:
        get_optimizer("random-search")
    assert "respfit" in str(err.value) and "squatter" in str(err.value)
    with pytest.raises(SettingsError, match="broken"):
        get_optimizer("broken-one")
    # the others still work, and the good plugin runs like a built-in
    assert by["adaptive-ea"][0].status == "ok"
    res = optimize(lambda X: ((X - 0.2) ** 2).sum(axis=1), [(-1, 1)] * 3, "coordinate", budget=400, seed=0,
                   vectorized=True)
    assert res.evaluations == 400 and res.fitness < 0.05


def test_cli_lists_broken_plugins_with_their_reason(plugins_on_path, capsys):
    assert main(["optimizers"]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("broken-one"))
    assert "broken-plugin 1.0" in line and " broken " in line and "not loaded" in line
    assert all(len(ln) <= 80 for ln in out.splitlines())
    assert main(["-v", "optimizers"]) == 0  # the whole reason in the wide table
    wide = capsys.readouterr().out
    assert any(ln.startswith("broken-one") and "no_such_module_xyz" in ln for ln in wide.splitlines())
    assert any(ln.startswith("coordinate") and " ok " in ln for ln in wide.splitlines())
    assert main(["optimizers", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert {r["name"]: r["status"] for r in rows}["not-an-optimizer"] == "invalid"
    assert main(["optimizers", "broken-one"]) == 1
    assert "reason: import failed" in capsys.readouterr().out


def test_cli_shows_capabilities_and_the_fitness_each_optimizer_is_given(capsys):
    assert main(["optimizers"]) == 0
    out = capsys.readouterr().out
    rows = {ln.split()[0]: ln for ln in out.splitlines() if ln and not ln.startswith(("-", "name"))}
    assert " batch,adaptive " in rows["adaptive-ea"] and " det " in rows["powell"]
    assert " batch " in rows["random-search"]
    assert main(["optimizers", "adaptive-ea"]) == 0
    out = capsys.readouterr().out
    assert "fitness by default: the adaptive weighting" in out and "adaptive_fitness=yes" in out
    assert main(["optimizers", "powell"]) == 0
    out = capsys.readouterr().out
    assert "fitness by default: the plain weighted sum" in out
    assert "in the fair comparison: fixed weights: those the reference adaptive run evolved" in out
    assert main(["optimizers", "basic-ga"]) == 0
    assert "in the fair comparison: the plain alpha-weighted fitness" in capsys.readouterr().out
    assert main(["optimizers", "random-search"]) == 0
    assert "evaluations: the evaluation count the reference adaptive run used" in capsys.readouterr().out
    assert main(["optimizers", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows["basic-ga"]["fair_comparison"] == {"fair_fitness": "plain", "equal_evaluations": False}
    assert rows["random-search"]["fair_comparison"]["equal_evaluations"] is True


def test_cli_shows_one_optimizer_in_detail(capsys):
    assert main(["optimizers", "adaptive-ea"]) == 0
    out = capsys.readouterr().out
    for words in ("population_size", "sigma_min", "0.001", "tournament_fraction", "capabilities"):
        assert words in out
    assert main(["optimizers", "no-such"]) == 2
    assert "unknown optimizer 'no-such'" in capsys.readouterr().err


def test_cli_subprocess_sees_a_plugin_on_pythonpath(plugins_on_path):
    env = dict(os.environ, PYTHONPATH=str(plugins_on_path))
    out = subprocess.run([sys.executable, "-m", "respfit", "optimizers"], env=env, capture_output=True,
                         text=True, check=True).stdout
    assert "coordinate" in out and "broken-one" in out


def test_the_plugin_guide_example_passes_the_conformance_suite(monkeypatch):
    """docs/plugins.md's minimal plugin is real code: run respfit's suite on it."""
    import re
    import types

    from respfit.testing import check_optimizer

    guide = (Path(__file__).resolve().parents[1] / "docs" / "plugins.md").read_text()
    block = re.search(r"`src/respfit_onefifth/__init__.py`:\s*```python\n(.*?)```", guide, re.S).group(1)
    module = types.ModuleType("respfit_onefifth")  # importable by name, so that pickling works
    monkeypatch.setitem(sys.modules, "respfit_onefifth", module)
    exec(compile(block, "docs/plugins.md", "exec"), module.__dict__)
    cls = module.OneFifthES
    assert cls.name == "one-fifth"
    check_optimizer(cls)
