"""Label maps: which label values of a segmentation make up each organ.

A :class:`LabelMap` maps organ names to tuples of integer label values. Organs that
respfit meshes are ``liver``, ``diaphragm`` and ``ribs``; ``lung_bases`` (the lower
lung lobes) and ``abdomen`` (organs under the diaphragm besides the liver, such as
spleen and stomach) are used only to derive a diaphragm when the segmentation has
none (see :mod:`respfit.meshing.diaphragm`).

Presets: ``respfit`` (written by ``respfit phantom``) and ``totalsegmentator``
(TotalSegmentator v2 "total" task). A user's own map is a JSON or TOML file
``{organ: value or [values]}``, optionally under a ``labels`` table. ``auto`` (the
default of ``respfit prepare``) picks a preset from the label values present
(:func:`choose_label_map`); a preset is checked against the values present before
anything is meshed (:func:`check_fits`), so that a segmentation read with the wrong
map is refused instead of meshed as the wrong organs.
"""

from __future__ import annotations

import json
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

from . import organs
from ._validation import did_you_mean, is_whole_number
from .errors import InputError

#: Organs that become meshes in a bundle (:mod:`respfit.organs`).
MESHED_ORGANS = organs.MESHED
#: Organs used only to derive an unlabelled one.
HELPER_ORGANS = organs.HELPERS
KNOWN_ORGANS = organs.NAMES

#: The default respfit label values, as written by ``respfit phantom``.
RESPFIT_LABELS: dict[str, tuple[int, ...]] = {o.name: o.respfit_labels for o in organs.ORGANS if o.respfit_labels}

#: TotalSegmentator v2 "total" classes (:data:`respfit.organs.ORGANS`). It has no
#: diaphragm class.
TOTALSEGMENTATOR_LABELS: dict[str, tuple[int, ...]] = {o.name: o.totalsegmentator_labels for o in organs.ORGANS
                                                       if o.totalsegmentator_labels}


def describe_labels(table: Mapping[str, tuple[int, ...]]) -> str:
    """``{"liver": (1,), ...}`` as text for messages: ``2 diaphragm, 1 liver, ...``."""
    def values(v):
        runs: list[list[int]] = []
        for x in sorted(v):
            if runs and x == runs[-1][-1] + 1:
                runs[-1].append(x)
            else:
                runs.append([x])
        return "/".join(str(r[0]) if len(r) == 1 else f"{r[0]}-{r[-1]}" for r in runs)
    return ", ".join(f"{values(v)} {o.replace('_', ' ')}" for o, v in table.items())


@dataclass(frozen=True)
class LabelMap:
    """Organ name -> label values, with the name it was loaded from."""

    name: str
    organs: Mapping[str, tuple[int, ...]] = field(default_factory=dict)

    def values(self, organ: str) -> tuple[int, ...]:
        """Label values of ``organ`` (an empty tuple if the map does not list it)."""
        return tuple(self.organs.get(organ, ()))

    def to_json(self) -> dict:
        return {"name": self.name, "organs": {k: list(v) for k, v in self.organs.items()}}

    @classmethod
    def from_json(cls, data: Mapping) -> "LabelMap":
        return cls(name=str(data["name"]), organs={k: tuple(int(x) for x in v) for k, v in data["organs"].items()})


PRESETS: dict[str, LabelMap] = {
    "respfit": LabelMap("respfit", RESPFIT_LABELS),
    "totalsegmentator": LabelMap("totalsegmentator", TOTALSEGMENTATOR_LABELS),
}
#: ``--labels auto``: choose a preset from the values present (:func:`choose_label_map`).
AUTO = "auto"
#: The respfit preset's labels as text for messages.
RESPFIT_TEXT = describe_labels(RESPFIT_LABELS)
#: The label values a respfit segmentation may hold (every value of the preset).
RESPFIT_VALUES = frozenset(v for vs in RESPFIT_LABELS.values() for v in vs)
#: The largest class value of TotalSegmentator v2's "total" task (costal_cartilages).
TOTALSEGMENTATOR_MAX = 117
#: TotalSegmentator's rib classes (ribs left/right 1-12 and the costal cartilages).
TOTALSEGMENTATOR_RIB_VALUES = frozenset(TOTALSEGMENTATOR_LABELS["ribs"])
#: A volume with at least this many distinct labels, none above 117, and the liver (5),
#: is taken for TotalSegmentator output even without rib labels.
TOTALSEGMENTATOR_MIN_LABELS = 10


