"""Tuning methods on generated problems: every method and ``auto`` at equal cost (issue 36).

The suite draws ``--n`` tuning problems from ``--seed`` (problem ``i`` from the stream
``[seed, i]``, so a larger ``--n`` keeps the first problems). Each is a chapter 4 law (smc,
smcd, bs_const, bs_tv), with or without its boundary layer tuned, on a step (the law's own
figure) or a sine of 1-17 Hz (fig4.10's), against a constant, sine or random disturbance; it
randomises:

- the uncertainty: stiffness error up to +-60 % of k_l, disturbance amplitude up to 0.3 m/s,
  damping and mass error (half of the problems, up to +-30 %);
- the box: two to four gains, each box placed around the law's value with a random width,
  on a log or (a third of them) a linear scale;
- the objective: the mean or max of the RMS error, or a CVaR of the steady-state max error,
  with or without an effort term; a saturation constraint on a quarter of the problems;
- the training draws (8 or 16), the horizon (0.4 or 0.6 s) and the budget (100, 200 or 400
  candidates' worth of rollouts).

Every method of ``ehss tune`` (``ehss_jax.tune.portfolio.METHODS``) runs on every problem with
its derived settings (no per-problem choice: the configs name none), within the problem's
budget in forward-pass equivalents, three seeds each, and is judged on 48 held-out draws. Per
method, against CMA-ES:

- ``no_worse``: the share of problems where not every seed's held-out objective lies above
  CMA-ES's worst seed (worse only beyond the seed range counts as worse), and the same with a
  1 % tolerance (``no_worse_1pc``) and for the median seed alone (``median_no_worse``);
- ``geomean_ratio``: the geometric mean over problems of its median held-out objective over
  CMA-ES's;
- ``worst_ratio``: the largest of those ratios;
- per problem class (law, boundary layer, reference, constraint): the same ratios;
- ``plots/ecdf.png``: COCO-style empirical cumulative distributions of the budget share to
  reach each target (the problem's best held-out objective times 1 + 10, 3, 1, 0.3, 0.1,
  0.03, 0.01), over problems, seeds and targets.

    python benchmarks/tune_suite.py --seed S --n N [--out DIR] [--jobs J] [--resume] [--json] [--hardware]

``--hardware`` puts every problem on the ``typical`` profile, its valve order, delay and drawn
bandwidth range drawn per problem (:func:`on_hardware`): whether ``auto`` still holds where
quantized, noisy sensors make the loop only piecewise smooth in the gains.

``--jobs`` runs problems in J processes of one CPU device each (2 on this 2-core machine);
a finished problem is written to ``DIR/problems/`` at once, atomically, and ``--resume``
skips it. Expect about two minutes per problem and process here.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))

from ehss_jax._io import atomic_write_text, dumps  # noqa: E402
from ehss_jax._memory import free_if_crowded  # noqa: E402

SEEDS = 3
N_TEST = 48
MEMBER_METHODS = ("cmaes", "gradient")  # auto's members as single methods
TOL = 0.01  # the tolerance of the second "worse" count (ratios)
DELTAS = (10.0, 3.0, 1.0, 0.3, 0.1, 0.03, 0.01)  # ECDF targets: best held-out x (1 + delta)
# The laws, their step figures and the gains a problem may tune (the boundary layers apart).
LAWS = {
    "smc": (("fig4.14-smc", "fig4.16-smc"), ("controller.lam_s", "controller.W")),
    "smcd": (("fig4.14-smcd", "fig4.16-smcd"), ("controller.W", "controller.W1", "controller.W2", "controller.W3")),
    "bs_const": (("fig4.2",), ("controller.lam", "controller.ko")),
    "bs_tv": (("fig4.15-tv", "fig4.16-tv"), ("controller.lam_max", "controller.eps1", "controller.ko")),
}
SINE = "fig4.10"
# The boundary layers' boxes: the shipped smooth configs' (sweeps/tune-*-smooth.toml).
PHI = {"smc": ("controller.phi", 1.0, 1e7, 1e3), "smcd": ("controller.phi", 1.0, 1e7, 1e3),
       "bs_const": ("controller.phi", 1e2, 1e9, 1e5), "bs_tv": ("controller.phi", 1e2, 1e9, 1e5)}
KL, B, MT = 12500.0, 590.0, 70.0  # the nominal plant (thesis Table 4.1)


def problem(seed: int, i: int, hardware: bool = False) -> dict:
    """Problem ``i`` of the suite ``seed``: its config as a TOML table, and its classes. With
    ``hardware``, the same problem on the ``typical`` profile (:func:`on_hardware`)."""
    from ehss_jax.scenarios import get_spec, getter, structure

    rng = np.random.default_rng([seed, i])
    law = str(rng.choice(list(LAWS)))
    figs, gains = LAWS[law]
    sine = bool(rng.random() < 0.35)
    scenario = SINE if sine else str(rng.choice(figs))
    dist = str(rng.choice(["constant", "sine", "random"]))
    n_train = int(rng.choice([8, 16]))
    t_final = float(rng.choice([0.4, 0.6]))
    fixed = {"sim.ts": 1e-4, "sim.t_final": t_final, "disturbance.kind": dist}
    if sine:
        fixed["reference.frequency"] = float(np.round(rng.uniform(1.0, 17.0), 1))
    frac = float(np.round(rng.uniform(0.1, 0.6), 2))
    sample = {"plant.dkl": {"dist": "uniform", "low": -frac * KL, "high": frac * KL},
              "disturbance.amplitude": {"dist": "uniform", "low": 0.0,
                                        "high": float(np.round(rng.uniform(0.05, 0.3), 2))}}
    if rng.random() < 0.5:
        f = float(np.round(rng.uniform(0.05, 0.3), 2))
        sample["plant.db"] = {"dist": "uniform", "low": -f * B, "high": f * B}
        sample["plant.dmt"] = {"dist": "uniform", "low": -f * MT, "high": f * MT}
    k = int(rng.integers(2, min(3, len(gains)) + 1))
    chosen = [str(g) for g in rng.choice(gains, size=k, replace=False)]
    struct = {"controller.kind": law, "disturbance.kind": dist}
    scn = structure(get_spec(scenario).name, struct)
    params = {}
    for key in chosen:
        v = float(getter(key)(scn))
        if rng.random() < 1 / 3:
            f = float(rng.uniform(2.0, 10.0))
            params[key] = {"low": v / f, "high": v * f, "scale": "linear", "init": v}
        else:
            a, b = rng.uniform(0.5, 2.0, size=2)
            params[key] = {"low": v * 10 ** -a, "high": v * 10 ** b, "scale": "log", "init": v}
    smooth = bool(rng.random() < 0.5)
    if smooth:
        key, lo, hi, init = PHI[law]
        params[key] = {"low": lo, "high": hi, "scale": "log", "init": init}
    kind = str(rng.choice(["mean", "max", "cvar"]))
    objective = [{"metric": "rms_error", "reduce": "mean"} if kind == "mean" else
                 {"metric": "rms_error", "reduce": "max"} if kind == "max" else
                 {"metric": "max_abs_error_ss", "reduce": "cvar", "alpha": float(rng.choice([0.1, 0.2, 0.5]))}]
    effort = bool(rng.random() < 0.5)
    if effort:
        objective.append({"metric": "control_effort", "reduce": "mean", "weight": float(rng.choice([1.0, 10.0]))})
    budget = int(n_train * rng.choice([100, 200, 400]))
    tune = {"budget": budget, "baseline": "none", "chaos": False, "params": params, "objective": objective}
    constrained = bool(rng.random() < 0.25)
    if constrained:
        tune["max_saturation"] = float(rng.choice([0.05, 0.2]))
    raw = {"name": f"suite{seed}-{i:03d}", "scenario": scenario, "controller": law, "seed": int(rng.integers(1, 10**6)),
           "n_train": n_train, "n_test": N_TEST, "set": fixed, "sample": sample, "tune": tune}
    classes = {"law": law, "boundary_layer": "tuned" if smooth else "pure sign", "reference": "sine" if sine else "step",
               "objective": kind + (" + effort" if effort else ""), "constraint": "yes" if constrained else "no",
               "gains": len(params), "budget_per_draw": budget // n_train}
    return on_hardware(seed, i, raw, classes) if hardware else {"raw": raw, "classes": classes}


def on_hardware(seed: int, i: int, raw: dict, classes: dict) -> dict:
    """The problem on the ``typical`` profile, its loop drawn from the stream ``[seed, i, 1]``
    (so the problem's law, box, draws and objective are those of the ideal suite's problem
    ``i``): a second-order valve (a first-order one on a quarter), one or two periods of delay,
    and the valve's bandwidth drawn in the training and held-out draws, uniform over a range
    whose low end is 60-120 Hz and whose width is 1.5-3.5 times it (the shipped hw configs draw
    80-300 Hz); the sensors are the profile's."""
    rng = np.random.default_rng([seed, i, 1])
    model = "first_order" if rng.random() < 0.25 else "second_order"
    delay = int(rng.choice([1, 2]))
    low = float(np.round(rng.uniform(60.0, 120.0)))
    high = float(np.round(low * rng.uniform(1.5, 3.5)))
    raw = {**raw, "name": raw["name"].replace("suite", "suitehw"), "hardware": "typical",
           "set": {**raw["set"], "plant.valve_model": model, "sim.delay": delay},
           "sample": {**raw["sample"], "plant.valve_bandwidth": {"dist": "uniform", "low": low, "high": high}}}
    return {"raw": raw, "classes": {**classes, "hardware": f"{model.replace('_', ' ')}, delay {delay}"}}


