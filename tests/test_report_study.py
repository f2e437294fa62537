"""respfit.report.study: a constructed study folder -> figures, statistics.csv, report.html."""

from __future__ import annotations

import csv
import html
import re
import struct

import numpy as np
import pytest

from report_records import sphere, write_study
from respfit.errors import BundleError, InputError
from respfit.report import write_study_report
from respfit.report.figures import bar_figure
from respfit.report.study import patient_summary, read_study

SEEDS = range(10)
ODD = "P<2>&"  # a 4D patient whose name must be escaped in HTML and made safe in file names


def png_size(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", path
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24]), len(data)


def entries(organs=("diaphragm", "liver")):
    """Adaptive EA clearly better than basic-ga, alike random-search, better than one Nelder-Mead run."""
    rng = np.random.default_rng(11)
    out = []
    problems = [("P1", "exhale", 1.0), (ODD, "phase1", 1.0), (ODD, "phase2", 2.0)]
    for patient, state, scale in problems:
        identity = {o: 8.0 * scale + i for i, o in enumerate(organs)}
        for seed in SEEDS:
            ea = {o: scale * rng.normal(2.0, 0.1) for o in organs}
            out.append((patient, state, "adaptive-ea", seed, ea, identity, 600))
            out.append((patient, state, "basic-ga", seed, {o: scale * rng.normal(3.0, 0.2) for o in organs},
                        identity, 900))
            # the null case: the same errors, each moved by 1 um up or down
            out.append((patient, state, "random-search", seed, {o: v + 0.001 * (-1) ** seed for o, v in ea.items()},
                        identity, 600))
        out.append((patient, state, "nelder-mead", 0, {o: scale * 4.0 for o in organs}, identity, 150))
    return out


def synthetic_maps(run, source="run"):
    """Sphere maps whose error shrinks after the fit (what a real problem returns)."""
    organs = run["_result"]["objectives"]
    out = []
    for factor in (1.0, 0.3):
        maps = {}
        for i, o in enumerate(organs):
            s = sphere(30.0 + 10 * i)
            maps[o] = (s, factor * (5.0 + s.vertices[:, 2] / 10.0))
        out.append(maps)
    return tuple(out)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    folder = write_study(tmp_path_factory.mktemp("study") / "trial<1>", entries())
    return folder, write_study_report(folder, error_maps=synthetic_maps)


def read_stats(folder):
    with open(folder / "statistics.csv", newline="") as handle:
        return list(csv.DictReader(handle))


def test_report_writes_valid_figures(study):
    folder, page = study
    assert page == folder / "report.html"
    figures = sorted(f for f in (folder / "figures").iterdir() if f.suffix == ".png")
    names = [f.name for f in figures]
    assert "bars_diaphragm.png" in names and "bars_liver.png" in names
    assert sum(n.startswith("convergence_") for n in names) == 3
    assert sum(n.startswith("error_maps_") for n in names) == 2
    assert all(re.fullmatch(r"[A-Za-z0-9._-]+", n) for n in names)  # "P<2>&" made safe
    for f in figures:
        (w, h), size = png_size(f)
        assert w >= 400 and h >= 300 and size > 10_000, (f.name, w, h, size)
    assert not [p for p in folder.iterdir() if p.name.startswith(".")]  # no partial folders left


def test_the_report_links_a_3d_view_of_every_problem_with_each_run(study):
    folder, page = study
    text = page.read_text(encoding="utf-8")
    links = re.findall(r'href="(figures/views/[^"]+/index.html)"', text)
    assert len(links) == 3  # one per problem (patient, state)
    shared = folder / "figures" / "views" / "vendor" / "three.min.js"
    assert shared.is_file()  # one copy of three.js for every view
    for link in links:
        view = (folder / html.unescape(link)).parent
        data = (view / "view-data.js").read_text(encoding="utf-8")
        assert data.count('"name": "adaptive-ea seed') + data.count('"name":"adaptive-ea seed') == len(SEEDS)
        assert '<script src="../vendor/three.min.js">' in (view / "index.html").read_text(encoding="utf-8")


