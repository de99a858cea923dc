"""Statistics of a results table: per controller and grid point, paired comparisons.

Diverged rollouts are counted, left out of every statistic (so none is NaN),
and count as failures in the success probability and as losses in the
paired comparison.
"""

from __future__ import annotations

import itertools

import numpy as np

from ..metrics import ALL_METRIC_NAMES, OBSERVER_METRIC_NAMES

_NOT_STATS = ("diverged", "diverged_time", "diverged_cause", "theta_final")


def stat_metrics(columns) -> list[str]:
    """The metric columns of a results table that get statistics, in a fixed order."""
    names = [m for m in ALL_METRIC_NAMES if m in columns and m not in _NOT_STATS]
    return names + sorted(c for c in columns if c.startswith("theta_final_"))


def _stats(values: np.ndarray, quantiles) -> dict:
    values = values[~np.isnan(values)]  # null: this structure has no such metric
    if values.size == 0:
        return {"mean": None, "std": None, "max": None, **{f"q{q:g}": None for q in quantiles}}
    out = {"mean": float(np.mean(values)), "std": float(np.std(values)), "max": float(np.max(values))}
    for q in quantiles:
        out[f"q{q:g}"] = float(np.quantile(values, q))
    return out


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
                     "success_probability": float(np.mean((cols["max_abs_error_ss"][sel] <= cfg.tolerance) & ~div))
                     if sel.any() else None,
                     "metrics": {m: _stats(_floats(cols[m][ok]), cfg.quantiles) for m in stat_names}}
            groups.append(entry)
        # Paired: same sample_id, same grid point, two controllers.
    comparisons = []
    for a, b in itertools.permutations(cfg.controllers, 2):
        for g in range(n_grid):
            sa = (gp == g) & (cols["controller"] == a)
            sb = (gp == g) & (cols["controller"] == b)
            if not sa.any():
                continue
            ia, ib = np.argsort(cols["sample_id"][sa]), np.argsort(cols["sample_id"][sb])
            ma, mb = _floats(cols[cfg.metric][sa][ia]), _floats(cols[cfg.metric][sb][ib])
            da, db = cols["diverged"][sa][ia].astype(bool), cols["diverged"][sb][ib].astype(bool)
            beats = ~da & (db | (ma < mb))
            comparisons.append({"a": a, "b": b, "grid_point": int(g), "metric": cfg.metric,
                                "fraction_a_beats_b": float(np.mean(beats)), "pairs": int(len(ma))})
    return {"name": cfg.name, "scenario": cfg.scenario, "controllers": list(cfg.controllers),
            "n_samples": cfg.n_samples, "seed": cfg.seed, "tolerance": cfg.tolerance,
            "quantiles": list(cfg.quantiles), "metric": cfg.metric, "grid": cfg.grid,
            "sample": cfg.sample, "groups": groups, "paired": comparisons}


def to_markdown(summary: dict) -> str:
    m = summary["metric"]
    qs = summary["quantiles"]
    lines = [f"# Sweep {summary['name']}", "",
             f"Scenario `{summary['scenario']}`, controllers {', '.join(summary['controllers'])}, "
             f"{summary['n_samples']} samples per grid point, seed {summary['seed']}. "
             f"Success: `max_abs_error_ss` <= {summary['tolerance']:g} m and not diverged.", "",
             f"## `{m}` and success probability", "",
             "| controller | grid point | rollouts | diverged | P(success) | mean | std | "
             + " | ".join(f"q{q:g}" for q in qs) + " | max |",
             "|---|---|---|---|---|---|---|" + "---|" * len(qs) + "---|"]
    fmt = lambda v: "-" if v is None else f"{v:.4g}"  # noqa: E731
    for g in summary["groups"]:
        s = g["metrics"][m]
        point = ", ".join(f"{k}={v}" for k, v in g["point"].items()) or "-"
        lines.append(f"| {g['controller']} | {point} | {g['rollouts']} | {g['diverged']} | "
                     f"{fmt(g['success_probability'])} | {fmt(s['mean'])} | {fmt(s['std'])} | "
                     + " | ".join(fmt(s[f"q{q:g}"]) for q in qs) + f" | {fmt(s['max'])} |")
    grid = summary["grid"]
    if len(grid) == 2:
        kx, ky = list(grid)
        for ctrl in summary["controllers"]:
            cell = {(g["point"][kx], g["point"][ky]): g["metrics"][m]["mean"]
                    for g in summary["groups"] if g["controller"] == ctrl}
            lines += ["", f"## Mean `{m}`, {ctrl}: `{kx}` (rows) x `{ky}` (columns)", "",
                      f"| {kx} \\ {ky} | " + " | ".join(f"{v:g}" if not isinstance(v, str) else v
                                                          for v in grid[ky]) + " |",
                      "|---|" + "---|" * len(grid[ky])]
            for xv in grid[kx]:
                lines.append(f"| {xv:g} | " if not isinstance(xv, str) else f"| {xv} | ")
                lines[-1] += " | ".join(fmt(cell.get((xv, yv))) for yv in grid[ky]) + " |"
    if summary["paired"]:
        lines += ["", f"## Paired comparison on `{m}` (same samples)", "",
                  "| A | B | grid point | fraction A beats B | pairs |", "|---|---|---|---|---|"]
        points = {g["grid_point"]: g["point"] for g in summary["groups"]}
        for c in summary["paired"]:
            point = ", ".join(f"{k}={v}" for k, v in points.get(c["grid_point"], {}).items()) or "-"
            lines.append(f"| {c['a']} | {c['b']} | {point} | {c['fraction_a_beats_b']:.3f} | {c['pairs']} |")
    est = [n for n in OBSERVER_METRIC_NAMES if any(g["metrics"].get(n, {}).get("mean") is not None
                                                   for g in summary["groups"])]
    if est:
        lines += ["", "## Estimation error (mean over non-diverged rollouts)", "",
                  "| controller | grid point | " + " | ".join(f"`{n}`" for n in est) + " | `rms_error` |",
                  "|---|---|" + "---|" * (len(est) + 1)]
        for g in summary["groups"]:
            point = ", ".join(f"{k}={v}" for k, v in g["point"].items()) or "-"
            cells = [fmt(g["metrics"].get(n, {}).get("mean")) for n in est + ["rms_error"]]
            lines.append(f"| {g['controller']} | {point} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
