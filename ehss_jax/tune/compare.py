"""``ehss tune CONFIG --compare``: every method on the same draws, objective and budget.

Every method (:data:`~ehss_jax.tune.methods.METHODS`) runs within the same budget in
forward-pass equivalents (fpe: the config's ``budget``, else what ``steps`` plain gradient
steps cost), on the same training draws, three seeds for the stochastic ones. Each run's
best-so-far gains are then judged on the held-out draws along its curve, so that the
table says what each method reached and how much it spent to reach CMA-ES's final
held-out objective. A finished run is written to ``compare-runs/`` at once, atomically;
``--resume`` skips it.

Outputs: ``compare.json``, ``compare.md``, ``plots/compare.png`` and one
``gains-<method>.toml`` per method (its first seed's gains, for ``--set-file``).
"""

from __future__ import annotations

import json
import math
import os
import time

import numpy as np

from .. import records as V
from .._io import atomic_write_text, dumps
from ..runspec import test_hook
from .config import TuneConfig, objective_unit
from .methods import default_budget, fpe
from .portfolio import METHODS, STOCHASTIC
from .report import gains_text

SEEDS = 3
GRADIENT_INFORMED = ("gradient", "guided_es", "alpha")
CURVE_POINTS = 16  # held-out evaluations along a run's best-so-far curve
RUNS = "compare-runs"


def _curve_points(curve: list) -> list:
    """The curve's entries where the best gains changed, at most :data:`CURVE_POINTS` of them
    (evenly spaced, the last always in)."""
    pts, last = [], None
    for c in curve:
        if c["best_u"] != last:
            pts.append(c)
            last = c["best_u"]
    if len(pts) > CURVE_POINTS:
        idx = np.unique(np.linspace(0, len(pts) - 1, CURVE_POINTS).round().astype(int))
        pts = [pts[i] for i in idx]
    return pts


def run_one(tuner, name: str, seed: int, budget: float, progress: bool) -> tuple[dict, dict | None]:
    """One method's run within ``budget``: its record (:func:`run_schema`: what it spent,
    reached and its curve judged held out) and, for the race (``auto``), how it split the
    budget (``None`` for a single method)."""
    from .run import run_method

    t0 = time.perf_counter()
    method = METHODS[name]()
    st = run_method(tuner, method, None, progress, budget=budget, seed=seed)
    wall = time.perf_counter() - t0
    u, J = method.best(st)
    pts = _curve_points(list(st.curve))
    test = tuner.held_out_many([np.asarray(c["best_u"]) for c in pts]) if pts else np.zeros(0)
    final = float(tuner.held_out([np.asarray(u)])[0][0])
    record = {"method": name, "seed": seed, "fpe": fpe(tuner, st), "rollouts": int(st.rollouts),
              "grad_rollouts": int(st.grad_rollouts), "wall_s": wall, "train_final": J,
              "test_final": final, "u": np.asarray(u).tolist(),
              "params": dict(zip(tuner.cfg.keys, tuner.values(u).tolist())),
              "curve": [{"fpe": c["fpe"], "test": float(t)} for c, t in zip(pts, test)],
              "skipped": int(sum(r["skipped"] for r in getattr(st, "history", ()))),
              "steps": int(getattr(st, "step", getattr(st, "generation", 0)))}  # taken, not planned
    return record, (method.report(tuner, st) if hasattr(method, "report") else None)


def run_schema(cfg: TuneConfig, name: str, seed: int):
    """What ``compare-runs/<name>-<i>.json`` (:func:`run_one`'s record) holds; an infinite
    objective is written as null."""
    objective = V.num(inf=True, null=True)
    return V.record({"method": V.text({name}), "seed": V.count(seed, seed), "fpe": V.num(0), "rollouts": V.count(),
                     "grad_rollouts": V.count(), "wall_s": V.num(0), "train_final": objective,
                     "test_final": objective, "u": V.list_of(V.num(0, 1), len(cfg.params)),
                     "params": V.mapping(cfg.keys, V.num()),
                     "curve": V.list_of(V.record({"fpe": V.num(0), "test": objective}, exact_keys=True)),
                     "skipped": V.count(), "steps": V.count()}, exact_keys=True)


