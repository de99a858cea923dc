"""Statistics of a results table: per controller and grid point, paired comparisons.

Diverged rollouts are counted and left out of the distribution statistics (so none
is NaN), but not out of the worst case: a group's ``worst`` of a metric is
``"diverged"`` when any of its rollouts diverged. They count as failures in the
success probability and as the worst value in the paired comparison
(:func:`ehss_jax.runspec.wins`: a tie of two divergences counts one half).
"""

from __future__ import annotations

import itertools

import numpy as np

from ..checks import SATURATED_SHARE, saturated
from ..hardware import loop_line
from ..metrics import ALL_METRIC_NAMES, OBSERVER_METRIC_NAMES, display, label
from ..runspec import paired, scores, wilson, wins

_NOT_STATS = ("diverged", "diverged_time", "diverged_cause", "theta_final")


def stat_metrics(columns) -> list[str]:
    """The metric columns of a results table that get statistics, in a fixed order."""
    names = [m for m in ALL_METRIC_NAMES if m in columns and m not in _NOT_STATS]
    return names + sorted(c for c in columns if c.startswith("theta_final_"))


def _stats(values: np.ndarray, quantiles) -> dict:
    values = values[~np.isnan(values)]  # null: this structure has no such metric
    if values.size == 0:
        return {"mean": None, "median": None, "std": None, "max": None, **{f"q{q:g}": None for q in quantiles}}
    out = {"mean": float(np.mean(values)), "median": float(np.median(values)), "std": float(np.std(values)),
           "max": float(np.max(values))}
    for q in quantiles:
        out[f"q{q:g}"] = float(np.quantile(values, q))
    return out


def aggregate(v, diverged, how: str) -> float:
    """One number for a cell: ``mean`` and ``median`` over the non-diverged rollouts;
    ``max`` and ``cvar`` (the mean of the worst 10 %) count a diverged rollout as
    infinitely bad, so a cell with one is ``inf``."""
    v = np.asarray(v, float)
    d = np.asarray(diverged, bool)
    if how in ("mean", "median"):
        ok = v[~d & np.isfinite(v)]
        return float(np.mean(ok) if how == "mean" else np.median(ok)) if ok.size else np.nan
    w = np.where(d | ~np.isfinite(v), np.inf, v)
    if how == "max":
        return float(np.max(w)) if w.size else np.nan
    k = max(1, int(np.ceil(0.1 * w.size)))
    return float(np.mean(np.sort(w)[-k:])) if w.size else np.nan


def _floats(a) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in a.tolist()], dtype=float)


