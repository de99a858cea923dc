"""Measure what the sample period changes (:mod:`ehss_jax.convergence`): one rollout at ``Ts``
and one at ``Ts / factor``; ``python -m ehss_jax.ts_check`` rewrites the shipped table."""

from __future__ import annotations

import os

from .convergence import FACTOR, METRICS, PAIRS, PLANTS, TABLE, TS_COARSE, markdown, table


def measure(scenario: str, overrides: dict | None = None, ts: float | None = None, factor: int = FACTOR) -> dict:
    """The rollout's metrics at ``ts`` (default: the overrides' ``sim.ts``, else the
    scenario's) and at ``ts / factor``, same plant and horizon: ``{"ts": [coarse, fine],
    metric: [coarse, fine], "diverged": [..]}``. Warnings are not raised (this is the check)."""
    import numpy as np

    from .closed_loop import simulate
    from .scenarios import build, get_spec

    overrides = dict(overrides or {})
    ts = float(overrides.get("sim.ts", get_spec(scenario).ts) if ts is None else ts)
    out = {"ts": [ts, ts / factor], "diverged": []}
    for t in out["ts"]:
        m = simulate(build(scenario, {**overrides, "sim.ts": t}), warn=False).as_dict()
        out["diverged"].append(bool(np.asarray(m["diverged"])))
        for k in METRICS:
            v = float(np.asarray(m[k]))
            out.setdefault(k, []).append(v if np.isfinite(v) else None)
    return out


def write(path: str = TABLE, md: str | None = None) -> dict:
    from ._io import atomic_write_text, dumps

    from .scenarios import get_spec, known_keys

    rows = []
    for scenario, law in PAIRS:
        keys = known_keys(get_spec(scenario), law, None, None)
        for plant, ov in PLANTS.items():
            m = measure(scenario, {"controller.kind": law, **{k: v for k, v in ov.items() if k in keys}}, ts=TS_COARSE)
            rows.append({"scenario": scenario, "law": law, "plant": plant, **{k: m[k] for k in METRICS},
                         "diverged": m["diverged"]})
    t = {"ts": [TS_COARSE, TS_COARSE / FACTOR], "metrics": list(METRICS), "rows": rows}
    os.makedirs(os.path.dirname(path), exist_ok=True)
    atomic_write_text(path, dumps(t, indent=1))
    if md:
        atomic_write_text(md, markdown(t))
    table.cache_clear()
    return t


if __name__ == "__main__":
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    write(TABLE, os.path.join(here, "results", "ts-convergence.md"))
