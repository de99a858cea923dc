"""``ehss bench CONFIG --tune``: every law tuned inside the bench, with the same method,
budget and objective, on training draws of the bench's own conditions; then the bench on
fresh draws.

The bench config's ``[tune]`` table names the method (``cmaes`` or ``random``: the
conditions are separate compiled programs, and the gradient-free methods need only their
objectives), ``budget`` (forward-pass equivalents per law: one rollout on any condition is
1, so a candidate costs ``n_train`` rollouts per condition), ``n_train`` (training draws
per condition), ``across`` (how the conditions' objectives combine: ``mean``, or
``cvar`` of the worst ``alpha`` fraction of conditions), ``[tune.params.<law>."KEY"]`` (each
law's box, as in ``ehss tune``) and ``[[tune.objective]]`` (one objective for every law, on
every condition).

The training draws are the ``train/`` stream of the bench's seed (``ehss_jax.runspec.draw``);
the bench evaluates on its own stream, so no training draw is an evaluation draw (a
condition with nothing sampled has one plant, the same in both). Each law's result goes to
``tuning/<law>.json`` and ``tuning/gains-<law>.toml`` at once (atomically), and
``--resume`` tunes only the laws that had not finished.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import numpy as np

from .. import records as V
from .._io import atomic_write_text, dumps
from ..errors import ConfigError
from ..runspec import number, test_hook

# The bench's [tune] table's fields, (meaning, default): the parser's allowed keys and the reference's rows.
TUNE_KEYS = {
    "method": ("cmaes or random (each condition is its own compiled program: gradient-free only)", "cmaes"),
    "budget": ("forward-pass equivalents per law (a candidate costs n_train rollouts per condition)", "required"),
    "n_train": ("training draws per condition (the train/ stream: never an evaluation draw)", "16"),
    "across": ("how the conditions' objectives combine: mean, or cvar of the worst alpha of them", "mean"),
    "alpha": ("the worst fraction of conditions under across = cvar, 0 < alpha <= 1", "0.25"),
    "params": ('`[tune.params.<law>."KEY"]`: each law\'s box, as in `ehss tune`', "required"),
    "objective": ("`[[tune.objective]]`: one objective for every law, on every condition, as in `ehss tune`",
                  "required"),
    "max_saturation": ("a constraint mean(saturation_fraction) <= s on every law, s in (0, 1]", "none"),
}
METHODS = ("cmaes", "random")
TUNED = "tuned"
DIR = "tuning"


@dataclasses.dataclass(frozen=True)
class BenchTune:
    method: str
    budget: int
    n_train: int
    across: str  # "mean" | "cvar"
    alpha: float
    params: dict  # law -> {key: box table}
    objective: list  # the [[tune.objective]] tables, as given
    configs: dict  # law -> [TuneConfig per condition]
    max_saturation: float | None = None  # the constraint on the mean saturation_fraction, per condition
    conditions: tuple = ()  # the bench's condition names, in the order of each law's configs


def parse(raw: dict | None, cfg) -> BenchTune:
    """The bench config's ``[tune]`` table, each law's per-condition tuning configs built and
    checked (keys, boxes, objective) before any compute."""
    if not isinstance(raw, dict):
        raise ConfigError("--tune: the config has no [tune] table; allowed: a [tune] table with method, budget, "
                          "n_train, [tune.params.<law>.\"KEY\"] and [[tune.objective]]")
    bad = set(raw) - set(TUNE_KEYS)
    if bad:
        raise ConfigError(f"tune.{sorted(bad)[0]}: unknown key; allowed: {', '.join(TUNE_KEYS)}")
    named = sorted(f"{law}.{g}" for law, sets in cfg.gain_files.items() for g in sets)
    if named:
        raise ConfigError(f"--tune: gains.{named[0]} names a gain file; allowed: no [gains] with --tune (every law "
                          "is tuned inside the bench, from its thesis gains)")
    method = raw.get("method", "cmaes")
    if method not in METHODS:
        raise ConfigError(f"tune.method: {method!r}; allowed: {', '.join(METHODS)} (each condition is its own compiled "
                          "program; these need only the objective)")
    from ..tune.config import MAX_BUDGET

    budget = raw.get("budget")
    if isinstance(budget, bool) or not isinstance(budget, int) or not 1 <= budget <= MAX_BUDGET:
        shown = budget if not isinstance(budget, int) or abs(budget) < 1e20 else f"a {len(str(budget))}-digit integer"
        raise ConfigError(f"tune.budget: {shown!r}; allowed: an integer from 1 to {MAX_BUDGET:.0e} (forward-pass "
                          "equivalents per law)")
    n_train = raw.get("n_train", 16)
    if isinstance(n_train, bool) or not isinstance(n_train, int) or n_train < 1:
        raise ConfigError(f"tune.n_train: {n_train!r}; allowed: an integer >= 1 (training draws per condition)")
    across = raw.get("across", "mean")
    if across not in ("mean", "cvar"):
        raise ConfigError(f"tune.across: {across!r}; allowed: mean, cvar (how the conditions' objectives combine)")
    alpha = number("tune.alpha", raw.get("alpha", 0.25))
    if not 0 < alpha <= 1:
        raise ConfigError(f"tune.alpha: {alpha:g}; allowed: 0 < alpha <= 1 (the worst fraction of conditions)")
    if "alpha" in raw and across != "cvar":
        raise ConfigError("tune.alpha: only with across = \"cvar\"")
    params = raw.get("params")
    if not isinstance(params, dict) or set(params) != set(cfg.controllers):
        missing = sorted(set(cfg.controllers) - set(params or {})) if isinstance(params, dict) else cfg.controllers
        extra = sorted(set(params) - set(cfg.controllers)) if isinstance(params, dict) else []
        raise ConfigError(f"tune.params: {'no box for ' + missing[0] if missing else extra[0] + ' is not a bench law'}; "
                          f"allowed: one [tune.params.<law>.\"KEY\"] set per law of {', '.join(cfg.controllers)}")
    objective = raw.get("objective")
    bt = BenchTune(method, budget, n_train, across, alpha, dict(params), objective, {}, raw.get("max_saturation"),
                   tuple(c.name for c in cfg.conditions))
    from ..tune.config import check_budget

    for law in cfg.controllers:
        bt.configs[law] = [_condition_config(cfg, bt, law, cond) for cond in cfg.conditions]
        # A candidate costs n_train rollouts on every condition.
        check_budget(bt.configs[law][0], (method,), bt.n_train * len(cfg.conditions), f"tune.budget ({law})")
    return bt


def _condition_config(cfg, bt: BenchTune, law: str, cond):
    from ..tune.config import parse as tune_parse

    raw = {"name": f"{cfg.name}-{law}-{cond.name}", "scenario": cond.scenario, "controller": law, "seed": cfg.seed,
           "n_train": bt.n_train, "n_test": 1, "set": dict(cond.fixed), "sample": dict(cond.sample),
           "tune": {"method": bt.method, "baseline": "none", "budget": bt.budget, "chaos": False,
                    "params": bt.params[law], "objective": bt.objective,
                    **({} if bt.max_saturation is None else {"max_saturation": bt.max_saturation})}}
    try:
        return tune_parse(raw, json.dumps(raw), raw["name"])
    except ConfigError as e:
        raise ConfigError(f"--tune, {law} on condition {cond.name!r}: {e}") from None


class Conditions:
    """The oracle of :mod:`ehss_jax.tune.methods` over every condition of a bench: a
    candidate's objective is its objective on each condition's training draws, combined
    across the conditions; a candidate costs ``n_train`` rollouts per condition."""

    def __init__(self, bt: BenchTune, law: str, n_devices=None):
        from ..tune.run import Tuner

        self.bt = bt
        self.tuners = [Tuner(c, n_devices) for c in bt.configs[law]]
        first = self.tuners[0]
        self.cfg, self.u0, self.writer = first.cfg, first.u0, first.writer
        self.n = bt.n_train * len(self.tuners)
        self.fpe_per_grad = 1.0

    def combine(self, J):
        """``(candidates,)`` from ``(conditions, candidates)``: the mean, or the mean of the worst
        ``alpha`` fraction of conditions (a partial weight on the boundary one)."""
        J = np.where(np.isfinite(J), J, np.inf)
        if self.bt.across == "mean":
            return J.mean(axis=0)
        k = self.bt.alpha * J.shape[0]
        srt = -np.sort(-J, axis=0)
        w = np.clip(k - np.arange(J.shape[0]), 0.0, 1.0)[:, None]
        return np.sum(np.where(w > 0, w * srt, 0.0), axis=0) / k

    def per_condition(self, us) -> np.ndarray:
        return np.stack([t.deployed(us) for t in self.tuners])

    def deployed(self, us):
        return self.combine(self.per_condition(np.asarray(us, float)))

    def values(self, u):
        return self.tuners[0].values(u)


def tune_law(bt: BenchTune, law: str, n_devices=None, progress=False) -> dict:
    """Tune one law; its gains, training objective (initial and tuned, per condition) and cost."""
    from ..tune.portfolio import METHODS as M
    from ..tune.methods import fpe
    from ..tune.run import run_method

    oracle = Conditions(bt, law, n_devices)
    t0 = time.perf_counter()
    method = M[bt.method]()
    state = run_method(oracle, method, None, progress, budget=bt.budget)
    u, J = method.best(state)
    wall = time.perf_counter() - t0
    per = oracle.per_condition(np.stack([oracle.u0, np.asarray(u, float)]))  # reported, not counted
    conds = bt.conditions  # not parsed from the configs' names, which may hold the law's name twice
    return {"law": law, "method": bt.method, "budget_fpe": bt.budget,
            "gains": dict(zip(oracle.cfg.keys, oracle.values(u).tolist())),
            "initial_gains": dict(zip(oracle.cfg.keys, oracle.values(oracle.u0).tolist())),
            "train_objective": {"initial": float(oracle.combine(per[:, :1])[0]), "tuned": float(J)},
            "train_per_condition": {c: {"initial": float(per[i, 0]), "tuned": float(per[i, 1])}
                                    for i, c in enumerate(conds)},
            "cost": {"fpe": fpe(oracle, state), "rollouts": int(state.rollouts), "wall_s": wall,
                     "report_rollouts": 2 * oracle.n},
            "generations": state.generations, "population": state.population,
            "u": np.asarray(u, float).tolist()}


def result_schema(cfg, bt: BenchTune, law: str):
    """What ``tuning/<law>.json`` (:func:`tune_law`'s record and the bench's fingerprint)
    holds: this law, method and budget; gains inside the law's box; counts and finite costs."""
    tc = bt.configs[law][0]
    keys = [p.key for p in tc.params]
    in_box = {p.key: V.num(p.low * (1 - 1e-9) - 1e-300, p.high * (1 + 1e-9) + 1e-300) for p in tc.params}
    objective = V.num(inf=True, null=True)
    pair = V.record({"initial": objective, "tuned": objective}, exact_keys=True)
    conds = [c.name for c in cfg.conditions]
    return V.record({
        "law": V.text({law}), "method": V.text({bt.method}), "budget_fpe": lambda v: v == bt.budget,
        "gains": lambda v: isinstance(v, dict) and set(v) == set(keys) and all(in_box[k](v[k]) for k in keys),
        "initial_gains": V.mapping(keys, V.num()), "train_objective": pair,
        "train_per_condition": V.mapping(conds, pair),
        "cost": V.record({"fpe": V.num(0), "rollouts": V.count(), "wall_s": V.num(0), "report_rollouts": V.count()},
                         exact_keys=True),
        "generations": V.count(), "population": V.count(), "u": V.list_of(V.num(0, 1), len(keys)),
        "fingerprint": V.text({cfg.fingerprint()})}, exact_keys=True)


