"""Tuning methods at equal cost: ``ehss tune --compare`` on the shipped configs, and the
issue-17 criteria read from its outputs.

For each config every method (gradient, guided_es, alpha, cmaes, random; three seeds for
the stochastic ones) runs within the same budget in forward-pass equivalents on the same
training draws, judged on the held-out draws. The criteria:

- ``no_worse``: the best gradient-informed method's median held-out objective is no worse
  than CMA-ES's, per config; the target is 4 of the 5 configs;
- ``fpe_fraction_to_cmaes``: the fpe the best gradient-informed method needed to reach
  CMA-ES's final held-out objective, over the budget; the target on the smooth configs is
  at most 1/3 (goal 1/5);
- ``max_skipped_fraction``: the largest share of steps a descent run did not move (<= 10 %).

    python benchmarks/tune_methods.py [CONFIG.toml ...] [--budget FPE] [--seeds N] [--methods M,M]
                                      [--out DIR] [--resume] [--json]

``--budget`` overrides every config's (the shipped smooth configs name 6000); ``--seeds``
runs the stochastic methods on N seeds (default 3: the config's seed and the next two; more
seeds say how much a verdict depends on them); ``--methods`` runs only those (CMA-ES and a
gradient-informed one among them: the criteria need both); ``--resume`` skips the runs ``DIR``
holds already. Expect about ten minutes per config on a 2-core CPU.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys

from _common import CRITERION_CONFIGS as DEFAULT
from _common import SWEEPS, parse_args


def _options(p):
    p.add_argument("configs", nargs="*", default=[os.path.join(SWEEPS, c) for c in DEFAULT])
    p.add_argument("--budget", type=int, default=None, help="fpe per method (default: each config's)")
    p.add_argument("--out", default=os.path.join("runs", "tune-methods"))
    p.add_argument("--resume", action="store_true")
    p.add_argument("--seeds", type=int, default=3, help="seeds of the stochastic methods (default 3)")
    p.add_argument("--methods", default=None, help="comma-separated methods (default: every one)")


ARGS = parse_args(__doc__, _options) if __name__ == "__main__" else None

from ehss_jax.errors import ConfigError  # noqa: E402
from ehss_jax.tune.compare import GRADIENT_INFORMED, compare  # noqa: E402
from ehss_jax.tune.methods import METHODS  # noqa: E402
from ehss_jax.tune.config import load  # noqa: E402
from ehss_jax.tune.run import prepare_dir, run_devices  # noqa: E402


def criteria(summary: dict) -> dict:
    ms = summary["methods"]
    gi = {k: v for k, v in ms.items() if k in GRADIENT_INFORMED}
    best = min(gi, key=lambda k: gi[k]["test_final_median"])
    c = ms["cmaes"]
    f = gi[best]["fpe_to_cmaes"]
    return {"best_gradient_informed": best, "best_test": gi[best]["test_final_median"],
            "cmaes_test": c["test_final_median"], "no_worse": gi[best]["test_final_median"] <= c["test_final_median"],
            "fpe_fraction_to_cmaes": None if f is None else f / summary["budget_fpe"],
            "max_skipped_fraction": max(v["skipped_fraction"] for k, v in gi.items()
                                        if k != "guided_es")}


def _plan(a) -> list:
    """``(path, cfg, out, resume)`` per config, every config and folder checked before any
    run starts (a bad one is refused in one line, nothing written)."""
    if a.seeds < 1:
        raise ConfigError(f"--seeds {a.seeds}; allowed: 1 or more")
    plan = []
    for path in a.configs:
        cfg = load(path)
        if a.budget is not None:
            cfg = dataclasses.replace(cfg, budget=a.budget)
        out = os.path.join(a.out, cfg.name)
        held = os.path.exists(os.path.join(out, "config.toml"))
        if held and not a.resume:
            raise ConfigError(f"--out {a.out}: {cfg.name} already holds a run; allowed: a new folder, or --resume")
        plan.append((path, cfg, out, held))
    return plan


def _methods(a) -> tuple:
    """The methods ``--methods`` names (default every one), checked: the criteria need CMA-ES
    and a gradient-informed method."""
    if a.methods is None:
        return tuple(METHODS)
    ms = tuple(m for m in a.methods.split(",") if m)
    if any(m not in METHODS for m in ms) or "cmaes" not in ms or not set(ms) & set(GRADIENT_INFORMED):
        raise ConfigError(f"--methods {a.methods}: allowed: a comma-separated list of {', '.join(METHODS)} "
                          "with cmaes and at least one of " + ", ".join(GRADIENT_INFORMED))
    return ms


def main(a) -> int:
    try:
        methods = _methods(a)
        plan = _plan(a)
    except ConfigError as e:
        print(f"tune_methods: {e}", file=sys.stderr)
        return 2
    rows = {}
    for path, cfg, out, resume in plan:
        prepare_dir(cfg, out, resume, run_devices())
        s = compare(cfg, out, resume=resume, progress=not a.json, prepared=True, seeds=a.seeds, methods=methods)
        rows[cfg.name] = {"config": os.path.relpath(path), **criteria(s), "compare": s}
        if not a.json:
            print(f"{cfg.name}: {json.dumps(criteria(s))}", file=sys.stderr)
    smooth = [r for n, r in rows.items() if n.endswith("-smooth")]
    fr = [r["fpe_fraction_to_cmaes"] for r in smooth]
    # The criterion's five law configs; any other config run (the pure-sign bs_const, smc,
    # smcd, the observer) is reported beside them.
    five = {n: r for n, r in rows.items() if n + ".toml" in DEFAULT}
    result = {
        "configs": rows,
        "no_worse_count": sum(r["no_worse"] for r in five.values()), "criterion_configs": sorted(five),
        "no_worse_other": {n: r["no_worse"] for n, r in rows.items() if n not in five},
        "configs_run": len(rows),
        "target_no_worse": "4 of 5",
        "smooth_fpe_fraction_to_cmaes": fr,
        "smooth_within_one_third": sum(f is not None and f <= 1 / 3 for f in fr),
        "max_skipped_fraction": max((r["max_skipped_fraction"] for r in rows.values()), default=0.0),
    }
    print(json.dumps(result, indent=1 if a.json else None))
    return 0


if __name__ == "__main__":
    sys.exit(main(ARGS))
