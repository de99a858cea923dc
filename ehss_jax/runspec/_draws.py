"""Draws: ``n`` samples per ``[sample."KEY"]`` distribution from the config's seed, and
their checks. Each sampled key draws from its own stream ``fold_in(PRNGKey(seed),
crc32(key))``; a random disturbance and the sensor noise get a per-sample seed from the
same seed, so every law of a sweep, bench or tuning run sees the same draws (paired).

Every draw is checked against its key's range and the true plant's cross-field rules
(:data:`~ehss_jax.scenarios.PLANT_RULES`) before any compute, for sweep, tune and bench alike.
"""

from __future__ import annotations

import zlib

import jax
import jax.numpy as jnp
import numpy as np

from .. import scenarios as S
from .._numerics import FLOAT64
from ..errors import ConfigError

def stream_key(seed: int, key: str):
    """The PRNG key of one sampled key's stream: adding a key leaves the others' draws as they were."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), zlib.crc32(key.encode()) & 0x7FFFFFFF)


def draw(sample: dict, seed: int, n: int, stream: str = "") -> dict[str, np.ndarray]:
    """``n`` draws per sampled key (``sample``: key -> distribution, as the schema parsed
    it), plus a per-sample disturbance seed.

    ``stream`` names an independent set of draws from the same seed (the tuner's training
    and held-out draws are ``"train/"`` and ``"test/"``); the default is the sweep's."""
    out = {}
    for key, s in sample.items():
        k = stream_key(seed, stream + key)
        if s["dist"] == "uniform":
            v = jax.random.uniform(k, (n,), FLOAT64, s["low"], s["high"])
        elif s["dist"] == "loguniform":
            v = jnp.exp(jax.random.uniform(k, (n,), FLOAT64, np.log(s["low"]), np.log(s["high"])))
        elif s["dist"] == "normal":
            lo = (s.get("low", -np.inf) - s["mean"]) / s["std"]
            hi = (s.get("high", np.inf) - s["mean"]) / s["std"]
            v = s["mean"] + s["std"] * jax.random.truncated_normal(k, lo, hi, (n,), FLOAT64)
        else:
            idx = np.asarray(jax.random.randint(k, (n,), 0, len(s["values"])))
            vals = s["values"]
            v = np.array([vals[i] for i in idx], dtype=object if isinstance(vals[0], str) else float)
        out[key] = np.asarray(v)
    seeds = jax.random.randint(stream_key(seed, stream + "disturbance.seed"), (n,), 0, 2**31 - 1)
    out["disturbance.seed"] = np.asarray(seeds, dtype=np.int64)
    return out


def check_draws(fixed: dict, draws: dict, points: list = ({},)) -> None:
    """Every drawn value within its key's range, and the true plant physical (``kl + dkl``,
    ``mt + dmt`` positive, ``b + db`` non-negative, ``Ps > Pr``) at every grid point: a
    distribution can be valid while its draws are not (an untruncated normal on a mass).
    ``fixed``: the config's ``[set]``; ``points``: the grid points (a tuning run has one)."""
    structural = tuple(S.STRUCTURAL) + tuple(S.STRUCTURAL_NUMERIC)
    for key, v in draws.items():
        if key == "disturbance.seed" or key in structural or np.asarray(v).dtype == object:
            continue
        rng = S.RANGES.get(key, S.REAL)
        lo, loi, hi, hii = rng
        a = np.asarray(v, float)
        bad = ~np.isfinite(a)
        if lo is not None:
            bad |= (a < lo) if loi else (a <= lo)
        if hi is not None:
            bad |= (a > hi) if hii else (a >= hi)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ConfigError(f"sample.{key}: draw {i} is {a[i]:g}, outside {S.range_text(rng)}; "
                              "allowed: a distribution whose draws stay in range (add low/high to a normal)")
    for point in points:
        def lookup(key):
            if key in draws:
                return draws[key]
            return point.get(key, fixed.get(key))

        bad = S.plant_violation(lookup, only=lambda rule: any(k in draws for k in rule.keys))
        if bad is None:
            continue
        if bad.rule.keys[0] == "plant.Ps":
            raise ConfigError(f"sample: draw {bad.index} has Ps <= Pr; allowed: Ps > Pr")
        drawn = ", ".join(f"sample.{k}" for k in bad.rule.keys if k in draws)
        strict = bad.rule.strict
        raise ConfigError(f"{drawn}: draw {bad.index} gives {bad.rule.text} = {bad.value:g}; allowed: draws with "
                          f"{bad.rule.text} {'>' if strict else '>='} 0 (the true plant; truncate the distribution)")