RATIO_SCHEMA = V.record({"fpe_per_grad": V.num(1, 1e3)}, exact_keys=True)


def _corrupt(out: str, file: str) -> str:
    return (f"--resume {out}: {RUNS}/{file} is corrupt; allowed: a folder an earlier 'ehss tune --compare' wrote "
            "(or start afresh with a new --out)")


def read_run(out: str, cfg: TuneConfig, name: str, seed: int) -> dict | None:
    """A finished run of ``name`` with ``seed`` in ``out`` (``None``: not run yet), checked
    whole; its nulls read back as the infinities they were."""
    file = f"{name}-{seed - cfg.seed}.json"
    path = os.path.join(out, RUNS, file)
    if not os.path.exists(path):
        return None
    run = V.read_record(path, run_schema(cfg, name, seed), _corrupt(out, file))
    inf = V.inf_if_null
    return {**run, "train_final": inf(run["train_final"]), "test_final": inf(run["test_final"]),
            "curve": [{"fpe": c["fpe"], "test": inf(c["test"])} for c in run["curve"]]}


def read_ratio(out: str) -> float | None:
    path = os.path.join(out, RUNS, "fpe_per_grad.json")
    if not os.path.exists(path):
        return None
    return float(V.read_record(path, RATIO_SCHEMA, _corrupt(out, "fpe_per_grad.json"))["fpe_per_grad"])


def planned(methods=tuple(METHODS), seeds: int = SEEDS) -> list:
    """``(method, seed index)`` of every run of a comparison."""
    return [(name, s) for name in methods for s in range(seeds if name in STOCHASTIC else 1)]


def check_resume(out: str, cfg: TuneConfig) -> None:
    """Refuse, before anything runs, a comparison folder whose files any run would read corrupt."""
    read_ratio(out)
    for name, s in planned():
        read_run(out, cfg, name, cfg.seed + s)


def _fpe_to(run: dict, target: float) -> float:
    """The fpe at which a run's held-out best-so-far first reached ``target`` (inf: never)."""
    for c in run["curve"]:
        if c["test"] <= target:
            return c["fpe"]
    return math.inf


def summarise(runs: dict, budget: float) -> dict:
    """``compare.json``'s content from every run (``{method: [run, ...]}``)."""
    cm = runs.get("cmaes")
    target = float(np.median([r["test_final"] for r in cm])) if cm else None
    if target is not None and not math.isfinite(target):
        target = None  # every CMA-ES seed diverged: nothing to reach
    out = {}
    for name, rs in runs.items():
        t = np.array([r["test_final"] for r in rs], float)
        f = np.array([_fpe_to(r, target) for r in rs]) if target is not None else None
        med = None if f is None else float(np.median(f))
        out[name] = {"test_final_median": float(np.median(t)), "test_final_min": float(t.min()),
                     "test_final_max": float(t.max()), "fpe": float(np.median([r["fpe"] for r in rs])),
                     "fpe_to_cmaes": med if med is not None and math.isfinite(med) else None,
                     "wall_s": float(np.median([r["wall_s"] for r in rs])), "seeds": len(rs),
                     "skipped_steps": int(max(r["skipped"] for r in rs)), "steps": int(rs[0]["steps"]),
                     # per seed: its own skipped steps over its own steps taken
                     "skipped_fraction": float(max(r["skipped"] / max(r["steps"], 1) for r in rs))}
    return {"budget_fpe": budget, "cmaes_target": target, "methods": out}