def summarize(cfg, table) -> dict:
    """``summary.json`` content from a merged results table (pyarrow or dict of arrays)."""
    cols = {name: np.asarray(table.column(name).to_pylist() if hasattr(table, "column") else table[name])
            for name in (table.column_names if hasattr(table, "column_names") else table)}
    n_grid = 1
    for v in cfg.grid.values():
        n_grid *= len(v)
    stat_names = stat_metrics(cols)
    gp = cols["sample_id"] // cfg.n_samples
    groups = []
    for g in range(n_grid):
        in_g = gp == g
        if not in_g.any():
            continue
        first = np.flatnonzero(in_g)[0]
        point = {k: (cols[k][first].item() if hasattr(cols[k][first], "item") else cols[k][first]) for k in cfg.grid}
        for ctrl in cfg.controllers:
            sel = in_g & (cols["controller"] == ctrl)
            div = cols["diverged"][sel].astype(bool)
            ok = sel.copy()
            ok[sel] = ~div
            entry = {"controller": ctrl, "grid_point": int(g), "point": point, "rollouts": int(sel.sum()),
                     "diverged": int(div.sum()),
                     "saturated": saturated(_floats(cols["saturation_fraction"][sel]), div, cfg.saturated_share),
                     "success_probability": float(np.mean((cols["max_abs_error_ss"][sel] <= cfg.tolerance) & ~div))
                     if sel.any() else None,
                     "success_interval": list(wilson(int(np.sum((_floats(cols["max_abs_error_ss"][sel]) <= cfg.tolerance)
                                                               & ~div)), int(sel.sum()))),
                     "metrics": {m: _stats(_floats(cols[m][ok]), cfg.quantiles) for m in stat_names}}
            for m in stat_names:
                entry["metrics"][m]["worst"] = "diverged" if div.any() else entry["metrics"][m]["max"]
                if m in cfg.table_metrics:
                    cv = aggregate(_floats(cols[m][sel]), div, "cvar")
                    entry["metrics"][m]["cvar10"] = "diverged" if cv == np.inf else cv
            groups.append(entry)
        # Paired: same sample_id, same grid point, two controllers.
    comparisons, pooled = [], {}
    for a, b in itertools.permutations(cfg.controllers, 2):
        for g in range(n_grid):
            sa = (gp == g) & (cols["controller"] == a)
            sb = (gp == g) & (cols["controller"] == b)
            if not sa.any():
                continue
            ia, ib = np.argsort(cols["sample_id"][sa]), np.argsort(cols["sample_id"][sb])
            ma, mb = _floats(cols[cfg.metric][sa][ia]), _floats(cols[cfg.metric][sb][ib])
            da, db = cols["diverged"][sa][ia].astype(bool), cols["diverged"][sb][ib].astype(bool)
            beats = wins(scores(ma, da), scores(mb, db))
            pw = paired(scores(ma, da), scores(mb, db), seed=cfg.seed + g)
            comparisons.append({"a": a, "b": b, "grid_point": int(g), "metric": cfg.metric,
                                "fraction_a_beats_b": float(np.mean(beats)), "pairs": int(len(ma)),
                                "low": pw["low"], "high": pw["high"]})
            pooled.setdefault((a, b), ([], []))
            pooled[(a, b)][0].append(scores(ma, da))
            pooled[(a, b)][1].append(scores(mb, db))
    return {"name": cfg.name, "scenario": cfg.scenario, "controllers": list(cfg.controllers),
            "n_samples": cfg.n_samples, "seed": cfg.seed, "tolerance": cfg.tolerance,
            "quantiles": list(cfg.quantiles), "metric": cfg.metric, "saturated_share": cfg.saturated_share, "metrics": list(cfg.table_metrics),
            "aggregate": cfg.aggregate,
            "grid": cfg.grid,
            "sample": cfg.sample, "groups": groups, "paired": comparisons,
            "paired_pooled": _pooled(pooled, cfg),
            "gains": law_gains_of(cfg),
            "loop": loop_line(cfg.hardware, cfg.fixed, cfg.swept_keys, cfg.scenario)}


def _pooled(pooled: dict, cfg) -> list:
    """Each pair of laws once (in the order first met): P(A beats B) over every grid point's
    draws together, with its percentile-bootstrap 95 % interval (:func:`ehss_jax.runspec.paired`)."""
    out, seen = [], set()
    for (a, b), (x, y) in pooled.items():
        if (b, a) in seen:
            continue
        seen.add((a, b))
        out.append({"a": a, "b": b, "metric": cfg.metric, **paired(np.concatenate(x), np.concatenate(y), seed=cfg.seed)})
    return out


def law_gains_of(cfg) -> dict:
    """Each law's gains in this sweep (:func:`ehss_jax.show.law_gains`): the values it ran with,
    the swept ones named, the untuned defaults marked."""
    from ..show import law_gains

    return {c: law_gains(cfg.scenario, c, cfg.fixed, tuple(cfg.swept_keys)) for c in cfg.controllers}


def grid_value(v) -> str:
    """A grid value as a reader writes it: ``0`` and ``1e+05``, not ``0.0`` and ``100000.0``."""
    return v if isinstance(v, str) else f"{v:g}"


def point_text(point: dict) -> str:
    """A grid point as ``key=value, ...`` (``all`` for the one point of no grid)."""
    return ", ".join(f"{k}={grid_value(v)}" for k, v in point.items()) or "all"


