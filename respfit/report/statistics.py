"""Statistics of a study: is the adaptive EA more accurate and more stable?

Per problem (patient, target state) and organ, the final E_RMS of the adaptive
method (an optimiser whose class declares ``adaptive_fitness``) is compared with each
other method's:

- another method with two or more runs: the two-sided Mann-Whitney U rank test
  (:func:`scipy.stats.mannwhitneyu`, exact for small samples without ties);
- a method with one run on that problem (a deterministic method, run once): the
  two-sided one-sample Wilcoxon signed-rank test of the adaptive runs' differences
  from that single value (:func:`scipy.stats.wilcoxon`).

The p values of every test of the study are corrected together with Holm's
step-down method (:func:`holm`), which controls the family-wise error rate;
``significant`` is a corrected p below :data:`ALPHA`. The spread over seeds
(standard deviation with ddof=1, interquartile range) measures stability.

Over all problems at once (:func:`pooled_statistics`): per organ, each run's error as
a fraction of its problem's no-motion error, pooled over the problems two methods
share, compared with the Mann-Whitney U test (Holm-corrected over those tests).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Significance level of the corrected p values.
ALPHA = 0.05

MANN_WHITNEY = "mann-whitney-u"
WILCOXON_ONE_SAMPLE = "wilcoxon-one-sample"


def holm(p_values) -> np.ndarray:
    """Holm's step-down correction of ``(m,)`` p values (family-wise error rate).

    The k-th smallest p (k = 0..m-1) becomes ``max over j <= k of min(1, (m - j) p_(j))``;
    the result is in the input's order. NaN entries (no test) stay NaN and do not count in m.
    """
    p = np.asarray(p_values, dtype=np.float64)
    out = np.full(p.shape, np.nan)
    ok = np.flatnonzero(~np.isnan(p))
    m = len(ok)
    if m == 0:
        return out
    order = ok[np.argsort(p[ok], kind="stable")]
    adjusted = np.minimum(1.0, (m - np.arange(m)) * p[order])
    out[order] = np.maximum.accumulate(adjusted)
    return out


@dataclass(frozen=True)
class Spread:
    """Summary of one sample of final errors (mm): n, mean, std (ddof=1; 0 for one
    value), median, interquartile range."""

    n: int
    mean: float
    std: float
    median: float
    iqr: float

    @classmethod
    def of(cls, values) -> "Spread":
        v = np.asarray(values, dtype=np.float64)
        if len(v) == 0:
            return cls(0, math.nan, math.nan, math.nan, math.nan)
        q1, q3 = np.percentile(v, [25, 75])
        return cls(len(v), float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0,
                   float(np.median(v)), float(q3 - q1))


@dataclass(frozen=True)
class Comparison:
    """One test of the adaptive method's sample against another method's.

    test : :data:`MANN_WHITNEY` or :data:`WILCOXON_ONE_SAMPLE` (or "" when no test is
    possible, e.g. all values equal); p : its two-sided p value (NaN without a test);
    direction : "adaptive lower", "other lower" or "equal", from the medians (for the
    one-sample test: the median difference).
    """

    test: str
    p: float
    direction: str


def compare(adaptive, other) -> Comparison:
    """Two-sided test of the final errors ``adaptive`` (n >= 1 values) against
    ``other`` (one value: the one-sample Wilcoxon test on the differences; more: the
    Mann-Whitney U test)."""
    from scipy import stats

    a = np.asarray(adaptive, dtype=np.float64)
    b = np.asarray(other, dtype=np.float64)
    if len(a) == 0 or len(b) == 0:
        return Comparison("", math.nan, "")
    if len(b) == 1:
        diff = a - b[0]
        effect = float(np.median(diff))
        if np.all(diff == 0):
            return Comparison("", math.nan, "equal")
        p = float(stats.wilcoxon(diff, alternative="two-sided").pvalue)
        return Comparison(WILCOXON_ONE_SAMPLE, p, _direction(effect))
    effect = float(np.median(a) - np.median(b))
    if np.all(a == a[0]) and np.all(b == a[0]):
        return Comparison("", math.nan, "equal")
    p = float(stats.mannwhitneyu(a, b, alternative="two-sided").pvalue)
    return Comparison(MANN_WHITNEY, p, _direction(effect))


def _with_holm(rows: list[dict]) -> list[dict]:
    """``rows`` with ``p_holm`` (their ``p_value``s Holm-corrected together) and
    ``significant`` (corrected p < :data:`ALPHA`; "" without a test)."""
    for r, q in zip(rows, holm([r["p_value"] for r in rows])):
        r["p_holm"] = float(q)
        r["significant"] = "" if math.isnan(q) else bool(q < ALPHA)
    return rows


def _direction(effect: float) -> str:
    return "adaptive lower" if effect < 0 else "other lower" if effect > 0 else "equal"


STATISTICS_COLUMNS = ("patient", "state", "organ", "method", "role", "n", "mean_mm", "std_mm", "median_mm",
                      "iqr_mm", "compared_with", "test", "p_value", "p_holm", "significant", "direction")


def study_statistics(values: dict, adaptive_methods) -> list[dict]:
    """The rows of ``statistics.csv``.

    values : ``{(patient, state, organ, method): [final E_RMS mm, ...]}``.
    adaptive_methods : the methods whose runs are the adaptive EA's.

    One row per (patient, state, organ, method) with the method's spread; a
    non-adaptive method's row also holds its test against the adaptive method of the
    same problem (one row per adaptive method if there are several), the Holm-corrected
    p over all tests in the study, ``significant`` (corrected p < :data:`ALPHA`) and
    the direction. Rows of adaptive methods have role "adaptive" and no test.
    """
    adaptive_methods = list(adaptive_methods)
    rows = []
    keys = sorted(values, key=lambda k: (str(k[0]), str(k[1]), k[2] if isinstance(k[2], str) else str(k[2]), str(k[3])))
    for patient, state, organ, method in keys:
        s = Spread.of(values[(patient, state, organ, method)])
        base = {"patient": patient, "state": state, "organ": organ, "method": method, "n": s.n,
                "mean_mm": s.mean, "std_mm": s.std, "median_mm": s.median, "iqr_mm": s.iqr}
        if method in adaptive_methods:
            rows.append({**base, "role": "adaptive", "compared_with": "", "test": "", "p_value": math.nan,
                         "direction": ""})
            continue
        against = [m for m in adaptive_methods if (patient, state, organ, m) in values]
        if not against:
            rows.append({**base, "role": "other", "compared_with": "", "test": "", "p_value": math.nan,
                         "direction": ""})
        for m in against:
            c = compare(values[(patient, state, organ, m)], values[(patient, state, organ, method)])
            rows.append({**base, "role": "other", "compared_with": m, "test": c.test, "p_value": c.p,
                         "direction": c.direction})
    return _with_holm(rows)


POOLED_COLUMNS = ("organ", "method", "compared_with", "problems", "n", "adaptive_n", "median_ratio",
                  "adaptive_median_ratio", "problems_adaptive_lower", "test", "p_value", "p_holm", "significant",
                  "direction")


def pooled_statistics(values: dict, identity: dict, adaptive_methods) -> list[dict]:
    """The rows of ``statistics_pooled.csv``: each method against each adaptive method
    over all the problems both ran, per organ.

    values : ``{(patient, state, organ, method): [final E_RMS mm, ...]}``; identity :
    ``{(patient, state, organ): no-motion E_RMS mm}``. Each run's error is divided by
    its problem's no-motion error (a ratio: problems with large and small motion
    weigh alike), the ratios of the shared problems are pooled, and the two pools
    compared with the two-sided Mann-Whitney U test; p values are Holm-corrected over
    these tests. A per-problem test with a handful of seeds cannot separate methods
    whose differences are a fraction of their spread; the pool of all problems can.
    ``problems_adaptive_lower``: on how many of the shared problems the adaptive
    method's mean error is the lower.
    """
    adaptive_methods = list(adaptive_methods)
    methods = list(dict.fromkeys(k[3] for k in values))
    organs = list(dict.fromkeys(k[2] for k in values))
    rows = []
    for organ in organs:
        for method in methods:
            if method in adaptive_methods:
                continue
            for ref in adaptive_methods:
                shared = [(p, s) for (p, s, o, m) in values if o == organ and m == method
                          and (p, s, o, ref) in values and identity.get((p, s, o), 0) > 0]
                if not shared:
                    continue
                ratio = {m: np.concatenate([np.asarray(values[(p, s, organ, m)], dtype=np.float64)
                                            / identity[(p, s, organ)] for p, s in shared]) for m in (method, ref)}
                lower = sum(np.mean(values[(p, s, organ, ref)]) < np.mean(values[(p, s, organ, method)])
                            for p, s in shared)
                c = compare(ratio[ref], ratio[method]) if len(ratio[method]) > 1 else Comparison("", math.nan, "")
                rows.append({"organ": organ, "method": method, "compared_with": ref, "problems": len(shared),
                             "n": len(ratio[method]), "adaptive_n": len(ratio[ref]),
                             "median_ratio": float(np.median(ratio[method])),
                             "adaptive_median_ratio": float(np.median(ratio[ref])),
                             "problems_adaptive_lower": int(lower), "test": c.test, "p_value": c.p,
                             "direction": c.direction})
    return _with_holm(rows)
