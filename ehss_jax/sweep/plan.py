"""From a config to rows, structure groups and chunks, deterministically.

Rows are ``grid point x sample``: ``sample_id = g * n_samples + j``. Every grid
point and every controller sees the same ``n_samples`` draws (common random
numbers, :func:`ehss_jax.runspec.draw`), so comparisons are paired.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..runspec import check_draws, draw
from ..scenarios import STRUCTURAL, STRUCTURAL_NUMERIC, get_spec
from .config import SweepConfig, grid_points

# A grid over ``hardware`` groups its rows by profile: each profile is one set of structural keys.
STRUCT_KEYS = tuple(STRUCTURAL) + tuple(STRUCTURAL_NUMERIC) + ("hardware",)


@dataclasses.dataclass(frozen=True)
class Chunk:
    id: str
    controller: str
    structural: tuple  # ((key, value), ...)
    rows: np.ndarray   # indices into the plan's rows


@dataclasses.dataclass
class Plan:
    cfg: SweepConfig
    columns: dict[str, np.ndarray]  # per row: sample_id, grid_point, swept keys, disturbance.seed
    chunks: list[Chunk]
    n_steps: dict  # structural tuple -> sample periods

    @property
    def n_rows(self) -> int:
        return len(self.columns["sample_id"])

    @property
    def rollouts(self) -> int:
        return self.n_rows * len(self.cfg.controllers)

    @property
    def rollout_steps(self) -> int:
        return sum(len(c.rows) * self.n_steps[c.structural] for c in self.chunks)

    def uses_sensor(self) -> bool:
        """Whether some rollout has a sensor (an observer's, or the state-feedback sensors of a
        hardware profile or a ``sensor.*`` key), and so draws its noise from the row's seed."""
        kinds = set(np.asarray(self.columns.get("observer.kind", [])).tolist())
        kinds.add(self.cfg.fixed.get("observer.kind", get_spec(self.cfg.scenario).observer))
        keys = set(self.cfg.fixed) | set(self.cfg.grid) | set(self.cfg.sample)
        profiles = set(self.cfg.grid.get("hardware", [])) - {"ideal"}
        return bool(kinds - {"none"}) or bool(profiles) or any(k.startswith("sensor.") for k in keys)

    def uses_random_disturbance(self) -> bool:
        kinds = set(np.asarray(self.columns.get("disturbance.kind", [])).tolist())
        kinds.add(self.cfg.fixed.get("disturbance.kind", ""))
        if not kinds - {""}:
            return type(get_spec(self.cfg.scenario).disturbance()).__name__ == "RandomDisturbance"
        return "random" in kinds


def make_plan(cfg: SweepConfig) -> Plan:
    spec = get_spec(cfg.scenario)
    points = grid_points(cfg)
    draws = draw(cfg.sample, cfg.seed, cfg.n_samples)
    check_draws(cfg.fixed, draws, points)
    n, G = cfg.n_samples, len(points)
    cols: dict[str, np.ndarray] = {
        "sample_id": np.arange(G * n, dtype=np.int64),
        "grid_point": np.repeat(np.arange(G, dtype=np.int64), n),
    }
    for key in cfg.grid:
        vals = [p[key] for p in points]
        arr = np.array(vals, dtype=object if isinstance(vals[0], str) else float)
        cols[key] = np.repeat(arr, n)
    for key, v in draws.items():
        cols[key] = np.tile(v, G)
    struct_cols = [k for k in STRUCT_KEYS if k in cols]

    def struct_of(i):
        return tuple((k, cols[k][i] if not isinstance(cols[k][i], np.generic) else cols[k][i].item())
                     for k in struct_cols)

    groups: dict[tuple, list[int]] = {}
    for i in range(G * n):
        groups.setdefault(struct_of(i), []).append(i)
    chunks, n_steps = [], {}
    for ci, ctrl in enumerate(cfg.controllers):
        for gi, (st, rows) in enumerate(groups.items()):
            full = dict(st)
            ts = float(full.get("sim.ts", cfg.fixed.get("sim.ts", spec.ts)))
            tf = float(full.get("sim.t_final", cfg.fixed.get("sim.t_final", spec.t_final)))
            n_steps[st] = int(round(tf / ts))
            rows = np.asarray(rows)
            for k in range(0, len(rows), cfg.chunk_size):
                chunks.append(Chunk(f"c{ci}-g{gi}-{k // cfg.chunk_size:05d}", ctrl, st, rows[k:k + cfg.chunk_size]))
    return Plan(cfg, cols, chunks, n_steps)
