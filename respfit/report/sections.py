"""The study report's sections, as data: one :class:`Section` per heading of
``report.html``, in page order, each with what it draws and what it tabulates.

A new figure or table in the study report is one entry of :data:`SECTIONS` (and the
function it names); :func:`respfit.report.study.write_study_report` draws every
section's figures into ``figures/`` and :func:`respfit.report.html.study_page` lays the
sections out, neither knowing what the sections are.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable, Iterator

from ..errors import RespfitError
import numpy as np

from .markup import num, p_value, slug, table
from .statistics import ALPHA

log = logging.getLogger("respfit.report")

__all__ = ["ReportContext", "Figure", "Section", "SECTIONS"]


@dataclass
class ReportContext:
    """Everything a section reads: the study (:class:`respfit.report.study.Study`), its
    per-patient summary, the statistics rows (per problem and pooled), the adaptive
    methods, whether error maps are drawn and how (``error_maps``), and the notes the
    sections add (shown under the title)."""

    study: object
    summary: dict
    statistics: list
    pooled: list
    adaptive: list
    maps: bool = True
    error_maps: Callable | None = None
    notes: list = field(default_factory=list)

    @property
    def organs(self) -> list:
        return list(self.study.organs)


@dataclass(frozen=True)
class Figure:
    """One figure a section draws: ``name`` (the parts of its file name in figures/),
    the matplotlib figure (or a callable that writes the PNG to a path and returns a
    caption suffix) and its caption."""

    name: tuple
    figure: object
    caption: str


@dataclass(frozen=True)
class Section:
    """One heading of the report. ``intro``: a paragraph (text, or a function of the
    context; HTML). ``figures``: ``ctx -> iterable of Figure`` (drawn into figures/).
    ``files``: ``(ctx, folder) -> iterable of (path relative to folder, link text)``:
    pages of their own written into the figures folder and linked from the report.
    ``body``: ``ctx -> HTML`` after the figures (tables). ``level``: the heading level.
    ``optional``: left out of the page when it has no figures and no body. ``empty``:
    the text shown when it has figures to draw but drew none."""

    key: str
    title: str
    intro: str | Callable = ""
    figures: Callable[[ReportContext], Iterator[Figure]] | None = None
    files: Callable | None = None
    body: Callable[[ReportContext], str] | None = None
    level: int = 2
    optional: bool = False
    empty: str | None = None

    def intro_html(self, ctx: ReportContext) -> str:
        text = self.intro(ctx) if callable(self.intro) else self.intro
        return f"<p>{text}</p>" if text else ""


# ------------------------------------------------------------------ figures


def bar_figures(ctx: ReportContext):
    from .figures import bar_figure

    for organ in ctx.organs:
        yield Figure(("bars", organ), bar_figure(ctx.summary, organ, ctx.study.patients, ctx.study.methods),
                     f"{organ}: mean final E_RMS per patient and method (error bars: standard deviation over seeds; "
                     "4D patients averaged over their states); diamonds: mean evaluations (right axis)")


def convergence_figures(ctx: ReportContext):
    from .figures import study_convergence_figure

    study = ctx.study
    for patient in study.patients:
        for state in study.states(patient):
            runs = [r for r in study.runs if r.patient == patient and r.state == state]
            curves = {m: [study.record(r) for r in runs if r.optimizer == m] for m in study.methods}
            curves = {m: c for m, c in curves.items() if c}
            for organ in ctx.organs:  # the field-of-view rule: the share of the surface left out
                left_out = max((rec["best"][organ].get("fov_excluded_fraction") or 0.0
                                for c in curves.values() for rec in c), default=0.0)
                if left_out > 0:
                    ctx.notes.append(f"{patient} {state}: the target {organ} is cut by its image border; up to "
                                     f"{100 * left_out:.1f}% of the fitted {organ} surface was left out of E_RMS "
                                     "(the field-of-view rule)")
                    log.info("report: %s", ctx.notes[-1])
            fig = study_convergence_figure(curves, ctx.organs, runs[0].identity_rms_mm, title=f"{patient} {state}")
            yield Figure(("convergence", patient, state), fig, f"{patient}, {state}")


def sigma_figures(ctx: ReportContext):
    from .figures import sigma_figure

    study = ctx.study
    for patient in study.patients:  # the mutation spread of the methods that record it
        runs = [r for r in study.runs if r.patient == patient]
        fig = sigma_figure({m: [study.record(r) for r in runs if r.optimizer == m] for m in study.methods},
                           title=patient)
        if fig is not None:
            yield Figure(("sigma", patient), fig, f"{patient}: mutation sigma over generations")


def error_map_figures(ctx: ReportContext):
    from .errormaps import before_after_panels, render_error_maps, run_error_maps

    if not ctx.maps:
        return
    study = ctx.study
    error_maps = ctx.error_maps or run_error_maps
    for patient in study.patients:
        run = study.map_run(patient)
        log.info("report: error maps of %s from run %s", patient, run.run_id)
        try:
            before, after = error_maps(study.record(run), source=f"{run.result}")
        except RespfitError as exc:  # e.g. a missing or changed bundle: the rest of the report stands
            ctx.notes.append(f"error maps of {patient} not drawn: {exc}")
            log.warning("error maps of %s not drawn: %s", patient, exc)
            continue
        panels = before_after_panels(before, after, ctx.organs, study.record(run))

        def render(path, panels=panels, run=run):
            vmax = render_error_maps(path, panels, ncols=len(ctx.organs),
                                     title=f"{patient} {run.state}: {run.optimizer} seed {run.seed} (run {run.run_id})")
            return f": blue 0 mm to red {vmax:.1f} mm"

        yield Figure(("error_maps", patient), render,
                     f"{patient}, state {run.state}, run {run.run_id} ({run.optimizer}, seed {run.seed})")


def _run_maps(ctx: ReportContext, records: list) -> list:
    """``(before, after)`` error maps of each run record of one problem: the problem
    rebuilt once from the first run's spec (the maps do not depend on the weighting),
    or ``ctx.error_maps`` per run when the caller gives one."""
    if ctx.error_maps is not None:
        return [ctx.error_maps(r, source=r["_result"].get("_path", "run")) for r in records]
    import numpy as np

    from ..problem import ProblemSpec, build_problem

    problem = build_problem(ProblemSpec.from_dict(records[0]["problem"], source="study run"))
    before = problem.error_surfaces(None)
    return [(before, problem.error_surfaces(np.asarray(r["best_vector"], dtype=np.float64))) for r in records]


def view_pages(ctx: ReportContext, folder):
    """One 3D view per problem (patient, state), in ``folder/views/``: every run's fitted
    surfaces, chosen by method and seed, coloured by their error or the no-motion error
    (the view of ``respfit show``, :mod:`respfit.report.viewer`). Yields (link, text)."""
    from .viewer import view_data, write_assets, write_index

    if not ctx.maps:
        return
    study = ctx.study
    views = folder / "views"
    write_assets(views)
    for patient in study.patients:
        for state in study.states(patient):
            runs = [r for r in study.runs if r.patient == patient and r.state == state]
            records = [study.record(r) for r in runs]
            try:
                maps = _run_maps(ctx, records)
            except RespfitError as exc:  # e.g. a missing bundle: the rest of the report stands
                ctx.notes.append(f"3D view of {patient} {state} not drawn: {exc}")
                log.warning("3D view of %s %s not drawn: %s", patient, state, exc)
                continue
            before = maps[0][0]
            states = [(f"{r.optimizer} seed {r.seed}", (k + 1) / (len(runs) + 1),
                       {o: (after[o][0].vertices, after[o][1], before[o][1]) for o in ctx.organs})
                      for k, (r, (_, after)) in enumerate(zip(runs, maps))]
            vmax = max(float(np.nanmax(d, initial=0.0)) for _, _, per in states for o in ctx.organs
                       for d in per[o][1:])
            view = view_data(organs=ctx.organs, reference="no motion", surfaces={o: before[o][0] for o in ctx.organs},
                             states=states, vmax=vmax)
            page = slug(f"{patient}__{state}")
            lines = [f"{r.optimizer} seed {r.seed}: " + ", ".join(f"{o} {r.rms_mm[o]:.3f} mm" for o in ctx.organs)
                     for r in runs]
            write_index(views / page, title=f"{study.name}: {patient} {state}", view=view, figures=[],
                        summary="final E_RMS per run (choose the run with 'state'):\n" + "\n".join(lines),
                        assets="../")
            yield f"views/{page}/index.html", f"{patient}, {state}: {len(runs)} runs ({', '.join(study.methods)})"


# ------------------------------------------------------------------ tables


def _yes_no(v) -> str:
    return "" if v == "" else ("yes" if v else "no")


def final_errors_table(ctx: ReportContext) -> str:
    organs = ctx.organs
    headers = ["patient", "method", "runs", "states"] + [f"{o} E_RMS mm (mean ± std)" for o in organs] \
        + ["mean evaluations"]
    rows = [[("t", patient), ("t", method), s["runs"], s["states"]]
            + [f"{s['rms_mm'][o]:.3f} ± {s['std_mm'][o]:.3f}" for o in organs] + [f"{s['evaluations']:.0f}"]
            for (patient, method), s in ctx.summary.items()]
    return table(headers, rows)


def link_violation_table(ctx: ReportContext) -> str:
    with_links = [(k, s) for k, s in ctx.summary.items() if s.get("violated_fraction")]
    if not with_links:
        return ""
    link_organs = [o for o in ctx.organs if any(o in s["violated_fraction"] for _, s in with_links)]
    headers = ["patient", "method"] + [f"{o} links outside limits (median %)" for o in link_organs] \
        + [f"{o} largest residual mm" for o in link_organs]
    rows = [[("t", patient), ("t", method)]
            + [num(100 * s["violated_fraction"][o], 2) if o in s["violated_fraction"] else "" for o in link_organs]
            + [num(s["max_violation_mm"][o]) if o in s["max_violation_mm"] else "" for o in link_organs]
            for (patient, method), s in with_links]
    return table(headers, rows)


def statistics_intro(ctx: ReportContext) -> str:
    return ("Per problem (patient, state) and organ, the final E_RMS of the adaptive method against each other "
            "method's: two-sided Mann-Whitney U test; against a method with a single run on the problem (a "
            "deterministic method), the two-sided one-sample Wilcoxon signed-rank test of the adaptive runs' "
            "differences from that value. p values are corrected with Holm's step-down method over all "
            f"{sum(1 for r in ctx.statistics if r.get('test'))} tests of the study; significant: corrected p &lt; "
            f"{ALPHA}. Direction from the medians. Stability: the standard deviation (ddof=1) and interquartile "
            "range over seeds.")


def statistics_table(ctx: ReportContext) -> str:
    by_key = {(r["patient"], r["state"], r["organ"], r["method"]): r for r in ctx.statistics}
    headers = ["patient", "state", "organ", "method", "n", "median mm", "IQR mm", "std mm", "adaptive",
               "adaptive n", "adaptive median mm", "adaptive IQR mm", "adaptive std mm", "test", "p", "p (Holm)",
               "significant", "direction"]
    rows, classes = [], []
    for r in ctx.statistics:
        if r["role"] != "other" or not r["compared_with"]:
            continue
        a = by_key[(r["patient"], r["state"], r["organ"], r["compared_with"])]
        rows.append([("t", r["patient"]), ("t", r["state"]), ("t", r["organ"]), ("t", r["method"]), r["n"],
                     num(r["median_mm"]), num(r["iqr_mm"]), num(r["std_mm"]), ("t", r["compared_with"]), a["n"],
                     num(a["median_mm"]), num(a["iqr_mm"]), num(a["std_mm"]), ("t", r["test"] or "none"),
                     p_value(r["p_value"]), p_value(r["p_holm"]), _yes_no(r["significant"]), ("t", r["direction"])])
        classes.append("sig" if r["significant"] is True else "")
    out = table(headers, rows, classes=classes) if rows else \
        "<p>No tests: the study has no adaptive method, or no other method on the same problems.</p>"
    return out + '\n<p>All rows, with the adaptive runs\' own spreads: <a href="statistics.csv">statistics.csv</a>.</p>'


def pooled_intro(ctx: ReportContext) -> str:
    return ("Per organ, each run's final E_RMS divided by its problem's no-motion E_RMS, pooled over the problems "
            "both methods ran, and compared with the two-sided Mann-Whitney U test; p values Holm-corrected over "
            f"these {sum(1 for r in ctx.pooled if r.get('test'))} tests. A few seeds per problem cannot separate "
            "methods whose differences are a fraction of their spread; the pool of all problems can. <a "
            'href="statistics_pooled.csv">statistics_pooled.csv</a>.')


def pooled_table(ctx: ReportContext) -> str:
    if not ctx.pooled:
        return ""
    headers = ["organ", "method", "adaptive", "problems", "n", "median ratio", "adaptive n",
               "adaptive median ratio", "problems adaptive lower", "p", "p (Holm)", "significant", "direction"]
    rows, classes = [], []
    for r in ctx.pooled:
        rows.append([("t", r["organ"]), ("t", r["method"]), ("t", r["compared_with"]), r["problems"], r["n"],
                     num(r["median_ratio"]), r["adaptive_n"], num(r["adaptive_median_ratio"]),
                     f"{r['problems_adaptive_lower']} of {r['problems']}", p_value(r["p_value"]),
                     p_value(r["p_holm"]), _yes_no(r["significant"]), ("t", r["direction"])])
        classes.append("sig" if r["significant"] is True else "")
    return table(headers, rows, classes=classes)


# ------------------------------------------------------------------ the page, in order

#: The sections of report.html, in page order.
SECTIONS: tuple[Section, ...] = (
    Section("final", "Final errors per patient and method",
            "Mean final E_RMS and standard deviation over seeds (mm); a patient with several target states is "
            "averaged over them (per-state means and per-state standard deviations, each averaged).",
            figures=bar_figures, body=final_errors_table),
    Section("links", "The model at the best parameters",
            "The share of each organ's links outside their limits when the model has run at a run's best "
            "parameters (median over the method's runs), and the largest residual (over its runs): how far the "
            "scored shape is from one the material limits allow (docs/method.md section 6).",
            body=link_violation_table, optional=True),
    Section("statistics", "Is the adaptive method more accurate and more stable?", statistics_intro,
            body=statistics_table),
    Section("pooled", "Over all problems", pooled_intro, body=pooled_table, level=3, optional=True),
    Section("convergence", "Convergence",
            "Per problem and organ: the median over runs (line) and the interquartile band of the error at the "
            "best weighted fitness against evaluations; a run that stopped early keeps its final value; dashed: "
            "no motion.", figures=convergence_figures),
    Section("sigma", "Mutation spread",
            "Per patient and method whose optimiser records it (the adaptive EA; the basic GA's is fixed): the "
            "mutation sigma of the generation's individuals (unit-cube units, log scale) against generations; "
            "line: the median over runs and states of each generation's median sigma; band: the medians of its "
            "10% and 90% quantiles.", figures=sigma_figures, optional=True),
    Section("views", "3D views",
            "Per problem, every run's fitted surfaces in the browser (rotate, zoom, organs on and off, colour by "
            "the fitted or the no-motion error); choose a run by method and seed.", files=view_pages, optional=True),
    Section("maps", "Error maps",
            "Per patient: the state with the largest no-motion error (summed over organs) and its run with the "
            "lowest final E_RMS summed over organs (over all methods and seeds). Each vertex's distance to the "
            "target surface; one colour scale per patient, blue for no error to red for the largest.",
            figures=error_map_figures, empty="No error maps drawn."),
)