def read_result(cfg, bt: BenchTune, out: str, law: str) -> dict | None:
    """The finished tuning of ``law`` in ``out`` (``None``: not run yet), checked whole."""
    path = os.path.join(out, DIR, f"{law}.json")
    if not os.path.exists(path):
        return None
    r = V.read_record(path, result_schema(cfg, bt, law),
                      f"--resume {out}: {DIR}/{law}.json is corrupt; allowed: a folder an earlier 'ehss bench "
                      "--tune' of this config wrote (or start afresh with a new --out)")
    inf = (lambda p: {k: V.inf_if_null(v) for k, v in p.items()})
    return {**r, "train_objective": inf(r["train_objective"]),
            "train_per_condition": {c: inf(p) for c, p in r["train_per_condition"].items()}}


def check_resume(cfg, bt: BenchTune, out: str) -> None:
    """Refuse, before anything runs, a bench folder any of whose finished tunings is corrupt."""
    for law in cfg.controllers:
        read_result(cfg, bt, out, law)


def run_tuning(cfg, bt: BenchTune, out: str, resume: bool, n_devices=None, progress=True) -> dict:
    """Every law's tuning, resumed law by law; ``law -> result``."""
    from ..tune.report import gains_text

    os.makedirs(os.path.join(out, DIR), exist_ok=True)
    results = {}
    for law in cfg.controllers:
        path = os.path.join(out, DIR, f"{law}.json")
        r = read_result(cfg, bt, out, law) if resume else None
        if r is None:
            if progress:
                import sys

                print(f"  tuning {law}: {bt.method}, {bt.budget} fpe over {len(cfg.conditions)} conditions x "
                      f"{bt.n_train} training draws", file=sys.stderr)
            r = {**tune_law(bt, law, n_devices), "fingerprint": cfg.fingerprint()}
            tc = bt.configs[law][0]
            atomic_write_text(os.path.join(out, DIR, f"gains-{law}.toml"),
                              gains_text(tc, bt.method, r["gains"], f"tuned inside bench {cfg.name} over "
                                         f"{len(cfg.conditions)} conditions, training objective "
                                         f"{r['train_objective']['initial']:.6g} -> {r['train_objective']['tuned']:.6g}"))
            atomic_write_text(path, dumps(r, indent=1))
            test_hook("bench_tuning", out)
        results[law] = r
    return results


