"""Figures of fits and studies (matplotlib figures; :func:`save_figure` writes PNG).

Every function returns a :class:`matplotlib.figure.Figure` (drawn with the
non-interactive Agg backend) so that a caller can inspect what was drawn before
saving it. Organs keep one colour each (:func:`organ_colours`, in the result's
objectives order) and methods one colour each (:func:`method_colours`).

- :func:`fit_convergence_figure`: one fit (``respfit show``): per state, each organ's
  error at the best weighted fitness and its best-so-far error against evaluations,
  the no-motion error dashed; the scalarisation's weights beside it when the runs
  have weights.
- :func:`study_convergence_figure`: one problem of a study: per organ, the median and
  interquartile band over runs of each method's error at the best fitness, on a
  common evaluation grid (:func:`step_values`).
- :func:`bar_figure`: the source's figures 5 and 6, one organ: per patient, a bar per
  method of the mean final E_RMS with the spread as error bar, the mean evaluations
  on the right axis.
- :func:`pareto_figure`: a multi-objective run's final front with the compromise, and
  other optimisers' best points on the same axes.
"""

from __future__ import annotations

import numpy as np

from .errormaps import save_figure

__all__ = ["bar_figure", "fit_convergence_figure", "method_colours", "organ_colours", "pareto_figure",
           "save_figure", "sigma_figure", "step_values", "study_convergence_figure"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def organ_colours(organs) -> dict:
    """``{organ: colour}``: matplotlib's cycle colours C0, C1, ... in ``organs`` order."""
    return {o: f"C{i % 10}" for i, o in enumerate(organs)}


def method_colours(methods) -> dict:
    """``{method: colour}``: the tab10 colours in ``methods`` order (after C0/C1, kept for organs,
    when there are few methods)."""
    methods = list(methods)
    offset = 2 if len(methods) <= 8 else 0
    return {m: f"C{(i + offset) % 10}" for i, m in enumerate(methods)}


def step_values(evaluations, values, grid) -> np.ndarray:
    """A best-so-far curve sampled on ``grid`` (evaluations): at each grid point the
    value of the last history entry with at most that many evaluations; NaN before
    the first entry. A run that stopped early keeps its final value to the grid's end.

    evaluations : (k,) increasing counts; values : (k,) errors (mm); grid : (g,).
    """
    e = np.asarray(evaluations, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    idx = np.searchsorted(e, np.asarray(grid, dtype=np.float64), side="right") - 1
    out = np.full(len(idx), np.nan)
    ok = idx >= 0
    out[ok] = v[idx[ok]]
    return out


def _history_curve(run: dict, organ: str, key: str):
    ev = [h["evaluations"] for h in run["history"]]
    err = [h[key][organ] for h in run["history"]]
    return ev, err


def fit_convergence_figure(result: dict):
    """One fit's convergence: a row per state; left, per organ and run, the error at
    the best weighted fitness (solid, ``best_rms_mm``) and the organ's best-so-far
    error (dotted, ``best_so_far_rms_mm``) against evaluations, the state's no-motion
    error dashed, all in the organ's colour; right (when some run has weights), the
    scalarisation's weight of each organ against evaluations."""
    plt = _pyplot()
    organs = list(result["objectives"])
    colours = organ_colours(organs)
    states = list(dict.fromkeys(r["state"] for r in result["runs"]))
    with_weights = any(h.get("weights") for r in result["runs"] for h in r["history"])
    ncols = 2 if with_weights else 1
    fig, axes = plt.subplots(len(states), ncols, figsize=(6.5 * ncols, 3.6 * len(states)), squeeze=False)
    many = len(result["runs"]) > len(states)
    for row, state in zip(axes, states):
        runs = [r for r in result["runs"] if r["state"] == state]
        ax = row[0]
        for organ in organs:
            c = colours[organ]
            for k, r in enumerate(runs):
                first = k == 0
                ev, err = _history_curve(r, organ, "best_rms_mm")
                ax.plot(ev, err, color=c, lw=1.3, alpha=0.6 if many else 1.0, drawstyle="steps-post",
                        label=f"{organ}: at best fitness" if first else None)
                ev, err = _history_curve(r, organ, "best_so_far_rms_mm")
                ax.plot(ev, err, color=c, lw=1.0, ls=":", alpha=0.6 if many else 1.0, drawstyle="steps-post",
                        label=f"{organ}: best so far" if first else None)
            ax.axhline(runs[0]["identity"][organ]["rms_mm"], color=c, ls="--", lw=0.9,
                       label=f"{organ}: no motion")
        ax.set_title(f"{state}: E_RMS ({len(runs)} run{'s' if len(runs) > 1 else ''})", fontsize=10)
        ax.set_xlabel("evaluations")
        ax.set_ylabel("E_RMS (mm)")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=len(organs))
        if with_weights:
            wax = row[1]
            for organ in organs:
                for k, r in enumerate(runs):
                    pts = [(h["evaluations"], h["weights"][organ]) for h in r["history"] if h.get("weights")]
                    if pts:
                        ev, w = zip(*pts)
                        wax.plot(ev, w, color=colours[organ], lw=1.2, alpha=0.6 if many else 1.0,
                                 drawstyle="steps-post",
                                 label=organ if k == 0 else None)
            wax.set_title(f"{state}: weights of the fitness", fontsize=10)
            wax.set_xlabel("evaluations")
            wax.set_ylabel("weight")
            wax.set_ylim(0, 1)
            wax.grid(alpha=0.3)
            wax.legend(fontsize=7)
    fig.suptitle(f"{result['optimizer']['name']}: convergence (solid: at the best fitness, dotted: best so far, "
                 "dashed: no motion)", fontsize=10)
    fig.tight_layout()
    return fig


def study_convergence_figure(curves: dict, organs, identity: dict | None = None, *, title: str = "",
                             grid_points: int = 200):
    """One problem's convergence per method.

    curves : ``{method: [run, ...]}``, each run a RUN record with ``history``
    (``best_rms_mm`` per organ). identity : ``{organ: no-motion E_RMS mm}`` (dashed).
    Per organ panel and method: the median over the method's runs of the error at the
    best fitness, sampled on a common grid of ``grid_points`` evaluations from 0 to the
    largest count of any run (:func:`step_values`), and the band between the 25th and
    75th percentiles. Returns the figure; ``fig.respfit_data`` holds
    ``{(method, organ): (grid, median, q25, q75)}``.
    """
    plt = _pyplot()
    organs = list(organs)
    methods = list(curves)
    colours = method_colours(methods)
    top = max((h["evaluations"] for runs in curves.values() for r in runs for h in r["history"]), default=1)
    grid = np.linspace(0.0, float(top), grid_points)
    fig, axes = plt.subplots(1, len(organs), figsize=(5.2 * len(organs), 3.8), squeeze=False)
    data = {}
    for ax, organ in zip(axes[0], organs):
        for method in methods:
            runs = [r for r in curves[method] if r["history"]]
            if not runs:
                continue
            Y = np.array([step_values(*_history_curve(r, organ, "best_rms_mm"), grid) for r in runs])
            have = ~np.all(np.isnan(Y), axis=0)
            med = np.full(len(grid), np.nan)
            q25, q75 = med.copy(), med.copy()
            med[have] = np.nanmedian(Y[:, have], axis=0)
            q25[have], q75[have] = np.nanpercentile(Y[:, have], [25, 75], axis=0)
            data[(method, organ)] = (grid, med, q25, q75)
            c = colours[method]
            ax.plot(grid, med, color=c, lw=1.5, label=f"{method} (n={len(runs)})")  # already a step curve
            if len(runs) > 1:
                ax.fill_between(grid, q25, q75, color=c, alpha=0.2, lw=0)
        if identity and organ in identity:
            ax.axhline(identity[organ], color="0.4", ls="--", lw=0.9, label="no motion")
        ax.set_title(organ, fontsize=10)
        ax.set_xlabel("evaluations")
        ax.set_ylabel("E_RMS at the best fitness (mm)")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7)
    fig.suptitle(title + (": " if title else "") + "median and interquartile band over runs", fontsize=10)
    fig.tight_layout()
    fig.respfit_data = data
    return fig


