"""What the sample period changes, measured: one rollout at ``Ts`` and one at ``Ts / factor``.

A switching (pure-sign, ``phi = 0``) law has no converged value in ``Ts``: its tracking error,
its control effort and its raw chattering all move with the sample period, by how much depends
on the scenario and the law. :func:`ehss_jax.ts_check.measure` runs both periods on the same
plant and horizon; ``ehss simulate NAME --ts-check`` prints it for any settings. This module is
the shipped table's data and lookup only (no simulation: :mod:`ehss_jax.checks` reads it). The
table (``ehss_jax/data/ts_convergence.json``, rewritten by ``python -m ehss_jax.ts_check``, with
its Markdown copy ``results/ts-convergence.md``) holds it for the scenarios and laws the shipped
sweeps and benches run, at ``Ts = 1e-4`` s against ``1e-5`` s, on two plants: the figure's
(its stiffness error and disturbance) and the undisturbed nominal one (``plant.dkl = 0``,
``disturbance.amplitude = 0``). The pure-sign warning (:func:`ehss_jax.checks.numerical_warnings`)
quotes that table for the scenario and law at hand.
"""

from __future__ import annotations

import functools
import json
import os

METRICS = ("max_abs_error_ss", "rms_error", "control_effort", "chattering", "chattering_valve")
TS_COARSE, FACTOR = 1e-4, 10
PLANTS = {"figure": {}, "undisturbed": {"plant.dkl": 0.0, "disturbance.amplitude": 0.0}}
# (scenario, law): what the shipped sweeps and benches run at Ts = 1e-4 s.
PAIRS = (
    *(("fig4.16-tv", law) for law in ("bs_const", "bs_tv", "smc", "smcd")),
    ("fig4.16-smc", "smc"), ("fig4.16-smcd", "smcd"),
    *(("fig4.10", law) for law in ("bs_const", "bs_tv", "smc", "smcd")),
    ("fig4.13", "bs_tv"), ("fig4.11", "bs_tv"), ("fig4.2", "bs_const"), ("fig5.4-hg", "bs_const"),
    ("fig6.2", "adaptive"),
)
TABLE = os.path.join(os.path.dirname(__file__), "data", "ts_convergence.json")


def ratio(pair) -> float | None:
    """``coarse / fine``, or ``None`` where either is missing or the fine one is zero."""
    a, b = pair
    return None if a is None or b is None or b == 0 else a / b


@functools.lru_cache(maxsize=1)
def table() -> dict:
    """The shipped table: ``{"ts": [coarse, fine], "rows": [{"scenario", "law", "plant", metrics}]}``."""
    try:
        with open(TABLE) as f:
            return json.load(f)
    except (OSError, ValueError):
        return {"ts": [TS_COARSE, TS_COARSE / FACTOR], "rows": []}


def lookup(scenario: str | None, law: str, ts: float) -> dict:
    """``{plant: row}`` of the shipped table for ``scenario`` and ``law`` when ``ts`` is the
    table's coarse period; empty otherwise."""
    t = table()
    if scenario is None or not abs(ts - t["ts"][0]) <= 1e-12:
        return {}
    return {r["plant"]: r for r in t["rows"] if r["scenario"] == scenario and r["law"] == law}


def markdown(t: dict) -> str:
    L = ["# What Ts = 1e-4 s changes against 1e-5 s, per scenario and law", "",
         "Written by `python -m ehss_jax.ts_check` (the data: `ehss_jax/data/ts_convergence.json`, which the "
         "pure-sign warning quotes). One rollout per period, each scenario's own horizon and gains, the pure-sign "
         "laws as the thesis gives them (phi = 0); `figure`: the figure's plant, `undisturbed`: plant.dkl = 0 and "
         "disturbance.amplitude = 0. Cells: the value at 1e-4 s / at 1e-5 s (their ratio). Errors in mm, effort "
         "in A^2 s, chattering in A/s. Any other settings: `ehss simulate NAME --set ... --ts-check`.", "",
         "| scenario | law | plant | max steady-state error [mm] | rms error [mm] | control effort | raw chattering | "
         "chattering_valve |", "|---|---|---|---|---|---|---|---|"]
    for r in t["rows"]:
        cells = []
        for k in METRICS:
            sc = 1e3 if k in ("max_abs_error_ss", "rms_error") else 1.0
            a, b = r[k]
            q = ratio(r[k])
            cells.append("-" if a is None or b is None else f"{sc * a:.3g} / {sc * b:.3g} ({q:.3g}x)" if q else
                         f"{sc * a:.3g} / {sc * b:.3g}")
        L.append(f"| {r['scenario']} | {r['law']} | {r['plant']} | " + " | ".join(cells) + " |")
    return "\n".join(L) + "\n"