def config(p: dict):
    from ehss_jax.tune.config import parse

    return parse(p["raw"], json.dumps(p["raw"]), p["raw"]["name"])


def run_one(tuner, name: str, seed: int, budget: float) -> dict:
    """One method's run on a problem (``ehss_jax.tune.compare.run_one``): its held-out
    objective, its curve held out and, for ``auto``, how the race split the budget."""
    from ehss_jax.tune.compare import run_one as compare_run

    r, race = compare_run(tuner, name, seed, budget, False)
    out = {"seed": seed, "fpe": r["fpe"], "wall_s": r["wall_s"], "train_final": float(r["train_final"]),
           "test_final": r["test_final"], "curve": [[c["fpe"], c["test"]] for c in r["curve"]]}
    return {**out, "auto": race} if race is not None else out


def solve(p: dict) -> dict:
    """Every method and seed on problem ``p``."""
    from ehss_jax.tune.portfolio import METHODS
    from ehss_jax.tune.run import Tuner

    t0 = time.perf_counter()
    cfg = config(p)
    tuner = Tuner(cfg)
    tuner.measure_cost()
    runs = {name: [run_one(tuner, name, cfg.seed + s, cfg.budget) for s in range(SEEDS)] for name in METHODS}
    return {**p, "budget": cfg.budget, "fpe_per_grad": tuner.fpe_per_grad,
            "derived": {k: getattr(cfg, k) for k in cfg.derived},
            "test_initial": float(tuner.held_out([tuner.u0])[0][0]), "runs": runs, "wall_s": time.perf_counter() - t0}


