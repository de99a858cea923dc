"""A fast valve against the static one: the scan behind docs/guide/hardware.md's numbers.

Not a timing. For each valve model and bandwidths from 1e5 to 1e9 Hz (four a decade) it
runs the scenario (default ``fig4.16-smc``, its Ts, over ``--t-final`` s) and prints the
relative differences of ``rms_error``, ``iae`` and ``control_effort`` from the static
valve's loop, the largest position difference as a fraction of the position's range, and
the final tracking error [mm]. On the pure-sign SMC the effort converges as about 1 / f_v
while the errors jump: the steady error is fixed only to the quasi-sliding band (see the
guide).

    python benchmarks/fast_valve.py [--scenario fig4.16-smc] [--t-final 2] [--json]
"""

from __future__ import annotations

import argparse
import json

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from ehss_jax.closed_loop import simulate  # noqa: E402
from ehss_jax.scenarios import build  # noqa: E402

METRICS = ("rms_error", "iae", "control_effort")


def _run(name: str, over: dict):
    m, tr = simulate(build(name, over), save_every=100, warn=False)
    return m, np.asarray(tr.x[:, 2]), float(tr.x[-1, 2] - tr.r[-1])


def scan(name: str, t_final: float) -> list[dict]:
    base = {"sim.t_final": repr(t_final)}
    m0, x0, e0 = _run(name, base)
    rows = [{"model": "static", "bandwidth_hz": None, "final_error_mm": 1e3 * e0}]
    for model in ("first_order", "second_order"):
        for f in np.logspace(5, 9, 17):
            m, x, e = _run(name, {**base, "plant.valve_model": model, "plant.valve_bandwidth": repr(float(f))})
            row = {"model": model, "bandwidth_hz": float(f)}
            row.update({k: abs(float(getattr(m, k)) - float(getattr(m0, k))) / abs(float(getattr(m0, k)))
                        for k in METRICS})
            row["position"] = float(np.max(np.abs(x - x0)) / np.max(np.abs(x0)))
            row["final_error_mm"] = 1e3 * e
            rows.append(row)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="fig4.16-smc")
    ap.add_argument("--t-final", type=float, default=2.0)
    ap.add_argument("--json", action="store_true", help="print the rows as JSON")
    a = ap.parse_args()
    rows = scan(a.scenario, a.t_final)
    if a.json:
        print(json.dumps(rows, indent=1))
        return
    print(f"{a.scenario}, {a.t_final:g} s: relative differences from the static valve's loop")
    print(f"{'model':<13} {'f_v [Hz]':>9} " + " ".join(f"{k:>14}" for k in METRICS)
          + f" {'position':>9} {'e(end) [mm]':>12}")
    for r in rows:
        if r["bandwidth_hz"] is None:
            print(f"{r['model']:<13} {'':>9} " + " ".join(f"{'':>14}" for _ in METRICS)
                  + f" {'':>9} {r['final_error_mm']:12.4f}")
            continue
        print(f"{r['model']:<13} {r['bandwidth_hz']:9.2e} " + " ".join(f"{r[k]:14.1e}" for k in METRICS)
              + f" {r['position']:9.1e} {r['final_error_mm']:12.4f}")


if __name__ == "__main__":
    main()
