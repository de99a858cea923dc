"""Trade-off fronts: one constrained tuning problem per limit of ``[tune.front]``, and the
unconstrained one, on the same training draws, method and budget.

Every point is the config's problem with one more constraint, ``reduce(metric) <=
limit`` (an exact penalty, :mod:`ehss_jax.tune.objective`); its limit is an argument of
the compiled programs, so every point shares every compile. Each point runs the config's
method within ``[tune] budget`` forward-pass equivalents, from the tightest limit to the
loosest (the unconstrained one last), each started at the better of the initial gains and
where the next tighter one ended, and is judged on the held-out draws. A finished point is written to ``points/<name>.json`` at once (atomically), so
``--resume`` reruns only the points that had not finished.

Outputs: ``front.json``, ``front.parquet`` (a row per point, the thesis's gains first),
``front.md``, ``plots/front.png`` (held-out error against the constrained metric) and a
``gains-<limit>.toml`` per point (``gains-unconstrained.toml`` for the unconstrained one),
each carrying a ``[front]`` table that names its metric, reduction, limit and sample
period, for ``--set-file`` and for ``ehss bench`` (a gain set may be a front folder).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time

import jax
import numpy as np

from .. import records as V
from .._io import atomic_write_text, dumps, toml_value
from ..plotting import save_figure
from ..runspec import test_hook, write_table
from ..metrics import UNITS
from ..scenarios import get_spec
from .config import TEST, TRAIN, UNCONSTRAINED, TuneConfig, limit_name, objective_unit
from .methods import fpe
from .portfolio import METHODS
from .report import gains_text
from .run import Tuner, heldout_values, run_method

INITIAL = "initial"
POINTS = "points"


def point_config(cfg: TuneConfig, limit: float) -> TuneConfig:
    """The config of one point: the front's constraint at ``limit`` after the config's own."""
    return dataclasses.replace(cfg, constraints=cfg.constraints + (cfg.front.at(limit),), front=None)


def sample_period(cfg: TuneConfig) -> float:
    return float(cfg.fixed.get("sim.ts", get_spec(cfg.scenario).ts))


def _row(cfg: TuneConfig, tuner: Tuner, name: str, limit: float, u, J_test_pen: float, m, i: int) -> dict:
    """A point's held-out numbers: the unpenalised objective and its terms, every constraint."""
    T = len(cfg.objective)
    vals = heldout_values(cfg, m, i, tuner.failures(TEST))
    terms = vals[:T]
    objective = float(sum(t.weight * v for t, v in zip(cfg.objective, terms)))
    front_value = vals[-1]
    return {"point": name, "limit": limit, "gains": dict(zip(cfg.keys, tuner.values(u).tolist())),
            "test_objective": objective, "test_penalised": float(J_test_pen),
            "test_terms": {t.label: v for t, v in zip(cfg.objective, terms)},
            "test_constraints": {c.label: v for c, v in zip(cfg.constraints, vals[T:])},
            "front_value": front_value,
            "met": bool(math.isfinite(front_value) and (math.isinf(limit) or front_value <= limit)),
            "diverged": int(np.asarray(m.diverged[i]).sum())}


def run_point(tuner: Tuner, name: str, progress: bool) -> dict:
    """Tune one point with the config's method and budget: its best gains on the training
    draws and its cost."""
    cfg = tuner.cfg
    method = METHODS[cfg.method]()
    t0 = time.perf_counter()
    state = run_method(tuner, method, None, progress, budget=cfg.budget)
    u, J_train = method.best(state)
    return {"point": name, "u": np.asarray(u, float).tolist(), "train_penalised": float(J_train),
            "cost": {"fpe": fpe(tuner, state), "rollouts": int(state.rollouts),
                     "grad_rollouts": int(state.grad_rollouts), "wall_s": time.perf_counter() - t0},
            "curve": list(state.curve)}


