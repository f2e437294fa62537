"""Optimiser discovery through the entry-point group ``respfit.optimizers``.

respfit registers its own five optimisers in its own pyproject.toml through this
same group, so built-ins and third-party plugins take one path::

    [project.entry-points."respfit.optimizers"]
    cmaes = "respfit_cmaes:CMAES"

Each entry point names a subclass of :class:`respfit.optimizers.Optimizer` whose
``name`` equals the entry point's name. A plugin that fails to import, or whose
object does not satisfy the protocol, is listed with the reason (status
``broken`` or ``invalid``) and never breaks the others; two packages claiming
one name are both listed as ``conflict``, and asking for that name is an error
that names both packages.
"""

from __future__ import annotations

import difflib
import importlib
import threading
from dataclasses import dataclass, field
from importlib.metadata import EntryPoint, entry_points

from ..errors import SettingsError
from .base import FAIR_FITNESS, Optimizer, Setting

__all__ = ["GROUP", "OptimizerInfo", "available_optimizers", "get_optimizer", "get_optimizer_class",
           "check_optimizer_class", "default_fitness_text", "CAPABILITY_FLAGS"]

#: The boolean capability flags every optimiser class declares.
CAPABILITY_FLAGS = ("batch", "deterministic", "multi_objective", "adaptive_fitness")


def default_fitness_text(cls: type[Optimizer]) -> dict[str, str]:
    """What an optimiser class is given by default, as the flags say, in words.

    Returns ``{"fitness": ..., "comparison": ..., "evaluations": ...}``: the
    scalarisation ``respfit fit`` gives it, the fitness it gets in the fair
    comparison of docs/method.md section 7, and the evaluations it gets there.
    """
    if cls.adaptive_fitness:
        fitness = "the adaptive weighting (weights updated every generation from the best's errors, docs/method.md section 5)"
        comparison = "the adaptive weighting (it is a reference adaptive run)"
    else:
        fitness = "the plain weighted sum alpha * E_diaph + (1 - alpha) * E_liver (fixed weights)"
        comparison = ("the plain alpha-weighted fitness" if cls.fair_fitness == "plain"
                      else "fixed weights: those the reference adaptive run evolved on the same problem")
    if cls.multi_objective:
        fitness = ("none for the search: it searches the raw objective rows (no weighting) and keeps a "
                   "non-dominated front; the reported best is the compromise, the evaluated candidate "
                   "with the lowest plain weighted sum")
        comparison = "raw objectives; the compromise under " + comparison
    evaluations = ("the evaluation count the reference adaptive run used" if cls.equal_evaluations
                   else "the full budget")
    return {"fitness": fitness, "comparison": comparison, "evaluations": evaluations}


GROUP = "respfit.optimizers"

#: The optimiser of a fit that names none (``respfit fit``, :func:`respfit.fit.fit`,
#: the demo): the one that recovers a known motion most often at the smallest budget
#: (docs/method.md section 8, "Recovery of a known motion"). ``adaptive-ea`` stays the
#: source's method, by name.
DEFAULT_OPTIMIZER = "staged-cma"

# Used only when respfit itself is not installed (run from a source tree), so that
# the built-ins stay reachable; an installed respfit provides them by entry point.
_BUILTINS = {
    "adaptive-ea": "respfit.optimizers.evolutionary:AdaptiveEA",
    "basic-ga": "respfit.optimizers.evolutionary:BasicGA",
    "random-search": "respfit.optimizers.random_search:RandomSearch",
    "nelder-mead": "respfit.optimizers.scipy_methods:NelderMead",
    "powell": "respfit.optimizers.scipy_methods:Powell",
    "staged-cma": "respfit.optimizers.staged:StagedCMA",
}


