"""A study on 1 and 2 local Dask workers; core-seconds of a full-size run; the full
vidal2012 study's wall time projected on 2, 32 and 256 cores.

    python benchmarks/study.py [--study pipelines/quick.toml] [--workers 1 2]
        [--full-sample | --no-full-sample] [--work DIR]

1. The study's patients are prepared once (in this process), then the study runs on
   each worker count into a fresh folder, from these bundles. Printed per count: wall
   time, the sum of the runs' own wall_time_s, the overhead (1 - sum / (wall x
   workers): scheduling, worker start, fit set-up and result writing; target under 2%),
   the peak resident memory per worker, and the ratio of each wall time to the first
   (target for 2 workers: at most 0.55). The runs of each count are checked to equal
   the first's (times and paths aside).
2. ``--full-sample``: one adaptive-ea run on full-size phantom A (population 200, to
   stagnation): its evaluations, wall time, and whole-task core-seconds (fit set-up
   included). Without it the per-evaluation cost is the quick study's, and the
   projection says so.
3. The projection: every run of pipelines/vidal2012.toml (21 problems x (15 x 3
   stochastic + 2 deterministic) = 987 runs) at the sample's core-seconds (random
   search and basic-ga: as many evaluations as adaptive-ea; nelder-mead, powell: the
   quick study's evaluation counts at the sample's cost per evaluation), scheduled by
   list scheduling with the fairness dependencies on 2, 32 and 256 cores.
"""

from __future__ import annotations

import argparse
import heapq
import json
import logging
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
logging.basicConfig(level=logging.WARNING, format="%(message)s")
logging.getLogger("respfit.study").setLevel(logging.INFO)

from respfit.study import load_study, run_study
from respfit.study.tasks import prepare_patient


def _comparable(value):
    if isinstance(value, dict):
        return {k: _comparable(v) for k, v in value.items() if not k.endswith("time_s") and k != "bundle"}
    if isinstance(value, list):
        return [_comparable(v) for v in value]
    return value


def _runs(directory: Path) -> dict:
    return {p.stem: json.loads(p.read_text()) for p in sorted((directory / "runs").glob("*.json"))}


def study_from_bundles(source: Path, bundles: dict[str, Path], out: Path) -> Path:
    """The study file with each phantom patient replaced by its prepared bundle."""
    import tomllib

    text = source.read_text()
    data = tomllib.loads(text)
    lines = []
    for line in text.splitlines():
        stripped = line.strip()
        if stripped.startswith("phantom = "):
            continue
        lines.append(line)
        if stripped.startswith("name = ") and lines[-2:-1] == ["[[patients]]"]:
            name = stripped.split("=", 1)[1].strip().strip('"')
            lines.append(f'bundle = "{bundles[name]}"')
    assert len(data["patients"]) == len(bundles)
    out.write_text("\n".join(lines) + "\n")
    return out


def quick_study(args, work: Path) -> tuple[list[dict], dict]:
    spec = load_study(args.study)
    t = time.perf_counter()
    prep = work / "prepared"
    bundles = {p.name: Path(prepare_patient(p, prep)) for p in spec.patients}
    print(f"prepared {len(bundles)} patient(s) in {time.perf_counter() - t:.0f} s (not part of the timings below)")
    path = study_from_bundles(Path(args.study), bundles, work / Path(args.study).name)
    rows, first_runs = [], None
    for w in args.workers:
        out = work / f"study-{w}"
        res = run_study(path, out, workers=w, report=False)
        runs = _runs(out)
        own = sum(r["runs"][0]["wall_time_s"] for r in runs.values())
        tasks = sum(res.task_time_s.values())
        if first_runs is None:
            first_runs = runs
        same = {k: _comparable(v) for k, v in runs.items()} == {k: _comparable(v) for k, v in first_runs.items()}
        rows.append({"workers": w, "wall_s": res.wall_time_s, "runs": len(runs), "own_s": own, "tasks_s": tasks,
                     "overhead": 1 - own / (res.wall_time_s * w), "scheduling": 1 - tasks / (res.wall_time_s * w), "peak_mb": max(res.worker_peak_rss_mb.values()),
                     "same": same})
    base = rows[0]["wall_s"]
    print(f"\nstudy {spec.name}: {rows[0]['runs']} runs")
    print(f"{'workers':>8} {'wall s':>8} {'ratio':>6} {'runs own s':>11} {'tasks s':>8} {'overhead':>9} "
          f"{'of it Dask':>11} {'peak MB/worker':>15} {'runs equal':>10}")
    for r in rows:
        print(f"{r['workers']:>8} {r['wall_s']:>8.1f} {r['wall_s'] / base:>6.2f} {r['own_s']:>11.1f} {r['tasks_s']:>8.1f} "
              f"{100 * r['overhead']:>8.1f}% {100 * r['scheduling']:>10.1f}% {r['peak_mb']:>15.0f} {r['same']!s:>10}")
    print("overhead: 1 - runs' own time / (wall x workers); of it Dask: 1 - tasks' compute time / (wall x workers) "
          "(cluster start, scheduling, idle slots at the end); the rest is each fit's own set-up (bundle, problem, "
          "identity errors) and result writing inside its task")
    per_opt = {}
    for r in first_runs.values():
        per_opt.setdefault(r["optimizer"]["name"], []).append(r["runs"][0])
    return rows, per_opt


