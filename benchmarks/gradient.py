"""Cost of a gradient through the closed loop, forward mode against reverse mode.

Case (issue 8): ``fig4.16-tv`` (time-varying backstepping, r = 0.3 m) at ``Ts = 1e-4``
over 2 s (2e4 periods), a batch of 64 rollouts over ``plant.dkl`` in [-2500, 2500],
sharded over every local device, two gains ``(lam_max, eps1)``, boundary layer
``phi = 1000``. The objective is the batch mean of ``ise + control_effort``.

Reported: rollout-steps/s of the forward pass and of ``value_and_grad`` in each
mode (``reverse`` at two block sizes), each mode's cost in forward passes, the
gradients' agreement across modes, and the compiled program's temporary memory at
the 2 s horizon and at twice it (memory independent of the horizon shows as equal
figures).

    python benchmarks/gradient.py [--devices N] [--json]
"""

from __future__ import annotations

import json
import sys
import time

from _common import parse_args, shard


def _options(p):
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--t-final", type=float, default=2.0)
    p.add_argument("--ts", type=float, default=1e-4)
    p.add_argument("--repeats", type=int, default=5)


ARGS = parse_args(__doc__, _options) if __name__ == "__main__" else None

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ehss_jax.closed_loop import SplitBatch, canonical, rollout, split_batch  # noqa: E402
from ehss_jax.gradients import value_and_grad  # noqa: E402
from ehss_jax.scenarios import set_leaves, split_overrides, structure  # noqa: E402


def make_batch(n, ts, t_final):
    """The batch as the tuner holds it: the draws and the tuned gains per rollout, every other
    leaf shared (:func:`ehss_jax.closed_loop.split_batch`)."""
    structural, _ = split_overrides({"sim.ts": ts, "sim.t_final": t_final})
    b = set_leaves(structure("fig4.16-tv", structural),
                   {"plant.dkl": np.linspace(-2500.0, 2500.0, n), "controller.phi": 1000.0}, batch=n)
    sb = split_batch(canonical(b), {"plant.dkl", "controller.lam_max", "controller.eps1"})
    return SplitBatch(shard(sb.per), sb.shared)


def objective(block):
    def f(gains, batch):
        w = batch.size
        per = eqx.tree_at(lambda s: (s.controller.lam_max, s.controller.eps1), batch.per,
                          (jnp.broadcast_to(gains[0], (w,)), jnp.broadcast_to(gains[1], (w,))))
        m = SplitBatch(per, batch.shared).map(lambda s: rollout(s, block=block))
        return jnp.mean(m.ise + m.control_effort)
    return f


def temp_bytes(fn, *args):
    ma = fn.lower(*args).compile().memory_analysis()
    return int(getattr(ma, "temp_size_in_bytes", -1)) if ma is not None else -1


def main(a):
    gains = jnp.array([35.0, 0.9])
    batch = make_batch(a.batch, a.ts, a.t_final)
    batch2 = make_batch(a.batch, a.ts, 2 * a.t_final)
    work = a.batch * int(round(a.t_final / a.ts))
    variants = {"forward_pass": jax.jit(objective(100)),
                "forward": jax.jit(value_and_grad(objective(100), "forward")),
                "reverse_block100": jax.jit(value_and_grad(objective(100), "reverse")),
                "reverse_block1000": jax.jit(value_and_grad(objective(1000), "reverse"))}
    first, compile_s, grads, mem, best = {}, {}, {}, {}, {}
    for name, fn in variants.items():
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(gains, batch))
        first[name] = time.perf_counter() - t0
        if name != "forward_pass":
            grads[name] = np.asarray(out[1]).tolist()
        mem[name] = {"horizon_s": temp_bytes(fn, gains, batch), "twice_horizon_s": temp_bytes(fn, gains, batch2)}
    # Interleaved repeats, best of each: the machine's speed drifts between runs, and a
    # ratio is only meaningful between figures taken side by side.
    for _ in range(a.repeats):
        for name, fn in variants.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(gains, batch))
            best[name] = min(best.get(name, float("inf")), time.perf_counter() - t0)
    compile_s = {k: first[k] - best[k] for k in variants}
    rates = {k: work / v for k, v in best.items()}
    fwd = rates.pop("forward_pass")
    best_mode = max(rates, key=rates.get)
    g = np.array(list(grads.values()))
    out = {
        "forward_rollout_steps_per_s": fwd,
        "grad_rollout_steps_per_s": rates,
        "grad_cost_in_forward_passes": {k: fwd / v for k, v in rates.items()},
        "best_mode": best_mode,
        "best_cost_in_forward_passes": fwd / rates[best_mode],
        "grad_modes_max_rel_diff": float(np.max(np.abs(g - g[0]) / np.abs(g[0]))),
        "gradients": grads,
        "temp_bytes": mem,
        "compile_s": compile_s,
        "devices": len(jax.devices()), "batch": a.batch, "n_steps": int(round(a.t_final / a.ts)),
        "platform": jax.devices()[0].platform,
    }
    print(json.dumps(out) if a.json else json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(ARGS))
