"""respfit show: summary text, bound flags, the convergence and Pareto figures."""

from __future__ import annotations

import matplotlib
import numpy as np
import pytest

from report_records import result, run_record
from respfit.report.figures import fit_convergence_figure, organ_colours, pareto_figure, save_figure
from respfit.show import best_runs, bound_flags, summary_text

matplotlib.use("Agg")
FINAL = {"diaphragm": 2.0, "liver": 3.0}
IDENTITY = {"diaphragm": 8.0, "liver": 9.0}


def adaptive_result():
    runs = [run_record("exhale", {o: v + 0.1 * k for o, v in FINAL.items()}, IDENTITY, run=k, seed=k, weights=True)
            for k in range(2)]
    res = result("adaptive-ea", runs, adaptive=True)
    res["summary"] = {"exhale": {"runs": 2, "mean_evaluations": 600.0, "organs": {
        o: {"identity_rms_mm": IDENTITY[o], "rms_mm_mean": FINAL[o] + 0.05, "rms_mm_std": 0.07,
            "rms_mm_min": FINAL[o], "rms_mm_max": FINAL[o] + 0.1} for o in FINAL}}}
    return res


def test_values_at_a_range_bound_are_flagged():
    run = run_record("exhale", FINAL, IDENTITY)
    assert bound_flags(run) == {}  # the midpoints
    run["best_params"]["force_z"]["value"] = 24.9  # default range -25..25: within 1% (0.5 mm)
    run["best_params"]["d_ribs"]["value"] = 0.2  # 0..30
    run["best_params"]["plane_d"]["value"] = 58.0  # -60..60: 2 mm away, more than 1%
    assert bound_flags(run) == {"force_z": "at the upper bound 25", "d_ribs": "at the lower bound 0"}
    # the run's own ranges count, not the defaults
    run["problem"]["ranges"] = {"force_z": [-30.0, 30.0]}
    assert "force_z" not in bound_flags(run)
    run["best_params"]["force_z"]["value"] = -29.9
    assert bound_flags(run)["force_z"] == "at the lower bound -30"


def test_summary_names_organs_weights_bounds_and_model_settings():
    res = adaptive_result()
    res["runs"][0]["best_params"]["force_z"]["value"] = 25.0
    res["runs"][0]["problem"]["model_settings"] = {"membership": "smooth"}
    text = summary_text(res)
    assert "exhale run 1 (seed 0)" in text and "exhale run 2 (seed 1)" in text
    assert "final weights: diaphragm" in text and "membership=smooth" in text
    line = next(t for t in text.splitlines() if t.strip().startswith("force_z"))
    assert "<- at the upper bound 25" in line
    assert "1 best value(s) lie within 1% of a range bound" in text
    assert "diaphragm 2.050 +- 0.070 mm" in text and "600 evaluations on average" in text


def test_best_run_per_state_is_the_lowest_summed_error():
    res = adaptive_result()
    res["runs"][1]["best_fitness"] = -1.0  # fitness under other weights does not decide
    assert best_runs(res)["exhale"] is res["runs"][0]