def tuning_warnings(bt: BenchTune, results: dict, S: dict) -> list[str]:
    """What ``--tune``'s gains need said before a reader trusts them: a gain on its box's bound,
    and a tuned set that saturates the valve (above the bench's ``saturated_share``, median
    over the bench's draws) more than the law's thesis gains on a condition."""
    w = []
    for law, r in results.items():
        for p in bt.configs[law][0].params:
            v = r["gains"].get(p.key)
            if v is not None and (np.isclose(v, p.low) or np.isclose(v, p.high)):
                w.append(f"{law}/{TUNED}: {p.key} ended on a bound ({v:.4g} in [{p.low:g}, {p.high:g}]): widen "
                         "tune.params to see beyond it")
        worse = []
        for c, per in S["per_condition"].items():
            t, th = per.get(f"{law}/{TUNED}"), per.get(f"{law}/thesis")
            if t and th and t.get("saturated") and (th.get("saturation_fraction") or 0.0) < t["saturation_fraction"]:
                worse.append(f"{c} {100 * t['saturation_fraction']:.0f} % against {100 * (th.get('saturation_fraction') or 0):.0f} %")
        if worse:
            w.append(f"{law}/{TUNED}: the tuned gains saturate the valve more than the thesis gains, above "
                     f"{100 * S['saturated_share']:g} % of sample periods (median over the draws): " + "; ".join(worse)
                     + ". A bang-bang result whatever the law's equation; bound it with [tune] max_saturation")
    return w


def with_tuned(cfg, results: dict):
    """The bench config with each law's tuned gains as the gain set ``tuned``."""
    gains = {law: {**sets, TUNED: dict(results[law]["gains"])} for law, sets in cfg.gains.items()}
    files = {law: {**sets, TUNED: os.path.join(DIR, f"gains-{law}.toml")} for law, sets in cfg.gain_files.items()}
    return dataclasses.replace(cfg, gains=gains, gain_files=files)


def estimate_s(cfg, bt: BenchTune, rate: float, t_compile: float) -> float:
    """Seconds the tuning phase takes at ``rate`` rollout-steps/s (a sweep's calibration), plus
    one compile per law and condition."""
    from ..scenarios import get_spec

    steps = []
    for cond in cfg.conditions:
        spec = get_spec(cond.scenario)
        tf = float(cond.fixed.get("sim.t_final", spec.t_final))
        ts = float(cond.fixed.get("sim.ts", spec.ts))
        steps.append(tf / ts)
    per_rollout = float(np.mean(steps))
    return len(cfg.controllers) * (bt.budget * per_rollout / rate + len(cfg.conditions) * t_compile)

