"""The API's rate against the yardstick, with nothing but what every version of the API has
(``build_batch``, ``simulate_batch``), so that the same script times an old commit too:

    python benchmarks/api_rate.py [--batch 512] [--repeats 3] [--json]
    git worktree add /tmp/before a5522d6 && cp benchmarks/api_rate.py /tmp/before/benchmarks/ \\
        && Y="$(realpath ../shared/bench/yardstick.py)" \\
        && (cd /tmp/before && PYTHONPATH=. python benchmarks/api_rate.py --yardstick "$Y")

The case is benchmarks/throughput.py's (the yardstick's): fig4.10, Ts = 1e-5, 1e5 periods,
512 rollouts over plant.dkl and disturbance.amplitude, sharded over the host devices. The two
programs are compiled first and then run in turn, the best of each kept."""

from __future__ import annotations

import importlib.util
import json
import os
import sys
import time

# Only what benchmarks/_common.py had on the old commits: this file must run there alone.
from _common import parse_args, shard

HERE = os.path.dirname(os.path.abspath(__file__))


def _options(p):
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--yardstick", default=os.path.normpath(os.path.join(HERE, "..", "..", "shared", "bench",
                                                                         "yardstick.py")))


ARGS = parse_args(__doc__, _options) if __name__ == "__main__" else None

import jax  # noqa: E402
import numpy as np  # noqa: E402

from ehss_jax import build_batch, simulate_batch  # noqa: E402


def main(a):
    n, steps = a.batch, 100_000
    batch = shard(build_batch("fig4.10", {"sim.ts": 1e-5, "sim.t_final": 1.0,
                                          "plant.dkl": np.linspace(-2500.0, 2500.0, n),
                                          "disturbance.amplitude": np.linspace(0.0, 0.1, n)}, n))
    spec = importlib.util.spec_from_file_location("yardstick", a.yardstick)
    Y = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(Y)
    yard = jax.jit(jax.vmap(lambda dk, d: Y.rollout(dk, d, n=steps, dt=1e-5)))
    dk, da = batch.plant.dkl, batch.disturbance.amplitude
    progs = {"yardstick": lambda: yard(dk, da), "api": lambda: simulate_batch(batch, warn=False)}
    for f in progs.values():
        jax.block_until_ready(f())
    best = {}
    for _ in range(a.repeats):
        for k, f in progs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f())
            best[k] = min(best.get(k, float("inf")), time.perf_counter() - t0)
    out = {"yardstick_rollout_steps_per_s": n * steps / best["yardstick"],
           "api_rollout_steps_per_s": n * steps / best["api"],
           "api_over_yardstick": best["yardstick"] / best["api"], "devices": len(jax.devices())}
    print(json.dumps(out) if a.json else "\n".join(f"{k:30s} {v:.4g}" for k, v in out.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main(ARGS))