def _show(values, limit: int = 40) -> str:
    values = list(values)
    if not values:
        return "none"
    text = ", ".join(map(str, values[:limit]))
    return text + (f" ... ({len(values)} values, up to {values[-1]})" if len(values) > limit else "")


def looks_like_respfit(present) -> bool:
    """Every value present is a respfit label (:data:`RESPFIT_LABELS`), and there is at
    least one."""
    present = set(int(v) for v in present) - {0}
    return bool(present) and present <= RESPFIT_VALUES


def looks_like_totalsegmentator(present) -> bool:
    """Every value present is a TotalSegmentator "total" class (1..117), the liver (5)
    is present, and either a rib class (92-115, 117) is present or at least
    :data:`TOTALSEGMENTATOR_MIN_LABELS` distinct classes are."""
    present = set(int(v) for v in present) - {0}
    if not present or max(present) > TOTALSEGMENTATOR_MAX or TOTALSEGMENTATOR_LABELS["liver"][0] not in present:
        return False
    return bool(present & TOTALSEGMENTATOR_RIB_VALUES) or len(present) >= TOTALSEGMENTATOR_MIN_LABELS


def likely_map(present) -> str | None:
    """The preset name the values ``present`` look like, or None."""
    if looks_like_respfit(present):
        return "respfit"
    if looks_like_totalsegmentator(present):
        return "totalsegmentator"
    return None


def choose_label_map(present, where: str) -> tuple[LabelMap, str]:
    """The ``auto`` rule: the preset whose values the segmentation holds, and why.

    ``present`` : the label values present in the reference state (0 ignored).

    1. ``respfit`` when every value present is one of its labels (2 diaphragm, 1 liver,
       3 ribs, 4 lung bases);
    2. else ``totalsegmentator`` when every value lies in its class range 1..117, the
       liver (5) is present, and so is a rib class (92-115, 117) or at least ten
       distinct classes (TotalSegmentator output holds dozens);
    3. else an :class:`InputError` listing the values found and asking for ``--labels``.

    A TotalSegmentator volume holding only values 1-4 (spleen, kidneys, gallbladder:
    no liver 5) would match rule 1; such a volume has no liver to mesh anyway.
    """
    present = sorted(set(int(v) for v in present) - {0})
    if looks_like_respfit(present):
        return PRESETS["respfit"], f"every label value present ({_show(present)}) is a respfit label"
    if looks_like_totalsegmentator(present):
        ribs = sorted(set(present) & TOTALSEGMENTATOR_RIB_VALUES)
        because = f"{len(ribs)} rib classes" if ribs else f"{len(present)} classes"
        return PRESETS["totalsegmentator"], (f"{len(present)} label values up to {present[-1]}, liver 5 and "
                                             f"{because} present: TotalSegmentator output")
    raise InputError(
        f"{where}: the label values present ({_show(present)}) fit neither the respfit map ({RESPFIT_TEXT}) "
        f"nor TotalSegmentator's (liver 5, ribs 92-115, values up to {TOTALSEGMENTATOR_MAX}); "
        "name the map with --labels: a JSON or TOML file {organ: [values]}, e.g. {\"liver\": [6], \"ribs\": [7, 8]}"
    )