def full_sample(work: Path) -> dict:
    from respfit.fit import FitPlan, fit
    from respfit.optimizers import get_optimizer
    from respfit.phantom import make_phantom
    from respfit.prepare import prepare

    t = time.perf_counter()
    made = make_phantom(work / "phantom-A", case="A", scale=1.0)
    patient = prepare([made.paths[s] for s in made.truth["states"]], work / "bundle-A", workers=1)
    t_prep = time.perf_counter() - t
    t = time.perf_counter()
    cpu = time.process_time()
    res = fit(patient.path, output=work / "fit-A.json", optimizer=get_optimizer("adaptive-ea", population_size=200),
              plan=FitPlan(budget=1000000, seed=0, runs=1, states=["exhale"]), workers=1, progress=lambda _l: None)
    task_s, cpu_s = time.perf_counter() - t, time.process_time() - cpu
    run = res["runs"][0]
    print(f"\nfull-size phantom A: prepared in {t_prep:.0f} s (1 process); one adaptive-ea run (population 200, "
          f"to stagnation): {run['evaluations']} evaluations, {run['generations']} generations, run {run['wall_time_s']:.0f} s, "
          f"whole task {task_s:.0f} s ({cpu_s:.0f} CPU s); {1000 * run['wall_time_s'] / run['evaluations']:.2f} ms per evaluation")
    # core-seconds: the CPU time (on a busy machine the wall time also counts waiting for a core)
    scale = cpu_s / task_s
    return {"evaluations": run["evaluations"], "run_s": run["wall_time_s"] * scale, "task_s": cpu_s}


def project(sample: dict, per_opt: dict, cores=(2, 32, 256)) -> None:
    """List-schedule the vidal2012 study's runs on ``cores``."""
    spec = load_study(ROOT / "pipelines" / "vidal2012.toml")
    from respfit.phantom import Phantom

    problems = [(p.name, s) for p in spec.patients for s in Phantom(**p.phantom).states[1:]]
    per_eval = sample["run_s"] / sample["evaluations"]
    fixed = sample["task_s"] - sample["run_s"]
    ea = sample["task_s"]
    det = {o: statistics.mean(r["evaluations"] for r in per_opt.get(o, [])) if per_opt.get(o) else sample["evaluations"]
           for o in ("nelder-mead", "powell")}
    jobs = []  # (duration, depends on a reference run?)
    for _ in problems:
        for o in spec.optimizers:
            n = 1 if o.deterministic else len(spec.seeds)
            for _s in range(n):
                d = fixed + det[o.name] * per_eval if o.deterministic else ea
                jobs.append((d, o.needs_reference))
    total = sum(d for d, _ in jobs)
    print(f"\nvidal2012: {len(problems)} problems, {len(jobs)} runs, {total / 3600:.1f} core-hours "
          f"(adaptive-ea, basic-ga, random-search {ea:.0f} core-s per run; nelder-mead {det['nelder-mead']:.0f} and "
          f"powell {det['powell']:.0f} evaluations at {1000 * per_eval:.2f} ms)")
    print(f"{'cores':>6} {'projected wall':>16}")
    for n in cores:
        free = [0.0] * n
        heapq.heapify(free)
        end = 0.0
        # reference runs first (they gate the fairness runs), longest first, then the rest
        refs = sorted((d for d, dep in jobs if not dep), reverse=True)
        deps = sorted((d for d, dep in jobs if dep), reverse=True)
        ref_done = []
        for d in refs:
            t0 = heapq.heappop(free)
            heapq.heappush(free, t0 + d)
            ref_done.append(t0 + d)
        gate = sorted(ref_done)
        for i, d in enumerate(deps):
            t0 = heapq.heappop(free)
            t0 = max(t0, gate[min(i * len(gate) // max(len(deps), 1), len(gate) - 1)])
            heapq.heappush(free, t0 + d)
        end = max(free)
        print(f"{n:>6} {end / 3600:>14.1f} h")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--study", default=str(ROOT / "pipelines" / "quick.toml"))
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--full-sample", action=argparse.BooleanOptionalAction, default=True,
                    help="run one full-size adaptive-ea run on phantom A (a few minutes on one core)")
    ap.add_argument("--work", type=Path, default=None, help="keep the studies here (default: a temporary folder)")
    args = ap.parse_args(argv)
    work = args.work or Path(tempfile.mkdtemp(prefix="respfit-bench-study-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        rows, per_opt = quick_study(args, work)
        if args.full_sample:
            sample = full_sample(work)
        else:
            ea = per_opt["adaptive-ea"]
            run_s = statistics.mean(r["wall_time_s"] for r in ea)
            evals = statistics.mean(r["evaluations"] for r in ea)
            fixed = rows[0]["wall_s"] * rows[0]["workers"] / rows[0]["runs"] - rows[0]["own_s"] / rows[0]["runs"]
            sample = {"evaluations": 29_320, "run_s": 29_320 * run_s / evals, "task_s": 29_320 * run_s / evals + fixed}
            print("\nno full-size sample: extrapolated from the quick study's cost per evaluation to 29,320 "
                  "evaluations per adaptive-ea run (the full-size phantom A fit in CHANGELOG.md)")
        project(sample, per_opt)
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