def train_values(tuner: Tuner, u) -> tuple[float, list]:
    """``(penalised objective, reductions of the terms and then the constraints)`` of the gains
    at ``u`` on the training draws, the law as deployed (``tuner.n`` rollouts)."""
    b, real, _ = tuner.problem.batch(TRAIN)
    J, m = tuner.evaluate([u], b, real)
    m_host = jax.tree.map(lambda a: np.asarray(a)[:, : tuner.n], m)  # the padding left out
    return float(np.asarray(J)[0]), heldout_values(tuner.cfg, m_host, 0, tuner.failures(TRAIN))


def point_schema(cfg: TuneConfig, name: str, limit: float):
    """What ``points/<name>.json`` (:func:`run_point`'s record, with its limit, start and
    fingerprint) holds: this point's name and exact limit (an infinite one written as null),
    gains inside the box, costs that are counts and non-negative numbers."""
    P = len(cfg.params)
    box = V.list_of(V.num(0, 1), P)
    objective = V.num(inf=True, null=True)
    return V.record({
        "point": V.text({name}), "limit": (lambda v: v is None) if math.isinf(limit) else (lambda v: v == limit),
        "u": box, "start": box, "train_penalised": objective, "fingerprint": V.text({cfg.fingerprint()}),
        "cost": V.record({"fpe": V.num(0), "rollouts": V.count(), "grad_rollouts": V.count(), "wall_s": V.num(0),
                          "start_rollouts": V.count()}, exact_keys=True),
        "curve": V.list_of(V.record({"fpe": V.num(0), "best_train": objective, "best_u": box}, exact_keys=True,
                                    optional={"rollouts": V.count()}))}, exact_keys=True)


def _load_point(out: str, cfg: TuneConfig, limit: float) -> dict | None:
    """The finished point at ``limit`` in ``out`` (``None``: not run yet), checked whole."""
    name = limit_name(limit)
    path = os.path.join(out, POINTS, f"{name}.json")
    if not os.path.exists(path):
        return None
    row = V.read_record(path, point_schema(cfg, name, limit),
                        f"--resume {out}: {POINTS}/{name}.json is corrupt; allowed: a folder an earlier front of this "
                        "config wrote (or start afresh with a new --out)")
    return {**row, "train_penalised": V.inf_if_null(row["train_penalised"])}


def check_resume(out: str, cfg: TuneConfig) -> None:
    """Refuse, before anything runs, a front folder any of whose finished points is corrupt."""
    for limit in [math.inf] + list(cfg.front.limits):
        _load_point(out, cfg, limit)


