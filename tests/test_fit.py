"""respfit fit: results, checkpoints and resume, fairness options, bad input."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from respfit.cli import main
from respfit.errors import InputError, SettingsError
from respfit.checkpoints import checkpoint_dir
from respfit.cli._common import parse_settings
from respfit.fairness import fair_terms, reference_runs
from respfit.fit import FitPlan, fit, resume_fit
from respfit.optimizers import DEFAULT_OPTIMIZER, get_optimizer, get_optimizer_class
from respfit.problem import ProblemOptions
from respfit.results import load_result

SMALL = {"population_size": 16}
BUDGET = 80


@pytest.fixture(scope="module")
def adaptive_result(toy_bundle, tmp_path_factory):
    out = tmp_path_factory.mktemp("fit") / "adaptive.json"
    return out, fit(toy_bundle.path, output=out, optimizer=get_optimizer("adaptive-ea", **SMALL),
                    plan=FitPlan(budget=BUDGET, seed=3), workers=1)


def test_result_file_holds_what_a_user_needs(adaptive_result, toy_bundle):
    path, result = adaptive_result
    assert load_result(path) == json.loads(path.read_text()) == result
    assert result["objectives"] == ["diaphragm", "liver"]
    assert result["bundle_manifest_sha256"] == toy_bundle.manifest_sha256
    assert result["optimizer"]["name"] == "adaptive-ea" and result["optimizer"]["settings"]["population_size"] == 16
    (run,) = result["runs"]
    assert run["state"] == "exhale" and run["seed"] == 3 and run["evaluations"] <= BUDGET
    assert set(run["best_params"]) >= {"force_z", "d_ribs", "d_diaph"}
    assert run["best_params"]["force_z"]["unit"] == "mm"
    for organ in ("diaphragm", "liver"):
        assert set(run["best"][organ]) == {"rms_mm", "mean_mm", "hausdorff_mm", "fov_excluded_fraction"}
        assert run["best"][organ]["fov_excluded_fraction"] == 0.0  # the toy's organs lie inside the image
        assert run["best"][organ]["rms_mm"] <= run["best"][organ]["hausdorff_mm"]
    hist = run["history"]
    assert [h["evaluations"] for h in hist] == sorted(h["evaluations"] for h in hist)
    assert hist[-1]["evaluations"] == run["evaluations"]
    assert all(abs(sum(h["weights"].values()) - 1) < 1e-12 for h in hist)  # adaptive weights, normalised
    # after the first generation (ranked by the plain fitness) the weights come from its best
    e_d, e_l = hist[0]["best_rms_mm"]["diaphragm"], hist[0]["best_rms_mm"]["liver"]
    w = np.array([0.33 / e_d, 0.67 / e_l])
    assert list(hist[0]["weights"].values()) == pytest.approx(list(w / w.sum()), rel=1e-9)
    assert "sigma" in hist[-1]["info"]
    for organ in ("diaphragm", "liver"):  # each organ's best so far never rises
        so_far = [h["best_so_far_rms_mm"][organ] for h in hist]
        assert so_far == sorted(so_far, reverse=True)
        assert all(b <= a + 1e-12 for b, a in zip(so_far, [h["best_rms_mm"][organ] for h in hist]))
    assert run["problem"]["scalarization"]["kind"] == "adaptive"
    assert run["problem"]["bundle_manifest_sha256"] == toy_bundle.manifest_sha256
    assert result["optimizer"]["capabilities"]["adaptive_fitness"] is True
    fitness = [h["best_fitness"] for h in hist]
    assert run["best_fitness"] == pytest.approx(fitness[-1])
    assert not checkpoint_dir(path).exists()  # cleaned up after a complete fit
    s = result["summary"]["exhale"]
    assert s["organs"]["liver"]["identity_rms_mm"] == run["identity"]["liver"]["rms_mm"]


def test_one_seed_gives_the_same_result(adaptive_result, toy_bundle, tmp_path):
    _, first = adaptive_result
    again = fit(toy_bundle.path, output=tmp_path / "again.json", optimizer=get_optimizer("adaptive-ea", **SMALL),
                plan=FitPlan(budget=BUDGET, seed=3), workers=2)  # a process pool gives the serial result
    assert again["runs"][0]["best_vector"] == first["runs"][0]["best_vector"]
    assert again["runs"][0]["history"] == first["runs"][0]["history"]


class Interrupt(Exception):
    pass


def test_interrupted_fit_resumes_to_the_uninterrupted_result(adaptive_result, toy_bundle, tmp_path):
    _, full = adaptive_result
    out = tmp_path / "cut.json"
    seen = []

    def stop_after_three(line):
        seen.append(line)
        if len(seen) == 3:
            raise KeyboardInterrupt

    from respfit import fit as fit_module

    fit_module_every = fit_module._Progress.__init__.__defaults__
    fit_module._Progress.__init__.__defaults__ = (0.0, None)  # report every generation
    try:
        with pytest.raises(KeyboardInterrupt):
            fit(toy_bundle.path, output=out, optimizer=get_optimizer("adaptive-ea", **SMALL),
                plan=FitPlan(budget=BUDGET, seed=3), workers=1, progress=stop_after_three)
    finally:
        fit_module._Progress.__init__.__defaults__ = fit_module_every
    assert not out.exists() and (checkpoint_dir(out) / "exhale-run00.pkl").is_file()
    with pytest.raises(InputError, match="(?s)other options.*plan.seed: 3 then, 4 now.*settings.population_size: 16 then, 20 now"):  # every difference
        fit(toy_bundle.path, output=out, optimizer=get_optimizer("adaptive-ea", population_size=20),
            plan=FitPlan(budget=BUDGET, seed=4), if_exists="resume", workers=1)
    with pytest.raises(InputError, match="(?s)other options.*plan.budget: 80 then, 90 now"):
        resume_fit(out, budget=90, workers=1)
    with pytest.raises(InputError, match="an interrupted fit has checkpoints.*--resume"):
        fit(toy_bundle.path, output=out, optimizer=get_optimizer("adaptive-ea", **SMALL),
            plan=FitPlan(budget=BUDGET, seed=3), workers=1)
    from respfit.optimizers import load_checkpoint

    before = load_checkpoint(checkpoint_dir(out) / "exhale-run00.pkl").elapsed_s  # the interrupted session's time
    assert before > 0
    resumed = resume_fit(out, workers=1, seed=3)  # the options come from the checkpoints
    assert resumed["runs"][0]["best_vector"] == full["runs"][0]["best_vector"]
    assert resumed["runs"][0]["history"] == full["runs"][0]["history"]
    assert resumed["runs"][0]["wall_time_s"] >= round(before, 3)  # every session's time, not the last one's
    assert all(len(line) <= 80 for line in seen), seen  # progress fits an 80-column terminal


def test_a_resumed_fit_keeps_the_bundle_path_as_given(toy_bundle, tmp_path, monkeypatch):
    import shutil

    shutil.copytree(toy_bundle.path, tmp_path / "bundle")
    monkeypatch.chdir(tmp_path)

    def stop(line):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit("bundle", output="cut.json", optimizer=get_optimizer("adaptive-ea", **SMALL), plan=FitPlan(budget=BUDGET),
            workers=1, progress=stop)
    resumed = resume_fit("cut.json", workers=1)
    assert resumed["runs"][0]["problem"]["bundle"] == "bundle"  # not made absolute by the resume


def test_a_fit_worse_than_no_motion_is_flagged(toy_bundle, tmp_path, capsys):
    assert main(["fit", str(toy_bundle.path), "--budget", "1", "--workers", "1", "-o", str(tmp_path / "one.json")]) == 0
    captured = capsys.readouterr()
    result = load_result(tmp_path / "one.json")
    worse = result["summary"]["exhale"]["worse_than_no_motion"]
    assert worse  # one random candidate: worse than no motion on the toy patient
    assert "WORSE than no motion" in captured.out and "larger --budget" in captured.out
    assert "worse than no motion" in captured.err  # and the log warns
    assert main(["show", str(tmp_path / "one.json"), "-o", str(tmp_path / "rep")]) == 0
    assert "WORSE THAN NO MOTION" in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.parametrize("optimizer", ["adaptive-ea", None])  # None: the default fit
def test_killed_process_resumes_to_the_same_result(toy_bundle, tmp_path, optimizer):
    """A real SIGKILL in the middle of a fit, then --resume. The budget is large enough
    (about 125 generations, several seconds) that the kill lands mid-run."""
    budget = 2000
    chosen = get_optimizer("adaptive-ea", **SMALL) if optimizer else DEFAULT_OPTIMIZER
    full = fit(toy_bundle.path, output=tmp_path / "full.json", optimizer=chosen,
               plan=FitPlan(budget=budget, seed=3), workers=1)
    out = tmp_path / "killed.json"
    args = [sys.executable, "-m", "respfit", "fit", str(toy_bundle.path), "--budget", str(budget), "--seed", "3",
            "--workers", "1", "-o", str(out)]
    if optimizer:
        args += ["--optimizer", optimizer, "--set", "population_size=16"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt = checkpoint_dir(out) / "exhale-run00.pkl"
    deadline = time.time() + 120
    while not ckpt.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
    time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not out.exists(), "the fit finished before it was killed: raise the budget of this test"
    # --resume alone takes every option from the checkpoints
    done = subprocess.run([sys.executable, "-m", "respfit", "fit", "-o", str(out), "--resume", "--workers", "1"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    resumed = json.loads(out.read_text())
    assert resumed["runs"][0]["best_vector"] == full["runs"][0]["best_vector"]
    assert resumed["runs"][0]["history"] == full["runs"][0]["history"]


def test_fairness_weights_and_csv(adaptive_result, toy_bundle, tmp_path, capsys):
    path, result = adaptive_result
    terms = fair_terms(get_optimizer_class("random-search"), reference_runs(path))
    assert terms.weights == pytest.approx(result["runs"][0]["weights_final"])
    assert terms.budget == result["runs"][0]["evaluations"]
    ga = fair_terms(get_optimizer_class("basic-ga"), reference_runs(path))
    assert ga.weights is None and ga.budget is None  # the basic GA keeps the plain fitness
    nm = fair_terms(get_optimizer_class("nelder-mead"), reference_runs(path))
    assert nm.weights == terms.weights and nm.budget is None
    code = main(["fit", str(toy_bundle.path), "--optimizer", "random-search", "--weights-from", str(path),
                 "--workers", "1", "-o", str(tmp_path / "rs.json"), "--csv", str(tmp_path / "rs.csv")])
    assert code == 0
    rs = load_result(tmp_path / "rs.json")
    assert rs["runs"][0]["problem"]["scalarization"]["weights"] == pytest.approx(terms.weights)
    assert rs["runs"][0]["evaluations"] == result["runs"][0]["evaluations"]  # same count as the EA used
    lines = (tmp_path / "rs.csv").read_text().splitlines()
    assert lines[0].startswith("state,run,seed,optimizer") and len(lines) == 2 and "random-search" in lines[1]
    err = capsys.readouterr().err
    assert "random-search is given the evolved weights" in err and f"{terms.budget} evaluations" in err
    with pytest.raises(InputError, match="is a random-search result"):
        reference_runs(tmp_path / "rs.json")


def test_settings_are_parsed_and_checked():
    assert parse_settings("adaptive-ea", ["population_size=30", "sigma_max=0.3", "fit_min=none"]) == {
        "population_size": 30, "sigma_max": 0.3, "fit_min": None}
    with pytest.raises(SettingsError, match="has no setting 'populaton_size' \\(did you mean 'population_size'\\?\\)"):
        parse_settings("adaptive-ea", ["populaton_size=3"])
    with pytest.raises(SettingsError, match="population_size=lots: expected an integer"):
        parse_settings("adaptive-ea", ["population_size=lots"])
    with pytest.raises(SettingsError, match="expected KEY=VALUE"):
        parse_settings("adaptive-ea", ["population_size"])


def test_bad_input_is_a_clear_error(toy_bundle, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    b = str(toy_bundle.path)
    cases = [
        (["fit", b, "--optimizer", "simulated-annealing"], "adaptive-ea"),  # lists the registered ones
        (["fit", b, "--state", "phase07"], "no state 'phase07'; its states are inhale, exhale"),
        (["fit", b, "--state", "inhale"], "is the reference"),
        (["fit", b, "--set", "sigma_min=-1"], "sigma_min"),
        (["fit", b, "--budget", "0"], "--budget: expected a whole number >= 1"),
        (["fit", str(tmp_path)], "no patient.json"),
        (["fit", b, "-o", "x.txt"], "must end in .json"),
    ]
    for args, message in cases:
        assert main(args) == 2, args
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, (args, err)
        assert "fitting with" not in err, (args, err)  # refused before it starts, not after
    assert not list(tmp_path.iterdir())  # no result, no checkpoints


@pytest.mark.parametrize("make, error, message", [
    (lambda: ProblemOptions(alpha=5), SettingsError, "alpha: expected a number in [0, 1]"),
    (lambda: ProblemOptions(alpha="x"), SettingsError, "alpha: expected a number in [0, 1]"),
    (lambda: ProblemOptions(weights=(1, 2, 3)), SettingsError, "weights: got 3 values; expected 2"),
    (lambda: ProblemOptions(weights="ab"), SettingsError, "weights: diaphragm: expected a number >= 0"),
    (lambda: ProblemOptions(weights={"liver": 1}), SettingsError, "missing diaphragm"),
    (lambda: ProblemOptions(model_settings={"foo": 1}), SettingsError, "model settings: unknown setting 'foo'"),
    (lambda: ProblemOptions(model_settings=[1]), InputError, "model_settings: expected a dict"),
    (lambda: ProblemOptions(violation_penalty=-1.0), SettingsError, "violation_penalty: expected a number >= 0"),
    (lambda: ProblemOptions(field_of_view="yes"), SettingsError, "field_of_view: expected true or false"),
    (lambda: FitPlan(states=[]), InputError, "states: none given"),
    (lambda: FitPlan(budget=0), InputError, "--budget: expected a whole number >= 1"),
    (lambda: dict(progress=3), InputError, "progress: expected a function"),
    (lambda: dict(plan=FitPlan(states=["exhale", "exhale"])), InputError, "'exhale' is given twice"),
    (lambda: dict(problem={"alpha": 0.5}), InputError, "problem: expected a respfit.problem.ProblemOptions"),
    (lambda: dict(plan=30), InputError, "plan: expected a respfit.fit.FitPlan"),
    (lambda: dict(if_exists="maybe"), InputError, "if_exists: got 'maybe'; expected one of fail, resume, replace"),
    (lambda: dict(optimizer="nelder-mead", problem=ProblemOptions(weights={"diaphragm": 1, "liver": 1}),
                  plan=FitPlan(fair_reference=__file__)), InputError, "weights and fair_reference: give one"),
])
def test_a_refused_fit_writes_nothing(toy_bundle, tmp_path, make, error, message):
    # a refusal once left a checkpoint folder behind, so the corrected call was refused too
    out = tmp_path / "fit.json"
    with pytest.raises(error, match=re.escape(message)):
        fit(toy_bundle.path, output=out, **make())
    assert not list(tmp_path.iterdir())


def test_show_prints_a_summary_and_writes_plot_and_maps(adaptive_result, tmp_path, capsys):
    path, result = adaptive_result
    out = tmp_path / "report"
    assert main(["show", str(path), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "exhale run 1 (seed 3)" in text and "force_z" in text and "no motion" in text
    png = (out / "convergence.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    import meshio

    for organ in ("diaphragm", "liver"):
        mesh = meshio.read(out / "exhale" / f"{organ}.ply")
        assert "distance_mm" in mesh.point_data and "red" in mesh.point_data
    assert main(["show", str(path), "-o", str(out)]) == 2  # exists, no --force
    assert main(["show", str(tmp_path / "missing.json")]) == 2
    err = capsys.readouterr().err
    assert "already exists" in err and "missing.json: no such result file" in err


def test_outputs_never_replace_inputs_and_are_checked_before_the_work(adaptive_result, toy_bundle, tmp_path,
                                                                       capsys, monkeypatch):
    # each of these once ran to the end and then replaced the bundle, the result or an
    # input file (or crashed with a traceback after the whole fit)
    monkeypatch.chdir(tmp_path)
    path, _ = adaptive_result
    b = str(toy_bundle.path)
    manifest = (toy_bundle.path / "patient.json").read_bytes()
    result = path.read_bytes()
    (tmp_path / "afile").write_text("x")
    cases = [
        (["evaluate", b, "-o", b, "--force"], "is, holds or lies inside the input"),
        (["evaluate", b, "-o", f"{b}/maps", "--force"], "is, holds or lies inside the input"),
        (["show", str(path), "-o", str(path), "--force"], "is, holds or lies inside the input"),
        (["show", str(path), "-o", b, "--force"], "is, holds or lies inside the input"),
        (["fit", b, "--budget", "40", "-o", "r.json", "--csv", "r.json"], "is the result file (-o) itself"),
        (["fit", b, "--budget", "40", "-o", "r.json", "--csv", "afile"], "--csv 'afile' already exists"),
        (["fit", b, "--budget", "40", "-o", "r.json", "--csv", "afile/x.csv"], "'afile' is a file, not a folder"),
        (["fit", b, "--budget", "40", "-o", "afile/r.json"], "'afile' is a file, not a folder"),
        (["phantom", "-o", ".", "--force"], "not '.', '..' or a root"),
    ]
    for args, message in cases:
        assert main(args) == 2, args
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, (args, err)
    assert (toy_bundle.path / "patient.json").read_bytes() == manifest and path.read_bytes() == result
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]  # no result, checkpoints or CSV


def test_force_over_a_file_leaves_no_hidden_copy(toy_bundle, tmp_path, capsys):
    out = tmp_path / "maps"
    out.write_text("an old file")
    assert main(["evaluate", str(toy_bundle.path), "-o", str(out), "--force"]) == 0
    assert out.is_dir() and sorted(p.name for p in tmp_path.iterdir()) == ["maps"]  # no .maps.old-PID


def test_a_bundle_without_ribs_is_refused_before_any_checkpoint(toy_pair, tmp_path, monkeypatch):
    from respfit.errors import BundleError
    from respfit.prepare import PrepareSettings, prepare

    bundle = prepare([toy_pair / "inhale.nii.gz", toy_pair / "exhale.nii.gz"], tmp_path / "liver-only",
                     organs=["liver", "diaphragm"], workers=1,
                     settings=PrepareSettings(tet_edge_mm={"liver": 15.0, "diaphragm": 8.0}))
    out = tmp_path / "fits"
    out.mkdir()
    with pytest.raises(BundleError, match="no 'ribs' surface"):
        fit(bundle.path, output=out / "r.json", plan=FitPlan(budget=40), workers=1)
    assert not list(out.iterdir())


def test_messages_about_a_finished_fit_agree(adaptive_result, toy_bundle, capsys):
    path, _ = adaptive_result
    assert main(["fit", str(toy_bundle.path), "-o", str(path), "--workers", "1"]) == 2
    first = capsys.readouterr().err
    assert main(["fit", "-o", str(path), "--resume"]) == 2
    second = capsys.readouterr().err
    assert "is a finished fit" in first and "--resume" not in first.split("finished fit")[1]
    assert "is a finished fit" in second and "--force" in first and "--force" in second


def test_evaluate_and_simulate_take_a_fit_result(adaptive_result, toy_bundle, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path, result = adaptive_result
    (run,) = result["runs"]
    assert main(["evaluate", "--params", str(path), "-o", "maps"]) == 0
    errors = json.loads((tmp_path / "maps" / "errors.json").read_text())
    for organ in ("diaphragm", "liver"):  # the recorded best, measured again on the recorded problem
        assert errors["errors"][organ]["rms_mm"] == pytest.approx(run["best"][organ]["rms_mm"], rel=1e-12)
    assert errors["problem"] == run["problem"]
    assert "run 0 (seed 3)" in capsys.readouterr().out
    assert main(["evaluate", "--params", str(path), "--run", "4", "-o", "maps2"]) == 2
    assert "has no run 4" in capsys.readouterr().err
    assert main(["simulate", "--params", str(path), "-o", "sim"]) == 0
    import meshio

    sim = meshio.read(tmp_path / "sim" / "liver.ply")
    assert len(sim.points) == len(toy_bundle.surface("inhale", "liver").vertices)


def test_a_fit_with_smooth_membership_records_and_rebuilds_it(toy_bundle, tmp_path):
    from respfit.problem import build_problem

    out = tmp_path / "smooth.json"
    result = fit(toy_bundle.path, output=out, optimizer="random-search", plan=FitPlan(budget=20, seed=1),
                 problem=ProblemOptions(model_settings={"membership": "smooth"}), workers=1)
    spec = result["runs"][0]["problem"]
    assert spec["model_settings"] == {"membership": "smooth"}
    problem = build_problem(spec)
    assert problem.model.settings.membership == "smooth"
    best = problem.report(result["runs"][0]["best_vector"])
    assert best["liver"]["rms_mm"] == pytest.approx(result["runs"][0]["best"]["liver"]["rms_mm"], rel=1e-12)


def test_a_third_objective_needs_no_change_above_the_model(toy_bundle, tmp_path, monkeypatch):
    """A stand-in model that declares a third organ (the ribs, which it leaves where
    they are): the problem, the fit, the result, its summary and CSV carry it through."""
    import respfit.model.respiration as respiration
    from respfit.results import csv_rows

    base = respiration.RespirationModel

    class ThreeOrgans(base):
        organs = ("diaphragm", "liver", "ribs")

        def __init__(self, **kw):
            super().__init__(**kw)
            self.surfaces = {**self.surfaces, "ribs": self.anchor}

        def run(self, params):
            sim = super().run(params)
            return respiration.Simulation(surfaces={**sim.surfaces, "ribs": self.anchor.vertices}, nodes=sim.nodes,
                                          diagnostics={**sim.diagnostics, "ribs": {}})

        def simulate(self, params):
            return {**super().simulate(params), "ribs": self.anchor.vertices}

    monkeypatch.setattr(respiration, "RespirationModel", ThreeOrgans)
    result = fit(toy_bundle.path, output=tmp_path / "3.json", optimizer=get_optimizer("basic-ga", **SMALL),
                 plan=FitPlan(budget=40, seed=0), workers=1)
    assert result["objectives"] == ["diaphragm", "liver", "ribs"]
    run = result["runs"][0]
    assert set(run["best"]) == set(run["identity"]) == {"diaphragm", "liver", "ribs"}
    assert run["problem"]["scalarization"]["weights"] == pytest.approx({"diaphragm": 0.33, "liver": 0.335, "ribs": 0.335})
    assert set(run["history"][-1]["best_rms_mm"]) == {"diaphragm", "liver", "ribs"}
    assert set(result["summary"]["exhale"]["organs"]) == {"diaphragm", "liver", "ribs"}
    assert "ribs_rms_mm" in csv_rows(result).splitlines()[0]
    assert run["best"]["ribs"]["rms_mm"] == pytest.approx(run["identity"]["ribs"]["rms_mm"])  # they never move


def test_settings_the_problem_refuses_leave_nothing_written(toy_bundle, tmp_path, capsys):
    # three steps for the default fit's two blocks: only the problem's shape shows it
    out = tmp_path / "refused.json"
    assert main(["fit", str(toy_bundle.path), "--set", "block_sigma=0.1;0.1;0.1", "-o", str(out)]) == 2
    assert "gives 3 step(s) for 2 blocks" in capsys.readouterr().err
    assert not out.exists() and not checkpoint_dir(out).exists()