@dataclass(frozen=True)
class OptimizerInfo:
    """One registered optimiser as ``respfit optimizers`` lists it.

    status : ``ok``, ``broken`` (import failed), ``invalid`` (loaded but does not
    satisfy the protocol), ``conflict`` (another package claims the name), or
    ``not loaded`` (only discovered). reason : why, for anything but ``ok``.
    """

    name: str
    target: str
    package: str
    version: str
    status: str
    reason: str | None = None
    cls: type | None = field(default=None, compare=False, repr=False)

    @property
    def summary(self) -> str:
        return getattr(self.cls, "summary", "") if self.cls is not None else ""

    @property
    def settings(self) -> tuple[Setting, ...]:
        return tuple(getattr(self.cls, "settings_table", ())) if self.cls is not None else ()

    @property
    def capabilities(self) -> dict[str, bool]:
        """The boolean flags batch, deterministic, multi_objective, adaptive_fitness."""
        if self.cls is None:
            return {}
        return {flag: bool(getattr(self.cls, flag)) for flag in CAPABILITY_FLAGS}

    @property
    def fair_comparison(self) -> dict:
        """The flags for docs/method.md section 7's comparison: fair_fitness, equal_evaluations."""
        if self.cls is None:
            return {}
        return {"fair_fitness": self.cls.fair_fitness, "equal_evaluations": bool(self.cls.equal_evaluations)}

    @property
    def default_fitness(self) -> dict[str, str]:
        """See :func:`default_fitness_text`; empty when the class did not load."""
        return default_fitness_text(self.cls) if self.cls is not None else {}

    def to_dict(self) -> dict:
        return {
            "name": self.name, "target": self.target, "package": self.package, "version": self.version,
            "status": self.status, "reason": self.reason, "summary": self.summary,
            "capabilities": self.capabilities, "fair_comparison": self.fair_comparison,
            "default_fitness": self.default_fitness,
            "settings": [{"name": s.name, "type": s.type.__name__, "default": s.default,
                          "range": s.range_text(), "meaning": s.meaning} for s in self.settings],
        }


@dataclass(frozen=True)
class _Entry:
    name: str
    target: str
    package: str
    version: str
    ep: EntryPoint | None


_lock = threading.Lock()
_cache: dict[str, list[_Entry]] | None = None


def _discover(refresh: bool = False) -> dict[str, list[_Entry]]:
    """Entry points by name (not loaded); several entries for a name mean a conflict."""
    global _cache
    with _lock:
        if _cache is not None and not refresh:
            return _cache
        found: dict[str, list[_Entry]] = {}
        for ep in entry_points(group=GROUP):
            dist = getattr(ep, "dist", None)
            package = dist.name if dist is not None else "(unknown package)"
            version = dist.version if dist is not None else "?"
            entries = found.setdefault(ep.name, [])
            if any(e.package == package and e.target == ep.value for e in entries):
                continue  # the same distribution seen twice on sys.path
            entries.append(_Entry(ep.name, ep.value, package, version, ep))
        if not any(e.package == "respfit" for es in found.values() for e in es):
            from .._version import __version__

            for name, target in _BUILTINS.items():
                found.setdefault(name, []).append(_Entry(name, target, "respfit", f"{__version__} (source tree)", None))
        _cache = found
        return found


