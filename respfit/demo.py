"""``respfit demo``: the whole pipeline on a built-in patient, in about 15 s (the first
run on a machine compiles the model's kernels first, about 15 s more; benchmarks/demo.py).

A scaled-down phantom breath-hold pair (case A's anatomy on a coarser grid) is
written, prepared into a bundle, fitted with the default fit (staged CMA-ES) on a small budget, and
shown (summary, convergence plot, error maps). Everything lands in one folder:

    <DIR>/phantom/    label volumes and truth.json      (respfit phantom)
    <DIR>/bundle/     the patient bundle                (respfit prepare)
    <DIR>/fit.json    the fit result                    (respfit fit)
    <DIR>/report/     convergence.png and error maps    (respfit show)
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from pathlib import Path

from ._io import check_output
from ._lock import lock_output
from ._validation import whole_number
from ._workers import usable_cores
from .errors import OutputExistsError

log = logging.getLogger("respfit.demo")

#: The demo's choices: about 15 s on two cores (compiled kernels cached), and a fit that
#: visibly improves both organs (E_RMS: diaphragm 7.1 -> 2.1 mm, liver 9.0 -> 1.9 mm).
DEMO = {"case": "A", "scale": 0.5, "budget": 1500, "seed": 0}
#: The file that marks a folder as made by the demo: a later demo replaces only such a folder.
MARKER = ".respfit-demo"


def demo(out_dir: str | os.PathLike = "respfit-demo", *, force: bool = False, workers: int | None = None,
         budget: int = DEMO["budget"]) -> tuple[str, list[Path]]:
    """Run the demo into ``out_dir``; return the summary text and the files written."""
    out = check_output(out_dir, what="-o")
    for name, value in (("--budget", budget), ("--workers", workers)):
        if value is not None:
            whole_number(name, value)
    with lock_output(out, what="the demo folder"):  # a second demo into this folder is refused meanwhile
        if out.exists():
            if not (force or (out / MARKER).is_file()):
                raise OutputExistsError(f"{out} already exists and was not made by respfit demo; choose another -o "
                                        "or pass --force to replace it")
            shutil.rmtree(out)  # a folder an earlier demo made (or --force)
        out.mkdir(parents=True)
        (out / MARKER).write_text("made by respfit demo; the next demo into this folder replaces it\n")
        return _run(out, workers=workers, budget=budget)


def _run(out: Path, *, workers, budget) -> tuple[str, list[Path]]:
    from .fit import FitPlan, fit
    from .optimizers import DEFAULT_OPTIMIZER
    from .phantom import make_phantom
    from .prepare import prepare
    from .show import show
    from .warmup import warm_up

    workers = workers or usable_cores()
    t0 = time.perf_counter()
    try:
        log.info("1/4 phantom: case %s at scale %s -> %s", DEMO["case"], DEMO["scale"], out / "phantom")
        make_phantom(out / "phantom", case=DEMO["case"], scale=DEMO["scale"], seed=DEMO["seed"])
        log.info("2/4 prepare -> %s", out / "bundle")
        prepare([out / "phantom" / "inhale.nii.gz", out / "phantom" / "exhale.nii.gz"], out / "bundle",
                workers=workers)
        log.info("3/4 fit: %s (the default fit), at most %d evaluations", DEFAULT_OPTIMIZER, budget)
        warm_up(out / "bundle", "exhale", workers=workers)  # says so when this is the first run
        fit(out / "bundle", output=out / "fit.json",
            optimizer=DEFAULT_OPTIMIZER, plan=FitPlan(budget=budget, seed=DEMO["seed"]), workers=workers)
        log.info("4/4 show -> %s", out / "report")
        text, written = show(out / "fit.json", out / "report")
    except BaseException:
        # a failed or interrupted demo leaves nothing (its folder would block the next run);
        # the steps have cleaned up their own workers and staging folders by now
        shutil.rmtree(out, ignore_errors=True)
        raise
    text += f"\n\ndemo finished in {time.perf_counter() - t0:.0f} s; everything is in {out}/"
    return text, [out / "fit.json", *written]