def _cell(v, scale):
    if isinstance(v, str):
        return v
    return "-" if v is None else f"{v * scale:.3g}"


class _View:
    """What every section of ``summary.md`` reads from a summary."""

    def __init__(self, summary: dict):
        self.s = summary
        self.m0 = summary["metric"]
        self.laws = summary["controllers"]
        qs = summary["quantiles"]
        self.lo, self.hi = (min(qs), max(qs)) if qs else (None, None)
        self.single = summary["n_samples"] == 1
        self.by = {(g["grid_point"], g["controller"]): g for g in summary["groups"]}
        self.points = {g["grid_point"]: g["point"] for g in summary["groups"]}
        self.head = "| grid point | " + " | ".join(self.laws) + " |"
        self.rule = "|---|" + "---|" * len(self.laws)


def to_markdown(summary: dict) -> str:
    """A compact report: the warnings and each law's gains, per metric one pivot (grid points x
    laws) of the median and the outer quantiles, the worst case with divergence counted, success,
    one paired line per pair of laws, a 2-D grid's aggregate and the estimation errors."""
    v = _View(summary)
    L = (_head(v) + [line for m in summary["metrics"] for line in _pivot(v, m)] + _worst(v) + _paired(v)
         + _grids(v) + _estimation(v))
    return "\n".join(L) + "\n"


def _head(v: _View) -> list:
    s = v.s
    tol_scale, tol_unit = display("max_abs_error_ss")
    L = [f"# Sweep {s['name']}", "",
         f"Scenario `{s['scenario']}`, laws {', '.join(v.laws)}, {s['n_samples']} paired draws per grid "
         f"point, seed {s['seed']}. Success: not diverged and `max_abs_error_ss` <= "
         f"{s['tolerance'] * tol_scale:g} {tol_unit}. Statistics over the non-diverged rollouts; the worst "
         "case counts a divergence as the worst.", ""]
    L += [s["loop"], ""] if s.get("loop") else []
    L += [f"> warning: {w}" for w in s.get("warnings", [])] + ([""] if s.get("warnings") else [])
    if s.get("gains"):
        from ..show import gains_text

        L += ["Gains each law ran with (`*`: an untuned default, no source gives it; `swept`: see the grid or "
              "the draws):", "", "| law | gains |", "|---|---|"]
        L += [f"| {c} | {gains_text(s['gains'][c])} |" for c in v.laws if c in s["gains"]] + [""]
    return L


def _pivot(v: _View, m: str) -> list:
    scale, unit = display(m)
    what = "value" if v.single else f"median [q{v.lo:g}, q{v.hi:g}]"
    L = [f"## `{m}`{label(m)[len(m):]} [{unit}]: {what}", "", v.head, v.rule]
    for gp in sorted(v.points):
        row = []
        for law in v.laws:
            g = v.by.get((gp, law))
            st = g["metrics"].get(m) if g else None
            if not st or st["mean"] is None:
                row.append("-" if not g or not g["diverged"] else "diverged")
            elif v.single:
                row.append(_cell(st["median"], scale))
            else:
                row.append(f"{_cell(st['median'], scale)} [{_cell(st[f'q{v.lo:g}'], scale)}, "
                           f"{_cell(st[f'q{v.hi:g}'], scale)}]")
        L.append(f"| {point_text(v.points[gp])} | " + " | ".join(row) + " |")
    return L + [""]


def _sat(g: dict) -> str:
    st = g["metrics"].get("saturation_fraction") or {}
    if st.get("median") is None:
        return ""
    return f"; sat. {100 * st['median']:.0f} %" + (" **saturated**" if g.get("saturated") else "")