def run_front(cfg: TuneConfig, out: str, resume: bool = False, n_devices: int | None = None,
              progress: bool = True, fmt: str = "png", prepared: bool = False) -> dict:
    """Every point of the config's front into ``out``; returns ``front.json``'s content."""
    from .run import prepare_dir

    limits = [math.inf] + list(cfg.front.limits)
    base = Tuner(point_config(cfg, math.inf), n_devices)
    if base.writer and not prepared:
        prepare_dir(cfg, out, resume, base.devices)
    os.makedirs(os.path.join(out, POINTS), exist_ok=True)
    base.measure_cost()
    # The thesis's (initial) gains, on the same held-out draws.
    J0, m0 = base.held_out([base.u0])
    rows = [{**_row(base.cfg, base, INITIAL, math.inf, base.u0, J0[0], m0, 0), "cost": None}]
    raw, prev = [], None
    # From the tightest limit to the loosest: each search starts at the better, on its own
    # penalised training objective, of the initial gains and where the next tighter search
    # ended (feasible for this looser limit whenever it met its own). Started from a looser
    # optimum instead, a tight search begins far inside the infeasible region, and CMA-ES
    # did not find its way out in 6000 fpe (bs_tv's shipped front, measured).
    for limit in sorted(limits):
        name = limit_name(limit)
        path = os.path.join(out, POINTS, f"{name}.json")
        row = _load_point(out, cfg, limit) if resume else None
        if row is None:
            tuner = base.for_config(point_config(cfg, limit))
            cands = [base.u0] + ([np.asarray(prev, float)] if prev is not None else [])
            J = np.array([tuner.deployed([c])[0] for c in cands])  # one at a time: the one-set program
            start = cands[int(np.argmin(np.where(np.isfinite(J), J, np.inf)))]
            row = run_point(base.for_config(point_config(cfg, limit), start), name, progress)
            row["cost"]["start_rollouts"] = len(cands) * tuner.n
            row["cost"]["fpe"] += len(cands) * tuner.n
            row["cost"]["rollouts"] += len(cands) * tuner.n
            row = {**row, "limit": limit, "start": np.asarray(start, float).tolist(), "fingerprint": cfg.fingerprint()}
            if base.writer:
                atomic_write_text(path, dumps(row, indent=1))
                test_hook("front_point", out)
        raw.append({**row, "limit": limit})  # the file spells an infinite limit null
        prev = row["u"]
    rows += select(cfg, base, raw)
    result = {"name": cfg.name, "scenario": cfg.scenario, "controller": cfg.controller, "method": cfg.method,
              "budget_fpe": cfg.budget, "n_train": cfg.n_train, "n_test": cfg.n_test,
              "sample_period_s": sample_period(cfg), "penalty": cfg.penalty,
              "front": {"metric": cfg.front.metric, "reduce": cfg.front.reduce, "level": cfg.front.level,
                        "label": cfg.front.label, "limits": list(cfg.front.limits)},
              "objective": [t.label + (f" x {t.weight:g}" if t.weight != 1 else "") for t in cfg.objective],
              "constraints": [{"constraint": c.label, "max": c.max} for c in cfg.constraints],
              "fpe_per_grad_rollout": base.fpe_per_grad,
              "monotone_on_held_out": monotone([r for r in rows if r["point"] != INITIAL]),
              "points": rows}
    if base.writer:
        write_outputs(cfg, out, result, fmt)
    return result


def select(cfg: TuneConfig, base: Tuner, raw: list) -> list:
    """Each point's gains, from the tightest limit to the loosest (the unconstrained point last):
    the best, on this point's penalised training objective, of its method's best, the point its
    search started from (a population method's best is among its candidates only, which can
    all be worse than its start) and the gains the next tighter point chose (they meet this
    limit whenever they met the tighter one), so that a looser limit never gives a worse
    training objective. Then the held-out numbers. The comparison costs one evaluation on the
    training draws per candidate, counted in the point's cost."""
    base_u = np.asarray(base.u0, float).tolist()
    out, prev = [], None
    for r in sorted(raw, key=lambda r: r["limit"]):
        tuner = base.for_config(point_config(cfg, r["limit"]))
        cands = [(r["u"], r["point"]), (r.get("start") or base_u, "start")] + ([prev] if prev is not None else [])
        evals = [(*train_values(tuner, u), u, src) for u, src in cands]
        J, vals, pick, src = min(evals, key=lambda e: (not math.isfinite(e[0]), e[0]))
        prev = (pick, src if src != "start" else f"{r['point']} (its start)")
        T = len(cfg.objective)
        J_test, m = tuner.held_out([np.asarray(pick)])
        row = _row(tuner.cfg, tuner, r["point"], r["limit"], pick, J_test[0], m, 0)
        cost = dict(r["cost"], selection_rollouts=len(cands) * tuner.n)
        cost["fpe"] += cost["selection_rollouts"]
        cost["rollouts"] += cost["selection_rollouts"]
        out.append({**row, "from_point": prev[1], "train_penalised": J,
                    "train_objective": float(sum(t.weight * v for t, v in zip(cfg.objective, vals[:T]))),
                    "train_front_value": vals[-1], "u": list(pick), "cost": cost, "curve": r["curve"]})
    return out