def _path(out: str, i: int) -> str:
    return os.path.join(out, "problems", f"p{i:03d}.json")


def worker(a) -> None:
    for i in range(a.n):
        if i % a.jobs != a.worker or os.path.exists(_path(a.out, i)):
            continue
        res = solve(problem(a.seed, i, a.hardware))
        atomic_write_text(_path(a.out, i), dumps(res, indent=1))
        print(f"problem {i}: {res['wall_s']:.0f} s", flush=True)
        free_if_crowded()  # a worker compiles each problem's programs anew: hundreds over a suite


# ------------------------------------------------------------------ the summary

def _med(rs) -> float:
    return float(np.median([r["test_final"] for r in rs]))


def ratios(res: dict) -> dict:
    """Per method on one problem: its median held-out objective over CMA-ES's; ``worse``:
    every seed above CMA-ES's worst one (worse beyond the seed range), ``better``: every seed
    below CMA-ES's best one; ``worse_1pc``: every seed above CMA-ES's worst one by more than
    :data:`TOL` (CMA-ES's three seeds often agree to 1e-4, so a 0.1 % held-out difference
    counts as worse beyond the range); ``median_worse``: the median alone above CMA-ES's worst
    seed."""
    cm = [r["test_final"] for r in res["runs"]["cmaes"]]
    out = {}
    for name, rs in res["runs"].items():
        t = [r["test_final"] for r in rs]
        m = float(np.median(t))
        out[name] = {"ratio": m / float(np.median(cm)) if np.median(cm) > 0 else math.inf,
                     "worse": min(t) > max(cm), "worse_1pc": min(t) > max(cm) * (1 + TOL),
                     "better": max(t) < min(cm), "median_worse": m > max(cm)}
    return out


