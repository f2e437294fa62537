"""Recovery of known motions as the measure of a fit: a study file's model-motion
phantoms fitted in this process, with success measured against the truth.

    python benchmarks/fit_recovery.py pipelines/recovery.toml [-o DIR] [--methods LABEL ...]
        [--extra lq-cma ...] [--seeds N] [--budget N] [--jobs 2] [--stop-at-success]
        [--set LABEL:KEY=VALUE ...] [--table-only]

The study file (docs/study.md) declares the patients (phantoms with ``motion =
"model"`` and ``draw = K``: true parameters drawn with seed K), their target states,
the methods, seeds and budget. Patients are made and prepared as ``respfit study``
makes them, under ``DIR/patients/NAME/`` (so a later ``respfit study FILE -o DIR``
reuses them). Each (patient, state, method, seed) is one seeded run of
:func:`respfit.optimizers.run` on the state's fitting problem, one process per run
(``--jobs`` at a time, one core each), each method with its own fitness (as a study
with ``[fairness] enabled = false``). Runs are appended to ``DIR/recovery-runs.jsonl``
as they finish; a run already there (same method settings and budget) is not run
again, so an interrupted measurement continues.

The truth of a state is its true parameters (truth.json); its floor is the E_RMS of
the true parameters themselves on the prepared bundle, what voxelising and
re-segmenting the target leaves. A run **succeeds** when its best parameters give both
organs an E_RMS at most ``--margin`` (0.1 mm) above the floor, on the problem's own
(hard) model. After every generation whose best point changed, its errors on the own
model are known (the record's, or for a staged fit's smooth stages computed again,
outside the budget), so the evaluations and wall time at the first success are exact.
``--stop-at-success`` ends each run there (what "evaluations to success" needs; the
final errors of a successful run are then those at success).

Printed per method over all (problem, seed) pairs: the success rate, the median and
90th percentile of evaluations and CPU seconds to success (the run's process; wall
seconds are recorded too, but on shared cores they measure the load) (a run that never
succeeds counts as infinite, so a percentile above the success rate is "never"),
fitted minus truth E_RMS per organ (median and 90th percentile over runs), the spread
over seeds (the standard deviation over seeds of the final summed E_RMS, median over
problems), and per parameter the share of runs whose fitted value is within 5% of the
range's width of the truth (the plane normal as the angle between fitted and true
normal, within 5 degrees).

``--extra`` adds methods that are not registered optimisers, for measuring levers:

- ``lq-cma``: pycma's surrogate-assisted CMA-ES (``cma.fitness_models.SurrogatePopulation``,
  the loop of ``cma.fmin_lq_surr2``) on the hard model, with IPOP restarts; it
  evaluates one candidate at a time;
- ``staged+nm``: staged-cma (its default settings, ``restarts = 0``) then scipy's
  bounded Nelder-Mead from its best point (initial simplex 2% of each range) for the
  rest of the budget.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

MARGIN_MM = 0.1
PARAM_TOL = 0.05  # of the range's width
NORMAL_TOL_DEG = 5.0

# -- problems -------------------------------------------------------------------------


def prepare_patients(spec, out: Path, jobs: int) -> dict:
    """Make and prepare every patient of the study (as respfit study does, ``jobs`` at
    a time); return name -> bundle path."""
    from concurrent.futures import ThreadPoolExecutor

    from respfit.study.tasks import bundle_ready, prepare_patient

    todo = [p for p in spec.patients if bundle_ready(out / "patients" / p.name / "bundle") is None]
    t0 = time.perf_counter()
    if todo:
        print(f"preparing {len(todo)} patient(s): {', '.join(p.name for p in todo)}", flush=True)
        with ThreadPoolExecutor(max_workers=jobs) as pool:  # each prepare runs in a child process of its own
            list(pool.map(lambda p: prepare_patient(p, out), todo))
        print(f"prepared in {time.perf_counter() - t0:.0f} s", flush=True)
    return {p.name: out / "patients" / p.name / "bundle" for p in spec.patients}


def targets(spec, out: Path) -> list[dict]:
    """Every (patient, state) of the study with its true parameters."""
    from respfit.model.parameters import NAMES
    from respfit.patient import load_patient

    rows = []
    for p in spec.patients:
        truth = json.loads((out / "patients" / p.name / "phantom" / "truth.json").read_text())
        if truth["motion"]["model"] != "model":
            raise SystemExit(f"patient {p.name}: not a model-motion phantom (motion = \"model\"); recovery needs the truth")
        bundle = out / "patients" / p.name / "bundle"
        states = p.states or tuple(load_patient(bundle, verify_hashes=False).target_states)
        for s in states:
            x = [truth["motion"]["state_parameters"][s][n] for n in NAMES]
            rows.append({"patient": p.name, "state": s, "bundle": str(bundle), "x_true": x})
    return rows


_CACHE: dict = {}


def problem_for(bundle: str, state: str, scalarization: dict | None):
    from respfit.patient import load_patient
    from respfit.problem import RespirationProblem

    key = (bundle, state, json.dumps(scalarization, sort_keys=True))
    if key not in _CACHE:
        if len(_CACHE) > 4:
            _CACHE.clear()
        _CACHE[key] = RespirationProblem(load_patient(bundle, verify_hashes=False), state, scalarization=scalarization)
    return _CACHE[key]


# -- one run --------------------------------------------------------------------------


class Tracker:
    """Callback: the own-model errors of every new best point, the first success."""

    def __init__(self, hard, floor, margin, stop_at_success):
        self.hard, self.floor, self.margin, self.stop = hard, np.asarray(floor), margin, stop_at_success
        self.t0, self.c0 = time.perf_counter(), time.process_time()
        self.last_x = None
        self.errors = None
        self.success = None  # (evaluations, wall seconds, CPU seconds)
        self.extra = 0

    def observe(self, x, errors, evaluations) -> bool:
        if self.success is None and np.all(errors <= self.floor + self.margin):
            self.success = (int(evaluations), time.perf_counter() - self.t0, time.process_time() - self.c0)
            return self.stop
        return False

    def __call__(self, state, record) -> bool:
        x = np.asarray(record.best_x)
        if self.last_x is None or not np.array_equal(x, self.last_x):
            self.last_x = x
            if (record.info or {}).get("stage_kind") == "smooth":
                self.errors = self.hard.errors(x)
                self.extra += 1
            else:
                self.errors = np.asarray(record.best_objectives)
        return self.observe(x, self.errors, record.evaluations)


def _run_registered(task, problem, tracker):
    from respfit.optimizers import get_optimizer, run

    opt = get_optimizer(task["optimizer"], **task["settings"])
    res = run(opt, problem, budget=task["budget"], seed=task["seed"], callbacks=[tracker])
    stages = []
    if task["optimizer"] == "staged-cma":
        from respfit.optimizers.staged import stage_summary
        from respfit.results import history_entry

        stages = stage_summary([history_entry(r, problem.objective_names) for r in res.history])
    return res.x, res.evaluations, res.stop_reason, stages


class _Budget(Exception):
    pass


class _Counted:
    """A function of the unit cube for the extra methods: counts evaluations, keeps the
    best, tells the tracker, raises _Budget at the budget or at a success (when asked)."""

    def __init__(self, problem, tracker, budget):
        self.problem, self.tracker, self.budget = problem, tracker, budget
        self.n = 0
        self.best = (math.inf, None, None)

    def __call__(self, u):
        if self.n >= self.budget:
            raise _Budget
        x = self.problem.space.from_unit(np.clip(np.asarray(u, dtype=np.float64), 0.0, 1.0))
        e = self.problem.errors(x)
        self.n += 1
        f = float(self.problem.scalarization(e[None, :])[0])
        if f < self.best[0]:
            self.best = (f, x, e)
            if self.tracker.observe(x, e, self.n):
                raise _Budget
        return f


def _run_lq_cma(task, problem, tracker):
    import cma
    from cma import fitness_models

    fun = _Counted(problem, tracker, task["budget"])
    rng = np.random.default_rng(task["seed"])
    np.random.seed(task["seed"])  # pycma's sampling here uses numpy's global generator
    popsize, stop = None, "budget"
    try:
        while True:
            opts = {"bounds": [0.0, 1.0], "verbose": -9, "seed": task["seed"] + fun.n}
            if popsize:
                opts["popsize"] = popsize
            es = cma.CMAEvolutionStrategy(rng.random(problem.bounds.shape[0]), 0.25, opts)
            surrogate = fitness_models.SurrogatePopulation(fun)
            while not es.stop():
                X = es.ask()
                es.tell(X, surrogate(X))
                es.inject([surrogate.model.xopt])
            popsize = 2 * es.sp.popsize
    except _Budget:
        stop = "success" if tracker.success and tracker.stop else "budget"
    return fun.best[1], fun.n, stop, []


def _run_staged_nm(task, problem, tracker):
    from scipy.optimize import minimize

    from respfit.optimizers import get_optimizer, run

    res = run(get_optimizer("staged-cma", **{**task["settings"], "restarts": 0}), problem, budget=task["budget"],
              seed=task["seed"], callbacks=[tracker])
    if tracker.success is not None and tracker.stop:
        return res.x, res.evaluations, "success", []
    fun = _Counted(problem, tracker, task["budget"] - res.evaluations)
    fun.best = (res.fitness, res.x, res.objectives)
    base = res.evaluations
    tracker_observe = tracker.observe
    tracker.observe = lambda x, e, n: tracker_observe(x, e, base + n)
    u0 = problem.space.to_unit(res.x)
    dim = len(u0)
    sim = np.repeat(u0[None, :], dim + 1, axis=0)
    for i in range(dim):
        sim[i + 1, i] += 0.02 if u0[i] + 0.02 <= 1.0 else -0.02
    stop = "converged: nelder-mead"
    if fun.budget > 0:
        try:
            minimize(fun, u0, method="Nelder-Mead", bounds=[(0.0, 1.0)] * dim,
                     options={"initial_simplex": sim, "xatol": 1e-4, "fatol": 1e-4, "maxfev": 10**9})
        except _Budget:
            stop = "budget"
    return fun.best[1], base + fun.n, stop, [{"kind": "staged-cma", "end_evaluations": base},
                                              {"kind": "nelder-mead", "end_evaluations": base + fun.n}]


EXTRA = {"lq-cma": _run_lq_cma, "staged+nm": _run_staged_nm}


def run_task(task: dict) -> dict:
    """One run in this process; its record."""
    from respfit.model.parameters import NAMES
    from respfit.optimizers import get_optimizer_class
    from respfit.optimizers.scalarization import scalarization_spec
    from respfit.organs import ALPHA_ORGAN

    t0 = time.perf_counter()
    name = task["optimizer"]
    cls = None if name in EXTRA else get_optimizer_class(name)
    scal = scalarization_spec(cls, ("diaphragm", "liver"), alpha_name=ALPHA_ORGAN) if cls is not None else None
    problem = problem_for(task["bundle"], task["state"], scal)
    hard = problem_for(task["bundle"], task["state"], None)
    x_true = np.asarray(task["x_true"])
    floor = hard.errors(x_true)
    tracker = Tracker(hard, floor, task["margin"], task["stop_at_success"])
    build = time.perf_counter() - t0
    tracker.t0, tracker.c0 = time.perf_counter(), time.process_time()
    runner = EXTRA.get(name, _run_registered)
    x, evaluations, stop, stages = runner(task, problem, tracker)
    wall, cpu = time.perf_counter() - tracker.t0, time.process_time() - tracker.c0
    final = hard.errors(np.asarray(x))
    tracker.observe(np.asarray(x), final, evaluations)
    return {**{k: task[k] for k in ("key", "label", "optimizer", "settings", "patient", "state", "seed", "budget")},
            "floor_mm": floor.tolist(), "final_mm": final.tolist(), "excess_mm": (final - floor).tolist(),
            "success": bool(np.all(final <= floor + task["margin"])),
            "evaluations_to_success": None if tracker.success is None else tracker.success[0],
            "seconds_to_success": None if tracker.success is None else round(tracker.success[1], 2),
            "cpu_s_to_success": None if tracker.success is None else round(tracker.success[2], 2),
            "evaluations": int(evaluations), "wall_s": round(wall, 2), "cpu_s": round(cpu, 2),
            "setup_s": round(build, 2),
            "stop_reason": stop, "x": [float(v) for v in x], "x_true": task["x_true"], "names": list(NAMES),
            "tracker_evaluations": tracker.extra, "stages": stages}


def _worker(task):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        return run_task(task)
    except Exception as exc:  # noqa: BLE001 - reported with the task, the others go on
        import traceback

        return {"key": task["key"], "error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}


# -- the table ------------------------------------------------------------------------


def _percentile(values, q):
    """q-th percentile of values where None is +inf ("never"); None if it is infinite."""
    v = sorted(math.inf if x is None else x for x in values)
    if not v:
        return None
    p = float(np.percentile(np.array(v, dtype=float), q, method="higher"))
    return None if math.isinf(p) else p


def _fmt(v, spec="{:,.0f}"):
    return "never" if v is None else spec.format(v)


def normal_angle(x, x_true) -> float:
    from respfit.model.parameters import INDEX

    i = [INDEX["plane_a"], INDEX["plane_b"], INDEX["plane_c"]]
    a, b = np.asarray(x)[i], np.asarray(x_true)[i]
    c = a @ b / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-300)
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def table(records: list[dict], labels: list[str]) -> str:
    from respfit.model.parameters import DEFAULT_SPACE, INDEX, NAMES

    lines = ["| method | runs | success | evals to success, median / p90 | CPU s to success, median / p90 | "
             "fitted - truth diaphragm mm, median / p90 | liver | spread over seeds mm | evaluations used |",
             "|---|---|---|---|---|---|---|---|---|"]
    recovered = {}
    for label in labels:
        rs = [r for r in records if r["label"] == label]
        if not rs:
            continue
        ev = [r["evaluations_to_success"] for r in rs]
        sec = [r.get("cpu_s_to_success", r["seconds_to_success"]) for r in rs]
        ed = [r["excess_mm"][0] for r in rs]
        el = [r["excess_mm"][1] for r in rs]
        by_problem = {}
        for r in rs:
            by_problem.setdefault((r["patient"], r["state"]), []).append(sum(r["final_mm"]))
        spread = [statistics.stdev(v) for v in by_problem.values() if len(v) > 1]
        ok = sum(r["evaluations_to_success"] is not None for r in rs)
        lines.append(
            f"| {label} | {len(rs)} | {ok}/{len(rs)} ({100 * ok / len(rs):.0f}%) | {_fmt(_percentile(ev, 50))} / "
            f"{_fmt(_percentile(ev, 90))} | {_fmt(_percentile(sec, 50), '{:.0f}')} / {_fmt(_percentile(sec, 90), '{:.0f}')} | "
            f"{np.median(ed):+.3f} / {np.percentile(ed, 90):+.3f} | {np.median(el):+.3f} / {np.percentile(el, 90):+.3f} | "
            f"{(statistics.median(spread) if spread else float('nan')):.3f} | "
            f"{statistics.median(r['evaluations'] for r in rs):,.0f} |")
        span = DEFAULT_SPACE.span
        share = {}
        for n in NAMES:
            if n in ("plane_a", "plane_b", "plane_c"):
                continue
            i = INDEX[n]
            share[n] = np.mean([abs(r["x"][i] - r["x_true"][i]) <= PARAM_TOL * span[i] for r in rs])
        share["normal"] = np.mean([normal_angle(r["x"], r["x_true"]) <= NORMAL_TOL_DEG for r in rs])
        recovered[label] = share
    lines.append("")
    lines.append(f"Share of runs with each parameter within {PARAM_TOL:.0%} of its range of the truth "
                 f"(normal: within {NORMAL_TOL_DEG:g} degrees):")
    names = list(next(iter(recovered.values())).keys()) if recovered else []
    lines.append("| parameter | " + " | ".join(recovered) + " |")
    lines.append("|---|" + "---|" * len(recovered))
    for n in names:
        lines.append(f"| {n} | " + " | ".join(f"{recovered[m][n]:.2f}" for m in recovered) + " |")
    return "\n".join(lines)


# -- main -----------------------------------------------------------------------------


def _settings(args, spec):
    from respfit.cli._common import parse_settings

    out = {}
    for item in args.set:
        label, _, kv = item.partition(":")
        out.setdefault(label, []).append(kv)
    methods = []
    for o in spec.optimizers:
        if args.methods and o.label not in args.methods:
            continue
        settings = dict(o.settings)
        settings.update(parse_settings(o.name, out.get(o.label, [])))
        methods.append({"label": o.label, "optimizer": o.name, "settings": settings, "budget": o.budget})
    for e in args.extra:
        base = next((o for o in spec.optimizers if o.name == "staged-cma"), None)
        settings = dict(base.settings) if (e == "staged+nm" and base is not None) else {}
        methods.append({"label": e, "optimizer": e, "settings": settings, "budget": spec.budget})
    return methods


def main(argv=None):
    from respfit.study.spec import load_study

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("study", type=Path)
    ap.add_argument("-o", "--output", type=Path, default=None, help="working folder (default ./study-<stem>)")
    ap.add_argument("--methods", nargs="*", default=None, help="labels of the study's methods to run (default all)")
    ap.add_argument("--extra", nargs="*", default=[], choices=sorted(EXTRA), help="methods that are not optimisers")
    ap.add_argument("--seeds", type=int, default=None, help="the first N seeds (default the study's)")
    ap.add_argument("--budget", type=int, default=None, help="evaluations per run (default the study's)")
    ap.add_argument("--patients", nargs="*", default=None, help="only these patients")
    ap.add_argument("--jobs", type=int, default=2, help="runs at a time, one process and one core each")
    ap.add_argument("--margin", type=float, default=MARGIN_MM, help="success: both organs within this of the floor (mm)")
    ap.add_argument("--stop-at-success", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="LABEL:KEY=VALUE")
    ap.add_argument("--table-only", action="store_true", help="print the table of the runs recorded so far")
    args = ap.parse_args(argv)
    spec = load_study(args.study)
    out = args.output or Path(f"study-{args.study.stem}")
    out.mkdir(parents=True, exist_ok=True)
    log = out / "recovery-runs.jsonl"
    records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()] if log.is_file() else []
    methods = _settings(args, spec)
    seeds = spec.seeds[: args.seeds] if args.seeds else spec.seeds
    budget_override = args.budget
    tasks = []
    if not args.table_only:
        prepare_patients(spec, out, args.jobs)
        for t in targets(spec, out):
            if args.patients and t["patient"] not in args.patients:
                continue
            for m in methods:
                for s in seeds:
                    budget = budget_override or m["budget"]
                    key = json.dumps([t["patient"], t["state"], m["label"], m["optimizer"], m["settings"], s, budget,
                                      args.margin, args.stop_at_success], sort_keys=True)
                    tasks.append({**t, **m, "seed": s, "budget": budget, "margin": args.margin,
                                  "stop_at_success": args.stop_at_success, "key": key})
    done = {r["key"] for r in records if "error" not in r}
    todo = [t for t in tasks if t["key"] not in done]
    keys = {t["key"] for t in tasks}
    if todo:
        print(f"{len(todo)} run(s) to do ({len(tasks) - len(todo)} done before), {args.jobs} at a time", flush=True)
        t0 = time.perf_counter()
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(args.jobs, maxtasksperchild=8) as pool, log.open("a") as fh:
            for i, rec in enumerate(pool.imap_unordered(_worker, todo), 1):
                fh.write(json.dumps(rec) + "\n")
                fh.flush()
                records.append(rec)
                if "error" in rec:
                    print(f"[{i}/{len(todo)}] FAILED {rec['key']}: {rec['error']}", flush=True)
                    continue
                print(f"[{i}/{len(todo)}] {rec['label']} {rec['patient']}/{rec['state']} s{rec['seed']}: "
                      f"excess {rec['excess_mm'][0]:+.3f} / {rec['excess_mm'][1]:+.3f} mm, "
                      f"{'success at ' + str(rec['evaluations_to_success']) if rec['evaluations_to_success'] else 'no success'}"
                      f", {rec['evaluations']} evaluations, {rec['wall_s']:.0f} s; {time.perf_counter() - t0:.0f} s elapsed",
                      flush=True)
        print(f"runs took {time.perf_counter() - t0:.0f} s wall", flush=True)
    shown = [r for r in records if "error" not in r and (args.table_only or r["key"] in keys)]
    labels = list(dict.fromkeys([m["label"] for m in methods] + [r["label"] for r in shown]))
    if args.table_only and args.methods:
        labels = [lab for lab in labels if lab in args.methods]
    print(f"\n{args.study.name}: margin {args.margin} mm over the true parameters' E_RMS"
          f"{', runs stopped at success' if args.stop_at_success else ''}")
    print(table(shown, labels))
    sys.stdout.flush()


if __name__ == "__main__":
    main()