def to_markdown(cfg: TuneConfig, summary: dict, fpe_per_grad: float) -> str:
    ms = summary["methods"]
    L = [f"# Tuning methods compared on `{cfg.name}`: {cfg.controller} on {cfg.scenario}", "",
         f"Every method within {summary['budget_fpe']:.0f} forward-pass equivalents (fpe: one deployed rollout is 1, "
         f"one gradient rollout {fpe_per_grad:g}, measured in this run), on the same {cfg.n_train} training draws; "
         f"judged on {cfg.n_test} held-out draws with the law as deployed. Stochastic methods: {SEEDS} seeds "
         f"(median, and range in brackets). The initial gains: {summary['test_initial']:.4g}.", "",
         cfg.loop_line(), "",
         f"| method | seeds | held-out objective [{objective_unit(cfg.objective)}] | fpe spent | fpe to reach "
         "CMA-ES's final | wall [s] |",
         "|---|---|---|---|---|---|"]
    for name, m in ms.items():
        rng = f" [{m['test_final_min']:.4g}, {m['test_final_max']:.4g}]" if m["seeds"] > 1 else ""
        to = ("-" if summary["cmaes_target"] is None else "never" if m["fpe_to_cmaes"] is None
              else f"{m['fpe_to_cmaes']:.0f}")
        L.append(f"| {name} | {m['seeds']} | {m['test_final_median']:.4g}{rng} | {m['fpe']:.0f} | {to} | "
                 f"{m['wall_s']:.1f} |")
    L.append("")
    vs = summary.get("versus")
    if vs:
        best, b, c = vs["a"], ms[vs["a"]], ms["cmaes"]
        share = f"P({best} beats CMA-ES) = {vs['p_a_beats_b']:.2f} [{vs['low']:.2f}, {vs['high']:.2f}]"
        overlap = not (b["test_final_max"] < c["test_final_min"] or c["test_final_max"] < b["test_final_min"])
        how = ("no difference from" if vs["low"] <= 0.5 <= vs["high"] else
               "better than" if vs["low"] > 0.5 else "worse than")
        L.append(f"The best gradient-informed method, {best}, ends {how} CMA-ES on the held-out draws at equal fpe: "
                 f"{share} per held-out draw (each method's median seed, on the per-draw weighted objective, a "
                 f"95 % bootstrap interval; \"no difference\" where it holds 0.5); held-out objective "
                 f"{b['test_final_median']:.4g} against {c['test_final_median']:.4g}, the seeds' ranges "
                 + ("overlapping" if overlap else "apart")
                 + ("; CMA-ES's median final value is not finite (its held-out rollouts diverged), so there is "
                    "nothing to reach." if summary["cmaes_target"] is None else
                    f"; it reached CMA-ES's final value after {b['fpe_to_cmaes'] / summary['budget_fpe']:.2f} of the "
                    "budget." if b["fpe_to_cmaes"] is not None else "; it never reached CMA-ES's final value."))
        L.append("")
    for w in summary.get("worse_than_initial", []):
        L.append(f"- **{w['method']} seed {w['seed']} ended worse than the initial gains** on the held-out draws "
                 f"({w['test_final']:.4g} against {summary['test_initial']:.4g}).")
    return "\n".join(L) + "\n"