def _worst(v: _View) -> list:
    scale, unit = display(v.m0)
    share = v.s.get("saturated_share", SATURATED_SHARE)
    L = [f"## Worst case of `{v.m0}` [{unit}], success and saturation", "",
         "Cells: the worst rollout (`diverged` if any did), then P(success) with its Wilson 95 % interval and the "
         "diverged count, then the median "
         f"share of sample periods with the valve saturated (**saturated** above {100 * share:g} %: a bang-bang "
         "result, whatever the law's equation).", "", v.head, v.rule]
    for gp in sorted(v.points):
        row = []
        for law in v.laws:
            g = v.by.get((gp, law))
            if not g:
                row.append("-")
                continue
            wv = g["metrics"][v.m0]["worst"]
            wtxt = "diverged" if wv == "diverged" else _cell(wv, scale)
            lo, hi = g.get("success_interval") or (None, None)
            ci = "" if lo is None else f" [{100 * lo:.0f}, {100 * hi:.0f}]"
            row.append(f"{wtxt}; {100 * g['success_probability']:.0f} %{ci} ({g['diverged']} div.){_sat(g)}")
        L.append(f"| {point_text(v.points[gp])} | " + " | ".join(row) + " |")
    return L


def _paired(v: _View) -> list:
    paired = v.s["paired"]
    if not paired:
        return []
    L = ["", f"## Paired: share of draws where A beats B on `{v.m0}`", "",
         "A diverged rollout loses its pair (two divergences tie, one half each). Pooled over the grid points, with "
         "its percentile-bootstrap 95 % interval (`no difference`: the interval holds one half); the range is over "
         "the points (per point, each with its interval, in `summary.json`).", "",
         "| A | B | A beats B [95 %] | verdict | range over grid points |", "|---|---|---|---|---|"]
    for c in v.s.get("paired_pooled", []):
        fr = [x["fraction_a_beats_b"] for x in paired if (x["a"], x["b"]) == (c["a"], c["b"])]
        word = ("A better" if c["low"] > 0.5 else "B better" if c["high"] < 0.5 else "no difference")
        L.append(f"| {c['a']} | {c['b']} | {c['p_a_beats_b']:.2f} [{c['low']:.2f}, {c['high']:.2f}] | {word} | "
                 f"{min(fr):.2f}-{max(fr):.2f} |")
    return L


def _grids(v: _View) -> list:
    grid = v.s["grid"]
    if len(grid) != 2:
        return []
    scale, unit = display(v.m0)
    kx, ky = list(grid)
    agg = v.s.get("aggregate", "mean")
    field = {"mean": "mean", "median": "median", "max": "worst", "cvar": "cvar10"}[agg]
    L = []
    for law in v.laws:
        cellv = {(g["point"][kx], g["point"][ky]): g["metrics"][v.m0].get(field)
                 for g in v.s["groups"] if g["controller"] == law}
        L += ["", f"## {agg.capitalize()} `{v.m0}` [{unit}], {law}: `{kx}` (rows) x `{ky}` (columns)", "",
              f"| {kx} \\ {ky} | " + " | ".join(grid_value(y) for y in grid[ky]) + " |",
              "|---|" + "---|" * len(grid[ky])]
        for xv in grid[kx]:
            L.append(f"| {grid_value(xv)} | "
                     + " | ".join(_cell(cellv.get((xv, yv)), scale) for yv in grid[ky]) + " |")
    return L


def _estimation(v: _View) -> list:
    est = [n for n in OBSERVER_METRIC_NAMES if n not in v.s["metrics"]
           and any(g["metrics"].get(n, {}).get("mean") is not None for g in v.s["groups"])]
    if not est:
        return []
    L = ["", "## Estimation error (mean over non-diverged rollouts)", "",
         "| law | grid point | " + " | ".join(f"`{n}` [{display(n)[1]}]" for n in est) + " |",
         "|---|---|" + "---|" * len(est)]
    for g in v.s["groups"]:
        L.append(f"| {g['controller']} | {point_text(g['point'])} | "
                 + " | ".join(_cell(g["metrics"].get(n, {}).get("mean"), display(n)[0]) for n in est) + " |")
    return L