def sigma_figure(curves: dict, *, title: str = ""):
    """The mutation spread over generations, per method.

    curves : ``{method: [run, ...]}``, RUN records whose ``history`` entries carry
    ``info["sigma_quantiles"]`` (``q10``, ``median``, ``q90``; unit-cube units; the
    adaptive EA records them). Per method: the median over runs of each generation's
    median sigma (line) and the medians of its q10 and q90 (band), on a log axis.
    Methods without the record are left out; returns None when none has it.
    ``fig.respfit_data``: ``{method: (generations, q10, median, q90)}``.
    """
    series = {}
    for method, runs in curves.items():
        rows = [[(h["generation"], h["info"]["sigma_quantiles"]) for h in r["history"]
                 if isinstance((h.get("info") or {}).get("sigma_quantiles"), dict)] for r in runs]
        rows = [r for r in rows if r]
        if not rows:
            continue
        top = max(g for r in rows for g, _ in r)
        gens = np.arange(top + 1)
        q = {k: np.full((len(rows), len(gens)), np.nan) for k in ("q10", "median", "q90")}
        for i, r in enumerate(rows):
            for g, values in r:
                for k in q:
                    q[k][i, g] = values[k]
        have = ~np.all(np.isnan(q["median"]), axis=0)
        series[method] = (gens[have], *(np.nanmedian(q[k][:, have], axis=0) for k in ("q10", "median", "q90")))
    if not series:
        return None
    plt = _pyplot()
    colours = method_colours(list(curves))
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for method, (gens, lo, med, hi) in series.items():
        ax.plot(gens, med, color=colours[method], lw=1.5, label=method)
        ax.fill_between(gens, lo, hi, color=colours[method], alpha=0.2, lw=0)
    ax.set_yscale("log")
    ax.set_xlabel("generation")
    ax.set_ylabel("mutation sigma (unit cube)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    ax.set_title(title + (": " if title else "") + "median sigma, band q10-q90", fontsize=10)
    fig.tight_layout()
    fig.respfit_data = series
    return fig


def bar_figure(summary: dict, organ: str, patients, methods, *, title: str = ""):
    """The source's figure 5 / 6 for one organ.

    summary : ``{(patient, method): {"rms_mm": {organ: mean}, "std_mm": {organ: spread},
    "evaluations": mean evaluations}}`` (missing pairs leave a gap). Per patient a
    group of bars, one per method: height the mean final E_RMS (mm), error bar the
    spread; black diamonds on the right axis: the mean evaluations. Returns the
    figure; ``fig.respfit_data`` holds ``{(patient, method): (height, spread, evaluations)}``.
    """
    plt = _pyplot()
    patients, methods = list(patients), list(methods)
    colours = method_colours(methods)
    width = 0.8 / max(len(methods), 1)
    fig, ax = plt.subplots(figsize=(max(5.5, 1.2 + 0.55 * len(patients) * len(methods)), 4.0))
    ev_ax = ax.twinx()
    data = {}
    for j, method in enumerate(methods):
        xs, hs, es, evs = [], [], [], []
        for i, patient in enumerate(patients):
            s = summary.get((patient, method))
            if s is None:
                continue
            x = i - 0.4 + width * (j + 0.5)
            xs.append(x)
            hs.append(s["rms_mm"][organ])
            es.append(s["std_mm"][organ])
            evs.append(s["evaluations"])
            data[(patient, method)] = (hs[-1], es[-1], evs[-1])
        ax.bar(xs, hs, width * 0.92, yerr=es, capsize=3, color=colours[method], label=method,
               error_kw={"lw": 1.0})
        ev_ax.plot(xs, evs, "D", color="black", ms=4, label="mean evaluations" if j == 0 else None)
    ax.set_xticks(range(len(patients)), patients, rotation=30 if len(patients) > 4 else 0)
    ax.set_ylabel(f"{organ} final E_RMS (mm), mean and std")
    ax.set_ylim(bottom=0)
    ev_ax.set_ylabel("mean evaluations (diamonds)")
    top = max((v[2] for v in data.values()), default=1.0)
    ev_ax.set_ylim(0, 1.12 * top)  # headroom: a diamond at the budget sits below the frame, not on it
    ax.grid(axis="y", alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    h2, l2 = ev_ax.get_legend_handles_labels()
    # the legend below the axes, never over a bar or an error bar
    fig.legend(handles + h2, labels + l2, fontsize=7, loc="lower center", ncol=min(len(labels) + len(l2), 6),
               frameon=False)
    ax.set_title(title or f"{organ}: final E_RMS per patient and method", fontsize=10)
    rows = -(-(len(labels) + len(l2)) // 6)
    fig.tight_layout(rect=(0, 0.06 * rows + 0.02, 1, 1))
    fig.respfit_data = data
    return fig


def pareto_figure(run: dict, organs, others=(), *, title: str = ""):
    """A multi-objective run's final front, in the plane of the first two organs.

    run : a RUN record with ``front`` (``[{"vector", "rms_mm": {organ: mm}}, ...]``) and
    ``best`` (the compromise). others : ``[(label, {organ: mm}), ...]``, e.g. the best
    points of single-objective optimisers on the same problem, drawn as labelled
    markers. Returns the figure.
    """
    plt = _pyplot()
    x_o, y_o = list(organs)[:2]
    fig, ax = plt.subplots(figsize=(5.6, 4.6))
    front = sorted(((m["rms_mm"][x_o], m["rms_mm"][y_o]) for m in run["front"]))
    if front:
        fx, fy = zip(*front)
        ax.plot(fx, fy, "o-", color="C0", ms=4, lw=0.8, label=f"front ({len(front)} members)")
    ax.plot(run["best"][x_o]["rms_mm"], run["best"][y_o]["rms_mm"], "*", color="C3", ms=14,
            label="compromise" + (f" ({run['compromise_rule']})" if run.get("compromise_rule") else ""))
    ident = run.get("identity") or {}
    if x_o in ident and y_o in ident:
        ax.plot(ident[x_o]["rms_mm"], ident[y_o]["rms_mm"], "x", color="0.4", ms=8, label="no motion")
    markers = "sD^vP<>h"
    index: dict = {}
    for label, point in others:
        first = label not in index
        k = index.setdefault(label, len(index))
        ax.plot(point[x_o], point[y_o], markers[k % len(markers)], color=f"C{(k + 4) % 10}", ms=7,
                mfc="none", mew=1.5, label=label if first else None)
    ax.set_xlabel(f"{x_o} E_RMS (mm)")
    ax.set_ylabel(f"{y_o} E_RMS (mm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(title or f"{run['state']} run {run['run'] + 1}: final front", fontsize=10)
    fig.tight_layout()
    return fig

