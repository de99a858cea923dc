"""From a config to rows, structure groups and chunks, deterministically.

Rows are ``grid point x sample``: ``sample_id = g * n_samples + j``. Every grid
point and every controller sees the same ``n_samples`` draws (common random
numbers), so comparisons are paired. Each sampled key draws from its own
stream ``fold_in(PRNGKey(seed), crc32(key))``, so adding a key leaves the
others' draws unchanged.
"""

from __future__ import annotations

import dataclasses
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from ..scenarios import STRUCTURAL, STRUCTURAL_NUMERIC
from .config import SweepConfig, grid_points

STRUCT_KEYS = tuple(STRUCTURAL) + tuple(STRUCTURAL_NUMERIC)


def _stream(seed: int, key: str):
    return jax.random.fold_in(jax.random.PRNGKey(seed), zlib.crc32(key.encode()) & 0x7FFFFFFF)


def draw(cfg: SweepConfig, stream: str = "") -> dict[str, np.ndarray]:
    """``n_samples`` draws per sampled key, plus a per-sample disturbance seed.

    ``stream`` names an independent set of draws from the same seed (the tuner's
    held-out draws are ``stream="test/"``); the default is the sweep's."""
    n = cfg.n_samples
    out = {}
    for key, s in cfg.sample.items():
        k = _stream(cfg.seed, stream + key)
        if s["dist"] == "uniform":
            v = jax.random.uniform(k, (n,), jnp.float64, s["low"], s["high"])
        elif s["dist"] == "loguniform":
            v = jnp.exp(jax.random.uniform(k, (n,), jnp.float64, np.log(s["low"]), np.log(s["high"])))
        elif s["dist"] == "normal":
            lo = (s.get("low", -np.inf) - s["mean"]) / s["std"]
            hi = (s.get("high", np.inf) - s["mean"]) / s["std"]
            v = s["mean"] + s["std"] * jax.random.truncated_normal(k, lo, hi, (n,), jnp.float64)
        else:
            idx = np.asarray(jax.random.randint(k, (n,), 0, len(s["values"])))
            vals = s["values"]
            v = np.array([vals[i] for i in idx], dtype=object if isinstance(vals[0], str) else float)
        out[key] = np.asarray(v)
    seeds = jax.random.randint(_stream(cfg.seed, stream + "disturbance.seed"), (n,), 0, 2**31 - 1)
    out["disturbance.seed"] = np.asarray(seeds, dtype=np.int64)
    return out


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
        """Whether some rollout runs an observer (and so draws sensor noise from the seed)."""
        from ..scenarios import get_spec

        kinds = set(np.asarray(self.columns.get("observer.kind", [])).tolist())
        kinds.add(self.cfg.fixed.get("observer.kind", get_spec(self.cfg.scenario).observer))
        return bool(kinds - {"none"})

    def uses_random_disturbance(self) -> bool:
        kinds = set(np.asarray(self.columns.get("disturbance.kind", [])).tolist())
        kinds.add(self.cfg.fixed.get("disturbance.kind", ""))
        from ..scenarios import get_spec

        if not kinds - {""}:
            return type(get_spec(self.cfg.scenario).disturbance()).__name__ == "RandomDisturbance"
        return "random" in kinds


def check_draws(cfg, draws: dict, points: list) -> None:
    """Every drawn value within its key's range, and the true plant physical (``kl + dkl``,
    ``mt + dmt`` positive, ``b + db`` non-negative, ``Ps > Pr``) at every grid point: a
    distribution can be valid while its draws are not (an untruncated normal on a mass)."""
    from ..plant import PlantParams
    from ..scenarios import _RANGES, _REAL, ConfigError, _range_text

    for key, v in draws.items():
        if key == "disturbance.seed" or key in STRUCT_KEYS or np.asarray(v).dtype == object:
            continue
        lo, loi, hi, hii = _RANGES.get(key, _REAL)
        a = np.asarray(v, float)
        bad = ~np.isfinite(a)
        if lo is not None:
            bad |= (a < lo) if loi else (a <= lo)
        if hi is not None:
            bad |= (a > hi) if hii else (a >= hi)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ConfigError(f"sample.{key}: draw {i} is {a[i]:g}, outside {_range_text(_RANGES.get(key, _REAL))}; "
                              "allowed: a distribution whose draws stay in range (add low/high to a normal)")
    nominal = PlantParams()
    for point in points:
        def val(key):
            if key in draws:
                return np.asarray(draws[key], float)
            return np.asarray(point.get(key, cfg.fixed.get(key, float(getattr(nominal, key.split(".")[1])))), float)

        for (a, b, rule, strict) in (("plant.kl", "plant.dkl", "kl + dkl", True), ("plant.mt", "plant.dmt", "mt + dmt", True),
                                     ("plant.b", "plant.db", "b + db", False)):
            if a not in draws and b not in draws:
                continue
            tot = val(a) + val(b)
            bad = np.atleast_1d(tot <= 0 if strict else tot < 0)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                drawn = ", ".join(f"sample.{k}" for k in (a, b) if k in draws)
                raise ConfigError(f"{drawn}: draw {i} gives {rule} = {np.atleast_1d(tot)[i]:g}; allowed: draws with "
                                  f"{rule} {'>' if strict else '>='} 0 (the true plant; truncate the distribution)")
        if "plant.Ps" in draws or "plant.Pr" in draws:
            bad = np.atleast_1d(val("plant.Ps") <= val("plant.Pr"))
            if bad.any():
                raise ConfigError(f"sample: draw {int(np.flatnonzero(bad)[0])} has Ps <= Pr; allowed: Ps > Pr")


def make_plan(cfg: SweepConfig) -> Plan:
    from ..scenarios import get_spec

    spec = get_spec(cfg.scenario)
    points = grid_points(cfg)
    draws = draw(cfg)
    check_draws(cfg, draws, points)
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
