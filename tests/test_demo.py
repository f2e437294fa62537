"""respfit demo: the whole pipeline on a fresh install, no data needed."""

from __future__ import annotations

import json

import pytest

from respfit.cli import main


@pytest.mark.slow
def test_demo_runs_the_pipeline_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "-o", str(out), "--budget", "150"]) == 0
    text = capsys.readouterr().out
    assert "exhale run 1" in text and "demo finished" in text
    truth = json.loads((out / "phantom" / "truth.json").read_text())
    assert truth["case"] == "A"
    assert (out / "bundle" / "patient.json").is_file()
    result = json.loads((out / "fit.json").read_text())
    run = result["runs"][0]
    assert run["evaluations"] == 150
    # the fit beats no motion on the organ that moves most
    assert min(run["best"][o]["rms_mm"] / run["identity"][o]["rms_mm"] for o in ("diaphragm", "liver")) < 1.0
    assert (out / "report" / "convergence.png").is_file()
    assert (out / "report" / "exhale" / "liver.ply").is_file()
    capsys.readouterr()
    assert main(["-q", "demo", "-o", str(out), "--budget", "60"]) == 0  # again: its own folder is replaced
    quiet = capsys.readouterr()
    assert quiet.out == "" and quiet.err == ""  # -q: no summary, no progress
    assert json.loads((out / "fit.json").read_text())["runs"][0]["evaluations"] == 60


def test_the_demo_never_replaces_a_folder_it_did_not_make(tmp_path, capsys):
    mine = tmp_path / "results"
    mine.mkdir()
    (mine / "thesis.tex").write_text("months of work")
    assert main(["demo", "-o", str(mine)]) == 2
    assert "was not made by respfit demo" in capsys.readouterr().err
    assert (mine / "thesis.tex").read_text() == "months of work"


@pytest.mark.parametrize("args, message", [
    (["--budget", "0"], "--budget: expected a whole number >= 1, got 0"),
    (["--workers", "0"], "--workers: expected a whole number >= 1, got 0"),
])
def test_bad_demo_arguments_are_refused_before_any_work(tmp_path, capsys, args, message):
    # --budget 0 once ran phantom and prepare, then failed, leaving a folder that
    # blocked the next demo; --workers 0 was taken as the default
    out = tmp_path / "demo"
    assert main(["demo", "-o", str(out), *args]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()