def gmean(x) -> float:
    x = np.asarray(x, float)
    return float(np.exp(np.mean(np.log(x)))) if len(x) and np.all(x > 0) and np.all(np.isfinite(x)) else math.nan


def summarise(results: list) -> dict:
    names = list(results[0]["runs"])
    per = [ratios(r) for r in results]
    methods = {}
    for name in names:
        rs = [p[name]["ratio"] for p in per]
        methods[name] = {"no_worse": float(np.mean([not p[name]["worse"] for p in per])),
                         "no_worse_1pc": float(np.mean([not p[name]["worse_1pc"] for p in per])),
                         "median_no_worse": float(np.mean([not p[name]["median_worse"] for p in per])),
                         "better": float(np.mean([p[name]["better"] for p in per])),
                         "geomean_ratio": gmean(rs), "worst_ratio": float(max(rs)), "best_ratio": float(min(rs)),
                         "over_1.5x": int(sum(r > 1.5 for r in rs))}
    classes = {}
    for field in ("law", "boundary_layer", "reference", "constraint", "objective", "hardware"):
        for value in sorted({r["classes"][field] for r in results if field in r["classes"]}):
            idx = [j for j, r in enumerate(results) if r["classes"].get(field) == value]
            classes[f"{field}={value}"] = {
                "problems": len(idx),
                **{name: {"geomean_ratio": gmean([per[j][name]["ratio"] for j in idx]),
                          "better": int(sum(per[j][name]["better"] for j in idx)),
                          "worse": int(sum(per[j][name]["worse"] for j in idx))} for name in names}}
    wins = {}
    for name in names:
        w = [(results[j]["raw"]["name"], per[j][name]["ratio"]) for j in range(len(results)) if per[j][name]["better"]]
        wins[name] = sorted(w, key=lambda t: t[1])
    # auto against the better of its members on each problem (the suite's gradient method is the
    # trust region: a budget derives it), worse only beyond that member's seed range.
    vs_member = []
    for r in results:
        if "auto" in r["runs"]:
            best = min(MEMBER_METHODS, key=lambda n: _med(r["runs"][n]))
            t = [x["test_final"] for x in r["runs"]["auto"]]
            vs_member.append(min(t) > max(x["test_final"] for x in r["runs"][best]))
    auto = [r["runs"]["auto"] for r in results if "auto" in r["runs"]]
    finals = [a["auto"]["final_from"] for rs in auto for a in rs]
    return {"problems": len(results), "seeds": SEEDS, "hardware": any("hardware" in r["classes"] for r in results),
            "methods": methods, "classes": classes, "wins": wins,
            "auto_no_worse_than_best_member": float(np.mean([not w for w in vs_member])) if vs_member else None,
            "auto_final_from": {m: finals.count(m) for m in sorted(set(finals))},
            "per_problem": [{"name": r["raw"]["name"], **r["classes"], "budget": r["budget"],
                             **{f"ratio_{n}": per[j][n]["ratio"] for n in names}} for j, r in enumerate(results)]}


def ecdf(results: list, names: list, x: np.ndarray) -> dict:
    """Per method: the share of (problem, seed, target) triples whose held-out best-so-far
    reached the target by each budget share in ``x``."""
    out = {}
    for name in names:
        hits, total = np.zeros_like(x), 0
        for r in results:
            best = min(run["test_final"] for rs in r["runs"].values() for run in rs)
            for run in r["runs"][name]:
                c = np.array(run["curve"], float).reshape(-1, 2)
                for d in DELTAS:
                    total += 1
                    t = best * (1 + d)
                    reached = c[c[:, 1] <= t, 0] / r["budget"] if len(c) else np.zeros(0)
                    if reached.size:
                        hits += x >= reached.min()
        out[name] = hits / max(total, 1)
    return out


