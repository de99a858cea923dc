"""The adaptation gain of the robust adaptive law (MODEL.md 5.6), chosen by experiment.

fig6.2 (r = 0.3 m, d = 0.1, 10 s, Ts = 1e-5) for Gamma = 0 (no adaptation) to 2000
and three stiffness errors. For each run: steady-state error, chattering, the
stiffness-bearing estimate theta1 against its true value b (kl + dkl)/mt^2, and how
many of the four estimates end on their box. One vmapped batch.

    python benchmarks/adaptation_gain.py
"""

from __future__ import annotations

import numpy as np

from ehss_jax.closed_loop import simulate_batch
from ehss_jax.controllers import RobustAdaptive
from ehss_jax.plant import PlantParams
from ehss_jax.scenarios import set_leaves, structure

GAMMAS = [0.0, 0.2, 2.0, 20.0, 200.0, 2000.0]
DKLS = [-10000.0, 2500.0, 10000.0]


def main():
    G, D = np.meshgrid(GAMMAS, DKLS, indexing="ij")
    scn = structure("fig6.2", {})
    m = simulate_batch(set_leaves(scn, {"controller.Gamma": G.ravel(), "plant.dkl": D.ravel()}, batch=G.size))
    p = PlantParams()
    ctrl = RobustAdaptive()
    lo = np.asarray(ctrl.nominal(p) - ctrl.box_halfwidth(p))
    hi = np.asarray(ctrl.nominal(p) + ctrl.box_halfwidth(p))
    th = np.asarray(m.theta_final)
    print("| Gamma | dkl [N/m] | max_abs_error_ss [mm] | chattering [A/s] | theta1 final / true | "
          "estimates on their box | diverged |\n|---|---|---|---|---|---|---|")
    for i in range(G.size):
        true1 = float(p.b) * (float(p.kl) + D.ravel()[i]) / float(p.mt) ** 2
        on_box = int(np.sum(np.isclose(th[i], lo, rtol=1e-9) | np.isclose(th[i], hi, rtol=1e-9)))
        print(f"| {G.ravel()[i]:g} | {D.ravel()[i]:g} | {1e3 * float(m.max_abs_error_ss[i]):.4f} | "
              f"{float(m.chattering[i]):.4g} | {th[i, 0] / true1:.4f} | {on_box} of 4 | {bool(m.diverged[i])} |")


if __name__ == "__main__":
    main()
