"""report.html: one self-contained page (images referenced relative to it).

Every piece of text from the study (names of patients, states, methods, messages)
passes through :func:`html.escape`.
"""

from __future__ import annotations

import html
import math

from .statistics import ALPHA

_STYLE = """
body { font-family: sans-serif; margin: 2em auto; max-width: 80em; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 2em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 0.2em 0.5em; text-align: right; }
th { background: #f2f2f2; } td.t { text-align: left; }
tr.sig td { background: #eef7ee; }
figure { display: inline-block; margin: 0.5em; vertical-align: top; }
figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { font-size: 0.8em; max-width: 60em; }
.note { color: #a33; }
"""


def _e(text) -> str:
    return html.escape(str(text), quote=True)


def _num(v, digits: int = 3) -> str:
    if v is None or v == "" or (isinstance(v, float) and math.isnan(v)):
        return ""
    return f"{v:.{digits}f}"


def _p(v) -> str:
    if v is None or v == "" or (isinstance(v, float) and math.isnan(v)):
        return ""
    return f"{v:.2e}" if v < 1e-3 else f"{v:.4f}"


def table(headers, rows, *, classes=None) -> str:
    """An HTML table; ``rows`` of already formatted cells (strings are escaped here;
    a cell ``("t", text)`` is left-aligned text)."""
    out = ["<table>", "<tr>" + "".join(f"<th>{_e(h)}</th>" for h in headers) + "</tr>"]
    for i, row in enumerate(rows):
        cls = f' class="{_e(classes[i])}"' if classes and classes[i] else ""
        cells = []
        for c in row:
            if isinstance(c, tuple):
                cells.append(f'<td class="t">{_e(c[1])}</td>')
            else:
                cells.append(f"<td>{_e(c)}</td>")
        out.append(f"<tr{cls}>" + "".join(cells) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def figures_html(items) -> str:
    """``[(relative src, caption), ...]`` -> figure elements."""
    return "\n".join(f'<figure><img src="{_e(src)}" alt="{_e(caption)}"><figcaption>{_e(caption)}</figcaption>'
                     "</figure>" for src, caption in items)


def study_page(*, name: str, date: str, version: str, study, summary: dict, statistics: list, adaptive: list,
               figures: dict, notes: list, pooled: list = ()) -> str:
    """The study report page. summary : :func:`respfit.report.study.patient_summary`;
    statistics : the rows of statistics.csv; pooled : those of statistics_pooled.csv;
    figures : ``{"bars"|"convergence"|"sigma"|"maps": [(src, caption)]}``."""
    organs = list(study.organs)
    n_runs = len(study.runs)
    parts = [f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
             f"<title>{_e(name)}: respfit study report</title><style>{_STYLE}</style></head><body>",
             f"<h1>Study {_e(name)}</h1>",
             f"<p>Generated {_e(date)} by respfit {_e(version)}. {n_runs} runs: {len(study.patients)} patient(s) "
             f"({_e(', '.join(study.patients))}), methods {_e(', '.join(study.methods))}; organs "
             f"{_e(', '.join(organs))}. Adaptive method(s) (optimiser class declares adaptive fitness): "
             f"{_e(', '.join(adaptive) or 'none')}.</p>"]
    for note in notes:
        parts.append(f'<p class="note">{_e(note)}</p>')

    parts.append("<h2>Final errors per patient and method</h2>")
    parts.append("<p>Mean final E_RMS and standard deviation over seeds (mm); a patient with several target states "
                 "is averaged over them (per-state means and per-state standard deviations, each averaged).</p>")
    parts.append(figures_html(figures.get("bars", [])))
    headers = ["patient", "method", "runs", "states"] + [f"{o} E_RMS mm (mean ± std)" for o in organs] \
        + ["mean evaluations"]
    rows = []
    for (patient, method), s in summary.items():
        rows.append([("t", patient), ("t", method), s["runs"], s["states"]]
                    + [f"{s['rms_mm'][o]:.3f} ± {s['std_mm'][o]:.3f}" for o in organs] + [f"{s['evaluations']:.0f}"])
    parts.append(table(headers, rows))

    with_links = [(k, s) for k, s in summary.items() if s.get("violated_fraction")]
    if with_links:
        parts.append("<h2>The model at the best parameters</h2>")
        parts.append("<p>The share of each organ's links outside their limits when the model has run at a run's "
                     "best parameters (median over the method's runs), and the largest residual (over its runs): "
                     "how far the scored shape is from one the material limits allow (docs/method.md section "
                     "6).</p>")
        link_organs = [o for o in organs if any(o in s["violated_fraction"] for _, s in with_links)]
        headers = ["patient", "method"] + [f"{o} links outside limits (median %)" for o in link_organs] \
            + [f"{o} largest residual mm" for o in link_organs]
        rows = [[("t", patient), ("t", method)]
                + [_num(100 * s["violated_fraction"][o], 2) if o in s["violated_fraction"] else "" for o in link_organs]
                + [_num(s["max_violation_mm"][o]) if o in s["max_violation_mm"] else "" for o in link_organs]
                for (patient, method), s in with_links]
        parts.append(table(headers, rows))

    parts.append("<h2>Is the adaptive method more accurate and more stable?</h2>")
    parts.append(
        "<p>Per problem (patient, state) and organ, the final E_RMS of the adaptive method against each other "
        "method's: two-sided Mann-Whitney U test; against a method with a single run on the problem (a "
        "deterministic method), the two-sided one-sample Wilcoxon signed-rank test of the adaptive runs' "
        "differences from that value. p values are corrected with Holm's step-down method over all "
        f"{sum(1 for r in statistics if r.get('test'))} tests of the study; significant: corrected p &lt; {ALPHA}. "
        "Direction from the medians. Stability: the standard deviation (ddof=1) and interquartile range over "
        "seeds.</p>")
    by_key = {(r["patient"], r["state"], r["organ"], r["method"]): r for r in statistics}
    headers = ["patient", "state", "organ", "method", "n", "median mm", "IQR mm", "std mm", "adaptive",
               "adaptive n", "adaptive median mm", "adaptive IQR mm", "adaptive std mm", "test", "p", "p (Holm)",
               "significant", "direction"]
    rows, classes = [], []
    for r in statistics:
        if r["role"] != "other" or not r["compared_with"]:
            continue
        a = by_key[(r["patient"], r["state"], r["organ"], r["compared_with"])]
        rows.append([("t", r["patient"]), ("t", r["state"]), ("t", r["organ"]), ("t", r["method"]), r["n"],
                     _num(r["median_mm"]), _num(r["iqr_mm"]), _num(r["std_mm"]), ("t", r["compared_with"]), a["n"],
                     _num(a["median_mm"]), _num(a["iqr_mm"]), _num(a["std_mm"]), ("t", r["test"] or "none"),
                     _p(r["p_value"]), _p(r["p_holm"]),
                     "" if r["significant"] == "" else ("yes" if r["significant"] else "no"), ("t", r["direction"])])
        classes.append("sig" if r["significant"] is True else "")
    parts.append(table(headers, rows, classes=classes) if rows else
                 "<p>No tests: the study has no adaptive method, or no other method on the same problems.</p>")
    parts.append('<p>All rows, with the adaptive runs\' own spreads: <a href="statistics.csv">statistics.csv</a>.</p>')
    if pooled:
        parts.append("<h3>Over all problems</h3>")
        parts.append(
            "<p>Per organ, each run's final E_RMS divided by its problem's no-motion E_RMS, pooled over the problems "
            "both methods ran, and compared with the two-sided Mann-Whitney U test; p values Holm-corrected over "
            f"these {sum(1 for r in pooled if r.get('test'))} tests. A few seeds per problem cannot separate methods "
            "whose differences are a fraction of their spread; the pool of all problems can. <a "
            'href="statistics_pooled.csv">statistics_pooled.csv</a>.</p>')
        headers = ["organ", "method", "adaptive", "problems", "n", "median ratio", "adaptive n",
                   "adaptive median ratio", "problems adaptive lower", "p", "p (Holm)", "significant", "direction"]
        rows, classes = [], []
        for r in pooled:
            rows.append([("t", r["organ"]), ("t", r["method"]), ("t", r["compared_with"]), r["problems"], r["n"],
                         _num(r["median_ratio"]), r["adaptive_n"], _num(r["adaptive_median_ratio"]),
                         f"{r['problems_adaptive_lower']} of {r['problems']}", _p(r["p_value"]), _p(r["p_holm"]),
                         "" if r["significant"] == "" else ("yes" if r["significant"] else "no"),
                         ("t", r["direction"])])
            classes.append("sig" if r["significant"] is True else "")
        parts.append(table(headers, rows, classes=classes))

    parts.append("<h2>Convergence</h2>")
    parts.append("<p>Per problem and organ: the median over runs (line) and the interquartile band of the error at "
                 "the best weighted fitness against evaluations; a run that stopped early keeps its final value; "
                 "dashed: no motion.</p>")
    parts.append(figures_html(figures.get("convergence", [])))

    if figures.get("sigma"):
        parts.append("<h2>Mutation spread</h2>")
        parts.append("<p>Per patient and method whose optimiser records it (the adaptive EA; the basic GA's is "
                     "fixed): the mutation sigma of the generation's individuals (unit-cube units, log scale) "
                     "against generations; line: the median over runs and states of each generation's median "
                     "sigma; band: the medians of its 10% and 90% quantiles.</p>")
        parts.append(figures_html(figures["sigma"]))

    parts.append("<h2>Error maps</h2>")
    parts.append("<p>Per patient: the state with the largest no-motion error (summed over organs) and its run with "
                 "the lowest final E_RMS summed over organs (over all methods and seeds). Each vertex's distance to "
                 "the target surface; one colour scale per patient, blue for no error to red for the largest.</p>")
    parts.append(figures_html(figures.get("maps", [])) or "<p>No error maps drawn.</p>")
    parts.append("</body></html>\n")
    return "\n".join(parts)