def test_statistics_find_the_known_differences(study):
    folder, _ = study
    rows = read_stats(folder)
    # 3 problems x 2 organs x 4 methods
    assert len(rows) == 24
    by = {(r["patient"], r["state"], r["organ"], r["method"]): r for r in rows}
    for patient, state in (("P1", "exhale"), (ODD, "phase1"), (ODD, "phase2")):
        for organ in ("diaphragm", "liver"):
            ga = by[(patient, state, organ, "basic-ga")]
            assert ga["test"] == "mann-whitney-u" and float(ga["p_holm"]) < 0.05
            assert ga["significant"] == "True" and ga["direction"] == "adaptive lower"
            rs = by[(patient, state, organ, "random-search")]
            assert float(rs["p_value"]) > 0.05 and rs["significant"] == "False"
            nm = by[(patient, state, organ, "nelder-mead")]
            assert nm["test"] == "wilcoxon-one-sample" and nm["n"] == "1"
            assert float(nm["p_value"]) == pytest.approx(2 / 2 ** len(SEEDS))
            assert float(nm["p_holm"]) >= float(nm["p_value"]) and nm["significant"] == "True"
            ea = by[(patient, state, organ, "adaptive-ea")]
            assert ea["role"] == "adaptive" and ea["p_value"] == "" and ea["n"] == str(len(SEEDS))
            assert float(ea["std_mm"]) > 0 and float(ea["iqr_mm"]) > 0


def test_4d_patients_are_averaged_over_their_states_and_the_bars_show_it(study):
    folder, _ = study
    s = read_study(folder)
    summary = patient_summary(s)
    runs = [r for r in s.runs if r.patient == ODD and r.optimizer == "basic-ga"]
    per_state = [np.mean([r.rms_mm["liver"] for r in runs if r.state == st]) for st in ("phase1", "phase2")]
    stds = [np.std([r.rms_mm["liver"] for r in runs if r.state == st], ddof=1) for st in ("phase1", "phase2")]
    got = summary[(ODD, "basic-ga")]
    assert got["rms_mm"]["liver"] == pytest.approx(np.mean(per_state))
    assert got["std_mm"]["liver"] == pytest.approx(np.mean(stds))
    assert got["evaluations"] == 900 and got["states"] == 2 and got["runs"] == 20
    assert summary[(ODD, "nelder-mead")]["std_mm"]["liver"] == 0.0  # one run per state: no spread
    fig = bar_figure(summary, "liver", s.patients, s.methods)
    ax = fig.axes[0]
    heights = sorted(round(p.get_height(), 9) for p in ax.patches)
    assert heights == sorted(round(v["rms_mm"]["liver"], 9) for v in summary.values())
    assert fig.respfit_data[(ODD, "basic-ga")] == (got["rms_mm"]["liver"], got["std_mm"]["liver"], 900)
    evals = sorted(y for line in fig.axes[1].lines for y in line.get_ydata())
    assert evals == sorted(v["evaluations"] for v in summary.values())
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_the_error_maps_show_the_best_run_of_the_largest_motion(study):
    folder, _ = study
    s = read_study(folder)
    run = s.map_run(ODD)
    assert run.state == "phase2"  # larger no-motion error
    same_state = [r for r in s.runs if r.patient == ODD and r.state == "phase2"]
    assert run.total_rms_mm() == min(r.total_rms_mm() for r in same_state)


def test_report_page_is_escaped_and_references_existing_figures(study):
    folder, page = study
    text = page.read_text(encoding="utf-8")
    assert "P<2>&" not in text and html.escape(ODD) in text
    assert html.escape("trial<1>") in text and "<h1>Study trial&lt;1&gt;</h1>" in text
    s = read_study(folder)
    assert f"{len(s.runs)} runs" in text and "respfit " in text and "UTC" in text
    srcs = re.findall(r'<img src="([^"]+)"', text)
    assert len(srcs) == len([f for f in (folder / "figures").iterdir() if f.suffix == ".png"]) == 7
    for src in srcs:
        assert not src.startswith("/") and (folder / html.unescape(src)).is_file()
    assert "Holm" in text and "mann-whitney-u" in text and "wilcoxon-one-sample" in text