def check_fits(label_map: LabelMap, present, where: str) -> None:
    """Refuse a preset that does not fit the values ``present`` (an :class:`InputError`
    listing them and naming the likely map). ``respfit`` fits when every value present
    is one of its labels; ``totalsegmentator`` when none is above 117, and the liver (5)
    is present unless some value lies above 4. A user's own map is not checked here: it may list a subset of the
    classes on purpose (an organ it lists but the volume lacks is refused when meshed).
    """
    if label_map.name not in PRESETS or PRESETS[label_map.name] is not label_map:
        return
    present = sorted(set(int(v) for v in present) - {0})
    if label_map.name == "respfit":
        bad = [v for v in present if v not in RESPFIT_VALUES]
        problem = f"{len(bad)} value(s) outside its labels {RESPFIT_TEXT}, the largest {bad[-1]}" if bad else None
    else:
        bad = [v for v in present if v > TOTALSEGMENTATOR_MAX]
        problem = f"{len(bad)} value(s) above its classes 1..117, the largest {bad[-1]}" if bad \
            else "only values 1-4 and no liver class 5" if looks_like_respfit(present) \
            and TOTALSEGMENTATOR_LABELS["liver"][0] not in present else None
    if problem is None:
        return
    likely = likely_map(present)
    advice = (f"it looks like the {likely!r} map: use --labels {likely} (or --labels auto)" if likely and likely != label_map.name
              else "give the right map with --labels: a JSON or TOML file {organ: [values]}")
    raise InputError(f"{where}: does not fit label map {label_map.name!r} ({problem}); label values present: "
                     f"{_show(present)}; {advice}")


def _as_values(organ: str, raw, source: str) -> tuple[int, ...]:
    items = raw if isinstance(raw, (list, tuple)) else [raw]
    values = []
    for item in items:
        if not is_whole_number(item) or item < 0:
            raise InputError(
                f"label map {source}: organ {organ!r} has label value {item!r}; "
                "label values must be non-negative integers, e.g. \"liver\": [5]"
            )
        values.append(item)
    if not values:
        raise InputError(f"label map {source}: organ {organ!r} lists no label values")
    return tuple(values)


def load_label_map(spec: str | os.PathLike | None) -> LabelMap:
    """A preset name (``respfit``, ``totalsegmentator``) or a JSON/TOML file path.

    ``None`` gives the ``respfit`` preset (``auto`` is resolved by the caller, which
    has the voxels: :func:`choose_label_map`). Unknown organ names, non-integer values
    and one value claimed by two organs are :class:`InputError`.
    """
    if spec is None:
        return PRESETS["respfit"]
    if str(spec) == AUTO:
        raise InputError("--labels auto is chosen from the voxels: call choose_label_map with the values present")
    text_spec = str(spec)
    if text_spec in PRESETS:
        return PRESETS[text_spec]
    path = Path(spec)
    if not path.is_file():
        raise InputError(
            f"--labels {text_spec!r} is neither {AUTO!r}, a preset ({', '.join(PRESETS)}) nor an existing "
            "JSON or TOML file mapping organ names to label values"
        )
    try:
        if path.suffix.lower() == ".toml":
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        else:
            data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"label map {path}: cannot be read as {'TOML' if path.suffix.lower() == '.toml' else 'JSON'} ({exc})") from None
    if isinstance(data, dict) and isinstance(data.get("labels"), dict):
        data = data["labels"]
    if not isinstance(data, dict) or not data:
        raise InputError(f"label map {path}: expected a table of organ name -> label values, e.g. {{\"liver\": [5]}}")
    organs: dict[str, tuple[int, ...]] = {}
    for organ, raw in data.items():
        if organ not in KNOWN_ORGANS:
            raise InputError(f"label map {path}: unknown organ {organ!r}{did_you_mean(organ, KNOWN_ORGANS)}; "
                             f"known organs are {', '.join(KNOWN_ORGANS)}")
        organs[organ] = _as_values(organ, raw, str(path))
    owner: dict[int, str] = {}
    for organ, values in organs.items():
        for v in values:
            if v in owner:
                raise InputError(f"label map {path}: label value {v} is claimed by both {owner[v]!r} and {organ!r}")
            owner[v] = organ
    return LabelMap(name=str(path), organs=organs)
