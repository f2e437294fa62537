"""respfit.results: history entries, progress text, picking a run, reading a result."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from respfit.errors import InputError
from respfit.results import (best_run, format_info, history_entry, load_result, pick_run, progress_details,
                             progress_text)

NAMES = ("diaphragm", "liver")


def record(**kw):
    base = dict(generation=2, evaluations=40, best_fitness=1.5, best_objectives=(1.0, 2.0), weights=(0.25, 0.75),
                info={"sigma": {"min": 0.001, "mean": 0.01, "max": 0.2}, "restarts": 1})
    return SimpleNamespace(**{**base, **kw})


def test_a_history_entry_is_keyed_by_organ_and_plain_json():
    e = history_entry(record(best_each=(0.5, 1.8)), NAMES)
    assert e["best_rms_mm"] == {"diaphragm": 1.0, "liver": 2.0}
    assert e["best_so_far_rms_mm"] == {"diaphragm": 0.5, "liver": 1.8}
    assert e["weights"] == {"diaphragm": 0.25, "liver": 0.75}
    assert json.loads(json.dumps(e)) == e
    assert history_entry(record(weights=None), NAMES)["weights"] is None


@pytest.mark.parametrize("info, text", [
    ({"sigma": 0.05}, "sigma 0.05"),  # a plain number, as a plugin may report it
    ({"sigma": {"min": 0.001, "max": 0.2}}, "sigma 0.001-0.2"),
    ({"restarts": 2, "phase": "ipop"}, "restarts 2, phase ipop"),
    ({}, ""),
    (None, ""),
])
def test_format_info_accepts_every_form_info_may_take(info, text):
    assert format_info(info) == text


def test_progress_text_names_each_organ_and_the_details_hold_the_rest():
    text = progress_text(record(info={"sigma": 0.05}), NAMES, 20000)
    assert text == "40/20000 evals, diaphragm 1.00, liver 2.00 mm"
    assert progress_details(record(info={"sigma": 0.05})) == "gen 2: sigma 0.05"


def _run(state, k, fitness, errors):
    return {"state": state, "run": k, "best_fitness": fitness,
            "best": {o: {"rms_mm": e} for o, e in zip(NAMES, errors)}}


def test_pick_run_takes_the_best_run_of_a_state_or_the_one_asked_for():
    # run 0 has the lower fitness (under its own, evolved weights), run 1 the lower summed E_RMS
    result = {"runs": [_run("exhale", 0, 1.0, (2.0, 2.0)), _run("exhale", 1, 2.0, (1.5, 1.0)),
                       _run("exhale", 2, 0.5, (1.0, 1.5)), _run("phase05", 0, 0.5, (1.0, 1.0))]}
    assert pick_run(result, state="exhale")["run"] == 1  # the tie with run 2 goes to the lower index
    assert pick_run(result, state="exhale", run=0)["best_fitness"] == 1.0
    assert best_run(result["runs"][:1] + [_run("exhale", 3, 0.1, (float("nan"), 0.1))])["run"] == 0
    with pytest.raises(InputError, match="several states"):
        pick_run(result)
    with pytest.raises(InputError, match="no run 7"):
        pick_run(result, state="exhale", run=7)
    with pytest.raises(InputError, match="state 'phase05' has no run 3"):  # the state it looked in, by name
        pick_run({"runs": result["runs"][3:]}, run=3)
    with pytest.raises(InputError, match="no run of state 'phase09'"):
        pick_run(result, state="phase09")


def test_load_result_refuses_what_is_not_a_complete_result(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="is not a respfit result"):
        load_result(bad)
    bad.write_text(json.dumps({"format": "respfit-fit/1", "runs": []}))
    with pytest.raises(InputError, match="an older respfit's result: fit again"):
        load_result(bad)
    bad.write_text(json.dumps({"format": "respfit-fit/2", "runs": [{"state": "exhale"}]}))
    with pytest.raises(InputError, match="incomplete respfit result"):
        load_result(bad)
    with pytest.raises(InputError, match="is a folder"):
        load_result(tmp_path)
    with pytest.raises(InputError, match="no such result file"):
        load_result(tmp_path / "missing.json")