def test_organ_names_come_from_the_header(tmp_path):
    folder = write_study(tmp_path / "other", [e for e in entries(("lung", "kidney")) if e[0] == "P1"],
                         organs=("lung", "kidney"))
    write_study_report(folder, maps=False)
    names = {f.name for f in (folder / "figures").iterdir()}
    assert {"bars_lung.png", "bars_kidney.png"} <= names
    assert {r["organ"] for r in read_stats(folder)} == {"lung", "kidney"}


def test_maps_that_cannot_be_drawn_are_noted_not_hidden(tmp_path, caplog):
    folder = write_study(tmp_path / "s", [e for e in entries() if e[0] == "P1"])

    def missing_bundle(run, source):
        raise BundleError(f"{run['problem']['bundle']}: no such bundle")

    page = write_study_report(folder, error_maps=missing_bundle)
    text = page.read_text(encoding="utf-8")
    assert "error maps of P1 not drawn: /nonexistent/bundle: no such bundle" in text
    assert "not drawn" in caplog.text
    assert not list((folder / "figures").glob("error_maps_*"))


def test_a_second_report_replaces_the_first(tmp_path):
    folder = write_study(tmp_path / "s", [e for e in entries() if e[0] == "P1"])
    write_study_report(folder, maps=False)
    (folder / "figures" / "stale.png").write_bytes(b"x")
    write_study_report(folder, maps=False)
    assert not (folder / "figures" / "stale.png").exists()


@pytest.mark.parametrize("edit, message", [
    (lambda d: (d / "runs.csv").unlink(), "runs.csv: missing"),
    (lambda d: (d / "runs.csv").write_text("run_id,patient\nx,y\n"), "the header lacks state"),
    (lambda d: (d / "runs.csv").write_text((d / "runs.csv").read_text(encoding="utf-8").replace(",600,", ",many,", 1)),
     "line 2: column 'evaluations' holds 'many'"),
    (lambda d: next((d / "runs").iterdir()).write_text("{}"), "is not a respfit-fit/2 fit result"),
    (lambda d: next((d / "runs").iterdir()).unlink(), "run file named in runs.csv is missing"),
])
def test_bad_study_folders_are_named_in_the_error(tmp_path, edit, message):
    folder = write_study(tmp_path / "s", [e for e in entries() if e[0] == "P1"])
    edit(folder)
    with pytest.raises(InputError, match=re.escape(message)):
        write_study_report(folder, maps=False)
    assert not (folder / "report.html").exists() and not (folder / "figures").exists()
    assert not [p for p in folder.iterdir() if p.name.startswith(".")]


# -- end to end: a study folder made of real fits of the toy bundle ---------------------