def test_convergence_figure_has_both_curves_per_organ_in_its_colour_and_the_weights(tmp_path):
    res = adaptive_result()
    fig = fit_convergence_figure(res)
    err_ax, w_ax = fig.axes
    colours = organ_colours(res["objectives"])
    labels = {line.get_label(): line for line in err_ax.lines}
    for organ in res["objectives"]:
        at_best = labels[f"{organ}: at best fitness"]
        so_far = labels[f"{organ}: best so far"]
        no_motion = labels[f"{organ}: no motion"]
        assert {at_best.get_color(), so_far.get_color(), no_motion.get_color()} == {colours[organ]}
        assert no_motion.get_linestyle() == "--" and so_far.get_linestyle() == ":"
        assert list(no_motion.get_ydata()) == [IDENTITY[organ]] * 2
        run0 = res["runs"][0]
        assert list(at_best.get_ydata()) == [h["best_rms_mm"][organ] for h in run0["history"]]
        assert list(so_far.get_ydata()) == [h["best_so_far_rms_mm"][organ] for h in run0["history"]]
    # two runs: every organ has two lines of each kind, in the organ's colour
    assert sum(line.get_color() == colours["liver"] for line in err_ax.lines) == 2 * 2 + 1
    assert {line.get_label() for line in w_ax.lines if not line.get_label().startswith("_")} == {"diaphragm", "liver"}
    assert "weights" in w_ax.get_title()
    save_figure(fig, tmp_path / "c.png")
    data = (tmp_path / "c.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def test_no_weights_panel_for_fixed_weights():
    res = result("nelder-mead", [run_record("exhale", FINAL, IDENTITY)], deterministic=True)
    fig = fit_convergence_figure(res)
    assert len(fig.axes) == 1


def test_pareto_figure_marks_front_compromise_and_other_optimisers(tmp_path):
    front = [{"vector": [0.0] * 15, "rms_mm": {"diaphragm": d, "liver": 5.0 - d}} for d in (1.0, 2.0, 3.0, 4.0)]
    run = run_record("exhale", FINAL, IDENTITY, front=front)
    others = [("nelder-mead", {"diaphragm": 3.5, "liver": 4.0}), ("adaptive-ea", {"diaphragm": 2.2, "liver": 3.1}),
              ("adaptive-ea", {"diaphragm": 2.4, "liver": 2.9})]
    fig = pareto_figure(run, ["diaphragm", "liver"], others)
    ax = fig.axes[0]
    lines = {line.get_label(): line for line in ax.lines}
    front_line = lines["front (4 members)"]
    assert list(front_line.get_xdata()) == [1.0, 2.0, 3.0, 4.0] and list(front_line.get_ydata()) == [4.0, 3.0, 2.0, 1.0]
    comp = next(v for k, v in lines.items() if k.startswith("compromise"))
    assert (comp.get_xdata()[0], comp.get_ydata()[0]) == (2.0, 3.0)
    assert "closest to the ideal point" in comp.get_label()
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend.count("adaptive-ea") == 1 and "nelder-mead" in legend and "no motion" in legend
    assert ax.get_xlabel() == "diaphragm E_RMS (mm)" and ax.get_ylabel() == "liver E_RMS (mm)"
    save_figure(fig, tmp_path / "p.png")
    assert (tmp_path / "p.png").read_bytes()[:4] == b"\x89PNG"


def test_summary_states_the_fitness_of_the_run():
    res = adaptive_result()
    res["runs"][0]["problem"]["scalarization"] = {"kind": "adaptive", "base_weights": {"diaphragm": 0.33,
                                                                                         "liver": 0.67},
                                                  "rule": "inverse"}
    assert "fitness: adaptive weighting (inverse rule) from diaphragm 0.33, liver 0.67" in summary_text(res)
    res["runs"][0]["problem"]["scalarization"] = {"kind": "weighted-sum", "weights": {"diaphragm": 0.4, "liver": 0.6}}
    assert "fitness: fixed weights diaphragm 0.4, liver 0.6" in summary_text(res)


# -- end to end: real fits of the toy bundle ------------------------------------------

@pytest.fixture(scope="module")
def smooth_fit(toy_bundle, tmp_path_factory):
    """Two adaptive-ea runs with the smooth membership model (not the default)."""
    from respfit.fit import FitPlan, fit
    from respfit.optimizers import get_optimizer
    from respfit.problem import ProblemOptions

    out = tmp_path_factory.mktemp("show") / "smooth.json"
    fit(toy_bundle.path, output=out, optimizer=get_optimizer("adaptive-ea", population_size=16),
        plan=FitPlan(budget=48, seed=1, runs=2), problem=ProblemOptions(model_settings={"membership": "smooth"}),
        workers=1)
    return out


def test_show_writes_summary_plot_and_maps_of_the_fitted_model(smooth_fit, tmp_path, capsys):
    import json

    import meshio

    from respfit.cli import main
    from respfit.problem import build_problem

    out = tmp_path / "report"
    assert main(["show", str(smooth_fit), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "exhale run 2 (seed 2)" in text and "membership=smooth" in text and "no motion" in text
    assert f"wrote {out / 'exhale' / 'error_maps.png'}" in text
    assert text.rstrip().endswith(f"wrote {out / 'index.html'}")
    for name in ("convergence.png", "exhale/error_maps.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000, name
    result = json.loads(smooth_fit.read_text(encoding="utf-8"))
    best = min(result["runs"], key=lambda r: sum(r["best"][o]["rms_mm"] for o in result["objectives"]))
    smooth = build_problem(best["problem"]).error_surfaces(best["best_vector"])
    hard = build_problem({**best["problem"], "model_settings": {}}).error_surfaces(best["best_vector"])
    differs = False
    for organ in result["objectives"]:
        d = meshio.read(out / "exhale" / f"{organ}.ply").point_data["distance_mm"]
        assert np.allclose(d, smooth[organ][1])  # the maps use the run's own (smooth) model
        differs |= not np.allclose(d, hard[organ][1])
    assert differs, "the smooth and hard models gave the same maps; the test cannot tell them apart"


def test_show_quiet_prints_nothing_and_refuses_existing_output(smooth_fit, tmp_path, capsys):
    from respfit.cli import main

    out = tmp_path / "r"
    assert main(["show", str(smooth_fit), "-o", str(out), "-q"]) == 0
    assert capsys.readouterr().out == ""
    assert (out / "convergence.png").is_file()
    assert main(["show", str(smooth_fit), "-o", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err


def test_show_draws_a_front_with_other_optimisers_best_points(smooth_fit, toy_bundle, tmp_path, capsys):
    """A multi-objective result (its front built from a real run's evaluated points) and
    a single-objective result compared on its Pareto plot."""
    import json

    from respfit.cli import main
    from respfit.fit import FitPlan, fit
    from respfit.problem import ProblemOptions

    result = json.loads(smooth_fit.read_text(encoding="utf-8"))
    runs = result["runs"]
    runs[0]["front"] = [{"vector": r["best_vector"], "rms_mm": {o: r["best"][o]["rms_mm"] for o in r["best"]}}
                        for r in runs]
    runs[0]["compromise_rule"] = "the member with the lowest weighted sum"
    runs[1]["front"] = None
    mo = tmp_path / "mo.json"
    mo.write_text(json.dumps(result))
    nm = tmp_path / "nm.json"
    fit(toy_bundle.path, output=nm, optimizer="nelder-mead", plan=FitPlan(budget=20),
        problem=ProblemOptions(model_settings={"membership": "smooth"}), workers=1)
    out = tmp_path / "report"
    assert main(["show", str(mo), "--compare", str(nm), "-o", str(out), "-q"]) == 0
    data = (out / "exhale" / "pareto.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    # --compare needs a fit with a front
    assert main(["show", str(nm), "--compare", str(mo), "-o", str(tmp_path / "x")]) == 2
    assert "has no Pareto front" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
