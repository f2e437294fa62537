"""The 15 parameters of the respiration model: names, symbols, units, ranges.

docs/method.md section 3 lists the parameters; this module is the one place that gives
them names, units and the ranges (lower, upper) that optimisers search. Ranges are
part of the model's parameter space and may be overridden by the user from a TOML or
JSON file (:meth:`ParameterSpace.from_file`)::

    # ranges.toml
    [ranges]
    force_z = [-30.0, 10.0]
    d_ribs = [0.0, 15.0]

Optimisers work on the unit cube; :meth:`ParameterSpace.from_unit` maps it affinely
onto the ranges. A parameter set is stored for ``respfit simulate --params`` as JSON
by name, with units (:func:`save_params`, :func:`load_params`).

Frames and units: millimetres, world (LPS) coordinates; the plane offset ``d`` is
measured from the diaphragm's centroid (docs/method.md **Decision**), so its range does not
depend on where the scanner put the patient.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from .. import organs
from .._validation import is_number, number
from ..errors import InputError

FRACTION = "fraction of rest length"


@dataclass(frozen=True)
class Parameter:
    """One model parameter: ``name`` (identifier), ``symbol`` (as in docs/method.md),
    ``unit``, ``meaning``, the default search range ``lower``..``upper``, and the
    physically valid interval ``valid`` (a value outside it is an error even when the
    user widens the range)."""

    name: str
    symbol: str
    unit: str
    meaning: str
    lower: float
    upper: float
    valid: tuple[float, float]


# Each default range is a starting point (docs/method.md section 3: ranges a prototype
# searched with some success), justified in the comment beside it.
PARAMETERS: tuple[Parameter, ...] = (
    # ChainMail limits, 0..0.5: breathing strains soft tissue by a few to ~20 %; at
    # 0.5 a link may already shorten to half or grow by half, beyond which tetrahedra
    # invert; compression is physically capped at 1 (a link cannot reverse). The lower
    # bound 0 is the end of the valid interval, not a search choice: a stretch limit of
    # 0 means links cannot lengthen, so the free nodes are dragged along by the
    # attached ones as far as the model can drag them (fits of a liver that moves
    # nearly as a whole end there; near_bounds flags it).
    Parameter("liver_compression", "S_l", FRACTION, "ChainMail compression limit of liver links", 0.0, 0.5, (0.0, 1.0)),
    Parameter("liver_stretch", "Str_l", FRACTION, "ChainMail stretch limit of liver links", 0.0, 0.5, (0.0, math.inf)),
    Parameter("liver_shear", "Sh_l", FRACTION, "ChainMail shear limit of liver links", 0.0, 0.5, (0.0, math.inf)),
    Parameter("diaphragm_compression", "S_d", FRACTION, "ChainMail compression limit of diaphragm links", 0.0, 0.5, (0.0, 1.0)),
    Parameter("diaphragm_stretch", "Str_d", FRACTION, "ChainMail stretch limit of diaphragm links", 0.0, 0.5, (0.0, math.inf)),
    Parameter("diaphragm_shear", "Sh_d", FRACTION, "ChainMail shear limit of diaphragm links", 0.0, 0.5, (0.0, math.inf)),
    # Plane normal components, -1..1 each: the cube holds every direction (the normal
    # is normalised before use), with no preferred orientation.
    Parameter("plane_a", "a", "unitless", "x component of the tendon/muscle plane normal", -1.0, 1.0, (-math.inf, math.inf)),
    Parameter("plane_b", "b", "unitless", "y component of the tendon/muscle plane normal", -1.0, 1.0, (-math.inf, math.inf)),
    Parameter("plane_c", "c", "unitless", "z component of the tendon/muscle plane normal", -1.0, 1.0, (-math.inf, math.inf)),
    # Plane offset from the diaphragm centroid, -60..60 mm (the prototype's range): for
    # a plane with a near-vertical normal this runs past the dome's superior-inferior
    # extent on both sides (no tendon, all tendon); for a near-horizontal normal it
    # covers only the central 120 mm of a sheet 250 to 300 mm wide left-right (180 to
    # 220 mm anterior-posterior), so "all tendon" is reached only with a vertical
    # normal. Fits that end near +60 mm want nearly all tendon with a rib-fixed rim.
    Parameter("plane_d", "d", "mm", "plane offset: tendon = {x : n.(x - centroid) + d > 0}", -60.0, 60.0, (-math.inf, math.inf)),
    # Rib attachment distance, 0..30 mm: 0 fixes nothing; the costal attachment of the
    # diaphragm spans the lower ribs and their cartilages, about one rib spacing
    # (20 to 30 mm) from the segmented ribs. Segmentations label bone, not costal
    # cartilage, and the crura attach to the lumbar spine: where the attachment runs
    # along cartilage it lies farther than 30 mm from a segmented rib.
    Parameter("d_ribs", "D_ribs", "mm", "diaphragm nodes closer than this to the ribs are fixed", 0.0, 30.0, (0.0, math.inf)),
    # Tendon displacement, -25..25 mm per axis: tidal dome excursion is 10 to 20 mm
    # superior-inferior, 2 to 5 mm anterior-posterior, 1 to 3 mm left-right (docs/method.md
    # section 1); 25 mm covers deep breaths, the same range on every axis keeps the
    # cube free of a preferred direction.
    Parameter("force_x", "F_x", "mm", "displacement of every tendon node, x (patient left)", -25.0, 25.0, (-math.inf, math.inf)),
    Parameter("force_y", "F_y", "mm", "displacement of every tendon node, y (posterior)", -25.0, 25.0, (-math.inf, math.inf)),
    Parameter("force_z", "F_z", "mm", "displacement of every tendon node, z (superior)", -25.0, 25.0, (-math.inf, math.inf)),
    # Liver attachment distance, 0..40 mm: 0 attaches nothing (the liver stays at
    # rest); the liver dome lies against the diaphragm over a band a few centimetres
    # deep, and 40 mm is about a quarter of the liver's superior-inferior extent.
    Parameter("d_diaph", "D_diaph", "mm", "liver nodes closer than this to the diaphragm follow it", 0.0, 40.0, (0.0, math.inf)),
)

NAMES: tuple[str, ...] = tuple(p.name for p in PARAMETERS)
N_PARAMETERS = len(PARAMETERS)
INDEX = {name: i for i, name in enumerate(NAMES)}
_BY_NAME = {p.name: p for p in PARAMETERS}
#: The ChainMail limits of each deformed organ's links, parameters ``<organ>_<limit>``.
LIMITS = ("compression", "stretch", "shear")


def limit_names(organ: str) -> tuple[str, str, str]:
    """The names of ``organ``'s compression, stretch and shear parameters."""
    return tuple(f"{organ}_{limit}" for limit in LIMITS)