def monotone(rows: list, rtol: float = 0.0) -> bool:
    """Whether a looser limit never gave a worse objective (rows with increasing limits, the
    unconstrained one loosest)."""
    pts = sorted(rows, key=lambda r: r["limit"])
    J = [r["test_objective"] for r in pts]
    return all(b <= a * (1 + rtol) for a, b in zip(J, J[1:]))


# ------------------------------------------------------------------ outputs

def front_table(cfg: TuneConfig, result: dict):
    import pyarrow as pa

    cols = {"point": [], "limit": [], "met": [], "front_value": [], "test_objective": [], "diverged": [], "fpe": []}
    for r in result["points"]:
        cols["point"].append(r["point"])
        cols["limit"].append(r["limit"] if math.isfinite(r["limit"]) else None)
        cols["met"].append(r["met"])
        cols["front_value"].append(r["front_value"])
        cols["test_objective"].append(r["test_objective"])
        cols["diverged"].append(r["diverged"])
        cols["fpe"].append(None if r["cost"] is None else r["cost"]["fpe"])
        for k, v in r["test_terms"].items():
            cols.setdefault(f"term:{k}", []).append(v)
        for k, v in r["test_constraints"].items():
            cols.setdefault(f"constraint:{k}", []).append(v)
        for k, v in r["gains"].items():
            cols.setdefault(f"param:{k}", []).append(v)
    return pa.table(cols)


def point_gains_toml(cfg: TuneConfig, result: dict, row: dict) -> str:
    f = result["front"]
    what = (f"front point {row['point']}: held-out {f['label']} = {row['front_value']:.4g} "
            f"(limit {row['limit']:g}), objective {row['test_objective']:.6g}")
    text = gains_text(cfg, cfg.method, row["gains"], what)
    lines = ["", "[front]", f"metric = {json.dumps(f['metric'])}", f"reduce = {json.dumps(f['reduce'])}",
             f"level = {toml_value(float(f['level']))}", f"label = {json.dumps(f['label'])}",
             f"point = {json.dumps(row['point'])}",
             f"limit = {toml_value(float(row['limit'])) if math.isfinite(row['limit']) else 'inf'}",
             f"sample_period_s = {toml_value(result['sample_period_s'])}",
             f"held_out_value = {toml_value(float(row['front_value']))}"]
    return text + "\n".join(lines) + "\n"


def _fmt(v, d=4):
    return "-" if v is None else f"{v:.{d}g}"


def to_markdown(cfg: TuneConfig, result: dict) -> str:
    f = result["front"]
    ts = result["sample_period_s"]
    L = [f"# Front `{cfg.name}`: {cfg.controller} on {cfg.scenario}", "",
         f"Objective (minimised): {' + '.join(result['objective'])} [{objective_unit(cfg.objective)}], subject to {f['label']} <= limit "
         f"(sample period {ts:g} s; exact penalty, rho = {cfg.penalty:g})"
         + (", and " + ", ".join(f"{c['constraint']} <= {c['max']:g}" for c in result["constraints"])
            if result["constraints"] else "") + ". "
         f"Every point: {cfg.method}, {cfg.budget if cfg.budget else 'default'} forward-pass equivalents, "
         f"the same {cfg.n_train} training draws; every number below on {cfg.n_test} held-out draws "
         "(another stream of the same seed), the law as deployed.", "",
         cfg.loop_line(), "",
         f"| point | limit | held-out {f['label']} | met | held-out objective | "
         + " | ".join(result["points"][0]["test_terms"]) + " | diverged | fpe | " + " | ".join(cfg.keys) + " |",
         "|---|---|---|---|---|" + "---|" * (len(result["points"][0]["test_terms"]) + 2 + len(cfg.keys))]
    for r in result["points"]:
        lim = "-" if math.isinf(r["limit"]) else f"{r['limit']:g}"
        L.append(f"| {r['point']} | {lim} | {_fmt(r['front_value'])} | {'yes' if r['met'] else '**no**'} | "
                 f"{_fmt(r['test_objective'])} | " + " | ".join(_fmt(v) for v in r["test_terms"].values())
                 + f" | {r['diverged']} | {'-' if r['cost'] is None else format(r['cost']['fpe'], '.0f')} | "
                 + " | ".join(_fmt(v) for v in r["gains"].values()) + " |")
    on_bound = [f"{r['point']}: {k} = {v:.4g}" for r in result["points"] if r["point"] != INITIAL
                for p, (k, v) in zip(cfg.params, r["gains"].items())
                if np.isclose(v, p.low, rtol=1e-6) or np.isclose(v, p.high, rtol=1e-6)]
    if on_bound:
        L += ["", "On a bound of its box (widen it to see beyond): " + "; ".join(on_bound) + "."]
    L += ["", "initial: the config's initial gains (the thesis's unless the config names others). A point whose "
          "limit is not met on the held-out draws is marked **no**: it met it, or came closest, on the training "
          "draws.", "",
          "A looser limit never gave a worse held-out objective: "
          + ("yes." if result["monotone_on_held_out"] else "**no** (held-out noise, or a method that stopped in "
                                                           "another basin; the training draws decide)."), ""]
    return "\n".join(L) + "\n"


