"""Cost of one tuning step: seconds per step and the step's cost in forward passes.

A step is what ``ehss tune`` runs per iteration: the training draws' rollouts with
their gradient (both modes are timed), the per-rollout contributions, the optax
update and the projection, one compiled call. A forward pass is the same draws'
rollouts without a gradient, the objective only. Timings are the best of
``--repeats`` interleaved repeats after compilation, so machine drift hits every
variant alike.

    python benchmarks/tune.py [CONFIG.toml] [--devices N] [--repeats R] [--json]
"""

from __future__ import annotations

import json
import os
import sys
import time

from _common import parse_args

HERE = os.path.dirname(os.path.abspath(__file__))


def _options(p):
    p.add_argument("config", nargs="?", default=os.path.join(HERE, "..", "sweeps", "tune-bs-tv.toml"))
    p.add_argument("--repeats", type=int, default=5)


ARGS = parse_args(__doc__, _options) if __name__ == "__main__" else None

import dataclasses  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

from ehss_jax.gradients import resolve_mode  # noqa: E402
from ehss_jax.tune.config import load  # noqa: E402
from ehss_jax.tune.problem import TRAIN  # noqa: E402
from ehss_jax.tune.run import Tuner  # noqa: E402


def main(a):
    cfg = load(a.config)
    tuners = {m: Tuner(dataclasses.replace(cfg, gradient=m)) for m in ("forward", "reverse")}
    some = next(iter(tuners.values()))
    b, real, _ = some.problem.batch(TRAIN)
    n_steps = int(round(cfg.t_final() / float(b.sim.ts[0])))

    def fwd():
        return some.evaluate([some.u0], b, real, some.phis(0))

    calls = {"forward_pass": fwd}
    for m, tu in tuners.items():
        u = tu.place(jax.numpy.asarray(tu.u0))
        calls[f"step_{m}"] = (lambda tu=tu, u=u: tu.grad_fn(u, b, real, tu.phis(0)).g)
    compile_s = {}
    for name, f in calls.items():
        t0 = time.perf_counter()
        jax.block_until_ready(f())
        compile_s[name] = time.perf_counter() - t0
    best = {name: np.inf for name in calls}
    for _ in range(a.repeats):
        for name, f in calls.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f())
            best[name] = min(best[name], time.perf_counter() - t0)
    mode = resolve_mode(cfg.gradient, len(cfg.params))
    out = {
        "config": os.path.relpath(a.config), "controller": cfg.controller, "params": len(cfg.params),
        "n_train": cfg.n_train, "sample_periods": n_steps, "devices": len(jax.devices()),
        "platform": jax.default_backend(), "mode": mode,
        "s_per_step": best[f"step_{mode}"],
        "forward_passes_per_step": best[f"step_{mode}"] / best["forward_pass"],
        "forward_pass_s": best["forward_pass"],
        "by_mode": {m: {"s_per_step": best[f"step_{m}"],
                        "forward_passes_per_step": best[f"step_{m}"] / best["forward_pass"]}
                    for m in tuners},
        "compile_s": compile_s,
        "estimated_run_s": cfg.steps * best[f"step_{mode}"],
    }
    if a.json:
        print(json.dumps(out, indent=1))
    else:
        print(f"{cfg.controller}, {len(cfg.params)} gains, {cfg.n_train} draws x {n_steps} periods on "
              f"{out['devices']} {out['platform']} device(s)")
        print(f"forward pass: {best['forward_pass'] * 1e3:.1f} ms")
        for m, r in out["by_mode"].items():
            print(f"step, {m} mode: {r['s_per_step'] * 1e3:.1f} ms = {r['forward_passes_per_step']:.2f} forward passes"
                  + ("  (the config's mode)" if m == mode else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main(ARGS))
