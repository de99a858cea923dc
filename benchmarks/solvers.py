"""Solver choice and sample-period convergence, measured.

1. Each diffrax solver on fig4.10 (5 Hz, eps1 = 3) over 0.5 s at Ts = 1e-5 and
   1e-4: position error against a reference run (rk4 with 16 substeps per
   period), and the time for a batch of 64 rollouts after compile.
2. fig4.6 and fig4.10 metrics as Ts halves from 1e-4 to 1.25e-5.

    python benchmarks/solvers.py
"""

from __future__ import annotations

import time

import jax
import numpy as np

from ehss_jax.closed_loop import broadcast, simulate, simulate_batch
from ehss_jax.scenarios import build

SOLVERS = ["euler", "heun", "midpoint", "ralston", "bosh3", "rk4", "rk4_tableau", "tsit5", "dopri5"]


def solver_table(ts: str):
    base = {"sim.ts": ts, "sim.t_final": "0.5", "controller.phi": "0"}
    _, ref = simulate(build("fig4.10", {**base, "sim.substeps": "16"}), save_every=1)
    rows = []
    for name in SOLVERS:
        scn = build("fig4.10", {**base, "sim.solver": name})
        _, tr = simulate(scn, save_every=1)
        err = float(np.max(np.abs(np.asarray(tr.x[:, 2]) - np.asarray(ref.x[:, 2]))))
        b = broadcast(scn, 64)
        jax.block_until_ready(simulate_batch(b))
        t0 = time.perf_counter()
        jax.block_until_ready(simulate_batch(b))
        dt = time.perf_counter() - t0
        rows.append((name, err, 64 * scn.n_steps / dt))
    return rows


def main():
    for ts in ("1e-5", "1e-4"):
        print(f"\nTs = {ts}: max |x3 - x3_ref| over 0.5 s, and rollout-steps/s (batch 64, 1 device)")
        print("| solver | max position deviation [m] | rollout-steps/s |\n|---|---|---|")
        for name, err, rate in solver_table(ts):
            print(f"| {name} | {err:.2e} | {rate:.3g} |")
    print("\nConvergence as Ts halves (10 s for fig4.6, 2 s for fig4.10)")
    print("| scenario | Ts | rms_error [m] | iae [m s] | control_effort [A^2 s] |\n|---|---|---|---|---|")
    for name in ("fig4.6", "fig4.10"):
        for ts in ("1e-4", "5e-5", "2.5e-5", "1.25e-5"):
            m = simulate(build(name, {"sim.ts": ts}))
            print(f"| {name} | {ts} | {float(m.rms_error):.6g} | {float(m.iae):.6g} | {float(m.control_effort):.6g} |")


if __name__ == "__main__":
    main()
