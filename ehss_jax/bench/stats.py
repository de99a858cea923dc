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
import math

import numpy as np
from scipy import stats

from ..checks import SATURATED_SHARE, saturated
from ..runspec import paired, wilson

ERRORS = ("max_abs_error_ss", "rms_error")
EFFORTS = ("control_effort", "chattering", "chattering_valve", "chattering_ss", "chattering_valve_ss",
           "saturation_fraction")
PAIR_METRIC = "max_abs_error_ss"


def iqm(x) -> float:
    """Interquartile mean: the mean of the middle half (scipy's ``trim_mean(x, 0.25)``)."""
    return float(stats.trim_mean(np.asarray(x, float), 0.25))


def entry_stats(cols: dict, tol: float, share: float = SATURATED_SHARE) -> dict:
    """Statistics of one entry on one condition; ``cols`` maps metric -> per-sample array.
    ``saturated``: the median saturation over the non-diverged draws exceeds ``share``."""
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
    out["saturated"] = "saturation_fraction" in cols and saturated(cols["saturation_fraction"], div, share)
    e = np.asarray(cols["max_abs_error_ss"], float)
    out["worst"] = float(np.max(e)) if ok.all() and e.size else None  # None: a draw diverged
    return out


def scores(cols: dict) -> np.ndarray:
    """The pair metric per sample, ``inf`` where the rollout diverged."""
    return np.where(np.asarray(cols["diverged"], bool), np.inf, np.asarray(cols[PAIR_METRIC], float))


def group(table, extra=()) -> dict:
    """``{(condition, controller, gains): {metric: per-sample array (by sample_id)}}``."""
    d = table.to_pydict()
    keys = list(zip(d["condition"], d["controller"], d["gains"]))
    out = {}
    order = np.lexsort((np.asarray(d["sample_id"]),))
    for i in order:
        k = keys[i]
        g = out.setdefault(k, {})
        for m in dict.fromkeys(("sample_id", "diverged", *ERRORS, *EFFORTS, *extra)):
            if m in d:
                g.setdefault(m, []).append(d[m][i])
    return {k: {m: np.asarray(v) for m, v in g.items()} for k, g in out.items()}


def summarize(cfg, table) -> dict:
    fm = cfg.front_meta
    g = group(table, (() if fm is None else (fm["metric"],)) + tuple(t.metric for t in cfg.rank_terms))
    entries = cfg.table_entries
    per, pairs, ranks = {}, {}, {}
    for ci, cond in enumerate(cfg.conditions):
        c = cond.name
        per[c] = {f"{law}/{gs}": entry_stats(g[(c, law, gs)], cfg.tolerance, cfg.saturated_share)
                  for law, gs in entries}
        sc = {f"{law}/{gs}": scores(g[(c, law, gs)]) for law, gs in entries}
        for x, y in itertools.combinations(sc, 2):
            assert np.array_equal(g[(c, *x.split("/"))]["sample_id"], g[(c, *y.split("/"))]["sample_id"])
            pairs[(c, x, y)] = paired(sc[x], sc[y], seed=cfg.seed + ci)
        # Rank by the median error over every sample, a diverged one counted as infinite,
        # so a law that diverges on half the draws ranks below one that never does.
        med = {e: float(np.median(v)) for e, v in sc.items()}
        key = {e: (med[e], -per[c][e]["success"]["p"]) for e in med}
        if cfg.rank_by == "objective":
            # The tuners' criterion: fewer diverged draws first, then the objective over the rest.
            for law, gs in entries:
                e = f"{law}/{gs}"
                per[c][e]["objective"] = objective(cfg.rank_terms, g[(c, law, gs)])
                key[e] = (per[c][e]["diverged"], per[c][e]["objective"])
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
    labels = [t.label + (f" x {t.weight:g}" if t.weight != 1 else "") for t in cfg.rank_terms]
    return {"rank_by": cfg.rank_by, "rank_objective": labels,
            "entries": [f"{a}/{b}" for a, b in entries], "conditions": [c.name for c in cfg.conditions],
            "tolerance": cfg.tolerance, "saturated_share": cfg.saturated_share, "n_samples": cfg.n_samples,
            "per_condition": per,
            "pairs": [{"condition": c, "a": a, "b": b, **v} for (c, a, b), v in pairs.items()],
            "best_pairs": best_pairs(cfg, per, pairs), "headline": headline,
            **({} if fm is None else fronts(cfg, g))}


def objective(terms, cols: dict) -> float:
    """``sum_i weight_i * reduce_i(metric_i)`` over the non-diverged draws (:func:`reduce`)."""
    ok = ~np.asarray(cols["diverged"], bool)
    return float(sum(t.weight * reduce(np.asarray(cols[t.metric], float)[ok], t.reduce, t.level) for t in terms))