def plot(cfg: TuneConfig, result: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = result["front"]
    fig, ax = plt.subplots(figsize=(7, 4.6), constrained_layout=True)
    pts = sorted([r for r in result["points"] if r["point"] not in (INITIAL, UNCONSTRAINED)], key=lambda r: r["limit"])
    ok = [r for r in pts if np.isfinite(r["front_value"]) and np.isfinite(r["test_objective"])]
    if ok:
        ax.plot([r["front_value"] for r in ok], [r["test_objective"] for r in ok], "o-", label="front (tuned per limit)")
        labels = {}  # points that landed on the same gains share one label
        for r in ok:
            labels.setdefault((r["front_value"], r["test_objective"]), []).append(f"{r['limit']:g}")
        for xy, lims in labels.items():
            ax.annotate("<= " + ", ".join(lims), xy, textcoords="offset points", xytext=(4, 4), fontsize=7)
        for r in ok:
            ax.axvline(r["limit"], color="0.85", lw=0.6, zorder=0)
    for name, marker, label in ((UNCONSTRAINED, "*", "unconstrained optimum"), (INITIAL, "s", "initial (thesis) gains")):
        r = next(r for r in result["points"] if r["point"] == name)
        if np.isfinite(r["front_value"]) and np.isfinite(r["test_objective"]):
            ax.plot([r["front_value"]], [r["test_objective"]], marker, ms=10, label=label)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(f"held-out {f['label']} [{UNITS.get(f['metric'], '-')}] (Ts = {result['sample_period_s']:g} s)")
    ax.set_ylabel("held-out objective: " + " + ".join(result["objective"]) + f" [{objective_unit(cfg.objective)}]")
    ax.set_title(f"{cfg.controller} on {cfg.scenario}: {cfg.method}, {cfg.budget} fpe per point")
    ax.legend(fontsize=8)
    save_figure(fig, path)
    plt.close(fig)


def write_outputs(cfg: TuneConfig, out: str, result: dict, fmt: str = "png") -> None:
    for r in result["points"]:
        if r["point"] != INITIAL:
            atomic_write_text(os.path.join(out, f"gains-{r['point']}.toml"), point_gains_toml(cfg, result, r))
    write_table(os.path.join(out, "front.parquet"), front_table(cfg, result))
    atomic_write_text(os.path.join(out, "front.md"), to_markdown(cfg, result))
    plot(cfg, result, os.path.join(out, "plots", f"front.{fmt}"))
    atomic_write_text(os.path.join(out, "front.json"), dumps(result, indent=1))