_missing = [n for o in organs.DEFORMED for n in limit_names(o) if n not in INDEX]
if _missing:
    raise RuntimeError(f"respfit.organs: every deformed organ needs its ChainMail limits; no parameter {_missing}")


def _unknown(names, what: str) -> InputError:
    return InputError(f"{what}: unknown parameter name(s) {', '.join(sorted(names))}; valid names: {', '.join(NAMES)}")


class ParameterSpace:
    """The search box of the 15 parameters.

    ranges : optional overrides ``{name: (lower, upper)}``; the other parameters keep
    their default range. Every bound must be finite, lower < upper, and inside the
    parameter's physically valid interval (e.g. compression in [0, 1]).
    """

    def __init__(self, ranges: Mapping[str, tuple[float, float]] | None = None):
        lower = np.array([p.lower for p in PARAMETERS], dtype=np.float64)
        upper = np.array([p.upper for p in PARAMETERS], dtype=np.float64)
        ranges = dict(ranges or {})
        unknown = set(ranges) - set(NAMES)
        if unknown:
            raise _unknown(unknown, "parameter ranges")
        for name, bounds in ranges.items():
            try:
                lo, hi = (float(b) for b in bounds)
            except (TypeError, ValueError):
                raise InputError(f"range of {name}: expected [lower, upper], got {bounds!r}") from None
            p = _BY_NAME[name]
            if not (math.isfinite(lo) and math.isfinite(hi)) or not lo < hi:
                raise InputError(f"range of {name}: expected finite lower < upper, got [{lo}, {hi}]")
            if lo < p.valid[0] or hi > p.valid[1]:
                raise InputError(f"range of {name}: [{lo}, {hi}] leaves the valid interval "
                                 f"[{p.valid[0]}, {p.valid[1]}] ({p.unit})")
            lower[INDEX[name]], upper[INDEX[name]] = lo, hi
        self.lower = lower
        self.upper = upper
        self.lower.setflags(write=False)
        self.upper.setflags(write=False)

    # -- construction from files ---------------------------------------------

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "ParameterSpace":
        """Range overrides from a TOML or JSON file with a ``ranges`` table:
        ``[ranges]`` / ``{"ranges": {"force_z": [-30, 10], ...}}``."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise InputError(f"parameter ranges file {str(path)!r}: cannot read it ({exc.strerror})") from None
        if path.suffix.lower() == ".toml":
            import tomllib

            try:
                data = tomllib.loads(text)
            except tomllib.TOMLDecodeError as exc:
                raise InputError(f"parameter ranges file {str(path)!r}: not valid TOML ({exc})") from None
        else:
            try:
                data = json.loads(text)
            except json.JSONDecodeError as exc:
                raise InputError(f"parameter ranges file {str(path)!r}: not valid JSON ({exc}); "
                                 "use a .toml suffix for TOML") from None
        if not isinstance(data, dict) or not isinstance(data.get("ranges"), dict):
            raise InputError(f"parameter ranges file {str(path)!r}: expected a 'ranges' table mapping "
                             "parameter names to [lower, upper], e.g. [ranges] force_z = [-30.0, 10.0]")
        extra = set(data) - {"ranges"}
        if extra:
            raise InputError(f"parameter ranges file {str(path)!r}: unexpected key(s) {', '.join(sorted(extra))}; "
                             "only 'ranges' is read")
        try:
            return cls(data["ranges"])
        except InputError as exc:
            raise InputError(f"parameter ranges file {str(path)!r}: {exc}") from None

    # -- properties ------------------------------------------------------------

    names = NAMES
    parameters = PARAMETERS

    @property
    def bounds(self) -> np.ndarray:
        """(15, 2) float64: lower and upper bound of each parameter, in its unit."""
        return np.stack([self.lower, self.upper], axis=1)

    @property
    def span(self) -> np.ndarray:
        """(15,) upper - lower."""
        return self.upper - self.lower

    def ranges(self) -> dict[str, tuple[float, float]]:
        """``{name: (lower, upper)}`` for all 15 parameters."""
        return {n: (float(lo), float(hi)) for n, lo, hi in zip(NAMES, self.lower, self.upper)}

    def overrides(self) -> dict[str, tuple[float, float]]:
        """The ranges that differ from the defaults, ``{name: (lower, upper)}``."""
        return {n: r for n, r in self.ranges().items() if r != (_BY_NAME[n].lower, _BY_NAME[n].upper)}

    def __repr__(self) -> str:
        return f"ParameterSpace({self.overrides() or 'default ranges'})"

    def __eq__(self, other) -> bool:
        return isinstance(other, ParameterSpace) and np.array_equal(self.bounds, other.bounds)

    def __hash__(self) -> int:
        return hash(self.bounds.tobytes())

    # -- mappings --------------------------------------------------------------

    def from_unit(self, u) -> np.ndarray:
        """Unit cube -> parameters: ``lower + u * (upper - lower)``; (15,) or (n, 15)."""
        u = _shape("unit-cube point", u)
        return self.lower + u * self.span

    def to_unit(self, p) -> np.ndarray:
        """Parameters -> unit cube (inverse of :meth:`from_unit`); (15,) or (n, 15)."""
        p = _shape("parameter vector", p)
        return (p - self.lower) / self.span

    def to_dict(self, p) -> dict[str, float]:
        """A (15,) vector as ``{name: value}`` (in the parameter order)."""
        p = _shape("parameter vector", p)
        if p.ndim != 1:
            raise InputError(f"parameter vector: expected shape ({N_PARAMETERS},), got {p.shape}")
        return {n: float(v) for n, v in zip(NAMES, p)}

    def from_dict(self, values: Mapping[str, float]) -> np.ndarray:
        """``{name: value}`` with all 15 names -> (15,) vector."""
        unknown = set(values) - set(NAMES)
        if unknown:
            raise _unknown(unknown, "parameter set")
        missing = [n for n in NAMES if n not in values]
        if missing:
            raise InputError(f"parameter set: missing {', '.join(missing)} (all {N_PARAMETERS} are needed: {', '.join(NAMES)})")
        try:
            return np.array([float(values[n]) for n in NAMES], dtype=np.float64)
        except (TypeError, ValueError):
            bad = [n for n in NAMES if not _is_number(values[n])]
            raise InputError(f"parameter set: not a number: {', '.join(f'{n}={values[n]!r}' for n in bad)}") from None

    def validate(self, p, *, within_ranges: bool = True) -> np.ndarray:
        """Check a (15,) vector or an (n, 15) batch; return it as float64.

        Errors (:class:`InputError`) name the parameter, the value and the allowed
        interval: wrong shape, NaN or inf, outside the physically valid interval, or
        (``within_ranges``) outside this space's range.
        """
        p = _shape("parameter vector", p)
        rows = p.reshape(-1, N_PARAMETERS)
        bad = ~np.isfinite(rows)
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise InputError(f"parameter {NAMES[c]} is {rows[r, c]} (row {r}); parameters must be finite numbers")
        for lo, hi, what in ((_VALID_LO, _VALID_HI, "valid interval"), (self.lower, self.upper, "search range")):
            if what == "search range" and not within_ranges:
                continue
            out = (rows < lo) | (rows > hi)
            if out.any():
                msgs = []
                for r, c in np.argwhere(out)[:5]:
                    msgs.append(f"{NAMES[c]} = {rows[r, c]:g} {PARAMETERS[c].unit} (row {r}) outside [{lo[c]:g}, {hi[c]:g}]")
                hint = "" if what == "valid interval" else "; widen the range (ranges file) if that is intended"
                raise InputError(f"parameters outside the {what}: " + "; ".join(msgs) + hint)
        return p


#: The physically valid interval of every parameter, (15,) each (checked per simulation).
_VALID_LO = np.array([q.valid[0] for q in PARAMETERS])
_VALID_HI = np.array([q.valid[1] for q in PARAMETERS])


def _is_number(v) -> bool:
    try:
        float(v)
    except (TypeError, ValueError):
        return False
    return not isinstance(v, bool)


def _shape(what: str, p) -> np.ndarray:
    if np.iscomplexobj(p):
        raise InputError(f"{what}: expected real numbers, got complex values")
    try:
        arr = np.asarray(p, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected numbers, got {type(p).__name__}") from None
    if arr.shape[-1:] != (N_PARAMETERS,) or arr.ndim not in (1, 2):
        raise InputError(f"{what}: expected shape ({N_PARAMETERS},) or (n, {N_PARAMETERS}), got {arr.shape}")
    return arr


DEFAULT_SPACE = ParameterSpace()

PARAMS_FORMAT = "respfit-parameters"


def save_params(path: str | os.PathLike, p, *, space: ParameterSpace | None = None, note: str | None = None) -> Path:
    """Write a (15,) parameter vector as JSON, by name with units (atomically)::

        {"format": "respfit-parameters", "version": 1,
         "parameters": {"liver_compression": {"value": 0.1, "unit": "fraction of rest length"}, ...}}
    """
    from .._io import atomic_write_json

    space = space or DEFAULT_SPACE
    p = space.validate(p, within_ranges=False)
    values = space.to_dict(p)
    doc = {"format": PARAMS_FORMAT, "version": 1,
           "parameters": {n: {"value": values[n], "unit": _BY_NAME[n].unit, "symbol": _BY_NAME[n].symbol} for n in NAMES}}
    if note:
        doc["note"] = str(note)
    return atomic_write_json(path, doc)


def load_params(path: str | os.PathLike, *, space: ParameterSpace | None = None, within_ranges: bool = False) -> np.ndarray:
    """Read a parameter file written by :func:`save_params` (or a plain
    ``{"parameters": {name: value}}``); return the (15,) vector, validated.

    A stated unit must match the parameter's unit. ``within_ranges`` also requires the
    values to lie in ``space``'s ranges.
    """
    space = space or DEFAULT_SPACE
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(f"parameter file {str(path)!r}: cannot read it ({exc.strerror})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"parameter file {str(path)!r}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("parameters"), dict):
        raise InputError(f"parameter file {str(path)!r}: expected a JSON object with a 'parameters' mapping "
                         f"of the {N_PARAMETERS} names ({', '.join(NAMES)}) to values")
    if doc.get("format", PARAMS_FORMAT) != PARAMS_FORMAT:
        raise InputError(f"parameter file {str(path)!r}: format {doc.get('format')!r}, expected {PARAMS_FORMAT!r}")
    values = {}
    for name, entry in doc["parameters"].items():
        if isinstance(entry, dict):
            if "value" not in entry:
                raise InputError(f"parameter file {str(path)!r}: {name} has no 'value'")
            unit = entry.get("unit")
            if unit is not None and name in _BY_NAME and unit != _BY_NAME[name].unit:
                raise InputError(f"parameter file {str(path)!r}: {name} is given in {unit!r}, "
                                 f"expected {_BY_NAME[name].unit!r}")
            values[name] = entry["value"]
        else:
            values[name] = entry
        v = values[name]
        if not is_number(v):
            raise InputError(f"parameter file {str(path)!r}: {name} is {v!r}; expected a number")
    try:
        p = space.from_dict(values)
        return space.validate(p, within_ranges=within_ranges)
    except InputError as exc:
        raise InputError(f"parameter file {str(path)!r}: {exc}") from None


def near_bounds(x, space: ParameterSpace | None = None, *, tolerance: float = 0.01) -> list[dict]:
    """The parameters of ``x`` that lie within ``tolerance`` times their range's width
    of a bound of ``space`` (default ranges if None), in parameter order.

    x : a (15,) vector, or a mapping of the 15 names to values or to ``{"value": v}``
    entries (a result file's ``best_params``). Each hit is a dict ``name``, ``value``,
    ``unit``, ``bound`` ("low" or "high"), ``bound_value`` and ``distance`` (|value -
    bound|, in the parameter's unit). A fitted value at a bound says the optimum may
    lie outside the searched range, or that the bound is a physical limit the data
    push against (e.g. a stretch limit of 0).
    """
    space = space or DEFAULT_SPACE
    if isinstance(x, Mapping):
        values = {k: (v["value"] if isinstance(v, Mapping) and "value" in v else v) for k, v in x.items()}
        p = space.from_dict(values)
    else:
        p = _shape("parameter vector", x)
        if p.ndim != 1:
            raise InputError(f"near_bounds: expected one ({N_PARAMETERS},) vector, got shape {p.shape}")
    number("near_bounds: tolerance", tolerance, low=0.0, high=0.5, high_open=True,
           meaning="a fraction of each range's width")
    if not np.all(np.isfinite(p)):
        raise InputError("near_bounds: the parameter vector holds NaN or inf")
    margin = tolerance * space.span
    out = []
    for i, name in enumerate(NAMES):
        for bound, b in (("low", space.lower[i]), ("high", space.upper[i])):
            dist = abs(float(p[i]) - float(b))
            if dist <= margin[i]:
                out.append({"name": name, "value": float(p[i]), "unit": PARAMETERS[i].unit, "bound": bound,
                            "bound_value": float(b), "distance": dist})
    return out


def describe() -> str:
    """A plain-text table of the 15 parameters (name, symbol, unit, default range)."""
    lines = [f"{'#':>2}  {'name':<22} {'symbol':<7} {'range':<16} unit"]
    for i, p in enumerate(PARAMETERS, 1):
        lines.append(f"{i:>2}  {p.name:<22} {p.symbol:<7} {f'[{p.lower:g}, {p.upper:g}]':<16} {p.unit}")
    return "\n".join(lines)