def check_optimizer_class(obj, name: str) -> str | None:
    """Why ``obj`` (loaded for entry point ``name``) does not satisfy the protocol; None if it does."""
    if not isinstance(obj, type) or not issubclass(obj, Optimizer):
        return f"{obj!r} is not a subclass of respfit.optimizers.Optimizer"
    if obj.name != name:
        return f"its class attribute name={obj.name!r} differs from the entry point name {name!r}"
    if not isinstance(obj.summary, str) or not obj.summary.strip():
        return "it has no one-line summary (class attribute summary)"
    table = obj.settings_table
    if not isinstance(table, tuple) or not all(isinstance(s, Setting) for s in table):
        return "settings_table is not a tuple of respfit.optimizers.Setting"
    names = [s.name for s in table]
    if len(set(names)) != len(names):
        return f"settings_table repeats a name: {names}"
    for flag in (*CAPABILITY_FLAGS, "equal_evaluations"):
        if not isinstance(getattr(obj, flag), bool):
            return f"capability flag {flag} is {getattr(obj, flag)!r}, not a bool (True or False)"
    if obj.fair_fitness not in FAIR_FITNESS:
        return f"capability flag fair_fitness is {obj.fair_fitness!r}; expected one of {', '.join(map(repr, FAIR_FITNESS))}"
    if obj.multi_objective and obj._front is Optimizer._front:
        return "it declares multi_objective=True but does not implement _front() (its non-dominated set)"
    if obj._stored is not Optimizer._stored and obj._rescore is Optimizer._rescore:
        return "it keeps fitnesses (_stored) but does not implement _rescore()"
    for hook in ("_ask", "_tell"):
        if getattr(obj, hook) is getattr(Optimizer, hook):
            return f"it does not implement {hook}()"
    try:
        obj().validated_settings()
    except Exception as exc:
        return f"its default settings do not validate: {exc}"
    return None


def _load(entry: _Entry) -> OptimizerInfo:
    try:
        if entry.ep is not None:
            obj = entry.ep.load()
        else:
            module, _, attr = entry.target.partition(":")
            obj = getattr(importlib.import_module(module), attr)
    except Exception as exc:  # a broken plugin is reported, never breaks the others
        return OptimizerInfo(entry.name, entry.target, entry.package, entry.version, "broken",
                             f"import failed: {type(exc).__name__}: {exc}")
    reason = check_optimizer_class(obj, entry.name)
    if reason is not None:
        return OptimizerInfo(entry.name, entry.target, entry.package, entry.version, "invalid",
                             f"does not satisfy the optimiser protocol: {reason}")
    return OptimizerInfo(entry.name, entry.target, entry.package, entry.version, "ok", None, obj)


def _conflict_reason(name: str, entries: list[_Entry]) -> str:
    who = " and ".join(f"{e.package} {e.version} ({e.target})" for e in entries)
    return f"the name {name!r} is claimed by {len(entries)} packages: {who}; uninstall one of them"


def available_optimizers(*, refresh: bool = False) -> tuple[OptimizerInfo, ...]:
    """Every registered optimiser, sorted by name, each loaded and checked.

    Never raises for a bad plugin: it appears with its status and reason.
    ``refresh`` re-reads the installed packages' entry points.
    """
    out = []
    for name, entries in sorted(_discover(refresh).items()):
        if len(entries) > 1:
            reason = _conflict_reason(name, entries)
            out.extend(OptimizerInfo(name, e.target, e.package, e.version, "conflict", reason) for e in entries)
        else:
            out.append(_load(entries[0]))
    return tuple(out)


def get_optimizer_class(name: str, *, refresh: bool = False) -> type[Optimizer]:
    """The optimiser class registered as ``name``; SettingsError (listing the names) if none."""
    found = _discover(refresh)
    entries = found.get(name)
    if not entries:
        close = difflib.get_close_matches(str(name), list(found), n=1)
        raise SettingsError(
            f"unknown optimizer {name!r}" + (f" (did you mean {close[0]!r}?)" if close else "")
            + f"; registered optimizers are: {', '.join(sorted(found))} (see `respfit optimizers`); a plugin's "
            "optimizers (e.g. cma, nsga2) are registered once its package is installed"
        )
    if len(entries) > 1:
        raise SettingsError(f"optimizer {name!r} cannot be chosen: " + _conflict_reason(name, entries))
    info = _load(entries[0])
    if info.status != "ok":
        raise SettingsError(f"optimizer {name!r} from {info.package} {info.version} is {info.status}: {info.reason}")
    return info.cls


def get_optimizer(name: str, **settings) -> Optimizer:
    """An instance of the optimiser registered as ``name`` with ``settings`` (validated now,
    so a typo is reported before any work starts)."""
    opt = get_optimizer_class(name)(**settings)
    opt.validated_settings()
    return opt