def plot(results: list, out: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results[0]["runs"])
    x = np.linspace(0, 1, 201)
    curves = ecdf(results, names, x)
    fig, ax = plt.subplots(figsize=(7.5, 4.6), constrained_layout=True)
    for i, name in enumerate(names):
        ax.step(x, curves[name], where="post", color=f"C{i}", lw=2.2 if name == "auto" else 1.4, label=name)
    ax.set_xlabel("share of the problem's budget spent (forward-pass equivalents)")
    ax.set_ylabel("share of (problem, seed, target) reached")
    ax.set_ylim(0, 1)
    ax.set_xlim(0, 1)
    ax.grid(alpha=0.3)
    loop = " on the typical loop" if any("hardware" in r["classes"] for r in results) else ""
    ax.set_title(f"{len(results)} generated problems{loop}, {SEEDS} seeds, targets best x (1 + "
                 f"{', '.join(f'{d:g}' for d in DELTAS)}), held out")
    ax.title.set_fontsize(9)
    ax.legend(fontsize=8, loc="lower right")
    path = os.path.join(out, "plots", "ecdf.png")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    from ehss_jax.plotting import save_figure

    save_figure(fig, path)
    plt.close(fig)
    return path


def tables(s: dict) -> dict:
    """The suite's tables, each a markdown file of its own (``tables/<name>.md``; the docs'
    results page and the README include them, ``docs/scripts/results.py --tune-suite``)."""
    ms = s["methods"]
    names = list(ms)
    L = ["| method | no worse than CMA-ES | no worse, 1 % tolerance | median no worse | better | geometric mean of "
         "the ratio | best ratio | worst ratio | problems over 1.5x |", "|---|---|---|---|---|---|---|---|---|"]
    for name, m in ms.items():
        L.append(f"| {name} | {m['no_worse']:.0%} | {m['no_worse_1pc']:.0%} | {m['median_no_worse']:.0%} | "
                 f"{m['better']:.0%} | {m['geomean_ratio']:.3g} | {m['best_ratio']:.3g} | {m['worst_ratio']:.3g} | "
                 f"{m['over_1.5x']} |")
    methods = "\n".join(L) + "\n"
    R = [f"| method (suite seed {s['seed']}, {s['problems']} problems) | no worse than CMA-ES | better | "
         "held-out objective / CMA-ES's: geometric mean | worst |", "|---|---|---|---|---|"]
    for name, m in ms.items():
        if name != "cmaes":
            R.append(f"| {name} | {m['no_worse']:.0%} | {m['better']:.0%} | {m['geomean_ratio']:.3g} | "
                     f"{m['worst_ratio']:.3g} |")
    readme = "\n".join(R) + "\n"
    C = ["| class | problems | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for c, v in s["classes"].items():
        C.append(f"| {c} | {v['problems']} | " + " | ".join(
            f"{v[n]['geomean_ratio']:.3g} ({v[n]['better']}/{v[n]['worse']})" for n in names) + " |")
    classes = "\n".join(C) + "\n"
    hw = s.get("hardware", False)
    P = ["| problem | law | boundary layer | reference | objective | constraint | " + ("valve, delay | " if hw else "")
         + "gains | budget [fpe] | " + " | ".join(names) + " |",
         "|---|---|---|---|---|---|---|---|" + ("---|" if hw else "") + "---|" * len(names)]
    for p in s["per_problem"]:
        P.append(f"| {p['name']} | {p['law']} | {p['boundary_layer']} | {p['reference']} | {p['objective']} | "
                 f"{p['constraint']} | " + (f"{p['hardware']} | " if hw else "") + f"{p['gains']} | {p['budget']} | "
                 + " | ".join(f"{p['ratio_' + n]:.3g}" for n in names) + " |")
    problems = "\n".join(P) + "\n"
    W = [f"- {name}: " + (", ".join(f"{p} {r:.3g}" for p, r in w) if w else "nowhere")
         for name, w in s["wins"].items() if name != "cmaes"]
    a = ms.get("auto")
    verdict = ""
    if a:
        ok = a["no_worse"] >= 0.9 and a["worst_ratio"] <= 1.5
        ok1 = a["no_worse_1pc"] >= 0.9 and a["worst_ratio"] <= 1.5
        verdict = (f"The criterion (auto no worse than CMA-ES beyond the seed range on at least 90 % of the problems "
                   f"and never more than 1.5x worse) **{'holds' if ok else 'does not hold'}** on suite seed "
                   f"{s['seed']}: {a['no_worse']:.0%} of the problems, worst ratio {a['worst_ratio']:.3g}; with a 1 % "
                   f"tolerance on \"beyond\" it {'holds' if ok1 else 'does not hold'} ({a['no_worse_1pc']:.0%}). "
                   f"Against the better of its members on each problem (CMA-ES or the trust region, the suite's "
                   f"gradient method), auto is no worse beyond the seed range on "
                   f"{s['auto_no_worse_than_best_member']:.0%} of the problems. "
                   "auto's final gains came from: " + ", ".join(f"{k} {v}" for k, v in s["auto_final_from"].items())
                   + f" of {s['problems'] * s['seeds']} runs.\n")
    return {"methods": methods, "readme": readme, "classes": classes, "problems": problems,
            "wins": "\n".join(W) + "\n", "verdict": verdict}


def to_markdown(s: dict) -> str:
    t = tables(s)
    return "\n".join([
        f"# Tuning methods on {s['problems']} generated problems (suite seed {s['seed']}"
        + (", on the typical hardware profile" if s.get("hardware") else "") + ")", "",
        f"Every method with its derived settings, at each problem's budget, {s['seeds']} seeds, judged on {N_TEST} "
        "held-out draws. Against CMA-ES: a method is *worse* on a problem where each of its seeds' held-out "
        "objectives lies above CMA-ES's worst seed (worse beyond the seed range), *better* where each lies below "
        "CMA-ES's best seed; the ratio is its median seed's over CMA-ES's.", "", t["methods"], t["verdict"],
        "Where each method beats CMA-ES beyond the seed range (problem: ratio):", "", t["wins"],
        "Geometric mean of the ratio to CMA-ES per problem class (better / worse beyond the seed range):", "",
        t["classes"], "Every problem: its classes and each method's ratio to CMA-ES (median seeds):", "",
        t["problems"]])


def main() -> int:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--n", type=int, required=True)
    p.add_argument("--out", default=None)
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--json", action="store_true")
    p.add_argument("--hardware", action="store_true", help="each problem on the typical profile (on_hardware)")
    p.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.n < 1 or a.jobs < 1:
        print("tune_suite: --n and --jobs: allowed: integers >= 1", file=sys.stderr)
        return 2
    a.out = a.out or os.path.join("runs", f"tune-suite-{'hw-' if a.hardware else ''}{a.seed}")
    if a.worker is not None:
        worker(a)
        return 0
    if os.path.exists(os.path.join(a.out, "problems")) and not a.resume:
        print(f"tune_suite: {a.out} holds a suite already; allowed: --resume, or another --out", file=sys.stderr)
        return 2
    from ehss_jax.errors import ConfigError

    try:
        specs = [problem(a.seed, i, a.hardware) for i in range(a.n)]
        for s in specs:
            config(s)  # every problem checked before any compute
    except ConfigError as e:
        print(f"tune_suite: {e}", file=sys.stderr)
        return 2
    for i, spec in enumerate(specs):  # a resumed folder must hold this suite's problems, not another's
        if os.path.exists(_path(a.out, i)) and json.load(open(_path(a.out, i)))["raw"] != json.loads(dumps(spec["raw"])):
            print(f"tune_suite: {_path(a.out, i)} is not problem {i} of suite {a.seed}"
                  f"{' with' if a.hardware else ' without'} --hardware; allowed: that suite's folder, or another --out",
                  file=sys.stderr)
            return 2
    os.makedirs(os.path.join(a.out, "problems"), exist_ok=True)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=1")
    procs = [subprocess.Popen([sys.executable, os.path.abspath(__file__), "--seed", str(a.seed), "--n", str(a.n),
                               "--out", a.out, "--jobs", str(a.jobs), "--worker", str(j)]
                              + (["--hardware"] if a.hardware else []), env=env)
             for j in range(a.jobs)]
    if any(pr.wait() for pr in procs):
        print("tune_suite: a worker failed; rerun with --resume", file=sys.stderr)
        return 1
    results = [json.load(open(_path(a.out, i))) for i in range(a.n)]
    s = {**summarise(results), "seed": a.seed}
    plot(results, a.out)
    for name, text in tables(s).items():
        os.makedirs(os.path.join(a.out, "tables"), exist_ok=True)
        atomic_write_text(os.path.join(a.out, "tables", f"{name}.md"), text)
    atomic_write_text(os.path.join(a.out, "suite.json"), dumps(s, indent=1))
    atomic_write_text(os.path.join(a.out, "suite.md"), to_markdown(s))
    print(json.dumps(s["methods"], indent=1) if a.json else to_markdown(s))
    return 0


if __name__ == "__main__":
    sys.exit(main())