def reduce(x, how: str, level: float) -> float:
    """A front's reduction of one metric over draws (the definitions of
    ``ehss_jax.tune.objective``: ``quantile`` interpolates as ``numpy.quantile``; ``cvar`` is the
    mean of the worst ``level`` fraction, a partial weight on the draw at the boundary)."""
    x = np.asarray(x, float)
    if x.size == 0:
        return math.inf
    if how == "mean":
        return float(np.mean(x))
    if how == "max":
        return float(np.max(x))
    if how == "quantile":
        return float(np.quantile(x, level))
    k = level * x.size
    srt = np.sort(x)[::-1]
    w = np.clip(k - np.arange(x.size), 0.0, 1.0)
    return float(np.sum(w * srt) / k)


def p95_all(sc) -> float:
    """The 95th percentile of the pair metric over every draw, a diverged one infinite (so more
    than 5 % diverged gives inf), interpolated as ``numpy.quantile``."""
    v = np.sort(np.asarray(sc, float))
    pos = 0.95 * (v.size - 1)
    lo, hi = int(math.floor(pos)), int(math.ceil(pos))
    if not np.isfinite(v[hi]):
        return math.inf
    return float(v[lo] + (pos - lo) * (v[hi] - v[lo]))


def fronts(cfg, g) -> dict:
    """Every law's gain sets against the fronts' constrained metric on each condition's draws,
    and the best law per budget: for each limit (every front's, and none) and condition, the
    law with the lowest p95 error (:func:`p95_all`; ties: the lower median) among the gain sets
    of every law that meet the limit on those draws (the constrained metric reduced over the
    non-diverged ones, as its front reduced it), with ``P(beats the runner-up law)`` on the paired
    draws and its 95 % bootstrap interval."""
    fm = cfg.front_meta
    limits = sorted({lim for fr in cfg.fronts.values() for f in fr.values() for lim in f["points"].values()}
                    | set(cfg.limits))
    limits = [x for x in limits if math.isfinite(x)] + [math.inf]
    fsets = cfg.front_sets
    points, best = {}, []
    for ci, cond in enumerate(cfg.conditions):
        c = cond.name
        pts = {}
        for law, gs in cfg.entries:
            cols = g[(c, law, gs)]
            ok = ~np.asarray(cols["diverged"], bool)
            sc = scores(cols)
            front_limit = next((f["points"][gs] for f in cfg.fronts.get(law, {}).values() if gs in f["points"]), None)
            pts[f"{law}/{gs}"] = {"law": law, "gains": gs, "front": (law, gs) in fsets, "limit": front_limit,
                                  "value": reduce(np.asarray(cols[fm["metric"]], float)[ok], fm["reduce"], fm["level"]),
                                  "p95_error": p95_all(sc), "median_error": float(np.median(sc)),
                                  "diverged": int((~ok).sum()),
                                  "success": float(np.mean(np.isfinite(sc) & (sc <= cfg.tolerance))),
                                  "saturated": saturated(cols["saturation_fraction"], ~ok, cfg.saturated_share)
                                  if "saturation_fraction" in cols else False}
        points[c] = pts
        for lim in limits:
            per_law = {}
            for e, p in pts.items():
                if p["value"] <= lim:
                    key = (p["p95_error"], p["median_error"])
                    if p["law"] not in per_law or key < per_law[p["law"]][0]:
                        per_law[p["law"]] = (key, e)
            ranked = sorted(per_law.values())
            row = {"condition": c, "limit": lim, "n_laws_meeting": len(ranked), "best": None, "runner_up": None}
            if ranked:
                e = ranked[0][1]
                row["best"] = {"entry": e, **pts[e]}
            if len(ranked) > 1:
                a, b = ranked[0][1], ranked[1][1]
                la, lb = a.split("/"), b.split("/")
                pw = paired(scores(g[(c, *la)]), scores(g[(c, *lb)]), seed=cfg.seed + ci)
                row["runner_up"] = {"entry": b, **pts[b]}
                row["p_beats_runner_up"] = {"p": pw["p_a_beats_b"], "low": pw["low"], "high": pw["high"], "n": pw["n"]}
            best.append(row)
    return {"front_metric": fm, "front_limits": limits, "front_points": points, "best_per_budget": best}


def best_pairs(cfg, per: dict, pairs: dict) -> list:
    """Law against law on each condition, each with its best gain set there (the lowest median
    error, a diverged draw infinite, chosen on these same draws): ``P(A beats B)`` from the
    pair already computed, turned round when it was computed the other way."""
    out = []
    for cond in cfg.conditions:
        c = cond.name
        best = {law: min((f"{a}/{g}" for a, g in cfg.table_entries if a == law), key=lambda e: per[c][e]["median_all"])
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
