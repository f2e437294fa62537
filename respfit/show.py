"""Presenting one fit result: summary text, convergence plot, error maps, Pareto fronts.

:func:`summary_text` formats a result (format respfit-fit/2, :func:`respfit.results.load_result`)
for people, flagging best values within 1% of a parameter range's bound;
:func:`show` writes into a folder

- ``convergence.png``: per state, each organ's error at the best weighted fitness and
  its best-so-far error against evaluations, the no-motion error dashed, and the
  fitness weights over time for runs that have them
  (:func:`respfit.report.figures.fit_convergence_figure`);
- per state, of the state's best run (the lowest final E_RMS summed over the organs:
  fitness values under different weights are not comparable):
  ``<state>/<organ>.ply`` error maps (:func:`respfit.report.write_error_map`) and
  ``<state>/error_maps.png``, the maps rendered with no motion and fitted; one colour
  scale for every map of the fit;
- for multi-objective runs (with a final front), ``<state>/pareto.png``: the front of
  the state's best run, its compromise, and the best points of the results given as
  ``compare`` (e.g. single-objective optimisers on the same bundle);
- ``index.html``: the summary, the plots and an interactive 3D view, offline from the
  folder (:mod:`respfit.report.viewer`), with the Dice and HD95 of the fit's export
  when ``respfit export`` has written them beside the result.

Every map is computed on the problem rebuilt from the run's own ``problem`` spec
(model settings, parameter ranges, metric rule), so it shows the model that was fitted.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import BundleError, InputError

#: A best value this close to a range bound (as a fraction of the range) is flagged.
BOUND_FRACTION = 0.01


def bound_flags(run: dict, *, fraction: float = BOUND_FRACTION) -> dict:
    """``{name: text}`` for each best parameter within ``fraction`` of its range from a
    bound of the run's search range (its spec's ranges over the model defaults):
    :func:`respfit.model.parameters.near_bounds`, the rule every run record uses."""
    from .model.parameters import ParameterSpace, near_bounds

    space = ParameterSpace((run.get("problem") or {}).get("ranges") or None)
    side = {"low": "lower", "high": "upper"}
    return {h["name"]: f"at the {side[h['bound']]} bound {h['bound_value']:g}"
            for h in near_bounds(run["best_params"], space, tolerance=fraction)}


def _fitness_text(run: dict) -> str:
    scal = (run.get("problem") or {}).get("scalarization") or {}
    kind = scal.get("kind")
    if kind == "weighted-sum":
        return "fixed weights " + ", ".join(f"{o} {w:.4g}" for o, w in scal.get("weights", {}).items())
    if kind == "adaptive":
        base = scal.get("base_weights")
        start = ("from " + ", ".join(f"{o} {w:.4g}" for o, w in base.items())) if isinstance(base, dict) \
            else f"from alpha {scal.get('alpha')}"
        return f"adaptive weighting ({scal.get('rule', 'inverse')} rule) {start}"
    return str(kind or "not recorded")


def fov_text(entry: dict) -> str:
    """The share of the surface the field-of-view rule left out of an error entry
    (``fov_excluded_fraction``), as a percentage; results from before the rule: "-"."""
    f = entry.get("fov_excluded_fraction")
    return f"{'-':>8}" if f is None else f"{100 * f:7.1f}%"


def summary_text(result: dict) -> str:
    """A readable, multi-line summary of a result dict (respfit-fit/2)."""
    from .model.parameters import NAMES
    from .results import worse_than_no_motion

    opt = result["optimizer"]
    organs = list(result["objectives"])
    lines = [f"fit of {result['bundle']}",
             f"optimizer {opt['name']} (package version {opt.get('package_version') or 'unknown'}), "
             f"budget {result['budget']} evaluations per run, seed {result['seed']}"]
    if result["runs"]:
        first = result["runs"][0]
        lines.append(f"fitness: {_fitness_text(first)}")
        model = (first.get("problem") or {}).get("model_settings")
        if model:
            lines.append("model settings: " + ", ".join(f"{k}={v}" for k, v in model.items()))
        if (first.get("problem") or {}).get("ranges"):
            lines.append("parameter ranges: changed from the defaults for "
                         + ", ".join(first["problem"]["ranges"]))
    flagged = 0
    for r in result["runs"]:
        lines.append("")
        lines.append(f"{r['state']} run {r['run'] + 1} (seed {r['seed']}): {r['evaluations']} evaluations, "
                     f"{r['generations']} generations, {r['wall_time_s']:.1f} s, stopped by {r['stop_reason']}")
        lines.append(f"  {'organ':<10} {'E_RMS':>7} {'mean':>7} {'Hausdorff':>9} | {'no motion':>9} "
                     f"{'translation':>11} | {'left out':>8}   (mm)")
        rigid = r.get("rigid_translation") or {}
        for organ in organs:
            b, i = r["best"][organ], r["identity"][organ]
            t = f"{rigid[organ]['rms_mm']:11.3f}" if organ in rigid else f"{'-':>11}"
            lines.append(f"  {organ:<10} {b['rms_mm']:7.3f} {b['mean_mm']:7.3f} {b['hausdorff_mm']:9.3f} | "
                         f"{i['rms_mm']:9.3f} {t} | {fov_text(b)}")
        if rigid:
            lines.append("  (E_RMS of no motion and of each organ's best rigid translation: the baselines to beat)")
        worse = worse_than_no_motion(r)
        if worse:
            lines.append(f"  WORSE THAN NO MOTION on {', '.join(worse)}: the fit found no better shape in "
                         f"{r['evaluations']} evaluations; fit again with a larger --budget")
        if r.get("weights_final"):
            lines.append("  final weights: " + ", ".join(f"{o} {r['weights_final'][o]:.4f}" for o in organs
                                                          if o in r["weights_final"]))
        viol = {o: d for o, d in (r.get("diagnostics_at_best") or {}).items() if "violated_fraction" in d}
        if viol:
            lines.append("  links outside their limits at the best: " + ", ".join(
                f"{o} {d['violated_fraction']:.1%} (largest {d['max_violation_mm']:.2f} mm)" for o, d in viol.items()))
        if r.get("front") is not None:
            lines.append(f"  final front: {len(r['front'])} members; the best parameters are its compromise"
                         + (f" ({r['compromise_rule']})" if r.get("compromise_rule") else ""))
        flags = bound_flags(r)
        flagged += len(flags)
        lines.append("  best parameters:")
        for name in NAMES:
            p = r["best_params"][name]
            note = f"   <- {flags[name]}" if name in flags else ""
            lines.append(f"    {name:<22} {p['symbol']:<7} {p['value']:10.4f} {p['unit']}{note}")
    if flagged:
        lines.append("")
        lines.append(f"{flagged} best value(s) lie within {BOUND_FRACTION:.0%} of a range bound (marked <-): the "
                     "search may have been stopped by the range; consider widening it")
    if len(result["runs"]) > 1:
        lines.append("")
        lines.append("over runs (mean +- standard deviation of the final E_RMS):")
        for state, s in result["summary"].items():
            parts = [f"{o} {s['organs'][o]['rms_mm_mean']:.3f} +- {s['organs'][o]['rms_mm_std']:.3f} mm"
                     for o in organs]
            lines.append(f"  {state}: {', '.join(parts)}; {s['mean_evaluations']:.0f} evaluations on average")
    return "\n".join(lines)


def convergence_plot(result: dict, path: str | os.PathLike) -> None:
    """PNG of :func:`respfit.report.figures.fit_convergence_figure`."""
    from .report.figures import fit_convergence_figure, save_figure

    save_figure(fit_convergence_figure(result), path)


def best_runs(result: dict) -> dict:
    """``{state: run}``: per state the run with the lowest final E_RMS summed over organs
    (:func:`respfit.results.best_run`)."""
    from .results import best_run

    states = dict.fromkeys(r["state"] for r in result["runs"])
    return {s: best_run([r for r in result["runs"] if r["state"] == s]) for s in states}


def _compare_points(result: dict, result_path, others) -> list:
    """``[(state, label, {organ: mm})]``: the best point of every run of the ``others``
    results (same bundle as ``result``)."""
    points = []
    for path, other in others:
        if other["bundle_manifest_sha256"] != result["bundle_manifest_sha256"]:
            raise InputError(f"--compare {path}: was fitted on another bundle than {result_path} "
                             "(their manifests differ); compare results of one bundle")
        for r in other["runs"]:
            points.append((r["state"], other["optimizer"]["name"],
                           {o: r["best"][o]["rms_mm"] for o in result["objectives"] if o in r["best"]}))
    return points


def show(result_path: str | os.PathLike, out_dir: str | os.PathLike, *, bundle: str | os.PathLike | None = None,
         force: bool = False, compare=()) -> tuple[str, list[Path]]:
    """Summary text, and into ``out_dir`` the files of the module docstring.

    bundle : the bundle, if it moved since the fit (it must be the same bundle).
    compare : result files whose best points join the Pareto-front plots (a fit with
    fronts only). Returns (text, files written).
    """
    from ._io import atomic_directory, check_new_output
    from .results import load_result as read_result
    from .patient import load_patient
    from .report import before_after_panels, render_error_maps, run_error_maps, write_error_map
    from .report.figures import pareto_figure, save_figure
    from .report.viewer import write_report_index

    result = read_result(result_path)
    if not result["runs"]:
        raise InputError(f"{result_path}: has no runs to show (the fit ended before its first run finished)")
    others = [(p, read_result(p)) for p in compare]
    has_front = any(r.get("front") is not None for r in result["runs"])
    if others and not has_front:
        raise InputError(f"--compare: {result_path} has no Pareto front (a {result['optimizer']['name']} fit is not "
                         "multi-objective); --compare adds other results' best points to a fit's front plot")
    points = _compare_points(result, result_path, others)
    patient = load_patient(bundle or result["bundle"])
    protect = [result_path, patient.path, *compare]
    check_new_output(out_dir, force=force, protect=protect)
    if patient.manifest_sha256 != result["bundle_manifest_sha256"]:
        raise BundleError(f"bundle {patient.path} is not the one this result was fitted on (its manifest differs); "
                          "give the right bundle with --bundle")
    organs = list(result["objectives"])
    out_dir = Path(out_dir)
    written = []
    notes = []
    with atomic_directory(out_dir, force=force, protect=protect) as tmp:
        convergence_plot(result, tmp / "convergence.png")
        written.append(out_dir / "convergence.png")
        chosen = best_runs(result)
        maps = {state: run_error_maps(r, bundle=patient.path, source=f"{result_path} {state} run {r['run'] + 1}")
                for state, r in chosen.items()}
        vmax = max((float(np.nanmax(d, initial=0.0)) for pair in maps.values() for m in pair for _, d in m.values()
                    if len(d)), default=0.0)
        for state, (before, after) in maps.items():
            for organ, (surface, d) in after.items():
                write_error_map(tmp / state / f"{organ}.ply", surface, d, vmax=vmax)
                written.append(out_dir / state / f"{organ}.ply")
            r = chosen[state]
            render_error_maps(tmp / state / "error_maps.png", before_after_panels(before, after, organs, r),
                              ncols=len(organs), vmax=vmax,
                              title=f"{state}: run {r['run'] + 1} (seed {r['seed']}), {result['optimizer']['name']}")
            written.append(out_dir / state / "error_maps.png")
            if r.get("front") is not None:
                mine = [(label, p) for s, label, p in points if s == state]
                if others and not mine:
                    notes.append(f"--compare: no result given has a run of {state}")
                save_figure(pareto_figure(r, organs, mine), tmp / state / "pareto.png")
                written.append(out_dir / state / "pareto.png")
        text = summary_text(result) + f"\n\nerror maps: blue 0 mm to red {vmax:.1f} mm (no motion and fitted, one scale)"
        if any(np.isnan(d).any() for pair in maps.values() for m in pair for _, d in m.values()):
            text += "; grey: left out, beyond the target image's border (the field-of-view rule)"
        if notes:
            text += "\n" + "\n".join(notes)
        written += write_report_index(tmp, out_dir, result=result, result_path=result_path, patient=patient,
                                      maps=maps, written=written, summary=text)
    return text, written
