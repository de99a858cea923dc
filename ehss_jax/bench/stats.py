"""Benchmark statistics (TUNING.md section 4), from the merged table.

Per condition and entry (a law with a gain set): median, interquartile mean and
p95 of the error metrics over the non-diverged rollouts; the success probability
(not diverged and ``max_abs_error_ss <= tolerance``) with a Wilson 95 % interval;
the medians of effort, chattering and saturation; the diverged count.

Paired, per condition and pair of entries, on the same samples: the probability
that A beats B on ``max_abs_error_ss`` (a diverged rollout counts as an infinite
error, so it loses its pair; ties count one half), with a percentile-bootstrap
95 % interval, and a Wilcoxon signed-rank p-value. The test is on ranks, so a
diverged rollout enters as a value above every finite one.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy import stats

from ..runspec import paired

ERRORS = ("max_abs_error_ss", "rms_error")
EFFORTS = ("control_effort", "chattering", "chattering_valve", "saturation_fraction")
PAIR_METRIC = "max_abs_error_ss"


def wilson(k: int, n: int) -> tuple[float, float]:
    ci = stats.binomtest(int(k), int(n)).proportion_ci(0.95, method="wilson")
    return float(ci.low), float(ci.high)


def iqm(x) -> float:
    """Interquartile mean: the mean of the middle half (scipy's ``trim_mean(x, 0.25)``)."""
    return float(stats.trim_mean(np.asarray(x, float), 0.25))


def entry_stats(cols: dict, tol: float) -> dict:
    """Statistics of one entry on one condition; ``cols`` maps metric -> per-sample array."""
    div = np.asarray(cols["diverged"], bool)
    ok = ~div
    out = {"n": int(len(div)), "diverged": int(div.sum())}
    for m in ERRORS:
        v = np.asarray(cols[m], float)[ok]
        out[m] = ({"median": float(np.median(v)), "iqm": iqm(v), "p95": float(np.quantile(v, 0.95))}
                  if v.size else {"median": None, "iqm": None, "p95": None})
    k = int(np.sum(ok & (np.asarray(cols["max_abs_error_ss"], float) <= tol)))
    lo, hi = wilson(k, len(div))
    out["success"] = {"p": k / len(div), "low": lo, "high": hi, "k": k}
    for m in EFFORTS:
        if m not in cols:  # a results table written before the metric existed
            continue
        v = np.asarray(cols[m], float)[ok]
        out[m] = float(np.median(v)) if v.size else None
    e = np.asarray(cols["max_abs_error_ss"], float)
    out["worst"] = float(np.max(e)) if ok.all() and e.size else None  # None: a draw diverged
    return out


def scores(cols: dict) -> np.ndarray:
    """The pair metric per sample, ``inf`` where the rollout diverged."""
    return np.where(np.asarray(cols["diverged"], bool), np.inf, np.asarray(cols[PAIR_METRIC], float))


def group(table) -> dict:
    """``{(condition, controller, gains): {metric: per-sample array (by sample_id)}}``."""
    d = table.to_pydict()
    keys = list(zip(d["condition"], d["controller"], d["gains"]))
    out = {}
    order = np.lexsort((np.asarray(d["sample_id"]),))
    for i in order:
        k = keys[i]
        g = out.setdefault(k, {})
        for m in ("sample_id", "diverged", *ERRORS, *EFFORTS):
            if m in d:
                g.setdefault(m, []).append(d[m][i])
    return {k: {m: np.asarray(v) for m, v in g.items()} for k, g in out.items()}


def summarize(cfg, table) -> dict:
    g = group(table)
    entries = cfg.entries
    per, pairs, ranks = {}, {}, {}
    for ci, cond in enumerate(cfg.conditions):
        c = cond.name
        per[c] = {f"{law}/{gs}": entry_stats(g[(c, law, gs)], cfg.tolerance) for law, gs in entries}
        sc = {f"{law}/{gs}": scores(g[(c, law, gs)]) for law, gs in entries}
        for x, y in itertools.combinations(sc, 2):
            assert np.array_equal(g[(c, *x.split("/"))]["sample_id"], g[(c, *y.split("/"))]["sample_id"])
            pairs[(c, x, y)] = paired(sc[x], sc[y], seed=cfg.seed + ci)
        # Rank by the median error over every sample, a diverged one counted as infinite,
        # so a law that diverges on half the draws ranks below one that never does.
        med = {e: float(np.median(v)) for e, v in sc.items()}
        key = {e: (med[e], -per[c][e]["success"]["p"]) for e in med}
        # Competition ranking: equal results share a rank (a law whose tuned gains are its
        # thesis gains ranks with them).
        ranks[c] = {e: 1 + sum(key[o] < key[e] for o in med) for e in med}
        for e in med:
            per[c][e]["median_all"] = med[e]
    headline = {}
    for law, gs in entries:
        e = f"{law}/{gs}"
        worst = max(cfg.conditions, key=lambda cond: per[cond.name][e]["median_all"])
        headline[e] = {"ranks": {c: ranks[c][e] for c in ranks}, "mean_rank": float(np.mean([ranks[c][e]
                                                                                             for c in ranks])),
                       "worst_condition": worst.name, "worst_median": per[worst.name][e]["median_all"]}
    return {"entries": [f"{a}/{b}" for a, b in entries], "conditions": [c.name for c in cfg.conditions],
            "tolerance": cfg.tolerance, "n_samples": cfg.n_samples, "per_condition": per,
            "pairs": [{"condition": c, "a": a, "b": b, **v} for (c, a, b), v in pairs.items()],
            "best_pairs": best_pairs(cfg, per, pairs), "headline": headline}


def best_pairs(cfg, per: dict, pairs: dict) -> list:
    """Law against law on each condition, each with its best gain set there (the lowest median
    error, a diverged draw infinite, chosen on these same draws): ``P(A beats B)`` from the
    pair already computed, turned round when it was computed the other way."""
    out = []
    for cond in cfg.conditions:
        c = cond.name
        best = {law: min((f"{law}/{g}" for g in cfg.gains[law]), key=lambda e: per[c][e]["median_all"])
                for law in cfg.controllers}
        for la, lb in itertools.combinations(cfg.controllers, 2):
            a, b = best[la], best[lb]
            if (c, a, b) in pairs:
                v = pairs[(c, a, b)]
                p, lo, hi = v["p_a_beats_b"], v["low"], v["high"]
            else:
                v = pairs[(c, b, a)]
                p, lo, hi = 1.0 - v["p_a_beats_b"], 1.0 - v["high"], 1.0 - v["low"]
            out.append({"condition": c, "a": a, "b": b, "p_a_beats_b": p, "low": lo, "high": hi,
                        "wilcoxon_p": v["wilcoxon_p"], "n": v["n"]})
    return out