def versus(tuner, runs: dict, summary: dict) -> dict | None:
    """The best gradient-informed method (lowest median held-out objective) against CMA-ES on
    the held-out draws: ``P(it beats CMA-ES)`` per draw with its bootstrap interval, each with
    its median seed's gains (reported, not counted in any budget)."""
    from ..runspec import paired, scores
    from . import objective as O

    ms = summary["methods"]
    gi = [k for k in ms if k in GRADIENT_INFORMED]
    if not gi or "cmaes" not in runs:
        return None
    best = min(gi, key=lambda k: ms[k]["test_final_median"])

    def median_run(name):
        rs = sorted(runs[name], key=lambda r: r["test_final"])
        return rs[(len(rs) - 1) // 2]

    a, b = median_run(best), median_run("cmaes")
    _, m = tuner.held_out([np.asarray(a["u"], float), np.asarray(b["u"], float)])
    sc = np.asarray(O.per_sample_score(tuner.cfg.objective, m))
    pw = paired(scores(sc[0]), scores(sc[1]), seed=tuner.cfg.seed)
    return {"a": best, "b": "cmaes", "a_seed": a["seed"], "b_seed": b["seed"], **pw}


def plot(cfg: TuneConfig, out: str, runs: dict, budget: float, fmt: str = "png") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..plotting import save_figure
    from .report import log_panel

    x = np.linspace(0, budget, 80)
    fig, ax = plt.subplots(figsize=(7.5, 4.6), constrained_layout=True)
    series = []
    for i, (name, rs) in enumerate(runs.items()):
        ys = []
        for r in rs:
            f = np.array([c["fpe"] for c in r["curve"]])
            t = np.array([c["test"] for c in r["curve"]])
            k = np.searchsorted(f, x, side="right") - 1
            ys.append(np.where(k >= 0, t[np.maximum(k, 0)], np.nan))
        Y = np.array(ys)
        ok = ~np.all(np.isnan(Y), axis=0)
        if not ok.any():
            continue
        med = np.nanmedian(Y[:, ok], axis=0)
        ax.plot(x[ok], med, color=f"C{i}", label=f"{name} ({len(rs)} seed{'s' if len(rs) > 1 else ''})")
        series.append(list(zip(x[ok], med)))
        if len(rs) > 1:
            lo, hi = np.nanmin(Y[:, ok], axis=0), np.nanmax(Y[:, ok], axis=0)
            ax.fill_between(x[ok], lo, hi, color=f"C{i}", alpha=0.2)
            series += [list(zip(x[ok], lo)), list(zip(x[ok], hi))]  # the axis holds the bands too
    log_panel(ax, series, "no finite held-out objective")
    ax.set_xlabel("forward-pass equivalents spent (training)")
    ax.set_ylabel(f"held-out objective of the best-so-far gains [{objective_unit(cfg.objective)}]")
    ax.set_title(f"{cfg.controller} on {cfg.scenario}: methods at equal cost")
    ax.legend(fontsize=8)
    save_figure(fig, os.path.join(out, "plots", f"compare.{fmt}"))
    plt.close(fig)


def compare(cfg: TuneConfig, out: str, resume: bool = False, n_devices: int | None = None, progress: bool = True,
            fmt: str = "png", prepared: bool = False, methods=tuple(METHODS), seeds: int = SEEDS) -> dict:
    """Run every method on ``cfg`` into ``out``; returns ``compare.json``'s content."""
    from .run import Tuner, prepare_dir

    tuner = Tuner(cfg, n_devices)
    if tuner.writer and not prepared:
        prepare_dir(cfg, out, resume, tuner.devices, compare=True)
    os.makedirs(os.path.join(out, RUNS), exist_ok=True)
    ratio_file = os.path.join(out, RUNS, "fpe_per_grad.json")
    ratio = read_ratio(out) if resume else None
    if ratio is not None:
        tuner.fpe_per_grad = ratio
    tuner.measure_cost()
    atomic_write_text(ratio_file, json.dumps({"fpe_per_grad": tuner.fpe_per_grad}))
    budget = cfg.budget if cfg.budget is not None else default_budget(tuner)
    runs = {}
    for name, s in planned(methods, seeds):
        run = read_run(out, cfg, name, cfg.seed + s) if resume else None
        if run is None:
            run = run_one(tuner, name, cfg.seed + s, budget, progress)[0]
            atomic_write_text(os.path.join(out, RUNS, f"{name}-{s}.json"), dumps(run, indent=1))
            test_hook("compare_run", out)
        runs.setdefault(name, []).append(run)
    summary = summarise(runs, budget)
    J0 = float(tuner.held_out([tuner.u0])[0][0])
    summary.update(fpe_per_grad_rollout=tuner.fpe_per_grad, test_initial=J0,
                   worse_than_initial=[{"method": n, "seed": r["seed"], "test_final": r["test_final"]}
                                       for n, rs in runs.items() for r in rs
                                       if not r["test_final"] <= J0],
                   versus=versus(tuner, runs, summary))
    if tuner.writer:
        for name, rs in runs.items():
            what = f"{name} (seed {rs[0]['seed']}), held-out objective {J0:.6g} -> {rs[0]['test_final']:.6g}"
            atomic_write_text(os.path.join(out, f"gains-{name}.toml"), gains_text(cfg, name, rs[0]["params"], what))
        plot(cfg, out, runs, budget, fmt)
        atomic_write_text(os.path.join(out, "compare.md"), to_markdown(cfg, summary, tuner.fpe_per_grad))
        atomic_write_text(os.path.join(out, "compare.json"), dumps(summary, indent=1))
    return summary