@pytest.mark.slow
def test_a_study_of_real_fits_gets_its_maps_from_the_rebuilt_problems(toy_bundle, tmp_path):
    import json

    from respfit.fit import FitPlan, fit
    from respfit.optimizers import get_optimizer

    folder = tmp_path / "toy-study"
    (folder / "runs").mkdir(parents=True)
    header = ["run_id", "patient", "state", "optimizer", "seed", "evaluations", "wall_time_s", "stop_reason"]
    rows = []
    for optimizer, seeds, budget, settings in (("adaptive-ea", (0, 1, 2), 32, {"population_size": 16}),
                                               ("nelder-mead", (0,), 16, {})):
        for seed in seeds:
            run_id = f"toy-exhale-{optimizer}-{seed}"
            res = fit(toy_bundle.path, output=folder / "runs" / f"{run_id}.json",
                      optimizer=get_optimizer(optimizer, **settings), plan=FitPlan(budget=budget, seed=seed),
                      workers=1)
            (r,) = res["runs"]
            organs = res["objectives"]
            row = [run_id, "toy", r["state"], optimizer, seed, r["evaluations"], r["wall_time_s"], r["stop_reason"]]
            for o in organs:
                row += [r["identity"][o]["rms_mm"], r["best"][o]["rms_mm"], r["best"][o]["mean_mm"],
                        r["best"][o]["hausdorff_mm"]]
            rows.append(row + [f"runs/{run_id}.json"])
    for o in organs:
        header += [f"identity_{o}_rms_mm", f"{o}_rms_mm", f"{o}_mean_mm", f"{o}_hausdorff_mm"]
    with open(folder / "runs.csv", "w", newline="") as handle:
        csv.writer(handle).writerows([header + ["result"], *rows])

    page = write_study_report(folder)
    text = page.read_text(encoding="utf-8")
    assert "4 runs" in text and "not drawn" not in text
    (w, h), size = png_size(folder / "figures" / "error_maps_toy.png")
    assert w > 600 and size > 20_000
    stats = read_stats(folder)
    nm = [r for r in stats if r["method"] == "nelder-mead"]
    assert len(nm) == len(organs) and all(r["test"] in ("wilcoxon-one-sample", "") for r in nm)
    # three runs cannot reach p < 0.05 in a two-sided signed-rank test (smallest p is 0.25)
    assert all(r["significant"] in ("False", "") for r in nm)
    ea = json.loads((folder / "runs" / "toy-exhale-adaptive-ea-0.json").read_text(encoding="utf-8"))
    assert ea["runs"][0]["history"][-1]["weights"] is not None


def test_the_study_name_comes_from_study_json_when_present(tmp_path):
    import json

    folder = write_study(tmp_path / "s", [e for e in entries() if e[0] == "P1"])
    assert read_study(folder).name == "s"
    (folder / "study.json").write_text(json.dumps({"format": "respfit-study/1", "spec": {"name": "vidal <2012>"}}))
    assert read_study(folder).name == "vidal <2012>"
    text = write_study_report(folder, maps=False).read_text(encoding="utf-8")
    assert "<h1>Study vidal &lt;2012&gt;</h1>" in text


def test_link_violations_and_the_mutation_spread_are_reported_when_the_runs_carry_them(tmp_path):
    import json

    folder = write_study(tmp_path / "s", [e for e in entries() if e[0] == "P1" and e[2] in ("adaptive-ea", "basic-ga")])
    table = folder / "runs.csv"
    with open(table, newline="") as handle:
        rows = list(csv.DictReader(handle))
    header = list(rows[0])
    extra = [c for o in ("diaphragm", "liver") for c in (f"{o}_violated_fraction", f"{o}_max_violation_mm")]
    for k, row in enumerate(rows):  # the liver's cells left empty on the basic GA's runs: not reported
        ga = row["optimizer"] == "basic-ga"
        row.update({"diaphragm_violated_fraction": 0.01 * k, "diaphragm_max_violation_mm": 2.0 + k,
                    "liver_violated_fraction": "" if ga else 0.1, "liver_max_violation_mm": "" if ga else 4.0})
        run_file = folder / row["result"]
        data = json.loads(run_file.read_text())
        for g, h in enumerate(data["runs"][0]["history"]):  # the adaptive EA's sigma, shrinking
            if not ga:
                h["info"] = {"sigma_quantiles": {"q10": 0.1 / (g + 1), "median": 0.2 / (g + 1), "q90": 0.3 / (g + 1)}}
        run_file.write_text(json.dumps(data))
    with open(table, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=header[:-1] + extra + ["result"])
        writer.writeheader()
        writer.writerows(rows)
    summary = patient_summary(read_study(folder))
    ea_rows = [k for k, r in enumerate(rows) if r["optimizer"] == "adaptive-ea"]
    ea = summary[("P1", "adaptive-ea")]
    assert ea["violated_fraction"]["diaphragm"] == pytest.approx(np.median([0.01 * k for k in ea_rows]))
    assert ea["max_violation_mm"] == {"diaphragm": 2.0 + max(ea_rows), "liver": 4.0}
    assert set(summary[("P1", "basic-ga")]["violated_fraction"]) == {"diaphragm"}
    page = write_study_report(folder, maps=False).read_text()
    assert "The model at the best parameters" in page and "liver links outside limits (median %)" in page
    assert "figures/sigma_P1.png" in page
    (w, h), size = png_size(folder / "figures" / "sigma_P1.png")
    assert w >= 400 and size > 10_000


def test_a_study_without_violation_columns_reports_no_violations_table(study):
    folder, page = study
    assert "The model at the best parameters" not in page.read_text()
    assert all(r.violated_fraction == {} for r in read_study(folder).runs)


def test_the_pool_of_all_problems_finds_what_it_should(study):
    folder, page = study
    with open(folder / "statistics_pooled.csv", newline="") as handle:
        rows = {(r["organ"], r["method"]): r for r in csv.DictReader(handle)}
    assert set(rows) == {(o, m) for o in ("diaphragm", "liver") for m in ("basic-ga", "random-search", "nelder-mead")}
    for organ in ("diaphragm", "liver"):
        ga = rows[(organ, "basic-ga")]  # 3 problems x 10 seeds, every problem's GA clearly worse
        assert ga["problems"] == "3" and ga["n"] == ga["adaptive_n"] == "30" and ga["problems_adaptive_lower"] == "3"
        assert float(ga["p_holm"]) < 1e-6 and ga["significant"] == "True" and ga["direction"] == "adaptive lower"
        assert float(ga["median_ratio"]) > float(ga["adaptive_median_ratio"])
        rs = rows[(organ, "random-search")]  # the null case
        assert rs["significant"] == "False" and float(rs["p_value"]) > 0.5
        nm = rows[(organ, "nelder-mead")]  # one run per problem: 3 values in its pool
        assert nm["n"] == "3" and nm["test"] == "mann-whitney-u"
    assert "Over all problems" in page.read_text()


def test_the_bar_legend_covers_no_bar_and_the_diamonds_leave_the_frame_alone():
    summary = {(p, m): {"rms_mm": {"liver": 2.0 + i}, "std_mm": {"liver": 0.5}, "evaluations": 20000}
               for p in ("A", "B") for i, m in enumerate(("adaptive-ea", "basic-ga", "cma", "random-search"))}
    fig = bar_figure(summary, "liver", ["A", "B"], ["adaptive-ea", "basic-ga", "cma", "random-search"])
    fig.canvas.draw()
    ax, ev_ax = fig.axes
    legend = fig.legends[0].get_window_extent()
    assert not legend.overlaps(ax.get_window_extent())  # below the axes: no bar, no error bar under it
    assert ev_ax.get_ylim()[1] > 1.05 * 20000  # the diamonds at the budget sit below the top frame


def test_a_study_view_renders_in_a_real_browser(study):
    from browser import chromium_path, open_page

    if chromium_path() is None:
        pytest.skip("no Chromium on this machine (apt-get install chromium; .ci/run installs it)")
    folder, page = study
    link = re.findall(r'href="(figures/views/[^"]+/index.html)"', page.read_text(encoding="utf-8"))[0]
    with open_page((folder / html.unescape(link)).as_uri()) as view:
        assert view.wait_for("window.respfitViewer && (window.respfitViewer.ready || "
                             "window.respfitViewer.errors.length > 0)")
        assert view.evaluate("window.respfitViewer.errors") == []
        runs = view.evaluate("Array.from(document.querySelectorAll('#view-state option')).map(o => o.textContent)")
        assert sum(r.startswith("basic-ga seed") for r in runs) == len(SEEDS)  # every run can be chosen
        problems = [p for p in view.problems if "GL Driver Message" not in p]
        assert problems == []
